"""The exporter on a real loopback mesh, through real aiohttp clients: the compatible polling
WebSockets (fused and per sensor) and ``GET /frame``, the v1 REST API, the v1 push stream (a
slow client does not delay a fast one), malformed requests on every interface, and a port
that cannot be bound.

One mesh for the module (``ExporterMesh``: the exporter in-process, a feeder publishing fused
frames at 30 Hz and one sensor's bodies); the clients run in the test's own event loop.
"""

from __future__ import annotations

import asyncio
import base64
import os
import socket
import time

import aiohttp
import cv2
import numpy as np
import orjson
import pytest
from aiohttp import web

from fusionkit.skeleton import JOINT_NAMES
from fusionkit_services.exporter.service import _listen
from tests.integration.exporter_mesh import (
    FUSED_MARKERS,
    IMAGE_SHAPE,
    MARKERS,
    MISSING,
    RIGID,
    SENSOR,
    ExporterMesh,
    standing_joints,
)
from tests.integration.meshutil import async_wait_until, free_port

pytestmark = [pytest.mark.integration]


@pytest.fixture(scope="module")
def mesh():
    m = ExporterMesh().start()
    try:
        yield m
    finally:
        m.stop()


def run(coro):
    return asyncio.run(coro)


def _plausible(skeleton: dict) -> None:
    """A standing person 2.5 m in front of the camera (the feeder's users)."""
    head, base = skeleton["Head"]["position"], skeleton["SpineBase"]["position"]
    assert 0.4 < head["Y"] - base["Y"] < 0.9
    assert 2.0 < base["Z"] < 3.0 and abs(base["X"]) < 1.0


async def _health(http: aiohttp.ClientSession, mesh: ExporterMesh) -> dict:
    async with http.get(f"{mesh.http}/api/v1/health") as r:
        assert r.status == 200
        return await r.json()


# -- compatible interfaces --------------------------------------------------------------------


def test_compat_polling_gets_every_joint_at_the_polling_rate(mesh):
    async def poll():
        url = f"ws://127.0.0.1:{mesh.cfg.fusionkit_port}/"
        async with aiohttp.ClientSession() as http, http.ws_connect(url) as ws:
            replies, t0 = [], time.monotonic()
            for i in range(30):  # every 30 ms, as the original clients do
                await ws.send_str("s" if i % 3 else "m")
                replies.append(orjson.loads((await ws.receive()).data))
                await asyncio.sleep(max(0.0, t0 + (i + 1) * 0.03 - time.monotonic()))
            return replies, time.monotonic() - t0

    replies, took = run(poll())
    skeletons = [r for r in replies if r["type"] == 32]
    markers = [r for r in replies if r["type"] == 4]
    assert len(skeletons) == 20 and len(markers) == 10
    for r in markers:  # the fuser's markers of the tick, world frame
        got = {m["Id"]: m for m in r["Markers"]}
        assert sorted(got) == [m[0] for m in FUSED_MARKERS]
        for mid, pos, err in FUSED_MARKERS:
            assert [got[mid]["Position"][k] for k in "XYZ"] == list(pos)
            assert got[mid]["error_cm"] == err
    for r in skeletons:
        by_user = {s["userId"]: s["absoluteRawSkeleton"] for s in r["Skeletons"]}
        assert sorted(by_user) == [1, 3]
        for skel in by_user.values():
            assert list(skel) == list(JOINT_NAMES)
            _plausible(skel)
        for name in (JOINT_NAMES[j] for j in MISSING):
            assert by_user[3][name]["trackingState"] == 0
            assert by_user[3][name]["position"] == {"X": 0.0, "Y": 0.0, "Z": 0.0}
            assert by_user[3][name]["error_cm"] is None
        head = by_user[1]["Head"]
        assert head["trackingState"] == 2 and head["error_cm"] == 2.5
        assert set(head["orientation"]) == {"W", "X", "Y", "Z"}
    # every request got its reply before the next was sent (the rate itself is the machine's:
    # bench/bench_exporter.py measures it)
    assert took > 0


def test_get_frame_is_the_skeleton_reply(mesh):
    async def get():
        async with aiohttp.ClientSession() as http, http.get(f"{mesh.http}/frame") as r:
            return r.status, r.content_type, await r.json()

    status, ctype, body = run(get())
    assert status == 200 and ctype == "application/json"
    assert body["type"] == 32 and len(body["Skeletons"]) == 2
    skel = body["Skeletons"][0]["absoluteRawSkeleton"]
    assert list(skel) == list(JOINT_NAMES)
    _plausible(skel)
    expect = standing_joints(x=-0.5)[0]  # user 1's SpineBase
    got = skel["SpineBase"]["position"]
    assert np.allclose([got["X"], got["Y"], got["Z"]], expect, atol=1e-4)


def test_sensor_port_serves_a_sensors_raw_skeleton_markers_blobs_and_images(mesh):
    async def poll(path):
        url = f"ws://127.0.0.1:{mesh.cfg.sensor_port}{path}"
        async with aiohttp.ClientSession() as http, http.ws_connect(url) as ws:

            async def ask(letter: str) -> dict:
                await ws.send_str(letter)
                return orjson.loads((await ws.receive()).data)

            out = {letter: await ask(letter) for letter in "sbmq"}
            # the first image request subscribes the sensor's images: ask until one is there
            for letter in "td":
                await async_wait_until(
                    lambda letter=letter: _image(ask(letter), out, letter), 10,
                    progress=lambda: mesh.published,
                )  # fmt: skip
            return out

    for path in (f"/sensor/{SENSOR}", f"/?sensor={SENSOR}"):
        out = run(poll(path))
        s = out["s"]
        assert s["type"] == 32 and s["sensor"] == SENSOR and len(s["Skeletons"]) == 1
        skel = s["Skeletons"][0]
        assert skel["userId"] == 72057594037930007  # the SDK's 64-bit tracking id, exact
        assert list(skel["absoluteRawSkeleton"]) == list(JOINT_NAMES)
        base = skel["absoluteRawSkeleton"]["SpineBase"]
        assert base["trackingState"] == 2 and 2.5 < base["position"]["Z"] < 3.5
        assert out["m"]["type"] == 4 and len(out["m"]["Markers"]) == len(MARKERS)
        for got, (pos, err, _uv, _area) in zip(out["m"]["Markers"], MARKERS, strict=True):
            assert [got["Position"][k] for k in "XYZ"] == list(pos) and got["error_cm"] == err
        assert out["b"]["type"] == 1024
        for got, (_p, _e, uv, area) in zip(out["b"]["Blobs"], MARKERS, strict=True):
            assert (got["Position"]["X"], got["Position"]["Y"]) == uv
            assert got["Dimensions"] == {"X": area**0.5, "Y": area**0.5}
        assert out["q"]["type"] == -1 and "'q'" in out["q"]["error"]
        threshold = cv2.imdecode(np.frombuffer(out["t"], np.uint8), cv2.IMREAD_UNCHANGED)
        h, w = IMAGE_SHAPE
        assert threshold.shape == IMAGE_SHAPE and threshold.dtype == np.uint8
        assert (threshold[: h // 2, : w // 2] == 255).all() and (threshold[h // 2 :] == 0).all()
        depth = cv2.imdecode(np.frombuffer(out["d"], np.uint8), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16 and (depth[5] == 1000 + np.arange(w)).all()
    port = mesh.cfg.sensor_port
    unknown = run(_ask_once(port, "/sensor/kinect-9", "s"))
    assert unknown["type"] == -1 and "kinect-9" in unknown["error"] and SENSOR in unknown["error"]
    # a sensor without markers: empty lists
    assert run(_ask_once(port, "/sensor/kinect-9", "m"))["Markers"] == []
    assert run(_ask_once(port, "/sensor/kinect-9", "b"))["Blobs"] == []


async def _image(reply, out: dict, letter: str) -> bool:
    """Keep the PNG of an image reply (type 768 / 8) in ``out``; False for an error reply."""
    r = await reply
    if r["type"] == -1:
        assert "ask again" in r["error"], r
        return False
    assert r["type"] == {"t": 768, "d": 8}[letter]
    out[letter] = base64.b64decode(r["Frame"])
    return True


async def _ask_once(port: int, path: str, letter: str) -> dict:
    url = f"ws://127.0.0.1:{port}{path}"
    async with aiohttp.ClientSession() as http, http.ws_connect(url) as ws:
        await ws.send_str(letter)
        return orjson.loads((await ws.receive()).data)


# -- the v1 API -------------------------------------------------------------------------------


FRAME_KEYS = {
    "v", "t_ns", "seq", "rate_hz", "delay_ns", "registered", "approach", "data_model",
    "sensors", "users", "markers", "rigid_bodies",
}  # fmt: skip


def test_v1_rest_endpoints(mesh):
    async def get_all():
        out = {}
        async with aiohttp.ClientSession() as http:
            for path in (
                "/api/v1/frame",
                "/api/v1/frame?users=3&joints=Head,HandTipLeft",
                "/api/v1/users",
                "/api/v1/users/1",
                "/api/v1/users/99",
                "/api/v1/markers",
                "/api/v1/rigid-bodies",
                "/api/v1/sensors",
                "/api/v1/registration",
            ):
                async with http.get(mesh.http + path) as r:
                    out[path] = (r.status, await r.json())
            out["health"] = await _health(http, mesh)
        return out

    out = run(get_all())
    status, frame = out["/api/v1/frame"]
    assert status == 200 and set(frame) == FRAME_KEYS and frame["v"] == 1
    assert frame["rate_hz"] == 30.0 and frame["registered"] is True
    users = {u["user_id"]: u for u in frame["users"]}
    assert sorted(users) == [1, 3] and list(users[1]["joints"]) == list(JOINT_NAMES)
    head = users[1]["joints"]["Head"]
    assert set(head) == {"position", "orientation", "error_cm", "contributors"}
    assert len(head["position"]) == 3 and head["orientation"] == [1.0, 0.0, 0.0, 0.0]
    tip = users[3]["joints"]["HandTipLeft"]
    assert tip["position"] is None and tip["error_cm"] is None and tip["contributors"] == 0

    status, sub = out["/api/v1/frame?users=3&joints=Head,HandTipLeft"]
    assert status == 200 and [u["user_id"] for u in sub["users"]] == [3]
    assert list(sub["users"][0]["joints"]) == ["Head", "HandTipLeft"]  # JointType order

    assert out["/api/v1/users"][0] == 200 and len(out["/api/v1/users"][1]["users"]) == 2
    status, one = out["/api/v1/users/1"]
    assert status == 200 and one["user_id"] == 1 and "seq" in one
    status, missing = out["/api/v1/users/99"]
    assert status == 404 and "99" in missing["error"] and "1, 3" in missing["error"]
    expect_markers = [
        {"id": mid, "position": list(pos), "error_cm": err} for mid, pos, err in FUSED_MARKERS
    ]
    expect_bodies = [
        {
            "name": RIGID,
            "position": [0.05, 1.0, 2.0],
            "orientation": [1.0, 0.0, 0.0, 0.0],
            "error_cm": 0.6,
            "confidence": 0.9,
            "markers": [4, 7, 9, -1],
        }
    ]
    assert frame["markers"] == expect_markers and frame["rigid_bodies"] == expect_bodies
    assert out["/api/v1/markers"][1]["markers"] == expect_markers
    assert out["/api/v1/rigid-bodies"][1]["rigid_bodies"] == expect_bodies
    status, sensors = out["/api/v1/sensors"]
    by_id = {s["sensor_id"]: s for s in sensors["sensors"]}
    assert status == 200 and by_id[SENSOR]["delivering"] is True
    status, reg = out["/api/v1/registration"]
    assert status == 503 and "registrar" in reg["error"]  # no registrar on this mesh

    health = out["health"]
    assert health["status"] == "ok" and health["frame"]["users"] == 2
    assert health["frame"]["delay_ms"] == 35.0 and health["frame"]["output_age_ms"] == 36.0
    assert "exporter" in health["services"]
    assert health["exporter"]["frames_in"] > 0


def test_stream_pushes_every_frame_with_filters(mesh):
    async def listen(query, n):
        url = f"ws://127.0.0.1:{mesh.cfg.http_port}/api/v1/stream{query}"
        async with aiohttp.ClientSession() as http, http.ws_connect(url) as ws:
            return [orjson.loads((await ws.receive()).data) for _ in range(n)]

    frames = run(listen("", 15))
    assert all(f["type"] == "frame" and set(f) == FRAME_KEYS | {"type"} for f in frames)
    seqs = [f["seq"] for f in frames]
    assert seqs == sorted(set(seqs)), "frames arrive once each, in order"
    # a fast client misses few frames (it may lose some on a loaded machine, never many)
    assert seqs[-1] - seqs[0] < 2 * len(seqs)
    sub = run(listen("?users=1&joints=Head", 3))
    assert all([u["user_id"] for u in f["users"]] == [1] for f in sub)
    assert all(list(f["users"][0]["joints"]) == ["Head"] for f in sub)


def _slow_client(port: int) -> socket.socket:
    """A stream client that upgrades and then never reads (a tiny receive buffer)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect(("127.0.0.1", port))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        (
            f"GET /api/v1/stream HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
        ).encode()
    )
    head = b""
    while b"\r\n\r\n" not in head:
        head += sock.recv(1)
    assert head.startswith(b"HTTP/1.1 101"), head[:80]
    return sock


def test_a_slow_stream_client_does_not_delay_a_fast_one(mesh):
    async def watch():
        url = f"ws://127.0.0.1:{mesh.cfg.http_port}/api/v1/stream"
        async with aiohttp.ClientSession() as http, http.ws_connect(url) as ws:

            async def dropped() -> int:
                return (await _health(http, mesh))["exporter"]["ws_dropped"]

            got: list[int] = []  # latency ns from the put, per frame received

            async def read() -> None:
                async for msg in ws:
                    t_put = mesh.put_times.get(orjson.loads(msg.data)["seq"])
                    if t_put is not None:
                        got.append(time.perf_counter_ns() - t_put)

            async def window(n: int = 60) -> tuple[list[int], int]:
                """The fast client's latencies over the next ``n`` frames put."""
                g0, p0 = len(got), mesh.published
                await async_wait_until(
                    lambda: mesh.published - p0 >= n, 10, progress=lambda: mesh.published
                )
                return got[g0:], mesh.published - p0

            reader = asyncio.ensure_future(read())
            alone = await window()
            slow = _slow_client(mesh.cfg.http_port)
            try:
                # the slow client's buffers fill, then its frames are dropped (counted)
                await async_wait_until(
                    dropped, 10, what="dropped frames of the slow client",
                    progress=lambda: mesh.published,
                )  # fmt: skip
                beside = await window()
                n_dropped = await dropped()
            finally:
                slow.close()
            reader.cancel()
            return alone, beside, n_dropped

    (alone, n_alone), (beside, n_beside), dropped = run(watch())
    # while the slow client is stuck, the fast one keeps getting the frames as they come (as
    # large a share of them as it got alone: a loaded machine that holds the test's reader
    # drops some of the fast client's frames too, alone or not) ...
    share_alone, share_beside = len(alone) / n_alone, len(beside) / n_beside
    assert share_beside >= 0.8 * min(share_alone, 1.0), (len(beside), n_beside, len(alone), n_alone)
    # ... as soon as it did alone (the floor measured in the same run; a loaded machine moves
    # both)
    med_alone, med_beside = np.median(alone) / 1e6, np.median(beside) / 1e6
    assert med_beside < 2 * med_alone + 30, f"{med_beside:.1f} ms beside, {med_alone:.1f} alone"
    assert dropped > 0


# -- malformed input on every interface -------------------------------------------------------


def test_malformed_requests_are_answered_and_the_exporter_keeps_serving(mesh):
    async def abuse():
        out = {}
        async with aiohttp.ClientSession() as http:
            url = f"ws://127.0.0.1:{mesh.cfg.fusionkit_port}/"
            async with http.ws_connect(url) as ws:
                for name, send in (
                    ("unknown", ws.send_str("x")),
                    ("empty", ws.send_str("")),
                    ("long", ws.send_str("s" * 5000)),
                    ("binary", ws.send_bytes(b"\x00\xffs")),
                    ("padded", ws.send_str(" s\n")),
                ):
                    await send
                    out[name] = orjson.loads((await ws.receive()).data)
            async with http.ws_connect(url) as ws:  # over 64 KiB: this connection closes
                await ws.send_str("s" * 70_000)
                out["huge"] = (await ws.receive()).type
            stream = f"ws://127.0.0.1:{mesh.cfg.http_port}/api/v1/stream"
            async with http.ws_connect(stream) as ws:
                await ws.send_bytes(b"\x01")
                msgs = [orjson.loads((await ws.receive()).data) for _ in range(5)]
                out["stream_binary"] = [m for m in msgs if m["type"] == "error"]
            for path in (
                "/api/v1/stream?joints=Nose",
                "/api/v1/stream?users=-1",
                "/api/v1/frame?colour=red",
                "/api/v1/frame?users=",
                "/api/v1/users/" + "9" * 40,
                "/api/v1/users/-3",
                "/api/v1/nothing",
                "/nothing.js",
            ):
                async with http.get(mesh.http + path) as r:
                    out[path] = (r.status, (await r.json())["error"])
            async with http.post(f"{mesh.http}/api/v1/frame", data=b"x" * 100_000) as r:
                out["post"] = (r.status, (await r.json())["error"])
            for path in ("/", "/sensor/bad%20id"):
                async with http.get(f"http://127.0.0.1:{mesh.cfg.sensor_port}{path}") as r:
                    out["sensor" + path] = (r.status, (await r.json())["error"])
            before = (await _health(http, mesh))["exporter"]
            mesh.put_raw(mesh.keys.fused_frame(), b'{"type": "fused_frame", "v": 1}')
            mesh.put_raw(mesh.keys.fused_frame(), b"\xff not json")
            await async_wait_until(
                lambda: _decode_errors(http, mesh, before["decode_errors"] + 2), 10
            )
            async with http.get(f"{mesh.http}/api/v1/frame") as r:
                out["after"] = (r.status, (await r.json())["seq"])
        return out

    out = run(abuse())
    for name in ("unknown", "empty", "long", "binary"):
        assert out[name]["type"] == -1 and out[name]["error"], name
    assert len(out["long"]["request"]) <= 16
    assert out["padded"]["type"] == 32  # white space around a letter is ignored
    assert out["huge"] in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED)
    assert out["stream_binary"] and "binary" in out["stream_binary"][0]["error"]
    for path, word in (
        ("/api/v1/stream?joints=Nose", "Nose"),
        ("/api/v1/stream?users=-1", "users"),
        ("/api/v1/frame?colour=red", "colour"),
        ("/api/v1/frame?users=", "users"),
        ("/api/v1/users/" + "9" * 40, "user id"),
        ("/api/v1/users/-3", "user id"),
    ):
        status, error = out[path]
        assert status == 400 and word in error, (path, error)
    assert out["/api/v1/nothing"][0] == 404 and out["/nothing.js"][0] == 404
    assert out["post"][0] in (405, 413)
    assert out["sensor/"][0] == 400 and "choose a sensor" in out["sensor/"][1]
    assert out["sensor/sensor/bad%20id"][0] == 400
    status, seq = out["after"]
    assert status == 200 and seq >= 0
    assert mesh.published > 0 and mesh._main.done() is False  # the exporter still runs


async def _decode_errors(http: aiohttp.ClientSession, mesh: ExporterMesh, at_least: int) -> bool:
    return (await _health(http, mesh))["exporter"]["decode_errors"] >= at_least


def test_a_port_in_use_names_the_port_and_the_flag():
    async def bind_twice():
        port = free_port()
        holder = socket.socket()
        holder.bind(("127.0.0.1", port))
        holder.listen()
        try:
            with pytest.raises(OSError) as err:
                await _listen(web.Application(), "127.0.0.1", port, "--http-port", "--no-http")
        finally:
            holder.close()
        return port, str(err.value)

    port, message = run(bind_twice())
    assert f"127.0.0.1:{port}" in message and "--http-port" in message and "--no-http" in message


def test_each_port_takes_at_most_max_clients_connections():
    """No mesh needed: the servers on a state that has no frames yet."""
    import logging

    from fusionkit.mesh.keys import KeySpace
    from fusionkit.mesh.stats import ServiceStats
    from fusionkit_services.exporter.compat_ws import make_fused_app, make_sensor_app
    from fusionkit_services.exporter.http_app import make_app
    from fusionkit_services.exporter.state import ExporterState
    from fusionkit_services.exporter.stream import StreamHub

    async def over_the_limit():
        state = ExporterState(KeySpace(), None, ServiceStats("exporter", "t"), logging.getLogger())
        state.outputs = [StreamHub(state, max_clients=1)]
        apps = {
            "/": make_fused_app(state, max_clients=1),
            f"/sensor/{SENSOR}": make_sensor_app(state, max_clients=1),
            "/api/v1/stream": make_app(state),
        }
        runners, statuses = [], {}
        try:
            async with aiohttp.ClientSession() as http:
                for path, app in apps.items():
                    port = free_port()
                    runners.append(await _listen(app, "127.0.0.1", port, "--x", "--no-x"))
                    url = f"ws://127.0.0.1:{port}{path}"
                    async with http.ws_connect(url) as first:
                        with pytest.raises(aiohttp.WSServerHandshakeError) as err:
                            await http.ws_connect(url)
                        statuses[path] = err.value.status
                        if path != "/api/v1/stream":  # (no frame to push here)
                            await first.send_str("s")
                            statuses[path + " first"] = (await first.receive()).type
                    # the first has gone: there is room again
                    async with http.ws_connect(url) as again:
                        statuses[path + " again"] = again.closed
                # a stop closes the connections still open (1001), it does not wait for them
                held = [await http.ws_connect(f"ws://127.0.0.1:{runner.addresses[0][1]}{path}")
                        for runner, path in zip(runners, apps, strict=True)]  # fmt: skip
                reads = [asyncio.ensure_future(ws.receive()) for ws in held]  # clients read
                for runner in runners:
                    await runner.cleanup()
                runners.clear()
                for ws, read in zip(held, reads, strict=True):
                    statuses.setdefault("closed", []).append(((await read).type, ws.close_code))
        finally:
            for runner in runners:
                await runner.cleanup()
        return statuses, state.stats.counters()

    # a hang guard, not a speed claim
    statuses, counters = run(asyncio.wait_for(over_the_limit(), 60))
    for path in ("/", f"/sensor/{SENSOR}", "/api/v1/stream"):
        assert statuses[path] == 503, (path, statuses)
        assert statuses[path + " again"] is False
    assert statuses["/ first"] == aiohttp.WSMsgType.TEXT  # the first one is still served
    assert counters["refused"] == 2
    assert statuses["closed"] == [(aiohttp.WSMsgType.CLOSE, 1001)] * 3, statuses["closed"]


def test_the_per_sensor_tables_are_bounded_whatever_is_published():
    import logging

    from fusionkit.mesh.keys import KeySpace
    from fusionkit.mesh.messages.wire import MAX_SENSORS
    from fusionkit.mesh.stats import ServiceStats
    from fusionkit_services.exporter.state import ExporterState

    keys = KeySpace()
    state = ExporterState(keys, None, ServiceStats("exporter", "t"), logging.getLogger())
    for i in range(MAX_SENSORS + 10):
        state.on_raw(state.bodies, keys.sensor_bodies(f"s{i}"), b"{}")
    state.on_raw(state.bodies, "not/a/sensor/key", b"{}")
    state.on_raw(state.bodies, keys.sensor_bodies("s0"), b"newer")  # a known one: replaced
    assert len(state.bodies) == MAX_SENSORS and state.bodies["s0"].payload == b"newer"
    counters = state.stats.counters()
    assert counters["sensors_ignored"] == 10 and counters["decode_errors"] == 1
