"""``fusionkit eval``: the fuser core on the simulated rig, against the truth.

The protocol of the paper's system evaluation: 4 sensors around the area, 3 participants of
different builds (1.68-1.88 m, like the paper's 1.69-1.88 m), about 2 minutes each of random
natural movement within the tracking area of the multi-Kinect system. The sensors are first
registered by the registrar core from a separate 40 s registration walk (its result, not the
true extrinsics, places every sensor, for the fuser and the baselines alike); then each
participant's session goes, frame by frame in arrival order, through the same rating and the
same :class:`~fusionkit.fusion.fuser.Fuser` the service runs, ticking at its output rate.

Only this module sees the truth: the true joints at the fused time, moved into the main sensor's
frame (the world of the registration) with the main sensor's true pose, to score the output.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fusionkit.errormodel.onnx_model import ErrorModel
from fusionkit.evaluation.baselines import BASELINES, RawObservation
from fusionkit.evaluation.fusion_paper import PAPER
from fusionkit.evaluation.registration import evaluate as evaluate_registration
from fusionkit.evaluation.registration import rated_chunks, transform_error, true_sensor2main
from fusionkit.frames import body_arrays
from fusionkit.fusion.fuser import Fuser
from fusionkit.fusion.settings import FuserSettings
from fusionkit.fusion.sync import SensorBuffer
from fusionkit.geometry import RigidTransform
from fusionkit.pipeline.placement import usable_transform
from fusionkit.pipeline.schedule import TickSchedule, fuse_time_ns, ticks_with_arrivals
from fusionkit.sim.body import DEFAULT_BUILDS
from fusionkit.sim.motion import CaptureArea
from fusionkit.sim.rig import PersonSpec, RigSpec, default_rig
from fusionkit.skeleton import JOINT_COUNT

__all__ = ["EvalSpec", "Session", "prepare", "run_config", "score_baselines"]

#: The paper's participants were 1.69-1.88 m: the simulator's builds of 1.68, 1.78, 1.88 m.
PARTICIPANT_BUILDS = (1, 2, 3)


@dataclass(frozen=True)
class EvalSpec:
    """sensors: on a circle of 3 m; participants (1-5) x duration_s each; area_half_m: the
    half-size of the square people move in (1.5: where all 4 default sensors see them; the
    default rig of ``fusionkit up`` uses 2.0, with fringes fewer sensors cover);
    registration: "registrar" (estimated from a ``registration_s`` walk) or "truth"."""

    sensors: int = 4
    participants: int = 3
    duration_s: float = 120.0
    seed: int = 0
    area_half_m: float = 1.5
    registration: str = "registrar"
    registration_s: float = 40.0
    motion: str = "natural"


@dataclass
class Session:
    """One participant's rated frames in arrival order and the truth."""

    rig: RigSpec
    arrivals: list  # (t_arrival_ns, t_capture_ns, sensor_id, ids, P, S, Q, E)
    truth_t_ns: np.ndarray  # (N,)
    truth_world: np.ndarray  # (N, 25, 3)


@dataclass
class Prepared:
    spec: EvalSpec
    rig: RigSpec
    main: str
    registrations: dict[str, RigidTransform]
    registration_errors: dict[str, tuple[float, float]]
    world2main: RigidTransform
    sessions: list[Session] = field(default_factory=list)


def _rig(spec: EvalSpec) -> RigSpec:
    rig = default_rig(spec.sensors, 1, spec.motion, spec.seed)
    return dataclasses.replace(rig, area=CaptureArea(spec.area_half_m, spec.area_half_m))


def _session_rig(rig: RigSpec, k: int, seed: int) -> RigSpec:
    build = DEFAULT_BUILDS[PARTICIPANT_BUILDS[k % len(PARTICIPANT_BUILDS)]]
    person = PersonSpec(0, build, rig.people[0].motion)
    return dataclasses.replace(rig, people=(person,), seed=seed * 1000 + k + 1)


def record_session(
    rig: RigSpec,
    duration_s: float,
    model: ErrorModel,
    progress: Callable[[float], None] | None = None,
) -> Session:
    """The rig's frames, rated as error-predict rates them, in arrival order, with the truth."""
    arrivals, tt, tx = [], [], []
    done = 0.0
    for chunk, rated in rated_chunks(rig, duration_s, model, chunk_s=1.0):
        tt.append(chunk.truth_t_ns)
        tx.append(chunk.truth_positions[:, 0])
        for t_arr, t_cap, frame, E in rated:
            E = np.asarray(E, dtype=np.float64).reshape(-1, JOINT_COUNT)
            arrivals.append((t_arr, t_cap, frame.sensor_id, *body_arrays(frame), E))
        step = min(1.0, duration_s - done)  # the generator's own steps
        done += step
        if progress is not None:
            progress(step)
    return Session(rig, arrivals, np.concatenate(tt), np.concatenate(tx))


def _steps(callback: Callable[[float], None]) -> Callable[[float], None]:
    """A progress callback of seconds done -> one of seconds per step."""
    last = [0.0]

    def step(done_s: float) -> None:
        callback(done_s - last[0])
        last[0] = done_s

    return step


def prepare(
    spec: EvalSpec, model: ErrorModel, progress: Callable[[str, float], None] | None = None
) -> Prepared:
    """Register the rig, then record every participant's session."""
    rig = _rig(spec)
    main = rig.sensors[0].sensor_id
    truth = {s.sensor_id: true_sensor2main(rig, s.sensor_id, main) for s in rig.sensors}
    if spec.registration == "truth":
        regs = truth
    elif spec.registration == "registrar":
        reg_rig = dataclasses.replace(_session_rig(rig, 0, spec.seed), seed=spec.seed * 1000)
        result = evaluate_registration(
            reg_rig,
            spec.registration_s,
            model,
            progress=_steps(lambda s: progress("registration", s)) if progress else None,
        )
        registrar = result.registrar
        placed = {
            s: usable_transform(s, main, r.status, r.transform)
            for s, r in ((s, registrar.registration(s)) for s in registrar.sensors)
        }
        regs = {s: t for s, t in placed.items() if t is not None}
    else:
        raise ValueError(f"registration: expected registrar or truth, got {spec.registration!r}")
    errors = {s: transform_error(t, truth[s]) for s, t in regs.items()}
    spec_main = next(s for s in rig.sensors if s.sensor_id == main)
    prep = Prepared(spec, rig, main, regs, errors, spec_main.cam2world.inverse())
    for k in range(spec.participants):
        srig = _session_rig(rig, k, spec.seed)
        cb = (lambda s, k=k: progress(f"participant {k + 1}", s)) if progress else None
        prep.sessions.append(record_session(srig, spec.duration_s, model, cb))
    return prep


def _ticked(session: Session, rate_hz: float, warmup_s: float = 1.0):
    """[(tick, the arrivals since the previous tick)] of the output schedule at ``rate_hz`` over
    the session: from ``warmup_s`` after its first arrival up to its last."""
    schedule = TickSchedule(rate_hz, session.arrivals[0][0] + int(warmup_s * 1e9))
    return list(
        ticks_with_arrivals(schedule, session.arrivals, _arrival_ns, session.arrivals[-1][0])
    )


def _arrival_ns(arrival: tuple) -> int:
    return arrival[0]


def truth_at(session: Session, t_ns: np.ndarray, world2main: RigidTransform) -> np.ndarray:
    """True joints (N, 25, 3) at times t_ns, in the main sensor's frame."""
    tt, tx = session.truth_t_ns, session.truth_world
    i = np.clip(np.searchsorted(tt, t_ns) - 1, 0, len(tt) - 2)
    a = ((t_ns - tt[i]) / (tt[i + 1] - tt[i]))[:, None, None]
    X = tx[i] * (1 - a) + tx[i + 1] * a
    return X @ world2main.rotation.T + world2main.translation


def nearest_user(users: list[np.ndarray], truth: np.ndarray) -> tuple[int, np.ndarray]:
    """(index, per-joint errors (25,) cm) of the user among ``users`` (each (25, 3)) nearest
    the truth (25, 3) by the median joint distance: who the participant is (scoring only)."""
    d = [float(np.nanmedian(np.linalg.norm(P - truth, axis=-1))) for P in users]
    k = int(np.argmin(d))
    return k, np.linalg.norm(users[k] - truth, axis=-1) * 100


def run_config(
    prep: Prepared, settings: FuserSettings, progress: Callable[[], None] | None = None
) -> dict:
    """Every session through a fresh Fuser with ``settings``; per-tick errors (cm) of the user
    nearest the truth, and how many ticks had a user and how many users."""
    errs, ids_per_session, extra_users, ticks_total = [], [], 0, 0
    for session in prep.sessions:
        fuser = Fuser(settings)
        for s, transform in prep.registrations.items():
            fuser.set_registration(s, transform)
        ticked = _ticked(session, settings.rate_hz)
        t_fuse = [fuse_time_ns(tick.due_ns, settings.delay_s) for tick, _ in ticked]
        truth = truth_at(session, np.array(t_fuse, dtype=np.int64), prep.world2main)
        ids = set()
        for (_, arrived), t, X in zip(ticked, t_fuse, truth, strict=True):
            for _, t_cap, sid, i, P, S, Q, E in arrived:
                fuser.add_frame(sid, t_cap, i, P, S, Q, E)
            frame = fuser.fuse(t)
            ticks_total += 1
            if not frame.users:
                continue
            k, e = nearest_user([u.positions for u in frame.users], X)
            errs.append(e)
            ids.add(frame.users[k].user_id)
            extra_users += len(frame.users) - 1
        ids_per_session.append(len(ids))
        if progress is not None:
            progress()
    E = np.array(errs).reshape(-1, JOINT_COUNT)
    return {
        "errors_cm": E,
        "coverage": len(E) / max(ticks_total, 1),
        "ids": ids_per_session,
        "extra_users": extra_users,
    }


def score_baselines(prep: Prepared, rate_hz: float = 30.0) -> dict:
    """The baselines on the same ticks: each sensor alone, and the peers' fusions, from the
    sensors' bodies read at the tick (the same sync code) and placed by the same registration,
    without the fuser's corrections (no depth-bias correction, no lag compensation)."""
    per_sensor: dict[str, list] = {s: [] for s in prep.registrations}
    per_method: dict[str, list] = {m: [] for m in BASELINES}
    ticks_total = 0
    sync = FuserSettings()  # the fuser's sync defaults: a sensor's timeout, its extrapolation
    timeout_ns = int(sync.sensor_timeout_s * 1e9)
    extrapolation_ns = int(sync.max_extrapolation_s * 1e9)
    for session in prep.sessions:
        buffers = {s: SensorBuffer(s) for s in prep.registrations}
        ticked = _ticked(session, rate_hz)
        t_read = np.array([tick.due_ns for tick, _ in ticked], dtype=np.int64)  # no delay
        truth = truth_at(session, t_read, prep.world2main)
        for (tick, arrived), X in zip(ticked, truth, strict=True):
            t = tick.due_ns
            for _, t_cap, sid, i, P, S, Q, E in arrived:
                if sid in buffers:
                    buffers[sid].add(t_cap, i, P, S, Q, E)
            ticks_total += 1
            obs = []
            for s, buf in buffers.items():
                if buf.newest_ns is None or t - buf.newest_ns > timeout_ns:
                    continue
                smp = buf.sample(t, extrapolation_ns)
                if smp is None or not len(smp.ids):
                    continue
                reg = prep.registrations[s]
                W = smp.positions @ reg.rotation.T + reg.translation
                # the body of this sensor nearest the participant (scoring only)
                d = np.nanmedian(np.linalg.norm(W - X[None], axis=-1), axis=1)
                b = int(np.argmin(d))
                obs.append(RawObservation(s, W[b], smp.states[b], smp.errors_cm[b]))
                per_sensor[s].append(np.linalg.norm(W[b] - X, axis=-1) * 100)
            for m, fn in BASELINES.items():
                fused = fn(obs)
                if fused is not None:
                    per_method[m].append(np.linalg.norm(fused - X, axis=-1) * 100)
    out: dict[str, Any] = {
        f"sensor:{s}": np.array(v).reshape(-1, JOINT_COUNT) for s, v in per_sensor.items()
    }
    out.update({m: np.array(v).reshape(-1, JOINT_COUNT) for m, v in per_method.items()})
    out["_ticks"] = ticks_total
    return out


# -- the whole evaluation ---------------------------------------------------------------------

DELAYS_MS = (0, 17, 35, 70)  # the output delays the evaluation compares
#: What the evaluation varies against the final configuration, beside the filters.
VARIANTS: dict[str, dict[str, Any]] = {
    "paper weights (power 1)": {"weight_power": 1.0},
    "bone model rebuilt from the root (paper)": {"data_model": "bone", "bone_anchor": "root"},
    "no lag compensation": {"sensor_lag_s": 0.0},
    "no depth-bias correction": {"depth_bias_m": [0.0, 0.0, 0.0]},
}


def table1_joints() -> np.ndarray:
    """The joints of Table 1's rows (the hands, hand tips and thumbs are not in the table)."""
    from fusionkit.skeleton import JOINT_GROUPS

    return np.array(sorted({int(j) for js in JOINT_GROUPS.values() for j in js}))


def summarise(E: np.ndarray | None, coverage: float | None = None) -> dict | None:
    """Errors (N, 25) cm -> the report's summary (mean / SD over Table 1's joints, per joint,
    per group); None when there is nothing."""
    from fusionkit.skeleton import JOINT_GROUPS, JOINT_NAMES

    if E is None or len(E) == 0:
        return None
    E = np.asarray(E, dtype=np.float64)
    t1 = E[:, table1_joints()]

    def ms(x):
        x = x[np.isfinite(x)]
        return {"mean_cm": float(x.mean()), "sd_cm": float(x.std())} if len(x) else None

    out = ms(t1.ravel()) or {"mean_cm": float("nan"), "sd_cm": float("nan")}
    out["coverage"] = coverage
    out["per_joint"] = {JOINT_NAMES[j]: ms(E[:, j]) for j in range(JOINT_COUNT)}
    out["per_group"] = {g: ms(E[:, [int(j) for j in js]].ravel()) for g, js in JOINT_GROUPS.items()}
    return out


def _run(prep: Prepared, settings: FuserSettings) -> dict | None:
    r = run_config(prep, settings)
    s = summarise(r["errors_cm"], r["coverage"])
    if s is not None:
        s["ids_per_session"] = r["ids"]
        s["extra_users"] = r["extra_users"]
    return s


_WORKER_PREP: list[Prepared] = []  # the worker process's copy, set once by its initializer


def _init_worker(prep: Prepared) -> None:
    _WORKER_PREP[:] = [prep]


def _run_in_worker(settings: FuserSettings) -> dict | None:
    return _run(_WORKER_PREP[0], settings)


def _run_all(
    prep: Prepared,
    configs: list[FuserSettings],
    workers: int | None,
    progress: Callable[[str, float], None] | None,
) -> dict[str, dict | None]:
    """Each distinct configuration run once: {repr(settings dict): summary}. With several
    workers, child processes each get one copy of the recorded sessions."""
    import os
    from concurrent.futures import ProcessPoolExecutor, as_completed

    unique = {repr(c.to_dict()): c for c in configs}
    n = workers if workers is not None else min(os.cpu_count() or 1, 4)
    out: dict[str, dict | None] = {}
    if n <= 1:
        for k, (key, c) in enumerate(unique.items()):
            out[key] = _run(prep, c)
            if progress is not None:
                progress("fusing", (k + 1) / len(unique))
        return out
    with ProcessPoolExecutor(n, initializer=_init_worker, initargs=(prep,)) as pool:
        futures = {pool.submit(_run_in_worker, c): key for key, c in unique.items()}
        for k, fut in enumerate(as_completed(futures)):
            out[futures[fut]] = fut.result()
            if progress is not None:
                progress("fusing", (k + 1) / len(unique))
    return out


def evaluate(
    spec: EvalSpec,
    model: ErrorModel,
    settings: FuserSettings | None = None,
    *,
    workers: int | None = None,
    progress: Callable[[str, float], None] | None = None,
) -> dict:
    """The whole evaluation (see the module docstring); the report dict of docs/fusion.md.

    workers: processes fusing configurations in parallel (None: one per CPU, at most 4).
    progress(stage, fraction done) is called as it goes.
    """
    import time

    t0 = time.monotonic()
    final = settings or FuserSettings()
    total_sim = spec.participants * spec.duration_s + (
        spec.registration_s if spec.registration == "registrar" else 0.0
    )
    done = [0.0]

    def sim_progress(stage: str, step_s: float) -> None:
        if progress is not None:
            done[0] += step_s
            progress(stage, min(done[0] / total_sim, 1.0))

    prep = prepare(spec, model, sim_progress if progress else None)
    runs: list[tuple[str, str, FuserSettings]] = [("final", "", final)]
    for dm in ("joint", "bone"):
        for ap in ("best", "weighted", "outlier"):
            runs.append(
                ("combinations", f"{dm}/{ap}", final.updated({"data_model": dm, "approach": ap}))
            )
    for name in dataclasses.asdict(final.filters):
        v = getattr(final.filters, name)
        if isinstance(v, bool):
            runs.append(("filters", name, final.updated({"filters": {name: not v}})))
    for name, change in VARIANTS.items():
        runs.append(("variants", name, final.updated(change)))
    for ms in DELAYS_MS:
        runs.append(("delays", str(ms), final.updated({"delay_s": ms / 1000.0})))
    report: dict = {
        "spec": dataclasses.asdict(spec),
        "registration": {
            s: {"rotation_error_deg": r, "translation_error_cm": t}
            for s, (r, t) in prep.registration_errors.items()
        },
        "settings": final.to_dict(),
        "combinations": {},
        "filters": {},
        "variants": {},
        "delays": {},
    }
    cache = _run_all(prep, [st for _, _, st in runs], workers, progress)
    for section, name, st in runs:
        key = repr(st.to_dict())
        cached = cache[key]
        s = None if cached is None else dict(cached)
        if section == "final":
            report["final"] = s
        elif s is not None and section == "filters":
            s["state"] = "on" if getattr(st.filters, name) else "off"
        elif s is not None and section == "variants":
            s["change"] = VARIANTS[name]
        elif s is not None and section == "delays":
            s["delay_ms"] = int(name)
        if section != "final":
            report[section][name] = s
    base = score_baselines(prep, final.rate_hz)
    n_ticks = base.pop("_ticks")
    sensors = {
        k.split(":", 1)[1]: summarise(v, len(v) / max(n_ticks, 1))
        for k, v in base.items()
        if k.startswith("sensor:")
    }
    report["sensors"] = sensors
    scored = {s: v for s, v in sensors.items() if v}
    best = min(scored, key=lambda s: scored[s]["mean_cm"], default=None)
    report["best_single"] = None if best is None else {**scored[best], "sensor": best}
    for m in BASELINES:
        report[m] = summarise(base[m], len(base[m]) / max(n_ticks, 1))
    fm = report["final"]["mean_cm"] if report["final"] else float("nan")

    def reduction(ref):
        return None if not ref else float(1.0 - fm / ref["mean_cm"])

    report["reduction_vs_best_single"] = reduction(report["best_single"])
    report["reduction_vs_tracked_mean"] = reduction(report["tracked_mean"])
    report["paper"] = PAPER
    report["seconds"] = time.monotonic() - t0
    return report
