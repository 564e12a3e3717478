"""``fusionkit capture start|stop|list`` (captures of the running exporter, over its REST API)
and ``fusionkit export RECORDING --bvh DIR [--json DIR]`` (a recording fused offline into the
same files).

``capture start [NAME] [--users 1,3]`` starts a capture (default name ``capture-<UTC time>``),
``capture stop [NAME]`` stops it (default: the one recording) and prints its length and files,
``capture list`` lists every capture with its state and length. ``--url`` is the exporter's
HTTP address (``http://127.0.0.1:8083``, what ``fusionkit up`` serves).

``export`` replays the recording through the live mesh's pipeline in one process
(:func:`fusionkit.pipeline.offline.fuse_frames`: error-predict's rating, the registrar, the
fuser at ``--rate-hz``), on the recording's own time, and writes what a capture of that run
would hold: ``DIR/user-<id>.bvh`` per user and ``frames.jsonl`` in ``--json DIR``. Each BVH's
bone lengths are the median over the whole take (its registered frames once there is a
second of them). Files are replaced atomically.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

__all__ = ["add_capture_commands", "parse_users"]

DEFAULT_URL = "http://127.0.0.1:8083"


def parse_users(text: str | None) -> list[int] | None:
    """``"1,3"`` -> ``[1, 3]``; ValueError naming the bad item."""
    if text is None:
        return None
    out = []
    for item in text.split(","):
        item = item.strip()
        if not item.isdigit():
            raise ValueError(f"--users: {item!r} is not a user id (comma-separated integers)")
        out.append(int(item))
    return out


async def _request(url: str, method: str, path: str, body: Any = None) -> tuple[int, Any]:
    import aiohttp

    timeout = aiohttp.ClientTimeout(total=30)
    async with (
        aiohttp.ClientSession(timeout=timeout) as http,
        http.request(method, url.rstrip("/") + path, json=body) as r,
    ):
        try:
            data = await r.json(content_type=None)
        except ValueError:
            data = {"error": (await r.text())[:200]}
        return r.status, data


class _Refused(Exception):
    """The exporter refused a request, or none answered (the message says which)."""


def _call(args: argparse.Namespace, method: str, path: str, body: Any = None) -> Any:
    """The reply's JSON; _Refused naming the exporter's error, or that none answers."""
    import aiohttp

    try:
        status, data = asyncio.run(_request(args.url, method, path, body))
    except (TimeoutError, aiohttp.ClientConnectionError) as exc:
        raise _Refused(
            f"no exporter at {args.url} ({exc.__class__.__name__}); is it running "
            "(`fusionkit ps`)? --url sets its address"
        ) from None
    if status >= 400:
        raise _Refused(str(data.get("error", status)))
    return data


def _exits_1_when_refused(cmd):
    def run(args: argparse.Namespace) -> int:
        try:
            return cmd(args)
        except _Refused as exc:
            print(f"fusionkit capture: {exc}", file=sys.stderr)
            return 1

    return run


def _describe(c: dict) -> str:
    users = ", ".join(f"{u['user_id']} ({u['frames']} frames)" for u in c.get("users", []))
    length = f"{c.get('frames', 0)} frames, {c.get('duration_s', 0):.1f} s"
    return f"{c['name']}  {c.get('state', '?')}  {length}  users: {users or 'none yet'}"


def _cmd_start(args: argparse.Namespace) -> int:
    body: dict[str, Any] = {}
    if args.name:
        body["name"] = args.name
    users = parse_users(args.users)
    if users is not None:
        body["users"] = users
    c = _call(args, "POST", "/api/v1/captures", body)
    print(f"recording {c['name']} (stop: fusionkit capture stop {c['name']})")
    return 0


def _cmd_stop(args: argparse.Namespace) -> int:
    name = args.name
    if name is None:
        name = _call(args, "GET", "/api/v1/captures")["recording"]
        if name is None:
            print("fusionkit capture: no capture is recording", file=sys.stderr)
            return 1
    c = _call(args, "POST", f"/api/v1/captures/{name}/stop")
    print(_describe(c))
    folder = c.get("folder", "")
    for f in [c.get("json"), *(u.get("bvh") for u in c.get("users", []))]:
        if f:
            print(f"  {Path(folder) / f}")
    return 0


def _cmd_list(args: argparse.Namespace) -> int:
    data = _call(args, "GET", "/api/v1/captures")
    if args.json:
        import orjson

        print(orjson.dumps(data).decode())
        return 0
    for c in data["captures"]:
        print(_describe(c))
    if not data["captures"]:
        print("no captures yet (fusionkit capture start)")
    return 0


# -- export -----------------------------------------------------------------------------------


def export_recording(
    recording: Path,
    bvh_dir: Path,
    json_dir: Path | None = None,
    rate_hz: float | None = None,
    model_path: str | None = None,
    users: list[int] | None = None,
) -> dict[str, Any]:
    """Fuse ``recording`` offline and write the capture files (see the module doc); returns
    {"frames", "duration_s", "bvh": {user id: path}, "json": path | None}."""
    from fusionkit.atomic import write_atomic
    from fusionkit.errormodel.loader import load_error_model_file
    from fusionkit.errormodel.rating import load_default_model
    from fusionkit.export.bvh_writer import bvh_text, frame_bone_lengths, median_bone_lengths
    from fusionkit.export.capture_json import capture_header, frame_line
    from fusionkit.export.take import UserTimelines
    from fusionkit.fusion.fuser import FuserSettings
    from fusionkit.offline_runs import fused_frame_messages

    settings = FuserSettings() if rate_hz is None else FuserSettings(rate_hz=rate_hz)
    model = load_error_model_file(Path(model_path)) if model_path else load_default_model()
    timelines = UserTimelines(None if users is None else frozenset(users))
    bvh_dir.mkdir(parents=True, exist_ok=True)
    json_tmp = None
    if json_dir is not None:
        json_dir.mkdir(parents=True, exist_ok=True)
        fd, json_tmp = tempfile.mkstemp(prefix=".frames.", suffix=".tmp", dir=json_dir)
        out = os.fdopen(fd, "wb")
        out.write(capture_header(recording.stem, 0.0, settings.rate_hz))
    first_t = last_t = None
    try:
        # time from the recording's first frame; each published one delay after its fused time
        for msg in fused_frame_messages(recording, model, settings):
            timelines.add(msg)
            first_t = msg.t_ns if first_t is None else first_t
            last_t = msg.t_ns
            if json_tmp is not None:
                out.write(frame_line(msg))
        if json_tmp is not None:
            out.flush()
            os.fsync(out.fileno())
            out.close()
            os.replace(json_tmp, json_dir / "frames.jsonl")  # type: ignore[operator]
    except BaseException:
        if json_tmp is not None:
            out.close()
            Path(json_tmp).unlink(missing_ok=True)
        raise
    written = {}
    for uid in timelines.user_ids:
        path = bvh_dir / f"user-{uid}.bvh"
        X, reg = timelines.positions(uid), timelines.registered(uid)
        L = frame_bone_lengths(X)
        # the registered frames' median once there is a second of them
        lengths = median_bone_lengths(L[reg] if reg.sum() >= settings.rate_hz else L)
        write_atomic(path, bvh_text(X, 1.0 / settings.rate_hz, lengths).encode())
        written[uid] = str(path)
    duration = 0.0
    if first_t is not None and last_t is not None:
        duration = (last_t - first_t) / 1e9 + 1.0 / settings.rate_hz
    return {
        "frames": timelines.frames,
        "duration_s": round(duration, 3),
        "bvh": written,
        "json": None if json_dir is None else str(json_dir / "frames.jsonl"),
    }


def _cmd_export(args: argparse.Namespace) -> int:
    result = export_recording(
        Path(args.recording),
        Path(args.bvh),
        None if args.json is None else Path(args.json),
        rate_hz=args.rate_hz,
        model_path=args.model,
        users=parse_users(args.users),
    )
    print(f"fused {args.recording}: {result['frames']} frames, {result['duration_s']:.1f} s")
    for path in [result["json"], *result["bvh"].values()]:
        if path:
            print(f"wrote {path}")
    if not result["bvh"]:
        print("no user was fused (no skeletons in the recording?)", file=sys.stderr)
    return 0


def add_capture_commands(sub: argparse._SubParsersAction) -> None:
    """Register ``capture start|stop|list`` and ``export`` on the ``fusionkit`` parser."""
    p = sub.add_parser("capture", help="start, stop and list the exporter's BVH / JSON captures")
    commands = p.add_subparsers(dest="capture_command", required=True)
    start = commands.add_parser("start", help="start a capture (one records at a time)")
    start.add_argument("name", nargs="?", help="its name (default capture-<UTC time>)")
    start.add_argument("--users", metavar="ID,...", help="capture only these user ids")
    start.set_defaults(func=_exits_1_when_refused(_cmd_start))
    stop = commands.add_parser("stop", help="stop a capture and show its length and files")
    stop.add_argument("name", nargs="?", help="which (default: the one recording)")
    stop.set_defaults(func=_exits_1_when_refused(_cmd_stop))
    ls = commands.add_parser("list", help="every capture, its state and length")
    ls.add_argument("--json", action="store_true", help="the exporter's reply as one JSON line")
    ls.set_defaults(func=_exits_1_when_refused(_cmd_list))
    for c in (start, stop, ls):
        c.add_argument(
            "--url", default=DEFAULT_URL, help=f"the exporter's HTTP address ({DEFAULT_URL})"
        )

    ex = sub.add_parser(
        "export",
        help="fuse a recording offline into BVH (one per user) and JSON capture files",
        description="Replay RECORDING through the mesh's pipeline (rating, registrar, fuser) "
        "in one process and write what a capture would: DIR/user-<id>.bvh, frames.jsonl.",
    )
    ex.add_argument("recording", help="a recording (.jsonl or .jsonl.gz; fusionkit simulate)")
    ex.add_argument("--bvh", required=True, metavar="DIR", help="write user-<id>.bvh here")
    ex.add_argument("--json", metavar="DIR", help="also write frames.jsonl here")
    ex.add_argument("--rate-hz", type=float, help="the fuser's output rate (its default 30)")
    ex.add_argument("--users", metavar="ID,...", help="BVH files only for these user ids")
    ex.add_argument("--model", help="error model file (default: models/error-boosting.onnx)")
    ex.set_defaults(func=_cmd_export)
