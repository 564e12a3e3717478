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
import os
import queue
import secrets
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import pytest

pytestmark = [pytest.mark.integration, pytest.mark.slow]

PREFIX_LEN = 24
A_ADDRESS, B_ADDRESS = "10.77.0.1", "10.77.0.2"
SEED = f"tcp/{A_ADDRESS}:7447"

#: Deadlines (s): a namespace's listener to appear, body frames of every sensor to cross,
#: a process to exit after SIGINT. Each takes about a second on an idle machine: these are
#: guards against a hang, far beyond what a loaded one needs, not claims about its speed.
LISTEN_DEADLINE_S = 60.0
FRAMES_DEADLINE_S = 120.0
EXIT_DEADLINE_S = 60.0


class NetnsUnavailable(RuntimeError):
    """Network namespaces cannot be created here (not root, no `ip`, or not permitted)."""


def _ip(*args: str) -> None:
    run = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)
    if run.returncode != 0:
        raise subprocess.CalledProcessError(run.returncode, run.args, run.stdout, run.stderr)


@dataclass(frozen=True)
class Host:
    """One emulated machine: a network namespace with one address on the shared link."""

    netns: str
    address: str

    def command(self, argv: Sequence[str]) -> list[str]:
        # `ip netns exec` execs the command in place: the child's pid is the command's, so a
        # signal sent to it reaches the service itself.
        return ["ip", "netns", "exec", self.netns, *argv]

    def listening(self, port: int) -> bool:
        """Whether a TCP socket listens on `port` of this host's address."""
        run = subprocess.run(
            self.command(["ss", "-H", "-l", "-t", "-n", f"sport = :{port}"]),
            capture_output=True,
            text=True,
            timeout=10,
        )
        return f"{self.address}:{port}" in run.stdout


class TwoHosts:
    """Two namespaces, A and B, with a veth pair between them (10.77.0.1/24, 10.77.0.2/24)."""

    def __init__(self) -> None:
        token = secrets.token_hex(4)  # unique per run: parallel runs never share a name
        self.netns = (f"fk-{token}-a", f"fk-{token}-b")
        self.veth = (f"fk{token}a", f"fk{token}b")  # interface names: at most 15 characters
        self.a = Host(self.netns[0], A_ADDRESS)
        self.b = Host(self.netns[1], B_ADDRESS)
        self._created: list[str] = []

    def setup(self) -> None:
        """Create both hosts and the link; raise NetnsUnavailable if the kernel refuses."""
        if os.geteuid() != 0:
            raise NetnsUnavailable("network namespaces need root")
        if shutil.which("ip") is None or shutil.which("ss") is None:
            raise NetnsUnavailable("iproute2 (`ip`, `ss`) is not installed")
        try:
            _ip("netns", "add", self.netns[0])
            self._created.append(self.netns[0])
        except subprocess.CalledProcessError as exc:
            raise NetnsUnavailable(
                f"`ip netns add` is not permitted: {exc.stderr.strip()}"
            ) from None
        _ip("netns", "add", self.netns[1])
        self._created.append(self.netns[1])
        _ip("link", "add", self.veth[0], "type", "veth", "peer", "name", self.veth[1])
        for host, dev in ((self.a, self.veth[0]), (self.b, self.veth[1])):
            _ip("link", "set", dev, "netns", host.netns)
            _ip("-n", host.netns, "addr", "add", f"{host.address}/{PREFIX_LEN}", "dev", dev)
            _ip("-n", host.netns, "link", "set", dev, "up")
            _ip("-n", host.netns, "link", "set", "lo", "up")

    def cleanup(self) -> None:
        """Remove everything setup created (safe after a partial setup, and twice)."""
        # Still in the root namespace if setup stopped before moving it; gone otherwise.
        subprocess.run(["ip", "link", "del", self.veth[0]], capture_output=True, timeout=10)
        for netns in reversed(self._created):
            # Deleting a namespace destroys the veth end inside it, and with it the pair.
            subprocess.run(["ip", "netns", "del", netns], capture_output=True, timeout=10)
        self._created.clear()

    def exists(self) -> bool:
        names = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
        links = subprocess.run(["ip", "-o", "link"], capture_output=True, text=True).stdout
        return any(n in names for n in self.netns) or any(v in links for v in self.veth)


@pytest.fixture
def hosts(request) -> TwoHosts:
    pair = TwoHosts()
    request.addfinalizer(pair.cleanup)
    try:
        pair.setup()
    except NetnsUnavailable as exc:
        pytest.skip(f"cannot emulate two hosts: {exc}")
    return pair


class Process:
    """A child process whose output lines are collected by threads (never blocks the test)."""

    def __init__(self, name: str, argv: list[str]):
        self.name = name
        env = {k: v for k, v in os.environ.items() if not k.startswith("FUSIONKIT_")}
        env["PYTHONUNBUFFERED"] = "1"
        self.popen = subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            env=env,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.stderr: list[str] = []
        self._threads = [
            threading.Thread(target=self._pump, args=(self.popen.stdout, self.lines.put)),
            threading.Thread(target=self._pump, args=(self.popen.stderr, self.stderr.append)),
        ]
        for t in self._threads:
            t.daemon = True
            t.start()

    @staticmethod
    def _pump(stream, put) -> None:
        for raw in iter(stream.readline, b""):
            put(raw.decode(errors="replace").rstrip("\n"))

    def running(self) -> bool:
        return self.popen.poll() is None

    def interrupt(self, deadline_s: float = EXIT_DEADLINE_S) -> int | None:
        """SIGINT (Ctrl-C), then wait; the exit code, or None if it did not exit in time."""
        if self.running():
            self.popen.send_signal(signal.SIGINT)
        try:
            return self.popen.wait(timeout=deadline_s)
        except subprocess.TimeoutExpired:
            return None

    def kill(self) -> None:
        if self.running():
            self.popen.kill()
            self.popen.wait(timeout=10)

    def tail(self, n: int = 30) -> str:
        return f"--- {self.name} stderr (last {n} lines) ---\n" + "\n".join(self.stderr[-n:])


@pytest.fixture
def processes(request, hosts):
    """Start processes with `start(name, host, argv)`; any still running are killed at the end.

    Depends on `hosts`, so it is torn down first: no process outlives its namespace.
    """
    started: list[Process] = []

    def start(name: str, host: Host, argv: list[str]) -> Process:
        proc = Process(name, host.command(argv))
        started.append(proc)
        return proc

    def kill_all() -> None:
        for proc in started:
            proc.kill()

    request.addfinalizer(kill_all)
    return start


def diagnostics(procs: Sequence[Process]) -> str:
    return "\n".join(p.tail() for p in procs)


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
