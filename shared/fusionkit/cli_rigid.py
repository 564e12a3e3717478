"""``fusionkit rigid define NAME | list | remove NAME``: the fuser's rigid-body definitions.

``rigid list`` queries ``{p}/rigid/definitions`` and prints each body: its markers and its
connections' lengths. ``rigid define NAME`` captures a body from the markers seen now: hold the
body still in view; for ``--seconds`` (1) from the first fused markers (waited for at most
``--timeout``) it reads ``{p}/fused/markers`` and the bodies on ``{p}/fused/rigid/*``, keeps
the markers seen in at least 90 % of the frames of that window and held by no other body (or
exactly the fused marker ``--ids``), refuses if one of them strayed more than half the
matching threshold from its mean (rms: the body was not still) or the definition breaks a rule
(two connections closer than the threshold, named), and sends their mean positions as a
``RigidCommandMsg`` on ``{p}/rigid/command``; the fuser checks it again, saves its file and
answers with every definition. ``rigid remove NAME`` removes one. A refusal is printed and the
exit code is 1; no fuser answering is exit code 1 too.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections import Counter
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING

import orjson

from fusionkit.cli_common import _run, _settings, _write
from fusionkit.mesh.config import add_common_arguments

if TYPE_CHECKING:
    import numpy as np

__all__ = ["add_rigid_commands", "definition_lines", "markers_to_define"]


#: A marker is taken as seen when it is in at least this share of the window's frames.
PRESENT_SHARE = 0.9


def markers_to_define(
    frames: Sequence[tuple[np.ndarray, np.ndarray]],
    held: Iterable[int],
    threshold_m: float,
    ids: Sequence[int] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The markers a body is defined from: frames [(ids (K,), positions (K, 3) m)] of the
    window, ``held`` the fused marker ids other bodies use, ``ids`` the ones asked for (None:
    every marker seen and not held). A marker counts as seen when it is in at least
    PRESENT_SHARE of the frames (a frame or two without one, a sensor's frame late on a
    loaded machine, is no reason to refuse). Returns (ids (n,), mean positions (n, 3) over
    the frames that have them); ValueError saying what is wrong (too few, one missing, one
    that moved)."""
    import numpy as np

    if not frames:
        raise ValueError("no fused markers arrived (is the fuser running? see `fusionkit ps`)")
    counts = Counter(i for f in frames for i in {int(x) for x in f[0]})  # frames with each id
    need = math.ceil(PRESENT_SHARE * len(frames) - 1e-9)  # 27 of 30, not 27.000000000000004
    present = {i for i, c in counts.items() if c >= need}
    share = f"{PRESENT_SHARE:.0%} of the {len(frames)} frames of the window"
    if ids is not None:
        missing = sorted(set(ids) - present)
        if missing:
            seen = ", ".join(f"{i}: {counts.get(i, 0)}" for i in missing)
            raise ValueError(f"markers {missing} were not seen in {share} (frames seen {seen})")
        chosen = sorted(set(ids))
    else:
        chosen = sorted(present - set(held))
    if len(chosen) < 3:
        raise ValueError(
            f"a rigid body needs at least 3 markers seen in {share} and held by no other "
            f"body; there were {len(chosen)} ({chosen})"
        )
    tracks = np.full((len(frames), len(chosen), 3), np.nan)  # (frames, n, 3), NaN: not seen
    for k, (fid, X) in enumerate(frames):
        where = {int(i): r for r, i in enumerate(fid)}
        for n, i in enumerate(chosen):
            if i in where:
                tracks[k, n] = X[where[i]]
    mean = np.nanmean(tracks, axis=0)
    # how far each marker strayed from its mean: rms over the window (noise ~ a few mm)
    moved = np.sqrt(np.nanmean(np.linalg.norm(tracks - mean[None], axis=-1) ** 2, axis=0))
    worst = int(np.argmax(moved))
    if moved[worst] > threshold_m / 2:
        raise ValueError(
            f"marker {chosen[worst]} moved {moved[worst] * 100:.1f} cm (rms) in the window, more "
            f"than half the threshold ({threshold_m * 50:.2f} cm): hold the body still"
        )
    return np.array(chosen, dtype=np.int64), mean


def definition_lines(msg) -> list[str]:
    """A RigidDefinitionsMsg as text: per body its markers (body frame, m) and connections."""
    from fusionkit.markers.rigid import RigidBodyDefinition

    lines = [f"matching threshold {msg.threshold_m * 100:.1f} cm; {len(msg.bodies)} bodies"]
    for b in msg.bodies:
        d = RigidBodyDefinition(b.name, b.markers)
        lengths = " ".join(f"{c[2] * 100:.1f}" for c in d.connections())
        lines.append(f"{b.name}: {d.n} markers; connections (cm) {lengths}")
        lines += [
            f"  {i:>2}  {x:+.4f} {y:+.4f} {z:+.4f}" for i, (x, y, z) in enumerate(d.points.tolist())
        ]
    return lines


async def _session(args: argparse.Namespace):
    from fusionkit.mesh.keys import KeySpace
    from fusionkit.mesh.session import open_session, wait_for_peers

    settings = _settings(args)
    session = await open_session(settings)
    await wait_for_peers(session)
    return session, KeySpace(settings.prefix)


def _print_reply(replies, what: str, as_json: bool) -> int:
    from fusionkit.mesh.messages import MessageError, RigidDefinitionsMsg

    if not replies:
        print(
            f"fusionkit rigid {what}: no fuser answered (is it running? see `fusionkit ps`)",
            file=sys.stderr,
        )
        return 1
    code = 0
    for r in replies:
        if not r.ok:
            print(f"fusionkit rigid {what}: refused: {r.error}", file=sys.stderr)
            code = 1
            continue
        try:
            msg = RigidDefinitionsMsg.decode(r.payload)
        except MessageError as exc:
            print(f"{r.key}: malformed definitions: {exc}", file=sys.stderr)
            code = 1
            continue
        if as_json:
            _write(orjson.dumps({"key": r.key, "payload": orjson.loads(r.payload)}))
        else:
            print("\n".join(definition_lines(msg)))
    return code


async def _list(args: argparse.Namespace) -> int:
    from fusionkit.mesh.bridge import aget
    from fusionkit.mesh.session import close_session

    session, keys = await _session(args)
    try:
        replies = await aget(session, keys.rigid_definitions(), timeout_s=args.timeout)
    finally:
        await close_session(session)
    return _print_reply(replies, "list", args.json)


async def _remove(args: argparse.Namespace) -> int:
    from fusionkit.mesh.bridge import aget
    from fusionkit.mesh.messages import RigidCommandMsg
    from fusionkit.mesh.session import close_session

    try:
        payload = RigidCommandMsg("remove", args.name).encode()
    except ValueError as exc:
        print(f"fusionkit rigid remove: error: {exc}", file=sys.stderr)
        return 2
    session, keys = await _session(args)
    try:
        replies = await aget(session, keys.rigid_command(), payload=payload, timeout_s=args.timeout)
    finally:
        await close_session(session)
    return _print_reply(replies, "remove", args.json)


async def _capture(session, keys, seconds: float, timeout_s: float):
    """The fused markers [(ids, positions)] and the ids other bodies held, for ``seconds``
    from the first fused markers (waited for at most ``timeout_s``: a new subscriber gets
    nothing until the fuser has heard of it, a while on a loaded machine)."""
    import asyncio

    from fusionkit.mesh.bridge import AsyncSubscriber
    from fusionkit.mesh.messages import FusedMarkersMsg, MessageError, RigidBodyMsg

    frames: list[tuple[np.ndarray, np.ndarray]] = []  # (ids, positions) per fused frame
    held: set[int] = set()
    first = asyncio.Event()
    markers = AsyncSubscriber(session, keys.fused_markers(), maxlen=512)
    bodies = AsyncSubscriber(session, keys.fused_rigid(), maxlen=512)

    async def read_markers():
        async for r in markers:
            try:
                m = FusedMarkersMsg.decode(r.payload)
            except MessageError:
                continue
            frames.append((m.ids, m.positions))
            first.set()

    async def read_bodies():
        async for r in bodies:
            try:
                b = RigidBodyMsg.decode(r.payload)
            except MessageError:
                continue
            held.update(int(i) for i in b.marker_ids if i >= 0)

    tasks = [asyncio.ensure_future(read_markers()), asyncio.ensure_future(read_bodies())]
    try:
        try:
            async with asyncio.timeout(timeout_s):  # not wait_for: see mesh.queries
                await first.wait()
        except TimeoutError:
            return frames, held  # none: the caller says so
        await asyncio.sleep(seconds)
    finally:
        for t in tasks:
            t.cancel()
        markers.close()
        bodies.close()
    return frames, held


async def _define(args: argparse.Namespace) -> int:
    from fusionkit.markers.rigid import RigidBodyDefinition, check_definition
    from fusionkit.mesh.bridge import aget
    from fusionkit.mesh.messages import MessageError, RigidCommandMsg, RigidDefinitionsMsg
    from fusionkit.mesh.session import close_session

    session, keys = await _session(args)
    try:
        replies = await aget(session, keys.rigid_definitions(), timeout_s=args.timeout)
        ok = [r for r in replies if r.ok]
        if not ok:
            return _print_reply(replies, "define", args.json)
        try:
            threshold = RigidDefinitionsMsg.decode(ok[0].payload).threshold_m
        except MessageError as exc:
            print(f"fusionkit rigid define: malformed definitions: {exc}", file=sys.stderr)
            return 1
        frames, held = await _capture(session, keys, args.seconds, args.timeout)
        try:
            ids = [int(x) for x in args.ids.split(",")] if args.ids else None
            chosen, mean = markers_to_define(frames, held, threshold, ids)
            check_definition(RigidBodyDefinition(args.name, mean), threshold)
            payload = RigidCommandMsg("define", args.name, mean).encode()
        except ValueError as exc:
            print(f"fusionkit rigid define {args.name}: {exc}", file=sys.stderr)
            return 1
        print(
            f"defining {args.name} from fused markers {chosen.tolist()} "
            f"({len(frames)} frames in {args.seconds:g} s)",
            file=sys.stderr,
        )
        replies = await aget(session, keys.rigid_command(), payload=payload, timeout_s=args.timeout)
    finally:
        await close_session(session)
    return _print_reply(replies, "define", args.json)


def add_rigid_commands(sub: argparse._SubParsersAction) -> None:
    """Register ``rigid define|list|remove`` on the ``fusionkit`` parser."""
    p = sub.add_parser("rigid", help="rigid bodies: define one from the markers seen, list, remove")
    rsub = p.add_subparsers(dest="rigid_command", required=True)

    def command(name: str, help: str):
        c = rsub.add_parser(name, help=help, description=help)
        c.add_argument("--json", action="store_true", help="print the reply as a JSON line")
        c.add_argument("--timeout", type=float, default=5.0, help="seconds to wait (5)")
        add_common_arguments(c)
        return c

    c = command("define", "define body NAME from the markers seen now (hold it still)")
    c.add_argument("name", help="the body's name, e.g. wand (a key chunk)")
    c.add_argument("--seconds", type=float, default=1.0, help="how long to look (1)")
    c.add_argument("--ids", help="exactly these fused marker ids, e.g. 3,4,7 (default: all free)")
    c.set_defaults(func=_run(_define))
    c = command("list", "every rigid-body definition of the fuser")
    c.set_defaults(func=_run(_list))
    c = command("remove", "remove body NAME")
    c.add_argument("name", help="the body's name")
    c.set_defaults(func=_run(_remove))
