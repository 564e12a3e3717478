"""``fusionkit registration``'s local parts (no mesh): the rotation conventions, matrix files,
the ``set`` flags, the table, and the registrar service's configuration and message converter.
The commands against a live registrar: tests/integration/test_registrar.py."""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
import pytest

from fusionkit.cli import build_parser
from fusionkit.cli_mesh import (
    _transform_from_args,
    read_matrix_file,
    registration_table,
    rotation_from_ypr,
    ypr_from_rotation,
)
from fusionkit.geometry import RigidTransform
from fusionkit.mesh.config import ConfigError, load_config
from fusionkit.mesh.messages import Diversity, RegistrationMsg, RegistrationStateMsg
from fusionkit.registration.registrar import Registrar, RegistrarSettings
from fusionkit.sim.rig import default_rig
from fusionkit_services.registrar.service import (
    RegistrarConfig,
    default_state_file,
    to_message,
)


def test_ypr_is_the_rigs_yaw_and_pitch_convention():
    """rotation_from_ypr(yaw, pitch, 0) is the simulated sensor's cam2world rotation."""
    for s in default_rig(seed=1).sensors:
        R = rotation_from_ypr(s.yaw_deg, s.pitch_deg, 0.0)
        np.testing.assert_allclose(R, s.cam2world.rotation, atol=1e-9)


@pytest.mark.parametrize("ypr", [(0, 0, 0), (90, -5, 2), (-170, 30, -45), (12.5, 0, 179)])
def test_ypr_round_trips(ypr):
    back = ypr_from_rotation(rotation_from_ypr(*ypr))
    np.testing.assert_allclose(back, ypr, atol=1e-9)


def test_matrix_files_as_text_json_and_rotation_only(tmp_path):
    R = rotation_from_ypr(30, 10, 0)
    t = np.array([1.0, -0.5, 2.0])
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, t
    text = tmp_path / "m.txt"
    text.write_text("# sensor2main\n" + "\n".join(" ".join(f"{v:.4f}" for v in row) for row in M))
    R1, t1 = read_matrix_file(str(text))  # 4 decimals: projected on the nearest rotation
    np.testing.assert_allclose(R1, R, atol=1e-4)
    np.testing.assert_allclose(t1, t)
    assert abs(np.linalg.det(R1) - 1) < 1e-12
    js = tmp_path / "m.json"
    js.write_text(str(M[:3].tolist()))  # 3x4 [R | t]
    R2, t2 = read_matrix_file(str(js))
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(t2, t)
    rot = tmp_path / "r.csv"
    rot.write_text("\n".join(",".join(map(str, row)) for row in R))
    R3, t3 = read_matrix_file(str(rot))
    assert t3 is None
    np.testing.assert_allclose(R3, R, atol=1e-12)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("1 0 0\n0 1 0\n", "expected a 4x4, 3x4 or 3x3"),
        ("1 0 0\n0 1 0\n0 0 -1\n", "not a rotation"),
        ("2 0 0\n0 1 0\n0 0 1\n", "not a rotation"),
        ("1 0 0 0\n0 1 0 0\n0 0 1 0\n1 0 0 1\n", "last row"),
        ("a b c\n", "not a matrix of numbers"),
    ],
)
def test_bad_matrix_files_are_refused_with_the_reason(tmp_path, content, message):
    f = tmp_path / "m.txt"
    f.write_text(content)
    with pytest.raises(ValueError, match=message):
        read_matrix_file(str(f))


def _set_args(*argv: str) -> argparse.Namespace:
    return build_parser().parse_args(["registration", "set", "kinect-1", *argv])


def test_set_flags_build_the_transform():
    T = _transform_from_args(_set_args("--translation", "1", "2", "3", "--ypr", "90", "0", "0"))
    assert (T.source, T.target) == ("kinect-1", "main")
    np.testing.assert_allclose(T.apply([0, 0, 1]), [2, 2, 3], atol=1e-12)  # +Z turned to +X
    T = _transform_from_args(_set_args("--translation", "-1", "0", "0", "--quat", *"1000"))
    np.testing.assert_allclose(T.matrix[:3, 3], [-1, 0, 0])


def test_set_flags_refuse_what_is_missing_or_wrong(tmp_path):
    with pytest.raises(ValueError, match="--translation"):
        _transform_from_args(_set_args("--ypr", "0", "0", "0"))
    with pytest.raises(ValueError, match="--quat"):
        _transform_from_args(_set_args("--translation", *"000", "--quat", *"0000"))
    f = tmp_path / "m.txt"
    f.write_text("1 0 0 1\n0 1 0 0\n0 0 1 0\n")
    with pytest.raises(ValueError, match="already holds a translation"):
        _transform_from_args(_set_args("--translation", "0", "0", "0", "--matrix-file", str(f)))
    with pytest.raises(SystemExit):  # two rotations: argparse refuses (exit 2)
        _set_args("--quat", "1", "0", "0", "0", "--ypr", "0", "0", "0")


def test_the_registration_subcommands_can_be_extended():
    """`add_mesh_commands` returns the registration sub-commands (for `registration eval`)."""
    from fusionkit.cli_mesh import add_mesh_commands

    parser = argparse.ArgumentParser()
    reg = add_mesh_commands(parser.add_subparsers(dest="command"))
    reg.add_parser("eval")
    assert parser.parse_args(["registration", "eval"]).registration_command == "eval"


def _registrar_with_a_manual_sensor() -> Registrar:
    r = Registrar(RegistrarSettings(main_sensor="kinect-0"))
    empty = np.zeros((0, 25, 3))
    for s in ("kinect-0", "kinect-1", "kinect-2"):
        r.add_frame(s, 1, np.zeros(0), empty, np.zeros((0, 25)), np.zeros((0, 25)))
    T = RigidTransform(rotation_from_ypr(90, -5, 2), [3, 0.1, 3], "x", "main")
    r.set_transform("kinect-1", T, 2)
    return r


def test_the_converter_gives_valid_messages_for_every_core_registration():
    r = _registrar_with_a_manual_sensor()
    msgs = {s: to_message(reg) for s, reg in r.registrations().items()}
    for m in msgs.values():
        back = RegistrationMsg.decode(m.encode())
        assert replace(back, transform=None) == replace(m, transform=None)
        if m.transform is not None:
            np.testing.assert_allclose(back.transform.matrix, m.transform.matrix, atol=1e-6)
    main = msgs["kinect-0"]
    assert (main.transform.source, main.transform.target) == ("kinect-0", "kinect-0")
    k1 = msgs["kinect-1"]
    assert (k1.status, k1.source, k1.frozen) == ("registered", "manual", True)
    assert (k1.transform.source, k1.transform.target) == ("kinect-1", "kinect-0")
    assert all(isinstance(m.diversity, Diversity) for m in msgs.values())  # the wire's
    # a registration that lost its transform but not its status is published as unregistered
    lost = replace(r.registration("kinect-2"), status="stale", transform=None)
    m = to_message(lost)
    assert m.status == "unregistered" and m.notes[0].startswith("stale")
    m.encode()


def test_the_table_shows_every_sensor_and_the_notes():
    r = _registrar_with_a_manual_sensor()
    state = RegistrationStateMsg(
        main_sensor="kinect-0",
        user_mode="single",
        frozen=False,
        sensors=tuple(to_message(reg) for reg in r.registrations().values()),
        t_ns=3,
        service="registrar",
        instance="t",
    )
    lines = registration_table(state)
    assert lines[0] == "registrar/t: main sensor kinect-0, user mode single"
    assert lines[1].split()[:5] == ["SENSOR", "STATUS", "SOURCE", "FROZEN", "PATH"]
    k1 = next(ln.split() for ln in lines if ln.startswith("kinect-1"))
    assert k1[:5] == ["kinect-1", "registered", "manual", "yes", "kinect-1>kinect-0"]
    assert k1[5:11] == ["90.0", "-5.0", "2.0", "3.000", "0.100", "3.000"]
    assert lines[-2] == "notes:" and lines[-1].startswith("  kinect-1: set by hand")


def test_default_state_file_order():
    assert default_state_file({"FUSIONKIT_STATE_DIR": "/s", "XDG_STATE_HOME": "/x"}).as_posix() == (
        "/s/registration.json"
    )
    assert default_state_file({"XDG_STATE_HOME": "/x"}).as_posix() == (
        "/x/fusionkit/registration.json"
    )
    home = default_state_file({})
    assert home.parts[-4:] == (".local", "state", "fusionkit", "registration.json")


def test_registrar_config_from_env_and_flags(tmp_path):
    env = {"FUSIONKIT_MAIN_SENSOR": "kinect-2", "FUSIONKIT_SOLVE_INTERVAL_S": "0.5"}
    cfg = load_config(RegistrarConfig, env=env, flags={"user_mode": "pose"})
    assert (cfg.main_sensor, cfg.solve_interval_s, cfg.user_mode) == ("kinect-2", 0.5, "pose")
    assert cfg.settings().main_sensor == "kinect-2"
    assert cfg.state_path() == default_state_file()
    cfg = RegistrarConfig(state_file=str(tmp_path / "r.json"))
    assert cfg.state_path() == tmp_path / "r.json"
    for flags, field in (
        ({"user_mode": "crowd"}, "user_mode"),
        ({"solve_interval_s": "0"}, "solve_interval_s"),
        ({"solve_interval_s": "nan"}, "solve_interval_s"),
        ({"main_sensor": "a/b"}, "main_sensor"),
    ):
        with pytest.raises(ConfigError, match=field):
            load_config(RegistrarConfig, flags=flags)
