"""``fusionkit eval markers``: markers and rigid bodies on the simulated marker rig, against the
truth, through the cores the services run (issue 13, item 7).

Two runs of the same rig (:func:`fusionkit.sim.rig.default_rig`: 4 sensors, 2 people, the
seed's clocks and motion), each rendered to IR and depth images
(:class:`fusionkit.sim.marker_rig.MarkerRigSim`) and put through marker-extract's core
(:func:`fusionkit.markers.detect.detect_markers`, with the automatic mask learned from the
empty room as the service's ``learn_mask_frames`` does):

1. **The props run** (``duration_s``): the three default props (a 3-marker wand, a 4-marker
   tool, a 5-marker headset) carried by the people, six shiny spots, a reflective shin strip,
   the facing sensors' emitters. Scored: per-sensor detection recall and precision after the
   mask and the single-sensor error against depth (:mod:`.marker_detection`); the marker fusion
   (:class:`fusionkit.markers.fusion.MarkerFuser`) of all sensors and of each sensor alone, as
   :mod:`.rigid_study` runs it (true extrinsics, true capture times: registration is scored in
   run 2); the rigid bodies (:class:`fusionkit.markers.rigid.RigidBodyTracker`): position,
   orientation, identification, swaps, jitter at rest.
2. **The registration run** (``registration_s``): the paper's "Extrinsic Registration" with
   one marker captured over time: a single 2 cm marker in the first person's right hand (the
   same strays), each sensor's candidates to the registrar core's marker input
   (``Registrar.add_markers``) as the registrar service feeds it: frames with exactly one
   candidate are used, frames with several refused and counted, empty ones counted. Beside it
   the same rig's skeletons registered by the same core (:func:`.registration.evaluate`).

Each sensor's registration is scored at the end of the run against the true extrinsics
(:func:`.registration.true_sensor2main`); the world of the fused markers is kinect-0's camera.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from fusionkit.evaluation.marker_detection import DetectionStudy, _score
from fusionkit.evaluation.registration import evaluate as evaluate_skeleton_registration
from fusionkit.evaluation.registration import transform_error, true_sensor2main
from fusionkit.evaluation.rigid_study import (
    Detection,
    PropTruth,
    empty_room_masks,
    fuse_detections,
    interpolate_truth,
)
from fusionkit.geometry import matrix_to_quat, quat_to_matrix, rotation_angle_deg
from fusionkit.markers.detect import detect_markers
from fusionkit.markers.fusion import MarkerFusionSettings
from fusionkit.markers.rigid import RigidBodyDefinition, RigidBodyTracker
from fusionkit.registration.registrar import Registrar, RegistrarSettings
from fusionkit.sim.marker_rig import MarkerRigSim, default_scene
from fusionkit.sim.props import PropSpec
from fusionkit.sim.rig import RigSpec, default_rig
from fusionkit.skeleton import JointType

__all__ = ["MarkersEvalSpec", "QUICK", "evaluate_markers", "DEPTH_BINS_M"]

#: Depth bins of the single-sensor error (m): 0.5-1.0, ..., 4.5-5.0.
DEPTH_BINS_M = tuple(0.5 + 0.5 * k for k in range(10))
#: A body is at rest while its true centroid moves slower than this (m/s) ...
REST_SPEED_M_S = 0.02
#: ... and it turns slower than this (deg/s), for at least REST_MIN_S.
REST_TURN_DEG_S = 5.0
REST_MIN_S = 0.5

Progress = Callable[[str, float], None]


@dataclass(frozen=True)
class MarkersEvalSpec:
    """What ``fusionkit eval markers`` runs.

    seed: the rig's seed (sensors, clocks, people, strays). duration_s: simulated seconds of
    the props run (the first ``settle_s`` are left out of the fusion and rigid scores).
    registration_s: simulated seconds of the one-marker registration run. min_samples: the
    registrar's samples before a pair is solved (None: the service's default; ``--quick``
    lowers it, a smoke check only). mask_frames: empty-room frames the mask learns from.
    """

    seed: int = 0
    duration_s: float = 10.0
    registration_s: float = 120.0
    n_sensors: int = 4
    n_people: int = 2
    mask_frames: int = 10
    settle_s: float = 1.0
    min_samples: int | None = None
    quick: bool = False

    def __post_init__(self) -> None:
        for name in ("duration_s", "registration_s"):
            if not np.isfinite(getattr(self, name)) or getattr(self, name) <= 0:
                raise ValueError(f"{name}: must be a positive number, got {getattr(self, name)}")
        if self.duration_s <= self.settle_s:
            raise ValueError(
                f"duration_s: must exceed the {self.settle_s:g} s the filters settle, "
                f"got {self.duration_s:g}"
            )
        if self.n_sensors < 2:
            raise ValueError(f"n_sensors: at least 2 to fuse and register, got {self.n_sensors}")
        if self.n_people < 1:
            raise ValueError(f"n_people: at least 1 carries the props, got {self.n_people}")
        if self.min_samples is not None and self.min_samples < 3:
            raise ValueError(f"min_samples: must be >= 3, got {self.min_samples}")


#: ``--quick``: 3 s of props, 8 s of registration with pairs solved from 5 samples (a smoke
#: check of every stage: its registration figures mean nothing).
QUICK = MarkersEvalSpec(duration_s=3.0, registration_s=8.0, min_samples=5, quick=True)


def evaluate_markers(spec: MarkersEvalSpec, model=None, progress: Progress | None = None) -> dict:
    """Run both runs (module docstring) and return the report, JSON-ready. model: the skeleton
    error model for the skeleton registration (default: the shipped one)."""
    if model is None:
        from fusionkit.errormodel.rating import load_default_model

        model = load_default_model()
    report_progress = progress or (lambda stage, fraction: None)
    # the share of the work each stage takes (images dominate): props, markers, skeletons
    total = spec.duration_s + spec.registration_s * 1.3

    def stage(name: str, start: float, weight: float):
        return lambda f: report_progress(name, (start + weight * min(f, 1.0)) / total)

    rig = default_rig(spec.n_sensors, spec.n_people, seed=spec.seed)
    report_progress("learning the masks", 0.0)
    keeps = (
        empty_room_masks(rig, spec.n_people, spec.seed, spec.mask_frames)
        if spec.mask_frames
        else {}
    )
    props = _props_run(rig, spec, keeps, stage("props: images -> markers", 0.0, spec.duration_s))
    start = spec.duration_s
    reg = _marker_registration(
        rig, spec, keeps, stage("marker registration", start, spec.registration_s)
    )
    start += spec.registration_s
    settings = _registrar_settings(rig, spec)
    skel_stage = stage("skeleton registration", start, 0.3 * spec.registration_s)
    skel = evaluate_skeleton_registration(
        rig,
        spec.registration_s,
        model,
        settings,
        progress=lambda done: skel_stage(done / spec.registration_s),
    ).to_json()
    report_progress("done", 1.0)
    return {
        "seed": spec.seed,
        "quick": spec.quick,
        "duration_s": spec.duration_s,
        "registration_s": spec.registration_s,
        "sensors": spec.n_sensors,
        "people": spec.n_people,
        "mask_frames": spec.mask_frames,
        "simplifications": "props run: true extrinsics and true capture times for the fusion "
        "(registration scored in its own run), 6 ms arrival latency; registrations scored at "
        "the end of their run",
        **props,
        "registration": {
            "registrar_min_samples": settings.min_samples,
            "marker": reg,
            "skeleton": {
                "worst_rotation_deg": skel["worst_rotation_error_deg"],
                "worst_translation_cm": skel["worst_translation_error_cm"],
                "seconds_to_registered": skel["seconds_to_registered"],
                "sensors": {
                    s: {
                        "rotation_deg": v["rotation_error_deg"],
                        "translation_cm": v["translation_error_cm"],
                        "status": v["status"],
                        "samples": v["samples"],
                    }
                    for s, v in skel["sensors"].items()
                },
            },
        },
    }


def _registrar_settings(rig: RigSpec, spec: MarkersEvalSpec) -> RegistrarSettings:
    main = rig.sensors[0].sensor_id
    if spec.min_samples is None:
        return RegistrarSettings(main_sensor=main)
    default = RegistrarSettings()
    return RegistrarSettings(
        main_sensor=main,
        min_samples=spec.min_samples,
        registered_samples=max(spec.min_samples, default.registered_samples // 10),
    )


# -- run 1: the props ------------------------------------------------------------------------


def _props_run(rig: RigSpec, spec: MarkersEvalSpec, keeps: dict, progress) -> dict:
    """Render, detect and score the props run: the detection, markers and rigid sections."""
    sim = MarkerRigSim(rig, default_scene(spec.n_people, spec.seed))
    studies = {s.sensor_id: DetectionStudy() for s in rig.sensors}
    dets: list[Detection] = []
    gathered = PropTruth()
    for chunk, done in sim.walk(spec.duration_s):
        gathered.add(chunk)
        for s in rig.sensors:
            sid = s.sensor_id
            cam, vis = chunk.markers_cam[sid], chunk.visible[sid]
            for k, frame in enumerate(chunk.frames[sid]):
                ir, depth = frame.images()
                found = detect_markers(ir, depth, s.intrinsics, keep=keeps.get(sid))
                _score(studies[sid], found, cam[k], vis[k] >= 0.5, 0.05)
                dets.append(Detection(sid, frame.t_true_ns, found.positions, found.errors_cm))
        progress(done / spec.duration_s)
    dets.sort(key=lambda d: d.t_ns)
    t_truth, X_world, owner, R_world = gathered.arrays()
    w2m = rig.sensors[0].cam2world.inverse()  # world -> kinect-0's camera (the fused world)
    X_main = X_world @ w2m.rotation.T + w2m.translation
    R_main = np.einsum("ij,nbjk->nbik", w2m.rotation, R_world)
    truth = _Truth(t_truth, X_main, R_main, owner)
    start, end = int(t_truth[0] + spec.settle_s * 1e9), int(t_truth[-1])
    settings = MarkerFusionSettings()
    sensors = [s.sensor_id for s in rig.sensors]

    def fuse(which: list[str]):
        return fuse_detections(rig, dets, which, settings, 30.0, 0.035, start, end)

    fused_run = fuse(sensors)
    fused = _marker_errors(fused_run, truth)
    single = {s: _marker_errors(fuse([s]), truth) for s in sensors}
    means = {s: _mean_cm(e.errors) for s, e in single.items()}
    known = {s: m for s, m in means.items() if m is not None}
    best = min(known, key=known.__getitem__) if known else None
    defs = [RigidBodyDefinition(p.name, np.array(p.markers)) for p in sim.scene.props]
    return {
        "detection": _detection_section(studies),
        "markers": {
            "fused_mean_cm": _mean_cm(fused.errors),
            "fused_median_cm": _mean_cm(fused.errors, np.median),
            "fused_count": len(fused.errors),
            "fused_phantoms": fused.phantoms,
            "best_single_sensor": best,
            "best_single_mean_cm": means[best] if best else None,
            # the fused error on the very (frame, marker) pairs the best sensor alone gave
            "fused_on_best_single_markers_cm": fused.mean_on(single[best]) if best else None,
            "single_mean_cm": means,
            "single_count": {s: len(e.errors) for s, e in single.items()},
            "frames": len(fused_run),
        },
        "rigid": _score_bodies(fused_run, truth, defs),
    }


def _mean_cm(errors_m, reduce=np.mean) -> float | None:
    return round(float(reduce(errors_m)) * 100, 3) if len(errors_m) else None


def _detection_section(studies: dict[str, DetectionStudy]) -> dict:
    """Recall and precision after the mask, all sensors and per sensor; the single-sensor
    error (cm) and the error model's prediction against depth, binned by DEPTH_BINS_M."""
    visible = sum(s.visible for s in studies.values())
    found = sum(s.found for s in studies.values())
    fp = sum(s.false_positives for s in studies.values())
    e = np.concatenate([np.asarray(s.errors_m) for s in studies.values()]) * 100
    z = np.concatenate([np.asarray(s.z_m) for s in studies.values()])
    pred = np.concatenate([np.asarray(s.predicted_cm) for s in studies.values()])
    bins = []
    for lo, hi in zip(DEPTH_BINS_M[:-1], DEPTH_BINS_M[1:], strict=True):
        sel = (z >= lo) & (z < hi)
        if sel.any():
            bins.append(
                {
                    "depth_m": [lo, hi],
                    "count": int(sel.sum()),
                    "mean_cm": round(float(e[sel].mean()), 3),
                    "p95_cm": round(float(np.percentile(e[sel], 95)), 3),
                    "predicted_mean_cm": round(float(pred[sel].mean()), 3),
                }
            )
    return {
        "recall": round(found / visible, 4) if visible else None,
        "precision": round(found / (found + fp), 4) if found + fp else None,
        "visible": visible,
        "found": found,
        "false_positives": fp,
        "single_mean_cm": round(float(e.mean()), 3) if len(e) else None,
        "error_by_depth": bins,
        "per_sensor": {
            sid: {
                k: v
                for k, v in st.summary().items()
                if k in ("frames", "recall", "precision", "false_positives", "error_mean_cm")
            }
            for sid, st in studies.items()
        },
    }


@dataclass(frozen=True)
class _Truth:
    """The props run's truth in the fused world (kinect-0's camera): t_ns (N,), markers
    (N, M, 3) m, prop rotations (N, B, 3, 3) prop -> world, owner (M,) prop of each marker."""

    t_ns: np.ndarray
    markers: np.ndarray
    rotations: np.ndarray
    owner: np.ndarray

    def at(self, t: int) -> np.ndarray:
        return interpolate_truth(self.t_ns, self.markers, t)


@dataclass
class _MarkerErrors:
    """Fused markers matched to the nearest true marker within 5 cm: error (m) per match, and
    the (frame, true marker) of each; phantoms: fused markers near no true marker."""

    errors: list[float] = dataclasses.field(default_factory=list)
    keys: list[tuple[int, int]] = dataclasses.field(default_factory=list)
    phantoms: int = 0

    def mean_on(self, other: _MarkerErrors) -> float | None:
        """The mean error (cm) of these matches on the (frame, marker) keys ``other`` has."""
        mine = dict(zip(self.keys, self.errors, strict=True))
        common = [mine[k] for k in other.keys if k in mine]
        return _mean_cm(common)


def _marker_errors(run, truth: _Truth, match_m: float = 0.05) -> _MarkerErrors:
    out = _MarkerErrors()
    for frame, (t, fused) in enumerate(run):
        X = truth.at(t)
        for x in fused.positions:
            d = np.linalg.norm(X - x, axis=1)
            j = int(np.argmin(d))
            if d[j] <= match_m:
                out.errors.append(float(d[j]))
                out.keys.append((frame, j))
            else:
                out.phantoms += 1
    return out


# -- rigid bodies ----------------------------------------------------------------------------


def _score_bodies(run, truth: _Truth, defs: list[RigidBodyDefinition], match_m=0.05) -> dict:
    """Each body's pose against the truth per fused frame (see :mod:`.rigid_study` for the
    identification rule: every definition marker on the fused marker of that very marker, over
    the frames where at least three of the body's true markers have a fused marker near)."""
    tracker = RigidBodyTracker(defs, 0.015)
    B = len(defs)
    rec: list[list[tuple]] = [[] for _ in range(B)]  # t_ns, |e| m, deg, e (3,), R_est R_true^T
    eligible, right, mislabelled = np.zeros(B, int), np.zeros(B, int), np.zeros(B, int)
    swaps = 0
    for t, fused in run:
        X = truth.at(t)
        who = np.full(len(fused), -1)
        for k, x in enumerate(fused.positions):
            d = np.linalg.norm(X - x, axis=1)
            if d.min() <= match_m:
                who[k] = int(np.argmin(d))
        row = {int(i): k for k, i in enumerate(fused.ids)}
        poses = {p.name: p for p in tracker.solve(fused.ids, fused.positions, fused.errors_cm)}
        Rt = interpolate_truth(truth.t_ns, truth.rotations, t)
        for b, body in enumerate(defs):
            mine = np.flatnonzero(truth.owner == b)
            p = poses.get(body.name)
            used = [] if p is None else [(m, i) for m, i in enumerate(p.marker_ids) if i >= 0]
            pairs = [(m, int(who[row[int(i)]])) for m, i in used]
            if any(w >= 0 and truth.owner[w] != b for _, w in pairs):
                swaps += 1
            elif any(w != mine[m] for m, w in pairs):
                mislabelled[b] += 1
            if int(np.isin(who, mine).sum()) >= 3:
                eligible[b] += 1
                right[b] += p is not None and all(w == mine[m] for m, w in pairs)
            if p is None:
                continue
            U, _, Vt = np.linalg.svd(Rt[b])  # the interpolated matrix's nearest rotation
            R_true, R_est = U @ Vt, quat_to_matrix(p.orientation)
            c_true = X[mine].mean(0)
            err = float(np.linalg.norm(p.position - c_true))
            rec[b].append(
                (t, err, rotation_angle_deg(R_est, R_true), p.position - c_true, R_est @ R_true.T)
            )
    per_body = {}
    all_pos, all_ang = [], []
    for b, body in enumerate(defs):
        pos = [r[1] for r in rec[b]]
        ang = [r[2] for r in rec[b]]
        all_pos += pos
        all_ang += ang
        per_body[body.name] = {
            "markers": len(body.points),
            "frames_found": len(rec[b]),
            "frames_with_3_seen": int(eligible[b]),
            "frames_mislabelled": int(mislabelled[b]),
            "identification_rate": round(right[b] / eligible[b], 4) if eligible[b] else None,
            "position_mean_cm": _mean_cm(pos),
            "position_p95_cm": _mean_cm(pos, lambda v: np.percentile(v, 95)),
            "orientation_mean_deg": round(float(np.mean(ang)), 3) if ang else None,
            "orientation_median_deg": round(float(np.median(ang)), 3) if ang else None,
            "jitter": _jitter(rec[b], truth, b),
        }
    n = int(eligible.sum())
    return {
        "position_mean_cm": _mean_cm(all_pos),
        "orientation_mean_deg": round(float(np.mean(all_ang)), 3) if all_ang else None,
        "identification_rate": round(int(right.sum()) / n, 4) if n else None,
        "swaps": swaps,
        "frames_mislabelled": int(mislabelled.sum()),
        "jitter_rest_rule": f"true centroid < {REST_SPEED_M_S * 100:g} cm/s and turning < "
        f"{REST_TURN_DEG_S:g} deg/s for >= {REST_MIN_S:g} s",
        "per_body": per_body,
        "traces": {
            body.name: {
                "t_s": [round((r[0] - int(truth.t_ns[0])) / 1e9, 3) for r in rec[b]],
                "position_cm": [round(r[1] * 100, 3) for r in rec[b]],
                "orientation_deg": [round(r[2], 3) for r in rec[b]],
            }
            for b, body in enumerate(defs)
        },
    }


def _rest_mask(truth: _Truth, b: int, t_ns: np.ndarray) -> np.ndarray:
    """Whether body b is at rest at each of t_ns (REST_* above), from its true motion."""
    ts = truth.t_ns / 1e9
    c = truth.markers[:, truth.owner == b].mean(1)
    speed = np.linalg.norm(np.gradient(c, ts, axis=0), axis=1)
    R = truth.rotations[:, b]
    rel = np.einsum("nji,njk->nik", R[:-1], R[1:])  # R_k^T R_{k+1}
    ang = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    turn = np.append(ang / np.diff(ts), 0.0)
    still = (speed < REST_SPEED_M_S) & (turn < REST_TURN_DEG_S)
    k = np.clip(np.searchsorted(truth.t_ns, t_ns), 0, len(still) - 1)
    return still[k]


def _jitter(rec: list[tuple], truth: _Truth, b: int) -> dict:
    """The SD of the pose error about its mean over each rest period of ``REST_MIN_S`` or
    longer (pooled; the error, not the pose, so a slow drift of the truth does not count):
    position (mm, the 3-D SD sqrt(sum of per-axis variances) of e = p_est - p_true) and
    orientation (deg, rms angle of the error rotation R_est R_true^T from its mean)."""
    if not rec:
        return {
            "rest_periods": 0,
            "rest_s": 0.0,
            "position_sd_mm": None,
            "orientation_sd_deg": None,
        }
    t = np.array([r[0] for r in rec], np.int64)
    rest = _rest_mask(truth, b, t)
    periods = []  # (first, past the last) record of each rest period
    k = 0
    while k < len(t):
        if not rest[k]:
            k += 1
            continue
        a = k
        while k + 1 < len(t) and rest[k + 1] and t[k + 1] - t[k] < 100_000_000:
            k += 1
        if (t[k] - t[a]) / 1e9 >= REST_MIN_S:
            periods.append((a, k + 1))
        k += 1
    var_p, var_a, n = 0.0, 0.0, 0
    for a, z in periods:
        E = np.array([r[3] for r in rec[a:z]])
        q = matrix_to_quat(np.array([r[4] for r in rec[a:z]]))
        q *= np.sign(q @ q[0])[:, None]  # one hemisphere
        mean = q.mean(0) / np.linalg.norm(q.mean(0))
        ang = 2 * np.degrees(np.arccos(np.clip(np.abs(q @ mean), -1, 1)))
        var_p += float(((E - E.mean(0)) ** 2).sum())
        var_a += float((ang**2).sum())
        n += z - a
    return {
        "rest_periods": len(periods),
        "rest_s": round(sum((t[z - 1] - t[a]) / 1e9 for a, z in periods), 2),
        "position_sd_mm": round(np.sqrt(var_p / n) * 1000, 3) if n else None,
        "orientation_sd_deg": round(np.sqrt(var_a / n), 3) if n else None,
    }


# -- run 2: one marker over time -------------------------------------------------------------


def _marker_registration(rig: RigSpec, spec: MarkersEvalSpec, keeps: dict, progress) -> dict:
    """The registration run (module docstring): the registrar core fed with single-marker
    frames; frames with several candidates refused and counted; each sensor scored at the end."""
    marker = PropSpec(
        "marker", ((0.0, 0.0, 0.0),), (0.02,), person=0, joint=int(JointType.HandRight)
    )
    scene = dataclasses.replace(default_scene(spec.n_people, spec.seed), props=(marker,))
    sim = MarkerRigSim(rig, scene)
    registrar = Registrar(_registrar_settings(rig, spec))
    main = rig.sensors[0].sensor_id
    counts = {s.sensor_id: {"used": 0, "refused": 0, "empty": 0} for s in rig.sensors}
    first: dict[str, float] = {}
    for chunk, done in sim.walk(spec.registration_s, step_s=1.0, lazy=True):
        frames = sorted(
            ((f, s) for s in rig.sensors for f in chunk.frames[s.sensor_id]),
            key=lambda fs: fs[0].t_true_ns,
        )
        for frame, s in frames:
            ir, depth = frame.images()
            found = detect_markers(ir, depth, s.intrinsics, keep=keeps.get(s.sensor_id))
            c = counts[s.sensor_id]
            if len(found) != 1:  # several: which is which needs a registration first
                c["empty" if len(found) == 0 else "refused"] += 1
                continue
            c["used"] += 1
            registrar.add_markers(s.sensor_id, frame.t_true_ns, found.positions)
            if registrar.solve_if_due(frame.t_true_ns) is not None:
                for sid, now in registrar.registrations().items():
                    if now.transform is not None and sid not in first:
                        first[sid] = round(done, 1)
        progress(done / spec.registration_s)
    sensors: dict[str, dict] = {}
    final = registrar.registrations()
    for s in rig.sensors:
        sid = s.sensor_id
        r = final.get(sid)
        rot = trans = None
        if r is not None and r.transform is not None:
            rot, trans = transform_error(r.transform, true_sensor2main(rig, sid, main))
        sensors[sid] = {
            "rotation_deg": None if rot is None else round(rot, 4),
            "translation_cm": None if trans is None else round(trans, 3),
            "status": "unregistered" if r is None else r.status,
            "samples": 0 if r is None else r.samples,
            "seconds_to_transform": first.get(sid),
            "frames_used": counts[sid]["used"],
            "frames_refused": counts[sid]["refused"],
            "frames_empty": counts[sid]["empty"],
        }
    worst: dict[str, float | None] = {}
    for k in ("rotation_deg", "translation_cm"):
        errs = [v[k] for sid, v in sensors.items() if sid != main]
        worst[k] = None if None in errs else max(float(e) for e in errs)  # None: unregistered
    return {
        "worst_rotation_deg": worst["rotation_deg"],
        "worst_translation_cm": worst["translation_cm"],
        "frames_used": sum(c["used"] for c in counts.values()),
        "frames_refused": sum(c["refused"] for c in counts.values()),
        "frames_empty": sum(c["empty"] for c in counts.values()),
        "sensors": sensors,
    }
