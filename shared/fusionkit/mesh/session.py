"""Mesh session settings, their translation to a Zenoh config, and session open/close.

`MeshSettings` is what every service's flags/env/file resolve to; `zenoh_config` turns it into
a `zenoh.Config` (validating every field first so a typo names itself instead of surfacing as a
Rust error), and `open_session`/`close_session` run Zenoh's blocking open/close in a worker
thread so the asyncio event loop never stalls on them.
"""

from __future__ import annotations

import asyncio
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

__all__ = [
    "LOOPBACK_SEED",
    "MODES",
    "PROTOCOLS",
    "MeshConfigError",
    "MeshSettings",
    "close_session",
    "open_session",
    "validate_endpoint",
    "zenoh_config",
]

#: The endpoint the seed of a single-host mesh listens on (`fusionkit up`).
LOOPBACK_SEED = "tcp/127.0.0.1:7447"

#: Zenoh session modes.
MODES = ("peer", "client", "router")

#: Link protocols accepted in endpoints (those built into the eclipse-zenoh wheel we use).
PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream")

# Protocols whose address must be host:port.
_HOST_PORT_PROTOCOLS = frozenset({"tcp", "udp", "tls", "quic"})

_ENDPOINT_EXAMPLE = "tcp/192.168.1.10:7447"
_PREFIX_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*(/[A-Za-z0-9][A-Za-z0-9_.-]*)*$")
# host is a name/IPv4 (no ':') or a bracketed IPv6 literal; port is decimal.
_HOST_PORT_RE = re.compile(r"^(?P<host>\[[0-9A-Fa-f:.%\w]+\]|[^:\[\]/\s]+):(?P<port>\d+)$")
# zenoh appends " at /root/.cargo/.../file.rs:123." to its messages: noise for our users.
_RUST_LOCATION_RE = re.compile(r"\s+at \S+\.rs:\d+\.?")


class MeshConfigError(ValueError):
    """A mesh setting (mode, endpoint, prefix, Zenoh config file) is invalid.

    The message names the offending field and value, and says what a valid one looks like.
    """


def _zenoh_message(exc: BaseException) -> str:
    """Zenoh's error text without the Rust source locations it carries."""
    return _RUST_LOCATION_RE.sub("", str(exc)).strip()


def validate_endpoint(endpoint: str, *, field: str = "endpoint") -> str:
    """Check that `endpoint` looks like a Zenoh endpoint `<proto>/<address>[?meta][#config]`.

    `field` names the setting in the error (e.g. ``"listen[1]"``). Returns the endpoint.
    Raises MeshConfigError naming the endpoint and showing an example of a valid one.
    """
    if not isinstance(endpoint, str):
        raise MeshConfigError(
            f"{field}: endpoint must be a string like {_ENDPOINT_EXAMPLE!r}, got {endpoint!r}"
        )
    proto, sep, rest = endpoint.partition("/")
    if not sep or not proto:
        raise MeshConfigError(
            f"{field}: endpoint {endpoint!r} is not of the form <protocol>/<address> "
            f"(e.g. {_ENDPOINT_EXAMPLE!r})"
        )
    if proto not in PROTOCOLS:
        raise MeshConfigError(
            f"{field}: endpoint {endpoint!r} has unknown protocol {proto!r}; expected one of "
            f"{', '.join(PROTOCOLS)} (e.g. {_ENDPOINT_EXAMPLE!r})"
        )
    # Strip the optional "?metadata" and "#config" suffixes before checking the address.
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    if not address:
        raise MeshConfigError(
            f"{field}: endpoint {endpoint!r} has no address after {proto + '/'!r} "
            f"(e.g. {_ENDPOINT_EXAMPLE!r})"
        )
    if proto in _HOST_PORT_PROTOCOLS:
        match = _HOST_PORT_RE.match(address)
        if match is None:
            raise MeshConfigError(
                f"{field}: endpoint {endpoint!r} needs host:port after {proto + '/'!r} "
                f"(e.g. {_ENDPOINT_EXAMPLE!r}, or tcp/[::1]:7447 for IPv6)"
            )
        port = int(match.group("port"))
        if not 0 <= port <= 65535:
            raise MeshConfigError(
                f"{field}: endpoint {endpoint!r} has port {port} outside 0..65535 "
                f"(e.g. {_ENDPOINT_EXAMPLE!r}; port 0 = any free port)"
            )
    return endpoint


def _endpoints(value: Any, field: str) -> tuple[str, ...]:
    """Normalise a listen/connect value to a tuple of validated endpoints."""
    if isinstance(value, str):
        # A bare string would otherwise be iterated character by character.
        raise MeshConfigError(
            f"{field}: expected a sequence of endpoints, got the string {value!r} "
            f"(write ({value!r},))"
        )
    try:
        items = tuple(value)
    except TypeError:
        raise MeshConfigError(
            f"{field}: expected a sequence of endpoints, got {type(value).__name__}"
        ) from None
    return tuple(validate_endpoint(ep, field=f"{field}[{i}]") for i, ep in enumerate(items))


@dataclass(frozen=True)
class MeshSettings:
    """How a service joins the mesh.

    mode: ``peer`` | ``client`` | ``router``.
    listen / connect: Zenoh endpoints such as ``tcp/0.0.0.0:7447``; ``()`` = keep the Zenoh
        default (or the config file's value).
    multicast: multicast scouting (LAN discovery); off in tests and across hosts.
    gossip: gossip scouting (peers learn each other from a seed), multi-hop: a peer passes on
        what it hears of peers beyond its neighbours, so a link lost in a partition is
        re-made when the partition heals (single-hop gossip left 6 of 8 partitioned meshes
        with a pair of peers that never linked again; docs/reliability.md).
    config_file: a Zenoh JSON5/JSON/YAML config; the fields above that are set (not None,
        not empty) are applied on top of it. Without a file, unset fields take the defaults:
        peer mode, multicast on, gossip on.
    prefix: the key-space prefix, one or more key chunks without wildcards.

    Validated on construction (MeshConfigError naming the field); lists are accepted for
    listen/connect and stored as tuples. The config file is only read by `zenoh_config`.
    """

    mode: str | None = None
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast: bool | None = None
    gossip: bool | None = None
    config_file: str | None = None
    prefix: str = "fusionkit"

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in MODES:
            raise MeshConfigError(f"mode: {self.mode!r} is not one of {', '.join(MODES)}")
        # frozen: normalise via object.__setattr__ (lists -> tuples).
        object.__setattr__(self, "listen", _endpoints(self.listen, "listen"))
        object.__setattr__(self, "connect", _endpoints(self.connect, "connect"))
        for name in ("multicast", "gossip"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, bool):
                raise MeshConfigError(f"{name}: expected true/false, got {value!r}")
        if self.config_file is not None and (
            not isinstance(self.config_file, str) or not self.config_file
        ):
            raise MeshConfigError(
                f"config_file: expected a path to a Zenoh JSON5 file, got {self.config_file!r}"
            )
        if not isinstance(self.prefix, str) or not _PREFIX_RE.match(self.prefix):
            raise MeshConfigError(
                f"prefix: {self.prefix!r} is not a key prefix; use chunks of letters, digits, "
                "'_', '.', '-' separated by '/', no wildcards (e.g. 'fusionkit' or 'site-a/fk')"
            )


def _load_config_file(path_text: str) -> zenoh.Config:
    path = Path(path_text)
    if not path.is_file():
        raise MeshConfigError(
            f"config_file: Zenoh config file {path_text!r} does not exist or is not a file"
        )
    try:
        return zenoh.Config.from_file(str(path))
    except zenoh.ZError as exc:
        raise MeshConfigError(
            f"config_file: Zenoh could not load {path_text!r}: {_zenoh_message(exc)}"
        ) from None


def _insert(cfg: zenoh.Config, key: str, value: Any, field: str) -> None:
    try:
        cfg.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise MeshConfigError(
            f"{field}: Zenoh rejected {key} = {value!r}: {_zenoh_message(exc)}"
        ) from None


def zenoh_config(settings: MeshSettings) -> zenoh.Config:
    """Build the Zenoh config for `settings` (file first, explicit fields on top).

    Pure (no network); safe on any thread. Raises MeshConfigError naming the bad field, or the
    config file and what Zenoh said about it.
    """
    cfg = (
        _load_config_file(settings.config_file)
        if settings.config_file is not None
        else zenoh.Config()
    )
    defaults = {"mode": "peer", "multicast": True, "gossip": True}
    if settings.config_file is not None:
        defaults = {}  # what the file says stands unless a field is set
    mode = settings.mode if settings.mode is not None else defaults.get("mode")
    multicast = settings.multicast if settings.multicast is not None else defaults.get("multicast")
    gossip = settings.gossip if settings.gossip is not None else defaults.get("gossip")
    if mode is not None:
        _insert(cfg, "mode", mode, "mode")
    if settings.listen:
        _insert(cfg, "listen/endpoints", list(settings.listen), "listen")
    if settings.connect:
        _insert(cfg, "connect/endpoints", list(settings.connect), "connect")
    if multicast is not None:
        _insert(cfg, "scouting/multicast/enabled", multicast, "multicast")
    if gossip is not None:
        _insert(cfg, "scouting/gossip/enabled", gossip, "gossip")
    if gossip:
        _insert(cfg, "scouting/gossip/multihop", True, "gossip")
    return cfg


async def open_session(settings: MeshSettings) -> zenoh.Session:
    """Open a Zenoh session for `settings` without blocking the event loop.

    Call from the event loop; `zenoh.open` (which may wait up to the scouting delay, ~0.5 s,
    and for the initial connects) runs in a worker thread. Raises MeshConfigError for bad
    settings and zenoh.ZError when Zenoh cannot open (e.g. the listen port is taken).
    Close the session with `close_session` — a session left open can hang interpreter exit.
    """
    cfg = zenoh_config(settings)
    return await asyncio.to_thread(zenoh.open, cfg)


async def close_session(session: zenoh.Session) -> None:
    """Close `session` in a worker thread (undeclares everything on it); safe to call twice.

    Call from the event loop. Closing an already-closed session is a no-op.
    """
    if session.is_closed():
        return
    await asyncio.to_thread(session.close)


async def wait_for_peers(
    session: zenoh.Session, *, quiet_s: float = 0.3, timeout_s: float = 3.0
) -> int:
    """Wait until the session's set of peers stops growing; returns how many it has.

    A session that joined through a seed learns the other peers by gossip a few hundred ms
    later; a one-shot query sent before that reaches only the seed. Tools that query once
    (``fusionkit get``, ``ps``) wait here first: until at least one peer is connected and the
    set has not changed for ``quiet_s``, or ``timeout_s`` at most.
    """
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    last: set = set()
    t_change = loop.time()
    while loop.time() < deadline:
        peers = {str(z) for z in session.info.peers_zid()}
        if peers != last:
            last, t_change = peers, loop.time()
        elif peers and loop.time() - t_change >= quiet_s:
            break
        await asyncio.sleep(0.02)
    return len(last)
