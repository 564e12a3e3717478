#!/usr/bin/env python3
"""A client of the FusionKit mesh that needs nothing but the ``zenoh`` package.

No ``fusionkit`` import: this is what a program in a notebook, a lab script or another
project writes to use the fused skeletons (docs/clients.md explains every step). It joins the
mesh as a Zenoh peer, watches which services are alive, asks error-predict which error model
it serves, asks the registrar for every sensor's registration and the fuser for its last fused
frame, and then prints the fused users as they arrive (30 a second per user).

    pip install eclipse-zenoh          # 1.x; the mesh is built and tested with 1.10
    python examples/raw_client.py --connect tcp/127.0.0.1:7447        # the mesh of `fusionkit up`
    python examples/raw_client.py --connect tcp/192.168.1.10:7447 --listen tcp/192.168.1.50:0

Every line printed starts with what it is about: ``alive`` / ``left`` (a service instance),
``model``, ``registration`` (one per sensor), ``frame`` (a fused frame: queried once, then
every ``--frame-every``-th received), ``user`` (one fused user), ``error`` (an error reply,
e.g. ``busy: query queue full``), ``note``. Exit code 0 when ``--users`` users were printed (or
``--timeout`` passed without a ``--users`` count, or on Ctrl-C), 1 when ``--timeout`` passed
before ``--users`` users, 2 for bad arguments or a config Zenoh refuses.
"""

from __future__ import annotations

import argparse
import json
import queue
import re
import signal
import sys
import time
from typing import Any

import zenoh
import zenoh.ext

#: The schema version this client reads; a newer message is refused, not misread.
SCHEMA_VERSION = 1
#: Index of the head in the 25 joints (Kinect SDK 2.0 JointType order: SpineBase, SpineMid,
#: Neck, Head, ...; docs/conventions.md).
HEAD = 3
#: Events waiting to be printed; a callback never blocks Zenoh's thread: beyond this it drops.
EVENT_QUEUE = 256


def mesh_config(connect: list[str], listen: list[str], mode: str) -> zenoh.Config:
    """The Zenoh settings FusionKit's own sessions use (fusionkit.mesh.session.zenoh_config):
    a peer that reaches the mesh through its seed and learns the other peers by gossip.

    connect: the seed, e.g. ``tcp/127.0.0.1:7447`` (mesh-clock listens there). listen: where the
    other peers may reach this one (``[]``: nowhere; this peer then opens every link itself).
    """
    config = zenoh.Config()
    # Every value is JSON5 text: json.dumps turns a Python value into it.
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("connect/endpoints", json.dumps(connect))
    config.insert_json5("listen/endpoints", json.dumps(listen))
    # The mesh finds its members through the seed, never by multicast (docs/deployment.md).
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "true")
    # Multi-hop: links a network partition broke are made again when it heals (docs/clients.md).
    config.insert_json5("scouting/gossip/multihop", "true")
    return config


def wait_for_peers(session: zenoh.Session, quiet_s: float = 0.3, timeout_s: float = 3.0) -> int:
    """Wait until the set of connected peers (and routers) stops growing; returns its size.

    Gossip introduces the other peers a few hundred ms after the seed: a query sent before that
    reaches only the seed (which answers none of the keys below).
    """
    deadline = time.monotonic() + timeout_s
    last: set[str] = set()
    changed = time.monotonic()
    while time.monotonic() < deadline:
        info = session.info
        peers = {str(z) for z in [*info.peers_zid(), *info.routers_zid()]}
        if peers != last:
            last, changed = peers, time.monotonic()
        elif peers and time.monotonic() - changed >= quiet_s:
            break
        time.sleep(0.02)
    return len(last)


class BadMessage(ValueError):
    """A payload that is not the FusionKit message expected here."""


def decode(payload: bytes, expected: str) -> dict[str, Any]:
    """The JSON object of a FusionKit message of type ``expected`` (docs/mesh.md, "Messages").

    Every message carries ``"type"`` and the schema version ``"v"``; unknown extra members are
    ignored, a newer version is refused (its meaning may have changed).
    """
    try:
        msg = json.loads(payload)
    except ValueError as exc:
        raise BadMessage(f"not JSON: {exc}") from None
    if not isinstance(msg, dict) or msg.get("type") != expected:
        kind = msg.get("type") if isinstance(msg, dict) else type(msg).__name__
        raise BadMessage(f"expected a {expected!r} message, got {kind!r}")
    if not isinstance(msg.get("v"), int) or msg["v"] > SCHEMA_VERSION:
        raise BadMessage(f"schema version {msg.get('v')!r}; this client reads {SCHEMA_VERSION}")
    return msg


def query(session: zenoh.Session, selector: str, timeout_s: float) -> list[tuple[str, Any]]:
    """Every reply to ``selector``: ``(key, payload bytes)`` or ``("error", text)``.

    Ask every queryable (ALL) and keep every reply (no consolidation), as ``fusionkit get``
    does. A busy service answers ``error: busy: query queue full ...`` instead of nothing.
    """
    replies = session.get(
        selector,
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=timeout_s,
    )
    out: list[tuple[str, Any]] = []
    for reply in replies:  # ends when every queryable is done, or at the timeout
        if reply.ok is not None:
            out.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
        else:
            out.append(("error", reply.err.payload.to_string()))
    return out


def fmt_xyz(p: list[float] | None) -> str:
    """A position in metres (None: no sensor gave this joint)."""
    return "none" if p is None else "[" + ", ".join(f"{c:.3f}" for c in p) + "] m"


def mean_error_cm(user: dict[str, Any]) -> str:
    errors = [e for e in user["errors_cm"] if e is not None]
    return f"{sum(errors) / len(errors):.2f} cm" if errors else "none"


def describe_user(user: dict[str, Any], seq: int, t_ns: int) -> str:
    """One fused user (a ``fused_user`` message, or a user of a ``fused_frame``)."""
    return (
        f"user {user['user_id']} seq {seq} t_ns {t_ns} head {fmt_xyz(user['positions'][HEAD])} "
        f"mean_error {mean_error_cm(user)} sensors {','.join(user['sensors']) or '-'}"
    )


def describe_frame(frame: dict[str, Any], how: str) -> str:
    """A ``fused_frame``: its time, settings and users."""
    out_ms = (frame["t_published_ns"] - frame["t_ns"]) / 1e6
    return (
        f"frame {how} seq {frame['seq']} t_ns {frame['t_ns']} users {len(frame['users'])} "
        f"ids {','.join(str(u['user_id']) for u in frame['users']) or '-'} "
        f"rate_hz {frame['rate_hz']:g} approach {frame['approach']} "
        f"registered {str(frame['registered']).lower()} out_after {out_ms:.1f} ms"
    )


def describe_registration(reg: dict[str, Any]) -> str:
    """One sensor's entry of the ``registration_state`` (sensor2main: p_main = R p + t)."""
    t = reg["transform"]
    where = "none" if t is None else f"t {fmt_xyz(t['translation'])} q_wxyz {t['rotation']}"
    rms = "none" if reg["rms_cm"] is None else f"{reg['rms_cm']:.2f} cm"
    return (
        f"registration {reg['sensor_id']} {reg['status']} main {reg['main_sensor']} "
        f"source {reg['source']} rms {rms} path {'>'.join(reg['path']) or '-'} {where}"
    )


def render(expected: str, msg: dict[str, Any], how: str = "received") -> list[str]:
    """The lines printed for one message of type ``expected``."""
    if expected == "model_info":
        by = f"{msg['service']}/{msg['instance']}"
        return [
            f"model active {msg['name']} {msg['version']} ({msg['kind']}) "
            f"sha256 {msg['sha256'][:12]} by {by}"
        ]
    if expected == "model_status":
        return [f"model status accepted {str(msg['accepted']).lower()}: {msg['message']}"]
    if expected == "registration_state":
        return [describe_registration(reg) for reg in msg["sensors"]]
    if expected == "fused_frame":
        return [describe_frame(msg, how)]
    return [describe_user(msg, msg["seq"], msg["t_ns"])]


def show(key: str, payload: bytes, expected: str, how: str = "received") -> bool:
    """Print one message; a malformed one is named and skipped (True: it was printed)."""
    try:
        lines = render(expected, decode(payload, expected), how)
    except BadMessage as exc:
        print(f"error {key}: {exc}")
        return False
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
        print(f"error {key}: malformed {expected}: {type(exc).__name__} {exc}")
        return False
    for line in lines:
        print(line)
    return True


def ask_once(session: zenoh.Session, p: str, timeout_s: float) -> None:
    """The one-shot queries: the error model, the registrations, the last fused frame."""
    asked = (
        (f"{p}/models/error/active", "model_info"),
        (f"{p}/models/error/status", "model_status"),
        (f"{p}/registrar/state", "registration_state"),
        (f"{p}/fused/frame", "fused_frame"),
    )
    for selector, expected in asked:
        replies = query(session, selector, timeout_s)
        if not replies:
            print(f"note no answer on {selector} (is that service running?)")
        for key, body in replies:
            if key == "error":
                print(f"error {selector}: {body}")
            else:
                show(key, body, expected, "queried")


def run(args: argparse.Namespace) -> int:
    p = args.prefix
    events: queue.Queue[tuple[str, Any]] = queue.Queue(EVENT_QUEUE)
    dropped = 0

    def hand_over(kind: str):
        """A Zenoh callback (on a Zenoh thread) that only queues the sample, never blocks."""

        def callback(sample: zenoh.Sample) -> None:
            nonlocal dropped
            try:
                events.put_nowait((kind, sample))
            except queue.Full:
                dropped += 1  # this reader is too slow: lose samples rather than stall Zenoh

        return callback

    session = zenoh.open(mesh_config(args.connect, args.listen, args.mode))
    entities: list[Any] = []
    try:
        print(f"note joined as {session.zid()} with {wait_for_peers(session)} peers")
        # Liveliness: history=True delivers the tokens already there, then joins and leaves.
        entities.append(
            session.liveliness().declare_subscriber(
                f"{p}/alive/**", hand_over("alive"), history=True
            )
        )
        ask_once(session, p, args.query_timeout)
        entities.append(session.declare_subscriber(f"{p}/fused/frame", hand_over("frame")))
        # The fused users are latched: an AdvancedSubscriber with history gets each user's last
        # value at once (a plain declare_subscriber would get them from the next tick on).
        entities.append(
            zenoh.ext.declare_advanced_subscriber(
                session,
                f"{p}/fused/users/*",
                hand_over("user"),
                history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=1),
            )
        )
        return consume(events, args, lambda: dropped)
    except KeyboardInterrupt:
        return 0
    finally:
        for entity in entities:
            entity.undeclare()
        session.close()  # always: an open session can hang the interpreter's exit


def consume(events: queue.Queue, args: argparse.Namespace, dropped) -> int:
    """Print events until ``--users`` users were printed (0), or until ``--timeout`` passed:
    1 if that was before ``--users`` users, 0 if no count was asked for."""
    deadline = None if args.timeout is None else time.monotonic() + args.timeout
    users = frames = 0
    while args.users == 0 or users < args.users:
        left = None if deadline is None else deadline - time.monotonic()
        if left is not None and left <= 0:
            if args.users == 0:
                print(f"note ran for {args.timeout:g} s, {users} users printed")
                break
            print(f"note timed out after {args.timeout:g} s with {users} users printed")
            return 1
        try:
            kind, sample = events.get(timeout=left)
        except queue.Empty:
            continue
        key = str(sample.key_expr)
        if kind == "alive":
            alive = sample.kind == zenoh.SampleKind.PUT  # pyo3 enums: compare, no .name
            service_instance = "/".join(key.split("/")[-2:])
            print(f"{'alive' if alive else 'left'} {service_instance}")
            continue
        payload = sample.payload.to_bytes()
        if kind == "frame":
            frames += 1
            if args.frame_every and frames % args.frame_every == 0:
                show(key, payload, "fused_frame")
        elif show(key, payload, "fused_user"):
            users += 1
    if dropped():
        print(f"note {dropped()} samples dropped (this client printed too slowly)")
    return 0


def endpoint(text: str) -> str:
    """An argparse type: ``<protocol>/<address>``, e.g. ``tcp/127.0.0.1:7447``.

    Zenoh checks the rest; note that a peer never fails on an endpoint it cannot reach, it
    keeps retrying in the background (the client then reports 0 peers).
    """
    if re.fullmatch(r"[a-z][a-z0-9-]*/\S+", text) is None:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a Zenoh endpoint <protocol>/<address> (e.g. tcp/127.0.0.1:7447)"
        )
    return text


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--connect",
        action="append",
        required=True,
        type=endpoint,
        metavar="EP",
        help="the mesh's seed, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    ap.add_argument(
        "--listen",
        action="append",
        default=[],
        type=endpoint,
        metavar="EP",
        help="where other peers may reach this one, e.g. tcp/192.168.1.50:0",
    )
    ap.add_argument(
        "--mode",
        choices=("peer", "client"),
        default="peer",
        help="client: through a zenohd router (deploy/zenoh/router.json5)",
    )
    ap.add_argument("--prefix", default="fusionkit", help="the mesh's key prefix")
    ap.add_argument(
        "--users",
        type=int,
        default=0,
        metavar="N",
        help="stop after N fused users (0: run until Ctrl-C)",
    )
    ap.add_argument("--timeout", type=float, metavar="S", help="give up after S seconds")
    ap.add_argument(
        "--frame-every",
        type=int,
        default=30,
        metavar="N",
        help="print every N-th fused frame (0: none; 30 = one a second)",
    )
    ap.add_argument(
        "--query-timeout",
        type=float,
        default=5.0,
        metavar="S",
        help="how long a query may wait for its answers (it returns as soon as every "
        "queryable is done; a loaded registrar took 5 s here)",
    )
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    # Ctrl-C ends the client even when it was started with SIGINT ignored (a background job
    # of a non-interactive shell inherits that, and Python then installs no KeyboardInterrupt)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    sys.stdout.reconfigure(line_buffering=True)  # one line per event, also into a pipe
    try:
        return run(args)
    except zenoh.ZError as exc:  # a listen port taken, a malformed address, ...
        # Zenoh's text ends its sentences with the Rust source location: noise for a user.
        text = re.sub(r" at \S+\.rs:\d+", "", str(exc))
        print(f"raw_client: zenoh: {text}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
