"""The VMC output: one fused user drives an avatar over OSC (VSeeFace, EVMC4U, VMC4UE, VMC4B).

``--vmc`` turns it on (``--vmc-target HOST:PORT`` too; default 127.0.0.1:39539, the
Marionette's usual port). ``--vmc-user ID`` picks the user who drives the avatar; without it,
the lowest user id present in each frame does (so the avatar follows whoever remains when
that person leaves). A frame without that user sends only ``/VMC/Ext/OK`` with tracking status
0 and ``/VMC/Ext/T``. The messages and bones are :mod:`fusionkit.export.vmc`'s and
:mod:`fusionkit.export.humanoid`'s; the datagrams are OSC bundles built with python-osc, at
most ``--vmc-max-bytes`` (1472) each.

One bundle set per fused frame, at the fuser's rate; the conversion (about 1 to 10 ms by the
machine's load) runs in the output's own worker thread on the newest frame only (drop-old,
counted), and sending never blocks (:class:`~.outputs_udp.DatagramSender`).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from fusionkit.export.humanoid import humanoid_pose
from fusionkit.export.vmc import DEFAULT_MAX_BYTES, VMC_PORT, encode_bundles, vmc_messages
from fusionkit.mesh.messages import FusedFrameMsg, FusedUserMsg

from .output import LatestSlot
from .outputs_udp import MAX_UDP_PAYLOAD, DatagramSender, parse_target

__all__ = [
    "DEFAULT_VMC_TARGET",
    "VmcOutput",
    "add_arguments",
    "check_options",
    "driving_user",
    "flags",
]

log = logging.getLogger(__name__)

DEFAULT_VMC_TARGET = f"127.0.0.1:{VMC_PORT}"
#: The smallest bundle size accepted: a bundle must hold the longest single message.
MIN_MAX_BYTES = 256


def check_options(target: str, user_id: int | None, max_bytes: int) -> tuple[str, int]:
    """The VMC output's options checked (ValueError naming the option); the parsed target."""
    parsed = parse_target(target, "vmc_target (--vmc-target)")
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
    }


def driving_user(frame: FusedFrameMsg, user_id: int | None) -> FusedUserMsg | None:
    """The user who drives the avatar: ``user_id`` if present, else None; without an id the
    lowest id present (None for a frame without users)."""
    if user_id is not None:
        return next((u for u in frame.users if u.user_id == user_id), None)
    return min(frame.users, key=lambda u: u.user_id, default=None)


class VmcOutput:
    """The VMC output (``name`` "vmc").

    target: (host, port) of the Marionette. user_id: the driving user (None: the lowest id
    present). max_bytes: each bundle's size at most.
    """

    name = "vmc"

    def __init__(
        self,
        target: tuple[str, int],
        user_id: int | None = None,
        max_bytes: int = DEFAULT_MAX_BYTES,
    ):
        check_options(f"{target[0]}:{target[1]}", user_id, max_bytes)
        self.user_id, self.max_bytes = user_id, max_bytes
        self.sender = DatagramSender(*target, "--vmc-target")
        self._slot: LatestSlot[FusedFrameMsg] = LatestSlot()
        self._task: asyncio.Task | None = None
        self._worker: ThreadPoolExecutor | None = None
        self._t0 = time.monotonic()
        self.frames_sent = self.bundles = self.frames_untracked = self.encode_errors = 0

    async def start(self) -> None:
        await self.sender.open()
        self._worker = ThreadPoolExecutor(1, thread_name_prefix="vmc")
        self._t0 = time.monotonic()
        self._task = asyncio.create_task(self._run(), name="vmc output")

    def offer(self, frame: FusedFrameMsg) -> None:
        self._slot.put(frame)

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        if self._worker is not None:
            self._worker.shutdown(wait=True)
        self.sender.close()

    def stats(self) -> dict[str, int | float]:
        return {
            "frames_offered": self._slot.put_count,
            "frames_dropped": self._slot.dropped,
            "frames_sent": self.frames_sent,
            "frames_untracked": self.frames_untracked,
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
        user = driving_user(frame, self.user_id)
        pose = None if user is None else humanoid_pose(user.positions)
        messages = vmc_messages(pose, time.monotonic() - self._t0)
        return pose is not None, encode_bundles(messages, self.max_bytes)
