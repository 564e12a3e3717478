"""``fusionkit sub | get | ps | model show|swap | registration show|reset|set|... | fuser
config``: look into a running mesh and steer it.

By default these join the mesh of ``fusionkit up`` on this machine (connect to
``tcp/127.0.0.1:7447``, multicast off); ``--connect``, ``--zenoh-config`` or the
``FUSIONKIT_*`` environment point them elsewhere.

``sub`` prints one JSON line per message, ``{"key": ..., "payload": ...}`` with the payload
decoded and validated (a malformed one is reported on stderr and skipped); ``get`` prints the
replies of a query the same way; ``ps`` lists the live services from their liveliness tokens.

``model show|swap`` (`fusionkit.cli_model`), ``registration ...``
(`fusionkit.cli_registration`: its rotation conventions are written there) and ``fuser config``
(`fusionkit.cli_fuser`) live in modules of their own, re-exported here; `fusionkit.cli_common`
holds what they share.
"""

from __future__ import annotations

import argparse
import asyncio
import sys

from fusionkit.cli_common import _line, _run, _settings, _write
from fusionkit.cli_fuser import add_fuser_commands, fuser_config_lines, parse_assignments
from fusionkit.cli_model import add_model_commands
from fusionkit.cli_registration import (
    _transform_from_args,  # noqa: F401 - the registration tests read it from here
    add_registration_commands,
    read_matrix_file,
    registration_table,  # noqa: F401 - public, importable from here as before
    rotation_from_ypr,
    ypr_from_rotation,
)
from fusionkit.cli_rigid import add_rigid_commands
from fusionkit.mesh.config import add_common_arguments

__all__ = [
    "add_fuser_commands",
    "add_mesh_commands",
    "add_registration_commands",
    "fuser_config_lines",
    "parse_assignments",
    "read_matrix_file",
    "rotation_from_ypr",
    "ypr_from_rotation",
]


async def _sub(args: argparse.Namespace) -> int:
    from fusionkit.mesh.bridge import AsyncSubscriber
    from fusionkit.mesh.session import close_session, open_session

    session = await open_session(_settings(args))
    n = 0
    try:
        sub = AsyncSubscriber(session, args.keyexpr, maxlen=4096)
        try:
            async with asyncio.timeout(args.timeout):
                async for r in sub:
                    line, err = _line(r.key, r.payload)
                    if line is None:
                        print(err, file=sys.stderr)
                        continue
                    _write(line)
                    n += 1
                    if args.count and n >= args.count:
                        break
        except TimeoutError:
            pass
        finally:
            if sub.dropped:
                print(f"fusionkit sub: {sub.dropped} messages dropped (too slow)", file=sys.stderr)
            sub.close()
    finally:
        await close_session(session)
    if args.count and not n:
        print(f"fusionkit sub: no message on {args.keyexpr} in {args.timeout:g} s", file=sys.stderr)
        return 1
    return 0


async def _get(args: argparse.Namespace) -> int:
    from fusionkit.mesh.bridge import aget
    from fusionkit.mesh.session import close_session, open_session, wait_for_peers

    session = await open_session(_settings(args))
    try:
        await wait_for_peers(session)
        replies = await aget(session, args.selector, timeout_s=args.timeout)
    finally:
        await close_session(session)
    ok = 0
    for r in replies:
        if not r.ok:
            print(f"{r.key or args.selector}: error reply: {r.error}", file=sys.stderr)
            continue
        line, err = _line(r.key, r.payload)
        if line is None:
            print(err, file=sys.stderr)
            continue
        _write(line)
        ok += 1
    if not replies:
        print(f"fusionkit get: no reply to {args.selector!r}", file=sys.stderr)
    return 0 if ok else 1


async def _ps(args: argparse.Namespace) -> int:
    from fusionkit.mesh.bridge import aget
    from fusionkit.mesh.keys import KeySpace, service_instance_of
    from fusionkit.mesh.liveliness import list_alive
    from fusionkit.mesh.messages import MessageError, ServiceStatsMsg
    from fusionkit.mesh.session import close_session, open_session, wait_for_peers

    settings = _settings(args)
    keys = KeySpace(settings.prefix)
    session = await open_session(settings)
    try:
        await wait_for_peers(session)
        alive = await list_alive(session, keys.alive(), timeout_s=args.timeout)
        stats: dict[tuple[str, str], ServiceStatsMsg] = {}
        for r in await aget(session, keys.stats(), timeout_s=args.timeout):
            if r.ok:
                try:
                    m = ServiceStatsMsg.decode(r.payload)
                except MessageError:
                    continue
                stats[(m.service, m.instance)] = m
    finally:
        await close_session(session)
    rows = [("SERVICE", "INSTANCE", "UPTIME", "IN", "OUT", "DROPPED", "BAD", "P99 MS")]
    for key in alive:
        service, instance = service_instance_of(key)
        seen = stats.get((service, instance))
        if seen is None:
            rows.append((service, instance, "?", "", "", "", "", ""))
            continue
        c = seen.counters
        p99 = seen.latency_ms.get("p99")
        rows.append(
            (
                service,
                instance,
                f"{seen.uptime_s:.0f}s",
                str(c.get("messages_in", 0)),
                str(c.get("messages_out", 0)),
                str(c.get("dropped", 0)),
                str(c.get("decode_errors", 0)),
                f"{p99:.2f}" if p99 is not None else "",
            )
        )
    if len(rows) == 1:
        print("no live services found (is `fusionkit up` running?)", file=sys.stderr)
        return 1
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    for row in rows:
        print("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip())
    return 0


def add_mesh_commands(sub: argparse._SubParsersAction) -> argparse._SubParsersAction:
    """Register ``sub``, ``get``, ``ps``, ``model``, ``fuser`` and ``registration`` on the
    ``fusionkit`` parser. Returns the ``registration`` sub-command set
    (`add_registration_commands`), so the caller can add more sub-commands to it
    (``registration eval``)."""
    p = sub.add_parser("sub", help="print the messages on a key expression as JSON lines")
    p.add_argument("keyexpr", help="e.g. 'fusionkit/sensors/*/bodies'")
    p.add_argument("--count", type=int, default=0, help="exit after N messages")
    p.add_argument("--timeout", type=float, default=None, help="exit after S seconds")
    add_common_arguments(p)
    p.set_defaults(func=_run(_sub))

    p = sub.add_parser("get", help="query a key expression and print the replies")
    p.add_argument("selector", help="e.g. 'fusionkit/sensors/*/info'")
    p.add_argument("--timeout", type=float, default=2.0, help="seconds to wait (2)")
    add_common_arguments(p)
    p.set_defaults(func=_run(_get))

    add_model_commands(sub)

    p = sub.add_parser("ps", help="list the live services of the mesh")
    p.add_argument("--timeout", type=float, default=1.0, help="seconds to wait (1)")
    add_common_arguments(p)
    p.set_defaults(func=_run(_ps))

    add_fuser_commands(sub)
    add_rigid_commands(sub)
    return add_registration_commands(sub)
