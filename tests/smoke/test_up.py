"""The acceptance path: ``fusionkit up`` with ``fusionkit sub``, ``get`` and ``ps`` beside it."""

from __future__ import annotations

import subprocess
import sys
from collections import Counter
from pathlib import Path

import orjson
import pytest

from tests.integration.meshutil import free_port
from tests.smoke.procutil import fusionkit

pytestmark = [pytest.mark.integration, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]


def _cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "fusionkit.cli", *args],
        capture_output=True,
        timeout=timeout,
    )


def test_up_serves_four_sensors_at_30_fps_and_stops_cleanly():
    port = free_port()
    seed = ("--connect", f"tcp/127.0.0.1:{port}")
    up = fusionkit("up", "--port", str(port))
    try:
        up.wait_for("kinect-capture | ", 30)
        up.wait_for("publishing", 30)
        r = _cli("sub", "fusionkit/sensors/*/bodies", *seed, "--timeout", "3")
        assert r.returncode == 0, r.stderr.decode()
        msgs = [orjson.loads(line) for line in r.stdout.splitlines()]
        per_sensor = Counter(m["key"] for m in msgs)
        assert sorted(per_sensor) == [f"fusionkit/sensors/kinect-{i}/bodies" for i in range(4)]
        for key, n in per_sensor.items():
            # 3 s at 30 fps; the subscriber's own start-up eats into the first second
            assert 60 <= n <= 95, f"{key}: {n} frames in 3 s"
        seqs = {}
        for m in msgs:
            p = m["payload"]
            assert p["type"] == "bodies" and p["v"] == 1
            seqs.setdefault(p["sensor"], []).append(p["seq"])
        for sensor, s in seqs.items():
            # A frame can be lost in the first moments of a new subscriber, while gossip sets
            # up its direct links (docs/mesh.md); after that, none.
            s = s[0:]
            assert s == list(range(s[0], s[0] + len(s))), f"{sensor}: seq gaps"

        r = _cli("get", "fusionkit/sensors/*/info", *seed)
        assert r.returncode == 0, r.stderr.decode()
        infos = [orjson.loads(line) for line in r.stdout.splitlines()]
        assert len(infos) == 4 and all(i["payload"]["clock"] for i in infos)

        r = _cli("ps", *seed)
        assert r.returncode == 0, r.stderr.decode()
        table = r.stdout.decode()
        assert "mesh-clock" in table and "kinect-capture" in table and "error-predict" in table

        # error-predict rates every sensor's frames with the shipped default model
        r = _cli("sub", "fusionkit/sensors/*/rated", *seed, "--count", "40", "--timeout", "20")
        assert r.returncode == 0, r.stderr.decode()
        rated = [orjson.loads(line)["payload"] for line in r.stdout.splitlines()]
        assert len(rated) == 40 and {p["model"]["name"] for p in rated} == {"error-boosting"}
        r = _cli("model", "show", *seed)
        assert r.returncode == 0 and "error-boosting" in r.stdout.decode(), r.stderr.decode()
        # hot-swap to the shipped gamma model from the command line, then back
        for name in ("error-gamma", "error-boosting"):
            r = _cli("model", "swap", f"{ROOT}/models/{name}.onnx", *seed)
            assert r.returncode == 0, r.stdout.decode() + r.stderr.decode()
            assert f"serving {name}" in r.stdout.decode()
        r = _cli("model", "swap", __file__, *seed)  # not a model: refused, the old one stays
        assert r.returncode == 1 and "refused" in r.stdout.decode()
        assert up.interrupt(30) == 0, up.output()
        assert "restarting" not in up.output()
    finally:
        up.kill()


def _registrations(seed: tuple[str, ...]) -> dict[str, dict]:
    """``fusionkit get 'fusionkit/registration/**'``: sensor -> its registration message."""
    r = _cli("get", "fusionkit/registration/**", *seed)
    if r.returncode != 0:
        return {}
    msgs = [orjson.loads(line) for line in r.stdout.splitlines()]
    return {m["payload"]["sensor_id"]: m["payload"] for m in msgs}


SENSORS = [f"kinect-{i}" for i in range(4)]


def test_up_registers_all_four_sensors_within_a_minute_and_a_restart_restores_them(
    state_dir, record_property
):
    """The acceptance of the registrar: ``fusionkit up`` + ``fusionkit get
    'fusionkit/registration/**'`` shows 4 registered sensors within 60 s; the next ``up``
    (same state dir) has them registered at once, from the state file."""
    import time

    port = free_port()
    seed = ("--connect", f"tcp/127.0.0.1:{port}")
    t0 = time.monotonic()
    up = fusionkit("up", "--port", str(port))
    try:
        up.wait_for("registrar/local serving", 30)
        regs: dict[str, dict] = {}
        while True:
            regs = _registrations(seed)
            if sorted(regs) == SENSORS and all(r["status"] == "registered" for r in regs.values()):
                break
            assert time.monotonic() - t0 < 60, (
                f"not all registered after 60 s: "
                f"{ {s: r['status'] for s, r in regs.items()} }\n" + up.output()[-4000:]
            )
            time.sleep(2)
        took = time.monotonic() - t0
        record_property("seconds_to_registered", round(took, 1))
        print(f"fusionkit up: all 4 sensors registered after {took:.1f} s")
        assert regs["kinect-0"]["source"] == "main"
        assert all(regs[s]["source"] == "skeleton" for s in SENSORS[1:]), regs
        r = _cli("registration", "show", *seed)
        assert r.returncode == 0, r.stderr.decode()
        rows = [ln.split() for ln in r.stdout.decode().splitlines() if ln.startswith("kinect-")]
        assert [row[1] for row in rows] == ["registered"] * 4
        # the fuser (polling mesh-clock's clock): the fused frame and the fused user, registered
        r = _cli("sub", "fusionkit/fused/**", *seed, "--count", "60", "--timeout", "20")
        assert r.returncode == 0, r.stderr.decode()
        fused = [orjson.loads(line) for line in r.stdout.splitlines()]
        frames = [m["payload"] for m in fused if m["key"] == "fusionkit/fused/frame"]
        users = [m for m in fused if m["key"].startswith("fusionkit/fused/users/")]
        assert len(frames) >= 20 and all(f["type"] == "fused_frame" for f in frames)
        assert all(f["registered"] for f in frames) and sum(bool(f["users"]) for f in frames) > 10
        assert users and all(m["payload"]["type"] == "fused_user" for m in users)
        assert {m["key"] for m in users} <= {
            f"fusionkit/fused/users/{u['user_id']}" for f in frames for u in f["users"]
        }
        assert len({s for f in frames for s in f["sensors"]}) >= 2
        r = _cli("fuser", "config", *seed)
        assert r.returncode == 0 and "rate_hz" in r.stdout.decode(), r.stderr.decode()
        assert "fuser/local" in up.output() and "clock=polling" in up.output()
        assert up.interrupt(30) == 0, up.output()
        assert "restarting" not in up.output()
    finally:
        up.kill()
    assert (state_dir / "registration.json").is_file()

    port = free_port()
    seed = ("--connect", f"tcp/127.0.0.1:{port}")
    up = fusionkit("up", "--port", str(port), "--only", "mesh-clock,registrar")
    try:
        up.wait_for("restored the registration of 4 sensor(s)", 30)
        again = _registrations(seed)
        assert sorted(again) == SENSORS
        assert all(r["status"] == "registered" for r in again.values()), again
        assert all(again[s]["source"] == "restored" for s in SENSORS[1:]), again
        assert up.interrupt(30) == 0, up.output()
    finally:
        up.kill()


def test_services_stop_when_the_supervisor_is_killed():
    """A killed `fusionkit up` leaves no services behind (they watch their supervisor)."""
    import os
    import signal
    import time

    port = free_port()
    up = fusionkit("up", "--port", str(port), "--only", "mesh-clock,kinect-capture")
    try:
        up.wait_for("publishing", 30)
        children = [
            int(p)
            for p in subprocess.run(
                ["pgrep", "-P", str(up.popen.pid)], capture_output=True, text=True
            ).stdout.split()
        ]
        assert len(children) == 2
        os.kill(up.popen.pid, signal.SIGKILL)
        up.popen.wait(5)
        deadline = time.monotonic() + 20
        alive = children
        while alive and time.monotonic() < deadline:
            alive = [p for p in alive if _running(p)]
            time.sleep(0.1)
        assert not alive, f"services still running after their supervisor died: {alive}"
    finally:
        up.kill()


def _running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False
