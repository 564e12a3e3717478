"""``python -m fusionkit_services.fuser [--rate HZ] [--delay S] [--no-clock] ...``"""

import sys

from fusionkit.mesh.entry import run

if __name__ == "__main__":
    sys.exit(run(__package__))
