"""CPU priority for best-effort work: a whole process below the mesh, and inside a process
its bulk work (image rendering, marker extraction) below its own event loop.

Two levels, because Linux's scheduler has two:

* **Between processes** (:func:`lower_process_priority`): with autogroups on (most desktop
  and server kernels, ``/proc/sys/kernel/sched_autogroup_enabled``), a process that leads its
  own session — every child of ``fusionkit up`` — gets its own scheduling group, and the
  groups share the CPU by the group's niceness alone. ``nice`` on the process then does
  nothing against the other services (measured here: a ``nice 10`` busy loop in its own
  session beside two others got 3.1 s of CPU in 5 s, as much as they; with its group at
  nice 10, 0.75 s). So the group's niceness is set too (``/proc/self/autogroup``).
* **Inside a process** (:func:`low_priority_executor`): Linux schedules each thread on its
  own, so ``setpriority(PRIO_PROCESS, tid, n)`` from a worker thread lowers that thread
  alone. The service's loop (signals, queries, the mesh clock, its stats) then stays prompt
  beside its own bulk work. Elsewhere the worker keeps the process's priority, and says so.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from functools import partial

__all__ = ["MAX_WORKER_NICE", "low_priority_executor", "lower_process_priority", "thread_niceness"]

#: The highest niceness Linux accepts (the lowest priority).
MAX_WORKER_NICE = 19

_log = logging.getLogger("fusionkit.mesh.workers")


def thread_niceness() -> int:
    """The calling thread's niceness (Linux: its own; elsewhere the process's)."""
    tid = threading.get_native_id() if sys.platform.startswith("linux") else 0
    return os.getpriority(os.PRIO_PROCESS, tid)


def lower_process_priority(increment: int) -> None:
    """Make this process ``increment`` nicer, against the other processes too: ``nice`` on it,
    and when it leads its own session under autogroups, its group's niceness as well (a
    process in its caller's session leaves that group alone: it is the caller's terminal's).
    Meant for a child before it runs its program (``preexec_fn``); unprivileged (only nicer)."""
    os.nice(increment)
    if increment and os.getsid(0) == os.getpid():
        try:
            with open("/proc/self/autogroup", "w") as f:
                f.write(str(os.nice(0)))  # the process's niceness, already within 0..19
        except OSError:  # no autogroups here (or not Linux): nice alone is what counts
            pass


def _lower_this_thread(increment: int) -> None:
    if not sys.platform.startswith("linux"):
        _log.warning("worker niceness %+d ignored: only Linux sets it per thread", increment)
        return
    tid = threading.get_native_id()
    target = min(os.getpriority(os.PRIO_PROCESS, tid) + increment, MAX_WORKER_NICE)
    os.setpriority(os.PRIO_PROCESS, tid, target)


def low_priority_executor(increment: int, name: str) -> ThreadPoolExecutor:
    """A one-thread executor whose thread runs ``increment`` (0..19) nicer than its creator.

    One thread: the work it takes is CPU-bound and mostly releases the GIL (numpy, OpenCV),
    so a second thread would only contend for the same cores. The caller shuts it down
    (``shutdown(wait=False, cancel_futures=True)`` at stop: a queued job is not waited for).
    """
    if not 0 <= increment <= MAX_WORKER_NICE:
        raise ValueError(f"worker niceness: must be 0..{MAX_WORKER_NICE}, got {increment}")
    return ThreadPoolExecutor(
        max_workers=1,
        thread_name_prefix=name,
        initializer=partial(_lower_this_thread, increment) if increment else None,
    )
