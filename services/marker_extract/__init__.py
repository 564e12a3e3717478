"""marker-extract: IR marker candidates per sensor (blobs, corona depth, camera-frame positions)."""
