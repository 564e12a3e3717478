"""Error model: rating latency per frame, and the event-loop stall while a model is swapped.

Run: python bench/bench_rating.py [--rounds N] [--swaps N] [--synthetic] [--model PATH]
                                  [--switch-interval MS] [--quick] [--json PATH] [--png PATH]

The model is ``models/error-boosting.onnx`` (the shipped default) when it exists; otherwise, and
with --synthetic, one is built here: a LightGBM gamma regressor, joint id categorical (column 0),
the 9 features in ``fusionkit.heuristics.FEATURES`` order, 300 trees x 31 leaves, trained on
feature rows of a simulated 6-person rig with a synthetic gamma-distributed error, exported with
``export_boosting``. A second model for the swaps is the same file with another
``fusionkit.model_version`` (same graph and size, another sha256), so every swap costs the same.

Figures printed (and written to --json / --png):

1. Rating latency per frame at 25, 150 and 1000 rows (1, 6 and 40 bodies): the service path,
   ``ErrorModel.predict(features).reshape(bodies, 25)`` as ``rate_frame()`` calls it, against a bare
   ``InferenceSession.run`` of a session of its own with the same options (intra 1, inter 1,
   sequential, spinning off) on the same float32 batch. Both run in the same rounds, the calls
   alternating one by one (and which goes first), over a pool of real feature batches (the
   tracker's output on simulated frames). p50 / p99 of each, their ratios, the median paired
   difference, and the check ``service <= 1.5 x bare`` at p50 and p99 (printed, not asserted).
   For information, the whole per-frame cost of the service on a 4-sensor stream (the tracker
   has history): ``BodyFrameMsg.decode``, ``HeuristicsTracker.features``, predict,
   ``RatedFrameMsg(...).encode()``, for 1-body and 6-body frames.

2. Event-loop stall during a swap. In a uvloop loop: a ticker task that sleeps 1 ms and records
   how late it wakes; a workload that rates a 4-sensor, 30 fps stream (``rate_frame()``: features +
   predict, on the loop, each sensor with its own phase); and --swaps rounds of three swaps,
   each after a quiet window, alternating the two models so every swap changes the model:

   * ``ModelSlot.swap(candidate)``: what the service runs (``load_error_model`` in a worker
     thread via ``asyncio.to_thread``, then the Serving assignment on the loop);
   * staged: the steps of ``load_error_model`` one by one in the worker thread, each timed
     (onnx.load, the checker's re-serialisation and its C++ check, InferenceSession split into
     its Python setup, C++ constructor and initialize_session, metadata + signature, the
     validation batches; built from the private helpers of ``fusionkit.errormodel.onnx_model``
     in ``_validate``'s order);
   * unchecked: the same without onnx.load + onnx.checker (a what-if, not what the service does).

   Ticker lateness during each kind of swap vs in the quiet windows of the same run (max, p99,
   the max of each swap), the frames' start delay, the swap duration, and the check ``max
   lateness during a ModelSlot.swap < 5 ms``. Per step: its duration, how long the loop was
   blocked inside it (the ticker's late time overlapping the step) and that as a share of the
   duration: about 1 means the loop could not run at all during the step, i.e. the step holds
   the GIL; a free loop shows about 0.3 (uvloop's millisecond timers and the rating). Also the
   parts timed alone in the main thread. --switch-interval sets ``sys.setswitchinterval``.

The machine load (os.getloadavg, and the CPU other processes used during each part, from
/proc/stat) is recorded: other agents run tests and training on these 2 cores, so read the
same-run ratios. Progress goes to stderr. --quick: a short smoke run, outputs in the temp dir.

Code: streams, models and part 1 in ``rating_latency``, part 2 in ``rating_swap``; the report
and chart here.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
import types
from pathlib import Path

import benchutil
import numpy as np
import uvloop
from benchutil import LoadMeter, progress, pyplot, save_figure
from rating_latency import (
    BATCHES,
    FPS,
    N_SENSORS,
    RATIO_LIMIT,
    SYN_LEAVES,
    SYN_TREES,
    bare_session,
    batch_pools,
    build_synthetic_model,
    describe_model,
    run_breakdown,
    run_latency,
    second_model,
    session_options_of,
    simulate_frames,
    stream_features,
    summarise_latency,
)
from rating_swap import (
    STALL_LIMIT_MS,
    SWAP_MARGIN_S,
    TICK_S,
    standalone_costs,
    summarise_swaps,
    swap_run,
    timeline,
)

from fusionkit.errormodel.onnx_model import load_error_model
from fusionkit.heuristics import FEATURES
from fusionkit_services.error_predict.service import _info

DEFAULT_MODEL = benchutil.ROOT / "models" / "error-boosting.onnx"


# ============================================================================ report


def _share(d: dict) -> str:
    return "-" if d["blocked_share"] is None else f"{d['blocked_share']:.2f}"


def print_report(res: dict) -> None:
    m = res["model"]
    print(
        f"Model: {m['name']} ({m['kind']}, version {m['version']}), {m['trees']} trees x "
        f"{m['leaves_per_tree']} leaves, {m['bytes']:,} bytes, sha256 {m['sha256'][:12]}"
    )
    print(f"  from {m['source']}; swaps alternate it with the same file re-versioned")
    so = res["session_options"]
    print(
        "  session options (service and bare): intra {intra_op_num_threads}, inter "
        "{inter_op_num_threads}, {execution_mode}, allow_spinning {allow_spinning}, "
        "{graph_optimization_level}".format(**so["service"])
        + ("" if so["service"] == so["bare"] else f"  MISMATCH bare: {so['bare']}")
    )
    lat, cfg = res["latency"], res["config"]
    print()
    print(
        f"1. Rating latency per frame, {cfg['rounds']} interleaved rounds (service and bare calls "
        "alternate), us:"
    )
    print(
        "  rows bodies  calls   bare p50    p99   service p50    p99   ratio p50   p99  "
        "[round p50 ratios]  paired +us  check"
    )
    for d in lat.values():
        s, b = d["service"], d["bare"]
        lo, hi = d["round_ratio_p50_range"]
        print(
            f"  {d['rows']:4d} {d['bodies']:6d} {s['n']:6d} {b['p50_us']:10.1f} "
            f"{b['p99_us']:6.0f} {s['p50_us']:13.1f} {s['p99_us']:6.0f} {d['ratio_p50']:11.3f} "
            f"{d['ratio_p99']:5.2f}  [{lo:.3f}-{hi:.3f}]  {d['paired_overhead_p50_us']:+10.1f}  "
            f"{'PASS' if d['check']['passed'] else 'FAIL'}"
        )
    ok = all(d["check"]["passed"] for d in lat.values())
    print(
        f"  target: service <= {RATIO_LIMIT} x bare at p50 and p99 -> "
        f"{'PASS' if ok else 'FAIL'}  (bare per row: "
        + ", ".join(f"{d['per_row_us_bare_p50']:.2f}" for d in lat.values())
        + " us at 25/150/1000 rows)"
    )
    print()
    print(
        "   Per-frame cost of error-predict, 4-sensor stream after 2 s (the tracker has "
        "history), us p50 / p99:"
    )
    print("  frame      frames      decode    features     predict      encode       total")
    for d in res["breakdown"].values():
        st = d["steps"]
        cells = "".join(
            f" {st[k]['p50_us']:6.0f} /{st[k]['p99_us']:4.0f}"
            for k in ("decode", "features", "predict", "encode", "total")
        )
        label = f"{d['bodies']} bod{'y  ' if d['bodies'] == 1 else 'ies'}"
        print(f"  {label} {d['frames_measured']:7d} {cells}")
    for d in res["breakdown"].values():
        tot = d["steps"]["total"]["p50_us"]
        print(
            f"  ({d['bodies']}-body frames: {d['payload_bytes_median']:.0f}-byte payloads; "
            f"4 sensors x 30 fps of them cost {tot * 120 / 1e6 * 100:.1f} % of a core)"
        )
    sw = res["swap"]
    n = sw["swaps"]["n"]
    print()
    print(
        f"2. Event-loop stall during a swap (uvloop; a ticker sleeping {TICK_S * 1e3:g} ms; "
        f"{N_SENSORS} sensors x {FPS} fps rated on the loop; {n} rounds of 3 swaps alternating "
        "two models, each after a quiet window of the same run):"
    )
    print(
        "                                   ticker: wake-ups  late p50   p99    max | per swap max:"
        " p50    max | frame delay p99   max | swap p50   max ms"
    )
    rows = (
        ("no swap (quiet windows)", sw["quiet"], None),
        ("ModelSlot.swap", sw["swaps"], sw["swaps"]),
        ("staged (steps timed)", sw["staged"], sw["staged"]),
        ("staged, no onnx.load+checker", sw["unchecked"], sw["unchecked"]),
    )
    for label, d, k in rows:
        x, f = d["ticker"], d["frame_start_delay"]
        per = f"{k['per_swap_max_ms_p50']:7.2f} {k['per_swap_max_ms_max']:6.2f}" if k else " " * 14
        dur = f"{k['duration_ms_p50']:9.1f} {k['duration_ms_max']:5.1f}" if k else ""
        print(
            f"  {label:<30} {x['n']:19d} {x['p50_ms']:9.2f} {x['p99_ms']:6.2f} {x['max_ms']:6.2f} |"
            f"{' ' * 14}{per} | {f['p99_ms']:15.2f} {f['max_ms']:5.2f} |{dur}"
        )
    chk = sw["check"]
    print(
        f"  target: stall (max ticker lateness during a ModelSlot.swap) < {STALL_LIMIT_MS:g} ms -> "
        f"{'PASS' if chk['passed'] else 'FAIL'} (worst swap {chk['worst_swap_max_ms']:.2f} ms, "
        f"median swap {chk['median_swap_max_ms']:.2f} ms; "
        f"quiet max {sw['quiet']['ticker']['max_ms']:.2f} ms)"
    )
    print()
    print(
        f"   The steps of load_error_model in the {n} staged swaps (each timed in the worker "
        "thread), with the ticker running:"
    )
    print(
        f"  {'':<34} {'---------------------- staged swaps -----------------------':<72}"
        "-- without checker --"
    )
    print(
        f"  {'step':<34} duration p50  max ms  loop blocked p50 ms  share  "
        "max late p50  max ms   share  max late p50"
    )
    un = sw["steps_unchecked"]
    for name, d in sw["steps"].items():
        u = un.get(name)
        print(
            f"  {name:<34} {d['duration_ms_p50']:12.2f} {d['duration_ms_max']:7.2f} "
            f"{d['blocked_ms_p50']:20.2f} {_share(d):>6} {d['max_late_ms_p50']:13.2f} "
            f"{d['max_late_ms_max']:7.2f}   "
            + (f"{_share(u):>5} {u['max_late_ms_p50']:13.2f}" if u else f"{'-':>5} {'-':>13}")
        )
    print(
        "  (blocked = the ticker's late time inside the step; share = blocked / duration: ~1 = the "
        f"loop could not run during the step, it holds the GIL; a free loop shows "
        f"{sw['quiet_blocked_share']:.2f} (timer granularity + rating); switch interval "
        f"{sw['switch_interval_ms']:g} ms)"
    )
    alone = sw["standalone_ms"]
    print(
        "  alone in the main thread (no loop, median ms): "
        + ", ".join(f"{k} {v:.1f}" for k, v in alone.items())
    )
    ld = res["load"]
    benchutil.print_load(
        ld,
        f"; CPU of other processes: latency {ld['latency']['other_cores']} cores, breakdown "
        f"{ld['breakdown']['other_cores']}, swaps {ld['swap']['other_cores']} "
        f"(of {os.cpu_count()})",
    )


def plot(res: dict, path: Path) -> None:
    plt = pyplot()

    fig, axes = plt.subplots(2, 2, figsize=(12, 8))
    (ax1, ax2), (ax3, ax4) = axes
    lat = list(res["latency"].values())
    x = np.arange(len(lat))
    bars = (
        ("bare", "p50", "#9ecae1"),
        ("bare", "p99", "#3182bd"),
        ("service", "p50", "#fdae6b"),
        ("service", "p99", "#e6550d"),
    )
    for j, (mode, q, color) in enumerate(bars):
        vals = [d[mode][f"{q}_us"] / 1e3 for d in lat]
        pos = x + (j - 1.5) * 0.2
        ax1.bar(pos, vals, 0.2, color=color, label=f"{mode} {q}")
        for px, v in zip(pos, vals, strict=True):
            ax1.text(px, v, f"{v:.2f}", ha="center", va="bottom", fontsize=6)
    ax1.set_yscale("log")
    ax1.set_xticks(
        x,
        [f"{d['rows']} rows ({d['bodies']} bod.)\nratio p50 {d['ratio_p50']:.2f}" for d in lat],
        fontsize=8,
    )
    ax1.set_ylabel("ms per frame (log)")
    ax1.set_title("1. Rating latency: ErrorModel.predict vs bare session.run", fontsize=9)
    ax1.legend(fontsize=7)

    bd = list(res["breakdown"].values())
    parts = (
        ("decode", "#6baed6"),
        ("features", "#74c476"),
        ("predict", "#fd8d3c"),
        ("encode", "#9e9ac8"),
    )
    bottom = np.zeros(len(bd))
    for k, color in parts:
        vals = np.array([d["steps"][k]["p50_us"] / 1e3 for d in bd])
        ax2.bar(np.arange(len(bd)), vals, 0.5, bottom=bottom, color=color, label=k)
        for i, v in enumerate(vals):
            ax2.text(i, bottom[i] + v / 2, f"{v:.2f}", ha="center", va="center", fontsize=7)
        bottom += vals
    ax2.set_xticks(np.arange(len(bd)), [f"{d['bodies']}-body frame" for d in bd])
    ax2.set_ylabel("ms per frame (p50 of each step)")
    ax2.set_title("Per-frame cost of error-predict", fontsize=9)
    ax2.legend(fontsize=7)

    tl = res["swap_timeline"]
    for s0, s1 in tl["swaps"]:
        ax3.axvspan(s0, s1, color="#fcbba1", lw=0)
    for s0, s1 in tl["staged"]:
        ax3.axvspan(s0, s1, color="#c6dbef", lw=0)
    for s0, s1 in tl["unchecked"]:
        ax3.axvspan(s0, s1, color="#c7e9c0", lw=0)
    t_s, late_ms = np.array(tl["t_s"]), np.array(tl["late_ms"])
    top = 30.0
    over = late_ms > top
    ax3.plot(t_s[~over], late_ms[~over], ".", ms=2, color="k")
    ax3.plot(t_s[over], np.full(over.sum(), top), "^", ms=4, color="k")
    ax3.set_ylim(-1.5, top + 1.5)
    ax3.axhline(STALL_LIMIT_MS, color="r", ls="dotted", lw=1)
    ax3.set_xlabel("s (red: ModelSlot.swap, blue: staged, green: staged without onnx checker)")
    ax3.set_ylabel("ticker lateness (ms)")
    ax3.set_title(
        "2. Event-loop lateness (1 ms ticker) during the swap run\n(every 25th wake-up and all "
        f"late by > 1.5 ms; ^ = over {top:g} ms)",
        fontsize=8,
    )

    steps = res["swap"]["steps"]
    names = list(steps)[::-1]
    ys = np.arange(len(names))
    dur = [steps[n]["duration_ms_p50"] for n in names]
    blk = [steps[n]["blocked_ms_p50"] for n in names]
    ax4.barh(ys + 0.2, dur, 0.4, color="#bdbdbd", label="step duration (p50)")
    ax4.barh(ys - 0.2, blk, 0.4, color="#e6550d", label="event loop blocked in the step (p50)")
    for i in range(len(names)):
        ax4.text(dur[i], i + 0.2, f" {dur[i]:.1f}", va="center", fontsize=6)
        ax4.text(blk[i], i - 0.2, f" {blk[i]:.1f}", va="center", fontsize=6)
    ax4.set_yticks(ys, names, fontsize=7)
    ax4.set_xlabel(
        "ms (staged swaps; free loop: blocked ≈ "
        f"{res['swap']['quiet_blocked_share']:.2f} x duration)"
    )
    ax4.set_title("Which step of load_error_model blocks the loop", fontsize=9)
    ax4.legend(fontsize=7, loc="lower right")
    m = res["model"]
    fig.suptitle(
        f"FusionKit error model {m['name']} ({m['trees']} trees, {m['bytes'] / 1e6:.2f} MB), "
        f"{res['date'][:10]}, load {res['load']['loadavg_start'][0]:.1f}",
        fontsize=9,
    )
    save_figure(fig, path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, help="latency rounds (10)")
    parser.add_argument("--swaps", type=int, help="swap rounds (10; 3 swaps each)")
    default_model = DEFAULT_MODEL.relative_to(benchutil.ROOT)
    parser.add_argument("--model", type=Path, help=f"model file ({default_model})")
    parser.add_argument("--synthetic", action="store_true", help="build the synthetic model")
    parser.add_argument(
        "--switch-interval",
        type=float,
        metavar="MS",
        help="sys.setswitchinterval for the run, ms (Python's default: 5)",
    )
    benchutil.add_output_args(parser, "rating")
    args = parser.parse_args(argv)
    quick = args.quick
    json_path, png_path = benchutil.output_paths(args, "rating")
    scale = 0.2 if quick else 1.0
    plan = {
        "rounds": args.rounds or (2 if quick else 10),
        "calls": {25: int(1000 * scale), 150: int(300 * scale), 1000: int(100 * scale)},
        "pool": 64,
        "swaps": args.swaps or (3 if quick else 10),
        "quiet_s": 0.5 if quick else 1.0,
        "settle_s": 0.3,
    }

    if args.switch_interval is not None:
        sys.setswitchinterval(args.switch_interval / 1e3)
    load_start = os.getloadavg()
    progress(f"load average {load_start}; simulating 4-sensor streams (1 and 6 people)")
    sim_s = 6.0 if quick else 20.0
    frames_1p = simulate_frames(1, sim_s, seed=0)
    frames_6p = simulate_frames(6, sim_s / 2, seed=1)

    model_path = args.model or DEFAULT_MODEL
    if not args.synthetic and model_path.is_file():
        data, source = model_path.read_bytes(), str(model_path)
    else:
        why = "--synthetic" if args.synthetic else f"{model_path} does not exist"
        progress(f"building the synthetic model ({why}): {SYN_TREES} trees x {SYN_LEAVES} leaves")
        data = build_synthetic_model(frames_6p)
        source = f"synthetic, built by the benchmark ({why})"
    model = load_error_model(data, source=source)
    info = describe_model(data, model, source)
    data_b = second_model(data)
    progress(
        f"model {info['name']} {info['version']}: {info['trees']} trees, {info['bytes']:,} bytes, "
        f"sha256 {info['sha256'][:12]} ({source})"
    )
    bare = bare_session(data)
    options = {
        "service": session_options_of(model._session),
        "bare": session_options_of(bare),
    }

    progress("features of the simulated streams")
    feats_1p, feats_6p = stream_features(frames_1p), stream_features(frames_6p)
    pools = batch_pools(feats_1p, feats_6p, plan["pool"])
    progress(f"1. latency: {plan['rounds']} rounds x {plan['calls']} paired calls")
    with LoadMeter() as lm_lat:
        lat = summarise_latency(run_latency(model, bare, pools, plan))
    progress("   per-frame breakdown (decode, features, predict, encode)")
    ctx = types.SimpleNamespace(name="error-predict", instance="bench")
    with LoadMeter() as lm_bd:
        breakdown = run_breakdown(model, _info(ctx, model), {1: frames_1p, 6: frames_6p})
    progress(f"2. swap stall: {plan['swaps']} rounds of 3 swaps (slot, staged, unchecked)")
    with LoadMeter() as lm_sw, asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
        raw = runner.run(swap_run([data, data_b], frames_1p, plan))
    swap = summarise_swaps(raw)
    swap["standalone_ms"] = standalone_costs(data, 5 if quick else 15)
    load_end = os.getloadavg()

    res = {
        **benchutil.result_header(
            "bench_rating.py",
            "onnxruntime",
            "onnx",
            "onnxmltools",
            "lightgbm",
            "uvloop",
            "orjson",
            "numpy",
        ),
        "config": {
            "quick": quick,
            **{k: v for k, v in plan.items() if k != "calls"},
            "calls_per_round": {str(k): v for k, v in plan["calls"].items()},
            "batches": [{"rows": r, "bodies": b} for r, b in BATCHES],
            "features": list(FEATURES),
            "tick_s": TICK_S,
            "fps": FPS,
            "sensors": N_SENSORS,
            "swap_margin_s": SWAP_MARGIN_S,
            "simulated_s": {"1_person": sim_s, "6_people": sim_s / 2},
        },
        "model": info,
        "session_options": options,
        "load": {
            "loadavg_start": benchutil.rounded_loadavg(load_start),
            "loadavg_end": benchutil.rounded_loadavg(load_end),
            "latency": lm_lat.result,
            "breakdown": lm_bd.result,
            "swap": lm_sw.result,
        },
        "latency": lat,
        "breakdown": breakdown,
        "swap": swap,
        "swap_timeline": timeline(raw),
    }
    print_report(res)
    benchutil.write_results(res, json_path, png_path, plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
