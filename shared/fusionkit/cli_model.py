"""``fusionkit model show|swap``: the error model each error-predict instance serves."""

from __future__ import annotations

import argparse
import asyncio
import sys

import orjson

from fusionkit.cli_common import _run, _settings, _write
from fusionkit.mesh.config import add_common_arguments

__all__ = ["add_model_commands"]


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

    from fusionkit.mesh.bridge import (
        control_publisher,
        latched_subscriber,
        put_blocking,
        wait_matching,
    )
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
        loop = asyncio.get_running_loop()
        deadline = loop.time() + args.timeout
        try:
            if not await wait_matching(pub, args.timeout):
                print(
                    f"fusionkit model swap: no service subscribes to {key} "
                    f"(waited {args.timeout:.0f} s; is error-predict running?)",
                    file=sys.stderr,
                )
                return 1
            t_sent = time.time_ns()
            await put_blocking(pub, payload, attachment=attachment)
            async with asyncio.timeout(max(deadline - loop.time(), 1.0)):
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


def add_model_commands(sub: argparse._SubParsersAction) -> argparse._SubParsersAction:
    """Register ``model show|swap`` on the ``fusionkit`` parser; returns the ``model``
    sub-command set."""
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
    return model_sub
