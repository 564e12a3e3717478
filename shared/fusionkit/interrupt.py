"""Ctrl-C while a program is still starting (issue 17: ``fusionkit up`` interrupted in its
first seconds printed a traceback per child, each child exited with -2, and ``up`` with 1).

A Python process turns SIGINT into KeyboardInterrupt wherever its main thread is, which during
the imports of a service (a second or two under load) is somewhere in numpy or scipy: a
traceback, and the process dies of the signal. A stop asked for before the program does
anything is not a failure: :func:`stop_quietly_while_starting` makes SIGINT end it with
``SystemExit(code)`` (no traceback) until the program's own handling takes over: a service's
event loop installs its own SIGINT handler when it starts serving (``fusionkit.mesh.service``),
the supervisor its own when it starts its children.
"""

from __future__ import annotations

import signal
import threading
from types import FrameType

__all__ = ["stop_quietly_while_starting"]


def stop_quietly_while_starting(code: int = 0) -> None:
    """From now until something else handles SIGINT, a SIGINT exits with ``code``, quietly.
    For a program's entry point (``__main__``), on its main thread; elsewhere a no-op."""
    if threading.current_thread() is not threading.main_thread():
        return

    def stop(_signum: int, _frame: FrameType | None) -> None:
        raise SystemExit(code)

    signal.signal(signal.SIGINT, stop)
