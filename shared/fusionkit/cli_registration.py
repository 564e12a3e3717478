"""``fusionkit registration show|reset|set|main|freeze|unfreeze``: the registrar, from a shell.

``registration show`` prints the registrar's state as a table; ``registration reset [SENSOR]``,
``set SENSOR ...``, ``main SENSOR``, ``freeze [SENSOR]`` and ``unfreeze [SENSOR]`` send a
``RegistrationCommandMsg`` as the payload of a query on ``{p}/registrar/command`` and print the
state the registrar answers with (or its refusal, exit code 1).

Rotations on the command line are ``--quat W X Y Z``, ``--ypr YAW PITCH ROLL`` (degrees) or a
matrix file. Yaw, pitch and roll follow the simulated rig's convention (``fusionkit.sim.rig``),
in the main sensor's camera axes (+Y up, +Z forward, +X to the camera's left):
``R = Ry(yaw) · Rx(-pitch) · Rz(roll)``, so yaw 0 pitch 0 looks along +Z, yaw turns towards +X,
a positive pitch looks up and a positive roll turns about the viewing direction (right-handed).
"""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

import orjson

from fusionkit.cli_common import _run, _settings, _write
from fusionkit.mesh.config import add_common_arguments

if TYPE_CHECKING:
    from fusionkit.mesh.messages import RegistrationStateMsg

__all__ = [
    "add_registration_commands",
    "read_matrix_file",
    "registration_table",
    "rotation_from_ypr",
    "ypr_from_rotation",
]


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


def registration_table(state: RegistrationStateMsg) -> list[str]:
    """The lines ``fusionkit registration show`` prints for a RegistrationStateMsg."""
    head = (
        f"{state.service}/{state.instance}: main sensor {state.main_sensor or '(none yet)'}, "
        f"user mode {state.user_mode}" + (", FROZEN" if state.frozen else "")
    )
    rows: list[tuple[str, ...]] = [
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


#: The error payload of the reply Zenoh gives a query that timed out.
ZENOH_TIMEOUT = "Timeout"


def _print_states(replies, what: str, as_json: bool) -> int:
    """Print each registrar's state (or its refusal); the exit code."""
    from fusionkit.mesh.messages import MessageError, RegistrationStateMsg

    shown = refused = 0
    for r in replies:
        if not r.ok and r.error == ZENOH_TIMEOUT:
            # Zenoh's own reply when the answer did not come in time: not the registrar's
            print(
                f"fusionkit registration {what}: no answer within the timeout; the command may "
                "still have been applied: see `fusionkit registration show` (--timeout to wait "
                "longer)",
                file=sys.stderr,
            )
            refused += 1
            continue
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
