"""``python -m fusionkit_services.exporter [--bind ADDR] [--http-port PORT] [--no-compat] ...``"""

import sys

from fusionkit.mesh.entry import run

if __name__ == "__main__":
    sys.exit(run(__package__))
