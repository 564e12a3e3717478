"""bench_latency's publisher process: it stands for 8 capture nodes after the error model, every
sensor at 30 fps with its own phase, a ``RatedFrameMsg`` per frame stamped with the time it is
encoded and put, plus the floor probes (see ``bench_latency``'s docstring)."""

from __future__ import annotations

import contextlib
import struct
import time
from array import array

import numpy as np
import zenoh
from benchutil import cpu_s
from fuser_scene import FPS, make_scene
from meshprocs import peer_settings, wait_matching

from fusionkit.frames import Body, BodyFrame
from fusionkit.mesh.bridge import stream_publisher
from fusionkit.mesh.keys import KeySpace
from fusionkit.mesh.messages import ModelRef, RatedFrameMsg
from fusionkit.mesh.session import zenoh_config

__all__ = ["FLOOR_KEY", "HEADER", "KEYS", "N_SENSORS", "RATE_HZ", "publish"]

N_SENSORS = 8
#: The fuser's output rate, and the floor probes'.
RATE_HZ = 30.0
KEYS = KeySpace()
FLOOR_KEY = f"{KEYS.prefix}/bench/latency-floor"
#: The floor payload's header: its send time (int64, ns).
HEADER = struct.Struct("<q")
MODEL = ModelRef("bench-synthetic", "0", "0" * 64)
#: Scene length the publisher plays (cycled if the run is longer; startup waits included).
SCENE_S = 45.0


def publish(a: dict, conn) -> None:
    """The publisher process (run through ``meshprocs.child_main``): plays the scene of
    ``a["people"]`` people (seed ``a["seed"]``) to ``a["endpoint"]`` until the parent says
    ``("stop",)``; ``("floor", size)`` starts the floor probes. Sends ``("ready", None)`` once
    the fuser and the floor subscriber match, then ``("result", {...})``."""
    scene = make_scene(N_SENSORS, a["people"], SCENE_S, a["seed"])
    t0 = min(f[2][1] for f in scene.frames)
    span = max(f[2][1] for f in scene.frames) - t0 + round(1e9 / FPS)
    plan = sorted((f[2][1] - t0, f[1], f[2]) for f in scene.frames)  # capture order
    keys = [KEYS.sensor_rated(s) for s in scene.sensors]
    session = zenoh.open(zenoh_config(peer_settings(connect=a["endpoint"])))
    pubs: list = []
    try:
        pubs = [stream_publisher(session, k) for k in keys]
        floor = stream_publisher(session, FLOOR_KEY)
        wait_matching([*pubs, floor], 60)
        conn.send(("ready", None))
        seqs = [0] * N_SENSORS
        captures, sensor_of = array("q"), array("b")
        encode_ns = array("q")
        floor_sent = 0
        floor_size = 0
        floor_next = None
        period_ns = round(1e9 / RATE_HZ)
        stop = False
        cpu0 = cpu_s()
        base = time.time_ns() + 50_000_000
        cycle = 0
        while not stop:
            for off, i, args in plan:
                due = base + cycle * span + off
                # floor probes between the frames, at 30 Hz, once the parent gave a size
                while floor_next is not None and floor_next <= due:
                    wait = floor_next - time.time_ns()
                    if wait > 0:
                        time.sleep(wait / 1e9)
                    now = time.time_ns()
                    floor.put(HEADER.pack(now) + bytes(floor_size - HEADER.size))
                    floor_sent += 1
                    floor_next += period_ns
                wait = due - time.time_ns()
                if wait > 0:
                    time.sleep(wait / 1e9)
                sensor, _t, ids, X, states, Q, E = args
                bodies = tuple(Body(int(ids[b]), X[b], states[b], Q[b]) for b in range(len(ids)))
                now = time.time_ns()
                frame = BodyFrame(sensor, seqs[i], now, bodies)
                payload = RatedFrameMsg(frame, E, MODEL, t_sent_ns=now, t_rated_ns=now).encode()
                t_enc = time.time_ns()
                pubs[i].put(payload)
                seqs[i] += 1
                captures.append(now)
                sensor_of.append(i)
                encode_ns.append(t_enc - now)
                if conn.poll():
                    msg = conn.recv()
                    if msg[0] == "floor":
                        floor_size = max(int(msg[1]), HEADER.size)
                        floor_next = time.time_ns() + period_ns // 2
                    elif msg[0] == "stop":
                        stop = True
                        break
            cycle += 1
        cpu = cpu_s() - cpu0
        conn.send(
            (
                "result",
                {
                    "captures": np.frombuffer(captures, np.int64).copy(),
                    "sensor": np.frombuffer(sensor_of, np.int8).copy(),
                    "encode_ns": np.frombuffer(encode_ns, np.int64).copy(),
                    "floor_sent": floor_sent,
                    "floor_size": floor_size,
                    "cycles": cycle,
                    "cpu_s": cpu,
                    "sensor2main": {
                        s: (T.rotation.tolist(), T.translation.tolist())
                        for s, T in scene.sensor2main.items()
                    },
                },
            )
        )
    finally:
        for p in pubs:
            with contextlib.suppress(Exception):
                p.undeclare()
        session.close()
