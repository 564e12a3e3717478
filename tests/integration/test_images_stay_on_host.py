"""deploy/zenoh/capture-host.json5 keeps the image frames on the capture host.

A capture-host session (the shipped file, its "off host" subject set to this machine's first
non-loopback interface) listens on loopback and on that interface; one peer connects over
loopback (marker-extract beside the capture), another over the interface (a machine elsewhere).
Image frames reach only the first; marker candidates reach both. Skipped on a machine without a
non-loopback IPv4 interface.
"""

from __future__ import annotations

import fcntl
import json
import socket
import struct
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import zenoh

from fusionkit.mesh.keys import KeySpace
from fusionkit.mesh.messages import MarkerFrameMsg
from fusionkit.mesh.messages.images import ImageFrameMsg
from fusionkit.mesh.session import MeshSettings, zenoh_config
from tests.integration.meshutil import free_port, wait_until

pytestmark = [pytest.mark.integration]

CAPTURE_HOST = Path(__file__).resolve().parents[2] / "deploy" / "zenoh" / "capture-host.json5"
KEYS = KeySpace()


def _off_host_interface() -> tuple[str, str] | None:
    """(name, IPv4 address) of the first interface other than loopback that has one."""
    for _, name in socket.if_nameindex():
        if name == "lo":
            continue
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:  # SIOCGIFADDR: the interface's IPv4 address
                raw = fcntl.ioctl(s.fileno(), 0x8915, struct.pack("256s", name.encode()[:15]))
            except OSError:
                continue
        return name, socket.inet_ntoa(raw[20:24])
    return None


def _peer(connect: str, listen_host: str) -> zenoh.Session:
    cfg = zenoh_config(
        MeshSettings(listen=(f"tcp/{listen_host}:0",), connect=(connect,), multicast=False)
    )
    return zenoh.open(cfg)


def test_images_never_leave_the_host_and_markers_do():
    found = _off_host_interface()
    if found is None:
        pytest.skip("no non-loopback IPv4 interface to leave the host by")
    iface, address = found
    lo_ep, off_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/{address}:{free_port()}"
    cfg = zenoh_config(
        MeshSettings(
            config_file=str(CAPTURE_HOST), listen=(lo_ep, off_ep), connect=(), multicast=False
        )
    )
    cfg.insert_json5(
        "access_control/subjects", json.dumps([{"id": "off host", "interfaces": [iface]}])
    )
    capture = zenoh.open(cfg)
    here, elsewhere = _peer(lo_ep, "127.0.0.1"), _peer(off_ep, address)
    got: dict[str, Counter] = {"here": Counter(), "elsewhere": Counter()}
    subs = [
        s.declare_subscriber(
            f"{KEYS.prefix}/sensors/**",
            lambda x, n=n: got[n].update([str(x.key_expr).rsplit("/", 1)[1]]),
        )
        for n, s in (("here", here), ("elsewhere", elsewhere))
    ]
    try:
        img = np.zeros((8, 8), np.uint16)
        image = ImageFrameMsg("kinect-0", 1, 1, img, img).encode()
        markers = MarkerFrameMsg("kinect-0", 1, 1).encode()
        img_pub = capture.declare_publisher(KEYS.sensor_images("kinect-0"))
        mk_pub = capture.declare_publisher(KEYS.sensor_markers("kinect-0"))

        def both_get_markers():
            img_pub.put(image)
            mk_pub.put(markers)
            time.sleep(0.05)
            return got["here"]["markers"] >= 5 and got["elsewhere"]["markers"] >= 5

        wait_until(both_get_markers, 20.0, what="markers on both sides")
        for _ in range(20):  # then more of both, with the links up all along
            img_pub.put(image)
            mk_pub.put(markers)
        wait_until(lambda: got["elsewhere"]["markers"] >= 25, 20.0, what="the last markers")
        img_pub.undeclare()
        mk_pub.undeclare()
    finally:
        for sub in subs:
            sub.undeclare()
        for s in (here, elsewhere, capture):
            s.close()
    assert got["here"]["images"] >= 20  # over loopback: marker-extract beside the capture
    assert got["elsewhere"]["images"] == 0  # never out through the interface
