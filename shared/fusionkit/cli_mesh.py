"""``fusionkit sub | get | ps | model show|swap | registration show|reset|set|... | fuser
config``: look into a running mesh and steer it.

By default these join the mesh of ``fusionkit up`` on this machine (connect to
``tcp/127.0.0.1:7447``, multicast off); ``--connect``, ``--zenoh-config`` or the
``FUSIONKIT_*`` environment point them elsewhere.

``sub`` prints one JSON line per message, ``{"key": ..., "payload": ...}`` with the payload
decoded and validated (a malformed one is reported on stderr and skipped); ``get`` prints the
replies of a query the same way; ``ps`` lists the live services from their liveliness tokens.

``registration show`` prints the registrar's state as a table; ``registration reset [SENSOR]``,
``set SENSOR ...``, ``main SENSOR``, ``freeze [SENSOR]`` and ``unfreeze [SENSOR]`` send a
``RegistrationCommandMsg`` as the payload of a query on ``{p}/registrar/command`` and print the
state the registrar answers with (or its refusal, exit code 1).

``fuser config`` prints the running fuser's settings (a query on ``{p}/config/fuser``);
``fuser config --set rate_hz=60 --set filters.kalman_output=false`` sends the changes as a
``FuserConfigMsg`` in the query's payload: the fuser applies them and answers with its new
settings, or refuses them naming the field (exit code 1) and keeps the old ones. A value is
read as JSON when it is JSON (``60``, ``false``, ``[0.02, 0.02, 0.01]``), else as a string
(``approach=best``); a dotted key sets a field of a nested object (``filters``).

Rotations on the command line are ``--quat W X Y Z``, ``--ypr YAW PITCH ROLL`` (degrees) or a
matrix file. Yaw, pitch and roll follow the simulated rig's convention (``fusionkit.sim.rig``),
in the main sensor's camera axes (+Y up, +Z forward, +X to the camera's left):
``R = Ry(yaw) · Rx(-pitch) · Rz(roll)``, so yaw 0 pitch 0 looks along +Z, yaw turns towards +X,
a positive pitch looks up and a positive roll turns about the viewing direction (right-handed).
"""

from __future__ import annotations

import argparse
import asyncio
import sys

import orjson

from fusionkit.mesh.config import add_common_arguments, common_options, mesh_settings
from fusionkit.mesh.session import LOOPBACK_SEED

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


# ---------------------------------------------------------------------------- registration


def rotation_from_ypr(yaw_deg: float, pitch_deg: float, roll_deg: float):
    """``Ry(yaw) · Rx(-pitch) · Rz(roll)`` (degrees): the rig's convention (module doc)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("YXZ", [yaw_deg, -pitch_deg, roll_deg], degrees=True).as_matrix()


def ypr_from_rotation(R) -> tuple[float, float, float]:
    """(yaw, pitch, roll) in degrees of a rotation matrix; the inverse of `rotation_from_ypr`."""
    import warnings

    from scipy.spatial.transform import Rotation

    with warnings.catch_warnings():  # gimbal lock (pitch ±90°) warns; the angles are still valid
        warnings.simplefilter("ignore")
        yaw, neg_pitch, roll = Rotation.from_matrix(R).as_euler("YXZ", degrees=True)
    return float(yaw), float(-neg_pitch) + 0.0, float(roll)


def _nearest_rotation(R, what: str):
    """R projected on the rotations (SVD) when it is one within 1e-3 (typed-in decimals)."""
    import numpy as np

    R = np.asarray(R, dtype=np.float64)
    if not np.all(np.isfinite(R)):
        raise ValueError(f"{what}: contains non-finite values")
    U, _, Vt = np.linalg.svd(R)
    nearest = U @ Vt
    if np.linalg.det(nearest) < 0 or np.abs(nearest - R).max() > 1e-3:
        raise ValueError(
            f"{what}: not a rotation matrix (orthonormal, determinant +1, within 1e-3)"
        )
    return nearest


def read_matrix_file(path: str):
    """A transform from a file: 4x4 (homogeneous) or 3x4 ``[R | t]``, or 3x3 (rotation only),
    as JSON (nested arrays) or as text (whitespace or commas). Returns (R, t or None)."""
    from pathlib import Path

    import numpy as np

    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise ValueError(f"--matrix-file {path}: cannot read it: {exc.strerror}") from None
    try:
        if text.lstrip().startswith("["):
            M = np.asarray(orjson.loads(text), dtype=np.float64)
        else:
            rows = [
                [float(x) for x in line.replace(",", " ").split()]
                for line in text.splitlines()
                if line.strip() and not line.lstrip().startswith("#")
            ]
            M = np.asarray(rows, dtype=np.float64)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"--matrix-file {path}: not a matrix of numbers ({exc})") from None
    if M.shape == (4, 4):
        if not np.allclose(M[3], [0, 0, 0, 1]):
            raise ValueError(f"--matrix-file {path}: the last row of a 4x4 must be 0 0 0 1")
        M = M[:3]
    if M.shape == (3, 4):
        return _nearest_rotation(M[:, :3], f"--matrix-file {path}"), M[:, 3]
    if M.shape == (3, 3):
        return _nearest_rotation(M, f"--matrix-file {path}"), None
    raise ValueError(f"--matrix-file {path}: expected a 4x4, 3x4 or 3x3 matrix, got {M.shape}")


def _transform_from_args(args: argparse.Namespace):
    """The RigidTransform of ``registration set`` (ValueError naming the flag)."""
    import numpy as np

    from fusionkit.geometry import RigidTransform, quat_to_matrix

    t = None if args.translation is None else np.asarray(args.translation, dtype=np.float64)
    if args.matrix_file is not None:
        R, t_file = read_matrix_file(args.matrix_file)
        if t_file is not None and t is not None:
            raise ValueError(
                "--translation: the matrix file already holds a translation; give one or the "
                "other (a 3x3 file with --translation)"
            )
        t = t_file if t_file is not None else t
    elif args.quat is not None:
        q = np.asarray(args.quat, dtype=np.float64)
        norm = float(np.linalg.norm(q))
        if not np.isfinite(norm) or abs(norm - 1.0) > 1e-2:
            raise ValueError(f"--quat: not a unit quaternion W X Y Z (norm {norm:.6g})")
        R = quat_to_matrix(q / norm)
    else:
        R = rotation_from_ypr(*args.ypr)
    if t is None:
        raise ValueError("--translation X Y Z (metres) is required")
    if not np.all(np.isfinite(t)):
        raise ValueError("--translation: expected 3 finite numbers")
    return RigidTransform(R, t, args.sensor, "main")


def _fmt(v: float | None, digits: int) -> str:
    return "" if v is None else f"{v:.{digits}f}"


def registration_table(state) -> list[str]:
    """The lines ``fusionkit registration show`` prints for a RegistrationStateMsg."""
    head = (
        f"{state.service}/{state.instance}: main sensor {state.main_sensor or '(none yet)'}, "
        f"user mode {state.user_mode}" + (", FROZEN" if state.frozen else "")
    )
    rows = [
        (
            "SENSOR",
            "STATUS",
            "SOURCE",
            "FROZEN",
            "PATH",
            "YAW°",
            "PITCH°",
            "ROLL°",
            "X M",
            "Y M",
            "Z M",
            "RMS CM",
            "SAMPLES",
            "DIVERSITY",
        )
    ]
    notes = []
    for r in state.sensors:
        T = r.transform
        ypr = ypr_from_rotation(T.rotation) if T is not None else (None, None, None)
        xyz = tuple(float(x) for x in T.translation) if T is not None else (None, None, None)
        rows.append(
            (
                r.sensor_id,
                r.status,
                r.source,
                "yes" if r.frozen else "",
                ">".join(r.path),
                *(_fmt(a, 1) for a in ypr),
                *(_fmt(x, 3) for x in xyz),
                _fmt(r.rms_cm, 2),
                str(r.samples),
                "" if r.source == "main" else ("poor" if r.diversity.poor else "ok"),
            )
        )
        notes += [f"  {r.sensor_id}: {n}" for n in r.notes]
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = [head]
    for row in rows:
        lines.append("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip())
    if not state.sensors:
        lines.append("  (no sensor heard yet)")
    if notes:
        lines += ["notes:", *notes]
    return lines


def _print_states(replies, what: str, as_json: bool) -> int:
    """Print each registrar's state (or its refusal); the exit code."""
    from fusionkit.mesh.messages import MessageError, RegistrationStateMsg

    shown = refused = 0
    for r in replies:
        if not r.ok:
            print(f"fusionkit registration {what}: refused: {r.error}", file=sys.stderr)
            refused += 1
            continue
        try:
            state = RegistrationStateMsg.decode(r.payload)
        except MessageError as exc:
            print(f"{r.key}: malformed registration state: {exc}", file=sys.stderr)
            continue
        if as_json:
            _write(orjson.dumps({"key": r.key, "payload": orjson.loads(r.payload)}))
        else:
            print("\n".join(registration_table(state)))
        shown += 1
    if not replies:
        print(
            f"fusionkit registration {what}: no registrar answered (is it running? see "
            "`fusionkit ps`)",
            file=sys.stderr,
        )
    return 0 if shown and not refused else 1


async def _registration_query(args: argparse.Namespace, key_of, payload: bytes | None):
    from fusionkit.mesh.bridge import aget
    from fusionkit.mesh.keys import KeySpace
    from fusionkit.mesh.session import close_session, open_session, wait_for_peers

    settings = _settings(args)
    session = await open_session(settings)
    try:
        await wait_for_peers(session)
        key = key_of(KeySpace(settings.prefix))
        return await aget(session, key, payload=payload, timeout_s=args.timeout)
    finally:
        await close_session(session)


async def _registration_show(args: argparse.Namespace) -> int:
    replies = await _registration_query(args, lambda k: k.registrar_state(), None)
    return _print_states(replies, "show", args.json)


async def _registration_command(args: argparse.Namespace) -> int:
    from fusionkit.mesh.messages import RegistrationCommandMsg

    what = args.registration_command
    try:
        transform = _transform_from_args(args) if what == "set" else None
        payload = RegistrationCommandMsg(what, args.sensor, transform).encode()
    except ValueError as exc:
        print(f"fusionkit registration {what}: error: {exc}", file=sys.stderr)
        return 2
    replies = await _registration_query(args, lambda k: k.registrar_command(), payload)
    return _print_states(replies, what, args.json)


def add_registration_commands(sub: argparse._SubParsersAction) -> argparse._SubParsersAction:
    """Register ``registration show|reset|set|main|freeze|unfreeze`` on the ``fusionkit``
    parser; returns the ``registration`` sub-command set, for more (``eval``) to be added."""
    p = sub.add_parser(
        "registration", help="the sensors' registration: show it, reset, set, freeze it"
    )
    reg_sub = p.add_subparsers(dest="registration_command", required=True)

    def command(name: str, help: str, sensor: str | None):
        c = reg_sub.add_parser(name, help=help, description=help)
        if sensor == "required":
            c.add_argument("sensor", help="a sensor id, e.g. kinect-1")
        elif sensor == "optional":
            c.add_argument("sensor", nargs="?", help="a sensor id (default: every sensor)")
        c.add_argument("--json", action="store_true", help="print the state as a JSON line")
        c.add_argument("--timeout", type=float, default=5.0, help="seconds to wait (5)")
        add_common_arguments(c)
        return c

    c = command("show", "every sensor's registration, as a table", None)
    c.set_defaults(func=_run(_registration_show))
    c = command("reset", "forget the registration of SENSOR (default: of every sensor)", "optional")
    c.set_defaults(func=_run(_registration_command))
    c = command(
        "set",
        "set SENSOR's transform to the main sensor by hand (frozen until unfrozen): "
        "--translation and one of --quat, --ypr, --matrix-file",
        "required",
    )
    c.add_argument("--translation", nargs=3, type=float, metavar=("X", "Y", "Z"), help="metres")
    rot = c.add_mutually_exclusive_group(required=True)
    rot.add_argument("--quat", nargs=4, type=float, metavar=("W", "X", "Y", "Z"))
    rot.add_argument(
        "--ypr",
        nargs=3,
        type=float,
        metavar=("YAW", "PITCH", "ROLL"),
        help="degrees: R = Ry(yaw) Rx(-pitch) Rz(roll) in the main camera's axes (Y up)",
    )
    rot.add_argument(
        "--matrix-file",
        metavar="F",
        help="a 4x4 or 3x4 [R|t] matrix (then no --translation) or a 3x3 rotation, as JSON "
        "arrays or text rows",
    )
    c.set_defaults(func=_run(_registration_command))
    c = command("main", "make SENSOR the main sensor (the world frame)", "required")
    c.set_defaults(func=_run(_registration_command))
    c = command("freeze", "stop refining SENSOR (default: every sensor)", "optional")
    c.set_defaults(func=_run(_registration_command))
    c = command("unfreeze", "let the registrar refine SENSOR again (default: all)", "optional")
    c.set_defaults(func=_run(_registration_command))
    return reg_sub


# ---------------------------------------------------------------------------- fuser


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


def _run(coro_fn):
    def run(args: argparse.Namespace) -> int:
        try:
            return asyncio.run(coro_fn(args))
        except KeyboardInterrupt:  # Ctrl-C ends `sub`; the session was closed on the way out
            return 0

    return run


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

    add_fuser_commands(sub)
    return add_registration_commands(sub)
