"""A soak of ``fusionkit up``: does any service's memory grow without bound? (issue 17)

Run: python bench/bench_soak.py [--minutes M] [--settle-min S] [--people N] [--no-markers]
[--quick] [--json PATH] [--png PATH]

Starts ``fusionkit up`` (its own free ports, a fresh state folder) with ``--people`` people
(3) and reads every supervised service's resident memory (``VmRSS`` of ``/proc/PID/status``)
every ``--every`` s. A service's **growth** is its largest RSS after ``--settle-min`` minutes
(2: caches, model sessions and the registrar's clouds filled) minus its RSS at that moment;
the slope is the least-squares line of the RSS over the same stretch (MB per minute). The
issue's target: every service within 50 MB of its value after the first 2 minutes over a
30-minute soak (``--quick``, what CI runs through tests/smoke/test_soak.py: 2 minutes in all,
settled after 1). Exits 1 when a service grew more than ``--limit-mb`` (50), or died.
Ctrl-C of ``up`` at the end, which must exit 0. Progress on stderr; results as JSON
(docs/bench-soak.json) and a chart of RSS over time (docs/img/bench-soak.png).
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from benchutil import (
    add_output_args,
    output_paths,
    progress,
    pyplot,
    result_header,
    save_figure,
    supervised_services,
    write_results,
)
from meshprocs import free_port


def rss_mb(pid: int) -> float | None:
    """Resident memory of ``pid`` in MB, or None when it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def soak(args: argparse.Namespace, workdir: Path) -> dict:
    state = Path(tempfile.mkdtemp(prefix="state-", dir=workdir))
    port, ports = free_port(), [str(free_port()) for _ in range(3)]
    cmd = [sys.executable, "-m", "fusionkit.cli", "up", "--port", str(port), "--people"]
    cmd += [str(args.people), "--http-port", ports[0], "--fusionkit-port", ports[1]]
    cmd += ["--sensor-port", ports[2], *(["--no-markers"] if args.no_markers else [])]
    env = {**os.environ, "FUSIONKIT_STATE_DIR": str(state)}
    samples: dict[str, list[tuple[float, float]]] = {}
    with open(state / "up.log", "w") as log:
        up = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
    t0 = time.monotonic()
    end = t0 + args.minutes * 60
    died: list[str] = []
    try:
        time.sleep(5)  # the children start
        pids = supervised_services(up.pid)
        progress(f"soak: {len(pids)} services: {', '.join(sorted(pids))}")
        shown = 0.0
        while time.monotonic() < end:
            t = (time.monotonic() - t0) / 60
            for name, pid in pids.items():
                mb = rss_mb(pid)
                if mb is None:
                    if name not in died:
                        died.append(name)
                        progress(f"soak: {name} (pid {pid}) is gone")
                    continue
                samples.setdefault(name, []).append((t, mb))
            if t - shown >= 1.0 or not shown:
                shown = t
                top = ", ".join(f"{n} {s[-1][1]:.0f}" for n, s in sorted(samples.items()))
                progress(f"soak: {t:.1f} / {args.minutes} min, RSS MB: {top}")
            time.sleep(args.every)
    finally:
        t_int = time.monotonic()
        up.send_signal(signal.SIGINT)
        try:
            code = up.wait(timeout=60)
        except subprocess.TimeoutExpired:
            up.kill()
            code = None
        stop_s = time.monotonic() - t_int
    services = {}
    for name, s in sorted(samples.items()):
        t, mb = np.array(s).T
        late = t >= args.settle_min
        if late.sum() < 2:
            continue
        settled = float(mb[late][0])
        slope = float(np.polyfit(t[late], mb[late], 1)[0])
        services[name] = {
            "rss_settled_mb": round(settled, 1),
            "rss_max_after_mb": round(float(mb[late].max()), 1),
            "growth_mb": round(float(mb[late].max()) - settled, 1),
            "slope_mb_per_min": round(slope, 2),
            "rss_start_mb": round(float(mb[0]), 1),
        }
    return {
        **result_header("bench_soak.py", "eclipse-zenoh"),
        "minutes": args.minutes,
        "settle_min": args.settle_min,
        "people": args.people,
        "markers": not args.no_markers,
        "limit_mb": args.limit_mb,
        "services": services,
        "died": died,
        "ctrl_c_exit": code,
        "ctrl_c_s": round(stop_s, 2),
        "samples": {n: [[round(a, 3), round(b, 1)] for a, b in s] for n, s in samples.items()},
    }


def plot(res: dict, path: Path) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for name, s in sorted(res["samples"].items()):
        t, mb = np.array(s).T
        ax.plot(t, mb, label=name)
    ax.axvline(res["settle_min"], color="grey", ls="--", lw=1)
    ax.set_xlabel("minutes since `fusionkit up`")
    ax.set_ylabel("resident memory (MB)")
    ax.set_title(
        f"fusionkit up, {res['people']} people, {'markers on' if res['markers'] else 'no markers'}"
        f": RSS of every service (growth limit {res['limit_mb']} MB after the dashed line)"
    )
    ax.legend(fontsize=7, ncol=2)
    save_figure(fig, path)


def main() -> int:
    # a SIGTERM (a job stopped) unwinds like Ctrl-C, so the mesh it started is stopped too
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, default=30.0)
    p.add_argument("--settle-min", type=float, default=2.0)
    p.add_argument("--every", type=float, default=5.0, help="seconds between readings (5)")
    p.add_argument("--people", type=int, default=3)
    p.add_argument("--no-markers", action="store_true")
    p.add_argument("--limit-mb", type=float, default=50.0)
    add_output_args(p, "soak", "2 minutes, settled after 1, outputs in the temp dir")
    args = p.parse_args()
    if args.quick:
        args.minutes, args.settle_min = 2.0, 1.0
    json_path, png_path = output_paths(args, "soak")
    with tempfile.TemporaryDirectory(prefix="fk-soak-") as workdir:
        res = soak(args, Path(workdir))
    write_results(res, json_path, png_path, plot)
    print(f"{'service':<16} {'settled MB':>10} {'growth MB':>10} {'MB/min':>8}")
    for name, s in res["services"].items():
        print(
            f"{name:<16} {s['rss_settled_mb']:>10.1f} {s['growth_mb']:>10.1f} "
            f"{s['slope_mb_per_min']:>8.2f}"
        )
    bad = [n for n, s in res["services"].items() if s["growth_mb"] > args.limit_mb]
    print(
        f"Ctrl-C: exit {res['ctrl_c_exit']} in {res['ctrl_c_s']} s; died: {res['died'] or 'none'}"
    )
    if bad or res["died"] or res["ctrl_c_exit"] != 0:
        print(f"FAILED: grew over {args.limit_mb} MB: {bad or 'none'}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
