"""``fusionkit eval --online``: the fuser through the live mesh, beside the same run offline.

The live run starts the embedded mesh (the services of ``fusionkit up``: mesh-clock,
kinect-capture with the simulated rig ``default_rig(4, 1, "natural", seed)``, error-predict,
registrar, fuser) as supervised child processes on a free loopback port, with a fresh state
directory (the registrar starts unregistered and registers live). The evaluator joins the
mesh as a loopback peer, watches the registrations until every sensor is ``registered``, then
scores every fused frame of the next ``duration_s`` seconds against the simulator's truth
(published on the truth key; only the evaluator reads it).

The offline counterpart is the same pipeline in one process on simulated time
(:func:`run_offline`): the events of the capture source kinect-capture runs (the same
stream, chunk by chunk: the simulator's noise depends on its chunking, so this is what gives
the same frames; ``record_session`` steps 1 s chunks, another realisation), each frame rated
as error-predict rates it, given to the registrar core (a solve every second) and to the
:class:`~fusionkit.fusion.fuser.Fuser` core, which places a sensor while it is
``registered`` and fuses at its rate from the start. Ticks whose fused time falls in the
live window ``[T_reg, T_reg + duration_s)`` simulated seconds are scored (``T_reg``: the
simulated second by which the live registrar had registered every sensor and the live fuser
had fused a frame from every sensor, rounded up).

Both are scored alike: the user nearest the truth, the truth interpolated at the fused time
and moved into the main sensor's frame with its true pose, per-joint errors -> ``summarise``.
The verdict (:data:`RULE`): the means agree when their difference is at most two standard
errors of the difference (each mean's standard error from 1 s blocks of per-frame mean
errors) plus :data:`REGISTRATION_ALLOWANCE_CM` for the live registration differing from the
offline one. The comparison stands only when the live mesh kept real time in the window
(:data:`REAL_TIME_RULE`, from every service's counters at the window's start and end): on a
machine too busy for the services, kinect-capture skips frames already too late to send,
the fuser misses ticks and buffers drop frames, and the report says the live side was starved
instead of blaming the pipeline.

Live mesh time and simulated time differ by one shift (the capture source maps the rig's
epoch to its start time): the evaluator reads it from the main sensor's first body frames
(their ``seq`` gives the true capture time in the rig; their ``t_capture_ns`` is mesh time).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from fusionkit.errormodel.onnx_model import ErrorModel
from fusionkit.evaluation.fusion import Session, truth_at
from fusionkit.evaluation.online_live import (
    MOTION,
    PEOPLE,
    SENSORS,
    LiveRun,
    OnlineSpec,
    Progress,
    run_live,
)
from fusionkit.evaluation.online_scoring import (
    REGISTRATION_ALLOWANCE_CM,
    RULE,
    _nearest_user_errors,
    _registration_errors,
    _scored,
    input_timing_report,
    real_time,
    verdict,
)
from fusionkit.fusion.fuser import InputTiming
from fusionkit.fusion.settings import FuserSettings
from fusionkit.pipeline.offline import OfflinePipeline
from fusionkit.pipeline.schedule import (
    Tick,
    TickSchedule,
    delay_ns,
    fuse_time_ns,
    in_arrival_order,
    period_ns,
)
from fusionkit.sim.rig import RigSpec

if TYPE_CHECKING:
    from fusionkit.capture.base import CaptureEvent

__all__ = [
    "REGISTRATION_ALLOWANCE_CM",
    "RULE",
    "LiveRun",
    "OnlineSpec",
    "evaluate_online",
    "format_online",
    "run_live",
    "run_offline",
    "verdict",
]

OFFLINE_STAGE = (0.8, 1.0)


# -- scoring (both runs) ------------------------------------------------------------------------


def score_live(live: LiveRun, rig: RigSpec) -> dict | None:
    """The live fused frames of the window against the live truth (mesh time)."""
    world2main = rig.sensors[0].cam2world.inverse()
    a, b = live.window_ns
    tt = live.truth_t_ns
    truth = Session(rig, [], tt, live.truth_world)
    gap_ns = int(3e9 / rig.truth_hz)  # a lost truth frame or two is interpolated over
    t_ok, errs, total, seqs = [], [], 0, []
    for t, seq, users in live.frames:
        if not a <= t < b:
            continue
        total += 1
        seqs.append(seq)
        i = int(np.searchsorted(tt, t))
        if not 0 < i < len(tt) or tt[i] - tt[i - 1] > gap_ns:
            continue  # no truth around t: not scored (counted in frames, not frames_scored)
        e = _nearest_user_errors(users, truth_at(truth, np.array([t]), world2main)[0])
        if e is not None:
            t_ok.append(t)
            errs.append(e)
    s = _scored(t_ok, errs, total, a)
    if s is not None:
        seqs = sorted(seqs)
        s["frames_lost"] = int(seqs[-1] - seqs[0] + 1 - len(set(seqs))) if seqs else 0
    return s


# -- the offline counterpart ------------------------------------------------------------------


def run_offline(
    rig: RigSpec,
    registration_s: int,
    duration_s: float,
    model: ErrorModel,
    settings: FuserSettings,
    progress: Callable[[float], None] | None = None,
) -> dict:
    """The live mesh's pipeline in one process on simulated time, scored over the window
    ``[registration_s, registration_s + duration_s)`` simulated seconds (fused time).

    The events are those of the capture source kinect-capture runs (the same stream, chunk
    by chunk, so the same frames: the simulator's noise depends on its chunking), with the
    rig's epoch on the wall-time axis; each frame, stamped with its true capture time (what
    the mesh clock gives to about a millisecond), is rated as error-predict rates it and goes
    to the registrar core (a solve every ``solve_interval_s``, as the registrar service) and
    to the Fuser core, which gets every sensor's registration while it is ``registered`` (as
    the fuser service) and fuses at its rate from the start, ``delay_s`` behind the arrivals.
    """
    from fusionkit.capture.base import CapturedFrame, CapturedTruth
    from fusionkit.capture.sim import SimulatedRigSource
    from fusionkit.registration.registrar import RegistrarSettings

    main = rig.sensors[0].sensor_id
    clocks = {x.sensor_id: x.clock for x in rig.sensors}
    epoch = rig.epoch_ns
    a = epoch + registration_s * 1_000_000_000
    b = epoch + int((registration_s + duration_s) * 1e9)
    # the first tick fuses one period after the epoch; a tick's fused time is delay_s behind it
    first_tick = epoch + period_ns(settings.rate_hz) + delay_ns(settings.delay_s)
    schedule = TickSchedule(settings.rate_hz, first_tick)
    source = SimulatedRigSource(rig, start_wall_ns=epoch)  # wall time = simulated time
    pipeline = OfflinePipeline(model, settings, RegistrarSettings(main_sensor=main))
    fuser, placed = pipeline.fuser, pipeline.placed
    tt, tx, fused_t, fused_users = [], [], [], []
    registered_ns: int | None = None
    shown = epoch  # the progress shown
    timing_at_window = None  # the fuser's input timing when the window opened

    # every event and tick in time order, up to the tick that fuses at b
    for ev in in_arrival_order(schedule, source.events(), _due_ns, b + delay_ns(settings.delay_s)):
        if isinstance(ev, Tick):
            f = fuse_time_ns(ev.due_ns, settings.delay_s)
            if f >= a and timing_at_window is None:
                timing_at_window = fuser.input_timing.copy()
            fused = fuser.fuse(f)
            if f >= a:
                fused_t.append(f)
                fused_users.append([u.positions for u in fused.users])
            continue
        if isinstance(ev, CapturedTruth):
            ids = [int(i) for i in ev.frame.person_ids]
            if 0 in ids:
                tt.append(ev.frame.t_ns)
                tx.append(ev.frame.positions[ids.index(0)])
            continue
        if not isinstance(ev, CapturedFrame):  # images: this source has them off
            continue
        t_cap = clocks[ev.frame.sensor_id].true_ns(ev.frame.t_capture_ns)
        changed = pipeline.add(dataclasses.replace(ev.frame, t_capture_ns=t_cap))
        if changed and registered_ns is None and all(placed.get(s) is not None for s in clocks):
            registered_ns = t_cap
        if progress is not None and _due_ns(ev) - shown >= 1_000_000_000:  # every simulated s
            shown = _due_ns(ev)
            progress(min(max((shown - epoch) / (b - epoch), 0.0), 1.0))
    source.close()
    world2main = rig.sensors[0].cam2world.inverse()
    truth = truth_at(
        Session(rig, [], np.asarray(tt, dtype=np.int64), np.asarray(tx, dtype=np.float64)),
        np.asarray(fused_t, dtype=np.int64),
        world2main,
    )
    t_ok, errs = [], []
    for t, users, X in zip(fused_t, fused_users, truth, strict=True):
        e = _nearest_user_errors(users, X)
        if e is not None:
            t_ok.append(t)
            errs.append(e)
    out = _scored(t_ok, errs, len(fused_t), a) or {}
    out["registration"] = _registration_errors(
        rig, {s: t for s, t in placed.items() if t is not None}
    )
    out["seconds_to_registered"] = (
        None if registered_ns is None else round((registered_ns - epoch) / 1e9, 3)
    )
    out["input_timing"] = input_timing_report(
        fuser.input_timing.since(timing_at_window or InputTiming())
    )
    return out


def _due_ns(event: CaptureEvent) -> int:
    """When a capture event arrives (its ``due_ns``: wall time = simulated time here)."""
    assert event.due_ns is not None  # a simulated source paces every event
    return event.due_ns


# -- the whole evaluation ---------------------------------------------------------------------


def evaluate_online(
    spec: OnlineSpec,
    model: ErrorModel,
    progress: Progress | None = None,
    log_path: Path | None = None,
) -> dict:
    """The live run and its offline counterpart; the report (see the module docstring)."""
    t0 = time.monotonic()
    progress = progress or (lambda _s, _f: None)
    rig = spec.rig()
    live = run_live(spec, progress, log_path)
    online = score_live(live, rig)
    if online is not None:
        online["registration"] = _registration_errors(rig, live.registrations["final"])
        online["registration_when_registered"] = _registration_errors(
            rig, live.registrations["at_registered"]
        )
    lo, hi = OFFLINE_STAGE
    offline = run_offline(
        rig,
        live.registration_s,
        spec.duration_s,
        model,
        live.settings,
        lambda f: progress("offline", lo + (hi - lo) * f),
    )
    progress("offline", hi)
    report = {
        "spec": dataclasses.asdict(spec),
        "rig": {"sensors": SENSORS, "people": PEOPLE, "motion": MOTION, "seed": spec.seed},
        "settings": live.settings.to_dict(),
        "seconds_to_registered": round(live.registered_s, 3),
        # when the fuser first fused every sensor (the registrations had reached it)
        "seconds_to_fused_by_all": (
            None if live.fused_by_all_s is None else round(live.fused_by_all_s, 3)
        ),
        "window_s": [live.registration_s, live.registration_s + spec.duration_s],
        "online": online,
        "offline": offline or None,
        **verdict(online, offline),
        "real_time": real_time(
            live.stats_at_window, live.stats_window_end, (offline or {}).get("input_timing")
        ),
        "mesh": {
            "seconds_to_first_fused_frame": round(live.seconds_to_start, 2),
            "restarts": live.restarts,
            "status_changes": live.status_changes,
            "counters": live.stats,
        },
        "seconds": round(time.monotonic() - t0, 1),
    }
    return report


def _f(x, fmt: str = ".2f") -> str:
    return "–" if x is None or not math.isfinite(x) else format(x, fmt)


def _real_time_line(rt: dict) -> str:
    """One line on whether the live side had the CPU it needed (see REAL_TIME_RULE)."""
    lost = (
        f"kinect-capture skipped {rt['frames_stale']} late frames "
        f"({100 * rt['stale_share']:.1f} %), the fuser missed {rt['ticks_missed']} ticks "
        f"({100 * rt['missed_tick_share']:.1f} %), its inputs were read "
        f"{rt.get('read_ahead_beyond_offline_ms', 0.0):+.1f} ms further ahead of the sensors' "
        f"newest frames than offline, dropped from full buffers: {rt['dropped'] or 'none'}"
    )
    if rt["kept_real_time"]:
        return f"The live mesh kept real time in the window ({lost})."
    return (
        f"**The live mesh fell behind real time in the window** ({lost}): this machine was too "
        f"busy, so the live figure is not the mesh's accuracy and the comparison is void; run "
        f"it again on a quieter machine."
    )


def format_online(report: dict) -> str:
    """A short Markdown table of the report."""
    on, off = report["online"] or {}, report["offline"] or {}
    rows = [
        ("mean error (cm)", _f(on.get("mean_cm")), _f(off.get("mean_cm"))),
        ("SD (cm)", _f(on.get("sd_cm")), _f(off.get("sd_cm"))),
        (
            "SE of the mean, 1 s blocks (cm)",
            _f(on.get("se_cm"), ".3f"),
            _f(off.get("se_cm"), ".3f"),
        ),
        (
            "frames scored / in the window",
            f"{on.get('frames_scored', 0)} / {on.get('frames', 0)}",
            f"{off.get('frames_scored', 0)} / {off.get('frames', 0)}",
        ),
        (
            "seconds to registered",
            _f(report["seconds_to_registered"], ".1f"),
            _f(off.get("seconds_to_registered"), ".1f"),
        ),
    ]
    lines = [
        f"## fusionkit eval --online (seed {report['spec']['seed']}, window "
        f"{report['window_s'][0]:g}-{report['window_s'][1]:g} simulated s)",
        "",
        "| | online (live mesh) | offline (cores) |",
        "| --- | ---: | ---: |",
        *(f"| {a} | {b} | {c} |" for a, b, c in rows),
        "",
        f"Difference {_f(report['difference_cm'], '+.2f')} cm "
        f"({_f(100 * report['relative_difference'], '+.1f')} %), tolerance "
        f"{_f(report['tolerance_cm'])} cm: **{'agrees' if report['agrees'] else 'DISAGREES'}**.",
        "",
        f"Rule: {report['rule']}.",
        "",
        _real_time_line(report["real_time"]),
    ]
    return "\n".join(lines)
