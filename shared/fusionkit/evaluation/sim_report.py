"""`fusionkit sim report`: how the simulated Kinect compares with the paper's measurements.

Two figures, measured like the paper's (against ground truth, in the true world frame):

* **single Kinect**: per-joint mean error of one sensor's skeleton over the frames it tracks the
  user, pooled over the sensors (paper, Fig. 2, natural movement: about 12 cm overall, about 3 cm
  at the spine up to about 25 cm at the right wrist);
* **mean of tracked joints**: at each 30 Hz tick, every sensor's skeleton interpolated to the tick
  time, transformed with the *true* extrinsics, and the joints in the *tracked* state averaged
  (paper, Table 1 "Tracked Joints": 8.38 cm).

Truth is used here for evaluation only.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from fusionkit.sim.rig import RigSpec, SimChunk, bracket, default_rig, simulate
from fusionkit.skeleton import JOINT_COUNT, JOINT_GROUPS, JOINT_NAMES, TrackingState
from fusionkit.skeleton import JointType as J

__all__ = ["PAPER", "calibration_report", "format_report", "plot_per_joint"]

#: The paper's figures (cm) this report compares against.
PAPER = {
    "single_kinect_mean_cm": 12.0,
    "spine_cm": 3.0,
    "right_wrist_cm": 25.0,
    "tracked_mean_cm": 8.38,
    "tracked_per_group_cm": {
        "Head": 2.79,
        "Neck": 2.795,
        "Spine Shoulder": 2.04,
        "Shoulder l/r": 5.51,
        "Elbow l/r": 12.70,
        "Wrist l/r": 16.13,
        "Spine Mid": 2.37,
        "Spine Base": 1.78,
        "Hip l/r": 6.13,
        "Knee l/r": 9.67,
        "Ankle l/r": 9.76,
        "Foot l/r": 13.87,
    },
}


def _world(spec: RigSpec, sid: str, positions: np.ndarray) -> np.ndarray:
    sensor = next(s for s in spec.sensors if s.sensor_id == sid)
    return sensor.cam2world.apply(positions)


def _interpolate_tracked(
    t: np.ndarray,
    t_frames: np.ndarray,
    X: np.ndarray,
    tracked: np.ndarray,
    ids: np.ndarray,
    states: np.ndarray,
):
    """Interpolate one sensor's world skeletons of one person to tick times t (M,).

    Returns (positions (M, 25, 3), is_tracked_joint (M, 25) bool, valid (M,) bool): valid where
    the frames before and after t track the same body.
    """
    i, w = bracket(t_frames, t)
    valid = (
        (t >= t_frames[i])
        & (t <= t_frames[i + 1])
        & tracked[i]
        & tracked[i + 1]
        & (ids[i] == ids[i + 1])
    )
    w = w[:, None, None]
    P = X[i] * (1 - w) + X[i + 1] * w
    good = (states[i] == TrackingState.Tracked) & (states[i + 1] == TrackingState.Tracked)
    return P, good & valid[:, None], valid


def calibration_report(
    spec: RigSpec | None = None,
    duration_s: float = 300.0,
    progress: Callable[[float], None] | None = None,
    chunks: list[SimChunk] | None = None,
) -> dict:
    """Simulate ``spec`` (default rig, natural movement) and measure it against the truth."""
    spec = spec or default_rig()
    chunks = chunks if chunks is not None else simulate(spec, duration_s, progress=progress)
    sids = [s.sensor_id for s in spec.sensors]
    person = 0

    # Single Kinect: every tracked frame of every sensor.
    single, per_sensor = [], {}
    for sid in sids:
        errs = []
        for c in chunks:
            sc = c.sensors[sid]
            ok = sc.output.tracked[:, person]
            rep = _world(spec, sid, sc.output.positions[ok, person])
            errs.append(np.linalg.norm(rep - sc.truth_world[ok, person], axis=-1))
        e = np.concatenate(errs) if errs else np.zeros((0, JOINT_COUNT))
        single.append(e)
        per_sensor[sid] = {
            "frames": int(len(e)),
            "mean_cm": float(e.mean() * 100) if len(e) else None,
        }
    single_e = np.concatenate(single)

    # Mean of tracked joints over all sensors at 30 Hz ticks.
    def cat(sid, f):
        return np.concatenate([f(c.sensors[sid]) for c in chunks])

    truth_t = np.concatenate([c.truth_t_ns for c in chunks])
    truth_x = np.concatenate([c.truth_positions[:, person] for c in chunks])
    ticks = truth_t[::4][1:-1]  # 30 Hz from the 120 Hz truth grid
    truth_ticks = truth_x[::4][1:-1]
    sum_x = np.zeros((len(ticks), JOINT_COUNT, 3))
    count = np.zeros((len(ticks), JOINT_COUNT))
    for sid in sids:
        t_f = cat(sid, lambda s: s.t_true_ns)
        if len(t_f) < 2:
            continue
        X = _world(spec, sid, cat(sid, lambda s: s.output.positions[:, person]))
        P, good, _ = _interpolate_tracked(
            ticks,
            t_f,
            X,
            cat(sid, lambda s: s.output.tracked[:, person]),
            cat(sid, lambda s: s.output.tracking_ids[:, person]),
            cat(sid, lambda s: s.output.states[:, person]),
        )
        sum_x += P * good[..., None]
        count += good
    have = count > 0
    fused = sum_x / np.maximum(count, 1)[..., None]
    tracked_e = np.where(have, np.linalg.norm(fused - truth_ticks, axis=-1), np.nan)

    per_joint = {n: float(v * 100) for n, v in zip(JOINT_NAMES, single_e.mean(axis=0), strict=True)}
    tm_joint = np.nanmean(tracked_e, axis=0) * 100
    return {
        "rig": {
            "sensors": len(sids),
            "people": len(spec.people),
            "seed": spec.seed,
            "duration_s": float(len(truth_t) / spec.truth_hz),
            "motion": spec.people[person].motion if spec.people else None,
        },
        "single_kinect_mean_cm": float(single_e.mean() * 100),
        "single_kinect_sd_cm": float(single_e.std() * 100),
        "per_joint_cm": per_joint,
        "per_group_cm": {
            g: float(np.mean([per_joint[JOINT_NAMES[j]] for j in js]))
            for g, js in JOINT_GROUPS.items()
        },
        "per_sensor": per_sensor,
        "tracked_mean_cm": float(np.nanmean(tracked_e) * 100),
        "tracked_per_group_cm": {
            g: float(np.nanmean(tm_joint[list(js)])) for g, js in JOINT_GROUPS.items()
        },
        "tracked_coverage": float(have.mean()),
        "spine_cm": float(
            np.mean([per_joint["SpineMid"], per_joint["SpineBase"], per_joint["SpineShoulder"]])
        ),
        "right_wrist_cm": per_joint[JOINT_NAMES[J.WristRight]],
        "paper": PAPER,
    }


def format_report(r: dict) -> str:
    """The report as a text table beside the paper's figures."""
    p = r["paper"]
    lines = [
        f"Simulated rig: {r['rig']['sensors']} sensors, {r['rig']['people']} person, "
        f"{r['rig']['duration_s']:.0f} s of {r['rig']['motion']} movement, seed {r['rig']['seed']}",
        "",
        f"{'figure':34s} {'sim':>8s} {'paper':>8s}",
        f"{'single Kinect, mean joint error':34s} {r['single_kinect_mean_cm']:8.2f} "
        f"{p['single_kinect_mean_cm']:8.2f}",
        f"{'single Kinect, spine joints':34s} {r['spine_cm']:8.2f} {p['spine_cm']:8.2f}",
        f"{'single Kinect, right wrist':34s} {r['right_wrist_cm']:8.2f} {p['right_wrist_cm']:8.2f}",
        f"{'mean of tracked joints (4 sensors)':34s} {r['tracked_mean_cm']:8.2f} "
        f"{p['tracked_mean_cm']:8.2f}",
        "",
        f"{'joint group':16s} {'single':>8s} {'tracked':>8s} {'paper tracked':>14s}",
    ]
    for g in JOINT_GROUPS:
        lines.append(
            f"{g:16s} {r['per_group_cm'][g]:8.2f} {r['tracked_per_group_cm'][g]:8.2f} "
            f"{p['tracked_per_group_cm'][g]:14.2f}"
        )
    lines += ["", f"{'joint':16s} {'single (cm)':>12s}"]
    lines += [f"{n:16s} {v:12.2f}" for n, v in r["per_joint_cm"].items()]
    return "\n".join(lines)


def plot_per_joint(r: dict, path: Path) -> None:
    """A PNG bar chart of the single-Kinect error per joint."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names, values = list(r["per_joint_cm"]), list(r["per_joint_cm"].values())
    fig, ax = plt.subplots(figsize=(11, 4.2), dpi=110)
    ax.bar(range(len(names)), values, color="#4a7ab5")
    ax.axhline(
        r["single_kinect_mean_cm"],
        color="#c0392b",
        lw=1.2,
        label=f"sim mean {r['single_kinect_mean_cm']:.1f} cm",
    )
    ax.axhline(
        r["paper"]["single_kinect_mean_cm"],
        color="#555",
        lw=1.0,
        ls="--",
        label=f"paper mean {r['paper']['single_kinect_mean_cm']:.0f} cm",
    )
    ax.set_xticks(range(len(names)), names, rotation=60, ha="right", fontsize=8)
    ax.set_ylabel("mean error (cm)")
    ax.set_title("Simulated single Kinect v2, natural movement: mean error per joint")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
