"""The exporter: fused key -> WebSocket client latency beside a bare Zenoh subscriber, 100
stream clients at 30 Hz, and REST ``GET /frame`` requests per second.

Run: python bench/bench_exporter.py [--duration S] [--clients N] [--rest-clients N] [--quick]
                                    [--json PATH]

Three OS processes, Zenoh peer mode on tcp/127.0.0.1, multicast off:

* this process: the seed session and the publisher: a ``FusedFrameMsg`` of two users (the
  size of a real one, ~6 kB) on ``{p}/fused/frame`` at 30 Hz, stamped ``t_published_ns =
  time.time_ns()`` just before it is encoded (``t_ns`` = that minus ``delay_ns``);
* the exporter, ``python -m fusionkit_services.exporter`` on free ports (its CPU is read from
  /proc around each phase);
* the clients (multiprocessing, spawned, uvloop; the fanout's over ``--procs`` processes, 4):
  aiohttp WebSocket clients of
  ``/api/v1/stream`` and, in the same process, a bare Zenoh callback subscriber of the fused key
  (the floor). Both take ``time.time_ns()`` on arrival and read the frame's publication time
  from the head of the JSON (the WebSocket frame carries ``t_ns + delay_ns``); latency =
  arrival - publication. Same clock, same machine: no offset.

Phases (each after a 2 s warm-up): ``latency`` (1 stream client beside the floor, ``--rounds``
times: the p99 of one window swings with the machine's load), ``fanout``
(``--clients`` stream clients, 100: each client's share of the frames the floor got, latency
over all, the exporter's CPU), ``rest`` (``--rest-clients`` concurrent loops of ``GET /frame``,
then of ``GET /api/v1/frame``: requests per second). Targets (issue 14): latency p99 at most
1 ms above the floor's; none of the 100 clients starved (each >= 90 % of the frames).
``--quick``: 4 s phases, 20 clients, results in the temp dir.
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import benchutil
import numpy as np
import orjson
from benchutil import (
    cpu_s,
    pct,
    proc_cpu_s,
    progress,
    result_header,
    rounded_loadavg,
    system_busy_s,
)
from meshprocs import BenchError, child_main, free_port, peer_settings

from fusionkit.mesh.keys import KeySpace
from fusionkit.mesh.messages import FusedFrameMsg, FusedUserMsg
from fusionkit.mesh.session import zenoh_config
from fusionkit.skeleton import JOINT_COUNT

KEYS = KeySpace()
RATE_HZ = 30.0
DELAY_NS = 35_000_000
WARMUP_S = 2.0


def _frame(seq: int, rng: np.random.Generator) -> FusedFrameMsg:
    """Two users, every joint given, as the fuser publishes them; stamped now."""
    t_pub = time.time_ns()
    users = []
    for uid in (1, 2):
        p = rng.normal([0.5 * uid - 0.75, 0.0, 2.5], 0.3, (JOINT_COUNT, 3))
        q = rng.normal(size=(JOINT_COUNT, 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        e = rng.uniform(1, 8, JOINT_COUNT)
        c = np.full(JOINT_COUNT, 3, dtype=np.int64)
        users.append(FusedUserMsg(uid, t_pub - DELAY_NS, seq, p, q, e, c, ("kinect-0",)))
    return FusedFrameMsg(
        t_pub - DELAY_NS, seq, t_pub, DELAY_NS, RATE_HZ, "bone", "weighted", True,
        ("kinect-0", "kinect-1"), tuple(users),
    )  # fmt: skip


def _publish(session, stop: threading.Event) -> None:
    """30 Hz on a drift-free schedule, in a thread of this process."""
    pub = session.declare_publisher(KEYS.fused_frame())
    rng = np.random.default_rng(0)
    t0, k = time.monotonic(), 0
    while not stop.is_set():
        k += 1
        time.sleep(max(0.0, t0 + k / RATE_HZ - time.monotonic()))
        pub.put(_frame(k, rng).encode())
    pub.undeclare()


# -- the clients' process -----------------------------------------------------------------------

#: The clients read only the times they need from the head of each message (both JSON
#: encoders write these members first), so that 100 clients in a few processes cost little.
_PUBLISHED = re.compile(rb'"t_published_ns":(\d+)')
_T_NS, _DELAY_NS = re.compile(r'"t_ns":(\d+)'), re.compile(r'"delay_ns":(\d+)')


def _published_ns(payload: bytes) -> int:
    """A fused_frame's publication time (mesh JSON)."""
    m = _PUBLISHED.search(payload, 0, 200)
    assert m is not None, payload[:200]
    return int(m.group(1))


def _stream_published_ns(text: str) -> int:
    """A stream message's publication time: ``t_ns + delay_ns`` (the v1 frame's head)."""
    t, d = _T_NS.search(text, 0, 200), _DELAY_NS.search(text, 0, 200)
    assert t is not None and d is not None, text[:200]
    return int(t.group(1)) + int(d.group(1))


def _clients(args: dict, conn) -> None:
    """One phase in a fresh process: the floor subscriber and the phase's clients."""
    import zenoh

    try:
        import uvloop

        run = uvloop.run
    except ImportError:
        run = asyncio.run
    session = zenoh.open(zenoh_config(peer_settings(connect=args["seed"])))
    floor: list[tuple[int, int]] = []  # (arrival ns, latency ns)

    def on_sample(sample) -> None:
        t = time.time_ns()
        floor.append((t, t - _published_ns(sample.payload.to_bytes())))

    sub = session.declare_subscriber(KEYS.fused_frame(), on_sample) if args["floor"] else None
    try:
        out = run(_phase(args, floor, conn))
    finally:
        if sub is not None:
            sub.undeclare()
        session.close()
    conn.send(("ok", out))


async def _cpu(pid: int, t_start: int, t_end: int) -> dict:
    """Cores used between the wall times t_start and t_end: the exporter (``pid``), this
    process, and the rest of the machine; the load average at both ends."""
    await asyncio.sleep(max(0.0, (t_start - time.time_ns()) / 1e9))
    e0, c0, b0, l0 = proc_cpu_s(pid), cpu_s(), system_busy_s(), rounded_loadavg()
    await asyncio.sleep(max(0.0, (t_end - time.time_ns()) / 1e9))
    e, c, b = proc_cpu_s(pid) - e0, cpu_s() - c0, system_busy_s() - b0
    wall = (t_end - t_start) / 1e9
    return {
        "exporter_cores": round(e / wall, 3),
        "clients_cores": round(c / wall, 3),
        "other_cores": round(max(b - e - c, 0.0) / wall, 3),
        "loadavg_before": l0,
        "loadavg_after": rounded_loadavg(),
    }


async def _phase(args: dict, floor: list, conn) -> dict:
    """Connect the phase's clients, say ready, take the common start time, measure."""
    import aiohttp

    http, phase, duration = args["http"], args["phase"], args["duration"]
    loop = asyncio.get_running_loop()
    async with aiohttp.ClientSession() as client:
        url = http.replace("http://", "ws://") + "/api/v1/stream"
        n_ws = 0 if phase == "rest" else args["clients"]
        sockets = [await client.ws_connect(url, compress=0) for _ in range(n_ws)]
        per_client: list[list[int]] = [[] for _ in sockets]
        times: dict[str, int] = {}

        async def stream(ws, lat: list[int]) -> None:
            """Read every frame (also before the window, so nothing piles up); keep the
            latencies of those that arrive in it."""
            async with ws:
                async for msg in ws:
                    t = time.time_ns()
                    if "start" in times and times["start"] <= t < times["end"]:
                        lat.append(t - _stream_published_ns(msg.data))
                    if "end" in times and t >= times["end"]:
                        return

        readers = [
            asyncio.ensure_future(stream(ws, lat))
            for ws, lat in zip(sockets, per_client, strict=True)
        ]
        conn.send(("ready", None))
        # the same start for every client process, WARMUP_S after all were ready
        t_start = await loop.run_in_executor(None, conn.recv)
        t_end = t_start + int(duration * 1e9)
        times.update(start=t_start, end=t_end)
        span = int(duration * 1e9)
        t_cpu_end = t_end + int(WARMUP_S * 1e9) + span if phase == "rest" else t_end
        cpu = asyncio.ensure_future(_cpu(args["exporter_pid"], t_start, t_cpu_end))
        if phase == "rest":
            out = await _rest(client, http, args["clients"], t_start, t_end)
            return {**out, "load": await cpu}
        await asyncio.gather(*readers)
    window = [lat for t, lat in floor if t_start <= t < t_end]
    return {"floor": window, "clients": per_client, "load": await cpu}


async def _rest(client, http: str, n: int, t_start: int, t_end: int) -> dict:
    out = {}
    for path in ("/frame", "/api/v1/frame"):
        lat: list[int] = []

        async def loop(path: str = path, lat: list[int] = lat, t0_ns: int = t_start,
                       t1_ns: int = t_end) -> None:  # fmt: skip
            while time.time_ns() < t1_ns:
                t0 = time.perf_counter_ns()
                async with client.get(http + path) as r:
                    await r.read()
                    assert r.status == 200, r.status
                if time.time_ns() >= t0_ns:
                    lat.append(time.perf_counter_ns() - t0)

        await asyncio.gather(*(loop() for _ in range(n)))
        out[path] = {"requests": len(lat), "latency_ns": lat, "seconds": (t_end - t_start) / 1e9}
        span = t_end - t_start
        t_start, t_end = t_end + int(WARMUP_S * 1e9), t_end + int(WARMUP_S * 1e9) + span
    return out


# -- this process ---------------------------------------------------------------------------


def _exporter(seed: str, http_port: int, nice: int = 0) -> subprocess.Popen:
    argv = [
        sys.executable, "-m", "fusionkit_services.exporter", "--connect", seed,
        "--listen", "tcp/127.0.0.1:0", "--no-multicast", "--instance", "bench",
        "--http-port", str(http_port), "--fusionkit-port", str(free_port()),
        "--sensor-port", str(free_port()), "--max-clients", "1000",
    ]  # fmt: skip
    log = tempfile.TemporaryFile()  # noqa: SIM115 (closed with the process, by the OS)
    if nice:  # nice(1) execs the exporter: the same pid
        argv = ["nice", "-n", str(nice), *argv]
    proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT)
    proc.log = log  # type: ignore[attr-defined]
    url = f"http://127.0.0.1:{http_port}/api/v1/health"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            log.seek(0)
            raise BenchError(f"the exporter exited: {log.read().decode()[-2000:]}")
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if orjson.loads(r.read())["frame"] is not None:
                    return proc
        except OSError:
            pass
        time.sleep(0.2)
    raise BenchError("the exporter did not serve a fused frame within 60 s")


def _run_phase(args: dict, procs: int = 1) -> tuple[dict, dict]:
    """The phase's clients spread over ``procs`` processes (the first one also runs the floor
    subscriber); they start measuring together, WARMUP_S after all are ready."""
    ctx = mp.get_context("spawn")
    n = args["clients"]
    shares = [n // procs + (i < n % procs) for i in range(procs)]
    running = []
    for i, k in enumerate(shares):
        parent, child = ctx.Pipe()
        proc = ctx.Process(
            target=child_main, args=(_clients, {**args, "clients": k, "floor": i == 0}, child)
        )
        proc.start()
        child.close()
        running.append((proc, parent))
    for _proc, parent in running:
        if not parent.poll(120) or parent.recv()[0] != "ready":
            raise BenchError(f"phase {args['phase']}: a client process did not start")
    t_start = time.time_ns() + int(WARMUP_S * 1e9)
    for _proc, parent in running:
        parent.send(t_start)
    outs = []
    for proc, parent in running:
        if not parent.poll(args["duration"] * 2 + 180):
            proc.kill()
            raise BenchError(f"phase {args['phase']}: no result")
        status, out = parent.recv()
        proc.join(30)
        if status != "ok":
            raise BenchError(out)
        outs.append(out)
    first = outs[0]
    load = first.pop("load")
    others = [o.pop("load") for o in outs[1:]]
    # the other client processes are the benchmark's, not the machine's other load
    extra = sum(o["clients_cores"] for o in others)
    load["clients_cores"] = round(load["clients_cores"] + extra, 3)
    load["other_cores"] = round(max(load["other_cores"] - extra, 0.0), 3)
    load["client_processes"] = procs
    if "clients" in first:
        first["clients"] = [c for o in outs for c in o["clients"]]
    return first, load


def _ms(values) -> dict:
    v = np.asarray(values, dtype=np.float64) / 1e6
    return {"n": int(v.size), "p50_ms": pct(v, 50), "p99_ms": pct(v, 99), "max_ms": float(v.max())}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--duration", type=float, default=20.0, help="seconds per phase (20)")
    p.add_argument("--rounds", type=int, default=3, help="rounds of the latency phase (3)")
    p.add_argument("--clients", type=int, default=100, help="stream clients in fanout (100)")
    p.add_argument("--rest-clients", type=int, default=8, help="concurrent GET loops (8)")
    p.add_argument(
        "--procs", type=int, default=4, help="processes the fanout's clients are spread over (4)"
    )
    p.add_argument(
        "--exporter-nice",
        type=int,
        default=0,
        help="run the exporter at this niceness (negative: before other work; needs root)",
    )
    p.add_argument("--quick", action="store_true", help="4 s phases, 20 clients, temp dir")
    p.add_argument("--json", type=Path, help="result file (docs/bench-exporter.json)")
    a = p.parse_args()
    if a.quick:
        a.duration, a.clients, a.rounds = 4.0, 20, 1
    out_path = a.json or (
        Path(tempfile.gettempdir()) / "bench-exporter-quick.json"
        if a.quick
        else benchutil.ROOT / "docs" / "bench-exporter.json"
    )
    import zenoh

    seed = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh.open(zenoh_config(peer_settings(listen=seed)))
    stop = threading.Event()
    publisher = threading.Thread(target=_publish, args=(session, stop), daemon=True)
    publisher.start()
    http_port = free_port()
    progress(f"starting the exporter (seed {seed}, http {http_port})")
    exporter = _exporter(seed, http_port, a.exporter_nice)
    http = f"http://127.0.0.1:{http_port}"
    res = {**result_header("bench_exporter.py", "aiohttp", "eclipse-zenoh", "uvloop")}
    res["exporter_nice"] = a.exporter_nice
    base = {"seed": seed, "http": http, "duration": a.duration, "exporter_pid": exporter.pid}
    try:
        rounds = []
        for k in range(a.rounds):
            progress(f"latency {k + 1}/{a.rounds}: 1 stream client beside the bare subscriber")
            out, load = _run_phase({**base, "phase": "latency", "clients": 1})
            r = {"floor": _ms(out["floor"]), "ws": _ms(out["clients"][0]), "load": load}
            r["p50_above_ms"] = r["ws"]["p50_ms"] - r["floor"]["p50_ms"]
            r["p99_above_ms"] = r["ws"]["p99_ms"] - r["floor"]["p99_ms"]
            rounds.append(r)
        res["latency"] = {
            "rounds": rounds,
            "p50_above_ms_median": float(np.median([r["p50_above_ms"] for r in rounds])),
            "p99_above_ms_median": float(np.median([r["p99_above_ms"] for r in rounds])),
            "load": rounds[0]["load"],
        }
        progress(f"fanout: {a.clients} stream clients")
        out, load = _run_phase({**base, "phase": "fanout", "clients": a.clients}, a.procs)
        got = np.array([len(c) for c in out["clients"]])
        n_floor = len(out["floor"])
        res["fanout"] = {
            "clients": a.clients,
            "floor": _ms(out["floor"]),
            "ws": _ms([x for c in out["clients"] for x in c]),
            "frames_floor": n_floor,
            "share_min": float(got.min() / max(n_floor, 1)),
            "share_median": float(np.median(got) / max(n_floor, 1)),
            "starved": int((got < 0.9 * n_floor).sum()),
            "exporter_cores": load["exporter_cores"],
            "clients_cores": load["clients_cores"],
            "load": load,
        }
        progress(f"rest: {a.rest_clients} concurrent GET loops")
        out, load = _run_phase({**base, "phase": "rest", "clients": a.rest_clients})
        res["rest"] = {
            path: {
                "requests_per_s": r["requests"] / r["seconds"],
                "latency": _ms(r["latency_ns"]),
            }
            for path, r in out.items()
        }
        res["rest"]["clients"] = a.rest_clients
        res["rest"]["load"] = load
        with urllib.request.urlopen(http + "/api/v1/health", timeout=10) as r:
            res["exporter_counters"] = orjson.loads(r.read())["exporter"]
    finally:
        exporter.terminate()
        exporter.wait(20)
        stop.set()
        publisher.join(5)
        session.close()
    _report(res)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(orjson.dumps(res, option=orjson.OPT_INDENT_2).decode() + "\n")
    progress(f"wrote {out_path}")
    return 0


def _report(res: dict) -> None:
    lat, fan, rest = res["latency"], res["fanout"], res["rest"]

    def row(name: str, s: dict) -> str:
        return f"  {name:<36} {s['p50_ms']:7.3f} {s['p99_ms']:8.3f} {s['max_ms']:8.2f} {s['n']:7d}"

    print("fused key -> client latency (ms), 30 Hz, 2 users (~6 kB frames):")
    print(f"  {'':<36} {'p50':>7} {'p99':>8} {'max':>8} {'frames':>7}")
    for k, r in enumerate(lat["rounds"]):
        print(row(f"round {k + 1}: bare Zenoh subscriber", r["floor"]))
        print(row(f"round {k + 1}: /api/v1/stream", r["ws"]))
        print(
            f"  {'':<28} above the floor: p50 {r['p50_above_ms']:+.3f}, p99 "
            f"{r['p99_above_ms']:+.3f} ms; other processes {r['load']['other_cores']} cores"
        )
    above = lat["p99_above_ms_median"]
    verdict = "PASS" if above <= 1.0 else "FAIL"
    print(
        f"  median over rounds: p50 {lat['p50_above_ms_median']:+.3f} ms, p99 {above:+.3f} ms "
        f"above the floor (target p99 <= +1 ms: {verdict})"
    )
    print(f"{fan['clients']} stream clients at 30 Hz:")
    print(row("bare Zenoh subscriber", fan["floor"]))
    print(row(f"{fan['clients']} clients (all frames)", fan["ws"]))
    print(
        f"  each client's share of the floor's {fan['frames_floor']} frames: min "
        f"{fan['share_min']:.1%}, median {fan['share_median']:.1%}; starved (< 90 %): "
        f"{fan['starved']}; CPU: exporter {fan['exporter_cores']:.2f} cores, the clients "
        f"{fan['clients_cores']:.2f} ({fan['load']['client_processes']} processes)"
    )
    print(f"REST, {rest['clients']} concurrent clients:")
    for path in ("/frame", "/api/v1/frame"):
        r = rest[path]
        print(
            f"  GET {path:<14} {r['requests_per_s']:8.0f} requests/s, latency p50 "
            f"{r['latency']['p50_ms']:.2f} ms, p99 {r['latency']['p99_ms']:.2f} ms"
        )
    print(
        f"load average before {lat['load']['loadavg_before']}, after "
        f"{rest['load']['loadavg_after']}; other processes used {lat['load']['other_cores']}, "
        f"{fan['load']['other_cores']}, {rest['load']['other_cores']} cores (by phase)"
    )


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
