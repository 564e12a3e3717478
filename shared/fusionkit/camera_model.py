"""What the pipeline assumes about the depth camera (Kinect v2): its sensor physics as priors.

The registrar and the fuser read these priors from here, so one camera model serves both; a
rig of another camera changes them in one place (and through each service's settings, which
take them as defaults). They are the pipeline's *beliefs*; the simulator has its own causes in
``fusionkit.sim.kinect``, and neither imports the other.

- ``KINECT_V2_DEPTH_BIAS_M`` (m, trunk / girdle / limb joints): how much nearer the camera
  than the joint centre the skeleton tracker places a joint, about the body's half-thickness
  there as a time-of-flight camera sees its surface.
- ``KINECT_V2_SENSOR_LAG_S`` (s): how much older than its capture stamp a skeleton is (the SDK's
  temporal smoothing trails motion).
- ``KINECT_V2_HALF_FOV_DEG`` (degrees, horizontal, vertical): half of the depth camera's
  70.6 x 60 degree field of view.

The simulator does not share them: it draws each sensor's lag from 20-45 ms and each sensor
and person's surface bias from 1.6-3.4 cm at the torso (docs/simulator.md), so every evaluation
scores the pipeline with priors that are off by an unknown amount, as on real Kinects. They
must still be measured once on real Kinects; docs/fusion.md and docs/registration.md say what
each is worth.
"""

from __future__ import annotations

__all__ = ["KINECT_V2_DEPTH_BIAS_M", "KINECT_V2_SENSOR_LAG_S", "KINECT_V2_HALF_FOV_DEG"]

#: Depth bias toward the camera (m) of trunk, girdle and limb joints.
KINECT_V2_DEPTH_BIAS_M: tuple[float, float, float] = (0.025, 0.02, 0.015)
#: How much a skeleton trails its capture stamp (s).
KINECT_V2_SENSOR_LAG_S: float = 0.03
#: Half of the depth camera's field of view (degrees), horizontal and vertical.
KINECT_V2_HALF_FOV_DEG: tuple[float, float] = (35.3, 30.0)
