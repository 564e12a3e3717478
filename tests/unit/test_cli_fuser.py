"""``fusionkit fuser config``'s local parts (no mesh), and the fuser service's configuration and
converters. Against a running fuser: tests/integration/test_fuser.py."""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import orjson
import pytest

from fusionkit.cli import build_parser
from fusionkit.cli_mesh import fuser_config_lines, parse_assignments
from fusionkit.frames import Body, BodyFrame
from fusionkit.fusion.fuser import FusedFrame, FusedUser, FuserSettings
from fusionkit.fusion.settings import APPROACHES, BONE_ANCHORS, DATA_MODELS
from fusionkit.geometry import RigidTransform
from fusionkit.mesh.config import ConfigError, load_config
from fusionkit.mesh.messages import (
    FUSION_APPROACHES,
    FUSION_DATA_MODELS,
    Diversity,
    FusedFrameMsg,
    FuserConfigMsg,
    ModelRef,
    RatedFrameMsg,
    RegistrationMsg,
)
from fusionkit.skeleton import JOINT_COUNT
from fusionkit_services.fuser.service import (
    FuserConfig,
    add_arguments,
    build,
    frame_arrays,
    registration_transform,
    to_message,
)

# -- the command line -------------------------------------------------------------------------


def test_assignments_are_json_values_or_strings_with_dotted_nesting():
    assert parse_assignments(None) == {}
    assert parse_assignments(
        [
            "rate_hz=60",
            "approach=best",
            "filters.kalman_output=false",
            "filters.max_speed_m_s=8.5",
            "depth_bias_m=[0.03, 0.02, 0.01]",
            "sensor_timeout_s=null",
            "data_model= joint ",
            'approach="weighted"',
        ]
    ) == {
        "rate_hz": 60,
        "approach": "weighted",  # the later one wins
        "filters": {"kalman_output": False, "max_speed_m_s": 8.5},
        "depth_bias_m": [0.03, 0.02, 0.01],
        "sensor_timeout_s": None,
        "data_model": "joint",
    }
    # what goes on the wire is exactly that
    msg = FuserConfigMsg(parse_assignments(["rate_hz=60", "filters.unmirror=true"]))
    assert orjson.loads(msg.encode())["settings"] == {"rate_hz": 60, "filters": {"unmirror": True}}


@pytest.mark.parametrize(
    ("items", "message"),
    [
        (["rate_hz"], "expected KEY=VALUE"),
        (["=60"], "expected KEY=VALUE"),
        (["filters.=1"], "is not a setting name"),
        ([".x=1"], "is not a setting name"),
        (["filters=1", "filters.unmirror=true"], "as a value and an object"),
        (["filters.unmirror=true", "filters=1"], "as an object and a value"),
    ],
)
def test_bad_assignments_are_refused_naming_the_item(items, message):
    with pytest.raises(ValueError, match=message) as err:
        parse_assignments(items)
    assert str(err.value).startswith("--set ")


def test_the_fuser_config_command_parses():
    args = build_parser().parse_args(
        ["fuser", "config", "--set", "rate_hz=60", "--set", "approach=best", "--json"]
    )
    assert (args.command, args.fuser_command) == ("fuser", "config")
    assert args.set == ["rate_hz=60", "approach=best"] and args.json and args.timeout == 5.0
    args = build_parser().parse_args(["fuser", "config", "--connect", "tcp/10.0.0.5:7447"])
    assert args.set is None and not args.json and args.connect == ["tcp/10.0.0.5:7447"]
    with pytest.raises(SystemExit):
        build_parser().parse_args(["fuser"])  # a sub-command is required


def test_the_settings_table_flattens_the_filters():
    lines = fuser_config_lines(FuserSettings().to_dict())
    rows = dict(line.split(None, 1) for line in lines)
    assert rows["rate_hz"] == "30.0" and rows["filters.kalman_output"] == "true"
    assert rows["depth_bias_m"] == "[0.025,0.02,0.015]"
    assert rows["approach"] == orjson.dumps(FuserSettings().approach).decode()
    col = max(len(k) for k in rows) + 2  # the values are aligned
    assert all(line[col - 2 : col] == "  " and line[col] != " " for line in lines)
    assert fuser_config_lines({}) == []


# -- the service's configuration --------------------------------------------------------------


def test_the_wire_names_the_cores_approaches_and_data_models():
    assert FUSION_APPROACHES == APPROACHES and FUSION_DATA_MODELS == DATA_MODELS


def test_a_config_that_sets_nothing_is_the_cores_defaults():
    assert FuserConfig().settings() == FuserSettings()
    assert FuserConfig().clock and FuserConfig().sensor_filter == "*"


def test_config_from_a_file_with_nested_filters_then_env_then_flags(tmp_path):
    f = tmp_path / "fuser.json"
    f.write_text('{"rate_hz": 60, "approach": "best", "filters": {"kalman_output": false}}')
    cfg = load_config(
        FuserConfig,
        file=f,
        env={"FUSIONKIT_DELAY_S": "0.05", "FUSIONKIT_RATE_HZ": "90"},
        flags={"rate_hz": 120.0, "clock": False},
    )
    s = cfg.settings()
    assert (s.rate_hz, s.delay_s, s.approach) == (120.0, 0.05, "best")
    assert not s.filters.kalman_output and s.filters.unmirror
    assert not cfg.clock
    cfg = load_config(FuserConfig, env={"FUSIONKIT_FILTERS": '{"unmirror": false}'})
    assert not cfg.settings().filters.unmirror


@pytest.mark.parametrize(
    ("kw", "env", "message"),
    [
        ({"rate_hz": 0.5}, {}, "rate_hz"),
        ({"rate_hz": 300.0}, {}, "rate_hz"),
        ({"approach": "mean"}, {}, "approach"),
        ({"data_model": "skeleton"}, {}, "data_model"),
        ({"delay_s": -0.1}, {}, "delay_s"),
        ({"sensor_filter": "a b"}, {}, "sensor_filter"),
        ({"clock_period_s": 0.0}, {}, "clock_period_s"),
        ({}, {"FUSIONKIT_FILTERS": '{"kalman": true}'}, "filters: unknown field 'kalman'"),
        ({}, {"FUSIONKIT_FILTERS": "kalman_output=false"}, "FUSIONKIT_FILTERS"),
        ({}, {"FUSIONKIT_FILTERS": "[1, 2]"}, "FUSIONKIT_FILTERS"),
        ({}, {"FUSIONKIT_FILTERS": '{"max_speed_m_s": 0}'}, "filters.max_speed_m_s"),
        ({}, {"FUSIONKIT_RATE_HZ": "fast"}, "FUSIONKIT_RATE_HZ"),
    ],
)
def test_a_bad_config_is_refused_naming_the_field(kw, env, message):
    with pytest.raises(ConfigError, match=message):
        load_config(FuserConfig, env=env, flags=kw)


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(list(argv))


def test_filter_flags_add_to_the_files_filters(tmp_path, monkeypatch):
    for var in ("FUSIONKIT_FILTERS", "FUSIONKIT_RATE_HZ"):
        monkeypatch.delenv(var, raising=False)
    f = tmp_path / "fuser.json"
    f.write_text('{"filters": {"unmirror": false, "kalman_output": true}}')
    args = _args(
        "--config", str(f), "--no-kalman-output", "--kalman-input", "--max-speed-m-s", "7",
        "--rate", "120", "--no-clock", "--sensors", "kinect-1",
    )  # fmt: skip
    cfg = build(args).keywords["cfg"]
    assert cfg.filters == {
        "unmirror": False,
        "kalman_output": False,
        "kalman_input": True,
        "max_speed_m_s": 7.0,
    }
    s = cfg.settings()
    assert (s.rate_hz, cfg.clock, cfg.sensor_filter) == (120.0, False, "kinect-1")
    assert not s.filters.unmirror and s.filters.kalman_input and s.filters.max_speed_m_s == 7.0
    with pytest.raises(ConfigError, match="filters.max_speed_m_s"):
        build(_args("--max-speed-m-s", "1000"))
    assert build(_args()).keywords["cfg"] == FuserConfig()


def test_every_core_setting_is_a_file_key_an_environment_variable_and_a_flag(tmp_path):
    """Derived from FuserSettings: a setting added to the core needs no edit in the service."""
    enums = (APPROACHES, DATA_MODELS, BONE_ANCHORS)

    def other(v):  # a valid value other than the default
        if isinstance(v, str):
            return next(x for x in next(e for e in enums if v in e) if x != v)
        if isinstance(v, int):  # an integer setting takes integers
            return v // 2 if v else 1
        return v * 0.5 if v else 0.01

    d = FuserSettings()
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    flags = {a.dest: a.option_strings[0] for a in parser._actions if a.option_strings}
    for f in dataclasses.fields(FuserSettings):
        if f.name == "filters":
            continue
        default = getattr(d, f.name)
        if isinstance(default, tuple):
            value, text = tuple(v / 2 for v in default), ",".join(str(v / 2) for v in default)
        else:
            value = other(default)
            text = str(value)
        assert f.name in flags, f"no flag for {f.name}"
        by_flag = build(parser.parse_args([flags[f.name], text])).keywords["cfg"].settings()
        by_env = load_config(FuserConfig, env={f"FUSIONKIT_{f.name.upper()}": text}).settings()
        cfg_file = tmp_path / f"{f.name}.json"
        cfg_file.write_text(orjson.dumps({f.name: value}).decode())
        by_file = load_config(FuserConfig, file=cfg_file).settings()
        for s in (by_flag, by_env, by_file):
            assert getattr(s, f.name) == value, f.name


def test_the_flags_keep_their_names():
    args = _args(
        "--rate", "60", "--delay", "0.05", "--data-model", "joint", "--approach", "best",
        "--sensor-timeout", "1", "--max-extrapolation", "0.2", "--user-timeout", "2",
        "--match-threshold", "0.2", "--clock-period", "5",
    )  # fmt: skip
    cfg = build(args).keywords["cfg"]
    s = cfg.settings()
    assert (s.rate_hz, s.delay_s, s.data_model, s.approach) == (60.0, 0.05, "joint", "best")
    assert (s.sensor_timeout_s, s.max_extrapolation_s, s.user_timeout_s) == (1.0, 0.2, 2.0)
    assert s.match_threshold_m == 0.2 and cfg.clock_period_s == 5.0


# -- the converters ---------------------------------------------------------------------------


def _registration(sensor: str, status: str, main: str = "kinect-0") -> RegistrationMsg:
    T = None if status == "unregistered" else RigidTransform.from_quat(
        (1.0, 0.0, 0.0, 0.0), (1.0, 2.0, 3.0), sensor, main
    )  # fmt: skip
    return RegistrationMsg(
        sensor, main, status, T, "skeleton", (), None, 0, Diversity((0, 0, 0), 0, True),
        False, 1, None,
    )  # fmt: skip


def test_only_registered_sensors_and_the_main_one_get_a_transform():
    T = registration_transform(_registration("kinect-1", "registered"))
    assert T is not None and np.allclose(T.translation, [1, 2, 3])
    for status in ("converging", "stale", "unregistered"):
        assert registration_transform(_registration("kinect-1", status)) is None, status
    main = registration_transform(_registration("kinect-0", "converging"))
    assert main is not None and np.allclose(main.matrix, np.eye(4))


def test_frame_arrays_keep_the_sdks_64_bit_tracking_ids():
    q = np.tile([1.0, 0.0, 0.0, 0.0], (JOINT_COUNT, 1))
    b = [
        Body(i, np.full((JOINT_COUNT, 3), 1.5), np.full(JOINT_COUNT, 2), q) for i in (2**64 - 1, 7)
    ]
    msg = RatedFrameMsg(
        BodyFrame("k1", 0, 5, tuple(b)),
        np.full((2, JOINT_COUNT), 3.0),
        ModelRef("m", "1", "ab" * 8),
    )
    ids, P, S, Q, E = frame_arrays(msg)
    assert ids.dtype == np.int64 and ids.tolist() == [-1, 7]  # distinct and stable
    assert P.shape == (2, 25, 3) and S.dtype == np.int8 and Q.shape == (2, 25, 4)
    assert E.shape == (2, 25)
    empty = frame_arrays(dataclass_replace(msg))
    assert [a.shape[0] for a in empty] == [0] * 5
    assert empty[1].shape == (0, 25, 3) and empty[3].shape == (0, 25, 4)


def dataclass_replace(msg: RatedFrameMsg) -> RatedFrameMsg:
    return dataclasses.replace(
        msg, frame=dataclasses.replace(msg.frame, bodies=()), errors_cm=np.zeros((0, JOINT_COUNT))
    )


def test_the_cores_frame_becomes_the_wire_frame_with_unknown_joints_null():
    P = np.full((JOINT_COUNT, 3), 0.5)
    P[21] = np.nan  # a joint nobody saw
    E = np.full(JOINT_COUNT, 4.0)
    E[21] = np.nan
    user = FusedUser(
        4, P, np.tile([1.0, 0, 0, 0], (JOINT_COUNT, 1)), E, np.full(JOINT_COUNT, 2), ("a", "b")
    )
    frame = FusedFrame(1_000, 9, (user,), ("a", "b"), True)
    settings = FuserSettings().updated({"rate_hz": 60, "delay_s": 0.05})
    msg, users = to_message(frame, settings, 51_000_000)
    d = orjson.loads(msg.encode())
    assert (d["t_ns"], d["seq"], d["t_published_ns"], d["delay_ns"], d["rate_hz"]) == (
        1_000,
        9,
        51_000_000,
        50_000_000,
        60.0,
    )
    assert d["registered"] and d["sensors"] == ["a", "b"]
    assert d["users"][0]["positions"][21] is None and d["users"][0]["errors_cm"][21] is None
    (u,) = users
    assert (u.user_id, u.t_ns, u.seq) == (4, 1_000, 9)
    assert FusedFrameMsg.decode(msg.encode()).users[0].sensors == ("a", "b")


class _Ctx:
    """What FuserService uses of a ServiceContext, without a mesh."""

    def __init__(self):
        import logging

        from fusionkit.mesh.keys import KeySpace
        from fusionkit.mesh.stats import ServiceStats

        self.keys, self.stats, self.instance = KeySpace(), ServiceStats("fuser", "t"), "t"
        self.log = logging.getLogger("fuser-test")

    def publisher(self, key):
        return None

    def on_close(self, close):
        pass


def test_a_frame_the_core_refuses_is_counted_and_dropped():
    from fusionkit_services.fuser.service import FuserService

    svc = FuserService(_Ctx(), FuserConfig(), lambda: 0)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (JOINT_COUNT, 1))
    body = Body(1, np.full((JOINT_COUNT, 3), 1.5), np.full(JOINT_COUNT, 2), q)
    ref = ModelRef("m", "1", "ab" * 8)
    good = RatedFrameMsg(BodyFrame("k1", 0, 5, (body,)), np.full((1, JOINT_COUNT), 3.0), ref)
    errors = np.full((1, JOINT_COUNT), 3.0)
    errors[0, 4] = np.nan  # what the wire would never let through: the core's own check
    bad = RatedFrameMsg(BodyFrame("k1", 1, 6, (body,)), errors, ref)
    short = RatedFrameMsg(BodyFrame("k1", 2, 7, (body,)), np.full((1, 24), 3.0), ref)
    assert svc.add(good) and not svc.add(bad) and not svc.add(short)
    c = svc.ctx.stats.counters()
    assert (c["frames_in"], c["frames_refused"]) == (1, 2)
