"""bench_registration's inputs and part 1: the rated stream of the simulated default rig, the
bone-vector pool of the Kabsch floor, and ``Registrar.add_frame`` per frame (with the
registrar's own solves, and a recording registrar that keeps every sample each pair accepts,
for part 2). See ``bench_registration``'s docstring."""

from __future__ import annotations

import itertools
import time
from array import array

import numpy as np
from benchutil import pct, stats

from fusionkit.errormodel.rating import load_default_model
from fusionkit.evaluation.registration import rated_arrivals
from fusionkit.frames import body_arrays
from fusionkit.geometry import kabsch
from fusionkit.registration import relative as relative_module
from fusionkit.registration.registrar import Registrar, RegistrarSettings
from fusionkit.registration.relative import BONE_CHILDREN, bone_weights
from fusionkit.sim.rig import default_rig
from fusionkit.skeleton import PARENTS

N_SENSORS = 4
N_PEOPLE = 1
FPS = 30
MAIN = "kinect-0"
#: cloud_per_cell for part 2 and the recording registrar: no per-cell bound.
UNBOUNDED = 10**9
#: Capacity of the recording registrar's clouds (a 60 s walk gives at most ~35k per pair).
RECORD_CAPACITY = 200_000
#: The bone vectors (24) as the relative-skeleton filter builds them.
_BONE_PARENTS = PARENTS[BONE_CHILDREN]


def stats_us(values_ns) -> dict:
    """Count, mean, p50, p99, max of nanoseconds, in us."""
    return stats(values_ns, 1e3, "us")


def stats_ms(values_ns) -> dict:
    """Count, mean, p50, p99, max of nanoseconds, in ms."""
    return stats(values_ns, 1e6, "ms")


# ============================================================================ rated frames


def rated_stream(seconds: float, seed: int) -> list[tuple]:
    """``add_frame`` arguments (sensor, t_ns, ids, positions, states, errors_cm) of every body
    frame of the default rig, rated, in arrival order."""
    rig = default_rig(n_sensors=N_SENSORS, n_people=N_PEOPLE, seed=seed)
    out: list[tuple] = []
    for t_true, frame, errors in rated_arrivals(rig, seconds, load_default_model(), 10.0):
        out.append((frame.sensor_id, t_true, *body_arrays(frame)[:3], errors))
    return out


def bone_pool(stream: list[tuple], size: int) -> list[tuple]:
    """(p, q, w) of up to ``size`` comparisons: the 24 bone vectors of one sensor's skeleton and
    the next frame's of another sensor, weighted by ``bone_weights`` of their errors."""
    pool, last = [], None
    for sensor, _t, ids, pos, _states, err in stream:
        if len(ids) != 1:
            continue
        if last is not None and last[0] != sensor:
            p = last[1][BONE_CHILDREN] - last[1][_BONE_PARENTS]
            q = pos[0][BONE_CHILDREN] - pos[0][_BONE_PARENTS]
            pool.append((p, q, bone_weights(last[2], err[0])))
        last = (sensor, pos[0], err[0])
    step = max(len(pool) // size, 1)
    return pool[::step][:size]


# ============================================================================ private access


def pair_clouds(reg: Registrar) -> dict:
    """(a, b) -> the pair's ``PairCloud`` (the registrar keeps them in private ``_pairs``; no
    public accessor exists, so the benchmark reads it)."""
    return {key: pair.cloud for key, pair in sorted(reg._pairs.items())}


def _all_registered(reg: Registrar) -> bool:
    regs = reg.registrations()
    return len(regs) == N_SENSORS and all(r.status == "registered" for r in regs.values())


# ============================================================================ 1. add_frame


class _CountingKabsch:
    """``kabsch`` that counts its calls (put in the relative-skeleton filter's module only
    around the untimed recording registrar's frames)."""

    def __init__(self):
        self.calls = 0

    def __call__(self, *args, **kwargs):
        self.calls += 1
        return kabsch(*args, **kwargs)


def run_frames(stream: list[tuple], pool: list[tuple]) -> tuple[dict, dict]:
    """Part 1; also returns every pair's accepted samples (the recording registrar's clouds)."""
    settings = RegistrarSettings(main_sensor=MAIN)
    reg = Registrar(settings)
    rec = Registrar(
        RegistrarSettings(
            main_sensor=MAIN, cloud_capacity=RECORD_CAPACITY, cloud_per_cell=UNBOUNDED
        )
    )
    clock = time.perf_counter_ns
    add, solve, due = reg.add_frame, reg.solve, reg.solve_due
    t_frame, t_kabsch, registered, bodies = array("q"), array("q"), array("b"), array("b")
    solves = []
    all_reg, t_all_reg = False, None
    t0 = stream[0][1]
    counter = _CountingKabsch()
    for k, args in enumerate(stream):
        p, q, w = pool[k % len(pool)]
        if k % 2:
            a = clock()
            kabsch(p, q, w)
            b = clock()
            add(*args)
            c = clock()
            t_kabsch.append(b - a)
            t_frame.append(c - b)
        else:
            a = clock()
            add(*args)
            b = clock()
            kabsch(p, q, w)
            c = clock()
            t_frame.append(b - a)
            t_kabsch.append(c - b)
        registered.append(all_reg)
        bodies.append(len(args[2]))
        relative_module.kabsch = counter  # untimed: records what each pair accepts
        try:
            rec.add_frame(*args)
        finally:
            relative_module.kabsch = kabsch
        t = args[1]
        if due(t):  # the registrar's own solve schedule
            sizes = [len(c) for c in pair_clouds(reg).values()]
            s0 = clock()
            solve(t)
            s1 = clock()
            if not all_reg and _all_registered(reg):
                all_reg, t_all_reg = True, (t - t0) / 1e9
            solves.append(
                {
                    "t_s": round((t - t0) / 1e9, 3),
                    "ms": (s1 - s0) / 1e6,
                    "pairs": len(sizes),
                    "cloud_min": min(sizes, default=0),
                    "cloud_max": max(sizes, default=0),
                    "cloud_sum": sum(sizes),
                }
            )
    tf, tk = np.frombuffer(t_frame, dtype=np.int64), np.frombuffer(t_kabsch, dtype=np.int64)
    regm = np.frombuffer(registered, dtype=np.int8).astype(bool)
    nb = np.frombuffer(bodies, dtype=np.int8)
    sensors = reg.sensors
    stats = {f"{a}|{b}": vars(reg.pair_stats(a, b)) for a, b in itertools.combinations(sensors, 2)}
    compared = sum(s["compared"] for s in stats.values())
    rec_compared = sum(
        rec.pair_stats(a, b).compared for a, b in itertools.combinations(rec.sensors, 2)
    )
    last = solves[-max(len(solves) // 6, 1) :] if solves else []
    res = {
        "frames": len(stream),
        "kabsch_24_bones": stats_us(tk),
        "add_frame": {
            "all": stats_us(tf),
            "not_all_registered": stats_us(tf[~regm]),
            "all_registered": stats_us(tf[regm]),
            "without_body": stats_us(tf[nb == 0]),
        },
        "ratio_mean": float(tf.mean() / tk.mean()),
        "ratio_p50": float(np.median(tf) / np.median(tk)),
        "comparisons_per_frame": compared / len(stream),
        "recording_kabsch_per_frame": counter.calls / len(stream),
        "recording_kabsch_per_comparison": counter.calls / max(rec_compared, 1),
        "pair_stats": stats,
        "all_registered_at_s": t_all_reg,
        "core_share_4x30fps": float(tf.mean() / 1e9 * N_SENSORS * FPS),
        "solves": {
            "n": len(solves),
            "ms_p50": pct([s["ms"] for s in solves], 50),
            "ms_max": max((s["ms"] for s in solves), default=float("nan")),
            "last_ms_p50": pct([s["ms"] for s in last], 50),
            "last_cloud_min": last[-1]["cloud_min"] if last else 0,
            "last_cloud_max": last[-1]["cloud_max"] if last else 0,
            "runs": solves,
        },
        "final_status": {s: r.status for s, r in reg.registrations().items()},
    }
    return res, samples_by_pair(rec)


def samples_by_pair(rec: Registrar) -> dict:
    """(a, b) -> the pair's accepted samples as time-ordered chunks (one per frame compared):
    [(P, Q, w, joints, t_ns)], and the time they span (ns)."""
    out = {}
    for key, cloud in pair_clouds(rec).items():
        P, Q, w, j = cloud.arrays()
        t = cloud.times()
        order = np.argsort(t, kind="stable")
        P, Q, w, j, t = P[order], Q[order], w[order], j[order], t[order]
        cuts = np.flatnonzero(np.diff(t)) + 1
        chunks = [
            (P[lo:hi], Q[lo:hi], w[lo:hi], j[lo:hi], int(t[lo]))
            for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, len(t)], strict=True)
            if hi > lo
        ]
        out[key] = chunks
    return out
