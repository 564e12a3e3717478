"""``python -m fusionkit_services.exporter [--bind ADDR] [--http-port PORT] [--no-compat] ...``"""

from __future__ import annotations

import sys

from fusionkit.mesh.service import service_cli

from . import __doc__ as DESCRIPTION
from .service import SERVICE, add_arguments, build

if __name__ == "__main__":
    sys.exit(
        service_cli(
            SERVICE,
            prog="python -m fusionkit_services.exporter",
            description=DESCRIPTION,
            build=build,
            add_arguments=add_arguments,
        )
    )
