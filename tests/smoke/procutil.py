"""Run the project's commands as subprocesses and wait on what they print (deadline loops)."""

from __future__ import annotations

import contextlib
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from fusionkit.mesh.entry import SUPERVISOR_PID_ENV

__all__ = ["Proc", "fusionkit", "kill_tree", "service", "supervised_by"]

#: Default seconds to wait for a line or an exit. A service starts and stops in about a second
#: on an idle machine; this is a guard against a hang, not a claim about a loaded one.
HANG_S = 60.0


def supervised_by(pid: int) -> list[int]:
    """Live processes started by the supervisor `pid` (``fusionkit up``, ``eval --online``):
    their environment names it. They run in sessions of their own (so a Ctrl-C reaches only
    the supervisor), so a signal to the supervisor's process group misses them."""
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            env = (d / "environ").read_bytes().split(b"\0")
        except OSError:
            continue
        if f"{SUPERVISOR_PID_ENV}={pid}".encode() in env:
            found.append(int(d.name))
    return found


def kill_tree(pid: int) -> None:
    """SIGKILL the process group `pid` leads and every process it supervises."""
    for target, kill in ((pid, os.killpg), *((c, os.kill) for c in supervised_by(pid))):
        with contextlib.suppress(ProcessLookupError):  # gone already
            kill(target, signal.SIGKILL)


class Proc:
    """A child process whose output lines are collected by a reader thread.

    It leads a process group of its own (``start_new_session``); `kill` ends the group and
    the services it supervises, so nothing outlives the test.
    """

    def __init__(self, argv: list[str], env: dict | None = None):
        self.argv = argv
        self.popen = subprocess.Popen(
            argv,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
            start_new_session=True,
        )
        self.lines: list[str] = []
        self._q: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for raw in self.popen.stdout:
            line = raw.decode(errors="replace").rstrip("\n")
            self.lines.append(line)
            self._q.put(line)

    def wait_for(self, text: str, timeout_s: float = HANG_S) -> str:
        deadline = time.monotonic() + timeout_s
        for line in list(self.lines):
            if text in line:
                return line
        while time.monotonic() < deadline:
            try:
                line = self._q.get(timeout=0.05)
            except queue.Empty:
                if self.popen.poll() is not None and self._q.empty():
                    break
                continue
            if text in line:
                return line
        raise AssertionError(
            f"{' '.join(self.argv[-6:])}: no line containing {text!r} within {timeout_s} s "
            f"(rc={self.popen.poll()}); output:\n" + "\n".join(self.lines[-40:])
        )

    def interrupt(self, timeout_s: float = HANG_S) -> int:
        """SIGINT (Ctrl-C) to the process, wait up to `timeout_s` s for its exit code, then
        `kill` what is left of its group."""
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGINT)
        try:
            return self.popen.wait(timeout_s)
        finally:
            self.kill()

    def kill(self) -> None:
        """SIGKILL the process, its group and its services (`kill_tree`); idempotent."""
        kill_tree(self.popen.pid)
        if self.popen.poll() is None:
            self.popen.wait(5)

    def output(self) -> str:
        return "\n".join(self.lines)


def service(module: str, *args: str) -> Proc:
    return Proc([sys.executable, "-m", f"fusionkit_services.{module}", *args])


def fusionkit(*args: str) -> Proc:
    return Proc([sys.executable, "-m", "fusionkit.cli", *args])
