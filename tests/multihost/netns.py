"""Two emulated machines for the multi-host tests: Linux network namespaces joined by a veth
pair (A 10.77.0.1, B 10.77.0.2), and child processes run in them whose output is collected by
threads. Needs root and ``ip netns``; names are unique per run, so parallel runs never share
one. The fixtures (tests/multihost/conftest.py) remove everything, also when a test fails.
"""

from __future__ import annotations

import os
import queue
import secrets
import shutil
import signal
import subprocess
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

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

    def set_link(self, up: bool) -> None:
        """Cut (``up=False``) or restore the link between the hosts: A's end of the veth
        pair down or up (packets in flight are lost, as with a pulled cable)."""
        _ip("-n", self.a.netns, "link", "set", self.veth[0], "up" if up else "down")

    def exists(self) -> bool:
        names = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
        links = subprocess.run(["ip", "-o", "link"], capture_output=True, text=True).stdout
        return any(n in names for n in self.netns) or any(v in links for v in self.veth)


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
        #: every stdout line with the wall time (ns) it was read
        self.timed: list[tuple[int, str]] = []
        self.stderr: list[str] = []
        self._threads = [
            threading.Thread(target=self._pump, args=(self.popen.stdout, self._line)),
            threading.Thread(target=self._pump, args=(self.popen.stderr, self.stderr.append)),
        ]
        for t in self._threads:
            t.daemon = True
            t.start()

    def _line(self, line: str) -> None:
        self.timed.append((time.time_ns(), line))
        self.lines.put(line)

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


def diagnostics(procs: Sequence[Process]) -> str:
    return "\n".join(p.tail() for p in procs)
