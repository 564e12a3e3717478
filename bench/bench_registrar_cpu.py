"""The registrar's CPU once a rig is registered, with the solve back-off and without it.

Run: python bench/bench_registrar_cpu.py [--window S] [--quick] [--json PATH]

Each variant starts, on loopback (peer mode, multicast off, a free seed port, a fresh state
folder): mesh-clock (the seed), one simulated capture of the default rig (4 sensors, 1 person),
error-predict and the registrar; it waits until the registrar has registered every sensor,
then reads the registrar's CPU time (/proc) over ``--window`` seconds (60), and its solves.
Variants, in turn: ``--solve-interval-max 1`` (a solve every second, as before the back-off)
and the default (solves back off to 8 s apart while nothing changes). The capture and
error-predict's CPU over the same window are the baseline of the ratio. Writes
``docs/bench-registrar-cpu.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time

import benchutil
from benchutil import proc_cpu_s, progress, result_header, rounded_loadavg
from meshprocs import free_port

#: Seconds to wait for every sensor registered before a variant fails (a hang).
REGISTER_S = 240.0


def _service(module: str, seed: str, *args: str) -> list[str]:
    return [sys.executable, "-m", f"fusionkit_services.{module}", "--connect", seed,
            "--listen", "tcp/127.0.0.1:0", "--no-multicast", *args]  # fmt: skip


def _registered(seed: str) -> bool:
    out = subprocess.run(
        [sys.executable, "-m", "fusionkit.cli", "registration", "show", "--json", "--no-multicast",
         "--connect", seed],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    lines = out.stdout.splitlines()
    if out.returncode != 0 or not lines:
        return False
    payload = json.loads(lines[0])["payload"]
    payload = json.loads(payload) if isinstance(payload, str) else payload
    sensors = payload.get("sensors", [])
    return len(sensors) == 4 and all(s["status"] == "registered" for s in sensors)


def _solves(seed: str) -> int:
    out = subprocess.run(
        [sys.executable, "-m", "fusionkit.cli", "get", "fusionkit/stats/registrar/*",
         "--no-multicast", "--connect", seed],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    for line in out.stdout.splitlines():
        payload = json.loads(line)["payload"]
        payload = json.loads(payload) if isinstance(payload, str) else payload
        return int(payload["counters"].get("solves", 0))
    raise SystemExit(f"no registrar stats: {out.stdout!r} {out.stderr!r}")


def run_variant(name: str, extra: list[str], window_s: float) -> dict:
    seed = f"tcp/127.0.0.1:{free_port()}"
    with tempfile.TemporaryDirectory() as state:
        env = {**os.environ, "XDG_STATE_HOME": state}
        env = {k: v for k, v in env.items() if k != "FUSIONKIT_STATE_DIR"}
        argv = {
            "mesh-clock": [sys.executable, "-m", "fusionkit_services.mesh_clock", "--listen",
                           seed, "--no-multicast"],
            "kinect-capture": _service("kinect_capture", seed, "--source", "sim"),
            "error-predict": _service("error_predict", seed),
            "registrar": _service("registrar", seed, "--main-sensor", "kinect-0", *extra),
        }  # fmt: skip
        procs = {
            n: subprocess.Popen(a, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            for n, a in argv.items()
        }
        try:
            t0 = time.monotonic()
            while not _registered(seed):
                if time.monotonic() - t0 > REGISTER_S:
                    raise SystemExit(f"{name}: not registered within {REGISTER_S:.0f} s")
                time.sleep(2.0)
            took = time.monotonic() - t0
            progress(f"{name}: registered after {took:.0f} s; {window_s:.0f} s window")
            cpu0 = {n: proc_cpu_s(p.pid) for n, p in procs.items()}
            s0, w0 = _solves(seed), time.monotonic()
            time.sleep(window_s)
            cpu1 = {n: proc_cpu_s(p.pid) for n, p in procs.items()}
            s1, w1 = _solves(seed), time.monotonic()
        finally:
            for p in procs.values():
                p.send_signal(signal.SIGINT)
            for p in procs.values():
                try:
                    p.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
    wall = w1 - w0
    cores = {n: (cpu1[n] - cpu0[n]) / wall for n in procs}
    return {"registered_after_s": took, "window_s": wall, "cores": cores,
            "solves_per_min": (s1 - s0) / wall * 60}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--window", type=float, default=60.0, help="seconds measured (60)")
    benchutil.add_output_args(parser, "registrar-cpu", "20 s windows, results in the temp dir")
    args = parser.parse_args()
    window = 20.0 if args.quick else args.window
    json_path, _ = benchutil.output_paths(args, "registrar-cpu")
    res = result_header("bench_registrar_cpu.py", "eclipse-zenoh", "numpy", "scipy")
    res["loadavg_start"] = rounded_loadavg()
    variants = {"every_second": ["--solve-interval-max", "1"], "back_off": []}
    res["variants"] = {n: run_variant(n, extra, window) for n, extra in variants.items()}
    res["loadavg_end"] = rounded_loadavg()
    print("registrar once registered (4 simulated sensors, 1 person), cores over the window:")
    head = ("variant", "registrar", "capture", "e-predict", "solves/min")
    print("  {:14s} {:>9s} {:>8s} {:>9s} {:>10s}".format(*head))
    for n, v in res["variants"].items():
        c = v["cores"]
        print(f"  {n:14s} {c['registrar']:9.3f} {c['kinect-capture']:8.3f} "
              f"{c['error-predict']:9.3f} {v['solves_per_min']:10.1f}")  # fmt: skip
    a, b = (res["variants"][k]["cores"]["registrar"] for k in ("every_second", "back_off"))
    res["registrar_cpu_ratio"] = b / a if a else None
    print(f"  back-off / every second, registrar CPU: {res['registrar_cpu_ratio']:.2f}")
    benchutil.write_json(res, json_path)
    progress(f"wrote {json_path}")


if __name__ == "__main__":
    main()
