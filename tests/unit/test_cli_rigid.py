"""``fusionkit rigid define``: which markers a body is defined from (cli_rigid.markers_to_define)
and how the definitions print; the command itself runs against a fuser in
tests/integration/test_fuser_rigid.py."""

from __future__ import annotations

import numpy as np
import pytest

from fusionkit.cli import build_parser
from fusionkit.cli_rigid import definition_lines, markers_to_define
from fusionkit.mesh.messages import RigidDefinition, RigidDefinitionsMsg

THR = 0.015
BODY = np.array([[0.0, 0.0, 2.0], [0.12, 0.0, 2.0], [0.0, 0.2, 2.05], [0.05, 0.07, 2.3]])


def frames(rng, n=30, noise=0.002, drift=0.0, ids=(4, 5, 6, 7, 9)):
    """n fused frames of the body (ids 4-7) and one more marker (9), shuffled per frame."""
    out = []
    for k in range(n):
        X = np.vstack([BODY + [drift * k / n, 0, 0], [[1.0, 1.0, 3.0]]])
        X = X + rng.normal(0, noise, X.shape)
        order = rng.permutation(len(X))
        out.append((np.array(ids)[order], X[order]))
    return out


def test_every_free_marker_seen_all_the_time_is_taken_at_its_mean():
    rng = np.random.default_rng(0)
    ids, mean = markers_to_define(frames(rng), held={9}, threshold_m=THR)
    assert ids.tolist() == [4, 5, 6, 7]
    assert np.abs(mean - BODY).max() < 0.003


def test_asked_ids_are_taken_and_a_missing_one_is_named():
    rng = np.random.default_rng(1)
    fr = frames(rng)
    ids, _ = markers_to_define(fr, held=(), threshold_m=THR, ids=[5, 6, 7])
    assert ids.tolist() == [5, 6, 7]

    def without_6(f):
        return f[0][f[0] != 6], f[1][f[0] != 6]

    # missing from 3 of 30 frames (a late sensor frame): still seen, at its mean elsewhere
    for k in (3, 11, 20):
        fr[k] = without_6(fr[k])
    ids, mean = markers_to_define(fr, held=(), threshold_m=THR, ids=[5, 6, 7])
    assert ids.tolist() == [5, 6, 7] and np.abs(mean - BODY[1:]).max() < 0.003
    # from 4 of 30: below 90 %, named with how often it was seen
    fr[25] = without_6(fr[25])
    with pytest.raises(ValueError, match=r"markers \[6\] were not seen in 90% of the 30 frames"):
        markers_to_define(fr, held=(), threshold_m=THR, ids=[5, 6, 7])


def test_a_body_that_moved_is_refused():
    rng = np.random.default_rng(2)
    with pytest.raises(ValueError, match="hold the body still"):
        markers_to_define(frames(rng, drift=0.05), held={9}, threshold_m=THR)


def test_too_few_markers_and_no_frames_are_refused():
    rng = np.random.default_rng(3)
    with pytest.raises(ValueError, match="at least 3 markers .* there were 2"):
        markers_to_define(frames(rng), held={4, 5, 9}, threshold_m=THR)
    with pytest.raises(ValueError, match="no fused markers arrived"):
        markers_to_define([], held=(), threshold_m=THR)


def test_definitions_print_with_their_connections():
    msg = RigidDefinitionsMsg(THR, (RigidDefinition("wand", BODY[:3]),))
    lines = definition_lines(msg)
    assert lines[0] == "matching threshold 1.5 cm; 1 bodies"
    assert lines[1].startswith("wand: 3 markers; connections (cm) 12.0 20.6 23.9")
    assert len(lines) == 5


def test_the_commands_parse():
    p = build_parser()
    a = p.parse_args(["rigid", "define", "wand", "--ids", "1,2,3", "--seconds", "2"])
    assert (a.name, a.ids, a.seconds) == ("wand", "1,2,3", 2.0)
    assert p.parse_args(["rigid", "remove", "wand"]).name == "wand"
    assert p.parse_args(["rigid", "list", "--json"]).json
