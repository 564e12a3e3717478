"""Each service's ``__main__`` as a subprocess: it starts, joins the mesh, exits 0 on SIGINT,
and refuses a bad configuration with exit code 2 and a message naming the problem."""

from __future__ import annotations

import subprocess
import sys

import pytest

from tests.integration.meshutil import free_port
from tests.smoke.procutil import service

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_mesh_clock_and_kinect_capture_exit_0_on_sigint():
    seed = f"tcp/127.0.0.1:{free_port()}"
    clock = service("mesh_clock", "--listen", seed, "--no-multicast", "--instance", "smoke")
    capture = None
    try:
        clock.wait_for("started")
        capture = service(
            "kinect_capture",
            "--listen",
            "tcp/127.0.0.1:0",
            "--connect",
            seed,
            "--no-multicast",
            "--instance",
            "smoke",
            "--sensors",
            "2",
        )
        capture.wait_for("publishing")
        assert capture.interrupt() == 0, capture.output()
        assert "stopped" in capture.output()
        assert clock.interrupt() == 0, clock.output()
    finally:
        clock.kill()
        if capture is not None:
            capture.kill()


@pytest.mark.parametrize(
    ("module", "args", "message"),
    [
        ("kinect_capture", ["--source", "replay"], "needs --recording"),
        ("kinect_capture", ["--sensors", "0"], "sensors must be 1..16"),
        ("kinect_capture", ["--speed", "-1", "--source", "replay", "--recording", "x"], "speed"),
        ("mesh_clock", ["--connect", "localhost"], "localhost"),
        ("mesh_clock", ["--instance", "a/b"], "instance"),
        ("registrar", ["--user-mode", "crowd"], "user_mode"),
        ("registrar", ["--solve-interval", "0"], "solve_interval_s"),
        ("registrar", ["--main-sensor", "kinect/0"], "main_sensor"),
        ("registrar", ["--sensors", "a b"], "sensor_filter"),
        ("fuser", ["--rate", "0"], "rate_hz"),
        ("fuser", ["--approach", "mean"], "approach"),
        ("fuser", ["--max-speed-m-s", "0"], "filters.max_speed_m_s"),
        ("fuser", ["--sensors", "a/b"], "sensor_filter"),
    ],
)
def test_bad_configuration_is_refused_with_a_message(module, args, message):
    r = subprocess.run(
        [sys.executable, "-m", f"fusionkit_services.{module}", "--no-multicast", *args],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2, r.stderr
    assert message in r.stderr


def test_registrar_exits_0_on_sigint_and_saves_its_state(state_dir):
    seed = f"tcp/127.0.0.1:{free_port()}"
    common = ("--no-multicast", "--instance", "smoke")
    clock = service("mesh_clock", "--listen", seed, *common)
    registrar = None
    try:
        clock.wait_for("started")
        registrar = service("registrar", "--listen", "tcp/127.0.0.1:0", "--connect", seed, *common)
        registrar.wait_for("serving")
        assert registrar.interrupt() == 0, registrar.output()
        assert "stopped" in registrar.output()
        assert (state_dir / "registration.json").is_file()  # saved on the way out
        assert clock.interrupt() == 0, clock.output()
    finally:
        clock.kill()
        if registrar is not None:
            registrar.kill()


def test_fuser_hosts_the_clock_or_polls_it_and_exits_0_on_sigint():
    """Alone it is the clock host (and here the seed); beside mesh-clock, with --no-clock,
    it waits for the clock before it starts fusing."""
    seed = f"tcp/127.0.0.1:{free_port()}"
    common = ("--no-multicast", "--instance", "smoke")
    fuser = service("fuser", "--listen", seed, *common)
    polling = None
    try:
        line = fuser.wait_for("serving")
        assert "clock=hosting" in line
        polling = service(
            "fuser", "--listen", "tcp/127.0.0.1:0", "--connect", seed, "--no-clock", *common
        )
        polling.wait_for("waiting for the mesh clock")
        assert "clock=polling" in polling.wait_for("serving")
        assert polling.interrupt() == 0, polling.output()
        assert fuser.interrupt() == 0, fuser.output()
        assert "stopped" in fuser.output()
    finally:
        fuser.kill()
        if polling is not None:
            polling.kill()


def test_bad_environment_is_refused_with_its_name():
    r = subprocess.run(
        [sys.executable, "-m", "fusionkit_services.kinect_capture"],
        capture_output=True,
        text=True,
        timeout=60,
        env={**__import__("os").environ, "FUSIONKIT_SENSORS": "four"},
    )
    assert r.returncode == 2
    assert "FUSIONKIT_SENSORS" in r.stderr


def test_registrar_refuses_a_bad_environment_with_its_name():
    r = subprocess.run(
        [sys.executable, "-m", "fusionkit_services.registrar"],
        capture_output=True,
        text=True,
        timeout=60,
        env={**__import__("os").environ, "FUSIONKIT_SOLVE_INTERVAL_S": "soon"},
    )
    assert r.returncode == 2
    assert "FUSIONKIT_SOLVE_INTERVAL_S" in r.stderr
