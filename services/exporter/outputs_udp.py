"""UDP JSON of the fused people to configured targets, in OpenPTrack v2's pose-track layout.

``--udp-target HOST:PORT`` (repeatable; none: the output is off) names where the datagrams go;
``--udp-mtu`` bounds each datagram's payload (1472), ``--udp-joints`` picks the joint names
(``opt``: OpenPTrack's 15, ``kinect``: the 25 Kinect ones). The layout, the axes and the
splitting are :mod:`fusionkit.export.udp_json`'s. Per fused frame with people: the pose-track
datagrams; every 0.25 s of mesh time (and on the first frame) OpenPTrack's heartbeat.

UDP never waits for a receiver: a datagram the kernel cannot take at once (the transport's
buffer above :data:`SEND_BUFFER_LIMIT`) is dropped and counted, so a slow network never holds
the exporter; only the newest fused frame is encoded (drop-old, counted). A target that
refuses (ICMP port unreachable: nobody listens yet) is counted in ``send_errors`` and kept.
:class:`DatagramSender` and :func:`parse_target` are shared with the VMC output.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
from collections.abc import Sequence
from typing import Any

from fusionkit.export.udp_json import (
    DEFAULT_MTU,
    HEARTBEAT_INTERVAL_S,
    JOINT_SETS,
    MIN_MTU,
    OPT_PORT,
    heartbeat_packet,
    pose_packets,
)
from fusionkit.mesh.messages import FusedFrameMsg

from .output import SlotTask

__all__ = [
    "MAX_UDP_PAYLOAD",
    "SEND_BUFFER_LIMIT",
    "DatagramSender",
    "UdpOutput",
    "add_arguments",
    "check_options",
    "flags",
    "parse_target",
]

log = logging.getLogger(__name__)

#: The largest UDP payload over IPv4.
MAX_UDP_PAYLOAD = 65507
#: Bytes the transport may hold for the kernel before further datagrams are dropped.
SEND_BUFFER_LIMIT = 256 * 1024


def parse_target(text: str, flag: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[v6]:PORT`` for IPv6) -> (host, port); ValueError naming the flag."""
    host, sep, port_text = str(text).strip().rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if not sep or not host or not port_text.isdigit():
        raise ValueError(f"{flag}: expected HOST:PORT, got {text!r}")
    port = int(port_text)
    if not 1 <= port <= 65535:
        raise ValueError(f"{flag}: the port must be 1..65535, got {text!r}")
    return host, port


def check_options(targets: Sequence[str], mtu: int, joint_set: str) -> list[tuple[str, int]]:
    """The UDP output's options checked (ValueError naming the option); the parsed targets."""
    parsed = [parse_target(t, "udp_targets (--udp-target)") for t in targets]
    if not MIN_MTU <= mtu <= MAX_UDP_PAYLOAD:
        raise ValueError(f"udp_mtu (--udp-mtu): expected {MIN_MTU}..{MAX_UDP_PAYLOAD}, got {mtu}")
    if joint_set not in JOINT_SETS:
        raise ValueError(
            f"udp_joints (--udp-joints): one of {sorted(JOINT_SETS)}, got {joint_set!r}"
        )
    return parsed


def add_arguments(group: argparse._ArgumentGroup) -> None:
    """The UDP output's flags (the exporter's ``add_arguments`` calls this)."""
    group.add_argument(
        "--udp-target",
        action="append",
        metavar="HOST:PORT",
        help="send OpenPTrack-style UDP JSON of the fused people here (repeatable; "
        f"OpenPTrack's port is {OPT_PORT})",
    )
    group.add_argument(
        "--udp-mtu",
        type=int,
        metavar="BYTES",
        help=f"UDP payload per datagram at most ({DEFAULT_MTU})",
    )
    group.add_argument(
        "--udp-joints",
        choices=sorted(JOINT_SETS),
        help="joint names: OpenPTrack's 15 (opt) or the Kinect's 25",
    )


def flags(args: argparse.Namespace) -> dict[str, Any]:
    """The UDP output's options given on the command line (None: not given)."""
    return {
        "udp_targets": tuple(args.udp_target) if args.udp_target else None,
        "udp_mtu": args.udp_mtu,
        "udp_joints": args.udp_joints,
    }


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, sender: DatagramSender):
        self.sender = sender

    def error_received(self, exc: Exception) -> None:
        self.sender.send_errors += 1


class DatagramSender:
    """One UDP target: a connected asyncio datagram endpoint that never blocks.

    Counters: sent, bytes, dropped (the transport's buffer was full or it was closed),
    send_errors (errors the kernel reported, e.g. port unreachable).
    """

    def __init__(self, host: str, port: int, flag: str):
        self.host, self.port, self.flag = host, port, flag
        self.sent = self.bytes = self.dropped = self.send_errors = 0
        self._transport: asyncio.DatagramTransport | None = None

    async def open(self) -> None:
        """Resolve and connect; an OSError names the target and the flag."""
        loop = asyncio.get_running_loop()
        try:
            self._transport, _ = await loop.create_datagram_endpoint(
                lambda: _Protocol(self), remote_addr=(self.host, self.port)
            )
        except OSError as exc:
            why = exc.strerror or str(exc)
            raise OSError(
                exc.errno, f"cannot send to {self.host}:{self.port} ({self.flag}): {why}"
            ) from None

    def send(self, datagram: bytes) -> bool:
        """Hand one datagram to the kernel; False (counted in dropped) when it cannot now."""
        t = self._transport
        if t is None or t.is_closing() or t.get_write_buffer_size() > SEND_BUFFER_LIMIT:
            self.dropped += 1
            return False
        t.sendto(datagram)
        self.sent += 1
        self.bytes += len(datagram)
        return True

    @property
    def is_open(self) -> bool:
        return self._transport is not None and not self._transport.is_closing()

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None


class UdpOutput(SlotTask):
    """The UDP JSON output (``name`` "udp"): every target gets the same datagrams.

    targets: (host, port) pairs. mtu: bytes of payload per datagram at most. joint_set: a
    name in :data:`fusionkit.export.udp_json.JOINT_SETS`.
    """

    name = "udp"

    def __init__(
        self,
        targets: Sequence[tuple[str, int]],
        mtu: int = DEFAULT_MTU,
        joint_set: str = "opt",
    ):
        if not targets:
            raise ValueError("udp_targets (--udp-target): at least one target")
        check_options([], mtu, joint_set)
        self.mtu, self.joint_set = mtu, joint_set
        self.senders = [DatagramSender(h, p, "--udp-target") for h, p in targets]
        super().__init__()
        self._first_seen: dict[int, int] = {}  # user id -> t_ns first sent (present ids only)
        self._max_id = -1
        self._last_heartbeat_ns: int | None = None
        self.frames_sent = self.packets = self.heartbeats = self.encode_errors = 0

    async def start(self) -> None:
        try:
            for s in self.senders:
                await s.open()
        except OSError:  # the targets opened so far are closed again
            for s in self.senders:
                s.close()
            raise
        self._task = asyncio.create_task(self._run(), name="udp output")

    async def stop(self) -> None:
        await self._stop_task()
        for s in self.senders:
            s.close()

    def stats(self) -> dict[str, int | float]:
        return {
            "targets": len(self.senders),
            **self._slot_stats(),
            "frames_sent": self.frames_sent,
            "packets": self.packets,
            "heartbeats": self.heartbeats,
            "encode_errors": self.encode_errors,
            "datagrams_sent": sum(s.sent for s in self.senders),
            "bytes_sent": sum(s.bytes for s in self.senders),
            "send_dropped": sum(s.dropped for s in self.senders),
            "send_errors": sum(s.send_errors for s in self.senders),
        }

    async def _run(self) -> None:
        while True:
            frame = await self._slot.get()
            try:
                datagrams = self.encode(frame)
            except Exception:  # a frame never ends the output: counted and logged
                self.encode_errors += 1
                log.exception("udp: frame %d could not be encoded", frame.seq)
                continue
            for d in datagrams:
                for s in self.senders:
                    s.send(d)
            self.frames_sent += 1

    def encode(self, frame: FusedFrameMsg) -> list[bytes]:
        """The datagrams of one frame: its pose tracks, then the heartbeat when one is due."""
        present = {u.user_id for u in frame.users}
        for uid in list(self._first_seen):
            if uid not in present:
                del self._first_seen[uid]
        for uid in present:
            self._first_seen.setdefault(uid, frame.t_ns)
            self._max_id = max(self._max_id, uid)
        ages = {uid: (frame.t_ns - t0) / 1e9 for uid, t0 in self._first_seen.items()}
        out = pose_packets(frame, ages, self.mtu, self.joint_set)
        self.packets += len(out)
        due = self._last_heartbeat_ns is None or (
            frame.t_ns - self._last_heartbeat_ns >= HEARTBEAT_INTERVAL_S * 1e9
        )
        if due:
            out.append(heartbeat_packet(frame, self._max_id))
            self._last_heartbeat_ns = frame.t_ns
            self.heartbeats += 1
        return out
