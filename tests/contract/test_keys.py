"""The key space contract: every key of the mesh, built, validated and parsed back."""

from __future__ import annotations

import dataclasses
import inspect

import pytest
import zenoh

from fusionkit.mesh import keys, messages
from fusionkit.mesh.keys import KEY_TABLE, KeyRow, KeySpace, validate_id

KS = KeySpace()

#: builder name -> (its id arguments, the key it builds with every argument "*").
BUILDERS: dict[str, tuple[tuple[str, ...], str]] = {
    "sensor_bodies": (("sensor",), "fusionkit/sensors/*/bodies"),
    "sensor_info": (("sensor",), "fusionkit/sensors/*/info"),
    "sensor_rated": (("sensor",), "fusionkit/sensors/*/rated"),
    "sensor_markers": (("sensor",), "fusionkit/sensors/*/markers"),
    "sensor_images": (("sensor",), "fusionkit/sensors/*/images"),
    "truth_world": ((), "fusionkit/truth/world"),
    "markers_mask": ((), "fusionkit/markers/mask"),
    "markers_debug": (("sensor",), "fusionkit/markers/debug/*"),
    "clock": ((), "fusionkit/clock"),
    "stats": (("service", "instance"), "fusionkit/stats/*/*"),
    "alive": (("service", "instance"), "fusionkit/alive/*/*"),
    "registration": (("sensor",), "fusionkit/registration/*"),
    "registrar_state": ((), "fusionkit/registrar/state"),
    "registrar_command": ((), "fusionkit/registrar/command"),
    "fused_frame": ((), "fusionkit/fused/frame"),
    "fused_user": (("user",), "fusionkit/fused/users/*"),
    "fuser_candidate": (("epoch", "instance"), "fusionkit/fuser/candidates/*/*"),
    "fused_markers": ((), "fusionkit/fused/markers"),
    "fused_rigid": (("name",), "fusionkit/fused/rigid/*"),
    "rigid_command": ((), "fusionkit/rigid/command"),
    "rigid_definitions": ((), "fusionkit/rigid/definitions"),
    "model_active": ((), "fusionkit/models/error/active"),
    "model_status": ((), "fusionkit/models/error/status"),
    "model_swap": ((), "fusionkit/models/error/swap"),
    "model_upload": ((), "fusionkit/models/error/upload"),
    "config": (("service",), "fusionkit/config/*"),
}
SENSOR_BUILDERS = (
    "sensor_bodies",
    "sensor_info",
    "sensor_rated",
    "sensor_markers",
    "sensor_images",
)
VALID_IDS = ("k1", "kinect-2", "Sensor_3.a", "0", "a" * 64, "A.b-c_d")
BAD_IDS = (
    "",
    "a/b",
    "**",
    "*x",
    "$*",
    "a#",
    "a?b",
    "-lead",
    "_lead",
    ".hidden",
    "a" * 65,
    "a b",
    "é",
    "k1\n",
    None,
    3,
    b"k1",
)


def _build(ks: KeySpace, name: str, value: str) -> str:
    args, _ = BUILDERS[name]
    return getattr(ks, name)(**dict.fromkeys(args, value))


def test_every_public_builder_is_covered() -> None:
    public = {
        n
        for n, f in inspect.getmembers(KeySpace, inspect.isfunction)
        if not n.startswith("_") and n not in {"sensor_of", "service_instance_of"}
    }
    # error_model(leaf) is the generic form of the four model_* keys (``*``: all of them)
    assert public == set(BUILDERS) | {"error_model"}


@pytest.mark.parametrize("name", sorted(BUILDERS))
def test_defaults_are_wildcards_and_valid_key_expressions(name: str) -> None:
    args, expected = BUILDERS[name]
    key = getattr(KS, name)()
    assert key == expected
    assert key == _build(KS, name, "*")
    assert str(zenoh.KeyExpr(key)) == key  # valid and already canonical


@pytest.mark.parametrize("name", sorted(n for n, (a, _) in BUILDERS.items() if a))
@pytest.mark.parametrize("value", VALID_IDS)
def test_concrete_keys_are_valid_and_matched_by_the_wildcard(name: str, value: str) -> None:
    key = _build(KS, name, value)
    ke = zenoh.KeyExpr(key)
    assert str(ke) == key
    assert "*" not in key
    wildcard = zenoh.KeyExpr(getattr(KS, name)())
    assert wildcard.intersects(ke)
    assert wildcard.includes(ke)
    # a different id at that place gives a different, non-intersecting key
    other = zenoh.KeyExpr(_build(KS, name, "zz-other"))
    assert not other.intersects(ke)


def test_concrete_keys_have_the_ids_in_place() -> None:
    assert KS.sensor_bodies("k1") == "fusionkit/sensors/k1/bodies"
    assert KS.sensor_info("k1") == "fusionkit/sensors/k1/info"
    assert KS.stats("kinect-capture", "host1") == "fusionkit/stats/kinect-capture/host1"
    assert KS.alive("mesh-clock", "a.1") == "fusionkit/alive/mesh-clock/a.1"
    assert KS.alive("mesh-clock") == "fusionkit/alive/mesh-clock/*"
    assert KS.stats(instance="i1") == "fusionkit/stats/*/i1"
    assert KS.fused_user("u7") == "fusionkit/fused/users/u7"
    assert KS.error_model("joint_head.onnx") == "fusionkit/models/error/joint_head.onnx"
    assert KS.config("fuser") == "fusionkit/config/fuser"
    assert KS.registration("k2") == "fusionkit/registration/k2"
    assert KeySpace("lab2/fk").registrar_state() == "lab2/fk/registrar/state"
    assert KeySpace("lab2/fk").registrar_command() == "lab2/fk/registrar/command"


@pytest.mark.parametrize("name", sorted(n for n, (a, _) in BUILDERS.items() if a))
@pytest.mark.parametrize("bad", BAD_IDS, ids=repr)
def test_bad_ids_are_refused_naming_the_argument(name: str, bad: object) -> None:
    args, _ = BUILDERS[name]
    for arg in args:
        kwargs = dict.fromkeys(args, "ok1")
        kwargs[arg] = bad
        with pytest.raises(ValueError) as err:
            getattr(KS, name)(**kwargs)
        assert not isinstance(err.value, KeyError)
        assert str(err.value).startswith(f"{arg}: ")
        assert repr(bad) in str(err.value)


@pytest.mark.parametrize("prefix", ["fusionkit", "lab2/fusionkit", "a", "x.y-z_1/b/c"])
def test_valid_prefixes(prefix: str) -> None:
    ks = KeySpace(prefix)
    assert ks.sensor_bodies("k1") == f"{prefix}/sensors/k1/bodies"
    for name in BUILDERS:
        key = _build(ks, name, "k1")
        assert str(zenoh.KeyExpr(key)) == key
        assert key.startswith(prefix + "/")
    assert ks.sensor_of(ks.sensor_info("k9")) == "k9"
    assert ks.service_instance_of(ks.alive("s", "i")) == ("s", "i")


@pytest.mark.parametrize("prefix", ["", "/fk", "fk/", "a//b", "*", "a/*", "**", "a b", "a#", 7])
def test_bad_prefixes_are_refused(prefix: object) -> None:
    with pytest.raises(ValueError, match=r"^prefix: ") as err:
        KeySpace(prefix)  # type: ignore[arg-type]
    assert repr(prefix) in str(err.value)


def test_keyspace_is_frozen() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        KS.prefix = "other"  # type: ignore[misc]


@pytest.mark.parametrize("name", SENSOR_BUILDERS)
@pytest.mark.parametrize("sensor", VALID_IDS)
def test_sensor_of_round_trips(name: str, sensor: str) -> None:
    assert KS.sensor_of(getattr(KS, name)(sensor)) == sensor


def test_sensor_of_takes_any_sensor_subkey() -> None:
    assert KS.sensor_of("fusionkit/sensors/k1/some/deeper/key") == "k1"


@pytest.mark.parametrize(
    "key",
    [
        "fusionkit/sensors/k1",  # no sub-key
        "fusionkit/sensors/k1/",  # empty chunk
        "fusionkit/sensors//bodies",
        "fusionkit/sensors/*/bodies",  # a wildcard is not a sensor
        "fusionkit/sensors/a b/bodies",
        "other/sensors/k1/bodies",
        "fusionkitx/sensors/k1/bodies",
        "fusionkit/stats/k1/bodies",
        "fusionkit/registration/k1",
        "",
    ],
)
def test_sensor_of_refuses_other_keys(key: str) -> None:
    with pytest.raises(ValueError, match=r"^key: ") as err:
        KS.sensor_of(key)
    assert repr(key) in str(err.value)


def test_sensor_of_refuses_non_strings() -> None:
    with pytest.raises(ValueError, match=r"^key: expected a str"):
        KS.sensor_of(zenoh)  # type: ignore[arg-type]


@pytest.mark.parametrize("builder", ["alive", "stats"])
@pytest.mark.parametrize(("service", "instance"), [("kinect-capture", "h1"), ("mesh-clock", "0")])
def test_service_instance_of_round_trips(builder: str, service: str, instance: str) -> None:
    key = getattr(KS, builder)(service, instance)
    assert KS.service_instance_of(key) == (service, instance)


@pytest.mark.parametrize(
    "key",
    [
        "fusionkit/alive/svc",
        "fusionkit/alive/svc/i/extra",
        "fusionkit/stats/*/i",
        "fusionkit/stats/svc/*",
        "fusionkit/alive/svc/",
        "fusionkit/sensors/svc/i",
        "other/alive/svc/i",
        "fusionkit/alivex/svc/i",
    ],
)
def test_service_instance_of_refuses_other_keys(key: str) -> None:
    with pytest.raises(ValueError, match=r"^key: ") as err:
        KS.service_instance_of(key)
    assert repr(key) in str(err.value)


@pytest.mark.parametrize("prefix", ["fusionkit", "lab2/fusionkit", "a.b"])
def test_module_level_parsers_take_any_prefix(prefix: str) -> None:
    ks = KeySpace(prefix)
    for name in SENSOR_BUILDERS:
        assert keys.sensor_of(getattr(ks, name)("kinect-3")) == "kinect-3"
    assert keys.sensor_of(f"{prefix}/sensors/k1/a/b") == "k1"
    assert keys.service_instance_of(ks.alive("fuser", "i-1")) == ("fuser", "i-1")
    assert keys.service_instance_of(ks.stats("fuser", "i-1")) == ("fuser", "i-1")


@pytest.mark.parametrize(
    "key",
    [
        "sensors/k1/bodies",  # no prefix
        "fusionkit/sensors/k1",
        "fusionkit/sensors/*/bodies",
        "fusionkit/sensors/k1/",
        "fu*/sensors/k1/bodies",
        "fusionkit/alive/s/i",
        "",
        5,
    ],
    ids=repr,
)
def test_module_level_sensor_of_refuses_other_keys(key: object) -> None:
    with pytest.raises(ValueError, match=r"^key: "):
        keys.sensor_of(key)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "key",
    [
        "alive/s/i",  # no prefix
        "fusionkit/alive/s",
        "fusionkit/alive/s/i/x",
        "fusionkit/alive/*/i",
        "fusionkit/stats/s/**",
        "fusionkit/sensors/s/i",
        "f#/alive/s/i",
        None,
    ],
    ids=repr,
)
def test_module_level_service_instance_of_refuses_other_keys(key: object) -> None:
    with pytest.raises(ValueError, match=r"^key: "):
        keys.service_instance_of(key)  # type: ignore[arg-type]


def test_parsers_respect_the_prefix() -> None:
    ks = KeySpace("lab2/fusionkit")
    with pytest.raises(ValueError):
        ks.sensor_of(KS.sensor_bodies("k1"))
    with pytest.raises(ValueError):
        KS.sensor_of(ks.sensor_bodies("k1"))
    with pytest.raises(ValueError):
        ks.service_instance_of(KS.alive("s", "i"))


@pytest.mark.parametrize("value", VALID_IDS)
def test_validate_id_returns_valid_ids(value: str) -> None:
    assert validate_id("sensor", value) == value


@pytest.mark.parametrize("bad", [*BAD_IDS, "*"], ids=repr)
def test_validate_id_refuses_naming_the_kind_and_value(bad: object) -> None:
    with pytest.raises(ValueError, match=r"^instance: invalid id ") as err:
        validate_id("instance", bad)  # type: ignore[arg-type]
    assert repr(bad) in str(err.value)


def test_key_table_matches_the_builders() -> None:
    """Each row's template, filled with the prefix and "*", is what one builder returns."""
    built = {spec[1] for spec in BUILDERS.values()}
    from_table = {row.template.format(p="fusionkit", **_placeholders(row)) for row in KEY_TABLE}
    assert from_table == built
    assert len(KEY_TABLE) == len(BUILDERS)
    for row in KEY_TABLE:
        assert isinstance(row, KeyRow)
        template, message, publisher, consumers = row  # a plain 4-tuple too
        assert template.startswith("{p}/")
        assert publisher and isinstance(consumers, tuple) and all(consumers)


def test_key_table_names_real_messages() -> None:
    named = {row.message for row in KEY_TABLE if row.message is not None}
    assert named == {cls.__name__ for cls in messages.MESSAGE_TYPES.values()}
    by_template = {row.template: row.message for row in KEY_TABLE}
    assert by_template["{p}/sensors/{sensor}/bodies"] == "BodyFrameMsg"
    assert by_template["{p}/sensors/{sensor}/info"] == "SensorInfoMsg"
    assert by_template["{p}/truth/world"] == "TruthFrameMsg"
    assert by_template["{p}/clock"] == "ClockReplyMsg"
    assert by_template["{p}/stats/{service}/{instance}"] == "ServiceStatsMsg"
    assert by_template["{p}/alive/{service}/{instance}"] is None
    assert by_template["{p}/registration/{sensor}"] == "RegistrationMsg"
    assert by_template["{p}/registrar/state"] == "RegistrationStateMsg"
    assert by_template["{p}/registrar/command"] == "RegistrationCommandMsg"
    publishers = {row.template: row.publisher for row in KEY_TABLE}
    for template in ("{p}/registration/{sensor}", "{p}/registrar/state", "{p}/registrar/command"):
        assert publishers[template] == "registrar"


def _placeholders(row: KeyRow) -> dict[str, str]:
    names = ("sensor", "service", "instance", "user", "leaf", "name", "epoch")
    return {n: "*" for n in names if "{" + n + "}" in row.template}
