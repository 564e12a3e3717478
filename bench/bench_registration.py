"""Registrar core: per-frame cost of add_frame, and the periodic solve against cloud size.

Run: python bench/bench_registration.py [--seconds S] [--sizes N,N,...] [--rounds N] [--seed N]
                                        [--quick] [--json PATH] [--png PATH]

Data: the simulated default rig (``default_rig``: 4 sensors on a 3 m circle, 1 person, natural
movement), stepped with ``RigSimulator`` for --seconds, every body frame rated as the services
rate it (``rate_frame`` with one ``HeuristicsTracker`` and ``load_default_model()``), in arrival
order and stamped with the true capture time (as ``fusionkit.evaluation.registration`` does). The
rated frames are generated once, before anything is timed.

Figures printed (and written to --json / --png):

1. Per-frame cost of ``Registrar.add_frame`` (interpolation of the bracketing frames, the
   relative-skeleton filter with its mirror check, and the cloud insert, for every sensor pair
   the frame closes), default ``RegistrarSettings`` (main sensor kinect-0), over the whole
   stream, the registrar solving every ``solve_interval_s`` of stream time as the service does
   (the solves are not in the per-frame figure). Mean / p50 / p99 / max us per frame, all frames
   and split into "not all registered" and "all registered" (after the first solve that left
   every sensor registered: matching by position and the stale watch then run too), beside a
   same-run floor: one bare ``fusionkit.geometry.kabsch`` on 24 bone vectors (real bones of two
   sensors' skeletons, weights from ``bone_weights``), timed alternately with the frames (which
   of the two goes first alternates too). Also the comparisons per frame (``PairStats``) and the
   solves of that run (cloud sizes under the default per-cell bound, ms per solve).

2. ``Registrar.solve`` against cloud size. Per size N: a registrar with
   ``RegistrarSettings(cloud_capacity=N, cloud_per_cell=unbounded)`` learns the sensors from the
   stream's first frames (``add_frame``), then every pair's cloud is filled to exactly N with the
   pairs that pair accepted over the whole stream (recorded beforehand by a second registrar fed
   every frame of part 1 with an unbounded cloud), in time order, cycled with the times shifted
   by the stream's length when the stream gave fewer than N (the slowest pair, two sensors that
   face each other, accepts fewest). Two untimed solves (the first has no initial transform;
   the second settles the pairs), then --rounds timed solves, each after one more stream second
   of that pair's samples has gone in (the cloud at capacity, its oldest pairs replaced). ms
   per solve of the 6 pairs (4 sensors) and per pair (/ 6), against a bare weighted ``kabsch``
   over the same N points (the pairs' clouds, alternating with ``solve_pair``), their ratio;
   ``solve_pair`` alone per cloud (as ``solve`` calls it: the prior depth bias, the pair's last
   solution as the initial transform) and the rest of ``solve`` (its median minus the sum of the
   six pairs' ``solve_pair`` medians: inlier links, chaining, joint refinement).

The machine load (os.getloadavg, and the CPU other processes used during each part, from
/proc/stat) is recorded: other agents run tests and training on these 2 cores, so read the
same-run ratios. Progress goes to stderr. --quick: a short smoke run, outputs in the temp dir.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import itertools
import json
import os
import platform
import sys
import tempfile
import time
from array import array
from pathlib import Path

import numpy as np
from benchutil import cpu_s, progress, system_busy_s, versions

from fusionkit.errormodel.rating import load_default_model
from fusionkit.evaluation.registration import rated_arrivals
from fusionkit.frames import body_arrays
from fusionkit.geometry import kabsch
from fusionkit.registration import relative as relative_module
from fusionkit.registration.registrar import Registrar, RegistrarSettings
from fusionkit.registration.relative import BONE_CHILDREN, bone_weights
from fusionkit.registration.solve import solve_pair
from fusionkit.sim.rig import default_rig
from fusionkit.skeleton import PARENTS

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_JSON = ROOT / "docs" / "bench-registration.json"
DEFAULT_PNG = ROOT / "docs" / "img" / "bench-registration.png"

N_SENSORS = 4
N_PEOPLE = 1
FPS = 30
MAIN = "kinect-0"
SIZES = (1_000, 2_000, 5_000, 10_000, 20_000, 40_000)
#: cloud_per_cell for part 2 and the recording registrar: no per-cell bound.
UNBOUNDED = 10**9
#: Capacity of the recording registrar's clouds (a 60 s walk gives at most ~35k per pair).
RECORD_CAPACITY = 200_000
#: Stream frames part 2's registrars see through add_frame (sensors and pairs created).
SEED_FRAMES = 2 * N_SENSORS * FPS
WARMUP_SOLVES = 2
#: The bone vectors (24) as the relative-skeleton filter builds them.
_BONE_PARENTS = PARENTS[BONE_CHILDREN]


class _LoadMeter:
    """CPU used by other processes over an interval, in cores (from /proc/stat)."""

    def __enter__(self) -> _LoadMeter:
        self.t0, self.busy0, self.cpu0 = time.monotonic(), system_busy_s(), cpu_s()
        self.load_before = os.getloadavg()
        return self

    def __exit__(self, *exc) -> None:
        wall = time.monotonic() - self.t0
        busy, ours = system_busy_s() - self.busy0, cpu_s() - self.cpu0
        self.result = {
            "wall_s": round(wall, 2),
            "loadavg_before": [round(x, 2) for x in self.load_before],
            "loadavg_after": [round(x, 2) for x in os.getloadavg()],
            "other_cores": round(max(busy - ours, 0.0) / wall, 3) if wall > 0 else None,
            "bench_cores": round(ours / wall, 3) if wall > 0 else None,
        }


def _pct(values, q: float) -> float:
    v = np.asarray(values, dtype=np.float64)
    return float(np.percentile(v, q)) if v.size else float("nan")


def _stats(values_ns, unit: float, suffix: str) -> dict:
    v = np.asarray(values_ns, dtype=np.float64) / unit
    nan = float("nan")
    return {
        "n": int(v.size),
        f"mean_{suffix}": float(v.mean()) if v.size else nan,
        f"p50_{suffix}": _pct(v, 50),
        f"p99_{suffix}": _pct(v, 99),
        f"max_{suffix}": float(v.max()) if v.size else nan,
    }


def _stats_us(values_ns) -> dict:
    return _stats(values_ns, 1e3, "us")


def _stats_ms(values_ns) -> dict:
    return _stats(values_ns, 1e6, "ms")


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


def _clouds(reg: Registrar) -> dict:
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
    add, solve, due = reg.add_frame, reg.solve, reg.due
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
        if due(t) and t - t0 >= settings.solve_interval_s * 1e9:
            sizes = [len(c) for c in _clouds(reg).values()]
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
        "kabsch_24_bones": _stats_us(tk),
        "add_frame": {
            "all": _stats_us(tf),
            "not_all_registered": _stats_us(tf[~regm]),
            "all_registered": _stats_us(tf[regm]),
            "without_body": _stats_us(tf[nb == 0]),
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
            "ms_p50": _pct([s["ms"] for s in solves], 50),
            "ms_max": max((s["ms"] for s in solves), default=float("nan")),
            "last_ms_p50": _pct([s["ms"] for s in last], 50),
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
    for key, cloud in _clouds(rec).items():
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


# ============================================================================ 2. solve


class _Feeder:
    """A pair's recorded chunks, cycled; each cycle shifted by the stream's span in time."""

    def __init__(self, chunks: list[tuple], span_ns: int):
        self.chunks, self.span_ns = chunks, span_ns
        self.k = 0
        self.per_s = len(chunks) / (span_ns / 1e9)  # chunks per stream second
        self.t_ns = 0

    def feed(self, cloud, *, points: int | None = None, chunks: int | None = None) -> None:
        """Add chunks to ``cloud`` until ``points`` pairs have gone in, or ``chunks`` chunks."""
        done = n = 0
        while (points is not None and done < points) or (chunks is not None and n < chunks):
            cyc, i = divmod(self.k, len(self.chunks))
            P, Q, w, j, t = self.chunks[i]
            self.t_ns = t + cyc * self.span_ns
            cloud.add(P, Q, w, j, self.t_ns)
            self.k += 1
            done += len(P)
            n += 1


def _now(feeders: dict) -> int:
    """The stream time of the newest samples fed."""
    return max(f.t_ns for f in feeders.values())


def run_solves(stream: list[tuple], samples: dict, sizes, rounds: int) -> dict:
    """Part 2: per cloud size, Registrar.solve of the 6 pairs, solve_pair and bare kabsch."""
    span_ns = stream[-1][1] - stream[0][1] + round(1e9 / FPS)
    clock = time.perf_counter_ns
    out = {}
    for n in sizes:
        reg = Registrar(
            RegistrarSettings(main_sensor=MAIN, cloud_capacity=n, cloud_per_cell=UNBOUNDED)
        )
        for args in stream[:SEED_FRAMES]:
            reg.add_frame(*args)
        for a, b in samples:  # a pair the first frames did not compare (pair_stats makes it)
            reg.pair_stats(a, b)
        clouds = _clouds(reg)
        feeders = {key: _Feeder(samples[key], span_ns) for key in clouds}
        unique = {key: int(sum(len(c[0]) for c in samples[key])) for key in clouds}
        for key, cloud in clouds.items():
            cloud.clear()
            feeders[key].feed(cloud, points=n)
            assert len(cloud) == n, (key, len(cloud), n)

        for _ in range(WARMUP_SOLVES):
            for key, cloud in clouds.items():
                feeders[key].feed(cloud, chunks=max(round(feeders[key].per_s), 1))
            reg.solve(_now(feeders))
        # Timed: the service's solve, alternating with the what-if without joint refinement.
        base = reg.settings
        variants = {True: base, False: dataclasses.replace(base, joint_refinement=False)}
        t_solve, t_norefine = array("q"), array("q")
        for r in range(rounds):
            for refine in (True, False) if r % 2 == 0 else (False, True):
                for key, cloud in clouds.items():
                    feeders[key].feed(cloud, chunks=max(round(feeders[key].per_s), 1))
                reg.settings = variants[refine]
                t = _now(feeders)
                a = clock()
                reg.solve(t)
                (t_solve if refine else t_norefine).append(clock() - a)
        reg.settings = base
        # solve_pair alone on each final cloud, alternating with a bare kabsch on the same points
        prior = tuple(reg.settings.depth_bias_prior_m)
        per_pair, t_sp_all, t_k_all = {}, array("q"), array("q")
        for (pa, pb), cloud in clouds.items():
            P, Q, w, j = cloud.arrays()
            times = cloud.times()
            sol = reg.pair_solution(pa, pb)
            initial = sol.transform if sol is not None else None
            t_sp, t_k = array("q"), array("q")
            for r in range(rounds):
                order = (0, 1) if r % 2 == 0 else (1, 0)
                for which in order:
                    a = clock()
                    if which == 0:
                        solve_pair(
                            P,
                            Q,
                            w,
                            j,
                            initial=initial,
                            source=pb,
                            target=pa,
                            depth_bias=prior,
                            t_ns=times,
                        )
                        t_sp.append(clock() - a)
                    else:
                        kabsch(P, Q, w)
                        t_k.append(clock() - a)
            t_sp_all.extend(t_sp)
            t_k_all.extend(t_k)
            per_pair[f"{pa}|{pb}"] = {
                "unique_samples": unique[(pa, pb)],
                "solve_pair_ms_p50": float(np.median(t_sp)) / 1e6,
                "kabsch_ms_p50": float(np.median(t_k)) / 1e6,
                "inliers": sol.inliers if sol is not None else None,
                "rms_cm": round(sol.rms_m * 100, 3) if sol is not None else None,
            }
        solve_st, norefine = _stats_ms(t_solve), _stats_ms(t_norefine)
        sp, kb = _stats_ms(t_sp_all), _stats_ms(t_k_all)
        n_pairs = len(clouds)
        sum_sp = sum(d["solve_pair_ms_p50"] for d in per_pair.values())
        regs = reg.registrations()
        out[str(n)] = {
            "cloud": n,
            "pairs": n_pairs,
            "points_total": n * n_pairs,
            # private: whether each pair is settled (no public accessor)
            "registered_pairs": sum(reg._pairs[k].registered for k in clouds),
            "registered_sensors": sum(r.status == "registered" for r in regs.values()),
            "solve": solve_st,
            "solve_per_pair_ms_p50": solve_st["p50_ms"] / n_pairs,
            "solve_without_joint_refinement": norefine,
            "joint_refinement_ms_p50": solve_st["p50_ms"] - norefine["p50_ms"],
            "kabsch": kb,
            "ratio_per_pair_p50": solve_st["p50_ms"] / n_pairs / kb["p50_ms"],
            "solve_pair": sp,
            "solve_pair_ratio_p50": sp["p50_ms"] / kb["p50_ms"],
            "sum_solve_pair_ms_p50": sum_sp,
            "rest_ms_p50": solve_st["p50_ms"] - sum_sp,
            "frames_waiting_p50": solve_st["p50_ms"] / 1e3 * N_SENSORS * FPS,
            "frames_waiting_max": solve_st["max_ms"] / 1e3 * N_SENSORS * FPS,
            "min_unique_share": min(min(unique[k], n) / n for k in clouds),
            "per_pair": per_pair,
        }
        d = out[str(n)]
        progress(
            f"  {n:>6} pairs/pair: solve p50 {solve_st['p50_ms']:.1f} ms "
            f"({d['registered_pairs']}/{n_pairs} pairs registered), solve_pair p50 "
            f"{sp['p50_ms']:.2f} ms, kabsch p50 {kb['p50_ms']:.3f} ms"
        )
    return out


# ============================================================================ report


def print_report(res: dict) -> None:
    c = res["config"]
    fr = res["frames"]
    print(
        f"Registrar core on the simulated default rig ({c['sensors']} sensors, {c['people']} "
        f"person, natural movement, seed {c['seed']}), {c['seconds']:g} s: {fr['frames']} rated "
        "frames, generated before timing"
    )
    print()
    print(
        "1. Registrar.add_frame per frame (default settings; solves every "
        f"{c['solve_interval_s']:g} s of stream time, not counted here), us, beside one bare "
        "weighted kabsch on 24 bone vectors timed alternately in the same run:"
    )
    print("                                    frames     mean      p50      p99      max")
    rows = [("kabsch, 24 bone vectors (floor)", fr["kabsch_24_bones"])]
    af = fr["add_frame"]
    rows += [
        ("add_frame, all frames", af["all"]),
        ("  while not all registered", af["not_all_registered"]),
        ("  once all registered", af["all_registered"]),
        ("  frames without a body", af["without_body"]),
    ]
    for label, d in rows:
        print(
            f"  {label:<32} {d['n']:7d} {d['mean_us']:8.1f} {d['p50_us']:8.1f} "
            f"{d['p99_us']:8.1f} {d['max_us']:8.1f}"
        )
    at = fr["all_registered_at_s"]
    print(
        f"  ratio add_frame / kabsch: mean {fr['ratio_mean']:.1f} x, p50 {fr['ratio_p50']:.1f} x; "
        f"{fr['comparisons_per_frame']:.2f} skeleton comparisons per frame "
        f"({fr['recording_kabsch_per_comparison']:.1f} kabsch calls each in the filter and the "
        "mirror check, counted on the recording registrar); all sensors registered at "
        f"{'never' if at is None else f'{at:.1f} s'}"
    )
    print(
        f"  ({N_SENSORS} sensors x {FPS} fps cost {fr['core_share_4x30fps'] * 100:.1f} % of a core "
        "in add_frame alone)"
    )
    s = fr["solves"]
    print(
        f"  that run's own solves (default clouds: per cell {c['default_per_cell']}, capacity "
        f"{c['default_capacity']}): {s['n']} solves, p50 {s['ms_p50']:.1f} ms, max "
        f"{s['ms_max']:.1f} ms; last sixth p50 {s['last_ms_p50']:.1f} ms with clouds of "
        f"{s['last_cloud_min']}-{s['last_cloud_max']} pairs"
    )
    print()
    print(
        "2. Registrar.solve against cloud size (cloud_capacity = N, cloud_per_cell unbounded; "
        f"{WARMUP_SOLVES} untimed solves, then {c['rounds']} timed, each after 1 stream-second "
        "more of samples), ms:"
    )
    print(
        "                  ------- Registrar.solve, 6 pairs -------  bare kabsch  "
        "-- solve_pair --    sum of  --- joint refinement ---  frames"
    )
    print(
        "  pairs/pair reg.    p50      max  per pair  / kabsch     N points     "
        "p50  / kabsch  solve_pair  solve without  its share  waiting"
    )
    for d in res["solve"].values():
        sv, nr = d["solve"], d["solve_without_joint_refinement"]
        print(
            f"  {d['cloud']:>10} {d['registered_pairs']}/{d['pairs']} {sv['p50_ms']:8.1f} "
            f"{sv['max_ms']:8.1f} {d['solve_per_pair_ms_p50']:9.2f} "
            f"{d['ratio_per_pair_p50']:8.1f} x {d['kabsch']['p50_ms']:11.3f} "
            f"{d['solve_pair']['p50_ms']:7.2f} "
            f"{d['solve_pair_ratio_p50']:7.1f} x {d['sum_solve_pair_ms_p50']:10.1f} "
            f"{nr['p50_ms']:14.1f} {d['joint_refinement_ms_p50'] / sv['p50_ms'] * 100:9.0f} % "
            f"{d['frames_waiting_p50']:7.1f}"
        )
    print(
        "  (reg. = pairs registered at the timed solves: joint refinement runs over these; "
        "per pair = solve p50 / 6, against one bare kabsch over N points; solve without = the "
        "same registrar solving with joint_refinement=False, alternating with the timed solves; "
        "its share = (solve - solve without) / solve; sum of solve_pair = the 6 pairs' medians; "
        f"frames waiting = {N_SENSORS} sensors x {FPS} fps frames that arrive during a p50 solve)"
    )
    shares = ", ".join(f"{d['cloud']} {d['min_unique_share']:.2f}" for d in res["solve"].values())
    print(f"  (smallest share of distinct samples in a pair's cloud, by size: {shares})")
    ld = res["load"]
    print()
    print(
        f"Load average (1/5/15 min) before {ld['loadavg_start']}, after {ld['loadavg_end']}; "
        f"CPU of other processes: frames {ld['frames']['other_cores']} cores, solves "
        f"{ld['solves']['other_cores']} (of {os.cpu_count()})"
    )


def plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.8))
    fr = res["frames"]
    af, kb = fr["add_frame"], fr["kabsch_24_bones"]
    rows = [
        ("kabsch\n24 bones", kb, "#9ecae1"),
        ("add_frame\nall", af["all"], "#fd8d3c"),
        ("add_frame\nnot all reg.", af["not_all_registered"], "#fdae6b"),
        ("add_frame\nall registered", af["all_registered"], "#e6550d"),
    ]
    x = np.arange(len(rows))
    for j, (q, hatch) in enumerate((("mean", ""), ("p50", ""), ("p99", "//"))):
        vals = [d[f"{q}_us"] / 1e3 for _, d, _ in rows]
        pos = x + (j - 1) * 0.26
        ax1.bar(pos, vals, 0.26, color=[c for *_, c in rows], hatch=hatch, edgecolor="k", lw=0.4)
        for px, v in zip(pos, vals, strict=True):
            ax1.text(px, v, f"{v:.2f}", ha="center", va="bottom", fontsize=6)
    ax1.set_yscale("log")
    ax1.set_xticks(x, [r[0] for r in rows], fontsize=8)
    ax1.set_ylabel("ms per call (log); bars: mean, p50, p99 (hatched)")
    ax1.set_title(
        f"1. Registrar.add_frame, 4 sensors, 1 person: {fr['ratio_mean']:.0f} x one kabsch (mean)",
        fontsize=9,
    )
    sv = list(res["solve"].values())
    n = np.array([d["cloud"] for d in sv])
    lines = (
        ("Registrar.solve, 6 pairs (p50)", [d["solve"]["p50_ms"] for d in sv], "#e6550d", "o-"),
        ("solve / 6 (per pair)", [d["solve_per_pair_ms_p50"] for d in sv], "#fdae6b", "o--"),
        (
            "solve without joint refinement (p50)",
            [d["solve_without_joint_refinement"]["p50_ms"] for d in sv],
            "#756bb1",
            "d:",
        ),
        ("solve_pair alone (p50)", [d["solve_pair"]["p50_ms"] for d in sv], "#31a354", "s-"),
        ("bare kabsch, N points (p50)", [d["kabsch"]["p50_ms"] for d in sv], "#3182bd", "^-"),
    )
    for label, vals, color, style in lines:
        ax2.plot(n, vals, style, color=color, label=label, ms=4)
    ax2.plot(n, [d["solve"]["max_ms"] for d in sv], "x", color="#e6550d", label="solve max")
    period = 1e3 / (N_SENSORS * FPS)
    ax2.axhline(period, color="grey", ls="dotted", lw=1)
    ax2.text(n[0], period, f" {period:.1f} ms: a frame of 4 x 30 fps", fontsize=7, va="bottom")
    ax2.set_xscale("log")
    ax2.set_yscale("log")
    ax2.set_xlabel("pairs in each pair's cloud (N)")
    ax2.set_ylabel("ms (log)")
    ax2.set_title("2. The periodic solve against cloud size (4 sensors, 6 pairs)", fontsize=9)
    ax2.legend(fontsize=7)
    fig.suptitle(
        f"FusionKit registrar core, {res['date'][:10]}, load {res['load']['loadavg_start'][0]:.1f}",
        fontsize=9,
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _sizes(text: str) -> tuple[int, ...]:
    try:
        sizes = tuple(int(float(s)) for s in text.split(",") if s.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected sizes like 1000,5000, got {text!r}") from None
    if not sizes or min(sizes) < 300:
        raise argparse.ArgumentTypeError("sizes must be >= 300 (min_samples, before a first solve)")
    return sizes


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, help="simulated seconds of the stream (60)")
    parser.add_argument(
        "--sizes", type=_sizes, help=f"cloud sizes, pairs per pair ({','.join(map(str, SIZES))})"
    )
    parser.add_argument("--rounds", type=int, help="timed solves per size (8)")
    parser.add_argument("--seed", type=int, default=0, help="rig seed (0)")
    parser.add_argument("--quick", action="store_true", help="smoke run, outputs in the temp dir")
    parser.add_argument("--json", type=Path, help=f"result file ({DEFAULT_JSON.relative_to(ROOT)})")
    parser.add_argument("--png", type=Path, help=f"chart ({DEFAULT_PNG.relative_to(ROOT)})")
    args = parser.parse_args(argv)
    quick = args.quick
    tmp = Path(tempfile.gettempdir())
    json_path = args.json or (tmp / "bench-registration-quick.json" if quick else DEFAULT_JSON)
    png_path = args.png or (tmp / "bench-registration-quick.png" if quick else DEFAULT_PNG)
    seconds = args.seconds or (8.0 if quick else 60.0)
    sizes = args.sizes or ((1_000, 2_000) if quick else SIZES)
    rounds = args.rounds or (2 if quick else 8)

    load_start = os.getloadavg()
    progress(f"load average {load_start}; simulating and rating {seconds:g} s of the default rig")
    t0 = time.monotonic()
    stream = rated_stream(seconds, args.seed)
    pool = bone_pool(stream, 256)
    gen_s = time.monotonic() - t0
    progress(f"{len(stream)} rated frames in {gen_s:.1f} s; 1. add_frame per frame")
    with _LoadMeter() as lm_fr:
        frames, samples = run_frames(stream, pool)
    progress(
        f"   add_frame mean {frames['add_frame']['all']['mean_us']:.0f} us, kabsch mean "
        f"{frames['kabsch_24_bones']['mean_us']:.0f} us; 2. solve at {len(sizes)} cloud sizes"
    )
    with _LoadMeter() as lm_sv:
        solves = run_solves(stream, samples, sizes, rounds)
    load_end = os.getloadavg()
    defaults = RegistrarSettings()

    res = {
        "benchmark": "bench/bench_registration.py",
        "command": "python bench/bench_registration.py" + "".join(f" {a}" for a in sys.argv[1:]),
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
        },
        "versions": versions("numpy", "scipy", "onnxruntime"),
        "config": {
            "quick": quick,
            "seconds": seconds,
            "seed": args.seed,
            "sensors": N_SENSORS,
            "people": N_PEOPLE,
            "fps": FPS,
            "main_sensor": MAIN,
            "sizes": list(sizes),
            "rounds": rounds,
            "warmup_solves": WARMUP_SOLVES,
            "seed_frames": SEED_FRAMES,
            "solve_interval_s": defaults.solve_interval_s,
            "default_per_cell": defaults.cloud_per_cell,
            "default_capacity": defaults.cloud_capacity,
            "generate_s": round(gen_s, 2),
        },
        "load": {
            "loadavg_start": [round(x, 2) for x in load_start],
            "loadavg_end": [round(x, 2) for x in load_end],
            "frames": lm_fr.result,
            "solves": lm_sv.result,
        },
        "frames": frames,
        "solve": solves,
    }
    print_report(res)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(res, indent=1, default=float) + "\n")
    plot(res, png_path)
    progress(f"wrote {json_path} and {png_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
