"""The fuser's user-id reservation (services/fuser/identity.py): a restart never hands out an
id an earlier run may have published; a file no fuser wrote is moved aside, not trusted."""

import logging

import orjson
import pytest

from fusionkit_services.fuser.identity import ID_BLOCK, MAX_USER_ID, UserIdReservation, ids_file

LOG = logging.getLogger("test-fuser-identity")


def _saved(path) -> int:
    return orjson.loads(path.read_bytes())["reserved_until"]


def test_a_run_reserves_a_block_before_its_first_id_and_the_next_run_begins_past_it(tmp_path):
    path = tmp_path / "fuser-a.ids.json"
    first = UserIdReservation.start(path, LOG)
    assert first.first_id == 1 and _saved(path) == 1 + ID_BLOCK
    first.cover(ID_BLOCK)  # still inside the block: nothing written
    assert _saved(path) == 1 + ID_BLOCK
    first.cover(1 + ID_BLOCK)  # the next id is the first unreserved one: a new block
    assert _saved(path) == 1 + 2 * ID_BLOCK
    second = UserIdReservation.start(path, LOG)
    assert second.first_id == 1 + 2 * ID_BLOCK  # past every id the first run could hand out
    assert _saved(path) == 1 + 3 * ID_BLOCK


@pytest.mark.parametrize(
    ("content", "named"),
    [
        (b"{not json", "not JSON"),
        (b"[1, 2]", '"reserved_until"'),
        (b'{"reserved_until": "7"}', "reserved_until: expected an int"),
        (b'{"reserved_until": true}', "reserved_until: expected an int"),
        (b'{"reserved_until": 0}', "reserved_until: expected an int"),
        (orjson.dumps({"reserved_until": MAX_USER_ID + 1}), "reserved_until: expected an int"),
        (b" " * 5000, "over 4096"),
    ],
)
def test_a_file_no_fuser_wrote_is_moved_aside_and_named(tmp_path, caplog, content, named):
    path = tmp_path / "fuser-a.ids.json"
    path.write_bytes(content)
    with caplog.at_level(logging.ERROR, LOG.name):
        res = UserIdReservation.start(path, LOG)
    assert res.first_id == 1 and _saved(path) == 1 + ID_BLOCK
    assert (tmp_path / "fuser-a.ids.json.refused").read_bytes() == content  # kept, not lost
    assert named in caplog.text and str(path) in caplog.text
    UserIdReservation.start(path, LOG)  # a second refusal never replaces the first one
    path.write_bytes(content)
    UserIdReservation.start(path, LOG)
    assert (tmp_path / "fuser-a.ids.json.refused-2").read_bytes() == content


def test_a_save_cut_short_by_a_kill_leaves_nothing_behind(tmp_path):
    path = tmp_path / "fuser-a.ids.json"
    (tmp_path / ".fuser-a.ids.json.x1y2.tmp").write_bytes(b'{"reserved_')
    UserIdReservation.start(path, LOG)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fuser-a.ids.json"]


def test_an_unwritable_folder_is_said_and_the_ids_still_go_out(tmp_path, caplog):
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    with caplog.at_level(logging.ERROR, LOG.name):
        res = UserIdReservation.start(blocked / "fuser-a.ids.json", LOG)
    assert res.first_id == 1 and "not saved" in caplog.text


def test_the_file_is_named_by_the_instance_in_the_state_folder(monkeypatch, tmp_path):
    monkeypatch.setenv("FUSIONKIT_STATE_DIR", str(tmp_path))
    assert ids_file("main") == tmp_path / "fuser-main.ids.json"
    with pytest.raises(ValueError, match="instance"):
        ids_file("../x")
