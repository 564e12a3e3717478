"""``python -m fusionkit_services.mesh_clock [--listen EP] [--connect EP] [--no-multicast] ...``"""

from __future__ import annotations

import sys

from fusionkit.interrupt import stop_quietly_while_starting


def main_cli() -> int:
    """Parse the flags and run the service (its modules imported here, after the guard)."""
    from fusionkit.mesh.service import service_cli

    from . import __doc__ as DESCRIPTION
    from .service import SERVICE, main

    return service_cli(
        SERVICE,
        prog="python -m fusionkit_services.mesh_clock",
        description=DESCRIPTION,
        build=lambda _args: main,
    )


if __name__ == "__main__":
    stop_quietly_while_starting()  # a Ctrl-C during the imports: exit 0, no traceback
    sys.exit(main_cli())
