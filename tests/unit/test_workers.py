"""Lower CPU priority: a worker thread nicer than its creator, which keeps its own priority;
a whole process nicer against the others (its autogroup too when it leads its session)."""

import os
import subprocess
import sys
import threading
from functools import partial
from pathlib import Path

import pytest

from fusionkit.mesh.workers import (
    MAX_WORKER_NICE,
    low_priority_executor,
    lower_process_priority,
    thread_niceness,
)


def test_the_worker_thread_alone_runs_nicer():
    base = thread_niceness()
    pool = low_priority_executor(5, "test")
    try:
        worker_nice, worker_name = pool.submit(
            lambda: (thread_niceness(), threading.current_thread().name)
        ).result(timeout=60)
    finally:
        pool.shutdown(wait=True)
    assert worker_nice == min(base + 5, MAX_WORKER_NICE)
    assert worker_name.startswith("test")
    assert thread_niceness() == base  # the creating thread (a service's loop) is untouched


def test_no_increment_keeps_the_priority():
    base = thread_niceness()
    pool = low_priority_executor(0, "test")
    try:
        assert pool.submit(thread_niceness).result(timeout=60) == base
    finally:
        pool.shutdown(wait=True)


@pytest.mark.parametrize("increment", [-1, 20])
def test_a_niceness_out_of_range_is_refused(increment):
    with pytest.raises(ValueError, match=r"worker niceness: must be 0\.\.19"):
        low_priority_executor(increment, "test")


# the autogroup's niceness, the last word of /proc/self/autogroup ("/autogroup-42 nice 5");
# "-" without one: no file, or an empty one (CI's container reads it empty)
_REPORT = (
    "import os; from pathlib import Path; ag = Path('/proc/self/autogroup');"
    "print(os.nice(0), ((ag.read_text().split() if ag.exists() else []) or ['-'])[-1])"
)


def _own_group() -> str:
    """This process's autogroup niceness, "-" without one (as ``_REPORT`` prints it)."""
    mine = Path("/proc/self/autogroup")
    return ((mine.read_text().split() if mine.exists() else []) or ["-"])[-1]


def _child_priority(new_session: bool) -> tuple[int, str]:
    """(niceness, autogroup niceness or '-') of a child lowered by 5 before its exec."""
    out = subprocess.run(
        [sys.executable, "-c", _REPORT],
        start_new_session=new_session,
        preexec_fn=partial(lower_process_priority, 5),
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    ).stdout.split()
    return int(out[0]), out[1]


def _autogroups() -> bool:
    path = Path("/proc/sys/kernel/sched_autogroup_enabled")
    return path.exists() and path.read_text().strip() == "1"


def test_a_session_leader_is_lowered_against_the_other_processes_too():
    """Under autogroups a process in its own session competes as a group: its nice alone
    would not yield the CPU to the others, its group's niceness does."""
    base = os.nice(0)
    nice, group = _child_priority(new_session=True)
    assert nice == min(base + 5, MAX_WORKER_NICE)
    if _autogroups() and group != "-":  # a group that says its niceness
        assert group == str(nice)


def test_a_process_in_its_callers_session_leaves_the_callers_group_alone():
    """Not a session leader (run from a terminal): the group is the terminal's own."""
    before = _own_group()
    nice, group = _child_priority(new_session=False)
    assert nice == min(os.nice(0) + 5, MAX_WORKER_NICE)
    assert group == before
    assert _own_group() == before
