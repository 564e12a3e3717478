"""MeshSettings validation and their translation to a Zenoh config."""

from __future__ import annotations

import asyncio
import json
import re
import socket

import pytest
import zenoh

from fusionkit.mesh.session import (
    LOOPBACK_SEED,
    MeshConfigError,
    MeshSettings,
    close_session,
    open_session,
    zenoh_config,
)
from tests.integration.meshutil import free_port


def _get(cfg: zenoh.Config, key: str):
    return json.loads(cfg.get_json(key))


def test_explicit_fields_reach_the_zenoh_config():
    cfg = zenoh_config(
        MeshSettings(
            mode="client",
            listen=["tcp/127.0.0.1:0"],  # lists are accepted
            connect=(LOOPBACK_SEED,),
            multicast=False,
            gossip=False,
        )
    )
    assert _get(cfg, "mode") == "client"
    assert _get(cfg, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    assert _get(cfg, "connect/endpoints") == [LOOPBACK_SEED]
    assert _get(cfg, "scouting/multicast/enabled") is False
    assert _get(cfg, "scouting/gossip/enabled") is False
    assert _get(cfg, "scouting/gossip/multihop") in (None, False)


def test_empty_endpoint_lists_keep_the_zenoh_defaults():
    cfg = zenoh_config(MeshSettings())
    assert _get(cfg, "mode") == "peer"
    assert _get(cfg, "listen/endpoints") == json.loads(zenoh.Config().get_json("listen/endpoints"))
    assert _get(cfg, "connect/endpoints") == []
    assert _get(cfg, "scouting/multicast/enabled") is True


def test_listen_and_connect_are_stored_as_tuples():
    s = MeshSettings(listen=["tcp/127.0.0.1:0"], connect=[])
    assert s.listen == ("tcp/127.0.0.1:0",) and s.connect == ()
    assert hash(s) == hash(MeshSettings(listen=("tcp/127.0.0.1:0",)))


def test_a_config_file_is_the_base_and_explicit_fields_win(tmp_path):
    path = tmp_path / "zenoh.json5"
    path.write_text(
        """{ // JSON5: comments and unquoted keys
          mode: "client",
          listen: { endpoints: ["tcp/127.0.0.1:1"] },
          connect: { endpoints: ["tcp/127.0.0.1:2"] },
          transport: { link: { tx: { lease: 2000 } } },
        }"""
    )
    cfg = zenoh_config(
        MeshSettings(config_file=str(path), listen=("tcp/127.0.0.1:3",), multicast=False)
    )
    assert _get(cfg, "transport/link/tx/lease") == 2000  # from the file
    assert _get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:2"]  # file kept: connect=()
    assert _get(cfg, "listen/endpoints") == ["tcp/127.0.0.1:3"]  # explicit wins
    assert _get(cfg, "mode") == "client"  # the file's mode stands: mode was not set
    assert _get(cfg, "scouting/multicast/enabled") is False  # explicit wins
    cfg = zenoh_config(MeshSettings(config_file=str(path), mode="peer"))
    assert _get(cfg, "mode") == "peer"


def test_without_a_file_unset_fields_take_the_defaults():
    cfg = zenoh_config(MeshSettings())
    assert _get(cfg, "mode") == "peer"
    assert _get(cfg, "scouting/multicast/enabled") is True
    assert _get(cfg, "scouting/gossip/enabled") is True
    # multi-hop: the links a partition broke are made again when it heals (docs/reliability.md)
    assert _get(cfg, "scouting/gossip/multihop") is True


@pytest.mark.integration
def test_a_session_opened_from_a_file_listens_where_the_settings_say(tmp_path):
    file_port, port = free_port(), free_port()
    path = tmp_path / "zenoh.json5"
    path.write_text(json.dumps({"listen": {"endpoints": [f"tcp/127.0.0.1:{file_port}"]}}))
    settings = MeshSettings(
        config_file=str(path), listen=(f"tcp/127.0.0.1:{port}",), multicast=False
    )

    async def main():
        session = await open_session(settings)
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=2.0):
                pass  # Zenoh accepts TCP connections on the explicit port
            with pytest.raises(OSError), socket.create_connection(("127.0.0.1", file_port), 0.5):
                pass  # and not on the file's port
        finally:
            await close_session(session)

    asyncio.run(main())


def test_a_missing_config_file_is_named(tmp_path):
    missing = tmp_path / "nope.json5"
    with pytest.raises(MeshConfigError, match=re.escape(f"'{missing}' does not exist")):
        zenoh_config(MeshSettings(config_file=str(missing)))


def test_an_unparsable_config_file_is_named_with_what_zenoh_said(tmp_path):
    path = tmp_path / "broken.json5"
    path.write_text("{ mode: 'peer', listen: { endpoints: [")
    with pytest.raises(MeshConfigError) as info:
        zenoh_config(MeshSettings(config_file=str(path)))
    message = str(info.value)
    assert f"Zenoh could not load '{path}'" in message
    assert "expected array, boolean, null, number, object, or string" in message
    assert ".cargo" not in message  # Rust source locations are stripped


def test_an_unknown_key_in_a_config_file_is_reported(tmp_path):
    path = tmp_path / "typo.json5"
    path.write_text('{ modee: "peer" }')
    with pytest.raises(MeshConfigError, match=r"typo\.json5.*unknown field `modee`"):
        zenoh_config(MeshSettings(config_file=str(path)))


def test_an_unsupported_config_file_type_is_reported(tmp_path):
    path = tmp_path / "zenoh.txt"
    path.write_text('{ mode: "peer" }')
    with pytest.raises(MeshConfigError, match=r"zenoh\.txt.*Unsupported file type"):
        zenoh_config(MeshSettings(config_file=str(path)))


def test_a_bad_mode_is_named():
    with pytest.raises(MeshConfigError, match=r"mode: 'broker' is not one of peer, client, router"):
        MeshSettings(mode="broker")


@pytest.mark.parametrize(
    ("field", "endpoint", "complaint"),
    [
        ("listen", "127.0.0.1:7447", "not of the form <protocol>/<address>"),
        ("listen", "tpc/127.0.0.1:7447", "unknown protocol 'tpc'"),
        ("connect", "tcp/127.0.0.1", "needs host:port"),
        ("connect", "tcp/127.0.0.1:70000", "port 70000 outside 0..65535"),
        ("connect", "udp/:7447", "needs host:port"),
        ("connect", "tcp/", "has no address"),
        ("listen", "tls/registrar:port", "needs host:port"),
    ],
)
def test_a_bad_endpoint_is_named_with_an_example(field, endpoint, complaint):
    with pytest.raises(MeshConfigError) as info:
        MeshSettings(**{field: ("tcp/127.0.0.1:0", endpoint)})
    message = str(info.value)
    assert message.startswith(f"{field}[1]: ")
    assert repr(endpoint) in message
    assert complaint in message
    assert "tcp/192.168.1.10:7447" in message


@pytest.mark.parametrize(
    "endpoint",
    [
        LOOPBACK_SEED,
        "tcp/0.0.0.0:0",
        "tcp/[::1]:7447",
        "tcp/registrar:7447#iface=eth0",
        "tcp/127.0.0.1:7447?prio=6-7;rel=0",
        "udp/224.0.0.224:7446",
        "tls/registrar:7447",
        "quic/10.0.0.2:7447",
        "ws/127.0.0.1:8080",
        "unixsock-stream//tmp/fusionkit.sock",
    ],
)
def test_good_endpoints_are_accepted_by_us_and_by_zenoh(endpoint):
    cfg = zenoh_config(MeshSettings(listen=(endpoint,)))
    assert _get(cfg, "listen/endpoints") == [endpoint]


def test_a_single_string_instead_of_a_sequence_is_refused():
    with pytest.raises(MeshConfigError, match=r"listen: expected a sequence of endpoints"):
        MeshSettings(listen=LOOPBACK_SEED)


@pytest.mark.parametrize("prefix", ["", "fusion kit", "fusionkit/*", "a/**", "/fk", "fk/", "a//b"])
def test_a_bad_prefix_is_named(prefix):
    with pytest.raises(MeshConfigError, match=re.escape(f"prefix: {prefix!r} is not a key prefix")):
        MeshSettings(prefix=prefix)


@pytest.mark.parametrize("prefix", ["fusionkit", "site-a/fusionkit", "lab_2.v1"])
def test_good_prefixes_are_accepted(prefix):
    assert MeshSettings(prefix=prefix).prefix == prefix


def test_multicast_must_be_a_bool():
    with pytest.raises(MeshConfigError, match=r"multicast: expected true/false, got 'no'"):
        MeshSettings(multicast="no")
