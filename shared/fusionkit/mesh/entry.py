"""Every service's entry point: ``python -m fusionkit_services.NAME`` runs
``run("fusionkit_services.NAME")`` from its ``__main__``.

The quiet Ctrl-C (:func:`fusionkit.interrupt.stop_quietly_while_starting`) comes first, then
the imports (a second or two under load), so a SIGINT during them is an exit 0, not a
traceback. This module itself imports nothing heavy.

**A warm spare** (``FUSIONKIT_SPARE=1`` in its environment, set by the supervisor of
``fusionkit up`` / ``fusionkit supervise``): the process does every import of its service,
then waits for one line on its standard input. ``go`` runs the service as if just started (its
flags parsed, its state and clock cache read, its session opened: all after the line, so
nothing it reads is stale); end of input (the supervisor is gone) exits 0. A restart then
costs the service's own start, not a fresh interpreter's: on a loaded 2-core machine 2.5 s
of the 3 s a restarted capture took before it published (docs/reliability.md).
"""

from __future__ import annotations

import contextlib
import importlib
import os
import signal
import sys

from fusionkit.interrupt import stop_quietly_while_starting

__all__ = ["GO", "SPARE_ENV", "STACKS_SIGNAL", "SUPERVISOR_PID_ENV", "run"]

#: Set by the supervisor (``fusionkit up``, ``fusionkit supervise``) in its children: its pid.
SUPERVISOR_PID_ENV = "FUSIONKIT_SUPERVISOR_PID"
#: The signal that makes a service print its threads' stacks (faulthandler, C level).
STACKS_SIGNAL = signal.SIGUSR1
#: Set (to ``1``) in a warm spare's environment.
SPARE_ENV = "FUSIONKIT_SPARE"
#: The line that makes a waiting spare run.
GO = b"go\n"
#: What every service imports only once it runs (service_cli, run_service): a spare imports
#: them while it waits.
_LATE_IMPORTS = ("fusionkit.mesh.config", "fusionkit.mesh.logs", "uvloop")


def _wait_as_spare(service) -> bool:
    """Import what the service would import late, then wait for :data:`GO`; False at the end
    of input or any other line (the supervisor is gone, or not ours: do not run)."""
    for name in (*_LATE_IMPORTS, *getattr(service, "SPARE_IMPORTS", ())):
        with contextlib.suppress(ImportError):  # uvloop on Windows: the service does without
            importlib.import_module(name)
    del os.environ[SPARE_ENV]  # the processes the service starts are not spares
    return sys.stdin.buffer.readline() == GO


def run(package: str) -> int:
    """Run the service of ``package`` (e.g. ``"fusionkit_services.fuser"``): its ``service``
    module gives ``SERVICE`` and ``build(args)`` (or, for a service without options of its
    own, ``main``) and optionally ``add_arguments(parser)`` and ``SPARE_IMPORTS`` (modules it
    imports only once it runs, which a warm spare imports ahead); the package's docstring is
    its ``--help`` text. Returns the exit code."""
    stop_quietly_while_starting()  # a Ctrl-C during the imports: exit 0, no traceback
    from fusionkit.mesh.service import service_cli

    described = importlib.import_module(package)
    service = importlib.import_module(f"{package}.service")
    if os.environ.get(SPARE_ENV) == "1" and not _wait_as_spare(service):
        return 0
    build = getattr(service, "build", None) or (lambda _args: service.main)
    return service_cli(
        service.SERVICE,
        prog=f"python -m {package}",
        description=described.__doc__,
        build=build,
        add_arguments=getattr(service, "add_arguments", None),
    )
