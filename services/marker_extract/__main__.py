"""``python -m fusionkit_services.marker_extract [--sensors ID|*] [--config FILE] ...``"""

from __future__ import annotations

import sys

from fusionkit.interrupt import stop_quietly_while_starting


def main_cli() -> int:
    """Parse the flags and run the service (its modules imported here, after the guard)."""
    from fusionkit.mesh.service import service_cli

    from . import __doc__ as DESCRIPTION
    from .service import SERVICE, add_arguments, build

    return service_cli(
        SERVICE,
        prog="python -m fusionkit_services.marker_extract",
        description=DESCRIPTION,
        build=build,
        add_arguments=add_arguments,
    )


if __name__ == "__main__":
    stop_quietly_while_starting()  # a Ctrl-C during the imports: exit 0, no traceback
    sys.exit(main_cli())
