"""bench_mesh's child processes: the payloads, and every role a benchmark process plays (the
latency publishers and subscribers, floor and ours; the capture process and its sink; the flood
publisher and the decoding subscriber). A role is ``role(args, conn)``, run through
``meshprocs.child_main`` in a spawned process; it talks to the parent over ``conn``: ``("ready",
None)`` once set up, ``("result", {...})`` at the end, and takes "mark" / "stop" (see
``bench_mesh``'s docstring for what each measures)."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import struct
import threading
import time
from array import array

import numpy as np
import zenoh
from benchutil import cpu_s, pct
from meshprocs import BenchError, peer_settings, wait_matching

from fusionkit.mesh.bridge import AsyncSubscriber, stream_publisher
from fusionkit.mesh.keys import KeySpace
from fusionkit.mesh.messages import BodyFrameMsg
from fusionkit.mesh.session import close_session, open_session, zenoh_config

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


def pct_ms(values_ns, q: float) -> float:
    """The ``q``-th percentile of nanoseconds, in ms (nan when there are none)."""
    return pct(values_ns, q) / 1e6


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
        "late_p50_ms": pct_ms(late_a, 50),
        "late_p99_ms": pct_ms(late_a, 99),
        "encode_p50_ms": pct_ms(enc_a, 50) if len(enc_a) else None,
        "encode_p99_ms": pct_ms(enc_a, 99) if len(enc_a) else None,
    }


def role_lat_pub_floor(a: dict, conn) -> None:
    payloads: list[list[bytes]] = a["payloads"]
    keys = [KEYS.sensor_bodies(f"kinect-{i}") for i in range(a["sensors"])]
    plan = _schedule(a["sensors"], a["frames"])
    session = zenoh.open(zenoh_config(peer_settings(connect=a["endpoint"])))
    pubs: list = []
    try:
        pubs = [_floor_publisher(session, k) for k in keys]
        wait_matching(pubs)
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
    session = await open_session(peer_settings(connect=a["endpoint"]))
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
    session = zenoh.open(zenoh_config(peer_settings(listen=a["endpoint"])))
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
    session = await open_session(peer_settings(listen=a["endpoint"]))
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
    session = zenoh.open(zenoh_config(peer_settings(listen=a["endpoint"])))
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
    session = zenoh.open(zenoh_config(peer_settings(connect=a["endpoint"])))
    pubs: dict = {}
    source = None
    try:
        pubs = {
            s.sensor_id: stream_publisher(session, KEYS.sensor_bodies(s.sensor_id))
            for s in spec.sensors
        }
        wait_matching(list(pubs.values()))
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
    session = zenoh.open(zenoh_config(peer_settings(connect=a["endpoint"])))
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
        wait_matching(pubs)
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
    session = await open_session(peer_settings(listen=a["endpoint"]))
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
