"""The VMC output: one fused user drives an avatar over OSC (VSeeFace, EVMC4U, VMC4UE, VMC4B).

``--vmc`` turns it on (``--vmc-target HOST:PORT`` too; default 127.0.0.1:39539, the
Marionette's usual port). ``--vmc-user ID`` picks the user who drives the avatar. Without it
the avatar follows one person (:class:`Driver`): the lowest user id present when it needs a
driver, kept while that id is present; when it disappears, the user nearest to where it was
last (within :data:`SAME_PERSON_M`: the same person under a new id, as the fuser gives after
an occlusion) takes over, else again the lowest id present. A frame without a driver sends
only ``/VMC/Ext/OK`` 0 and ``/VMC/Ext/T``. The avatar stands on the floor: ``--vmc-floor-y M``
gives its height in the main sensor's frame (e.g. -0.8 for a sensor 0.8 m above it); without
it the floor is estimated from the driver's feet (:class:`FloorEstimate`). The
messages and bones are :mod:`fusionkit.export.vmc`'s and :mod:`fusionkit.export.humanoid`'s;
the datagrams are OSC bundles built with python-osc, at most ``--vmc-max-bytes`` (1472) each.

One bundle set per fused frame, at the fuser's rate; the conversion (about 1 to 10 ms by the
machine's load) runs in the output's own worker thread on the newest frame only (drop-old,
counted), and sending never blocks (:class:`~.outputs_udp.DatagramSender`).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from fusionkit.export.humanoid import humanoid_pose
from fusionkit.export.vmc import (
    DEFAULT_MAX_BYTES,
    VMC_PORT,
    encode_bundles,
    floor_sample,
    vmc_messages,
)
from fusionkit.mesh.messages import FusedFrameMsg, FusedUserMsg
from fusionkit.skeleton import JointType

from .output import SlotTask
from .outputs_udp import MAX_UDP_PAYLOAD, DatagramSender, parse_target

__all__ = [
    "DEFAULT_VMC_TARGET",
    "SAME_PERSON_M",
    "Driver",
    "FloorEstimate",
    "VmcOutput",
    "add_arguments",
    "check_options",
    "flags",
]

log = logging.getLogger(__name__)

DEFAULT_VMC_TARGET = f"127.0.0.1:{VMC_PORT}"
#: A new id this near (metres, SpineBase) to where the driver was last is the same person.
SAME_PERSON_M = 0.5
#: Frames of foot samples the floor estimate keeps (10 s at 30 Hz) and its percentile.
FLOOR_WINDOW = 300
FLOOR_PERCENTILE = 5.0
#: The smallest bundle size accepted: a bundle must hold the longest single message.
MIN_MAX_BYTES = 256


def check_options(
    target: str, user_id: int | None, max_bytes: int, floor_y: float | None = None
) -> tuple[str, int]:
    """The VMC output's options checked (ValueError naming the option); the parsed target."""
    parsed = parse_target(target, "vmc_target (--vmc-target)")
    if floor_y is not None and not (np.isfinite(floor_y) and abs(floor_y) <= 10.0):
        raise ValueError(f"vmc_floor_y (--vmc-floor-y): expected metres within +-10, got {floor_y}")
    if user_id is not None and user_id < 0:
        raise ValueError(f"vmc_user (--vmc-user): a user id is >= 0, got {user_id}")
    if not MIN_MAX_BYTES <= max_bytes <= MAX_UDP_PAYLOAD:
        raise ValueError(
            f"vmc_max_bytes (--vmc-max-bytes): expected {MIN_MAX_BYTES}..{MAX_UDP_PAYLOAD}, "
            f"got {max_bytes}"
        )
    return parsed


def add_arguments(group: argparse._ArgumentGroup) -> None:
    """The VMC output's flags (the exporter's ``add_arguments`` calls this)."""
    group.add_argument(
        "--vmc", action="store_const", const=True, help="send VMC (OSC) to drive an avatar"
    )
    group.add_argument(
        "--vmc-target",
        metavar="HOST:PORT",
        help=f"the VMC Marionette (implies --vmc; {DEFAULT_VMC_TARGET})",
    )
    group.add_argument(
        "--vmc-user",
        type=int,
        metavar="ID",
        help="the fused user who drives the avatar (the lowest id present)",
    )
    group.add_argument(
        "--vmc-floor-y",
        type=float,
        metavar="M",
        help="the floor's height in the main sensor's frame, e.g. -0.8 (estimated from the feet)",
    )
    group.add_argument(
        "--vmc-max-bytes",
        type=int,
        metavar="BYTES",
        help=f"each OSC bundle's size at most ({DEFAULT_MAX_BYTES})",
    )


def flags(args: argparse.Namespace) -> dict[str, Any]:
    """The VMC output's options given on the command line (None: not given)."""
    on = True if args.vmc or args.vmc_target is not None else None
    return {
        "vmc": on,
        "vmc_target": args.vmc_target,
        "vmc_user": args.vmc_user,
        "vmc_max_bytes": args.vmc_max_bytes,
        "vmc_floor_y": args.vmc_floor_y,
    }


def _root(user: FusedUserMsg) -> np.ndarray | None:
    """Where the user is: SpineBase, else the mean of the joints present (None: none)."""
    p = user.positions
    if np.isfinite(p[JointType.SpineBase]).all():
        return np.asarray(p[JointType.SpineBase])
    present = np.isfinite(p).all(axis=1)
    return p[present].mean(axis=0) if present.any() else None


class Driver:
    """Who drives the avatar, frame by frame (see the module doc).

    user_id: a fixed user (None: follow one person). ``current``: the driving id, ``last``:
    where the driver was last seen (metres, world frame).
    """

    def __init__(self, user_id: int | None = None):
        self.user_id = user_id
        self.current: int | None = user_id
        self.last: np.ndarray | None = None
        self.changes = 0

    def choose(self, frame: FusedFrameMsg) -> FusedUserMsg | None:
        """The driving user of ``frame`` (None: nobody drives it)."""
        by_id = {u.user_id: u for u in frame.users}
        if self.user_id is not None:
            return by_id.get(self.user_id)
        user = by_id.get(self.current) if self.current is not None else None
        if user is None and by_id:
            user = self._successor(frame) or by_id[min(by_id)]
            self.changes += self.current is not None
            self.current = user.user_id
        if user is not None:
            root = _root(user)
            self.last = root if root is not None else self.last
        return user

    def _successor(self, frame: FusedFrameMsg) -> FusedUserMsg | None:
        """The user nearest to where the driver was last, if within SAME_PERSON_M."""
        if self.last is None:
            return None
        best, best_d = None, SAME_PERSON_M
        for u in frame.users:
            root = _root(u)
            d = float(np.linalg.norm(root - self.last)) if root is not None else np.inf
            if d <= best_d:
                best, best_d = u, d
        return best


class FloorEstimate:
    """The floor's height (m, y of the world frame) under the avatar: ``fixed`` if given, else
    the FLOOR_PERCENTILE-th percentile of the last FLOOR_WINDOW frames' foot samples
    (:func:`~fusionkit.export.vmc.floor_sample`: a low percentile, so a jump does not lift the
    floor and a foot joint tracked too low now and then does not sink it); 0 before any."""

    def __init__(self, fixed: float | None = None, window: int = FLOOR_WINDOW):
        self.fixed = fixed
        self._samples: deque[float] = deque(maxlen=window)
        self.value = 0.0 if fixed is None else float(fixed)

    def update(self, positions: np.ndarray) -> float:
        """Add one skeleton's feet (25, 3); the estimate."""
        if self.fixed is None:
            sample = floor_sample(positions)
            if sample is not None:
                self._samples.append(sample)
                self.value = float(np.percentile(self._samples, FLOOR_PERCENTILE))
        return self.value


class VmcOutput(SlotTask):
    """The VMC output (``name`` "vmc").

    target: (host, port) of the Marionette. user_id: the driving user (None: the lowest id
    present). max_bytes: each bundle's size at most. floor_y: the floor's height in the world
    frame (None: estimated from the driver's feet).
    """

    name = "vmc"

    def __init__(
        self,
        target: tuple[str, int],
        user_id: int | None = None,
        max_bytes: int = DEFAULT_MAX_BYTES,
        floor_y: float | None = None,
    ):
        check_options(f"{target[0]}:{target[1]}", user_id, max_bytes, floor_y)
        self.user_id, self.max_bytes = user_id, max_bytes
        self.driver = Driver(user_id)  # these two: by the worker thread only
        self.floor = FloorEstimate(floor_y)
        self.sender = DatagramSender(*target, "--vmc-target")
        super().__init__()
        self._worker: ThreadPoolExecutor | None = None
        self._t0 = time.monotonic()
        self.frames_sent = self.bundles = self.frames_untracked = self.encode_errors = 0

    async def start(self) -> None:
        await self.sender.open()
        self._worker = ThreadPoolExecutor(1, thread_name_prefix="vmc")
        self._t0 = time.monotonic()
        self._task = asyncio.create_task(self._run(), name="vmc output")

    async def stop(self) -> None:
        await self._stop_task()
        if self._worker is not None:
            self._worker.shutdown(wait=True)
        self.sender.close()

    def stats(self) -> dict[str, int | float]:
        return {
            **self._slot_stats(),
            "frames_sent": self.frames_sent,
            "frames_untracked": self.frames_untracked,
            "driver_changes": self.driver.changes,
            "bundles": self.bundles,
            "encode_errors": self.encode_errors,
            "bytes_sent": self.sender.bytes,
            "send_dropped": self.sender.dropped,
            "send_errors": self.sender.send_errors,
        }

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            frame = await self._slot.get()
            try:
                tracked, bundles = await loop.run_in_executor(self._worker, self.encode, frame)
            except Exception:  # a frame never ends the output: counted and logged
                self.encode_errors += 1
                log.exception("vmc: frame %d could not be encoded", frame.seq)
                continue
            for b in bundles:
                self.sender.send(b)
            self.bundles += len(bundles)
            self.frames_sent += 1
            self.frames_untracked += not tracked

    def encode(self, frame: FusedFrameMsg) -> tuple[bool, list[bytes]]:
        """(whether the driving user was tracked, the frame's bundles). Thread-safe."""
        user = self.driver.choose(frame)
        pose = None if user is None else humanoid_pose(user.positions, user.errors_cm)
        floor = self.floor.value if user is None else self.floor.update(user.positions)
        messages = vmc_messages(pose, time.monotonic() - self._t0, floor)
        return pose is not None, encode_bundles(messages, self.max_bytes)
