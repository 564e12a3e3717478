"""Markers and rigid bodies (paper, "Marker Tracking", "Rigid Body Tracking"): the algorithm core.

Pure and synchronous like the other cores: IR blob extraction with corona depth, the marker
error model, marker fusion across sensors and rigid bodies from fused markers. The
marker-extract service and the fuser drive them.
"""
