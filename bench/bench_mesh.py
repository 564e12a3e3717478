"""Mesh plumbing: publish -> receive latency of body frames, and capacity (issue 3).

Run: python bench/bench_mesh.py [--rounds N] [--duration S] [--quick] [--json PATH] [--png PATH]

Every measurement runs between separate OS processes (multiprocessing, 'spawn'): Zenoh peer
mode, the receiving side listening on tcp/127.0.0.1:<free port>, the sending side connecting to
it, multicast scouting off. Figures printed (and written to --json / --png):

1. Latency, 4 and 16 sensors at 30 fps each, every sensor on its own key
   ``fusionkit/sensors/{id}/bodies`` with its own phase (spread over the 33 ms period),
   1 s warm-up then --duration s. Payloads are real 1-body frames from the rig simulator,
   simulated before the run (the simulator is not in the measured path). Two modes, rounds
   interleaved (floor, ours, floor, ours, ...):

   * floor: a bare ``session.declare_publisher`` (DROP, DATA_HIGH, not express: the same QoS
     as ``stream_publisher``) in a plain ``time.sleep``-paced loop puts the pre-encoded frame
     bytes behind a 16-byte header (send time, sensor index, seq); a plain Zenoh callback
     records ``time.time_ns() - t_sent``. A header rather than an attachment: the wire carries
     one payload per frame in both modes (an attachment is an extra message extension), and
     reading it needs no deserialisation.
   * ours: the capture service's path: in a uvloop loop paced with ``asyncio.sleep``, stamp
     the frame, ``BodyFrameMsg(frame, t_sent_ns=now).encode()``, ``stream_publisher.put``;
     the receiver is an ``AsyncSubscriber`` in a uvloop loop and the latency is taken after
     ``BodyFrameMsg.decode`` (receive + bridge + decode; the send time is taken before encode).

   Per mode: the median over rounds of each run's p50 and p99, frames lost (missing seqs),
   and the check ``ours_p99 <= 2 * floor_p99 + 1 ms`` (printed, not asserted).

2. Capacity. (a) capture: one process runs SimulatedRigSource -> stamp -> encode ->
   stream_publisher.put without pacing (a sink process subscribes, so puts go out) for
   --capture-sim-s simulated seconds; sim-seconds per wall-second x N = sensors at 30 fps one
   capture process sustains; the time is split into simulation and encode + put.
   (b) decode: a publisher process floods pre-encoded 1-body frames (CongestionControl.BLOCK)
   into an AsyncSubscriber + BodyFrameMsg.decode; decoded frames/s / 30 = sensors. "credit"
   keeps at most 128 frames in flight (the subscriber acks every 16), so the subscriber is
   always busy but its 256-sample drop-oldest buffer never overflows; "open" floods without
   limit (the bridge then drops the oldest samples by design: BLOCK only back-pressures the
   Zenoh link, not our buffer).

The machine load (os.getloadavg and the CPU used by other processes during each run) is recorded:
absolute latencies on this idle-ish VM are pessimistic (thread wake-ups), compare the ratios.
Progress goes to stderr. --quick: 1 round of 3 s, short capacity runs, outputs in the temp dir.

Code: the child processes' roles in ``mesh_roles``, spawning and one run of each kind in
``mesh_runs``, the shared process helpers in ``meshprocs``; the report and chart here.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

import benchutil
import numpy as np
from benchutil import progress, pyplot, save_figure
from mesh_roles import CREDIT_WINDOW, FPS, HEADER, MODES, SENSOR_COUNTS, SUB_MAXLEN, make_payloads
from mesh_runs import run_capture, run_decode, run_latency
from meshprocs import BenchError

# ============================================================================ reporting


def _median(runs: list[dict], key: str) -> float:
    return float(np.median([r[key] for r in runs]))


def summarise_latency(runs: list[dict]) -> dict:
    summary: dict[str, Any] = {}
    for n in sorted({r["sensors"] for r in runs}):
        per: dict[str, Any] = {}
        for mode in MODES:
            rs = [r for r in runs if r["sensors"] == n and r["mode"] == mode]
            if not rs:
                continue
            per[mode] = {
                "rounds": len(rs),
                "p50_ms": _median(rs, "p50_ms"),
                "p99_ms": _median(rs, "p99_ms"),
                "p50_ms_range": [min(r["p50_ms"] for r in rs), max(r["p50_ms"] for r in rs)],
                "p99_ms_range": [min(r["p99_ms"] for r in rs), max(r["p99_ms"] for r in rs)],
                "max_ms": max(r["max_ms"] for r in rs),
                "lost": sum(r["lost"] for r in rs),
                "frames_expected": sum(r["frames_expected"] for r in rs),
                "bridge_dropped": sum(r["bridge_dropped"] for r in rs),
                "pub_late_p99_ms": float(np.median([r["pub"]["late_p99_ms"] for r in rs])),
                "pub_cpu_pct": float(
                    np.median([100 * r["pub"]["cpu_s"] / r["pub"]["sent"] * FPS * n for r in rs])
                ),
                "sub_cpu_pct": float(
                    np.median([100 * r["sub_cpu_s"] / r["pub"]["sent"] * FPS * n for r in rs])
                ),
                "other_load_cores": float(np.median([r["other_load_cores"] for r in rs])),
            }
            if mode == "ours":
                per[mode]["encode_p50_ms"] = float(
                    np.median([r["pub"]["encode_p50_ms"] for r in rs])
                )
                per[mode]["components_p50_ms"] = {
                    part: float(np.median([r["components"][part]["p50_ms"] for r in rs]))
                    for part in ("wire", "handoff", "decode")
                }
        if "floor" in per and "ours" in per:
            limit = 2 * per["floor"]["p99_ms"] + 1.0
            per["check"] = {
                "rule": "ours_p99 <= 2 * floor_p99 + 1 ms",
                "ours_p99_ms": per["ours"]["p99_ms"],
                "limit_ms": limit,
                "pass": per["ours"]["p99_ms"] <= limit,
            }
        summary[str(n)] = per
    return summary


def print_report(result: dict) -> None:
    cfg = result["config"]
    lat = result["latency"]["summary"]
    print(
        f"Publish -> receive latency, 1-body frames, {FPS} fps per sensor, "
        f"{cfg['duration_s']:g} s per run after {cfg['warmup_s']:g} s warm-up, "
        f"{cfg['rounds']} interleaved rounds (median over rounds; range in brackets):"
    )
    print(
        f"  {'sensors':>7} {'mode':<6} {'p50 ms':>16} {'p99 ms':>16} {'max ms':>7} "
        f"{'lost':>10} {'pub CPU':>8} {'sub CPU':>8}"
    )
    for n, per in lat.items():
        for mode in MODES:
            s = per.get(mode)
            if s is None:
                continue
            r50, r99 = s["p50_ms_range"], s["p99_ms_range"]
            print(
                f"  {n:>7} {mode:<6} {s['p50_ms']:6.3f} [{r50[0]:.2f}-{r50[1]:.2f}]"
                f" {s['p99_ms']:6.3f} [{r99[0]:.2f}-{r99[1]:.2f}] {s['max_ms']:7.2f}"
                f" {s['lost']:>4}/{s['frames_expected']:<5} {s['pub_cpu_pct']:7.1f}%"
                f" {s['sub_cpu_pct']:7.1f}%"
            )
        o = per.get("ours")
        if o is not None:
            c = o["components_p50_ms"]
            print(
                f"  {'':>7} ours p50 parts: encode {o['encode_p50_ms']:.3f}  send->callback"
                f" (incl. encode) {c['wire']:.3f}  callback->loop {c['handoff']:.3f}"
                f"  decode {c['decode']:.3f} ms"
            )
        chk = per.get("check")
        if chk is not None:
            verdict = "PASS" if chk["pass"] else "FAIL"
            print(
                f"  {'':>7} check {n} sensors: ours p99 {chk['ours_p99_ms']:.3f} ms <= "
                f"2 x floor p99 + 1 = {chk['limit_ms']:.3f} ms -> {verdict}"
            )
    print("  (CPU = % of one core per 30 fps x N of frames, publisher / subscriber process)")
    cap = result["capacity"]
    print(
        f"\nCapture capacity: one process, SimulatedRigSource -> stamp -> encode -> put, no "
        f"pacing, {cfg['capture_sim_s']:g} simulated s:"
    )
    print(f"  {'':>47} {'CPU us per frame':-^27}  {'encode+put':>10}")
    print(
        f"  {'sensors':>7} {'sim s/wall s':>12} {'sustains':>8} {'CPU/wall':>8} {'per core':>8}"
        f" {'sim':>6} {'encode':>6} {'put':>5} {'rest':>6}  {'per core':>10}"
    )
    for c in cap["capture"]:
        print(
            f"  {c['sensors']:>7} {c['realtime_factor']:12.2f} {c['sensors_sustained']:8.1f}"
            f" {c['cpu_share_of_wall']:8.2f} {c['sensors_per_core']:8.1f}"
            f" {c['sim_us_per_frame']:6.0f} {c['encode_us_per_frame']:6.0f}"
            f" {c['put_us_per_frame']:5.0f} {c['other_threads_us_per_frame']:6.0f}"
            f"  {c['sensors_if_free_source']:10.0f}"
        )
    ok = all(c["sink_received"] == c["puts_total"] for c in cap["capture"])
    shares = ", ".join(f"{100 * c['sim_share']:.0f}%" for c in cap["capture"])
    print(
        "  (sustains = sensors at 30 fps in real time on this machine now; per core = per CPU"
        f" second of the process; simulation's share of the timed CPU {shares};"
        f" sink received every put: {ok})"
    )
    print(
        f"\nDecode capacity: one AsyncSubscriber + BodyFrameMsg.decode (uvloop), flood of "
        f"1-body frames on 16 keys, BLOCK, {cfg['flood_s']:g} s:"
    )
    print(f"  {'':>52} {'decode alone':-^20}")
    print(
        f"  {'flood':<7} {'decoded/s':>10} {'sensors':>8} {'per core':>9} {'bridge drops':>14}"
        f" {'/s':>9} {'/CPU-s':>10}"
    )
    for d in cap["decode"]:
        drops = f"{d['bridge_dropped']}/{d['received']}"
        print(
            f"  {d['mode']:<7} {d['decoded_per_s']:10.0f} {d['sensors']:8.0f}"
            f" {d['sensors_per_core']:9.0f} {drops:>14}"
            f" {d['decode_only_per_s']:9.0f} {d['decode_only_per_cpu_s']:10.0f}"
        )
    print(
        "  (sensors = decoded/s / 30 in this run; per core = per CPU second of the subscriber"
        " process, Zenoh's threads included)"
    )
    print(
        f"  (credit: at most {CREDIT_WINDOW} frames in flight, so the {SUB_MAXLEN}-sample "
        "buffer never overflows; open: unlimited flood, the bridge drops the oldest)"
    )
    ld = result["load"]
    benchutil.print_load(
        ld,
        "; CPU of other processes during the latency runs: median "
        f"{ld['other_load_cores_median']:.2f} cores (max {ld['other_load_cores_max']:.2f})",
    )


def plot(result: dict, path: Path) -> None:
    plt = pyplot()

    lat = result["latency"]["summary"]
    ns = list(lat)
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4.2), gridspec_kw={"width_ratios": [3, 2]})
    bars = [
        ("floor", "p50", "#9ecae1"),
        ("floor", "p99", "#3182bd"),
        ("ours", "p50", "#fdae6b"),
        ("ours", "p99", "#e6550d"),
    ]
    width = 0.2
    x = np.arange(len(ns))
    for j, (mode, q, color) in enumerate(bars):
        vals = [lat[n][mode][f"{q}_ms"] for n in ns]
        lo = [v - lat[n][mode][f"{q}_ms_range"][0] for v, n in zip(vals, ns, strict=True)]
        hi = [lat[n][mode][f"{q}_ms_range"][1] - v for v, n in zip(vals, ns, strict=True)]
        pos = x + (j - 1.5) * width
        ax.bar(pos, vals, width, yerr=[lo, hi], capsize=3, color=color, label=f"{mode} {q}")
        for px, v in zip(pos, vals, strict=True):
            ax.text(px, v, f"{v:.2f}", ha="center", va="bottom", fontsize=7)
    for k, n in enumerate(ns):
        chk = lat[n].get("check")
        if chk:
            ax.hlines(chk["limit_ms"], k - 0.45, k + 0.45, colors="k", linestyles="dotted")
    ax.set_xticks(x, [f"{n} sensors" for n in ns])
    ax.set_ylabel("publish -> receive latency (ms)")
    ax.set_title("Body frames at 30 fps per sensor\n(median over rounds, bars: min-max)")
    ax.legend(fontsize=8, title="dotted: 2 x floor p99 + 1 ms", title_fontsize=7)
    cap = result["capacity"]
    labels = [f"capture\n{c['sensors']} sensors" for c in cap["capture"]]
    labels += [f"decode\n{d['mode']} flood" for d in cap["decode"]]
    now = [c["sensors_sustained"] for c in cap["capture"]] + [d["sensors"] for d in cap["decode"]]
    core = [c["sensors_per_core"] for c in cap["capture"]]
    core += [d["sensors_per_core"] for d in cap["decode"]]
    xs = np.arange(len(labels))
    for off, vals, color, label in (
        (-0.2, now, "#74c476", "real time, this run"),
        (0.2, core, "#9e9ac8", "per CPU core"),
    ):
        ax2.bar(xs + off, vals, 0.4, color=color, label=label)
        for k, v in enumerate(vals):
            ax2.text(k + off, v, f"{v:.0f}", ha="center", va="bottom", fontsize=7)
    ax2.set_xticks(xs, labels, fontsize=8)
    ax2.set_ylabel("sensors at 30 fps (one process)")
    ax2.set_yscale("log")
    ax2.set_title("Capacity")
    ax2.legend(fontsize=7)
    fig.suptitle(f"FusionKit mesh, {result['date'][:10]}, loopback, 2 processes", fontsize=9)
    save_figure(fig, path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, help="latency rounds per mode and count (5)")
    parser.add_argument("--warmup", type=float, help="latency warm-up seconds (1)")
    parser.add_argument("--duration", type=float, help="latency seconds per run (10)")
    parser.add_argument("--capture-sim-s", type=float, help="capture: simulated seconds (20)")
    parser.add_argument("--flood-s", type=float, help="decode: flood seconds after warm-up (5)")
    benchutil.add_output_args(parser, "mesh", "smoke run: 1 short round")
    args = parser.parse_args(argv)
    quick = args.quick
    rounds = args.rounds or (1 if quick else 5)
    warm_s = args.warmup if args.warmup is not None else (0.5 if quick else 1.0)
    dur_s = args.duration or (3.0 if quick else 10.0)
    cap_sim_s = args.capture_sim_s or (4.0 if quick else 20.0)
    flood_s = args.flood_s or (2.0 if quick else 5.0)
    json_path, png_path = benchutil.output_paths(args, "mesh")

    load_start = os.getloadavg()
    progress(f"load average {load_start}; simulating the payloads")
    payloads = make_payloads(max(SENSOR_COUNTS), 300)
    try:
        runs = []
        plan = [(r, n, m) for r in range(rounds) for n in SENSOR_COUNTS for m in MODES]
        for k, (r, n, mode) in enumerate(plan, 1):
            progress(f"latency run {k}/{len(plan)}: round {r + 1}/{rounds}, {n} sensors, {mode}")
            run = run_latency(mode, n, payloads, warm_s, dur_s)
            run["round"] = r + 1
            runs.append(run)
            progress(
                f"  p50 {run['p50_ms']:.3f} ms, p99 {run['p99_ms']:.3f} ms, lost {run['lost']}, "
                f"other load {run['other_load_cores']} cores"
            )
        capture = []
        for n in SENSOR_COUNTS:
            progress(f"capture capacity: {n} sensors, {cap_sim_s:g} simulated s")
            c = run_capture(n, cap_sim_s, 1.0)
            capture.append(c)
            progress(f"  {c['realtime_factor']:.2f} x real time -> {c['sensors_sustained']:.0f}")
        decode = []
        for credit in (True, False):
            progress(f"decode capacity: {'credit' if credit else 'open'} flood, {flood_s:g} s")
            d = run_decode(credit, payloads, 1.0, flood_s)
            decode.append(d)
            progress(f"  {d['decoded_per_s']:.0f} decoded/s, {d['bridge_dropped']} dropped")
    except BenchError as exc:
        print(f"bench_mesh: FAILED: {exc}", file=sys.stderr)
        return 1
    load_end = os.getloadavg()
    other = [r["other_load_cores"] for r in runs]
    result = {
        **benchutil.result_header("bench_mesh.py", "eclipse-zenoh", "uvloop", "orjson", "numpy"),
        "config": {
            "quick": quick,
            "rounds": rounds,
            "warmup_s": warm_s,
            "duration_s": dur_s,
            "fps": FPS,
            "sensor_counts": list(SENSOR_COUNTS),
            "transport": "tcp/127.0.0.1, peer mode, multicast off, 2 processes (spawn)",
            "capture_sim_s": cap_sim_s,
            "flood_s": flood_s,
            "credit_window": CREDIT_WINDOW,
            "subscriber_maxlen": SUB_MAXLEN,
            "floor_payload": f"{HEADER.size}-byte header (t_sent, sensor, seq) + frame JSON",
        },
        "load": {
            "loadavg_start": benchutil.rounded_loadavg(load_start),
            "loadavg_end": benchutil.rounded_loadavg(load_end),
            "other_load_cores_median": float(np.median(other)),
            "other_load_cores_max": float(np.max(other)),
        },
        "latency": {"summary": summarise_latency(runs), "runs": runs},
        "capacity": {"capture": capture, "decode": decode},
    }
    print_report(result)
    benchutil.write_results(result, json_path, png_path, plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
