"""Run the project's commands as subprocesses and wait on what they print (deadline loops)."""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time

__all__ = ["Proc", "fusionkit", "service"]


class Proc:
    """A child process whose output lines are collected by a reader thread."""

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

    def wait_for(self, text: str, timeout_s: float = 20.0) -> str:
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

    def interrupt(self, timeout_s: float = 20.0) -> int:
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGINT)
        try:
            return self.popen.wait(timeout_s)
        finally:
            self.kill()

    def kill(self) -> None:
        if self.popen.poll() is None:
            self.popen.kill()
            self.popen.wait(5)

    def output(self) -> str:
        return "\n".join(self.lines)


def service(module: str, *args: str) -> Proc:
    return Proc([sys.executable, "-m", f"fusionkit_services.{module}", *args])


def fusionkit(*args: str) -> Proc:
    return Proc([sys.executable, "-m", "fusionkit.cli", *args])
