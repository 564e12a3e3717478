"""``python -m fusionkit_services.mesh_clock [--listen EP] [--connect EP] [--no-multicast] ...``"""

from __future__ import annotations

import sys

from fusionkit.mesh.service import service_cli

from . import __doc__ as DESCRIPTION
from .service import SERVICE, main

if __name__ == "__main__":
    sys.exit(
        service_cli(
            SERVICE,
            prog="python -m fusionkit_services.mesh_clock",
            description=DESCRIPTION,
            build=lambda _args: main,
        )
    )
