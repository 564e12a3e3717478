"""The offline path, with no mesh: ``fusionkit import ntu``, ``fusionkit register``,
``fusionkit fuse`` (docs/recording-format.md, "Offline: import, register, fuse").

``import ntu FILES... --out PATH`` writes one multi-camera recording per take
(:mod:`fusionkit.formats.ntu_import`); ``register REC`` prints (``--json``: writes) the
registration the registrar reaches on a recording and ``--save``s it as a registrar state
file; ``fuse REC --out FUSED.jsonl[.gz]`` writes the fused frames, placed by such a file
(``--registration``) or registered online (:mod:`fusionkit.offline_runs`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["add_offline_commands"]


def _progress(what: str):
    def show(seconds: float) -> None:
        print(f"{what}: {seconds:.0f} s of the recording", file=sys.stderr, flush=True)

    return show


def _cmd_import_ntu(args: argparse.Namespace) -> int:
    from fusionkit.formats.ntu import NtuFormatError
    from fusionkit.formats.ntu_import import import_take, ntu_takes, take_name

    try:
        takes = ntu_takes(args.files)
    except ValueError as exc:
        print(f"fusionkit import ntu: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    single_file = out.name.endswith((".jsonl", ".jsonl.gz"))
    if single_file and len(takes) > 1:
        names = ", ".join(take_name(k) for k in takes)
        print(
            f"fusionkit import ntu: the files hold {len(takes)} takes ({names}): --out must "
            "be a directory (one recording per take)",
            file=sys.stderr,
        )
        return 2
    if not single_file:
        out.mkdir(parents=True, exist_ok=True)
    try:
        shifts = _shifts(args.shift or [])
    except ValueError as exc:
        print(f"fusionkit import ntu: {exc}", file=sys.stderr)
        return 2
    for key, cameras in takes.items():
        path = out if single_file else out / f"{take_name(key)}.jsonl.gz"
        try:
            report = import_take(key, cameras, path, shifts)
        except NtuFormatError as exc:  # the reader's errors name file and line
            print(f"fusionkit import ntu: {exc}", file=sys.stderr)
            return 1
        except ValueError as exc:  # a --shift of a camera the take does not have
            print(f"fusionkit import ntu: {exc}", file=sys.stderr)
            return 2
        except OSError as exc:
            print(f"fusionkit import ntu: {exc}", file=sys.stderr)
            return 1
        counts = ", ".join(
            f"{s} {n} frames ({report.bodies[s]} bodies)" for s, n in report.frames.items()
        )
        spread = (
            f"; the files differ by {report.frame_spread} frame(s), aligned by index"
            if report.frame_spread
            else ""
        )
        print(f"{take_name(key)}: {report.duration_s:.1f} s, {counts}{spread} -> {path}")
    return 0


def _shifts(items: list[str]) -> dict[str, float]:
    """``["kinect-1=-1.0"]`` -> ``{"kinect-1": -1.0}``; ValueError naming a bad item."""
    out = {}
    for item in items:
        sensor, sep, value = item.partition("=")
        try:
            seconds = float(value)
        except ValueError:
            seconds = float("nan")
        if not sep or not sensor.strip() or not abs(seconds) <= 3600:  # (NaN fails too)
            raise ValueError(f"--shift: expected SENSOR=SECONDS (within an hour), got {item!r}")
        out[sensor.strip()] = seconds
    return out


def _cmd_register(args: argparse.Namespace) -> int:
    from fusionkit.cli_registration import ypr_from_rotation
    from fusionkit.geometry import quat_to_matrix
    from fusionkit.offline_runs import (
        register_recording,
        registration_report,
        stream_offsets,
    )
    from fusionkit.registration.registrar import RegistrarSettings
    from fusionkit.registration.store import save_state

    given = {"main_sensor": args.main_sensor, "user_mode": args.user_mode}
    for name in ("min_samples", "registered_samples"):
        if getattr(args, name) is not None:
            given[name] = getattr(args, name)
    try:
        settings = RegistrarSettings(**given)
    except ValueError as exc:
        print(f"fusionkit register: {exc}", file=sys.stderr)
        return 2
    result = register_recording(args.recording, settings=settings, progress=_progress("register"))
    main = result.registrar.main_sensor
    offsets = stream_offsets(result, main) if main is not None else {}
    report = registration_report(result, args.recording, offsets)
    print(
        f"{args.recording}: {result.frames} frames, {result.duration_s:.1f} s; main sensor "
        f"{report['main_sensor']}, user mode {report['user_mode']}"
    )
    print(f"{'SENSOR':<12} {'STATUS':<13} {'YAW°':>7} {'PITCH°':>7} {'ROLL°':>7} "
          f"{'X M':>7} {'Y M':>7} {'Z M':>7} {'RMS CM':>7} {'SAMPLES':>8}")  # fmt: skip
    for s, e in report["sensors"].items():
        if e["quaternion"] is not None:
            ypr = ypr_from_rotation(quat_to_matrix(e["quaternion"]))
            pose = " ".join(f"{v:7.2f}" for v in ypr) + " "
            pose += " ".join(f"{v:7.3f}" for v in e["translation_m"])
        else:
            pose = " ".join(f"{'-':>7}" for _ in range(6))
        rms = "-" if e["rms_cm"] is None else f"{e['rms_cm']:.2f}"
        print(f"{s:<12} {e['status']:<13} {pose} {rms:>7} {e['samples']:>8}")
        if "reason" in e:
            print(f"{'':<12} why: {e['reason']}")
        if e.get("out_of_sync"):
            dt = e["time_offset_s"]
            print(
                f"{'':<12} OUT OF SYNC: its stream runs {abs(dt):.2f} s "
                f"{'behind' if dt > 0 else 'ahead of'} {main}'s (their motion aligns there, "
                f"correlation {e['time_offset_correlation']:.2f}); re-import with "
                f"--shift {s}={-dt:+.2f}, or fix the node's clock"
            )
        elif s != main and e.get("out_of_sync") is None:
            print(f"{'':<12} sync: not told (too little motion to align the streams)")
    if args.json:
        import orjson

        from fusionkit.atomic import write_atomic

        write_atomic(args.json, orjson.dumps(report, option=orjson.OPT_INDENT_2) + b"\n")
        print(f"wrote {args.json}")
    if args.save:
        save_state(args.save, result.registrar.snapshot())
        print(f"saved the registration to {args.save} (fusionkit fuse --registration, or the "
              "registrar's --state-file)")  # fmt: skip
    return 0


def _cmd_fuse(args: argparse.Namespace) -> int:
    from fusionkit.offline_runs import fuse_recording
    from fusionkit.registration.store import StateFileError, load_state

    registration = None
    if args.registration:
        try:
            registration = load_state(args.registration)
        except StateFileError as exc:
            print(f"fusionkit fuse: {exc}", file=sys.stderr)
            return 2
        if registration is None:
            print(f"fusionkit fuse: no registration file {args.registration}", file=sys.stderr)
            return 2
    try:
        result = fuse_recording(
            args.recording, args.out, registration=registration, progress=_progress("fuse")
        )
    except ValueError as exc:  # a registration that places nothing, a refused snapshot
        print(f"fusionkit fuse: {exc}", file=sys.stderr)
        return 2
    users = ", ".join(map(str, sorted(result.users))) or "none"
    print(
        f"fused {args.recording}: {result.frames} frames ({result.frames_with_users} with users, "
        f"{result.registered_frames} registered), user ids {users} -> {result.path}"
    )
    return 0


def add_offline_commands(sub: argparse._SubParsersAction) -> None:
    from fusionkit.registration.vocabulary import USER_MODES  # names only: no scipy

    imp = sub.add_parser("import", help="turn a data set's files into recordings")
    kinds = imp.add_subparsers(dest="kind", required=True)
    ntu = kinds.add_parser(
        "ntu",
        help="NTU RGB+D .skeleton files -> one multi-camera recording per take",
        description="Group NTU RGB+D .skeleton files by take (setup, performer, replication, "
        "action) and write each take's cameras as one recording: C001 -> kinect-0, C002 -> "
        "kinect-1, C003 -> kinect-2; frame i of every camera at i / 30 s (docs/recording-"
        "format.md).",
    )
    ntu.add_argument("files", nargs="+", help="SsssCcccPpppRrrrAaaa.skeleton files")
    ntu.add_argument(
        "--out",
        required=True,
        help="a recording (.jsonl or .jsonl.gz) for one take, else a directory: "
        "one SsssPpppRrrrAaaa.jsonl.gz per take",
    )
    ntu.add_argument(
        "--shift",
        action="append",
        metavar="SENSOR=SECONDS",
        help="move one camera's frames later (negative: earlier), to align a file that "
        "started late or early (`fusionkit register` measures it); repeatable",
    )
    ntu.set_defaults(func=_cmd_import_ntu)

    reg = sub.add_parser(
        "register",
        help="register a recording's sensors offline (the registrar's core, no mesh)",
        description="Replay RECORDING through rating and the registrar core, solve once more "
        "at its end, and print every sensor's registration (and why one is not registered).",
    )
    reg.add_argument("recording", help="a recording (.jsonl or .jsonl.gz)")
    reg.add_argument("--main-sensor", help="the sensor defining the world (default: first heard)")
    reg.add_argument(
        "--user-mode",
        choices=USER_MODES,
        default="auto",
        help="how skeletons are matched between sensors (auto)",
    )
    reg.add_argument(
        "--min-samples",
        type=int,
        metavar="N",
        help="samples of a pair before its first solve (300; a short take may need fewer)",
    )
    reg.add_argument(
        "--registered-samples",
        type=int,
        metavar="N",
        help="inlier samples before a pair counts as registered (1500)",
    )
    reg.add_argument("--json", metavar="PATH", help="write the report (per sensor) as JSON")
    reg.add_argument("--save", metavar="PATH", help="save it as a registrar state file")
    reg.set_defaults(func=_cmd_register)

    fu = sub.add_parser(
        "fuse",
        help="fuse a recording offline into fused frames (JSON lines)",
        description="Replay RECORDING through rating, the registrar and the fuser core and "
        "write the fused frames as the exporter's capture JSON lines.",
    )
    fu.add_argument("recording", help="a recording (.jsonl or .jsonl.gz)")
    fu.add_argument("--out", required=True, help="FUSED.jsonl, or .jsonl.gz to compress")
    fu.add_argument(
        "--registration",
        metavar="FILE",
        help="place the sensors by this registrar state file (fusionkit register --save), "
        "frozen; default: register online as the mesh does",
    )
    fu.set_defaults(func=_cmd_fuse)
