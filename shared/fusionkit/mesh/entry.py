"""Every service's entry point: ``python -m fusionkit_services.NAME`` runs
``run("fusionkit_services.NAME")`` from its ``__main__``.

The quiet Ctrl-C (:func:`fusionkit.interrupt.stop_quietly_while_starting`) comes first, then
the imports (a second or two under load), so a SIGINT during them is an exit 0, not a
traceback. This module itself imports nothing heavy.
"""

from __future__ import annotations

import importlib

from fusionkit.interrupt import stop_quietly_while_starting

__all__ = ["run"]


def run(package: str) -> int:
    """Run the service of ``package`` (e.g. ``"fusionkit_services.fuser"``): its ``service``
    module gives ``SERVICE`` and ``build(args)`` (or, for a service without options of its
    own, ``main``) and optionally ``add_arguments(parser)``; the package's docstring is its
    ``--help`` text. Returns the exit code."""
    stop_quietly_while_starting()  # a Ctrl-C during the imports: exit 0, no traceback
    from fusionkit.mesh.service import service_cli

    described = importlib.import_module(package)
    service = importlib.import_module(f"{package}.service")
    build = getattr(service, "build", None) or (lambda _args: service.main)
    return service_cli(
        service.SERVICE,
        prog=f"python -m {package}",
        description=described.__doc__,
        build=build,
        add_arguments=getattr(service, "add_arguments", None),
    )
