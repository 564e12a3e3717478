"""A bare mesh peer for tests/multihost/test_partition.py: the Zenoh settings of every
FusionKit service (``fusionkit.mesh.session.zenoh_config``) and one role: ``pub`` puts
``test/peers/{name}`` at 30 Hz (as a capture or the fuser does), ``sub`` subscribes
``test/peers/**`` and once a second prints the names it heard from in that second as one JSON
line (as a consumer of the fused frames does). Stop it with a signal.

    python -m tests.multihost.gossip_peer NAME pub|sub LISTEN [CONNECT]
"""

from __future__ import annotations

import json
import sys
import threading
import time

import zenoh

from fusionkit.mesh.session import MeshSettings, zenoh_config

PERIOD_S = 1 / 30


def main(name: str, role: str, listen: str, connect: str | None) -> None:
    settings = MeshSettings(
        listen=(listen,), connect=(connect,) if connect else (), multicast=False
    )
    session = zenoh.open(zenoh_config(settings))
    heard: set[str] = set()
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            heard.add(str(sample.key_expr).rsplit("/", 1)[-1])

    if role == "sub":
        session.declare_subscriber("test/peers/**", on_sample)
    publisher = session.declare_publisher(f"test/peers/{name}") if role == "pub" else None
    next_report = time.monotonic() + 1.0
    while True:
        if publisher is not None:
            publisher.put(b"1")
        time.sleep(PERIOD_S)
        if role == "sub" and time.monotonic() >= next_report:
            next_report += 1.0
            with lock:
                names, heard = sorted(heard), set()
            print(json.dumps({"name": name, "heard": names}), flush=True)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4] if len(sys.argv) > 4 else None)
