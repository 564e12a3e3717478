"""``fusionkit registration eval``: the registrar core on the simulated rig, against the truth.

The simulated rig's frames go, in the order they would arrive, through the same rating
(heuristics + the ONNX error model) and the same :class:`Registrar` the services run; after
every solve each sensor's estimate is compared with the true extrinsics, which only this
evaluation sees. Frames are stamped with their true capture time: the live mesh stamps them
with the synchronised mesh clock, which agrees to about 1 ms (docs/clock.md).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from fusionkit.errormodel.onnx_model import ErrorModel
from fusionkit.errormodel.rating import rate_frame
from fusionkit.frames import BodyFrame
from fusionkit.geometry import RigidTransform, rotation_angle_deg
from fusionkit.heuristics import HeuristicsTracker
from fusionkit.registration.registrar import Registrar, RegistrarSettings
from fusionkit.sim.rig import RigSimulator, RigSpec, SimChunk

__all__ = [
    "EvalResult",
    "SensorTrace",
    "evaluate",
    "rated_arrivals",
    "rated_chunks",
    "true_sensor2main",
    "transform_error",
]


def true_sensor2main(rig: RigSpec, sensor: str, main: str) -> RigidTransform:
    """The simulator's true transform from ``sensor``'s camera to ``main``'s (truth)."""
    spec = {s.sensor_id: s for s in rig.sensors}
    return spec[main].cam2world.inverse().compose(spec[sensor].cam2world)


def transform_error(estimate: RigidTransform, truth: RigidTransform) -> tuple[float, float]:
    """(rotation error in degrees, translation error in cm) of an estimate."""
    return (
        rotation_angle_deg(estimate.rotation, truth.rotation),
        float(np.linalg.norm(estimate.translation - truth.translation) * 100),
    )


@dataclass
class SensorTrace:
    """One sensor's registration against time (seconds since the start of the run)."""

    t_s: list[float] = field(default_factory=list)
    rotation_error_deg: list[float | None] = field(default_factory=list)
    translation_error_cm: list[float | None] = field(default_factory=list)
    status: list[str] = field(default_factory=list)
    seconds_to_registered: float | None = None


@dataclass
class EvalResult:
    rig: RigSpec
    duration_s: float
    main_sensor: str
    traces: dict[str, SensorTrace]
    registrar: Registrar

    def to_json(self) -> dict:
        """The report: final errors per sensor, time to registration, and the traces."""
        sensors = {}
        for s, tr in self.traces.items():
            reg = self.registrar.registration(s)
            sensors[s] = {
                "rotation_error_deg": tr.rotation_error_deg[-1] if tr.t_s else None,
                "translation_error_cm": tr.translation_error_cm[-1] if tr.t_s else None,
                "seconds_to_registered": tr.seconds_to_registered,
                "status": reg.status,
                "path": list(reg.path),
                "rms_cm": reg.rms_cm,
                "samples": reg.samples,
                "poor_diversity": reg.diversity.poor,
                "trace": {
                    "t_s": tr.t_s,
                    "rotation_error_deg": tr.rotation_error_deg,
                    "translation_error_cm": tr.translation_error_cm,
                    "status": tr.status,
                },
            }
        times = [tr.seconds_to_registered for tr in self.traces.values()]
        known = [t for t in times if t is not None]
        return {
            "main_sensor": self.main_sensor,
            "duration_s": self.duration_s,
            "seed": self.rig.seed,
            "sensors_total": len(self.rig.sensors),
            "people": len(self.rig.people),
            "motion": sorted({p.motion for p in self.rig.people}),
            "seconds_to_registered": None if len(known) < len(times) else max(known),
            "depth_bias_m": list(self.registrar.depth_bias_m),
            "settings": {
                "user_mode": self.registrar.settings.user_mode,
                "depth_bias": self.registrar.settings.depth_bias,
                "joint_refinement": self.registrar.settings.joint_refinement,
                "solve_interval_s": self.registrar.settings.solve_interval_s,
            },
            "worst_rotation_error_deg": _worst(sensors, "rotation_error_deg"),
            "worst_translation_error_cm": _worst(sensors, "translation_error_cm"),
            "sensors": sensors,
        }


def _worst(sensors: dict, key: str) -> float | None:
    vals = [v[key] for v in sensors.values()]
    return None if None in vals else max(vals)


def rated_chunks(
    rig: RigSpec, duration_s: float, model: ErrorModel, chunk_s: float = 0.5
) -> Iterator[tuple[SimChunk, list[tuple[int, int, BodyFrame, np.ndarray]]]]:
    """The rig simulated chunk by chunk for ``duration_s``: (the chunk, its body frames rated
    as error-predict rates them, as (true arrival ns, true capture ns, frame, errors_cm (B, 25))
    in the order they would arrive)."""
    sim = RigSimulator(rig)
    tracker = HeuristicsTracker()
    done = 0.0
    while done < duration_s - 1e-9:
        step = min(chunk_s, duration_s - done)
        chunk = sim.step(step)
        done += step
        arrivals = []
        for sc in chunk.sensors.values():
            for k, frame in enumerate(sc.body_frames()):
                arrivals.append((int(sc.t_arrival_ns[k]), int(sc.t_true_ns[k]), frame))
        arrivals.sort(key=lambda a: a[0])
        yield chunk, [(t_arr, t, f, rate_frame(tracker, model, f)) for t_arr, t, f in arrivals]


def rated_arrivals(
    rig: RigSpec,
    duration_s: float,
    model: ErrorModel,
    chunk_s: float = 0.5,
    progress: Callable[[float], None] | None = None,
) -> Iterator[tuple[int, BodyFrame, np.ndarray]]:
    """(true capture time ns, frame, errors_cm (B, 25)) of every body frame of ``rig`` for
    ``duration_s``, rated as error-predict rates them, in the order they would arrive.

    progress: called with the simulated seconds done after every chunk.
    """
    done = 0.0
    for _, rated in rated_chunks(rig, duration_s, model, chunk_s):
        for _, t_true, frame, errors in rated:
            yield t_true, frame, errors
        done = min(done + chunk_s, duration_s)  # the generator's own steps
        if progress is not None:
            progress(done)


def evaluate(
    rig: RigSpec,
    duration_s: float,
    model: ErrorModel,
    settings: RegistrarSettings | None = None,
    *,
    chunk_s: float = 0.5,
    progress: Callable[[float], None] | None = None,
) -> EvalResult:
    """Run the rig for ``duration_s`` through rating and the registrar; trace every sensor.

    progress: called with the simulated seconds done after every chunk.
    """
    settings = settings or RegistrarSettings(main_sensor=rig.sensors[0].sensor_id)
    registrar = Registrar(settings)
    main = registrar.main_sensor or rig.sensors[0].sensor_id
    traces = {s.sensor_id: SensorTrace() for s in rig.sensors}
    t0_ns: int | None = None
    for t_true, frame, errors in rated_arrivals(rig, duration_s, model, chunk_s, progress):
        if t0_ns is None:
            t0_ns = t_true
        registrar.add_body_frame(frame, errors, t_true)
        if registrar.solve_if_due(t_true) is not None:
            _trace(registrar, rig, traces, (t_true - t0_ns) / 1e9)
    return EvalResult(rig, duration_s, registrar.main_sensor or main, traces, registrar)


def _trace(registrar: Registrar, rig: RigSpec, traces: dict[str, SensorTrace], t_s: float) -> None:
    main = registrar.main_sensor
    for s, tr in traces.items():
        reg = registrar.registration(s) if s in registrar.sensors else None
        tr.t_s.append(round(t_s, 3))
        if reg is None or reg.transform is None:
            tr.rotation_error_deg.append(None)
            tr.translation_error_cm.append(None)
            tr.status.append("unregistered" if reg is None else reg.status)
            continue
        assert main is not None  # the registrar heard a sensor, so it has a main sensor
        rot, trans = transform_error(reg.transform, true_sensor2main(rig, s, main))
        tr.rotation_error_deg.append(round(rot, 4))
        tr.translation_error_cm.append(round(trans, 3))
        tr.status.append(reg.status)
        if reg.status == "registered" and tr.seconds_to_registered is None:
            tr.seconds_to_registered = round(t_s, 3)
