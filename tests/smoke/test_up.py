"""The acceptance path: ``fusionkit up`` with ``fusionkit sub``, ``get`` and ``ps`` beside it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import orjson
import pytest

from tests.integration.meshutil import free_port, wait_until
from tests.smoke.procutil import fusionkit, supervised_by

pytestmark = [pytest.mark.integration, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]

#: Seconds a step may go without progress before it fails (a service to start, a message to
#: arrive, a registration to change): a guard against a hang, not a claim about this machine.
STALL_S = 60.0


def _cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "fusionkit.cli", *args],
        capture_output=True,
        timeout=timeout,
    )


def _exporter_ports() -> tuple[int, tuple[str, ...]]:
    """Free ports for the exporter `up` starts (the defaults may be taken on a shared machine):
    its HTTP port and the flags."""
    http = free_port()
    flags = ("--http-port", str(http), "--fusionkit-port", str(free_port()))
    return http, (*flags, "--sensor-port", str(free_port()))


def _get_json(url: str) -> dict:
    """GET ``url`` as JSON ({} while nothing listens there yet)."""
    import urllib.request

    try:
        with urllib.request.urlopen(url, timeout=20) as r:
            return orjson.loads(r.read())
    except OSError:
        return {}


def _restarts(lines: list[str]) -> str:
    """Each restart `up` reported, with the restarted service's last 20 lines before it (why
    it exited); "" when none."""
    said = []
    for i, line in enumerate(lines):
        if "; restarting in" in line:
            name = line.split("|", 1)[0].strip()
            own = [ln for ln in lines[:i] if ln.split("|", 1)[0].strip() == name]
            said.append("\n".join([*own[-20:], line]))
    return "\n\n".join(said)


def test_up_serves_four_sensors_at_30_fps_and_stops_cleanly():
    port = free_port()
    seed = ("--connect", f"tcp/127.0.0.1:{port}")
    up = fusionkit("up", "--port", str(port), *_exporter_ports()[1])
    try:
        up.wait_for("kinect-capture | ", STALL_S)
        up.wait_for("publishing", STALL_S)
        # 4 x 60 frames: about 2 s of the 4 streams; how long the subscriber takes to start
        # and receive them depends on the machine, their capture times do not
        r = _cli("sub", "fusionkit/sensors/*/bodies", *seed, "--count", "240", "--timeout", "60")
        assert r.returncode == 0, r.stderr.decode()
        msgs = [orjson.loads(line) for line in r.stdout.splitlines()]
        assert len(msgs) == 240
        per_sensor = Counter(m["key"] for m in msgs)
        assert sorted(per_sensor) == [f"fusionkit/sensors/kinect-{i}/bodies" for i in range(4)]
        frames: dict[str, list[dict]] = {}
        for m in msgs:
            p = m["payload"]
            assert p["type"] == "bodies" and p["v"] == 1
            frames.setdefault(p["sensor"], []).append(p)
        # frames skipped as too late to send (a machine too busy to keep real time) are counted
        r = _cli("get", "fusionkit/stats/kinect-capture/*", *seed, "--timeout", "20")
        assert r.returncode == 0, r.stderr.decode()
        stale = sum(  # or never made: the scene skipped on when it fell a second behind
            orjson.loads(line)["payload"]["counters"].get(name, 0)
            for line in r.stdout.splitlines()
            for name in ("frames_stale", "frames_skipped")
        )
        for sensor, got in frames.items():
            assert len(got) >= 30, f"{sensor}: {len(got)} of 240 frames"
            # A frame can be lost in the first moments of a new subscriber, while gossip sets
            # up its direct links (docs/mesh.md); after that, none but those counted stale.
            s = [p["seq"] for p in got]
            assert s == sorted(set(s)), f"{sensor}: seq disorder {s}"
            gaps = s[-1] - s[0] + 1 - len(s)
            assert gaps <= stale, f"{sensor}: {gaps} frames missing, {stale} counted stale"
            # 30 fps on the mesh axis (the sensor's crystal drifts at most 50 ppm)
            dt = np.diff([p["t_capture_ns"] for p in got])
            assert np.median(dt) == pytest.approx(1e9 / 30, rel=1e-3), f"{sensor}: frame period"

        r = _cli("get", "fusionkit/sensors/*/info", *seed, "--timeout", "20")
        assert r.returncode == 0, r.stderr.decode()
        infos = [orjson.loads(line) for line in r.stdout.splitlines()]
        assert len(infos) == 4 and all(i["payload"]["clock"] for i in infos)

        r = _cli("ps", *seed)
        assert r.returncode == 0, r.stderr.decode()
        table = r.stdout.decode()
        assert "mesh-clock" in table and "kinect-capture" in table and "error-predict" in table

        # error-predict rates every sensor's frames with the shipped default model
        r = _cli("sub", "fusionkit/sensors/*/rated", *seed, "--count", "40", "--timeout", "60")
        assert r.returncode == 0, r.stderr.decode()
        rated = [orjson.loads(line)["payload"] for line in r.stdout.splitlines()]
        assert len(rated) == 40 and {p["model"]["name"] for p in rated} == {"error-boosting"}
        r = _cli("model", "show", *seed)
        assert r.returncode == 0 and "error-boosting" in r.stdout.decode(), r.stderr.decode()
        # hot-swap to the shipped gamma model from the command line, then back
        for name in ("error-gamma", "error-boosting"):
            # a bound, not a deadline: rating four sensors keeps a loaded machine busy
            r = _cli("model", "swap", f"{ROOT}/models/{name}.onnx", *seed, "--timeout", "90")
            assert r.returncode == 0, r.stdout.decode() + r.stderr.decode()
            assert f"serving {name}" in r.stdout.decode()
        # not a model: refused, the old one stays
        r = _cli("model", "swap", __file__, *seed, "--timeout", "90")
        assert r.returncode == 1 and "refused" in r.stdout.decode()
        assert up.interrupt() == 0, up.output()
        assert not _restarts(up.lines), _restarts(up.lines)
    finally:
        up.kill()


def _counters(seed: tuple[str, ...], service: str) -> dict:
    """The counters of ``service``'s stats ({} while it does not answer)."""
    r = _cli("get", f"fusionkit/stats/{service}/*", *seed, "--timeout", "20")
    lines = r.stdout.splitlines() if r.returncode == 0 else []
    return orjson.loads(lines[0])["payload"]["counters"] if lines else {}


def _registrations(seed: tuple[str, ...]) -> dict[str, dict]:
    """``fusionkit get 'fusionkit/registration/**'``: sensor -> its registration message."""
    r = _cli("get", "fusionkit/registration/**", *seed, "--timeout", "20")
    if r.returncode != 0:
        return {}
    msgs = [orjson.loads(line) for line in r.stdout.splitlines()]
    return {m["payload"]["sensor_id"]: m["payload"] for m in msgs}


SENSORS = [f"kinect-{i}" for i in range(4)]


def _progress(regs: dict[str, dict]) -> tuple:
    """What changes while the registrar works: each sensor's status, samples and revision."""
    return tuple(sorted((s, r["status"], r["samples"], r["revision"]) for s, r in regs.items()))


def test_up_registers_all_four_sensors_and_a_restart_restores_them(state_dir, record_property):
    """The acceptance of the registrar: ``fusionkit up`` + ``fusionkit get
    'fusionkit/registration/**'`` shows 4 registered sensors (on an idle machine within
    about 30 s, recorded as ``seconds_to_registered``; how long depends on the load, so the
    wait fails only when the registrations stop changing); the next ``up`` (same state dir)
    has them registered at once, from the state file."""
    port = free_port()
    seed = ("--connect", f"tcp/127.0.0.1:{port}")
    t0 = time.monotonic()
    http, exporter = _exporter_ports()
    # the skeletons alone: the registration is theirs (markers are measured by their own test)
    up = fusionkit("up", "--no-markers", "--port", str(port), *exporter)
    try:
        up.wait_for("registrar/local serving", STALL_S)
        polled: list[dict[str, dict]] = [{}]

        def all_registered() -> bool:
            polled.append(_registrations(seed))
            regs = polled[-1]
            return sorted(regs) == SENSORS and all(
                r["status"] == "registered" for r in regs.values()
            )

        try:
            wait_until(
                all_registered,
                STALL_S,
                0.5,
                what="4 sensors registered",
                progress=lambda: _progress(polled[-1]),
            )
        except AssertionError as exc:
            raise AssertionError(f"{exc}\n{up.output()[-4000:]}") from None
        regs = polled[-1]
        took = time.monotonic() - t0
        record_property("seconds_to_registered", round(took, 1))
        print(f"fusionkit up: all 4 sensors registered after {took:.1f} s")
        assert regs["kinect-0"]["source"] == "main"
        assert all(regs[s]["source"] == "skeleton" for s in SENSORS[1:]), regs
        r = _cli("registration", "show", *seed)
        assert r.returncode == 0, r.stderr.decode()
        rows = [ln.split() for ln in r.stdout.decode().splitlines() if ln.startswith("kinect-")]
        assert [row[1] for row in rows] == ["registered"] * 4
        # the fuser (polling mesh-clock's clock): fused frames, registered, and the fused user.
        # A frame fuses only the rated frames that reached the fuser within its delay and
        # extrapolation: on a machine too busy to rate in time (load 13 on 2 cores: 10 s of
        # frames without a user were seen) users come later, so they are waited for by count
        r = _cli("sub", "fusionkit/fused/frame", *seed, "--count", "30", "--timeout", "60")
        assert r.returncode == 0, r.stderr.decode()
        frames = [orjson.loads(line)["payload"] for line in r.stdout.splitlines()]
        assert len(frames) == 30 and all(f["type"] == "fused_frame" for f in frames)
        assert all(f["registered"] for f in frames)
        # 3 s of the user: in the wide area of `up` a person at its fringe is seen by one
        # sensor for a while (10 user messages from kinect-1 alone were seen at load 15)
        # (on a loaded machine the other sensors' frames may all come too late for a while:
        # at load 5, 90 messages of kinect-0 alone were seen; so up to 5 rounds of 90)
        fused_by: set[str] = set()
        for _ in range(5):
            r = _cli("sub", "fusionkit/fused/users/*", *seed, "--count", "90", "--timeout", "100")
            assert r.returncode == 0, r.stderr.decode()
            users = [orjson.loads(line) for line in r.stdout.splitlines()]
            assert len(users) == 90 and all(m["payload"]["type"] == "fused_user" for m in users)
            assert all(
                m["key"] == f"fusionkit/fused/users/{m['payload']['user_id']}" for m in users
            )
            fused_by |= {s for m in users for s in m["payload"]["sensors"]}
            if len(fused_by) >= 2:
                break
        assert len(fused_by) >= 2, f"users fused from {sorted(fused_by)} alone in 450 messages"
        r = _cli("fuser", "config", *seed)
        assert r.returncode == 0 and "rate_hz" in r.stdout.decode(), r.stderr.decode()
        assert "fuser/local" in up.output() and "clock=polling" in up.output()
        # the exporter (started by default): the address `up` names serves the fused skeletons
        assert f"open http://127.0.0.1:{http}/" in up.output()
        wait_until(
            lambda: _get_json(f"http://127.0.0.1:{http}/frame").get("Skeletons"), STALL_S, 0.5,
            what="a fused skeleton on the exporter's GET /frame",
        )  # fmt: skip
        skeleton = _get_json(f"http://127.0.0.1:{http}/frame")["Skeletons"][0]
        assert len(skeleton["absoluteRawSkeleton"]) == 25
        assert _get_json(f"http://127.0.0.1:{http}/api/v1/health")["frame"]["registered"]
        assert up.interrupt() == 0, up.output()
        assert not _restarts(up.lines), _restarts(up.lines)
    finally:
        first_log = up.output()
        up.kill()
    assert (state_dir / "registration.json").is_file()

    port = free_port()
    seed = ("--connect", f"tcp/127.0.0.1:{port}")
    up = fusionkit("up", "--port", str(port), "--only", "mesh-clock,registrar")
    try:
        up.wait_for("restored the registration of 4 sensor(s)", STALL_S)
        again = _registrations(seed)
        assert sorted(again) == SENSORS
        # what was saved comes back, at once: every sensor with the status it was saved with
        # (registered when the first run stopped, unless its data then said otherwise: a
        # loaded machine can make a pair stale), the others restored from the file
        saved = orjson.loads((state_dir / "registration.json").read_bytes())["sensors"]
        registrar_log = "\n".join(ln for ln in first_log.splitlines() if "registrar" in ln)
        said = (
            f"restored { {s: (r['status'], r['source']) for s, r in again.items()} }, saved "
            f"{ {s: d['status'] for s, d in saved.items()} }\n{registrar_log[-4000:]}"
        )
        assert {s: r["status"] for s, r in again.items()} == {
            s: d["status"] for s, d in saved.items()
        }, said
        assert sum(again[s]["status"] == "registered" for s in SENSORS[1:]) >= 1, said
        assert all(again[s]["source"] == "restored" for s in SENSORS[1:]), said
        assert up.interrupt() == 0, up.output()
    finally:
        up.kill()


def test_up_tracks_the_simulated_props_as_rigid_bodies_and_stops_cleanly(state_dir):
    """``fusionkit up`` (markers on by default): the simulated props, defined in the state
    folder at the first start, found as rigid bodies on their keys (issue 13: within a minute
    on an idle machine), and every service, the image processes too, stopped by Ctrl-C.

    At ``--images-nice 0``: by default the image processes yield the CPU to everything else,
    and beside a full suite (load 8 and more on 2 cores) that can leave them none at all for
    minutes (seen: no image in 60 s), which is the point of the default, not a fault. The
    default priority is what test_up_serves_four_sensors_at_30_fps_and_stops_cleanly runs."""
    port = free_port()
    seed = ("--connect", f"tcp/127.0.0.1:{port}")
    up = fusionkit("up", "--images-nice", "0", "--port", str(port), *_exporter_ports()[1])
    try:
        up.wait_for("fuser/local serving", STALL_S)
        assert "defined the simulated props wand, tool, headset" in up.output()
        # on a loaded machine the images come slowly, so the wait follows the fuser's
        # counters (marker frames in, up to 900, then bodies out)
        fuser: list[dict] = [{}]

        def bodies_out() -> bool:
            fuser.append(_counters(seed, "fuser"))
            return fuser[-1].get("rigid_out", 0) >= 10

        def toward_bodies() -> tuple[int, int]:
            c = fuser[-1]
            return min(c.get("marker_frames_in", 0), 900), c.get("rigid_out", 0)

        try:
            wait_until(bodies_out, STALL_S, 1.0, what="10 rigid bodies", progress=toward_bodies)
        except AssertionError as exc:
            stats = _cli("get", "fusionkit/stats/**", *seed, "--timeout", "20").stdout.decode()
            raise AssertionError(f"{exc}\n{stats}\n{up.output()[-6000:]}") from None
        r = _cli("sub", "fusionkit/fused/rigid/**", *seed, "--count", "10", "--timeout", "100")
        assert r.returncode == 0, r.stderr.decode()
        bodies = [orjson.loads(line) for line in r.stdout.splitlines()]
        assert len(bodies) == 10, up.output()[-3000:]
        for m in bodies:
            p = m["payload"]
            assert p["type"] == "rigid_body" and m["key"] == f"fusionkit/fused/rigid/{p['name']}"
            assert p["name"] in {"wand", "tool", "headset"} and p["markers_used"] >= 3
            assert np.linalg.norm(p["orientation"]) == pytest.approx(1.0, abs=1e-3)
        assert (state_dir / "rigid_bodies.toml").is_file()
        assert up.interrupt() == 0, up.output()[-6000:]
        assert not _restarts(up.lines), _restarts(up.lines)
    finally:
        up.kill()


def test_services_stop_when_the_supervisor_is_killed():
    """A killed `fusionkit up` leaves no services behind (they watch their supervisor)."""
    port = free_port()
    up = fusionkit("up", "--port", str(port), "--only", "mesh-clock,kinect-capture")
    try:
        up.wait_for("publishing", STALL_S)
        children = supervised_by(up.popen.pid)
        assert len(children) == 2
        os.kill(up.popen.pid, signal.SIGKILL)  # the supervisor alone: it cannot stop them
        up.popen.wait(5)
        # each polls its supervisor every second; the guard is for a loaded machine
        wait_until(
            lambda: not supervised_by(up.popen.pid),
            STALL_S,
            0.1,
            what="the services to stop after their supervisor died",
        )
    finally:
        up.kill()


@pytest.mark.parametrize("after_s", [0.0, 0.5, 2.0])
def test_ctrl_c_while_up_starts_exits_0_quietly_and_leaves_nothing(state_dir, after_s):
    """Ctrl-C in the first seconds (issue 17: each child still importing printed a
    KeyboardInterrupt traceback and exited -2, and ``up`` exited 1): exit 0, no traceback,
    every child gone, within 12 s. ``after_s`` after ``up`` said what it starts: its children
    are being spawned, in the interpreter's start or their imports, or starting to serve.
    (A Ctrl-C within the first tenth of a second of any Python program, in the interpreter's
    own start before any code of ours runs, is Python's to report.)"""
    port = free_port()
    _http, flags = _exporter_ports()
    up = fusionkit("up", "--port", str(port), *flags)
    try:
        up.wait_for("(Ctrl-C stops all)", STALL_S)
        time.sleep(after_s)
        t0 = time.monotonic()
        code = up.interrupt(STALL_S)
        took = time.monotonic() - t0
        said = up.output()
        assert code == 0, said
        assert "Traceback" not in said and "KeyboardInterrupt" not in said, said
        assert took < 12, f"{took:.1f} s to stop\n{said}"
        wait_until(lambda: not supervised_by(up.popen.pid), STALL_S, 0.1, what="no child left")
    finally:
        up.kill()
