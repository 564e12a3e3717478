"""Output formats of the exporter: fused frames as the clients of other tools read them.

Pure conversions with no mesh and no I/O of their own (the exporter service drives them): the
FusionKit-compatible JSON of the original toolkit, the versioned ``/api/v1`` frame model, BVH and
JSON captures, VMC (OSC) bones for avatars and OpenPTrack-style UDP JSON.
"""
