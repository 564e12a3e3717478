"""How ``fusionkit eval --online`` scores a run and compares the two: per-frame errors of the
user nearest the truth -> :func:`~fusionkit.evaluation.fusion.summarise`, the standard error of
the mean from :data:`BLOCK_S` blocks, and the verdict of :data:`RULE`."""

from __future__ import annotations

import math
import warnings

import numpy as np

from fusionkit.evaluation.fusion import nearest_user, summarise, table1_joints
from fusionkit.evaluation.registration import transform_error, true_sensor2main
from fusionkit.fusion.fuser import InputTiming
from fusionkit.geometry import RigidTransform
from fusionkit.sim.rig import RigSpec
from fusionkit.skeleton import JOINT_COUNT

__all__ = [
    "BLOCK_S",
    "REGISTRATION_ALLOWANCE_CM",
    "RULE",
    "REAL_TIME_RULE",
    "input_timing_report",
    "real_time",
    "verdict",
]

#: Added to the noise bound: the live registration is not the offline one (another solve
#: schedule, refined while the window runs), which moves the fused joints by a few mm.
REGISTRATION_ALLOWANCE_CM = 0.3
#: Block length (s) for the standard error of a mean of autocorrelated per-frame errors.
BLOCK_S = 1.0
RULE = (
    "agrees when |online.mean_cm - offline.mean_cm| <= 2 * sqrt(SE_online^2 + SE_offline^2) "
    f"+ {REGISTRATION_ALLOWANCE_CM} cm, where SE is the standard error of the mean of per-frame "
    f"mean errors (Table 1 joints) estimated from {BLOCK_S:g} s blocks: "
    "SD(block means) / sqrt(blocks)"
)


def _nearest_user_errors(users: list[np.ndarray], truth: np.ndarray) -> np.ndarray | None:
    """Per-joint errors (25,) cm of the user nearest the truth (as run_config picks it)."""
    return nearest_user(users, truth)[1] if users else None


def _block_se(t_ns: np.ndarray, E: np.ndarray, t0_ns: int) -> tuple[float, int]:
    """(standard error of the mean of per-frame mean errors from BLOCK_S blocks, blocks)."""
    with warnings.catch_warnings():  # a frame without any Table 1 joint: NaN, left out
        warnings.simplefilter("ignore", RuntimeWarning)
        per_frame = np.nanmean(E[:, table1_joints()], axis=1)
    ok = np.isfinite(per_frame)
    block = ((t_ns[ok] - t0_ns) // int(BLOCK_S * 1e9)).astype(np.int64)
    means = [per_frame[ok][block == b].mean() for b in np.unique(block)]
    if len(means) < 2:
        return float("nan"), len(means)
    return float(np.std(means, ddof=1) / math.sqrt(len(means))), len(means)


def _scored(t_ns: list[int], errs: list[np.ndarray], total: int, t0_ns: int) -> dict | None:
    E = np.array(errs, dtype=np.float64).reshape(-1, JOINT_COUNT)
    s = summarise(E, len(E) / max(total, 1))
    if s is None:
        return None
    s["se_cm"], s["blocks"] = _block_se(np.asarray(t_ns, dtype=np.int64), E, t0_ns)
    s["frames"], s["frames_scored"] = total, len(E)
    return s


def _registration_errors(
    rig: RigSpec, regs: dict[str, RigidTransform]
) -> dict[str, dict[str, float]]:
    main = rig.sensors[0].sensor_id
    out = {}
    for s, t in sorted(regs.items()):
        rot, trans = transform_error(t, true_sensor2main(rig, s, main))
        out[s] = {"rotation_error_deg": round(rot, 4), "translation_error_cm": round(trans, 3)}
    return out


#: Shares of the window's work the live mesh may lose to a lack of CPU and still be compared.
MAX_STALE_SHARE = 0.01
MAX_MISSED_TICK_SHARE = 0.02
#: How much later (mean ms read ahead of the newest frame) the live fuser's inputs may be than
#: the offline run's, whose frames arrive the instant they are captured: the hops of an idle
#: mesh (rating, two Zenoh puts) take a few ms.
MAX_EXTRA_READ_AHEAD_MS = 10.0
REAL_TIME_RULE = (
    f"the live mesh kept real time in the window when kinect-capture skipped at most "
    f"{100 * MAX_STALE_SHARE:g} % of its frames as too late, the fuser missed at most "
    f"{100 * MAX_MISSED_TICK_SHARE:g} % of its ticks, its inputs were read at most "
    f"{MAX_EXTRA_READ_AHEAD_MS:g} ms further ahead of the sensors' newest frames on average "
    f"than offline (a pipeline later than the delay makes the fuser extrapolate) and no service "
    f"dropped a frame from a full buffer; otherwise the machine was too busy for the live side "
    f"to be compared"
)


def input_timing_report(timing: InputTiming) -> dict:
    """The fuser's :class:`~fusionkit.fusion.fuser.InputTiming` over a window, as reported."""
    n = max(timing.samples, 1)
    return {
        "samples": timing.samples,
        "extrapolated_share": round(timing.extrapolated / n, 4),
        "past_cap_share": round(timing.past_cap / n, 4),
        "mean_read_ahead_ms": round(timing.mean_ahead_ms(), 2),
    }


def real_time(
    before: dict[str, dict[str, int]],
    after: dict[str, dict[str, int]],
    offline_timing: dict | None = None,
) -> dict:
    """Whether the live mesh kept real time between two snapshots of every service's counters
    (the window's start and end), by :data:`REAL_TIME_RULE`: what it lost to a lack of CPU.
    offline_timing: the offline run's :func:`input_timing_report` over the same window (the
    reference for how late the inputs may be); without it the inputs' lateness is reported
    but not judged."""

    def delta(service: str, name: str) -> int:
        return int(after.get(service, {}).get(name, 0)) - int(before.get(service, {}).get(name, 0))

    stale, sent = delta("kinect-capture", "frames_stale"), delta("kinect-capture", "frames_out")
    missed, ticks = delta("fuser", "ticks_missed"), delta("fuser", "frames_out")
    dropped = {s: delta(s, "dropped") for s in sorted(after) if delta(s, "dropped")}
    stale_share = stale / max(stale + sent, 1)
    missed_share = missed / max(missed + ticks, 1)
    live_timing = input_timing_report(
        InputTiming(
            delta("fuser", "samples_read"),
            delta("fuser", "samples_extrapolated"),
            delta("fuser", "extrapolated_us"),
            delta("fuser", "samples_past_cap"),
        )
    )
    late_ms = (
        live_timing["mean_read_ahead_ms"] - (offline_timing or live_timing)["mean_read_ahead_ms"]
    )
    kept = (
        stale_share <= MAX_STALE_SHARE
        and missed_share <= MAX_MISSED_TICK_SHARE
        and late_ms <= MAX_EXTRA_READ_AHEAD_MS
    )
    return {
        # no tick counted in the window means the snapshots are not the window's: not kept
        "kept_real_time": bool(kept and not dropped and ticks > 0),
        "frames_sent": sent,
        "ticks": ticks,
        "frames_stale": stale,
        "stale_share": round(stale_share, 4),
        "ticks_missed": missed,
        "missed_tick_share": round(missed_share, 4),
        "input_timing": live_timing,
        "read_ahead_beyond_offline_ms": round(late_ms, 2),
        "dropped": dropped,
        "rule": REAL_TIME_RULE,
    }


def verdict(online: dict | None, offline: dict | None) -> dict:
    """The comparison of the two means by :data:`RULE`."""
    on = (online or {}).get("mean_cm", float("nan"))
    off = (offline or {}).get("mean_cm", float("nan"))
    se = math.hypot(
        (online or {}).get("se_cm", float("nan")), (offline or {}).get("se_cm", float("nan"))
    )
    tol = 2 * se + REGISTRATION_ALLOWANCE_CM
    diff = on - off
    ok = all(math.isfinite(x) for x in (on, off, tol)) and abs(diff) <= tol
    return {
        "difference_cm": diff,
        "abs_difference_cm": abs(diff),
        "relative_difference": diff / off if off else float("nan"),
        "se_difference_cm": se,
        "tolerance_cm": tol,
        "agrees": bool(ok),
        "rule": RULE,
    }
