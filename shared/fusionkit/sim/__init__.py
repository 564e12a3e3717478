"""The simulated multi-Kinect rig: people, motion, sensors, the Kinect tracker's errors, clocks.

The embedded default of FusionKit mesh and its test bed. Errors come from physical causes
(distance, field-of-view edges, self-occlusion, mirroring when facing away, occlusion between
people, persistent tracker drift, jitter, varying bone lengths), not from a lookup of the answer.
See docs/simulator.md for every cause, its parameters and defaults.
"""
