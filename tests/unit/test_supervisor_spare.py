"""Warm spares (fusionkit.supervisor, fusionkit.mesh.entry): a killed service is replaced by
a spare that had done its imports before, at once; a service that fails at start gets no
spare and backs off; the supervisor's death ends its spares too. Real processes, each a real
service (a Zenoh session on loopback) run by the services' own entry point."""

from __future__ import annotations

import asyncio
import io
import os
import re
import signal
import sys
import time

import pytest

from fusionkit import supervisor
from fusionkit.supervisor import ServiceProcess, Supervisor

pytestmark = pytest.mark.integration

#: Seconds a step may take before the test fails as hung (not a claim on a loaded machine).
HANG_S = 90.0
SESSION = ("--no-multicast", "--listen", "tcp/127.0.0.1:0", "--instance", "t")

# A service that records, in $TOY_LOG, when its module was imported and when it ran.
TOY_MAIN = """
import sys
from fusionkit.mesh.entry import run
sys.exit(run("toysvc"))
"""
TOY_SERVICE = """
import os, pathlib, time
LOG = pathlib.Path(os.environ["TOY_LOG"])
with LOG.open("a") as f:
    f.write(f"imported {os.getpid()} {time.time_ns()}\\n")
SERVICE = "toy"
async def main(ctx):
    with LOG.open("a") as f:
        f.write(f"ran {os.getpid()} {time.time_ns()}\\n")
    if os.environ.get("TOY_FAIL"):
        raise ValueError("failing at start, as asked")
    print("running", flush=True)
    await ctx.stop.wait()
"""


@pytest.fixture
def toy(tmp_path):
    pkg = tmp_path / "toysvc"
    pkg.mkdir()
    (pkg / "__init__.py").write_text('"""A toy service."""\n')
    (pkg / "__main__.py").write_text(TOY_MAIN)
    (pkg / "service.py").write_text(TOY_SERVICE)
    log = tmp_path / "toy.log"
    env = {**os.environ, "PYTHONPATH": str(tmp_path), "TOY_LOG": str(log)}
    return env, log


def _events(log) -> list[tuple[str, int, int]]:
    """(what, pid, time_ns) in the order the toy processes wrote them."""
    if not log.exists():
        return []
    return [
        (w, int(p), int(t)) for w, p, t in (ln.split() for ln in log.read_text().split("\n") if ln)
    ]


async def _until(pred, what: str, out: io.StringIO, task: asyncio.Future) -> None:
    deadline = time.monotonic() + HANG_S
    while not pred():
        assert time.monotonic() < deadline, f"hung waiting for {what}:\n{out.getvalue()}"
        assert not task.done(), f"the supervisor ended waiting for {what}:\n{out.getvalue()}"
        await asyncio.sleep(0.05)


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    with open(f"/proc/{pid}/stat") as f:  # a zombie not yet reaped counts as gone
        return f.read().rsplit(")", 1)[1].split()[0] == "Z"


def test_a_killed_service_is_replaced_at_once_by_a_spare_that_imported_before(toy, monkeypatch):
    env, log = toy
    monkeypatch.setattr(supervisor, "SPARE_AFTER_S", 0.5)
    out = io.StringIO()
    sup = Supervisor([ServiceProcess("toy", "toysvc", SESSION, spare=True)], out=out, env=env)

    def pids(pattern: str) -> list[int]:
        return [int(p) for p in re.findall(pattern, out.getvalue())]

    async def scenario() -> tuple[int, int, int]:
        task = asyncio.ensure_future(sup.run())
        await _until(lambda: "running" in out.getvalue(), "the first child", out, task)
        await _until(lambda: pids(r"\[pid (\d+), waiting\]"), "its spare", out, task)
        first = pids(r"toy +\| \[pid (\d+)\]")[0]
        spare = pids(r"\[pid (\d+), waiting\]")[0]
        # the spare has done its imports, and waits: it has not run
        await _until(
            lambda: ("imported", spare) in [e[:2] for e in _events(log)],
            "the spare's imports",
            out,
            task,
        )
        assert ("ran", spare) not in [e[:2] for e in _events(log)]
        t_kill = time.time_ns()
        os.kill(first, signal.SIGKILL)
        await _until(
            lambda: ("ran", spare) in [e[:2] for e in _events(log)], "the spare to run", out, task
        )
        # and a new spare waits for the next time
        await _until(lambda: len(pids(r"\[pid (\d+), waiting\]")) == 2, "a second spare", out, task)
        second_spare = pids(r"\[pid (\d+), waiting\]")[1]
        sup.stop()
        assert await asyncio.wait_for(task, HANG_S) == 0, out.getvalue()
        return t_kill, spare, second_spare

    t_kill, spare, second_spare = asyncio.run(scenario())
    text = out.getvalue()
    assert "restarting in 0.0 s" in text  # no backoff for a spare that waits
    assert f"[the warm spare runs: pid {spare}]" in text
    imported = {p: t for w, p, t in _events(log) if w == "imported"}
    ran = {p: t for w, p, t in _events(log) if w == "ran"}
    assert imported[spare] < t_kill < ran[spare]  # its imports were done before it was needed
    assert second_spare not in ran  # the second spare never ran
    for pid in (spare, second_spare):
        assert _gone(pid), f"pid {pid} outlived the stop:\n{text}"


def test_a_spare_that_dies_while_it_waits_is_replaced(toy, monkeypatch):
    env, _log = toy
    monkeypatch.setattr(supervisor, "SPARE_AFTER_S", 0.5)
    out = io.StringIO()
    sup = Supervisor([ServiceProcess("toy", "toysvc", SESSION, spare=True)], out=out, env=env)

    def spares() -> list[int]:
        return [int(p) for p in re.findall(r"\[pid (\d+), waiting\]", out.getvalue())]

    async def scenario() -> None:
        task = asyncio.ensure_future(sup.run())
        await _until(lambda: spares(), "a spare", out, task)
        os.kill(spares()[0], signal.SIGKILL)
        await _until(lambda: len(spares()) == 2, "another spare", out, task)
        sup.stop()
        assert await asyncio.wait_for(task, HANG_S) == 0, out.getvalue()

    asyncio.run(scenario())
    assert "(spare) | [exited with code -9; starting another]" in out.getvalue()
    assert "restarting" not in out.getvalue()  # the service itself ran on


def test_a_service_failing_at_start_backs_off_and_gets_no_spare(toy, monkeypatch):
    env, log = toy
    out = io.StringIO()
    procs = [ServiceProcess("toy", "toysvc", SESSION, spare=True)]
    sup = Supervisor(procs, out=out, env={**env, "TOY_FAIL": "1"})

    async def scenario() -> None:
        task = asyncio.ensure_future(sup.run())
        await _until(
            lambda: out.getvalue().count("restarting in") >= 3, "three restarts", out, task
        )
        sup.stop()
        await asyncio.wait_for(task, HANG_S)

    asyncio.run(scenario())
    text = out.getvalue()
    waits = [float(w) for w in re.findall(r"restarting in ([\d.]+) s", text)]
    assert waits[:3] == [0.5, 1.0, 2.0], text  # the cold backoff, as without spares
    assert "waiting]" not in text and "(spare)" not in text, text


def test_the_supervise_command_leaves_nothing_when_it_is_killed(toy, tmp_path):
    env, log = toy
    from tests.smoke.procutil import Proc, supervised_by

    proc = Proc(
        [sys.executable, "-m", "fusionkit.cli", "supervise", "toysvc", *SESSION],
        env={k: env[k] for k in ("PYTHONPATH", "TOY_LOG")},
    )
    try:
        proc.wait_for("waiting]", HANG_S)  # its spare, 3 s after the service ran
        children = supervised_by(proc.popen.pid)
        assert len(children) == 2, proc.lines  # the service and its spare
        os.kill(proc.popen.pid, signal.SIGKILL)
        deadline = time.monotonic() + HANG_S
        while not all(_gone(pid) for pid in children):
            assert time.monotonic() < deadline, f"still running: {children}"
            time.sleep(0.1)
    finally:
        proc.kill()
