"""``python -m fusionkit_services.mesh_clock [--listen EP] [--connect EP] [--no-multicast] ...``"""

import sys

from fusionkit.mesh.entry import run

if __name__ == "__main__":
    sys.exit(run(__package__))
