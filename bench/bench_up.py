"""``fusionkit up`` as a user starts it: what markers cost the skeletons, at which priority.

Run: python bench/bench_up.py [--rounds N] [--warmup S] [--window S] [--variant NAME ...]
[--load N] [--quick] [--json PATH] [--png PATH]

Each round starts ``fusionkit up`` (the embedded default: 4 simulated Kinect v2, one person;
its own free ports and a fresh state folder, so the props are defined anew) once per variant,
variants interleaved round by round (a, b, c, a, b, c, ...: the machine's other load falls
on all alike):

* ``skeletons``: ``--no-markers``, the skeleton mesh alone (the floor);
* ``markers, nice 0``: markers on, the image processes at the mesh's priority;
* ``markers, nice 2``: between the two;
* ``markers, default``: markers on at the default ``--images-nice`` (IMAGES_NICE).

After ``--warmup`` s (the rig starts 8 s after ``up`` with markers, registration follows) the
services' counters are read (``fusionkit get 'fusionkit/stats/**'``), and again ``--window``
s later; the figures are over that window: the body frames the capture skipped as too late
(``frames_stale`` among all it had due: what the fused skeletons lose), the images sent per
second, the marker frames the fuser took, the fuser's missed ticks, the rigid-body messages;
the seconds from the start to the first rigid body found (from ``up``'s log), the seconds a
Ctrl-C takes to stop everything (and whether it was clean); the CPU of each service over the
window and of everything else on the machine. ``--load N`` runs N busy loops (each in a
session of its own, at the mesh's priority) beside every run: a loaded machine, where a stop
must still be clean. Progress on stderr; results as JSON and a chart.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchutil import (
    LoadMeter,
    add_output_args,
    output_paths,
    pct,
    progress,
    pyplot,
    result_header,
    save_figure,
    supervised_services,
    write_results,
)
from meshprocs import free_port

VARIANTS: dict[str, tuple[str, ...]] = {
    "skeletons": ("--no-markers",),
    "markers, nice 0": ("--images-nice", "0"),
    "markers, nice 2": ("--images-nice", "2"),
    "markers, default": (),
}

_FOUND = re.compile(r"^\S+\s+\| (\S+) INFO\s+fuser/local rigid body \S+: found")


def _cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "fusionkit.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _counters(port: int) -> dict[str, dict[str, int]]:
    """'service/instance' -> its counters, for every service that answers."""
    r = _cli("get", "fusionkit/stats/**", "--connect", f"tcp/127.0.0.1:{port}", "--timeout", "20")
    out = {}
    for line in r.stdout.splitlines():
        msg = json.loads(line)
        out[msg["key"].split("/stats/", 1)[1]] = msg["payload"].get("counters", {})
    return out


def _delta(a: dict, b: dict, key: str, counter: str) -> int:
    return b.get(key, {}).get(counter, 0) - a.get(key, {}).get(counter, 0)


_BUSY = "import time\nwhile True: time.perf_counter()"


def one_run(variant: str, args: argparse.Namespace, workdir: Path) -> dict:
    port = free_port()
    state = Path(tempfile.mkdtemp(prefix="state-", dir=workdir))
    log_path = state / "up.log"
    ports = [str(free_port()) for _ in range(3)]
    cmd = [sys.executable, "-m", "fusionkit.cli", "up", "--port", str(port)]
    cmd += ["--http-port", ports[0], "--fusionkit-port", ports[1], "--sensor-port", ports[2]]
    cmd += VARIANTS[variant]
    env = {**os.environ, "FUSIONKIT_STATE_DIR": str(state)}
    busy = [
        subprocess.Popen([sys.executable, "-c", _BUSY], start_new_session=True)
        for _ in range(args.load)
    ]
    t_start = time.time()
    with open(log_path, "w") as log:
        up = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
    try:
        time.sleep(args.warmup)
        before = _counters(port)
        meter = LoadMeter(supervised_services(up.pid)).start()
        time.sleep(args.window)
        load = meter.stop()
        after = _counters(port)
        t_int = time.monotonic()
        up.send_signal(signal.SIGINT)
        try:
            code = up.wait(60)
        except subprocess.TimeoutExpired:
            code = None
        stop_s = time.monotonic() - t_int
    finally:
        for p in busy:
            p.kill()
            p.wait()
        if up.poll() is None:
            up.kill()
            up.wait()
    window = load["wall_s"]
    due = _delta(before, after, "kinect-capture/local", "frames_out") + (
        stale := _delta(before, after, "kinect-capture/local", "frames_stale")
    )
    first_found = None
    for line in log_path.read_text(errors="replace").splitlines():
        m = _FOUND.match(line)
        if m:
            t = datetime.datetime.fromisoformat(m.group(1).replace("Z", "+00:00")).timestamp()
            first_found = round(t - t_start, 1)
            break
    return {
        "variant": variant,
        "body_frames_due": due,
        "body_frames_stale": stale,
        "stale_pct": round(100 * stale / due, 2) if due else None,
        "images_per_s": round(
            _delta(before, after, "kinect-capture/images", "images_out") / window, 1
        ),
        "marker_frames_per_s": round(
            _delta(before, after, "fuser/local", "marker_frames_in") / window, 1
        ),
        "ticks_missed": _delta(before, after, "fuser/local", "ticks_missed"),
        "rigid_per_s": round(_delta(before, after, "fuser/local", "rigid_out") / window, 1),
        "first_rigid_body_s": first_found,
        "stop_s": round(stop_s, 2),
        "stop_code": code,
        "load": load,
    }


def _median(values: list) -> float | None:
    """The median of the values that are not None (None when there are none: printed "-")."""
    vals = [v for v in values if v is not None]
    return pct(vals, 50) if vals else None


def summarise(runs: list[dict], variants: list[str]) -> dict[str, dict]:
    out = {}
    for variant in variants:
        mine = [r for r in runs if r["variant"] == variant]
        keys = ("stale_pct", "images_per_s", "marker_frames_per_s")
        keys += ("ticks_missed", "rigid_per_s", "first_rigid_body_s", "stop_s")
        out[variant] = {k: _median([r[k] for r in mine]) for k in keys}
        out[variant]["clean_stops"] = f"{sum(r['stop_code'] == 0 for r in mine)} of {len(mine)}"
        out[variant]["other_cores"] = _median([r["load"]["other_cores"] for r in mine])
        out[variant]["mesh_cores"] = _median([r["load"]["bench_cores"] for r in mine])
    return out


def plot(res: dict, path: Path) -> None:
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    names = res["variants"]
    for ax, key, title in zip(
        axes,
        ("stale_pct", "images_per_s", "first_rigid_body_s"),
        (
            "body frames skipped as late (%)",
            "images sent (per s, 4 sensors)",
            "first rigid body (s)",
        ),
        strict=True,
    ):
        for i, name in enumerate(names):
            vals = [r[key] for r in res["runs"] if r["variant"] == name and r[key] is not None]
            ax.scatter([i] * len(vals), vals, color="C0", alpha=0.6)
            med = res["summary"][name][key]
            if med is not None:
                ax.hlines(med, i - 0.3, i + 0.3, color="C3")
        ax.set_xticks(range(len(names)), names, rotation=15)
        ax.set_title(title, fontsize=10)
    fig.suptitle(f"fusionkit up on {os.cpu_count()} cores: runs (dots) and medians (red)")
    save_figure(fig, path)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3, help="rounds of every variant (3)")
    ap.add_argument("--warmup", type=float, default=25.0, help="seconds before the window (25)")
    ap.add_argument("--window", type=float, default=30.0, help="seconds measured (30)")
    ap.add_argument(
        "--variant",
        action="append",
        choices=list(VARIANTS),
        help="run this variant (repeatable; default: all)",
    )
    ap.add_argument("--load", type=int, default=0, help="busy loops beside every run (0)")
    add_output_args(ap, "up", "1 round, 20 s warm-up, 10 s window, outputs in the temp dir")
    args = ap.parse_args()
    variants = args.variant or list(VARIANTS)
    if args.quick:
        args.rounds, args.warmup, args.window = 1, 20.0, 10.0
    json_path, png_path = output_paths(args, "up")
    runs = []
    with tempfile.TemporaryDirectory(prefix="bench-up-") as workdir:
        for r in range(args.rounds):
            for variant in variants:
                progress(f"round {r + 1}/{args.rounds}: {variant}")
                runs.append(one_run(variant, args, Path(workdir)))
                x = runs[-1]
                progress(
                    f"  stale {x['stale_pct']} %, images {x['images_per_s']}/s, "
                    f"first rigid body {x['first_rigid_body_s']} s, stop {x['stop_s']} s "
                    f"(code {x['stop_code']}), other load {x['load']['other_cores']} cores"
                )
    res = {
        **result_header("bench_up.py", "eclipse-zenoh"),
        "load_busy_loops": args.load,
        "warmup_s": args.warmup,
        "window_s": args.window,
        "variants": variants,
        "runs": runs,
        "summary": summarise(runs, variants),
    }
    beside = f", {args.load} busy loops beside" if args.load else ""
    print(
        f"fusionkit up, medians over {args.rounds} round(s), {args.window:.0f} s windows{beside}:"
    )
    head = ("variant", "late %", "images/s", "markers/s", "missed", "rigid/s")
    head += ("1st body s", "stop s", "clean", "mesh cores", "other")
    print("  " + "  ".join(f"{h:>16}" if i == 0 else f"{h:>10}" for i, h in enumerate(head)))
    for name, s in res["summary"].items():
        cells = [name] + [
            "-" if s[k] is None else f"{s[k]:g}"
            for k in (
                "stale_pct",
                "images_per_s",
                "marker_frames_per_s",
                "ticks_missed",
                "rigid_per_s",
                "first_rigid_body_s",
                "stop_s",
            )
        ]
        cells += [s["clean_stops"], f"{s['mesh_cores']}", f"{s['other_cores']}"]
        print("  " + "  ".join(f"{c:>16}" if i == 0 else f"{c:>10}" for i, c in enumerate(cells)))
    write_results(res, json_path, png_path, plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
