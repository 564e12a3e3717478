"""bench_rating's part 2: the event-loop stall while a model is swapped. A uvloop loop runs a
1 ms ticker and a 4-sensor x 30 fps rating workload while ``ModelSlot.swap`` and the staged
variants of ``load_error_model`` run; the summary splits the ticker's lateness by swap kind and
by step (see ``bench_rating``'s docstring)."""

from __future__ import annotations

import asyncio
import dataclasses
import hashlib
import sys
import time
import types
from array import array

import numpy as np
import onnx
from benchutil import progress, stats
from rating_latency import FPS

from fusionkit.errormodel import onnx_model as om
from fusionkit.errormodel.onnx_model import ErrorModel, load_error_model
from fusionkit.errormodel.rating import rate_frame
from fusionkit.frames import BodyFrame
from fusionkit.heuristics import HeuristicsTracker
from fusionkit.mesh.messages import BodyFrameMsg
from fusionkit_services.error_predict.models import Candidate, ModelSlot, Serving
from fusionkit_services.error_predict.service import _info

STALL_LIMIT_MS = 5.0
TICK_S = 0.001
#: A ticker sample counts as "during a swap" when its late interval overlaps the swap widened by
#: this much on each side (the thread hop and the Serving assignment on the loop).
SWAP_MARGIN_S = 0.002
STEPS = (
    "onnx.load_from_string",
    "checker: SerializeToString",
    "checker: C check, full_check",
    "InferenceSession: Python setup",
    "InferenceSession: C++ constructor",
    "InferenceSession: initialize",
    "metadata + signature",
    "validation batches",
    "sha256 + ErrorModel",
)


def _timed_session(data: bytes, marks: list):
    """``onnx_model._session(data)``, split with a profile hook on this thread (hence a little
    slower) where ``InferenceSession.__init__`` calls into C++: the Python side up to the end of
    ``_register_ep_custom_ops``, then the C++ constructor (it parses the model bytes), then the
    C++ ``initialize_session`` (graph transforms, kernels; a pybind method, so a C call event)."""
    clock = time.perf_counter
    seen: dict[str, float] = {}

    def hook(frame, event, arg):
        if event == "return" and frame.f_code.co_name == "_register_ep_custom_ops":
            seen["constructor"] = clock()
        elif event.startswith("c_") and getattr(arg, "__name__", "") == "initialize_session":
            seen["initialize" if event == "c_call" else "initialized"] = clock()

    t0 = clock()
    sys.setprofile(hook)  # this thread only
    try:
        session = om._session(data)
    finally:
        sys.setprofile(None)
    t1 = clock()
    if {"constructor", "initialize", "initialized"} <= seen.keys():
        marks.append((STEPS[3], t0, seen["constructor"]))
        marks.append((STEPS[4], seen["constructor"], seen["initialize"]))
        marks.append((STEPS[5], seen["initialize"], seen["initialized"]))
        marks.append((STEPS[3], seen["initialized"], t1))  # binding the session: Python again
    else:  # another onnxruntime: no split
        marks.append((STEPS[3], t0, t1))
    return session


def staged_load(data: bytes, source: str, marks: list, *, check: bool = True) -> ErrorModel:
    """``load_error_model``'s steps one by one (``onnx_model._validate``'s order), each timed:
    ``marks`` gets (step, t_start, t_end) in perf_counter seconds. ``check=False``: without
    step 1 (onnx.load + onnx.checker), the what-if of a swap that leaves the graph checks to
    onnxruntime."""
    clock = time.perf_counter

    def step(name, fn):
        t0 = clock()
        r = fn()
        marks.append((name, t0, clock()))
        return r

    features = om._features()
    if check:
        proto = step(STEPS[0], lambda: onnx.load_from_string(data))
        # onnx.checker.check_model(proto) = serialise the proto again, then the C++ check.
        blob = step(STEPS[1], proto.SerializeToString)
        step(STEPS[2], lambda: onnx.checker.check_model(blob, full_check=True))
    session = _timed_session(data, marks)

    def meta_and_signature():
        md = dict(session.get_modelmeta().custom_metadata_map)
        meta = om._check_metadata(md, features)
        return meta, om._check_signature(session, features)

    meta, (in_name, out_name) = step(STEPS[6], meta_and_signature)

    def batches():
        run = om._runner(session, in_name, out_name)
        probe_x, probe_y = meta.pop("probe_x"), meta.pop("probe_y")
        for b in om._BATCH_SIZES:
            om._require_finite(run(probe_x[np.arange(b) % probe_x.shape[0]], f"{b} rows"), "")
        got = run(probe_x, "the golden probe").reshape(-1).astype(np.float64)
        if not om._close(got, probe_y).all():
            raise om.ModelRefused("golden probe differs")
        edge, _ = om._edge_rows(features)
        om._require_finite(run(edge, "edge rows"), "")

    step(STEPS[7], batches)

    def finish():
        info = om.ModelInfo(
            name=meta["name"],
            kind=meta["kind"],
            version=meta["version"],
            sha256=hashlib.sha256(data).hexdigest(),
            feature_names=features,
            metrics=meta["metrics"],
            source=source,
            n_features=len(features),
            training=meta["training"],
        )
        return ErrorModel(session, in_name, out_name, info)

    return step(STEPS[8], finish)


def standalone_costs(data: bytes, repeat: int) -> dict:
    """Median ms of the swap's parts run alone in the main thread (no loop), and of the
    checker without full_check (shape inference) for comparison."""
    proto = onnx.load_from_string(data)
    parts = {
        "load_error_model": lambda: load_error_model(data, source="standalone"),
        "onnx.load_from_string": lambda: onnx.load_from_string(data),
        "SerializeToString": proto.SerializeToString,
        "check_model(bytes, full_check=True)": lambda: onnx.checker.check_model(data, True),
        "check_model(bytes, full_check=False)": lambda: onnx.checker.check_model(data, False),
        "InferenceSession": lambda: om._session(data),
    }
    out = {}
    for name, fn in parts.items():
        times = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t0) * 1e3)
        out[name] = float(np.median(times))
    return out


def _schedule(frames: list[BodyFrame], seconds: float) -> list[tuple[float, BodyFrameMsg]]:
    """(due offset s, message) for ``seconds`` of a 30 fps stream per sensor, sensor i at phase
    i / N of the period; the recording repeats (capture times shifted) if it is too short."""
    by_sensor: dict[str, list[BodyFrame]] = {}
    for f in frames:
        by_sensor.setdefault(f.sensor_id, []).append(f)
    span_ns = max(f.t_capture_ns for f in frames) - min(f.t_capture_ns for f in frames)
    shift = span_ns + round(1e9 / FPS)
    n_frames = int(seconds * FPS) + 1
    out = []
    for i, (_sid, fs) in enumerate(sorted(by_sensor.items())):
        for k in range(n_frames):
            f = fs[k % len(fs)]
            if k >= len(fs):
                f = dataclasses.replace(f, t_capture_ns=f.t_capture_ns + (k // len(fs)) * shift)
            out.append(((k + i / len(by_sensor)) / FPS, BodyFrameMsg(f)))
    out.sort(key=lambda x: x[0])
    return out


async def swap_run(models: list[bytes], frames: list[BodyFrame], plan: dict) -> dict:
    loop = asyncio.get_running_loop()
    clock = time.perf_counter
    ctx = types.SimpleNamespace(name="error-predict", instance="bench")

    def describe(m):
        return _info(ctx, m)

    first = await asyncio.to_thread(load_error_model, models[0], source="model-a")
    slot = ModelSlot(Serving(first, describe(first)), describe)
    candidates = [Candidate(data, f"model-{'ab'[k]}") for k, data in enumerate(models)]
    n_swaps, quiet_s, settle_s = plan["swaps"], plan["quiet_s"], plan["settle_s"]
    total_s = 1.0 + 3 * (n_swaps + 1) * (quiet_s + settle_s + 0.2) + 2.0
    schedule = _schedule(frames, total_s)
    stop = asyncio.Event()
    tick_a, tick_b = array("d"), array("d")
    fr_due, fr_start, fr_end = array("d"), array("d"), array("d")
    tracker = HeuristicsTracker()

    async def ticker():
        while not stop.is_set():
            t0 = clock()
            await asyncio.sleep(TICK_S)
            tick_a.append(t0)
            tick_b.append(clock())

    async def workload(t_start: float):
        for due_off, msg in schedule:
            if stop.is_set():
                return
            due = t_start + due_off
            delay = due - clock()
            if delay > 0:
                await asyncio.sleep(delay)
            t0 = clock()
            rate_frame(tracker, slot.current.model, msg.frame)
            fr_due.append(due)
            fr_start.append(t0)
            fr_end.append(clock())

    t_start = clock()
    tasks = [loop.create_task(ticker()), loop.create_task(workload(t_start))]
    await asyncio.sleep(1.0)  # warm-up: the tracker's history, the loop's timers
    # One swap not counted: the first worker thread, first imports.
    await slot.swap(candidates[1])
    await asyncio.sleep(settle_s)
    quiet: list = []
    runs: dict[str, list] = {"swaps": [], "staged": [], "unchecked": []}
    n = 0  # swaps so far: the candidate alternates, so every swap changes the model
    for r in range(n_swaps):  # rounds: one swap of each kind, after a quiet window each
        for kind in runs:
            q0 = clock()
            await asyncio.sleep(quiet_s)
            quiet.append((q0, clock()))
            cand = candidates[n % 2]  # the warm-up swap left model b serving
            n += 1
            marks: list = []
            s0 = clock()
            if kind == "swaps":
                await slot.swap(cand)
            else:
                model = await asyncio.to_thread(
                    staged_load, cand.data, cand.source, marks, check=kind == "staged"
                )
                slot.current = Serving(model, describe(model))
            s1 = clock()
            runs[kind].append((s0, s1, marks))
            await asyncio.sleep(settle_s)
        progress(f"  swap round {r + 1}/{n_swaps} done")
    stop.set()
    await asyncio.gather(*tasks)
    return {
        "t0": t_start,
        "tick": (np.frombuffer(tick_a), np.frombuffer(tick_b)),
        "frames": (np.frombuffer(fr_due), np.frombuffer(fr_start), np.frombuffer(fr_end)),
        "quiet": quiet,
        **runs,
        "frames_rated": len(fr_due),
        "final_version": slot.current.info.version,
    }


def _overlaps(a: np.ndarray, b: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return (a < hi) & (b > lo)


def _within(a: np.ndarray, b: np.ndarray, windows) -> np.ndarray:
    m = np.zeros(a.shape, dtype=bool)
    for lo, hi in windows:
        m |= (a >= lo) & (b <= hi)
    return m


def _lat_stats_ms(late_s: np.ndarray) -> dict:
    """Count, mean, p50, p99, max of seconds, in ms."""
    return stats(late_s, 1e-3, "ms")


def summarise_swaps(raw: dict) -> dict:
    a, b = raw["tick"]
    late = b - a - TICK_S  # how late each wake-up was
    late_lo = a + TICK_S  # the late interval of a sample: [due, woke]
    due, start, end = raw["frames"]
    fr_delay, fr_cost = start - due, end - start
    quiet_m = _within(a, b, raw["quiet"])
    quiet_fm = _within(due, end, raw["quiet"])

    def during(windows):
        m, fm, per = np.zeros(a.shape, bool), np.zeros(due.shape, bool), []
        for lo, hi in windows:
            lo, hi = lo - SWAP_MARGIN_S, hi + SWAP_MARGIN_S
            mk = _overlaps(a, b, lo, hi)
            m |= mk
            fm |= _overlaps(due, end, lo, hi)
            per.append(float(late[mk].max() * 1e3) if mk.any() else float("nan"))
        return m, fm, per

    kinds = {}
    for kind in ("swaps", "staged", "unchecked"):
        windows = [(s0, s1) for s0, s1, _ in raw[kind]]
        m, fm, per = during(windows)
        dur = [(s1 - s0) * 1e3 for s0, s1 in windows]
        kinds[kind] = {
            "n": len(windows),
            "ticker": _lat_stats_ms(late[m]),
            "per_swap_max_ms": per,
            "per_swap_max_ms_p50": float(np.nanmedian(per)),
            "per_swap_max_ms_max": float(np.nanmax(per)),
            "frame_start_delay": _lat_stats_ms(fr_delay[fm]),
            "frame_rate_cost": _lat_stats_ms(fr_cost[fm]),
            "duration_ms_p50": float(np.median(dur)),
            "duration_ms_max": float(np.max(dur)),
            "duration_ms": dur,
        }
    quiet = {
        "ticker": _lat_stats_ms(late[quiet_m]),
        "frame_start_delay": _lat_stats_ms(fr_delay[quiet_fm]),
        "frame_rate_cost": _lat_stats_ms(fr_cost[quiet_fm]),
    }

    # Steps: how long the loop was blocked inside each step of the staged swaps: the overlap of
    # the ticker's late intervals [due, woke] with the step, summed, over the step's duration
    # (~1 when the loop could not run at all during the step, i.e. the step holds the GIL),
    # and the largest lateness of a wake-up whose late interval overlaps the step.
    def blocked(t0: float, t1: float) -> tuple[float, float]:
        ov = np.clip(np.minimum(b, t1) - np.maximum(late_lo, t0), 0.0, None)
        hit = ov > 0
        return float(ov.sum()), float(late[hit].max()) if hit.any() else 0.0

    def step_table(runs) -> dict:
        per_step: dict[str, dict[str, list]] = {}
        for s0, s1, marks in runs:
            # the thread hop there and back, with the Serving assignment on the loop
            hop = "thread hop + assignment"
            spans = [*marks, (hop, s0, marks[0][1]), (hop, marks[-1][2], s1)]
            this: dict[str, list[float]] = {}  # name -> [duration, blocked, max late], one swap
            for name, t0, t1 in spans:
                blk, mx = blocked(t0, t1)
                acc = this.setdefault(name, [0.0, 0.0, 0.0])
                acc[0], acc[1], acc[2] = acc[0] + (t1 - t0), acc[1] + blk, max(acc[2], mx)
            for name, (dur, blk, mx) in this.items():
                d = per_step.setdefault(
                    name, {"duration_ms": [], "blocked_ms": [], "max_late_ms": []}
                )
                d["duration_ms"].append(dur * 1e3)
                d["blocked_ms"].append(blk * 1e3)
                d["max_late_ms"].append(mx * 1e3)
        steps = {}
        for name, d in per_step.items():
            dur, blk, mx = (np.array(d[k]) for k in ("duration_ms", "blocked_ms", "max_late_ms"))
            steps[name] = {
                "duration_ms_p50": float(np.median(dur)),
                "duration_ms_max": float(dur.max()),
                "blocked_ms_p50": float(np.median(blk)),
                "blocked_share": float(blk.sum() / dur.sum()) if dur.sum() > 0 else None,
                "max_late_ms_p50": float(np.median(mx)),
                "max_late_ms_max": float(mx.max()),
            }
        return steps

    steps = step_table(raw["staged"])
    steps_unchecked = step_table(raw["unchecked"])
    # The same share in the quiet windows: what a free loop shows (timer granularity).
    quiet_blk = sum(blocked(lo, hi)[0] for lo, hi in raw["quiet"])
    quiet_len = sum(hi - lo for lo, hi in raw["quiet"])
    sw = kinds["swaps"]
    return {
        "quiet": quiet,
        **kinds,
        "steps": steps,
        "steps_unchecked": steps_unchecked,
        "quiet_blocked_share": quiet_blk / quiet_len if quiet_len > 0 else None,
        "check": {
            "limit_ms": STALL_LIMIT_MS,
            "worst_swap_max_ms": sw["per_swap_max_ms_max"],
            "median_swap_max_ms": sw["per_swap_max_ms_p50"],
            "passed": bool(sw["per_swap_max_ms_max"] < STALL_LIMIT_MS),
        },
        "switch_interval_ms": sys.getswitchinterval() * 1e3,
        "final_version": raw["final_version"],
    }


def timeline(raw: dict) -> dict:
    """Ticker lateness over the swap run, for the chart (thinned to what can be seen)."""
    a, b = raw["tick"]
    late = (b - a - TICK_S) * 1e3
    t = a - raw["t0"]
    keep = (late > 1.5) | (np.arange(late.size) % 25 == 0)
    return {
        "t_s": t[keep].round(4).tolist(),
        "late_ms": late[keep].round(3).tolist(),
        "swaps": [(s0 - raw["t0"], s1 - raw["t0"]) for s0, s1, _ in raw["swaps"]],
        "staged": [(s0 - raw["t0"], s1 - raw["t0"]) for s0, s1, _ in raw["staged"]],
        "unchecked": [(s0 - raw["t0"], s1 - raw["t0"]) for s0, s1, _ in raw["unchecked"]],
    }
