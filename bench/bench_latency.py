"""End to end: capture -> fused frame at a subscriber, beyond the fuser's delay, with 8 sensors.

Run: python bench/bench_latency.py [--people N,N,...] [--duration S] [--warmup S] [--seed N]
                                   [--quick] [--json PATH] [--png PATH]

Three OS processes on real Zenoh sessions, peer mode on tcp/127.0.0.1, multicast off:

* this process: the seed session (listens on a free port); a latched ``RegistrationMsg`` per
  sensor (status ``registered``, the scene's exact ``sensor2main``, kinect-0 the main sensor)
  on ``{p}/registration/{sensor}``; a plain Zenoh callback subscriber on ``{p}/fused/frame``
  and one on the floor's key, each noting ``time.time_ns()`` first and keeping the bytes
  (decoded after the run);
* the fuser service, ``python -m fusionkit_services.fuser --rate 30 --delay 0.035`` (its other
  settings the core's defaults; it hosts the mesh clock, so mesh time is ``time.time_ns`` of
  this machine, shared by all three processes: no clock offset);
* a publisher (multiprocessing, spawned) that stands for 8 capture nodes after the error model:
  every sensor at 30 fps with its own phase, a ``RatedFrameMsg`` per frame stamped
  ``t_capture_ns`` (and ``t_sent_ns``, ``t_rated_ns``) = now just before it is encoded and put
  on ``{p}/sensors/{sensor}/rated`` with the stream QoS (``stream_publisher``, as
  error-predict). The bodies are those of ``bench_fuser``'s synthetic scene (each sensor sees
  every person, in its camera frame, depth bias, noise, predicted errors 2-10 cm).

Per fused frame (``FusedFrameMsg``; ``t_ns`` = the tick's mesh time - ``delay_ns``), the tick is
``t_ns + delay_ns``, the moment the fuser asked for it, and:

* latency beyond the delay = receive time - tick: how long after its tick the frame reached the
  subscriber; split at ``t_published_ns`` (the fuser's stamp after fuse(), before encode) into
  tick -> published (``fuse()`` and building the message) and published -> received (encode,
  put, Zenoh);
* age of the newest input = receive time - the newest capture time, over all sensors, that had
  reached the fuser by the tick (captured before the tick minus this run's median floor
  latency): the fuser reads every sensor at ``t_ns + sensor_lag_s`` (30 ms after ``t_ns``,
  5 ms before the tick) between the frames on either side, so that newest frame is one it
  used (if it arrived).

Floor, in the same run and on the same sessions: the publisher process also puts, at 30 Hz
(between the sensors' frames), a payload as long as the median fused frame (learned in the
warm-up) with its send time in the first 8 bytes, on a bench key with the stream QoS; this
process's plain callback takes receive - send. Ratio = fused / floor at p50 and p99. Target:
p99 of the latency beyond the delay <= 5 ms. Every measured frame must hold one user per
person (reported; the run fails below 95 %). --people runs one fuser + publisher per count
(--warmup s once the fuser fuses everyone, then --duration s measured). The fuser's counters
(``{p}/stats/fuser/...``: frames in, ticks missed, drops) and the CPU of each process are
recorded, with the machine load. --quick: 1 person, 5 s, outputs in the temp dir.

Code: the publisher process in ``latency_publisher``, the scene in ``fuser_scene``, the process
helpers in ``meshprocs``; the seed process, the analysis, report and chart here.
"""

from __future__ import annotations

import argparse
import contextlib
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from array import array
from pathlib import Path

import benchutil
import numpy as np
import zenoh
from benchutil import LoadMeter, file_digests, positive_ints, progress, pyplot, save_figure, stats
from fuser_scene import FPS, fusion_sources, make_scene
from latency_publisher import FLOOR_KEY, HEADER, KEYS, N_SENSORS, RATE_HZ, publish
from meshprocs import BenchError, child_main, free_port, peer_settings

from fusionkit.mesh.bridge import LatchedPublisher
from fusionkit.mesh.messages import (
    Diversity,
    FusedFrameMsg,
    RegistrationMsg,
    ServiceStatsMsg,
)
from fusionkit.mesh.session import zenoh_config

PEOPLE = (1, 6)
DELAY_S = 0.035
DURATION_S = 20.0
WARMUP_S = 3.0
TARGET_P99_MS = 5.0
MIN_USERS_OK = 0.95
INSTANCE = "bench-latency"
FUSER_SERVICE = benchutil.ROOT / "services" / "fuser" / "service.py"


def _stats_ms(v_ns) -> dict:
    return stats(v_ns, 1e6, "ms", (50, 90, 99))


def _sources() -> dict:
    """The fusion core's and the fuser service's digests (which versions ran)."""
    return {**fusion_sources(), "fuser service.py": file_digests([FUSER_SERVICE])["service.py"]}


# ============================================================================ this process


def registration(sensor: str, rot, trans) -> RegistrationMsg:
    """What the registrar publishes for a registered sensor (kinect-0 is the main sensor)."""
    from fusionkit.geometry import RigidTransform

    main = "kinect-0"
    is_main = sensor == main
    T = (
        RigidTransform.identity(sensor, main)
        if is_main
        else RigidTransform(np.asarray(rot), np.asarray(trans), sensor, main)
    )
    return RegistrationMsg(
        sensor_id=sensor,
        main_sensor=main,
        status="registered",
        transform=T,
        source="main" if is_main else "skeleton",
        path=(sensor,) if is_main else (sensor, main),
        rms_cm=None if is_main else 1.0,
        samples=0 if is_main else 1000,
        diversity=Diversity((0.5, 0.3, 0.1), 6, False),
        frozen=False,
        revision=1,
        t_updated_ns=time.time_ns(),
    )


class _Recorder:
    """A plain callback: receive time first, then the bytes."""

    def __init__(self, floor: bool = False):
        self.t = array("q")
        self.payloads: list[bytes] = []
        self.floor = floor
        self.lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        t = time.time_ns()
        b = sample.payload.to_bytes()
        with self.lock:
            self.t.append(t)
            self.payloads.append(b[: HEADER.size] if self.floor else b)

    def since(self, k: int) -> tuple[np.ndarray, list[bytes]]:
        with self.lock:
            return np.frombuffer(self.t, np.int64)[k:].copy(), self.payloads[k:]

    def __len__(self) -> int:
        with self.lock:
            return len(self.t)


def _wait(pred, timeout_s: float, what: str, check=None) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if check is not None:
            check()
        if time.monotonic() > deadline:
            raise BenchError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.02)


def _fuser_stats(session) -> dict | None:
    for reply in session.get(KEYS.stats("fuser", INSTANCE), timeout=2.0):
        with contextlib.suppress(Exception):
            msg = ServiceStatsMsg.decode(reply.ok.payload.to_bytes())
            return {"counters": dict(msg.counters), "latency_ms": dict(msg.latency_ms)}
    return None


def run_people(people: int, warmup_s: float, duration_s: float, seed: int, log_dir: Path) -> dict:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    session = zenoh.open(zenoh_config(peer_settings(listen=endpoint)))
    fused, floor = _Recorder(), _Recorder(floor=True)
    subs = [
        session.declare_subscriber(KEYS.fused_frame(), fused),
        session.declare_subscriber(FLOOR_KEY, floor),
    ]
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    pub = ctx.Process(
        target=child_main,
        args=(publish, {"people": people, "seed": seed, "endpoint": endpoint}, child),
        name="bench-latency-publisher",
    )
    regs: list[LatchedPublisher] = []
    fuser = None
    log_path = log_dir / f"bench-latency-fuser-{people}.log"
    log = open(log_path, "w")  # noqa: SIM115 (closed in finally)
    try:
        pub.start()
        child.close()

        def child_msg(kind: str, timeout_s: float):
            if not parent.poll(timeout_s):
                raise BenchError(f"the publisher sent no {kind!r} in {timeout_s:g} s")
            msg = parent.recv()
            if msg[0] == "error":
                raise BenchError(f"the publisher failed:\n{msg[1]}")
            if msg[0] != kind:
                raise BenchError(f"expected {kind!r} from the publisher, got {msg[0]!r}")
            return msg[1]

        env = {k: v for k, v in os.environ.items() if not k.startswith("FUSIONKIT_")}
        cmd = [
            sys.executable, "-m", "fusionkit_services.fuser",
            "--rate", f"{RATE_HZ:g}", "--delay", f"{DELAY_S:g}",
            "--connect", endpoint, "--listen", "tcp/127.0.0.1:0", "--no-multicast",
            "--instance", INSTANCE, "--log-level", "WARNING",
        ]  # fmt: skip
        fuser = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)

        def alive() -> None:
            if fuser.poll() is not None:
                raise BenchError(f"the fuser exited with {fuser.returncode}; see {log_path}")

        _wait(lambda: len(fused) > 0, 30, "the fuser's first fused frame", alive)
        # Registrations: the scene's transforms (the publisher's scene, the same seed)
        scene_regs = _scene_registrations(people, seed)
        for sensor, (rot, trans) in scene_regs.items():
            lp = LatchedPublisher(session, KEYS.registration(sensor))
            lp.put(registration(sensor, rot, trans).encode())
            regs.append(lp)
        child_msg("ready", 60)
        progress(f"  {people} people: fuser up (pid {fuser.pid}), publisher playing")

        def fuses_everyone() -> bool:
            _, p = fused.since(max(len(fused) - 1, 0))
            if not p:
                return False
            m = FusedFrameMsg.decode(p[-1])
            return m.registered and len(m.users) == people

        _wait(fuses_everyone, 30, f"registered fused frames with {people} users", alive)
        time.sleep(warmup_s)
        _, recent = fused.since(max(len(fused) - 30, 0))
        size = int(np.median([len(p) for p in recent]))
        parent.send(("floor", size))
        time.sleep(0.5)
        k_fused, k_floor = len(fused), len(floor)
        stats0 = _fuser_stats(session)
        lm = LoadMeter({"fuser": fuser.pid, "publisher": pub.pid}, name="subscriber").start()
        t_start = time.time_ns()
        time.sleep(duration_s)
        t_end = time.time_ns()
        lm.stop()
        stats1 = _fuser_stats(session)
        parent.send(("stop",))
        result = child_msg("result", 30)
        alive()
    finally:
        for lp in regs:
            with contextlib.suppress(Exception):
                lp.close()
        if fuser is not None and fuser.poll() is None:
            fuser.send_signal(signal.SIGINT)
            try:
                fuser.wait(15)
            except subprocess.TimeoutExpired:
                fuser.kill()
                fuser.wait(5)
        log.close()
        pub.join(15)
        if pub.is_alive():
            pub.terminate()
            pub.join(5)
        for s in subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        session.close()
    t_f, p_f = fused.since(k_fused)
    t_fl, p_fl = floor.since(k_floor)
    keep = (t_f >= t_start) & (t_f < t_end)
    t_f = t_f[keep]
    p_f = [p for p, k in zip(p_f, keep, strict=True) if k]
    keep_fl = (t_fl >= t_start) & (t_fl < t_end)
    floor_lat = t_fl[keep_fl] - np.array(
        [HEADER.unpack_from(p)[0] for p, k in zip(p_fl, keep_fl, strict=True) if k], np.int64
    )
    return analyse(people, t_f, p_f, floor_lat, result, stats0, stats1, lm.result, size)


def _scene_registrations(people: int, seed: int) -> dict:
    """The sensors' sensor2main of the publisher's scene (generated alike: same seed)."""
    scene = make_scene(N_SENSORS, people, 1.0, seed)
    return {s: (T.rotation, T.translation) for s, T in scene.sensor2main.items()}


def analyse(people, t_recv, payloads, floor_lat, pub, stats0, stats1, load, size) -> dict:
    msgs = [FusedFrameMsg.decode(p) for p in payloads]
    d0 = time.perf_counter_ns()
    for p in payloads[:200]:
        FusedFrameMsg.decode(p)
    decode_ms = (time.perf_counter_ns() - d0) / max(min(len(payloads), 200), 1) / 1e6
    if not msgs:
        raise BenchError("no fused frame in the measured window")
    tick = np.array([m.t_ns + m.delay_ns for m in msgs], np.int64)
    published = np.array([m.t_published_ns for m in msgs], np.int64)
    beyond = t_recv - tick
    floor_p50_ns = float(np.median(floor_lat)) if len(floor_lat) else 0.0
    caps = np.sort(pub["captures"])
    # newest capture that reached the fuser by the tick (transit ~ this run's floor p50)
    k = np.searchsorted(caps, tick - floor_p50_ns, side="right") - 1
    newest = np.where(k >= 0, caps[np.maximum(k, 0)], 0)
    age = t_recv - newest
    users_ok = np.array([len(m.users) == people for m in msgs])
    seqs = np.array([m.seq for m in msgs])
    gaps = int(np.sum(np.diff(seqs) - 1)) if len(seqs) > 1 else 0
    counters = {}
    if stats0 and stats1:
        c0, c1 = stats0["counters"], stats1["counters"]
        counters = {k: c1.get(k, 0) - c0.get(k, 0) for k in sorted(c1)}
    out = {
        "people": people,
        "sensors": N_SENSORS,
        "fused_frames": len(msgs),
        "fused_payload_bytes_median": int(np.median([len(p) for p in payloads])),
        "floor_payload_bytes": size,
        "seq_gaps": gaps,
        "users_ok_share": float(users_ok.mean()),
        "beyond_delay": _stats_ms(beyond),
        "tick_to_published": _stats_ms(published - tick),
        "published_to_received": _stats_ms(t_recv - published),
        "newest_input_age": _stats_ms(age),
        "newest_input_age_at_tick": _stats_ms(tick - newest),
        "floor": _stats_ms(floor_lat),
        "ratio_p50": float(np.median(beyond) / np.median(floor_lat)) if len(floor_lat) else None,
        "ratio_p99": float(np.percentile(beyond, 99) / np.percentile(floor_lat, 99))
        if len(floor_lat)
        else None,
        "target_p99_ms": TARGET_P99_MS,
        "pass": bool(_stats_ms(beyond)["p99_ms"] <= TARGET_P99_MS),
        "decode_ms_per_frame": decode_ms,
        "publisher": {
            "frames_put": len(pub["captures"]),
            "encode": _stats_ms(pub["encode_ns"]),
            "floor_sent": pub["floor_sent"],
            "cycles": pub["cycles"],
        },
        "fuser_counters_in_window": counters,
        "fuser_latency_ms_at_end": (stats1 or {}).get("latency_ms"),
        "load": load,
        "beyond_delay_ms_all": [round(float(x) / 1e6, 4) for x in beyond],
        "floor_ms_all": [round(float(x) / 1e6, 4) for x in floor_lat],
    }
    if out["users_ok_share"] < MIN_USERS_OK:
        raise BenchError(
            f"{people} people: only {out['users_ok_share']:.0%} of the fused frames had "
            f"{people} users"
        )
    return out


# ============================================================================ report


def print_report(res: dict) -> None:
    c = res["config"]
    print(
        f"Capture -> fused frame at a subscriber, {c['sensors']} sensors at {c['fps']:g} fps, "
        f"fuser at {c['rate_hz']:g} Hz with delay {c['delay_ms']:g} ms (default core settings), "
        f"{c['duration_s']:g} s measured after {c['warmup_s']:g} s of warm-up, ms:"
    )
    print(
        "  beyond = receive - tick (tick = t_ns + delay); parts: tick -> t_published (fuse + "
        "message), t_published -> receive (encode, put, Zenoh); floor = bare put -> callback of "
        "a payload as long as the fused frame, same sessions, same run"
    )
    print(
        "  people frames  bytes   beyond p50    p99    max | tick->pub p50   p99 | "
        "pub->recv p50   p99 | floor p50   p99 | ratio p50  p99 | input age p50  p99 | users ok"
    )
    for d in res["runs"].values():
        b, tp, pr, fl, ag = (
            d["beyond_delay"],
            d["tick_to_published"],
            d["published_to_received"],
            d["floor"],
            d["newest_input_age"],
        )
        print(
            f"  {d['people']:>6} {d['fused_frames']:>6} {d['fused_payload_bytes_median']:>6} "
            f"{b['p50_ms']:12.2f} {b['p99_ms']:6.2f} {b['max_ms']:6.2f} | "
            f"{tp['p50_ms']:13.2f} {tp['p99_ms']:5.2f} | "
            f"{pr['p50_ms']:13.2f} {pr['p99_ms']:5.2f} | "
            f"{fl['p50_ms']:9.3f} {fl['p99_ms']:5.2f} | "
            f"{d['ratio_p50']:9.1f} {d['ratio_p99']:4.1f} | "
            f"{ag['p50_ms']:13.2f} {ag['p99_ms']:4.1f} | {d['users_ok_share'] * 100:6.1f} %"
        )
    print(
        "  (input age = receive - the newest capture that had reached the fuser by the tick, "
        "over all sensors: the delay's 35 ms are not in it, the read point is 5 ms before the tick)"
    )
    for d in res["runs"].values():
        ld, cn = d["load"], d["fuser_counters_in_window"]
        print(
            f"  {d['people']} people: target p99 <= {TARGET_P99_MS:g} ms -> "
            f"{'PASS' if d['pass'] else 'FAIL'} (p99 {d['beyond_delay']['p99_ms']:.2f} ms); "
            f"fuser in the window: frames_in {cn.get('frames_in', 0)}, frames_out "
            f"{cn.get('frames_out', 0)}, ticks_missed {cn.get('ticks_missed', 0)}, dropped "
            f"{cn.get('dropped', 0)}, seq gaps at the subscriber {d['seq_gaps']}; CPU fuser "
            f"{ld['fuser_cores']:.2f}, publisher {ld['publisher_cores']:.2f}, subscriber "
            f"{ld['subscriber_cores']:.2f}, other processes {ld['other_cores']:.2f} cores; "
            f"publisher encode p50 {d['publisher']['encode']['p50_ms']:.2f} ms; a consumer's "
            f"FusedFrameMsg.decode {d['decode_ms_per_frame']:.2f} ms"
        )
    benchutil.print_load(res["load"], f" (of {os.cpu_count()} cores)")
    if res["fusion_changed_during_run"]:
        print("WARNING: the fuser's or the core's files changed during the run")


def plot(res: dict, path: Path) -> None:
    plt = pyplot()

    fig, ax = plt.subplots(figsize=(8, 4.8))
    colors = ["#3182bd", "#e6550d", "#31a354", "#756bb1"]
    for color, d in zip(colors, res["runs"].values(), strict=False):
        for key, style, label in (
            ("beyond_delay_ms_all", "-", "fused: receive - tick"),
            ("floor_ms_all", "--", "floor: bare put -> callback"),
        ):
            v = np.sort(np.asarray(d[key]))
            if v.size:
                y = np.arange(1, v.size + 1) / v.size
                ax.plot(v, y, style, color=color, label=f"{label}, {d['people']} people")
    ax.axvline(TARGET_P99_MS, color="grey", ls="dotted")
    ax.axhline(0.99, color="grey", ls="dotted", lw=0.8)
    ax.text(TARGET_P99_MS, 0.02, f" target p99 {TARGET_P99_MS:g} ms", fontsize=7)
    ax.set_xscale("log")
    ax.set_xlabel("ms (log)")
    ax.set_ylabel("share of frames (CDF)")
    c = res["config"]
    ax.set_title(
        f"Capture -> fused frame beyond the {c['delay_ms']:g} ms delay, {c['sensors']} sensors, "
        f"{res['date'][:10]}",
        fontsize=9,
    )
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    save_figure(fig, path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--people", type=positive_ints, help=f"people counts ({','.join(map(str, PEOPLE))})"
    )
    parser.add_argument("--duration", type=float, help=f"measured seconds per run ({DURATION_S:g})")
    parser.add_argument("--warmup", type=float, help=f"seconds before measuring ({WARMUP_S:g})")
    parser.add_argument("--seed", type=int, default=0, help="scene seed (0)")
    benchutil.add_output_args(parser, "latency")
    args = parser.parse_args(argv)
    quick = args.quick
    tmp = Path(tempfile.gettempdir())
    json_path, png_path = benchutil.output_paths(args, "latency")
    people = args.people or ((1,) if quick else PEOPLE)
    duration = args.duration or (5.0 if quick else DURATION_S)
    warmup = args.warmup if args.warmup is not None else (1.0 if quick else WARMUP_S)

    sources = _sources()
    load_start = os.getloadavg()
    progress(
        f"load average {load_start}; {N_SENSORS} sensors, people {people}, {duration:g} s each"
    )
    runs = {}
    for p in people:
        runs[str(p)] = d = run_people(p, warmup, duration, args.seed, tmp)
        progress(
            f"  {p} people: beyond the delay p50 {d['beyond_delay']['p50_ms']:.2f} ms, p99 "
            f"{d['beyond_delay']['p99_ms']:.2f} ms; floor p50 {d['floor']['p50_ms']:.3f} ms"
        )
    load_end = os.getloadavg()
    res = {
        **benchutil.result_header(
            "bench_latency.py", "numpy", "scipy", "eclipse-zenoh", "orjson", "uvloop"
        ),
        "fusion_sources": sources,
        "fusion_changed_during_run": _sources() != sources,
        "config": {
            "quick": quick,
            "sensors": N_SENSORS,
            "people": list(people),
            "fps": FPS,
            "rate_hz": RATE_HZ,
            "delay_ms": DELAY_S * 1e3,
            "duration_s": duration,
            "warmup_s": warmup,
            "seed": args.seed,
            "fuser_command": "python -m fusionkit_services.fuser --rate 30 --delay 0.035 "
            "--connect tcp/127.0.0.1:<port> --listen tcp/127.0.0.1:0 --no-multicast",
        },
        "load": {
            "loadavg_start": benchutil.rounded_loadavg(load_start),
            "loadavg_end": benchutil.rounded_loadavg(load_end),
        },
        "runs": runs,
    }
    print_report(res)
    benchutil.write_results(res, json_path, png_path, plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
