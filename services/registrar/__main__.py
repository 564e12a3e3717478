"""``python -m fusionkit_services.registrar [--main-sensor ID] [--state-file F] ...``"""

import sys

from fusionkit.mesh.entry import run

if __name__ == "__main__":
    sys.exit(run(__package__))
