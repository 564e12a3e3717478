"""Captures: started and stopped over REST on a running exporter (real loopback mesh, real HTTP),
the files they leave (JSON frames, one BVH per user that puts the joints where the fused frames
have them), malformed requests, and the files' time line (seq gaps, absent users, late users,
the repair of a capture cut off mid-write)."""

from __future__ import annotations

import asyncio

import aiohttp
import numpy as np
import orjson
import pytest

from fusionkit.export.bvh_writer import FRAMES_FIELD_WIDTH, frames_field
from fusionkit.export.capture_json import read_capture
from fusionkit.formats.bvh import BvhError, read_bvh
from fusionkit.skeleton import JOINT_NAMES
from fusionkit_services.exporter.capture_files import CaptureFiles, read_manifest, repair_capture
from fusionkit_services.exporter.service import ExporterConfig
from tests.integration.exporter_mesh import (
    FUSED_MARKERS,
    MISSING,
    RIGID,
    ExporterMesh,
    fused_frame,
)
from tests.integration.meshutil import async_wait_until, free_port, wait_until


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return tmp_path_factory.mktemp("captures")


@pytest.fixture(scope="module")
def mesh(root):
    m = ExporterMesh(ExporterConfig(capture_dir=str(root)))
    m.start()
    yield m
    m.stop()


def _positions(frame: dict, user_id: int) -> np.ndarray:
    """(25, 3) of one user in a v1 frame (NaN where null)."""
    user = next(u for u in frame["users"] if u["user_id"] == user_id)
    joints = user["joints"]
    return np.array([joints[n]["position"] or [np.nan] * 3 for n in JOINT_NAMES], dtype=np.float64)


async def _frames_captured(http: aiohttp.ClientSession, mesh: ExporterMesh, name: str) -> int:
    async with http.get(f"{mesh.http}/api/v1/captures/{name}") as r:
        assert r.status == 200, await r.text()
        return (await r.json())["frames"]


def test_capture_over_rest_writes_json_and_a_bvh_per_user(mesh, root):
    seen = [0]

    async def go() -> tuple[dict, dict]:
        async with aiohttp.ClientSession() as http:
            async with http.post(f"{mesh.http}/api/v1/captures", json={"name": "rest-1"}) as r:
                assert r.status == 201, await r.text()
                assert (await r.json())["state"] == "recording"

            async def enough() -> bool:
                seen[0] = await _frames_captured(http, mesh, "rest-1")
                return seen[0] >= 45  # 1.5 s at 30 Hz

            await async_wait_until(enough, 10, interval_s=0.1, progress=lambda: seen[0])
            async with http.post(f"{mesh.http}/api/v1/captures/rest-1/stop") as r:
                assert r.status == 200, await r.text()
                stopped = await r.json()
            async with http.get(f"{mesh.http}/api/v1/captures") as r:
                listing = await r.json()
        return stopped, listing

    stopped, listing = asyncio.run(go())
    assert stopped["state"] == "finished" and stopped["frames"] >= 45
    assert listing["recording"] is None
    listed = next(c for c in listing["captures"] if c["name"] == "rest-1")
    assert listed["state"] == "finished" and listed["duration_s"] == stopped["duration_s"]

    folder = root / "rest-1"
    cap = read_capture(folder / "frames.jsonl")
    assert not cap.truncated and len(cap.frames) == stopped["frames"]
    # the length: fused time from the first frame to one period past the last
    assert stopped["duration_s"] == pytest.approx(cap.duration_s, abs=1e-3)
    assert stopped["duration_s"] >= 45 / 30.0
    assert read_manifest(folder)["frames"] == stopped["frames"]
    # the fuser's markers and rigid body of each tick go with its frame (the feeder puts them
    # just before the frame; the first frame may have come before any)
    with_markers = [f for f in cap.frames if f["markers"]]
    assert len(with_markers) >= len(cap.frames) - 2
    assert sorted(m["id"] for m in with_markers[-1]["markers"]) == sorted(
        m[0] for m in FUSED_MARKERS
    )
    assert [b["name"] for b in with_markers[-1]["rigid_bodies"]] == [RIGID]
    for user in stopped["users"]:
        uid = user["user_id"]
        motion = read_bvh(folder / user["bvh"])
        assert motion.n_frames == user["frames"]
        assert motion.frame_time == pytest.approx(1 / 30.0)
        # one BVH frame per period of fused time from the user's first frame (the feeder's
        # times are its wall clock: a late put is a missed period, held)
        with_user = [f for f in cap.frames if f["seq"] >= user["first_seq"]]
        assert motion.n_frames >= len(with_user)
        idx = [motion.names.index(n) for n in JOINT_NAMES]
        P = motion.global_positions()[:, idx]
        X = _positions(with_user[0], uid)  # the feeder's users stand still
        ok = np.isfinite(X).all(-1)
        assert np.abs(P[:, ok] - X[ok]).max() < 1e-3, uid
        if uid == 3:
            assert not ok[list(MISSING)].any()
    assert {u["user_id"] for u in stopped["users"]} == {1, 3}


def test_users_filter_and_malformed_requests(mesh, root):
    async def go() -> None:
        async with aiohttp.ClientSession() as http:
            url = f"{mesh.http}/api/v1/captures"

            async def status(method: str, path: str, **kw) -> tuple[int, str]:
                async with http.request(method, url + path, **kw) as r:
                    body = await r.json()
                    return r.status, body.get("error", "")

            code, error = await status("POST", "", data=b"{")
            assert code == 400 and error.startswith("body: not JSON"), error
            bad = [
                ({"name": "../x"}, "is not a capture name"),
                ({"name": 5}, "name: expected a string"),
                ({"nam": "x"}, "unknown field(s) 'nam'"),
                ({"users": [-1]}, "users[0]: expected a user id"),
                ({"users": "3"}, "users: expected a list"),
                ([1], "expected a JSON object"),
            ]
            for body, why in bad:
                code, error = await status("POST", "", json=body)
                assert code == 400 and why in error, (body, code, error)
            assert (await status("GET", "/nope"))[0] == 404
            assert (await status("POST", "/nope/stop"))[0] == 404

            code, _ = await status("POST", "", json={"name": "only-3", "users": [3]})
            assert code == 201
            code, error = await status("POST", "", json={"name": "other"})
            assert code == 409 and "'only-3' is recording" in error
            n = [0]

            async def some() -> bool:
                n[0] = await _frames_captured(http, mesh, "only-3")
                return n[0] >= 20

            await async_wait_until(some, 10, interval_s=0.1, progress=lambda: n[0])
            assert (await status("POST", "/only-3/stop"))[0] == 200
            code, error = await status("POST", "/only-3/stop")
            assert code == 409 and "is not recording" in error
            code, error = await status("POST", "", json={"name": "only-3"})
            assert code == 409 and "exists already" in error
            assert (await status("GET", ""))[0] == 200  # still serving

    asyncio.run(go())
    assert sorted(p.name for p in (root / "only-3").glob("*.bvh")) == ["user-3.bvh"]


def _moving(seq: int, n_users: int = 2):
    """fused_frame ``seq`` with its users walking along x (1 cm per frame)."""
    import dataclasses

    f = fused_frame(seq, 1_000_000_000 + round(seq * 1e9 / 30), n_users)
    users = tuple(
        dataclasses.replace(u, positions=u.positions + (0.01 * seq, 0.0, 0.0)) for u in f.users
    )
    return dataclasses.replace(f, users=users)


def test_time_line_holds_gaps_and_absent_users(tmp_path):
    files = CaptureFiles(tmp_path, "t", length_window_s=0.2)
    two, one = [_moving(s) for s in range(0, 10)], [_moving(s, 1) for s in range(10, 20)]
    # seq 20..24 missed by the exporter; user 3 back from 25 on
    back = [_moving(s) for s in range(25, 40)]
    files.write(two[:3])  # user 1 and 3 still within their length window: no file yet
    assert not list(tmp_path.glob("t/*.bvh"))
    files.write(two[3:] + one)
    files.write(back)
    summary = files.close()
    assert summary["frames"] == 35 and summary["frames_filled"] == 5
    for user in summary["users"]:
        motion = read_bvh(tmp_path / "t" / user["bvh"])
        assert motion.n_frames == 40 == user["frames"]  # every seq 0..39 on the time line
        root = motion.motion[:, :3]
        np.testing.assert_allclose(root[21:25], np.repeat(root[20:21], 4, axis=0))
        np.testing.assert_allclose(root[25] - root[0], (0.25, 0, 0), atol=1e-5)
    held = {u["user_id"]: u["held_frames"] for u in summary["users"]}
    assert held == {1: 5, 3: 10 + 5}  # user 3 absent for seq 10..19, both for the gap


def test_repair_of_a_cut_off_capture(tmp_path):
    files = CaptureFiles(tmp_path, "cut", length_window_s=0.1)
    files.write([_moving(s) for s in range(30)])
    folder = tmp_path / "cut"
    # as a kill between the append and the Frames: rewrite, plus a half-written line
    bvh = folder / "user-1.bvh"
    data = bvh.read_bytes()
    at = data.index(b"Frames: ") + len(b"Frames: ")
    stale = data[:at] + frames_field(20).encode() + data[at + FRAMES_FIELD_WIDTH :]
    bvh.write_bytes(stale + b"0.1 0.2 0.")
    with (folder / "frames.jsonl").open("ab") as f:
        f.write(b'{"v": 1, "t_ns"')
    with pytest.raises(BvhError):
        read_bvh(bvh)
    manifest = repair_capture(folder)
    assert manifest["state"] == "interrupted" and manifest["frames"] == 30
    assert manifest["duration_s"] == pytest.approx(1.0, abs=1e-3)
    assert read_bvh(bvh).n_frames == 30
    assert {u["user_id"]: u["frames"] for u in manifest["users"]} == {1: 30, 3: 30}
    assert not read_capture(folder / "frames.jsonl").truncated
    for f in (files._json, *(t.file for t in files._tracks.values())):  # the "killed" writer's
        if f is not None:
            f.close()


def test_fusionkit_capture_commands(mesh, root, capsys):
    from fusionkit.cli import main

    url = ["--url", mesh.http]
    assert main(["capture", "start", "cli-1", "--users", "1", *url]) == 0
    assert "recording cli-1" in capsys.readouterr().out
    seen = [0]

    def enough() -> bool:
        assert main(["capture", "list", "--json", *url]) == 0
        listing = orjson.loads(capsys.readouterr().out)
        assert listing["recording"] == "cli-1"
        seen[0] = next(c for c in listing["captures"] if c["name"] == "cli-1")["frames"]
        return seen[0] >= 15

    wait_until(enough, 10, interval_s=0.1, progress=lambda: seen[0])
    assert main(["capture", "stop", *url]) == 0  # the one recording
    out = capsys.readouterr().out
    assert out.startswith("cli-1  finished") and "users: 1 (" in out
    assert str(root / "cli-1" / "user-1.bvh") in out and str(root / "cli-1" / "frames.jsonl") in out
    assert main(["capture", "stop", *url]) == 1
    assert "no capture is recording" in capsys.readouterr().err
    assert main(["capture", "stop", "nope", *url]) == 1
    assert "'nope' does not exist" in capsys.readouterr().err
    assert main(["capture", "start", "--users", "1,x", *url]) == 2
    assert "'x' is not a user id" in capsys.readouterr().err
    assert main(["capture", "list", *url]) == 0
    assert "cli-1  finished" in capsys.readouterr().out
    assert main(["capture", "list", "--url", f"http://127.0.0.1:{free_port()}"]) == 1
    assert "no exporter at" in capsys.readouterr().err


def test_bone_lengths_from_registered_frames_rewritten_in_place(tmp_path):
    """A capture started before the mesh registers: the first frames (one sensor's skeleton,
    here 30 % too big) do not set the bone lengths once registered frames come."""
    import dataclasses

    from fusionkit.export.bvh_writer import estimate_bone_lengths
    from fusionkit.export.frame_v1 import Marker

    def frame(seq: int, registered: bool, scale: float):
        f = _moving(seq, 1)
        root = f.users[0].positions[0]
        u = dataclasses.replace(f.users[0], positions=root + (f.users[0].positions - root) * scale)
        return dataclasses.replace(f, registered=registered, users=(u,))

    files = CaptureFiles(tmp_path, "reg", length_window_s=0.5)
    early = [frame(s, False, 1.3) for s in range(20)]
    later = [frame(s, True, 1.0) for s in range(20, 60)]
    files.write(early)
    bvh = tmp_path / "reg" / "user-1.bvh"
    size = len(bvh.read_bytes())
    first = read_bvh(bvh)
    files.write(later[:10], [([Marker(7, (0.1, 0.2, 0.3), 0.4)], ())] * 10)
    files.write(later[10:])
    files.close()
    motion = read_bvh(bvh)
    assert motion.n_frames == 60 and len(bvh.read_bytes()) > size
    truth = estimate_bone_lengths(np.stack([u.positions for f in later for u in f.users]))
    got = np.linalg.norm(motion.offsets[[motion.names.index(n) for n in JOINT_NAMES]], axis=-1)
    np.testing.assert_allclose(got[1:], truth[1:], atol=1e-5)  # the registered frames' lengths
    early_got = np.linalg.norm(first.offsets[[first.names.index(n) for n in JOINT_NAMES]], axis=-1)
    np.testing.assert_allclose(early_got[1:], 1.3 * truth[1:], atol=1e-5)
    # the rotations did not change with the lengths: the first lines are as first written
    np.testing.assert_array_equal(motion.motion[:20], first.motion)
    cap = read_capture(tmp_path / "reg" / "frames.jsonl")
    assert [len(f["markers"]) for f in cap.frames] == [0] * 20 + [1] * 10 + [0] * 30
    assert cap.frames[20]["markers"][0]["id"] == 7
