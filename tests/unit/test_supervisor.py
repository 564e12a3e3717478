"""The supervisor's stop path (fusionkit.supervisor): a child that outlives the grace period
prints where it is, is killed with everything it started, and the supervisor reports it
instead of crashing."""

from __future__ import annotations

import asyncio
import io
import os
import time

from fusionkit import supervisor
from fusionkit.supervisor import ServiceProcess, Supervisor

# A service that ignores the stop signal and starts a helper holding its output pipe open; it
# prints its stacks on SIGUSR1 as every service does (fusionkit.mesh.service.run_service).
STUBBORN = """
import faulthandler, pathlib, signal, subprocess, sys, time
signal.signal(signal.SIGINT, signal.SIG_IGN)
signal.signal(signal.SIGTERM, signal.SIG_IGN)
faulthandler.register(signal.SIGUSR1, all_threads=True)
helper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
pathlib.Path(sys.argv[1]).write_text(str(helper.pid))
print("ready", flush=True)
time.sleep(120)
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie (exited, not yet reaped by its parent) counts as gone
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()[0] != "Z"


def test_a_child_past_the_grace_is_killed_with_its_helpers_and_reported(tmp_path, monkeypatch):
    monkeypatch.setattr(supervisor, "STOP_GRACE_S", 1.0)
    (tmp_path / "stubborn.py").write_text(STUBBORN)
    pid_file = tmp_path / "helper.pid"
    out = io.StringIO()
    sup = Supervisor(
        [ServiceProcess("stubborn", "stubborn", (str(pid_file),))],
        out=out,
        env={**os.environ, "PYTHONPATH": str(tmp_path)},
    )

    async def run() -> int:
        task = asyncio.ensure_future(sup.run())
        deadline = time.monotonic() + 60  # a hang guard: the child starts in well under that
        while "ready" not in out.getvalue():
            assert time.monotonic() < deadline, out.getvalue()
            assert not task.done(), out.getvalue()
            await asyncio.sleep(0.05)
        sup.stop()  # SIGTERM, which the child ignores
        return await asyncio.wait_for(task, 60)

    code = asyncio.run(run())
    text = out.getvalue()
    assert code == 1, text  # killed, not a clean stop
    assert "still running after 1 s: stubborn; their threads' stacks, then killing" in text
    # where it was, through its own pipe, before the kill: the sleep on the script's last line
    where = f'stubborn.py", line {len(STUBBORN.splitlines())} in <module>'
    assert where in text, text
    stack = text.index(where)
    assert stack < text.index("[exited with code -9]"), text
    helper = int(pid_file.read_text())
    deadline = time.monotonic() + 10
    while _alive(helper):
        assert time.monotonic() < deadline, "the child's helper process survived the kill"
        time.sleep(0.05)


def test_no_services_is_an_error_not_a_hang():
    assert asyncio.run(Supervisor([]).run()) == 1


# A child still starting when the stop comes (no signal handler of its own yet, as a service
# in its imports), and one that fails on it.
STARTING = """
import sys, time
print("up and waiting", flush=True)
time.sleep(120)
"""
FAILING = """
import signal, sys, time
signal.signal(signal.SIGTERM, lambda *_: sys.exit(3))
print("up and waiting", flush=True)
time.sleep(120)
"""


def _stop_when_started(tmp_path, scripts: dict[str, str]) -> tuple[int, str]:
    for name, text in scripts.items():
        (tmp_path / f"{name}.py").write_text(text)
    out = io.StringIO()
    procs = [ServiceProcess(name, name, ()) for name in scripts]
    sup = Supervisor(procs, out=out, env={**os.environ, "PYTHONPATH": str(tmp_path)})

    async def run() -> int:
        task = asyncio.ensure_future(sup.run())
        deadline = time.monotonic() + 60  # a hang guard
        while out.getvalue().count("up and waiting") < len(scripts):
            assert time.monotonic() < deadline and not task.done(), out.getvalue()
            await asyncio.sleep(0.05)
        sup.stop()
        return await asyncio.wait_for(task, 60)

    code = asyncio.run(run())
    return code, out.getvalue()


def test_a_child_still_starting_when_stopped_is_a_clean_stop(tmp_path):
    """The stop is SIGTERM: a child with no handler yet (a service in its imports) ends
    quietly (-15), where SIGINT printed a KeyboardInterrupt traceback, and ``up`` exits 0;
    a child that fails on it still fails the stop."""
    code, text = _stop_when_started(tmp_path, {"starting": STARTING})
    assert code == 0 and "[exited with code -15]" in text and "Traceback" not in text, text
    code, text = _stop_when_started(tmp_path, {"starting": STARTING, "failing": FAILING})
    assert code == 1 and "[exited with code 3]" in text, text


def test_a_stop_while_a_child_is_being_spawned_stops_that_child_too(tmp_path, monkeypatch):
    """The stop comes while the supervisor spawns a child, before its process is known (CI:
    ``up`` interrupted 0.5 s in, its first service ran on until the kill past the grace and
    ``up`` exited 1): that child is stopped with SIGTERM too, promptly."""
    (tmp_path / "starting.py").write_text(STARTING)
    out = io.StringIO()
    sup = Supervisor(
        [ServiceProcess("starting", "starting", ())],
        out=out,
        env={**os.environ, "PYTHONPATH": str(tmp_path)},
    )
    spawn = asyncio.create_subprocess_exec
    stopped_at: list[float] = []

    async def spawn_and_stop_meanwhile(*args, **kwargs):
        spawning = asyncio.ensure_future(spawn(*args, **kwargs))
        await asyncio.sleep(0)  # the fork is under way
        stopped_at.append(time.monotonic())
        sup.stop()  # Ctrl-C now: the child is not in the supervisor's list yet
        return await spawning

    monkeypatch.setattr(supervisor.asyncio, "create_subprocess_exec", spawn_and_stop_meanwhile)
    code = asyncio.run(asyncio.wait_for(sup.run(), 60))
    took = time.monotonic() - stopped_at[0]
    text = out.getvalue()
    assert code == 0 and "[exited with code -15]" in text, text
    assert took < supervisor.STOP_GRACE_S, f"stopped only by the kill past the grace ({took:.1f} s)"
