"""The simulated props (fusionkit.sim.props) are laid out like real mocap props: markers well
apart, off a line, with distinct distances, 10-25 cm across; and they are valid rigid bodies."""

from __future__ import annotations

from itertools import combinations

import numpy as np
import pytest

from fusionkit.markers.rigid import RigidBodyDefinition, RigidBodyTracker, off_line_m
from fusionkit.sim.props import default_props

PROPS = default_props(2)


def _points(prop) -> np.ndarray:
    return np.asarray(prop.markers, dtype=float)


def test_the_props_are_valid_rigid_bodies_at_the_default_threshold():
    defs = [RigidBodyDefinition(p.name, _points(p)) for p in PROPS]
    RigidBodyTracker(defs, 0.015)  # distinct distances, off a line, no shared triangle
    assert [p.name for p in PROPS] == ["wand", "tool", "headset"]
    assert [len(p.markers) for p in PROPS] == [3, 4, 5]


@pytest.mark.parametrize("prop", PROPS, ids=lambda p: p.name)
def test_markers_are_apart_and_the_prop_is_10_to_25_cm_across(prop):
    P = _points(prop)
    d = [float(np.linalg.norm(P[i] - P[j])) for i, j in combinations(range(len(P)), 2)]
    assert min(d) >= 0.06, min(d)  # a blob apart in the image out to 4 m
    assert 0.10 <= max(d) <= 0.25, max(d)
    gaps = np.diff(sorted(d))
    assert gaps.min() >= 0.016, gaps.min()  # above the 1.5 cm matching threshold


@pytest.mark.parametrize("prop", PROPS, ids=lambda p: p.name)
def test_every_marker_set_that_must_give_an_orientation_is_off_a_line(prop):
    """All markers, and for n >= 4 any n - 1 (the pose is kept through one lost marker), lie
    at least 2 cm (rms) off their best line: the wand's roll is observable."""
    P = _points(prop)
    n = len(P)
    sets = [tuple(range(n))] + (list(combinations(range(n), n - 1)) if n >= 4 else [])
    assert min(off_line_m(P[list(s)]) for s in sets) >= 0.02
