"""Real Kinect v2 IR/depth intrinsics, one per physical unit.

Values read (cv2.FileStorage) from the calibrations of nine Kinect v2 units in the repository
code-iai/iai_kinect2, ``kinect2_bridge/data/<serial>/calib_ir.yaml`` (Apache-2.0; see
docs/simulator.md for the credit). Unit 004429261047 (fx 327) looks like a bad calibration and is
kept out of :data:`DEFAULT_SERIALS`.
"""

from __future__ import annotations

from fusionkit.frames import Intrinsics

__all__ = ["KINECT2_IR_INTRINSICS", "DEFAULT_SERIALS", "HFOV_DEG", "VFOV_DEG"]

#: Nominal Kinect v2 depth field of view (degrees), horizontal x vertical.
HFOV_DEG = 70.6
VFOV_DEG = 60.0

_K = Intrinsics
KINECT2_IR_INTRINSICS: dict[str, Intrinsics] = {
    "001530565347": _K(
        364.9673, 365.5174, 257.1881, 210.7663, (0.131306, -0.565426, -0.000805, 0.000898, 0.745149)
    ),  # noqa: E501
    "002061565347": _K(
        363.4500, 363.1340, 255.7296, 211.4956, (0.132572, -0.510620, -0.000916, 0.000270, 0.450601)
    ),  # noqa: E501
    "004429261047": _K(
        326.8135,
        326.6122,
        254.8466,
        206.3890,
        (0.069985, -0.215228, -0.001173, -0.000976, 0.081737),
    ),  # noqa: E501
    "017436750747": _K(
        365.3862, 367.6601, 255.0487, 209.3974, (0.105809, -0.283286, 0.000395, -0.000588, 0.096915)
    ),  # noqa: E501
    "155954635247": _K(
        369.6820,
        368.5285,
        254.0697,
        209.2817,
        (0.084730, -0.292916, -0.001156, -0.000210, 0.185303),
    ),  # noqa: E501
    "196605135147": _K(
        366.9476, 364.7912, 242.9855, 207.6985, (0.096558, -0.282982, 0.000159, -0.000508, 0.105239)
    ),  # noqa: E501
    "299150235147": _K(
        366.3835,
        367.1438,
        255.6453,
        203.9802,
        (0.109528, -0.314617, -0.001261, -0.000718, 0.125654),
    ),  # noqa: E501
    "307004735147": _K(
        366.8067, 366.2511, 248.7491, 205.9259, (0.082846, -0.238389, 0.000447, 0.004778, -0.017560)
    ),  # noqa: E501
    "501467543042": _K(
        361.0418, 359.6820, 252.7856, 207.1256, (0.093323, -0.271377, 0.001182, -0.001328, 0.103437)
    ),  # noqa: E501
}

#: Units used by default, in order, for simulated sensors.
DEFAULT_SERIALS: tuple[str, ...] = tuple(s for s in KINECT2_IR_INTRINSICS if s != "004429261047")
