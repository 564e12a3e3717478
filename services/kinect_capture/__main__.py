"""``python -m fusionkit_services.kinect_capture [--source sim|replay|ntu|kinect] ...``"""

import sys

from fusionkit.mesh.entry import run

if __name__ == "__main__":
    sys.exit(run(__package__))
