"""``fusionkit fuser config``: show the running fuser's settings, or change them.

``fuser config`` prints the running fuser's settings (a query on ``{p}/config/fuser``);
``fuser config --set rate_hz=60 --set filters.kalman_output=false`` sends the changes as a
``FuserConfigMsg`` in the query's payload: the fuser applies them and answers with its new
settings, or refuses them naming the field (exit code 1) and keeps the old ones. A value is
read as JSON when it is JSON (``60``, ``false``, ``[0.02, 0.02, 0.01]``), else as a string
(``approach=best``); a dotted key sets a field of a nested object (``filters``).
"""

from __future__ import annotations

import argparse
import sys

import orjson

from fusionkit.cli_common import _run, _settings, _write
from fusionkit.mesh.config import add_common_arguments

__all__ = ["add_fuser_commands", "fuser_config_lines", "parse_assignments"]


def parse_assignments(items) -> dict:
    """``["rate_hz=60", "filters.kalman_output=false"]`` -> ``{"rate_hz": 60, "filters":
    {"kalman_output": False}}``: a value is JSON when it parses as JSON, else a string; a
    dotted key is a field of a nested object. ValueError naming the item otherwise."""
    out: dict = {}
    for item in items or ():
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE, e.g. rate_hz=60")
        try:
            value = orjson.loads(text)
        except orjson.JSONDecodeError:
            value = text.strip()
        *parents, leaf = key.split(".")
        if not leaf or not all(parents):
            raise ValueError(f"--set {item!r}: {key!r} is not a setting name (a or a.b)")
        d = out
        for name in parents:
            inner = d.setdefault(name, {})
            if not isinstance(inner, dict):
                raise ValueError(f"--set {item!r}: {name!r} is set as a value and an object")
            d = inner
        if isinstance(d.get(leaf), dict):
            raise ValueError(f"--set {item!r}: {key!r} is set as an object and a value")
        d[leaf] = value
    return out


def fuser_config_lines(settings: dict, at: str = "") -> list[str]:
    """One ``name  value`` line per setting (nested objects as ``filters.name``), aligned."""
    flat: list[tuple[str, str]] = []

    def walk(d: dict, prefix: str) -> None:
        for k, v in d.items():
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}.")
            else:
                flat.append((f"{prefix}{k}", orjson.dumps(v).decode()))

    walk(settings, at)
    width = max((len(k) for k, _ in flat), default=0)
    return [f"{k.ljust(width)}  {v}" for k, v in flat]


async def _fuser_config(args: argparse.Namespace) -> int:
    from fusionkit.mesh.bridge import aget
    from fusionkit.mesh.keys import KeySpace
    from fusionkit.mesh.messages import FuserConfigMsg, MessageError
    from fusionkit.mesh.session import close_session, open_session, wait_for_peers

    try:
        changes = parse_assignments(args.set)
        payload = FuserConfigMsg(changes).encode() if changes else None
    except ValueError as exc:
        print(f"fusionkit fuser config: error: {exc}", file=sys.stderr)
        return 2
    settings = _settings(args)
    session = await open_session(settings)
    try:
        await wait_for_peers(session)
        key = KeySpace(settings.prefix).config("fuser")
        replies = await aget(session, key, payload=payload, timeout_s=args.timeout)
    finally:
        await close_session(session)
    shown = refused = 0
    for r in replies:
        if not r.ok:
            print(f"fusionkit fuser config: refused: {r.error}", file=sys.stderr)
            refused += 1
            continue
        try:
            m = FuserConfigMsg.decode(r.payload)
        except MessageError as exc:
            print(f"{r.key}: malformed fuser config: {exc}", file=sys.stderr)
            continue
        if args.json:
            _write(orjson.dumps({"key": r.key, "payload": orjson.loads(r.payload)}))
        else:
            print("\n".join(fuser_config_lines(dict(m.settings))))
        shown += 1
    if not replies:
        print(
            "fusionkit fuser config: no fuser answered (is it running? see `fusionkit ps`)",
            file=sys.stderr,
        )
    return 0 if shown and not refused else 1


def add_fuser_commands(sub: argparse._SubParsersAction) -> argparse._SubParsersAction:
    """Register ``fuser config`` on the ``fusionkit`` parser; returns the ``fuser`` sub-command
    set."""
    p = sub.add_parser("fuser", help="the running fuser: show or change its settings")
    fuser_sub = p.add_subparsers(dest="fuser_command", required=True)
    c = fuser_sub.add_parser(
        "config",
        help="show the fuser's settings, or change them with --set KEY=VALUE",
        description="Show the running fuser's settings, or change them (--set, repeatable): "
        "applied at its next tick, or refused naming the field (the old ones kept).",
    )
    c.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="e.g. rate_hz=60, approach=best, filters.kalman_output=false (JSON values)",
    )
    c.add_argument("--json", action="store_true", help="print the settings as a JSON line")
    c.add_argument("--timeout", type=float, default=5.0, help="seconds to wait (5)")
    add_common_arguments(c)
    c.set_defaults(func=_run(_fuser_config))
    return fuser_sub
