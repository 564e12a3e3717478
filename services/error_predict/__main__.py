"""``python -m fusionkit_services.error_predict [--sensors ID|*] [--model FILE] ...``"""

import sys

from fusionkit.mesh.entry import run

if __name__ == "__main__":
    sys.exit(run(__package__))
