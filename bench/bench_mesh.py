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
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import datetime
import json
import multiprocessing as mp
import os
import platform
import socket
import struct
import sys
import tempfile
import threading
import time
import traceback
from array import array
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from benchutil import cpu_s, progress, system_busy_s, versions

from fusionkit.mesh.bridge import AsyncSubscriber, stream_publisher
from fusionkit.mesh.keys import KeySpace
from fusionkit.mesh.messages import BodyFrameMsg
from fusionkit.mesh.session import MeshSettings, close_session, open_session, zenoh_config

FPS = 30
SENSOR_COUNTS = (4, 16)
MODES = ("floor", "ours")
#: floor payload header: t_sent_ns (int64), sensor index (uint32), seq (uint32), little-endian.
HEADER = struct.Struct("<qII")
#: A 19-digit send time, so the pre-encoded (floor) JSON is as long as ours.
_T_SENT_PLACEHOLDER = 1_700_000_000_000_000_000
#: Capture age given to stamped frames (the service stamps with the converted capture time).
_CAPTURE_AGE_NS = 40_000_000
#: Credit-based flood: frames in flight at most, and how often the subscriber acks.
CREDIT_WINDOW = 128
ACK_EVERY = 16
SUB_MAXLEN = 256  # AsyncSubscriber's default buffer

KEYS = KeySpace()
ACK_KEY = "fusionkit/bench/ack"

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_JSON = ROOT / "docs" / "bench-mesh.json"
DEFAULT_PNG = ROOT / "docs" / "img" / "bench-mesh.png"


class BenchError(RuntimeError):
    """A benchmark process failed, timed out or exited early."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _settings(*, listen: str | None = None, connect: str | None = None) -> MeshSettings:
    return MeshSettings(
        mode="peer",
        listen=(listen,) if listen else ("tcp/127.0.0.1:0",),
        connect=(connect,) if connect else (),
        multicast=False,
    )


def _pct_ms(values_ns: np.ndarray, q: float) -> float:
    return float(np.percentile(values_ns, q) / 1e6) if len(values_ns) else float("nan")


# ============================================================================ payloads


def make_payloads(n_sensors: int, per_sensor: int) -> list[list[bytes]]:
    """``per_sensor`` real 1-body BodyFrameMsg encodings per sensor of the default rig."""
    from fusionkit.sim.rig import RigSimulator, default_rig

    sim = RigSimulator(default_rig(n_sensors=n_sensors, n_people=1, seed=0))
    out: list[list[bytes]] = [[] for _ in range(n_sensors)]
    while min(len(p) for p in out) < per_sensor:
        chunk = sim.step(5.0)
        for i in range(n_sensors):
            for frame in chunk.sensors[f"kinect-{i}"].body_frames():
                if len(frame.bodies) == 1 and len(out[i]) < per_sensor:
                    out[i].append(BodyFrameMsg(frame, t_sent_ns=_T_SENT_PLACEHOLDER).encode())
    return out


def _schedule(n_sensors: int, n_frames: int) -> list[tuple[int, int, int]]:
    """(offset ns, sensor index, seq) of every frame, sorted by offset: 30 fps per sensor,
    sensor i's phase i/n of the period."""
    period = 1e9 / FPS
    return sorted(
        (round(k * period + i * period / n_sensors), i, k)
        for i in range(n_sensors)
        for k in range(n_frames)
    )


# ============================================================================ child processes


def _child_main(role: str, args: dict, conn) -> None:
    """Entry point of every benchmark process: run `role`, report an error to the parent."""
    try:
        ROLES[role](args, conn)
    except BaseException:
        with contextlib.suppress(Exception):
            conn.send(("error", traceback.format_exc()))
        raise SystemExit(1) from None
    finally:
        conn.close()


class _Control:
    """Child side: a thread reading the parent's control messages ("mark", "stop").

    on_stop runs on that thread (for asyncio: it must use call_soon_threadsafe). An EOF (the
    parent died) counts as a stop.
    """

    def __init__(self, conn, on_stop) -> None:
        self.cpu_mark: float | None = None
        self._conn = conn
        self._on_stop = on_stop
        self._thread = threading.Thread(target=self._run, name="control", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            try:
                msg = self._conn.recv()
            except (EOFError, OSError):
                msg = "stop"
            if msg == "mark":
                self.cpu_mark = cpu_s()
            elif msg == "stop":
                self.cpu_stop = cpu_s()
                self._on_stop()
                return


def _wait_matching_sync(pubs, timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not all(p.matching_status.matching for p in pubs):
        if time.monotonic() > deadline:
            raise BenchError(f"no subscriber matched the publishers within {timeout_s:.0f} s")
        time.sleep(0.01)


async def _wait_matching(pubs, timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not all(p.matching_status.matching for p in pubs):
        if time.monotonic() > deadline:
            raise BenchError(f"no subscriber matched the publishers within {timeout_s:.0f} s")
        await asyncio.sleep(0.01)


def _floor_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A bare Zenoh publisher with stream_publisher's QoS (and encoding, so the wire matches)."""
    return session.declare_publisher(
        key,
        encoding=zenoh.Encoding.APPLICATION_JSON,
        congestion_control=zenoh.CongestionControl.DROP,
        priority=zenoh.Priority.DATA_HIGH,
        express=False,
    )


def _undeclare_all(entities) -> None:
    for e in entities:
        with contextlib.suppress(Exception):
            e.undeclare()


# ---------------------------------------------------------------- latency: publishers


def _pub_result(late: array, encode: array, sent: int, cpu0: float) -> dict:
    late_a = np.frombuffer(late, dtype=np.int64)
    enc_a = np.frombuffer(encode, dtype=np.int64)
    return {
        "sent": sent,
        "cpu_s": cpu_s() - cpu0,
        "late_p50_ms": _pct_ms(late_a, 50),
        "late_p99_ms": _pct_ms(late_a, 99),
        "encode_p50_ms": _pct_ms(enc_a, 50) if len(enc_a) else None,
        "encode_p99_ms": _pct_ms(enc_a, 99) if len(enc_a) else None,
    }


def role_lat_pub_floor(a: dict, conn) -> None:
    payloads: list[list[bytes]] = a["payloads"]
    keys = [KEYS.sensor_bodies(f"kinect-{i}") for i in range(a["sensors"])]
    plan = _schedule(a["sensors"], a["frames"])
    session = zenoh.open(zenoh_config(_settings(connect=a["endpoint"])))
    pubs: list = []
    try:
        pubs = [_floor_publisher(session, k) for k in keys]
        _wait_matching_sync(pubs)
        time.sleep(0.2)
        conn.send(("ready", None))
        cpu0 = cpu_s()
        late = array("q")
        t0 = time.time_ns() + 50_000_000
        for off, i, k in plan:
            wait_ns = t0 + off - time.time_ns()
            if wait_ns > 0:
                time.sleep(wait_ns / 1e9)
            now = time.time_ns()
            frames = payloads[i]
            pubs[i].put(HEADER.pack(now, i, k) + frames[k % len(frames)])
            late.append(now - t0 - off)
        time.sleep(0.5)  # let the last frames arrive before the parent stops the subscriber
        conn.send(("result", _pub_result(late, array("q"), len(plan), cpu0)))
    finally:
        _undeclare_all(pubs)
        session.close()


def role_lat_pub_ours(a: dict, conn) -> None:
    import uvloop

    uvloop.run(_lat_pub_ours(a, conn))


async def _lat_pub_ours(a: dict, conn) -> None:
    frames = [[BodyFrameMsg.decode(p).frame for p in sensor] for sensor in a["payloads"]]
    keys = [KEYS.sensor_bodies(f"kinect-{i}") for i in range(a["sensors"])]
    plan = _schedule(a["sensors"], a["frames"])
    session = await open_session(_settings(connect=a["endpoint"]))
    pubs: list = []
    try:
        pubs = [stream_publisher(session, k) for k in keys]
        await _wait_matching(pubs)
        await asyncio.sleep(0.2)
        conn.send(("ready", None))
        cpu0 = cpu_s()
        late, encode = array("q"), array("q")
        t0 = time.time_ns() + 50_000_000
        for off, i, k in plan:
            # As kinect-capture's loop: sleep until due, stamp, encode with t_sent, put.
            wait_ns = t0 + off - time.time_ns()
            if wait_ns > 0:
                await asyncio.sleep(wait_ns / 1e9)
            now = time.time_ns()
            f = frames[i][k % len(frames[i])]
            stamped = dataclasses.replace(f, seq=k, t_capture_ns=now - _CAPTURE_AGE_NS)
            payload = BodyFrameMsg(frame=stamped, t_sent_ns=now).encode()
            t_encoded = time.time_ns()
            pubs[i].put(payload)
            late.append(now - t0 - off)
            encode.append(t_encoded - now)
        await asyncio.sleep(0.5)
        conn.send(("result", _pub_result(late, encode, len(plan), cpu0)))
    finally:
        _undeclare_all(pubs)
        await close_session(session)


# ---------------------------------------------------------------- latency: subscribers


def role_lat_sub_floor(a: dict, conn) -> None:
    session = zenoh.open(zenoh_config(_settings(listen=a["endpoint"])))
    sub = None
    try:
        sensor, seq, lat = array("q"), array("q"), array("q")

        def on_sample(sample: zenoh.Sample) -> None:
            t = time.time_ns()
            t_sent, i, k = HEADER.unpack_from(sample.payload.to_bytes())
            sensor.append(i)
            seq.append(k)
            lat.append(t - t_sent)

        sub = session.declare_subscriber(KEYS.sensor_bodies(), on_sample)
        conn.send(("ready", None))
        stopped = threading.Event()
        control = _Control(conn, stopped.set)
        stopped.wait()
        sub.undeclare()
        sub = None
        cpu = control.cpu_stop - (control.cpu_mark or control.cpu_stop)
        conn.send(
            (
                "result",
                {
                    "sensor": np.frombuffer(sensor, dtype=np.int64).copy(),
                    "seq": np.frombuffer(seq, dtype=np.int64).copy(),
                    "latency_ns": np.frombuffer(lat, dtype=np.int64).copy(),
                    "cpu_s": cpu,
                    "bridge_dropped": 0,
                },
            )
        )
    finally:
        if sub is not None:
            _undeclare_all([sub])
        session.close()


def role_lat_sub_ours(a: dict, conn) -> None:
    import uvloop

    uvloop.run(_lat_sub_ours(a, conn))


async def _lat_sub_ours(a: dict, conn) -> None:
    loop = asyncio.get_running_loop()
    index = {f"kinect-{i}": i for i in range(16)}
    session = await open_session(_settings(listen=a["endpoint"]))
    sub = None
    try:
        sub = AsyncSubscriber(session, KEYS.sensor_bodies())
        cols = {
            name: array("q") for name in ("sensor", "seq", "t_sent", "t_cb", "t_loop", "t_done")
        }

        async def consume() -> None:
            c_sensor, c_seq, c_sent = cols["sensor"], cols["seq"], cols["t_sent"]
            c_cb, c_loop, c_done = cols["t_cb"], cols["t_loop"], cols["t_done"]
            async for r in sub:
                t_loop = time.time_ns()
                msg = BodyFrameMsg.decode(r.payload)
                t_done = time.time_ns()
                c_sensor.append(index[msg.frame.sensor_id])
                c_seq.append(msg.frame.seq)
                c_sent.append(msg.t_sent_ns)
                c_cb.append(r.t_received_ns)
                c_loop.append(t_loop)
                c_done.append(t_done)

        task = loop.create_task(consume())
        stop = asyncio.Event()
        conn.send(("ready", None))
        control = _Control(conn, lambda: loop.call_soon_threadsafe(stop.set))
        await stop.wait()
        dropped = sub.dropped
        sub.close()
        await task
        arr = {k: np.frombuffer(v, dtype=np.int64).copy() for k, v in cols.items()}
        conn.send(
            (
                "result",
                {
                    "sensor": arr["sensor"],
                    "seq": arr["seq"],
                    "latency_ns": arr["t_done"] - arr["t_sent"],
                    "wire_ns": arr["t_cb"] - arr["t_sent"],
                    "handoff_ns": arr["t_loop"] - arr["t_cb"],
                    "decode_ns": arr["t_done"] - arr["t_loop"],
                    "cpu_s": control.cpu_stop - (control.cpu_mark or control.cpu_stop),
                    "bridge_dropped": dropped,
                },
            )
        )
    finally:
        if sub is not None:
            sub.close()
        await close_session(session)


# ---------------------------------------------------------------- capacity: capture


def role_sink(a: dict, conn) -> None:
    """Subscribe to every sensor's bodies with a counting callback (so puts really go out)."""
    session = zenoh.open(zenoh_config(_settings(listen=a["endpoint"])))
    sub = None
    try:
        count = [0]

        def on_sample(_sample: zenoh.Sample) -> None:
            count[0] += 1

        sub = session.declare_subscriber(KEYS.sensor_bodies(), on_sample)
        conn.send(("ready", None))
        stopped = threading.Event()
        _Control(conn, stopped.set)
        stopped.wait()
        sub.undeclare()
        sub = None
        conn.send(("result", {"received": count[0]}))
    finally:
        if sub is not None:
            _undeclare_all([sub])
        session.close()


def role_capture(a: dict, conn) -> None:
    """The capture path without pacing: simulate -> stamp -> encode -> put, each part timed."""
    from fusionkit.capture.sim import SimulatedRigSource
    from fusionkit.sim.rig import default_rig

    n = a["sensors"]
    spec = default_rig(n_sensors=n, n_people=1, seed=0)
    session = zenoh.open(zenoh_config(_settings(connect=a["endpoint"])))
    pubs: dict = {}
    source = None
    try:
        pubs = {
            s.sensor_id: stream_publisher(session, KEYS.sensor_bodies(s.sensor_id))
            for s in spec.sensors
        }
        _wait_matching_sync(list(pubs.values()))
        conn.send(("ready", None))
        start = time.time_ns()
        source = SimulatedRigSource(spec, start_wall_ns=start, publish_truth=False)
        events = iter(source.events())
        warm_end = start + int(a["warmup_s"] * 1e9)
        end = warm_end + int(a["sim_s"] * 1e9)
        offset = 12_345_678  # a clock offset, as ClockSync.to_mesh would add
        t_sim = t_encode = t_put = 0.0  # CPU seconds of this (the capture) thread
        frames = bodies = puts = 0
        wall0 = cpu0 = None
        tt = time.thread_time
        while True:
            c0 = tt()
            ev = next(events)
            c1 = tt()
            if ev.due_ns >= warm_end and wall0 is None:
                wall0, cpu0 = time.perf_counter(), cpu_s()  # measure from this event on
            if ev.due_ns > end:
                break
            frame = ev.frame
            stamped = dataclasses.replace(frame, t_capture_ns=frame.t_capture_ns + offset)
            payload = BodyFrameMsg(frame=stamped, t_sent_ns=time.time_ns() + offset).encode()
            c2 = tt()
            pubs[frame.sensor_id].put(payload)
            c3 = tt()
            puts += 1
            if wall0 is not None:
                t_sim += c1 - c0
                t_encode += c2 - c1
                t_put += c3 - c2
                frames += 1
                bodies += len(frame.bodies)
        wall = time.perf_counter() - wall0
        cpu = cpu_s() - cpu0
        time.sleep(0.5)
        conn.send(
            (
                "result",
                {
                    "sensors": n,
                    "sim_s": a["sim_s"],
                    "wall_s": wall,
                    "cpu_s": cpu,
                    "frames": frames,
                    "frames_with_body": bodies,
                    "puts_total": puts,
                    "sim_cpu_s": t_sim,
                    "encode_cpu_s": t_encode,
                    "put_cpu_s": t_put,
                },
            )
        )
    finally:
        if source is not None:
            source.close()
        _undeclare_all(pubs.values())
        session.close()


# ---------------------------------------------------------------- capacity: decode


def role_flood_pub(a: dict, conn) -> None:
    """Put pre-encoded frames round-robin on the sensors' keys (BLOCK) as fast as allowed."""
    payloads: list[list[bytes]] = a["payloads"]
    n = len(payloads)
    credit = a["credit"]
    session = zenoh.open(zenoh_config(_settings(connect=a["endpoint"])))
    pubs: list = []
    ack_sub = None
    try:
        acked = [0]
        cond = threading.Condition()

        def on_ack(sample: zenoh.Sample) -> None:
            value = int.from_bytes(sample.payload.to_bytes(), "little")
            with cond:
                if value > acked[0]:
                    acked[0] = value
                    cond.notify()

        if credit:
            ack_sub = session.declare_subscriber(ACK_KEY, on_ack)
        pubs = [
            session.declare_publisher(
                KEYS.sensor_bodies(f"kinect-{i}"),
                encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.BLOCK,
                priority=zenoh.Priority.DATA_HIGH,
            )
            for i in range(n)
        ]
        _wait_matching_sync(pubs)
        time.sleep(0.3)  # the subscriber's ack publisher sees our ack subscriber
        conn.send(("ready", None))
        cpu0 = cpu_s()
        sent = 0
        t_end = time.monotonic() + a["seconds"]
        m = min(len(p) for p in payloads)
        while time.monotonic() < t_end:
            for _ in range(64):
                if credit and sent - acked[0] >= CREDIT_WINDOW:
                    with cond:
                        while sent - acked[0] >= CREDIT_WINDOW and time.monotonic() < t_end:
                            cond.wait(0.1)
                    if sent - acked[0] >= CREDIT_WINDOW:
                        break
                i = sent % n
                pubs[i].put(payloads[i][(sent // n) % m])
                sent += 1
        time.sleep(0.5)
        conn.send(("result", {"sent": sent, "cpu_s": cpu_s() - cpu0}))
    finally:
        _undeclare_all(pubs)
        if ack_sub is not None:
            _undeclare_all([ack_sub])
        session.close()


def role_decode_sub(a: dict, conn) -> None:
    import uvloop

    uvloop.run(_decode_sub(a, conn))


def _decode_only_rate(payloads: list[bytes], seconds: float) -> tuple[float, float]:
    """BodyFrameMsg.decode alone (no Zenoh) in this process: frames per wall second and per
    CPU second (the second does not depend on how much CPU other processes leave us)."""
    n = 0
    t0, c0 = time.perf_counter(), time.thread_time()
    while True:
        for p in payloads:
            BodyFrameMsg.decode(p)
        n += len(payloads)
        dt = time.perf_counter() - t0
        if dt >= seconds:
            return n / dt, n / (time.thread_time() - c0)


async def _decode_sub(a: dict, conn) -> None:
    loop = asyncio.get_running_loop()
    decode_only = _decode_only_rate(a["payloads"][0][:200], a["decode_only_s"])
    credit = a["credit"]
    session = await open_session(_settings(listen=a["endpoint"]))
    sub = None
    ack_pub = None
    try:
        ack_pub = session.declare_publisher(ACK_KEY)
        sub = AsyncSubscriber(session, KEYS.sensor_bodies(), maxlen=SUB_MAXLEN)
        done = array("q")

        async def consume() -> None:
            n = 0
            async for r in sub:
                BodyFrameMsg.decode(r.payload)
                done.append(time.time_ns())
                n += 1
                if credit and n % ACK_EVERY == 0:
                    # received so far = decoded + dropped: credit the dropped ones too
                    ack_pub.put((n + sub.dropped).to_bytes(8, "little"))

        task = loop.create_task(consume())
        stop = asyncio.Event()
        conn.send(("ready", None))
        control = _Control(conn, lambda: loop.call_soon_threadsafe(stop.set))
        await stop.wait()
        received, dropped = sub.received, sub.dropped
        sub.close()
        await task
        conn.send(
            (
                "result",
                {
                    "t_done_ns": np.frombuffer(done, dtype=np.int64).copy(),
                    "received": received,
                    "dropped": dropped,
                    "cpu_s": control.cpu_stop - (control.cpu_mark or control.cpu_stop),
                    "decode_only_per_s": decode_only[0],
                    "decode_only_per_cpu_s": decode_only[1],
                },
            )
        )
    finally:
        if sub is not None:
            sub.close()
        if ack_pub is not None:
            _undeclare_all([ack_pub])
        await close_session(session)


ROLES = {
    "lat-pub-floor": role_lat_pub_floor,
    "lat-pub-ours": role_lat_pub_ours,
    "lat-sub-floor": role_lat_sub_floor,
    "lat-sub-ours": role_lat_sub_ours,
    "sink": role_sink,
    "capture": role_capture,
    "flood-pub": role_flood_pub,
    "decode-sub": role_decode_sub,
}


# ============================================================================ parent side


class _Kid:
    """A benchmark child process and its control pipe (parent side)."""

    def __init__(self, ctx, role: str, args: dict, name: str) -> None:
        self.name = name
        self.conn, child_conn = ctx.Pipe()
        self.proc = ctx.Process(
            target=_child_main, args=(role, args, child_conn), name=name, daemon=True
        )
        self.proc.start()
        child_conn.close()

    def send(self, msg: Any) -> None:
        try:
            self.conn.send(msg)
        except OSError as exc:
            raise BenchError(f"{self.name}: cannot send {msg!r} (exited: {exc})") from None

    def expect(self, what: str, timeout_s: float) -> Any:
        """Wait for the child's `what` message; raise BenchError on error, exit or timeout."""
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise BenchError(f"{self.name}: no {what!r} within {timeout_s:.0f} s")
            if self.conn.poll(min(remaining, 0.2)):
                try:
                    kind, data = self.conn.recv()
                except (EOFError, OSError):
                    self.proc.join(2)
                    raise BenchError(
                        f"{self.name} exited (code {self.proc.exitcode}) before {what!r}"
                    ) from None
                if kind == "error":
                    raise BenchError(f"{self.name} failed:\n{data}")
                if kind != what:
                    raise BenchError(f"{self.name}: expected {what!r}, got {kind!r}")
                return data
            if not self.proc.is_alive() and not self.conn.poll(0):
                raise BenchError(
                    f"{self.name} exited (code {self.proc.exitcode}) before sending {what!r}"
                )

    def finish(self, timeout_s: float = 20.0) -> None:
        """Wait for a clean exit; a child still running after `timeout_s` is an error."""
        self.proc.join(timeout_s)
        if self.proc.is_alive():
            self.kill()
            raise BenchError(f"{self.name} did not exit within {timeout_s:.0f} s (killed)")
        if self.proc.exitcode != 0:
            raise BenchError(f"{self.name} exited with code {self.proc.exitcode}")

    def kill(self) -> None:
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(5)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(5)
        self.conn.close()


@contextlib.contextmanager
def _kids():
    """Spawn children with `spawn(role, args, name)`; on any exit, none is left running."""
    ctx = mp.get_context("spawn")
    started: list[_Kid] = []

    def spawn(role: str, args: dict, name: str) -> _Kid:
        kid = _Kid(ctx, role, args, name)
        started.append(kid)
        return kid

    try:
        yield spawn
    finally:
        for kid in started:
            kid.kill()


class _LoadMeter:
    """CPU used by processes other than ours over an interval, in cores (from /proc/stat)."""

    def start(self) -> None:
        self.t0, self.busy0, self.cpu0 = time.monotonic(), system_busy_s(), cpu_s()
        self.load_before = os.getloadavg()

    def stop(self, children_cpu_s: float) -> dict:
        wall = time.monotonic() - self.t0
        busy = system_busy_s() - self.busy0
        ours = children_cpu_s + (cpu_s() - self.cpu0)
        return {
            "loadavg_before": [round(x, 2) for x in self.load_before],
            "loadavg_after": [round(x, 2) for x in os.getloadavg()],
            "other_load_cores": round(max(busy - ours, 0.0) / wall, 3) if wall > 0 else None,
            "bench_cores": round(ours / wall, 3) if wall > 0 else None,
        }


def run_latency(mode: str, n: int, payloads, warm_s: float, dur_s: float) -> dict:
    """One latency run (two processes) of `mode` with `n` sensors; its figures."""
    n_warm, n_run = round(warm_s * FPS), round(dur_s * FPS)
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    meter = _LoadMeter()
    with _kids() as spawn:
        sub = spawn(f"lat-sub-{mode}", {"endpoint": endpoint}, f"{mode}-subscriber")
        sub.expect("ready", 90)
        pub_args = {
            "endpoint": endpoint,
            "sensors": n,
            "frames": n_warm + n_run,
            "payloads": payloads[:n],
        }
        pub = spawn(f"lat-pub-{mode}", pub_args, f"{mode}-publisher")
        pub.expect("ready", 90)
        meter.start()
        sub.send("mark")
        pres = pub.expect("result", warm_s + dur_s + 60)
        sub.send("stop")
        sres = sub.expect("result", 30)
        load = meter.stop(pres["cpu_s"] + sres["cpu_s"])
        pub.finish()
        sub.finish()
    seq, sensor = sres["seq"], sres["sensor"]
    win = (seq >= n_warm) & (seq < n_warm + n_run)
    lat = sres["latency_ns"][win]
    distinct = int(np.unique(sensor[win] * (1 << 32) + seq[win]).size)
    expected = n * n_run
    out = {
        "mode": mode,
        "sensors": n,
        "frames_expected": expected,
        "frames_received": distinct,
        "lost": expected - distinct,
        "duplicates": int(win.sum()) - distinct,
        "bridge_dropped": int(sres["bridge_dropped"]),
        "p50_ms": _pct_ms(lat, 50),
        "p90_ms": _pct_ms(lat, 90),
        "p99_ms": _pct_ms(lat, 99),
        "max_ms": float(lat.max() / 1e6) if len(lat) else float("nan"),
        "mean_ms": float(lat.mean() / 1e6) if len(lat) else float("nan"),
        "payload_bytes_mean": float(np.mean([len(p) for s in payloads[:n] for p in s]))
        + (HEADER.size if mode == "floor" else 0),
        "pub": pres,
        "sub_cpu_s": sres["cpu_s"],
        **load,
    }
    if mode == "ours":
        out["components"] = {
            part: {
                "p50_ms": _pct_ms(sres[f"{part}_ns"][win], 50),
                "p99_ms": _pct_ms(sres[f"{part}_ns"][win], 99),
            }
            for part in ("wire", "handoff", "decode")
        }
    return out


def run_capture(n: int, sim_s: float, warm_s: float) -> dict:
    """Capture capacity with `n` sensors: sim -> stamp -> encode -> put, no pacing."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    meter = _LoadMeter()
    with _kids() as spawn:
        sink = spawn("sink", {"endpoint": endpoint}, "sink")
        sink.expect("ready", 90)
        cap_args = {"endpoint": endpoint, "sensors": n, "sim_s": sim_s, "warmup_s": warm_s}
        cap = spawn("capture", cap_args, f"capture-{n}")
        cap.expect("ready", 90)
        meter.start()
        sink.send("mark")
        res = cap.expect("result", 120 + 20 * sim_s)
        sink.send("stop")
        sres = sink.expect("result", 30)
        load = meter.stop(res["cpu_s"])
        cap.finish()
        sink.finish()
    busy = res["sim_cpu_s"] + res["encode_cpu_s"] + res["put_cpu_s"]
    f = max(res["frames"], 1)
    realtime = res["sim_s"] / res["wall_s"]
    return {
        **res,
        "sink_received": sres["received"],
        "realtime_factor": realtime,
        "sensors_sustained": realtime * n,
        # per CPU second of the capture process (all its threads): independent of other load
        "sensors_per_core": res["sim_s"] / res["cpu_s"] * n,
        "cpu_share_of_wall": res["cpu_s"] / res["wall_s"],
        "sim_share": res["sim_cpu_s"] / busy,
        "encode_share": res["encode_cpu_s"] / busy,
        "put_share": res["put_cpu_s"] / busy,
        "sim_us_per_frame": res["sim_cpu_s"] / f * 1e6,
        "encode_us_per_frame": res["encode_cpu_s"] / f * 1e6,
        "put_us_per_frame": res["put_cpu_s"] / f * 1e6,
        # CPU of the process beyond the three timed parts: Zenoh's tx threads, loop overhead
        "other_threads_us_per_frame": (res["cpu_s"] - busy) / f * 1e6,
        # a source that costs nothing (a real sensor): encode + put alone, per core
        "sensors_if_free_source": f / (res["encode_cpu_s"] + res["put_cpu_s"]) / FPS,
        **load,
    }


def run_decode(credit: bool, payloads, warm_s: float, seconds: float) -> dict:
    """Decode capacity of one AsyncSubscriber + BodyFrameMsg.decode under a flood."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    meter = _LoadMeter()
    name = "credit" if credit else "open"
    with _kids() as spawn:
        sub_args = {
            "endpoint": endpoint,
            "credit": credit,
            "payloads": payloads[:1],
            "decode_only_s": 1.0,
        }
        sub = spawn("decode-sub", sub_args, f"decode-subscriber-{name}")
        sub.expect("ready", 90)
        pub_args = {
            "endpoint": endpoint,
            "credit": credit,
            "payloads": payloads,
            "seconds": warm_s + seconds,
        }
        pub = spawn("flood-pub", pub_args, f"flood-publisher-{name}")
        pub.expect("ready", 90)
        meter.start()
        sub.send("mark")
        pres = pub.expect("result", warm_s + seconds + 60)
        sub.send("stop")
        sres = sub.expect("result", 30)
        load = meter.stop(pres["cpu_s"] + sres["cpu_s"])
        pub.finish()
        sub.finish()
    t = sres["t_done_ns"]
    measured = max(seconds - 0.5, 0.5)
    if len(t):
        lo = t[0] + int(warm_s * 1e9)
        in_window = int(((t >= lo) & (t < lo + int(measured * 1e9))).sum())
    else:
        in_window = 0
    rate = in_window / measured
    return {
        "mode": name,
        "key_count": len(payloads),
        "seconds": measured,
        "sent": pres["sent"],
        "received": sres["received"],
        "decoded": int(len(t)),
        "bridge_dropped": sres["dropped"],
        "decoded_per_s": rate,
        "sensors": rate / FPS,
        "decoded_per_sub_cpu_s": len(t) / sres["cpu_s"] if sres["cpu_s"] > 0 else None,
        "sensors_per_core": len(t) / sres["cpu_s"] / FPS if sres["cpu_s"] > 0 else None,
        "decode_only_per_s": sres["decode_only_per_s"],
        "decode_only_per_cpu_s": sres["decode_only_per_cpu_s"],
        "pub_cpu_s": pres["cpu_s"],
        "sub_cpu_s": sres["cpu_s"],
        **load,
    }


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
    print(
        f"\nLoad average (1/5/15 min) before {ld['loadavg_start']}, after {ld['loadavg_end']};"
        f" CPU of other processes during the latency runs: median "
        f"{ld['other_load_cores_median']:.2f} cores (max {ld['other_load_cores_max']:.2f})"
    )


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, help="latency rounds per mode and count (5)")
    parser.add_argument("--warmup", type=float, help="latency warm-up seconds (1)")
    parser.add_argument("--duration", type=float, help="latency seconds per run (10)")
    parser.add_argument("--capture-sim-s", type=float, help="capture: simulated seconds (20)")
    parser.add_argument("--flood-s", type=float, help="decode: flood seconds after warm-up (5)")
    parser.add_argument("--quick", action="store_true", help="smoke run: 1 short round")
    parser.add_argument("--json", type=Path, help=f"result file ({DEFAULT_JSON.relative_to(ROOT)})")
    parser.add_argument("--png", type=Path, help=f"chart ({DEFAULT_PNG.relative_to(ROOT)})")
    args = parser.parse_args(argv)
    quick = args.quick
    rounds = args.rounds or (1 if quick else 5)
    warm_s = args.warmup if args.warmup is not None else (0.5 if quick else 1.0)
    dur_s = args.duration or (3.0 if quick else 10.0)
    cap_sim_s = args.capture_sim_s or (4.0 if quick else 20.0)
    flood_s = args.flood_s or (2.0 if quick else 5.0)
    tmp = Path(tempfile.gettempdir())
    json_path = args.json or (tmp / "bench-mesh-quick.json" if quick else DEFAULT_JSON)
    png_path = args.png or (tmp / "bench-mesh-quick.png" if quick else DEFAULT_PNG)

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
        "benchmark": "bench/bench_mesh.py",
        "command": "python bench/bench_mesh.py" + "".join(f" {a}" for a in sys.argv[1:]),
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
        },
        "versions": versions("eclipse-zenoh", "uvloop", "orjson", "numpy"),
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
            "loadavg_start": [round(x, 2) for x in load_start],
            "loadavg_end": [round(x, 2) for x in load_end],
            "other_load_cores_median": float(np.median(other)),
            "other_load_cores_max": float(np.max(other)),
        },
        "latency": {"summary": summarise_latency(runs), "runs": runs},
        "capacity": {"capture": capture, "decode": decode},
    }
    print_report(result)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(result, indent=1, default=float) + "\n")
    plot(result, png_path)
    progress(f"wrote {json_path} and {png_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
