"""A mesh across two machines, emulated by two Linux network namespaces joined by a veth pair.

Host A (10.77.0.1) runs the seed, mesh-clock, on ``tcp/10.77.0.1:7447`` and a subscriber;
host B (10.77.0.2) runs a two-sensor simulated capture that knows only the seed's address.
Each namespace has its own network stack, so nothing reaches the other host except over the
veth link, by explicit endpoints (multicast off): the deployment of docs/deployment.md in
miniature. Needs root and ``ip netns``; skipped otherwise. Names are unique per run, and the
namespaces, the link and every process are removed in finalizers, also when a test fails.
"""

from __future__ import annotations

import json
import queue
import subprocess
import sys
import time

import pytest

from tests.multihost.netns import (
    A_ADDRESS,
    B_ADDRESS,
    EXIT_DEADLINE_S,
    FRAMES_DEADLINE_S,
    LISTEN_DEADLINE_S,
    SEED,
    NetnsUnavailable,
    TwoHosts,
    diagnostics,
)

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_the_two_hosts_reach_each_other_over_their_link(hosts, processes):
    """The harness itself: a TCP round trip from A to B across the veth pair."""
    server = processes(
        "echo-server",
        hosts.b,
        [
            sys.executable,
            "-c",
            "import socket\n"
            f"s = socket.create_server(({B_ADDRESS!r}, 0))\n"
            "print(s.getsockname()[1], flush=True)\n"
            "c, _ = s.accept()\n"
            "c.sendall(c.recv(64)[::-1])\n",
        ],
    )
    port = int(server.lines.get(timeout=LISTEN_DEADLINE_S))
    client = subprocess.run(
        hosts.a.command(
            [
                sys.executable,
                "-c",
                "import socket, sys\n"
                f"c = socket.create_connection(({B_ADDRESS!r}, int(sys.argv[1])), timeout=5)\n"
                "c.sendall(b'fusionkit')\n"
                "print(c.recv(64).decode())\n",
                str(port),
            ]
        ),
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert client.returncode == 0, client.stderr
    assert client.stdout.strip() == "tiknoisuf"
    assert server.popen.wait(timeout=EXIT_DEADLINE_S) == 0


def test_cleanup_removes_namespaces_and_link():
    pair = TwoHosts()
    try:
        pair.setup()
    except NetnsUnavailable as exc:
        pair.cleanup()
        pytest.skip(f"cannot emulate two hosts: {exc}")
    try:
        assert pair.exists()
    finally:
        pair.cleanup()
    assert not pair.exists(), "namespaces or veth left behind"
    pair.cleanup()  # a second cleanup is harmless


def _sensor_of(line: str) -> str:
    """The sensor id of one `fusionkit sub` JSON line, checked against its payload."""
    record = json.loads(line)
    key, payload = record["key"], record["payload"]
    if isinstance(payload, str):
        payload = json.loads(payload)
    parts = key.split("/")
    assert parts[0] == "fusionkit" and parts[1] == "sensors" and parts[3] == "bodies", key
    assert payload["type"] == "bodies" and payload["sensor"] == parts[2], line[:300]
    return parts[2]


def test_body_frames_cross_from_a_capture_host_to_the_seed_host(hosts, processes):
    from fusionkit.sim.rig import default_rig

    expected = {s.sensor_id for s in default_rig(n_sensors=2).sensors}
    seed = processes(
        "mesh-clock",
        hosts.a,
        [sys.executable, "-m", "fusionkit_services.mesh_clock", "--listen", SEED, "--no-multicast"],
    )
    deadline = time.monotonic() + LISTEN_DEADLINE_S
    while not hosts.a.listening(7447):
        assert seed.running(), f"mesh-clock exited with {seed.popen.returncode}\n{seed.tail()}"
        assert time.monotonic() < deadline, f"mesh-clock never listened on {SEED}\n{seed.tail()}"
        time.sleep(0.1)

    subscriber = processes(
        "fusionkit sub",
        hosts.a,
        [
            sys.executable,
            "-m",
            "fusionkit.cli",
            "sub",
            "fusionkit/sensors/*/bodies",
            "--connect",
            SEED,
            "--listen",
            f"tcp/{A_ADDRESS}:0",
            "--no-multicast",
            "--count",
            "30",
        ],
    )
    capture = processes(
        "kinect-capture",
        hosts.b,
        [
            sys.executable,
            "-m",
            "fusionkit_services.kinect_capture",
            "--source",
            "sim",
            "--sensors",
            "2",
            "--listen",
            f"tcp/{B_ADDRESS}:0",
            "--connect",
            SEED,
            "--no-multicast",
        ],
    )
    everyone = (seed, subscriber, capture)

    seen: set[str] = set()
    frames = 0
    deadline = time.monotonic() + FRAMES_DEADLINE_S
    while seen != expected and time.monotonic() < deadline:
        try:
            line = subscriber.lines.get(timeout=0.2)
        except queue.Empty:
            assert capture.running(), f"capture exited early\n{diagnostics(everyone)}"
            if not subscriber.running() and subscriber.lines.empty():
                break
            continue
        seen.add(_sensor_of(line))
        frames += 1
    assert seen == expected, (
        f"after {frames} frames the subscriber on A saw sensors {sorted(seen)} of B's "
        f"{sorted(expected)}\n{diagnostics(everyone)}"
    )

    # The subscriber stops by itself after --count frames; the services on SIGINT.
    try:
        code = subscriber.popen.wait(timeout=FRAMES_DEADLINE_S)
    except subprocess.TimeoutExpired:
        code = subscriber.interrupt()
    assert code == 0, f"fusionkit sub exited with {code}\n{diagnostics(everyone)}"
    assert capture.interrupt() == 0, f"kinect-capture after SIGINT\n{capture.tail()}"
    assert seed.interrupt() == 0, f"mesh-clock after SIGINT\n{seed.tail()}"
