"""``fusionkit sub | get | ps | model show | model swap``: look into a running mesh.

By default these join the mesh of ``fusionkit up`` on this machine (connect to
``tcp/127.0.0.1:7447``, multicast off); ``--connect``, ``--zenoh-config`` or the
``FUSIONKIT_*`` environment point them elsewhere.

``sub`` prints one JSON line per message, ``{"key": ..., "payload": ...}`` with the payload
decoded and validated (a malformed one is reported on stderr and skipped); ``get`` prints the
replies of a query the same way; ``ps`` lists the live services from their liveliness tokens.
"""

from __future__ import annotations

import argparse
import asyncio
import sys

import orjson

from fusionkit.mesh.config import add_common_arguments, common_options, mesh_settings
from fusionkit.mesh.session import LOOPBACK_SEED

__all__ = ["add_mesh_commands"]


def _settings(args: argparse.Namespace):
    opts = common_options(args)
    if opts.zenoh_config:  # the file says how to join; only explicit flags/env go on top
        return mesh_settings(opts)
    return mesh_settings(
        opts,
        listen=("tcp/127.0.0.1:0",),
        connect=(LOOPBACK_SEED,),
        multicast=False,
    )


def _line(key: str, payload: bytes) -> tuple[bytes | None, str | None]:
    """(JSON line, None) or (None, error text) for one received payload."""
    from fusionkit.mesh.messages import MessageError, message_to_jsonable

    try:
        obj = message_to_jsonable(payload)
    except MessageError as exc:
        return None, f"{key}: malformed message: {exc}"
    return orjson.dumps({"key": key, "payload": obj}), None


def _write(line: bytes) -> None:
    sys.stdout.buffer.write(line + b"\n")
    sys.stdout.buffer.flush()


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
                    if err:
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
    return 0 if n or not args.count else 1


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
        if err:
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
        m = stats.get((service, instance))
        if m is None:
            rows.append((service, instance, "?", "", "", "", "", ""))
            continue
        c = m.counters
        p99 = m.latency_ms.get("p99")
        rows.append(
            (
                service,
                instance,
                f"{m.uptime_s:.0f}s",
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
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip())
    return 0


async def _model_show(args: argparse.Namespace) -> int:
    from fusionkit.mesh.bridge import aget
    from fusionkit.mesh.keys import KeySpace
    from fusionkit.mesh.messages import MessageError, ModelInfoMsg
    from fusionkit.mesh.session import close_session, open_session, wait_for_peers

    settings = _settings(args)
    session = await open_session(settings)
    try:
        await wait_for_peers(session)
        replies = await aget(session, KeySpace(settings.prefix).model_active(), timeout_s=2.0)
    finally:
        await close_session(session)
    shown = 0
    for r in replies:
        try:
            m = ModelInfoMsg.decode(r.payload) if r.ok else None
        except MessageError as exc:
            print(f"{r.key}: malformed model info: {exc}", file=sys.stderr)
            continue
        if m is None:
            print(f"{r.key}: error reply: {r.error}", file=sys.stderr)
            continue
        if args.json:
            _write(orjson.dumps({"key": r.key, "payload": orjson.loads(r.payload)}))
        else:
            offset = m.metrics.get("offset_cm")
            print(
                f"{m.service}/{m.instance}: {m.name} {m.version} ({m.kind}) "
                f"sha256 {m.sha256[:12]} from {m.source}"
                + (f"; cross-validated offset {offset:.2f} cm" if offset is not None else "")
            )
        shown += 1
    if not shown:
        print("fusionkit model show: no error-predict service answered", file=sys.stderr)
    return 0 if shown else 1


async def _model_swap(args: argparse.Namespace) -> int:
    import hashlib
    import time
    from pathlib import Path

    import zenoh

    from fusionkit.mesh.bridge import control_publisher, latched_subscriber, put_blocking
    from fusionkit.mesh.keys import KeySpace
    from fusionkit.mesh.messages import MessageError, ModelStatusMsg, ModelSwapMsg
    from fusionkit.mesh.session import close_session, open_session, wait_for_peers

    settings = _settings(args)
    keys = KeySpace(settings.prefix)
    if args.in_models_dir:
        payload, key, match = ModelSwapMsg(args.file).encode(), keys.model_swap(), args.file
        attachment = None
    else:
        path = Path(args.file)
        try:
            payload = path.read_bytes()
        except OSError as exc:
            print(f"fusionkit model swap: cannot read {path}: {exc.strerror}", file=sys.stderr)
            return 2
        key, match = keys.model_upload(), hashlib.sha256(payload).hexdigest()[:12]
        attachment = path.name.encode()
    session = await open_session(settings)
    try:
        await wait_for_peers(session)
        status = latched_subscriber(session, keys.model_status())
        pub = control_publisher(
            session,
            key,
            **({} if args.in_models_dir else {"encoding": zenoh.Encoding.APPLICATION_OCTET_STREAM}),
        )
        t_sent = time.time_ns()
        await put_blocking(pub, payload, attachment=attachment)
        try:
            async with asyncio.timeout(args.timeout):
                async for r in status:
                    try:
                        m = ModelStatusMsg.decode(r.payload)
                    except MessageError:
                        continue
                    if match not in m.candidate or m.t_ns < t_sent - 60_000_000_000:
                        continue  # another swap's outcome (e.g. the latched last one)
                    print(f"{m.service}/{m.instance}: {m.message}")
                    return 0 if m.accepted else 1
        except TimeoutError:
            print(
                f"fusionkit model swap: no answer within {args.timeout:.0f} s "
                "(is error-predict running?)",
                file=sys.stderr,
            )
            return 1
        finally:
            status.close()
            pub.undeclare()
    finally:
        await close_session(session)
    return 1


def _run(coro_fn):
    def run(args: argparse.Namespace) -> int:
        try:
            return asyncio.run(coro_fn(args))
        except KeyboardInterrupt:  # Ctrl-C ends `sub`; the session was closed on the way out
            return 0

    return run


def add_mesh_commands(sub: argparse._SubParsersAction) -> None:
    """Register ``sub``, ``get`` and ``ps`` on the ``fusionkit`` parser."""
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

    p = sub.add_parser("model", help="the error model being served: show it, swap it")
    model_sub = p.add_subparsers(dest="model_command", required=True)
    m = model_sub.add_parser("show", help="the model each error-predict instance serves")
    m.add_argument("--json", action="store_true", help="print the model info as JSON lines")
    add_common_arguments(m)
    m.set_defaults(func=_run(_model_show))
    m = model_sub.add_parser("swap", help="serve another model (validated before the swap)")
    m.add_argument("file", help="an ONNX model file (uploaded), or with --in-models-dir a name")
    m.add_argument(
        "--in-models-dir",
        action="store_true",
        help="FILE names a model in the service's models directory (not uploaded)",
    )
    m.add_argument("--timeout", type=float, default=10.0, help="seconds to wait (10)")
    add_common_arguments(m)
    m.set_defaults(func=_run(_model_swap))

    p = sub.add_parser("ps", help="list the live services of the mesh")
    p.add_argument("--timeout", type=float, default=1.0, help="seconds to wait (1)")
    add_common_arguments(p)
    p.set_defaults(func=_run(_ps))
