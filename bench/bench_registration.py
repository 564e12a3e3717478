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

Code: the rated stream and part 1 in ``registration_frames``, part 2 in
``registration_solve``; the report and chart here.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import benchutil
import numpy as np
from benchutil import LoadMeter, progress, pyplot, save_figure
from registration_frames import (
    FPS,
    MAIN,
    N_PEOPLE,
    N_SENSORS,
    bone_pool,
    rated_stream,
    run_frames,
)
from registration_solve import SEED_FRAMES, WARMUP_SOLVES, run_solves

from fusionkit.registration.registrar import RegistrarSettings

SIZES = (1_000, 2_000, 5_000, 10_000, 20_000, 40_000)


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
    benchutil.print_load(
        ld,
        f"; CPU of other processes: frames {ld['frames']['other_cores']} cores, solves "
        f"{ld['solves']['other_cores']} (of {os.cpu_count()})",
    )


def plot(res: dict, path: Path) -> None:
    plt = pyplot()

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
    save_figure(fig, path)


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
    benchutil.add_output_args(parser, "registration")
    args = parser.parse_args(argv)
    quick = args.quick
    json_path, png_path = benchutil.output_paths(args, "registration")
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
    with LoadMeter() as lm_fr:
        frames, samples = run_frames(stream, pool)
    progress(
        f"   add_frame mean {frames['add_frame']['all']['mean_us']:.0f} us, kabsch mean "
        f"{frames['kabsch_24_bones']['mean_us']:.0f} us; 2. solve at {len(sizes)} cloud sizes"
    )
    with LoadMeter() as lm_sv:
        solves = run_solves(stream, samples, sizes, rounds)
    load_end = os.getloadavg()
    defaults = RegistrarSettings()

    res = {
        **benchutil.result_header("bench_registration.py", "numpy", "scipy", "onnxruntime"),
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
            "loadavg_start": benchutil.rounded_loadavg(load_start),
            "loadavg_end": benchutil.rounded_loadavg(load_end),
            "frames": lm_fr.result,
            "solves": lm_sv.result,
        },
        "frames": frames,
        "solve": solves,
    }
    print_report(res)
    benchutil.write_results(res, json_path, png_path, plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
