"""A recording registered, or fused, in one process: ``fusionkit register`` and ``fusionkit fuse``.

Both replay the recording as ``fusionkit export`` does (``ReplaySource`` at speed 1 from time
0: every frame at its arrival, or its capture time when the recording has no arrival times)
through the cores the services run: each frame rated (heuristics and the error model, as
error-predict), then given to the registrar core (solving on its schedule, as the registrar
service) and, for ``fuse``, to the fuser core on 30 Hz ticks (:mod:`fusionkit.pipeline.offline`).

* :func:`register_recording`: the registration the registrar would reach on the recording,
  with one last solve on everything at its end; :func:`registration_report` is its JSON
  (per sensor: status, quaternion, translation, residual, samples, and why it is not
  registered). ``--save`` writes it as the registrar's state file, which the live registrar
  (``--state-file``) and :func:`fuse_recording` read.
* :func:`fuse_recording`: the fused frames as the capture JSON lines of the exporter
  (docs/exporter.md, "JSON capture"), gzip when the name ends in ``.gz``. With a saved
  registration the sensors are placed by every transform in it from the first frame (a
  converging one too: given explicitly, it is used; frozen: the recording does not move
  them); without one, they are registered online as in the live mesh, so the first seconds
  fuse the main sensor alone.

No mesh, no network; nothing of the recording's truth (a simulator's) is read.
"""

from __future__ import annotations

import gzip
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from fusionkit.frames import BodyFrame
from fusionkit.geometry import matrix_to_quat
from fusionkit.registration.registrar import Registrar, RegistrarSettings
from fusionkit.registration.state import SensorRegistration
from fusionkit.registration.stream_sync import MotionOffset, motion_offset, trunk_point

if TYPE_CHECKING:
    from fusionkit.mesh.messages import FusedFrameMsg

__all__ = [
    "FuseResult",
    "RegisterResult",
    "fuse_recording",
    "fused_frame_messages",
    "recording_arrivals",
    "register_recording",
    "registration_report",
    "stream_offsets",
]

#: How often (recording seconds) the runs report their progress.
PROGRESS_EVERY_S = 10.0


def recording_arrivals(path: Path) -> tuple[Iterator[tuple[int, BodyFrame]], Callable[[], None]]:
    """(arrival ns, body frame) of ``path`` replayed at speed 1 from time 0, in arrival order,
    and the function that closes the file."""
    from fusionkit.capture.base import CapturedFrame
    from fusionkit.capture.replay import ReplaySource

    source = ReplaySource(path, start_wall_ns=0, speed=1.0)

    def arrivals() -> Iterator[tuple[int, BodyFrame]]:
        for ev in source.events():
            # (at speed 1 every event has its due time)
            frame = ev.frame if isinstance(ev, CapturedFrame) else None
            if isinstance(frame, BodyFrame) and ev.due_ns is not None:
                yield ev.due_ns, frame

    return arrivals(), source.close


def _progress_every(
    progress: Callable[[float], None] | None,
) -> Callable[[int], None]:
    """A per-frame hook calling ``progress(seconds)`` every :data:`PROGRESS_EVERY_S`."""
    shown = [0.0]

    def tick(t_ns: int) -> None:
        s = t_ns / 1e9
        if progress is not None and s - shown[0] >= PROGRESS_EVERY_S:
            shown[0] = s
            progress(s)

    return tick


@dataclass
class RegisterResult:
    """What :func:`register_recording` reached: the registrar core (its registrations, its
    snapshot), how many frames it read and over how many seconds, and each sensor's trunk
    track on the way (``sensor -> ([t_ns], [trunk (3,) m])``, for :func:`stream_offsets`)."""

    registrar: Registrar
    frames: int = 0
    duration_s: float = 0.0
    trunks: dict[str, tuple[list[int], list[np.ndarray]]] = field(default_factory=dict)


def register_recording(
    path: str | os.PathLike,
    *,
    settings: RegistrarSettings | None = None,
    model=None,
    progress: Callable[[float], None] | None = None,
) -> RegisterResult:
    """Register the sensors of the recording at ``path`` as the registrar service would on its
    frames, then solve once more on everything. settings: the registrar's (None: its
    defaults; ``main_sensor`` None: the first one heard). model: an error model (None: the
    shipped default)."""
    from fusionkit.errormodel.rating import load_default_model, rate_frame
    from fusionkit.heuristics import HeuristicsTracker

    model = model if model is not None else load_default_model()
    registrar = Registrar(settings or RegistrarSettings())
    tracker = HeuristicsTracker()
    result = RegisterResult(registrar)
    tick = _progress_every(progress)
    arrivals, close = recording_arrivals(Path(path))
    t_last = None
    try:
        for t_ns, frame in arrivals:
            errors = rate_frame(tracker, model, frame)
            registrar.add_body_frame(frame, errors, frame.t_capture_ns)
            registrar.solve_if_due(frame.t_capture_ns)
            result.frames += 1
            t_last = frame.t_capture_ns if t_last is None else max(t_last, frame.t_capture_ns)
            times, points = result.trunks.setdefault(frame.sensor_id, ([], []))
            times.append(frame.t_capture_ns)
            points.append(trunk_point(frame))
            tick(t_ns)
            result.duration_s = t_ns / 1e9
    finally:
        close()
    if t_last is not None:
        registrar.solve(t_last)  # everything the recording holds counts
    return result


def _reason(reg: SensorRegistration, settings: RegistrarSettings) -> str | None:
    """Why ``reg`` is not registered (None when it is), with the setting that decides it."""
    if reg.status == "registered":
        return None
    said = "; ".join(reg.notes)
    if reg.status == "unregistered":
        why = "no solved pair links it to the main sensor: "
        if not reg.samples:
            why += "no sample (never one person seen by it and another sensor, or none passed)"
        elif reg.samples < settings.min_samples:
            why += (
                f"its best pair has {reg.samples} samples, a first solve needs "
                f"{settings.min_samples} (a short take: --min-samples)"
            )
        else:
            why += f"its best pair ({reg.samples} samples) has not been solved yet"
    elif reg.status == "converging":
        why = (
            f"converging: registered takes {settings.registered_samples} inlier samples "
            f"(it has {reg.samples}; --registered-samples), an RMS residual under "
            f"{settings.max_rms_m * 100:.0f} cm, good pose diversity and two solves that agree"
        )
    else:
        why = reg.status
    return f"{why}; {said}" if said else why


#: A stream offset from the main sensor's beyond this (s) is out of sync: two frame periods,
#: more than the fuser's interpolation absorbs.
OUT_OF_SYNC_S = 0.07


def stream_offsets(result: RegisterResult, main_sensor: str) -> dict[str, MotionOffset | None]:
    """Every other sensor's stream against the main sensor's, by the lag that best aligns
    their motion (:func:`fusionkit.registration.stream_sync.motion_offset`), from the trunk
    tracks gathered while registering (the recording is not read again): None where they
    cannot be compared (too short an overlap)."""
    tracks = {
        s: (np.asarray(t, dtype=np.int64), np.asarray(X, dtype=np.float64).reshape(-1, 3))
        for s, (t, X) in result.trunks.items()
    }
    if main_sensor not in tracks:
        return {}
    ref = tracks[main_sensor]
    return {s: motion_offset(ref, track) for s, track in tracks.items() if s != main_sensor}


def _sync_entry(offset: MotionOffset | None) -> dict[str, Any]:
    if offset is None:
        return {"time_offset_s": None, "time_offset_correlation": None, "out_of_sync": None}
    clear = offset.clear
    return {
        # b's events this much later than the main sensor's, on the recording's times
        "time_offset_s": round(offset.offset_s, 3) if clear else None,
        "time_offset_correlation": round(offset.correlation, 3),
        "out_of_sync": (abs(offset.offset_s) > OUT_OF_SYNC_S) if clear else None,
    }


def registration_report(
    result: RegisterResult,
    recording: str | os.PathLike,
    offsets: dict[str, MotionOffset | None] | None = None,
) -> dict[str, Any]:
    """The JSON of ``fusionkit register --json``: per sensor under ``sensors.{id}``:
    ``status``, ``quaternion`` (w, x, y, z: the sensor's frame to the main sensor's; null when
    unregistered), ``translation_m``, ``rms_cm``, ``samples``, ``source``, ``path``,
    ``poor_diversity``, ``reason`` when not registered; with ``offsets`` (:func:`stream_offsets`)
    also ``time_offset_s`` (its stream against the main sensor's: null when the motion does not
    tell), ``time_offset_correlation`` and ``out_of_sync`` (more than :data:`OUT_OF_SYNC_S`)."""
    r = result.registrar
    sensors: dict[str, Any] = {}
    for s, reg in r.registrations().items():
        T = reg.transform if reg.status != "unregistered" else None
        entry: dict[str, Any] = {
            "status": reg.status,
            "quaternion": None if T is None else [float(x) for x in matrix_to_quat(T.rotation)],
            "translation_m": None if T is None else [float(x) for x in T.translation],
            "rms_cm": reg.rms_cm,
            "samples": int(reg.samples),
            "source": reg.source,
            "path": list(reg.path),
            "poor_diversity": bool(reg.diversity.poor),
        }
        reason = _reason(reg, r.settings)
        if reason is not None:
            entry["reason"] = reason
        if offsets is not None and s != r.main_sensor:
            entry |= _sync_entry(offsets.get(s))
        sensors[s] = entry
    return {
        "recording": str(recording),
        "main_sensor": r.main_sensor,
        "user_mode": r.user_mode,
        "frames": result.frames,
        "duration_s": round(result.duration_s, 3),
        "sensors": sensors,
    }


@dataclass
class FuseResult:
    """What :func:`fuse_recording` wrote: fused frames, the distinct user ids, how many frames
    were registered (two or more sensors placed)."""

    path: Path
    frames: int = 0
    users: set[int] = field(default_factory=set)
    registered_frames: int = 0
    frames_with_users: int = 0


def fuse_recording(
    path: str | os.PathLike,
    out: str | os.PathLike,
    *,
    registration: dict | None = None,
    settings=None,
    model=None,
    progress: Callable[[float], None] | None = None,
) -> FuseResult:
    """Fuse the recording at ``path`` into the capture JSON lines ``out`` (atomically: a
    failed run leaves no file). registration: a registrar snapshot (the state file
    :func:`register_recording` saves), every transform in it applied (converging ones too)
    and frozen before the first frame; None: registered online."""
    from fusionkit.errormodel.rating import load_default_model
    from fusionkit.export.capture_json import capture_header, frame_line
    from fusionkit.fusion.fuser import FuserSettings
    from fusionkit.pipeline.offline import OfflinePipeline

    settings = settings or FuserSettings()
    model = model if model is not None else load_default_model()
    pipeline = OfflinePipeline(model, settings)
    if registration is not None:
        _apply_registration(pipeline.registrar, registration)
        pipeline.place()
    out = Path(out)
    result = FuseResult(out)
    tmp = out.with_name(f".{out.name}.tmp")
    try:
        with open(tmp, "wb") as raw:
            gz = out.name.endswith(".gz")
            sink = gzip.GzipFile(fileobj=raw, mode="wb", mtime=0) if gz else raw
            sink.write(capture_header(Path(path).name, 0.0, settings.rate_hz))
            for msg in fused_frame_messages(path, model, settings, pipeline, progress):
                sink.write(frame_line(msg))
                result.frames += 1
                result.registered_frames += msg.registered
                result.frames_with_users += bool(msg.users)
                result.users.update(u.user_id for u in msg.users)
            if sink is not raw:
                sink.close()
            raw.flush()
            os.fsync(raw.fileno())
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return result


def _apply_registration(registrar: Registrar, snapshot: dict) -> None:
    """Every transform of ``snapshot`` (a registrar state file), set as by hand and frozen: a
    registration given explicitly is used as it is, converging ones too (the fuser's rule
    otherwise places only ``registered`` sensors), and the recording does not move it.
    ValueError when it places no sensor besides the main one."""
    from fusionkit.registration.commands import CommandError

    registrar.restore(snapshot, 0)
    main = registrar.main_sensor
    placed = 0
    for s, reg in registrar.registrations().items():
        if s == main or reg.transform is None or reg.status == "unregistered":
            continue
        try:
            registrar.set_transform(s, reg.transform, 0)
        except CommandError as exc:  # an absurd transform: refused as the registrar does
            raise ValueError(f"registration of {s}: {exc}") from None
        placed += 1
    if not placed:
        raise ValueError("the registration file places no sensor besides the main one")
    registrar.freeze(None, 0)


def fused_frame_messages(
    path: str | os.PathLike,
    model,
    settings,
    pipeline=None,
    progress: Callable[[float], None] | None = None,
) -> Iterator[FusedFrameMsg]:
    """The recording at ``path`` fused (:func:`fusionkit.pipeline.offline.fuse_frames`) as the
    fuser service publishes each frame: ``FusedFrameMsg`` stamped one delay after its fused
    time. pipeline: a prepared one (a registration applied), else a new one. The file is
    closed when the iteration ends, however it ends."""
    from fusionkit.mesh.messages import fused_messages
    from fusionkit.pipeline.offline import fuse_frames
    from fusionkit.pipeline.schedule import delay_ns

    arrivals, close = recording_arrivals(Path(path))
    try:
        ticking = _ticking(arrivals, _progress_every(progress))
        for frame in fuse_frames(ticking, model, settings, pipeline=pipeline):
            yield fused_messages(frame, settings, frame.t_ns + delay_ns(settings.delay_s))[0]
    finally:
        close()


def _ticking(arrivals, tick):
    for t_ns, frame in arrivals:
        tick(t_ns)
        yield t_ns, frame
