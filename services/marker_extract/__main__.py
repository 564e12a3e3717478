"""``python -m fusionkit_services.marker_extract [--sensors ID|*] [--config FILE] ...``"""

import sys

from fusionkit.mesh.entry import run

if __name__ == "__main__":
    sys.exit(run(__package__))
