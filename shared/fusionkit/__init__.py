"""FusionKit mesh: multi-Kinect skeleton fusion (Rietzler et al., EICS 2016) over Zenoh.

The library every service imports: pure numpy cores (skeleton model, geometry, simulator,
formats, ...) and, in later modules, the mesh plumbing.
"""

__version__ = "0.1.0"
