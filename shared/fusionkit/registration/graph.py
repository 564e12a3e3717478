"""The transform graph: every sensor's transform to the main sensor along solved pairs.

Sensors are nodes, solved pairs edges weighing their RMS residual plus a hop penalty (an
unregistered pair costs 1 m more, so any registered path wins); Dijkstra from the main sensor
gives each sensor its cheapest path, and its transform is the edges composed along it, stopping
early at a sensor fixed by hand or frozen (chaining: a sensor that shares no space with the
main sensor is registered through its neighbours). With ``joint_refinement`` the chained
transforms of registered sensors are then refined over every registered pair at once.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from fusionkit.geometry import RigidTransform
from fusionkit.registration.solve import refine_jointly
from fusionkit.registration.state import (
    STALE_NOTE,
    PairState,
    RegistrarState,
    SensorRegistration,
)
from fusionkit.registration.status import (
    describe,
    differs,
    diversity_notes,
    hop_status,
    main_registration,
    path_status,
    with_stale_note,
)

__all__ = ["recompose", "edge_cost", "Refinement"]


def edge_cost(state: RegistrarState, pair: PairState) -> float:
    """A solved pair's weight in the graph (m)."""
    assert pair.solution is not None  # only solved pairs are edges
    cost = pair.solution.rms_m + state.settings.hop_penalty_m
    return cost if pair.registered else cost + 1.0  # any registered path beats these


@dataclass(frozen=True)
class Refinement:
    """One joint refinement: its inputs (``links`` by pair key, the same arrays; ``initial``
    sensor2main transforms; ``anchors`` held fixed) and its output ``refined``. A solve
    computes it off the owner's thread; :func:`recompose` reuses it when its own inputs are the
    same (refine_jointly is deterministic), else refines anew."""

    links: dict
    initial: dict
    anchors: frozenset
    refined: dict

    def fits(self, links: dict, initial: dict, anchors: set) -> bool:
        return (
            self.anchors == anchors
            and self.links.keys() == links.keys()
            and all(
                all(x is y for x, y in zip(links[k], v, strict=True)) for k, v in self.links.items()
            )
            and self.initial.keys() == initial.keys()
            and all(np.array_equal(initial[s].matrix, T.matrix) for s, T in self.initial.items())
        )


def recompose(
    state: RegistrarState,
    t_ns: int,
    hint: Refinement | None = None,
    record: list[Refinement] | None = None,
) -> list[str]:
    """Each sensor's registration along the cheapest path of solved pairs to the main sensor;
    the sensors whose published registration changed (stamped ``t_ns``, revision + 1).
    hint: a refinement computed earlier, used if it fits; record: gets the refinement done."""
    changed: list[str] = []
    names = state.sensors
    if state.main_sensor is None or state.main_sensor not in state.current:
        return changed
    index = {s: k for k, s in enumerate(names)}
    rows, cols, costs = [], [], []
    for pair in state.pairs.values():
        if pair.solution is None or pair.a not in index or pair.b not in index:
            continue
        c = edge_cost(state, pair)
        rows += [index[pair.a], index[pair.b]]
        cols += [index[pair.b], index[pair.a]]
        costs += [c, c]
    graph = csr_matrix((costs, (rows, cols)), shape=(len(names), len(names)))
    _, pred = dijkstra(graph, indices=index[state.main_sensor], return_predecessors=True)
    composed = {s: _compose(state, s, _path(state, s, names, index, pred)) for s in names}
    if state.settings.joint_refinement:
        composed = _refine(state, composed, hint, record)
    for s in names:
        new = composed[s]
        old = state.current[s]
        if differs(state.settings, old, new):
            new = replace(new, revision=old.revision + 1, t_updated_ns=t_ns)
            changed.append(s)
        else:
            new = replace(new, revision=old.revision, t_updated_ns=old.t_updated_ns)
            if old.transform is not None and new.transform is not None:
                new = replace(new, transform=old.transform)  # unpublished drift stays out
        state.current[s] = new
    return changed


def _refine(
    state: RegistrarState,
    composed: dict[str, SensorRegistration],
    hint: Refinement | None = None,
    record: list[Refinement] | None = None,
) -> dict[str, SensorRegistration]:
    """Refine the chained transforms of registered sensors over every registered pair."""
    by_key = {
        (p.a, p.b): p.link for p in state.pairs.values() if p.registered and p.link is not None
    }
    links = [(a, b, *link) for (a, b), link in by_key.items()]
    movable = {
        s
        for s, r in composed.items()
        if r.status == "registered"
        and r.source != "main"
        and s not in state.fixed
        and r.source in ("skeleton", "marker")
    }
    if not links or not movable:
        return composed
    anchors = {
        s
        for s, r in composed.items()
        if r.transform is not None
        and s not in movable
        and (s == state.main_sensor or s in state.fixed)
    }
    initial: dict[str, RigidTransform] = {}
    for s in movable | anchors:
        T = composed[s].transform
        assert T is not None  # registered sensors and anchors have a transform
        initial[s] = T
    if hint is not None and hint.fits(by_key, initial, anchors):
        refined = hint.refined
    else:
        refined = refine_jointly(links, initial, anchors)
    if record is not None:
        record.append(Refinement(by_key, initial, frozenset(anchors), refined))
    main = state.main_sensor
    assert main is not None  # recompose returns early without a main sensor
    out = dict(composed)
    for s in movable:
        out[s] = replace(composed[s], transform=replace(refined[s], source=s, target=main))
    return out


def _path(state: RegistrarState, s: str, names, index, pred) -> list[str]:
    """Sensor ids from ``s`` to the main sensor along Dijkstra's predecessors ([]: none)."""
    path, k = [s], index[s]
    while pred[k] >= 0:
        k = int(pred[k])
        path.append(names[k])
    return path if path[-1] == state.main_sensor else []


def _compose(state: RegistrarState, s: str, path: list[str]) -> SensorRegistration:
    main = state.main_sensor
    assert main is not None  # recompose returns early without a main sensor
    if s == main:
        return main_registration(s)
    if s in state.fixed:
        return replace(state.fixed[s], main_sensor=main)
    restored = state.restored.get(s)
    if not path:
        if restored is not None:
            return restored
        reg = describe(state, s)
        if any(p.stale for p in state.pairs.values() if s in (p.a, p.b)):
            reg = with_stale_note(reg)
        return reg
    # Walk from s towards the main sensor, stopping early at a fixed (manual/frozen) sensor.
    T = RigidTransform.identity(s, s)
    hops = list(zip(path[:-1], path[1:], strict=True))
    statuses, sources = [], []
    for here, there in hops:
        pair, here_is_source = state.pair(here, there)
        hop = pair.solution
        assert hop is not None  # a path runs along solved pairs only
        edge = hop.transform if here_is_source else hop.transform.inverse()
        T = replace(edge, source=here, target=there).compose(T)
        statuses.append(hop_status(pair))
        sources.append("marker" if pair.markers * 2 > hop.inliers else "skeleton")
        if there in state.fixed:
            anchor = state.fixed[there].transform
            assert anchor is not None  # fixed registrations always have a transform
            T = replace(anchor, source=there, target=main).compose(T)
            break
    first, _ = state.pair(path[0], path[1])
    sol = first.solution
    assert sol is not None
    status = path_status(statuses)
    if status == "converging" and restored is not None:
        return restored  # a restored registration stands until the data confirm a new one
    notes = diversity_notes(sol)
    if status == "stale":
        notes = (*notes, STALE_NOTE)
    return SensorRegistration(
        sensor_id=s,
        main_sensor=main,
        status=status,
        transform=replace(T, source=s, target=main),
        source=sources[0],
        path=tuple(path),
        rms_cm=round(sol.rms_m * 100, 3),
        samples=sol.inliers,
        diversity=sol.diversity,
        frozen=False,
        notes=notes,
    )
