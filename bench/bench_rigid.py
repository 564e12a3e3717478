"""Rigid bodies: RigidBodyTracker.solve per frame against the number of bodies, beside bare Kabsch.

Run: python bench/bench_rigid.py [--bodies N,N,...] [--frames N] [--strays N] [--seed N]
                                 [--quick] [--json PATH] [--png PATH]

Data (synthetic, generated before anything is timed): per body count B, B bodies of 4 and 5
markers (alternating) within +-0.2 m, each keeping every rule with a 1.5 cm margin
(``random_definition``: connections and triangles across bodies at least 1.5 cm apart, so
their connections may lie as close as the 1.5 cm threshold); the bodies on a grid 0.6 m
apart, each moving along its own slow circle (0.3 m/s) and turning (1 rad/s about its own
axis); ``--strays`` stray markers in the volume; every marker with 2 mm of noise per axis,
predicted errors 0.3-1 cm, the fused markers shuffled each frame with stable ids. Two cases:
every marker seen, and one marker of every body hidden (a different one each frame; n >= 4
keeps the body).

Timed per frame, in this thread's CPU time (``time.thread_time_ns``: on a machine shared
with other sessions the wall time mostly measures how long the scheduler kept us waiting; the
wall times, ``time.perf_counter_ns``, are in the JSON beside): one ``RigidBodyTracker.solve``
over all fused markers (identification of every body, claims, one weighted Kabsch each),
alternating with the floor, B bare ``fusionkit.geometry.kabsch`` calls on the bodies' true
correspondences (what the poses alone cost when nobody has to find the markers). Checked for
every frame: each body found, with its own markers only (identification), its position and
orientation error against the truth. Target: 10 bodies, every marker seen, under 2 ms of CPU
per frame (p99): a fuser ticking at 30 Hz spends at most 6 % of a core on it.
"""

from __future__ import annotations

import argparse
import os
import time

import benchutil
import numpy as np
from scipy.spatial.transform import Rotation

from fusionkit.geometry import kabsch, quat_to_matrix, rotation_angle_deg
from fusionkit.markers.rigid import RigidBodyTracker, random_definition

SCRIPT = "bench_rigid.py"
THRESHOLD_M = 0.015
NOISE_M = 0.002


def make_bodies(rng: np.random.Generator, n: int):
    bodies = []
    for k in range(n):
        bodies.append(
            random_definition(
                rng, f"body{k}", 4 + k % 2, size_m=0.2, others=bodies, margin_m=THRESHOLD_M
            )
        )
    return bodies


def frames(rng, bodies, count: int, strays: int, hide: bool):
    """[(ids, positions, errors, truth: [(R, t, rows of its markers in the frame, -1 hidden)])]"""
    cols = int(np.ceil(np.sqrt(len(bodies))))
    places = [np.array([0.6 * (k % cols), 0.6 * (k // cols), 2.5]) for k in range(len(bodies))]
    axes = Rotation.random(len(bodies), random_state=int(rng.integers(1 << 30))).as_rotvec()
    stray_pos = rng.uniform([-1, -1, 1.5], [3, 3, 4], (strays, 3))
    n_markers = sum(b.n for b in bodies) + strays
    ids = rng.choice(100_000, n_markers, replace=False)
    out = []
    for f in range(count):
        t = f / 30.0
        X, who, truth = [], [], []
        for k, b in enumerate(bodies):
            axis = axes[k] / np.linalg.norm(axes[k])
            R = Rotation.from_rotvec(axis * (1.0 * t + k)).as_matrix()
            c = places[k] + 0.15 * np.array([np.cos(2 * t + k), np.sin(2 * t + k), 0.0])
            hidden = (f + k) % b.n if hide else -1
            rows = []
            for i, x in enumerate(b.points @ R.T + c):
                if i == hidden:
                    rows.append(-1)
                    continue
                rows.append(len(X))
                X.append(x)
                who.append(sum(bb.n for bb in bodies[:k]) + i)
            truth.append((R, c, rows))
        for s in range(strays):
            X.append(stray_pos[s])
            who.append(sum(b.n for b in bodies) + s)
        X = np.array(X) + rng.normal(0.0, NOISE_M, (len(X), 3))
        e = rng.uniform(0.3, 1.0, len(X))
        order = rng.permutation(len(X))
        where = np.empty(len(X), dtype=np.int64)
        where[order] = np.arange(len(X))
        truth = [(R, c, [int(where[r]) if r >= 0 else -1 for r in rows]) for R, c, rows in truth]
        out.append((ids[np.array(who)][order], X[order], e[order], truth))
    return out


def run_case(bodies, data) -> dict:
    tracker = RigidBodyTracker(bodies, THRESHOLD_M)
    solve_ns, floor_ns, solve_wall, floor_wall = [], [], [], []
    found = right = 0
    pos_err, ang_err = [], []
    for f, (ids, X, e, truth) in enumerate(data):
        pairs = [
            (b.points[[i for i, r in enumerate(rows) if r >= 0]], X[[r for r in rows if r >= 0]])
            for b, (_, _, rows) in zip(bodies, truth, strict=True)
        ]

        def timed_floor(pairs=pairs):
            w0, t0 = time.perf_counter_ns(), time.thread_time_ns()
            for P, Q in pairs:
                kabsch(P, Q)
            t1, w1 = time.thread_time_ns(), time.perf_counter_ns()
            floor_wall.append(w1 - w0)
            return t1 - t0

        if f % 2:
            floor_ns.append(timed_floor())
        w0, t0 = time.perf_counter_ns(), time.thread_time_ns()
        poses = tracker.solve(ids, X, e)
        t1, w1 = time.thread_time_ns(), time.perf_counter_ns()
        solve_ns.append(t1 - t0)
        solve_wall.append(w1 - w0)
        if not f % 2:
            floor_ns.append(timed_floor())
        by_name = {p.name: p for p in poses}
        for b, (R, c, rows) in zip(bodies, truth, strict=True):
            p = by_name.get(b.name)
            if p is None:
                continue
            found += 1
            want = [int(ids[r]) if r >= 0 else -1 for r in rows]
            right += p.marker_ids.tolist() == want
            pos_err.append(float(np.linalg.norm(p.position - c)))
            ang_err.append(rotation_angle_deg(quat_to_matrix(p.orientation), R))
    n = len(data) * len(bodies)
    return {
        "solve": benchutil.stats(solve_ns, 1e3, "us"),
        "floor": benchutil.stats(floor_ns, 1e3, "us"),
        "solve_wall": benchutil.stats(solve_wall, 1e3, "us"),
        "floor_wall": benchutil.stats(floor_wall, 1e3, "us"),
        "ratio_mean": float(np.mean(solve_ns) / np.mean(floor_ns)),
        "ratio_p50": float(np.median(solve_ns) / np.median(floor_ns)),
        "found_rate": found / n,
        "identified_rate": right / n,
        "position_mean_mm": float(np.mean(pos_err) * 1e3) if pos_err else float("nan"),
        "orientation_mean_deg": float(np.mean(ang_err)) if ang_err else float("nan"),
    }


def plot(res: dict, path) -> None:
    plt = benchutil.pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    for case, style in (("all seen", "o-"), ("one hidden per body", "s--")):
        rows = [r for r in res["runs"] if r["case"] == case]
        ax.plot(
            [r["bodies"] for r in rows],
            [r["solve"]["p50_us"] for r in rows],
            style,
            label=f"solve p50, {case}",
        )
        ax.plot(
            [r["bodies"] for r in rows],
            [r["solve"]["p99_us"] for r in rows],
            style,
            alpha=0.4,
            label=f"solve p99, {case}",
        )
    rows = [r for r in res["runs"] if r["case"] == "all seen"]
    ax.plot(
        [r["bodies"] for r in rows],
        [r["floor"]["p50_us"] for r in rows],
        "k:",
        label="floor: bare kabsch x bodies, p50",
    )
    ax.set_xlabel("rigid bodies")
    ax.set_ylabel("per frame (us)")
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    ax.set_title("RigidBodyTracker.solve per frame")
    benchutil.save_figure(fig, path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bodies", type=benchutil.positive_ints, default=(1, 5, 10, 20))
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--strays", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    benchutil.add_output_args(ap, "rigid")
    args = ap.parse_args()
    if args.quick:
        args.bodies, args.frames = (1, 10), 60
    json_path, png_path = benchutil.output_paths(args, "rigid")
    rng = np.random.default_rng(args.seed)
    res = {**benchutil.result_header(SCRIPT, "numpy", "scipy"), "runs": []}
    res["threshold_m"], res["noise_m"], res["strays"] = THRESHOLD_M, NOISE_M, args.strays
    load = {"loadavg_start": benchutil.rounded_loadavg()}
    meter = benchutil.LoadMeter().start()
    for B in args.bodies:
        t0 = time.monotonic()
        bodies = make_bodies(rng, B)
        benchutil.progress(f"{B} bodies designed in {time.monotonic() - t0:.1f} s")
        for case, hide in (("all seen", False), ("one hidden per body", True)):
            data = frames(rng, bodies, args.frames, args.strays, hide)
            r = run_case(bodies, data)
            res["runs"].append({"bodies": B, "case": case, "markers": int(len(data[0][0])), **r})
            benchutil.progress(f"{B} bodies, {case}: p50 {r['solve']['p50_us']:.0f} us")
    res["load"] = {**load, "loadavg_end": benchutil.rounded_loadavg(), **meter.stop()}
    print(
        f"RigidBodyTracker.solve per frame, {args.frames} frames per case, {args.strays} strays, "
        f"noise {NOISE_M * 1e3:.0f} mm, threshold {THRESHOLD_M * 100:.1f} cm; us of CPU (wall p50 "
        "beside), beside B bare kabsch on the true correspondences timed alternately:"
    )
    print(
        f"  {'bodies':>6} {'case':<20} {'markers':>7} {'solve p50':>9} {'p99':>8} {'wall p50':>8} "
        f"{'floor p50':>9} {'ratio':>6} {'found':>6} {'right':>6} {'pos mm':>6} {'deg':>5}"
    )
    for r in res["runs"]:
        s, fl = r["solve"], r["floor"]
        print(
            f"  {r['bodies']:>6} {r['case']:<20} {r['markers']:>7} {s['p50_us']:>9.0f} "
            f"{s['p99_us']:>8.0f} {r['solve_wall']['p50_us']:>8.0f} {fl['p50_us']:>9.0f} "
            f"{r['ratio_p50']:>5.1f}x "
            f"{r['found_rate']:>6.3f} {r['identified_rate']:>6.3f} {r['position_mean_mm']:>6.2f} "
            f"{r['orientation_mean_deg']:>5.2f}"
        )
    ld = res["load"]
    benchutil.print_load(
        ld, f"; CPU of other processes {ld['other_cores']} cores (of {os.cpu_count()})"
    )
    benchutil.write_results(res, json_path, png_path, plot)


if __name__ == "__main__":
    main()
