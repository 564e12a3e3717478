"""Marker fusion and rigid bodies against the simulator's truth, through the services' cores.

:func:`rigid_study` runs the marker rig (:class:`fusionkit.sim.marker_rig.MarkerRigSim`: the
default rig, two people carrying the three props, shiny spots, a reflective strip) and, as the
services do, the marker core on every sensor frame (:func:`fusionkit.markers.detect.
detect_markers`, with the mask learned from the empty room as in
:mod:`.marker_detection`), the marker fusion (:class:`fusionkit.markers.fusion.MarkerFuser`,
fed in arrival order, fused at 30 Hz ticks minus the fuser's delay) and the rigid bodies
(:class:`fusionkit.markers.rigid.RigidBodyTracker` with the props defined as they are built).

Simplifications, said: sensors are placed by their **true** extrinsics (marker registration is
measured apart, docs/registration.md) and frames carry their true capture time (the mesh
clock's own error is measured apart, docs/clock.md); every frame arrives 6 ms after capture.

Scored against the truth (120 Hz, interpolated linearly to each fused time; world = kinect-0's
camera frame): each fused marker's distance to the nearest true prop marker (a fused marker
farther than ``match_m`` from every one is a phantom, counted); the same for the markers fused
from one sensor alone (each sensor's own run); each body's position (the centroid of its true
markers) and orientation error; identification: per body and fused frame where at least three
of its true markers have a fused marker near them, whether the body is reported with each of
its definition markers on the fused marker of that very marker; a swap is a body reported
with a marker of another body; mislabelled, with its own markers in the wrong places.

    python -m fusionkit.evaluation.rigid_study --seed 0 --duration 10
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass

import numpy as np

from fusionkit.evaluation.registration import true_sensor2main
from fusionkit.geometry import quat_to_matrix, rotation_angle_deg
from fusionkit.markers.detect import detect_markers
from fusionkit.markers.fusion import MarkerFuser, MarkerFusionSettings
from fusionkit.markers.mask import MaskLearner, keep_image
from fusionkit.markers.rigid import RigidBodyDefinition, RigidBodyTracker
from fusionkit.sim.marker_rig import MarkerChunk, MarkerRigSim, default_scene
from fusionkit.sim.rig import default_rig

__all__ = [
    "Detection",
    "PropTruth",
    "empty_room_masks",
    "fuse_detections",
    "interpolate_truth",
    "rigid_study",
]

#: Arrival latency of a candidate frame after its capture (ns).
_LATENCY_NS = 6_000_000


@dataclass(frozen=True)
class Detection:
    """One sensor frame's candidates: true capture time (ns), positions (M, 3) camera m,
    errors_cm (M,)."""

    sensor_id: str
    t_ns: int
    positions: np.ndarray
    errors_cm: np.ndarray


def empty_room_masks(spec, n_people: int, seed: int, frames: int) -> dict:
    """Each sensor's automatic mask, learned from ``frames`` renders of the empty room."""
    empty = MarkerRigSim(spec, default_scene(n_people, seed))
    keeps = {}
    for i, s in enumerate(spec.sensors):
        learner = MaskLearner((s.intrinsics.height, s.intrinsics.width))
        w2c = empty.imagers[i].world2cam
        st = empty.static[i]
        refl = np.column_stack([st[:, :3] @ w2c.rotation.T + w2c.translation, st[:, 3]])
        for _ in range(frames):
            learner.add(empty.imagers[i].render(refl)[0])
        keeps[s.sensor_id] = keep_image(learner.hits.shape, learned=learner.mask())
    return keeps


def _simulate(seed: int, duration_s: float, n_sensors: int, n_people: int, mask_frames: int):
    """(spec, detections in arrival order, truth: t_ns (N,), markers (N, M, 3) world,
    marker_prop (M,), prop rotations (N, B, 3, 3))."""
    spec = default_rig(n_sensors, n_people, seed=seed)
    keeps = empty_room_masks(spec, n_people, seed, mask_frames) if mask_frames else {}
    sim = MarkerRigSim(spec, default_scene(n_people, seed))
    dets: list[Detection] = []
    truth = PropTruth()
    for chunk, _done in sim.walk(duration_s):
        truth.add(chunk)
        for s in spec.sensors:
            for frame in chunk.frames[s.sensor_id]:
                ir, depth = frame.images()
                c = detect_markers(ir, depth, s.intrinsics, keep=keeps.get(s.sensor_id))
                dets.append(Detection(s.sensor_id, frame.t_true_ns, c.positions, c.errors_cm))
    dets.sort(key=lambda d: d.t_ns)
    return spec, dets, *truth.arrays()


class PropTruth:
    """The props' truth gathered chunk by chunk (:meth:`add`), as arrays (:meth:`arrays`)."""

    def __init__(self) -> None:
        self._t: list[np.ndarray] = []
        self._X: list[np.ndarray] = []
        self._R: list[np.ndarray] = []
        self._owner: np.ndarray | None = None

    def add(self, chunk: MarkerChunk) -> None:
        self._t.append(chunk.truth_t_ns)
        self._X.append(chunk.markers_world)
        self._R.append(chunk.prop_rotation)
        self._owner = chunk.marker_prop

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """t_ns (N,), markers (N, M, 3) world, marker_prop (M,), prop rotations (N, B, 3, 3)."""
        if self._owner is None:
            raise ValueError("no chunk was added: the run was empty")
        return (
            np.concatenate(self._t),
            np.concatenate(self._X),
            self._owner,
            np.concatenate(self._R),
        )


def interpolate_truth(t_truth: np.ndarray, values: np.ndarray, t: int) -> np.ndarray:
    """values (N, ...) linearly interpolated to t (ns), clamped to the ends."""
    k = int(np.searchsorted(t_truth, t))
    if k <= 0:
        return values[0]
    if k >= len(t_truth):
        return values[-1]
    a = (t - t_truth[k - 1]) / (t_truth[k] - t_truth[k - 1])
    return (1 - a) * values[k - 1] + a * values[k]


def fuse_detections(spec, dets, sensors, settings, rate_hz, delay_s, start_ns, end_ns):
    """Fuse the detections of ``sensors``: [(fused time, FusedMarkers)]."""
    fuser = MarkerFuser(settings)
    main = spec.sensors[0].sensor_id
    for s in sensors:
        fuser.set_registration(s, true_sensor2main(spec, s, main))
    period = int(1e9 / rate_hz)
    out = []
    i = 0
    for tick in range(start_ns, end_ns, period):
        while i < len(dets) and dets[i].t_ns + _LATENCY_NS <= tick:
            d = dets[i]
            if d.sensor_id in sensors:
                fuser.add_frame(d.sensor_id, d.t_ns, d.positions, d.errors_cm)
            i += 1
        t = tick - int(delay_s * 1e9)
        out.append((t, fuser.fuse(t)))
    return out


def rigid_study(
    seed: int = 0,
    duration_s: float = 10.0,
    n_sensors: int = 4,
    n_people: int = 2,
    mask_frames: int = 10,
    rate_hz: float = 30.0,
    delay_s: float = 0.035,
    threshold_m: float = 0.015,
    match_m: float = 0.05,
    settings: MarkerFusionSettings | None = None,
) -> dict:
    """Run the study (see the module docstring); returns the report as a JSON-ready dict."""
    settings = settings or MarkerFusionSettings()
    spec, dets, t_truth, X_world, owner, R_prop = _simulate(
        seed, duration_s, n_sensors, n_people, mask_frames
    )
    main = spec.sensors[0]
    w2m = main.cam2world.inverse()  # world -> kinect-0's camera (the fused world)
    X_main = X_world @ w2m.rotation.T + w2m.translation
    props = default_scene(n_people, seed).props
    defs = [RigidBodyDefinition(p.name, np.array(p.markers)) for p in props]
    start = int(t_truth[0]) + 1_000_000_000  # the filters settle for a second
    end = int(t_truth[-1])
    sensors = [s.sensor_id for s in spec.sensors]

    def marker_errors(run) -> tuple[list[float], int]:
        errs, phantoms = [], 0
        for t, fused in run:
            truth = interpolate_truth(t_truth, X_main, t)
            for x in fused.positions:
                d = float(np.linalg.norm(truth - x, axis=1).min())
                if d <= match_m:
                    errs.append(d)
                else:
                    phantoms += 1
        return errs, phantoms

    fused_run = fuse_detections(spec, dets, sensors, settings, rate_hz, delay_s, start, end)
    fused_err, phantoms = marker_errors(fused_run)
    single, single_n = {}, {}
    for s in sensors:
        e, _ = marker_errors(
            fuse_detections(spec, dets, [s], settings, rate_hz, delay_s, start, end)
        )
        single[s] = round(float(np.mean(e)) * 100, 3) if e else None
        single_n[s] = len(e)
    tracker = RigidBodyTracker(defs, threshold_m)
    pos_err: dict[str, list[float]] = {b.name: [] for b in defs}
    ang_err: dict[str, list[float]] = {b.name: [] for b in defs}
    eligible = {b.name: 0 for b in defs}
    right = {b.name: 0 for b in defs}
    mislabelled = {b.name: 0 for b in defs}
    swaps = 0
    for t, fused in fused_run:
        truth = interpolate_truth(t_truth, X_main, t)
        # which true marker each fused marker is (within match_m), -1 none
        who = np.full(len(fused), -1)
        for k, x in enumerate(fused.positions):
            d = np.linalg.norm(truth - x, axis=1)
            if d.min() <= match_m:
                who[k] = int(np.argmin(d))
        row = {int(i): k for k, i in enumerate(fused.ids)}
        poses = {p.name: p for p in tracker.solve(fused.ids, fused.positions, fused.errors_cm)}
        Rt = interpolate_truth(t_truth, R_prop, t)
        for b_i, b in enumerate(defs):
            mine = np.flatnonzero(owner == b_i)
            seen = int(np.isin(who, mine).sum())
            p = poses.get(b.name)
            # (definition marker, the true marker its fused marker is) of the markers used
            pairs = (
                []
                if p is None
                else [(m, int(who[row[int(i)]])) for m, i in enumerate(p.marker_ids) if i >= 0]
            )
            if any(w >= 0 and owner[w] != b_i for _, w in pairs):
                swaps += 1
            elif any(w != mine[m] for m, w in pairs):
                mislabelled[b.name] += 1
            if seen >= 3:
                eligible[b.name] += 1
                # right: the body, each of its markers the fused marker of that very marker
                right[b.name] += p is not None and all(w == mine[m] for m, w in pairs)
            if p is None:
                continue
            pos_err[b.name].append(float(np.linalg.norm(p.position - truth[mine].mean(0))))
            # the body's true rotation in the fused world: world -> main after prop -> world
            # (nearest rotation of the interpolated matrix via its quaternion is not needed
            # at 120 Hz: the interpolated matrix is within 1e-3 of a rotation)
            R_true = w2m.rotation @ Rt[b_i]
            U, _, Vt = np.linalg.svd(R_true)
            ang_err[b.name].append(rotation_angle_deg(quat_to_matrix(p.orientation), U @ Vt))
    all_pos = [x for v in pos_err.values() for x in v]
    all_ang = [x for v in ang_err.values() for x in v]
    n_elig = sum(eligible.values())
    best_single = min(v for v in single.values() if v is not None) if single else None
    return {
        "seed": seed,
        "duration_s": duration_s,
        "sensors": n_sensors,
        "people": n_people,
        "simplifications": "true extrinsics, true capture times, 6 ms arrival latency",
        "markers": {
            "fused_mean_cm": round(float(np.mean(fused_err)) * 100, 3) if fused_err else None,
            "fused_median_cm": round(float(np.median(fused_err)) * 100, 3) if fused_err else None,
            "fused_phantoms": phantoms,
            "fused_count": len(fused_err),
            "single_mean_cm": single,
            "single_count": single_n,
            "best_single_mean_cm": best_single,
            "frames": len(fused_run),
        },
        "rigid": {
            "position_mean_cm": round(float(np.mean(all_pos)) * 100, 3) if all_pos else None,
            "orientation_mean_deg": round(float(np.mean(all_ang)), 3) if all_ang else None,
            "identification_rate": round(sum(right.values()) / n_elig, 4) if n_elig else None,
            "swaps": swaps,
            "per_body": {
                b.name: {
                    "frames_found": len(pos_err[b.name]),
                    "frames_with_3_seen": eligible[b.name],
                    "frames_mislabelled": mislabelled[b.name],
                    "identification_rate": round(right[b.name] / eligible[b.name], 4)
                    if eligible[b.name]
                    else None,
                    "position_mean_cm": round(float(np.mean(pos_err[b.name])) * 100, 3)
                    if pos_err[b.name]
                    else None,
                    "orientation_mean_deg": round(float(np.mean(ang_err[b.name])), 3)
                    if ang_err[b.name]
                    else None,
                }
                for b in defs
            },
        },
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fusionkit.evaluation.rigid_study")
    ap.add_argument("--seed", type=int, nargs="+", default=[0])
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--json", help="write the reports here (a list, one per seed)")
    args = ap.parse_args(argv)
    reports = [rigid_study(seed, args.duration) for seed in args.seed]
    for r in reports:
        print(json.dumps(r, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(reports, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
