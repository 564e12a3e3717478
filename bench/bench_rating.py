"""Error model: rating latency per frame, and the event-loop stall while a model is swapped.

Run: python bench/bench_rating.py [--rounds N] [--swaps N] [--synthetic] [--model PATH]
                                  [--switch-interval MS] [--quick] [--json PATH] [--png PATH]

The model is ``models/error-boosting.onnx`` (the shipped default) when it exists; otherwise, and
with --synthetic, one is built here: a LightGBM gamma regressor, joint id categorical (column 0),
the 9 features in ``fusionkit.heuristics.FEATURES`` order, 300 trees x 31 leaves, trained on
feature rows of a simulated 6-person rig with a synthetic gamma-distributed error, exported with
``export_boosting``. A second model for the swaps is the same file with another
``fusionkit.model_version`` (same graph and size, another sha256), so every swap costs the same.

Figures printed (and written to --json / --png):

1. Rating latency per frame at 25, 150 and 1000 rows (1, 6 and 40 bodies): the service path,
   ``ErrorModel.predict(features).reshape(bodies, 25)`` as ``rate_frame()`` calls it, against a bare
   ``InferenceSession.run`` of a session of its own with the same options (intra 1, inter 1,
   sequential, spinning off) on the same float32 batch. Both run in the same rounds, the calls
   alternating one by one (and which goes first), over a pool of real feature batches (the
   tracker's output on simulated frames). p50 / p99 of each, their ratios, the median paired
   difference, and the check ``service <= 1.5 x bare`` at p50 and p99 (printed, not asserted).
   For information, the whole per-frame cost of the service on a 4-sensor stream (the tracker
   has history): ``BodyFrameMsg.decode``, ``HeuristicsTracker.features``, predict,
   ``RatedFrameMsg(...).encode()``, for 1-body and 6-body frames.

2. Event-loop stall during a swap. In a uvloop loop: a ticker task that sleeps 1 ms and records
   how late it wakes; a workload that rates a 4-sensor, 30 fps stream (``rate_frame()``: features +
   predict, on the loop, each sensor with its own phase); and --swaps rounds of three swaps,
   each after a quiet window, alternating the two models so every swap changes the model:

   * ``ModelSlot.swap(candidate)``: what the service runs (``load_error_model`` in a worker
     thread via ``asyncio.to_thread``, then the Serving assignment on the loop);
   * staged: the steps of ``load_error_model`` one by one in the worker thread, each timed
     (onnx.load, the checker's re-serialisation and its C++ check, InferenceSession split into
     its Python setup, C++ constructor and initialize_session, metadata + signature, the
     validation batches; built from the private helpers of ``fusionkit.errormodel.onnx_model``
     in ``_validate``'s order);
   * unchecked: the same without onnx.load + onnx.checker (a what-if, not what the service does).

   Ticker lateness during each kind of swap vs in the quiet windows of the same run (max, p99,
   the max of each swap), the frames' start delay, the swap duration, and the check ``max
   lateness during a ModelSlot.swap < 5 ms``. Per step: its duration, how long the loop was
   blocked inside it (the ticker's late time overlapping the step) and that as a share of the
   duration: about 1 means the loop could not run at all during the step, i.e. the step holds
   the GIL; a free loop shows about 0.3 (uvloop's millisecond timers and the rating). Also the
   parts timed alone in the main thread. --switch-interval sets ``sys.setswitchinterval``.

The machine load (os.getloadavg, and the CPU other processes used during each part, from
/proc/stat) is recorded: other agents run tests and training on these 2 cores, so read the
same-run ratios. Progress goes to stderr. --quick: a short smoke run, outputs in the temp dir.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import datetime
import hashlib
import json
import os
import platform
import sys
import tempfile
import time
import types
from array import array
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import uvloop
from benchutil import cpu_s, progress, system_busy_s, versions

from fusionkit.errormodel import onnx_model as om
from fusionkit.errormodel.onnx_model import ErrorModel, ModelMeta, load_error_model
from fusionkit.errormodel.rating import rate_frame
from fusionkit.frames import BodyFrame
from fusionkit.heuristics import FEATURES, HeuristicsTracker
from fusionkit.mesh.messages import BodyFrameMsg, RatedFrameMsg
from fusionkit.skeleton import JOINT_COUNT
from fusionkit_services.error_predict.models import Candidate, ModelSlot, Serving
from fusionkit_services.error_predict.service import _info

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_MODEL = ROOT / "models" / "error-boosting.onnx"
DEFAULT_JSON = ROOT / "docs" / "bench-rating.json"
DEFAULT_PNG = ROOT / "docs" / "img" / "bench-rating.png"

#: (rows, bodies) of the latency batches.
BATCHES = ((25, 1), (150, 6), (1000, 40))
RATIO_LIMIT = 1.5
STALL_LIMIT_MS = 5.0
FPS = 30
N_SENSORS = 4
TICK_S = 0.001
#: The synthetic model (the shape of the shipped one: train.BoostingParams has 31 leaves).
SYN_TREES, SYN_LEAVES, SYN_ROWS = 300, 31, 60_000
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


class _LoadMeter:
    """CPU used by other processes over an interval, in cores (from /proc/stat)."""

    def __enter__(self) -> _LoadMeter:
        self.t0, self.busy0, self.cpu0 = time.monotonic(), system_busy_s(), cpu_s()
        self.load_before = os.getloadavg()
        return self

    def __exit__(self, *exc) -> None:
        wall = time.monotonic() - self.t0
        busy, ours = system_busy_s() - self.busy0, cpu_s() - self.cpu0
        self.result = {
            "wall_s": round(wall, 2),
            "loadavg_before": [round(x, 2) for x in self.load_before],
            "loadavg_after": [round(x, 2) for x in os.getloadavg()],
            "other_cores": round(max(busy - ours, 0.0) / wall, 3) if wall > 0 else None,
            "bench_cores": round(ours / wall, 3) if wall > 0 else None,
        }


def _pct(values, q: float) -> float:
    v = np.asarray(values, dtype=np.float64)
    return float(np.percentile(v, q)) if v.size else float("nan")


def _stats_us(values_ns) -> dict:
    v = np.asarray(values_ns, dtype=np.float64) / 1e3
    return {
        "n": int(v.size),
        "p50_us": _pct(v, 50),
        "p99_us": _pct(v, 99),
        "max_us": float(v.max()) if v.size else float("nan"),
    }


# ============================================================================ simulated frames


def simulate_frames(n_people: int, seconds: float, seed: int = 0) -> list[BodyFrame]:
    """Body frames of a 4-sensor default rig with ``n_people``, in capture order."""
    from fusionkit.sim.rig import RigSimulator, default_rig

    sim = RigSimulator(default_rig(n_sensors=N_SENSORS, n_people=n_people, seed=seed))
    frames: list[BodyFrame] = []
    while sim.time_s < seconds - 1e-9:
        chunk = sim.step(min(10.0, seconds - sim.time_s))
        frames += [f for s in chunk.sensors.values() for f in s.body_frames()]
    return sorted(frames, key=lambda f: (f.t_capture_ns, f.sensor_id))


def stream_features(frames: list[BodyFrame]) -> list[np.ndarray]:
    """What a fresh tracker computes for each frame of the stream, in order."""
    tracker = HeuristicsTracker()
    return [tracker.features(f) for f in frames]


# ============================================================================ models


def build_synthetic_model(frames: list[BodyFrame], seed: int = 0) -> bytes:
    """A representative boosting model (see the module doc), as validated ONNX bytes."""
    import lightgbm as lgb

    rng = np.random.default_rng(seed)
    X = np.concatenate([x for x in stream_features(frames) if len(x)])
    X = X[rng.permutation(len(X))[:SYN_ROWS]]
    joint = X[:, 0].astype(np.int64)
    # A plausible error in cm: joint-dependent, worse when inferred, far, off-axis, jittery.
    mu = (
        1.0
        + 0.35 * (joint % 7)
        + 0.8 * (X[:, 1] < 2)
        + 0.4 * X[:, 2]
        + 1.5 * np.maximum(X[:, 3] - 0.8, 0.0)
        + 0.01 * X[:, 5]
        + 0.02 * X[:, 6]
        + 0.05 * X[:, 7]
    )
    y = rng.gamma(4.0, mu / 4.0)
    model = lgb.LGBMRegressor(
        objective="gamma",
        n_estimators=SYN_TREES,
        num_leaves=SYN_LEAVES,
        learning_rate=0.05,
        min_child_samples=20,
        n_jobs=1,
        random_state=seed,
        deterministic=True,
        force_row_wise=True,
        verbose=-1,
    ).fit(X, y, categorical_feature=[0])
    meta = ModelMeta(
        name="bench-synthetic-boosting",
        kind="boosting",
        version="bench.1",
        training={"synthetic": True, "rows": int(len(X)), "source": "bench/bench_rating.py"},
        metrics={},
    )
    proto = om.export_boosting(model, meta=meta, probe_x=X[:50])
    return proto.SerializeToString()


def second_model(data: bytes) -> bytes:
    """The same model under another version: same graph and size, another sha256."""
    proto = onnx.load_from_string(data)
    for p in proto.metadata_props:
        if p.key == om.K_VERSION:
            p.value = f"{p.value}+swap-b"
    return proto.SerializeToString()


def describe_model(data: bytes, model: ErrorModel, source: str) -> dict:
    proto = onnx.load_from_string(data)
    trees = leaves = 0
    ops = []
    for node in proto.graph.node:
        ops.append(node.op_type)
        attrs = {a.name: a for a in node.attribute}
        if node.op_type == "TreeEnsembleRegressor":
            trees += len(set(attrs["nodes_treeids"].ints))
            leaves += sum(m == b"LEAF" for m in attrs["nodes_modes"].strings)
        elif node.op_type == "TreeEnsemble":  # ai.onnx.ml opset 5
            trees += len(attrs["tree_roots"].ints)
            leaves += len(attrs["leaf_targetids"].ints)
    i = model.info
    return {
        "source": source,
        "name": i.name,
        "kind": i.kind,
        "version": i.version,
        "trees": trees,
        "leaves": leaves,
        "leaves_per_tree": round(leaves / trees, 1) if trees else None,
        "ops": ops,
        "bytes": len(data),
        "sha256": i.sha256,
    }


def session_options_of(sess: ort.InferenceSession) -> dict:
    so = sess.get_session_options()
    return {
        "intra_op_num_threads": so.intra_op_num_threads,
        "inter_op_num_threads": so.inter_op_num_threads,
        "execution_mode": str(so.execution_mode).rsplit(".", 1)[-1],
        "allow_spinning": so.get_session_config_entry("session.intra_op.allow_spinning"),
        "graph_optimization_level": str(so.graph_optimization_level).rsplit(".", 1)[-1],
    }


def bare_session(data: bytes) -> ort.InferenceSession:
    """A plain session with the service's options (notes §3), built here, not by the library."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.log_severity_level = 3
    return ort.InferenceSession(data, sess_options=so, providers=["CPUExecutionProvider"])


# ============================================================================ 1. latency


def batch_pools(feats_1p: list[np.ndarray], feats_6p: list[np.ndarray], size: int) -> dict:
    """Up to ``size`` distinct real feature batches per row count (float32, C-contiguous)."""
    skip = 2 * FPS * N_SENSORS  # the first 2 s: let the tracker build its history
    one = [x for x in feats_1p[skip:] if len(x) == 25]
    six = [x for x in feats_6p[skip:] if len(x) == 150]
    bodies = np.concatenate([x for x in feats_6p[skip:] if len(x)])
    forty = [
        np.ascontiguousarray(bodies[k * 1000 : (k + 1) * 1000])
        for k in range(min(size, len(bodies) // 1000))
    ]
    step1, step6 = max(len(one) // size, 1), max(len(six) // size, 1)
    pools = {25: one[::step1][:size], 150: six[::step6][:size], 1000: forty}
    for rows, pool in pools.items():
        if not pool:
            raise RuntimeError(f"no {rows}-row feature batches in the simulated stream")
        assert all(x.dtype == np.float32 and x.flags.c_contiguous for x in pool)
    return pools


def run_latency(model: ErrorModel, bare: ort.InferenceSession, pools: dict, plan: dict) -> dict:
    """Rounds of paired calls; per size the per-call times (ns) of both variants."""
    in_name, out_names = bare.get_inputs()[0].name, [bare.get_outputs()[0].name]
    predict, run = model.predict, bare.run
    clock = time.perf_counter_ns
    rounds = plan["rounds"]
    out = {
        rows: {"service": array("q"), "bare": array("q"), "round_p50": []} for rows, _ in BATCHES
    }
    for rows, bodies in BATCHES:  # warm-up: both sessions, every batch of the pool
        for X in pools[rows]:
            predict(X).reshape(bodies, JOINT_COUNT)
            run(out_names, {in_name: X})
    for r in range(rounds):
        order = BATCHES if r % 2 == 0 else BATCHES[::-1]
        for rows, bodies in order:
            pool, calls = pools[rows], plan["calls"][rows]
            svc, bar = array("q"), array("q")
            for k in range(calls):
                X = pool[k % len(pool)]
                if k % 2 == 0:
                    t0 = clock()
                    predict(X).reshape(bodies, JOINT_COUNT)
                    t1 = clock()
                    run(out_names, {in_name: X})
                    t2 = clock()
                    svc.append(t1 - t0)
                    bar.append(t2 - t1)
                else:
                    t0 = clock()
                    run(out_names, {in_name: X})
                    t1 = clock()
                    predict(X).reshape(bodies, JOINT_COUNT)
                    t2 = clock()
                    bar.append(t1 - t0)
                    svc.append(t2 - t1)
            out[rows]["service"].extend(svc)
            out[rows]["bare"].extend(bar)
            out[rows]["round_p50"].append((_pct(svc, 50) / 1e3, _pct(bar, 50) / 1e3))
        progress(f"  latency round {r + 1}/{rounds} done")
    return out


def summarise_latency(raw: dict) -> dict:
    res = {}
    for rows, bodies in BATCHES:
        d = raw[rows]
        svc = np.frombuffer(d["service"], dtype=np.int64)
        bar = np.frombuffer(d["bare"], dtype=np.int64)
        s, b = _stats_us(svc), _stats_us(bar)
        ratio_p50, ratio_p99 = s["p50_us"] / b["p50_us"], s["p99_us"] / b["p99_us"]
        round_ratios = [sv / bv for sv, bv in d["round_p50"]]
        res[str(rows)] = {
            "rows": rows,
            "bodies": bodies,
            "service": s,
            "bare": b,
            "ratio_p50": ratio_p50,
            "ratio_p99": ratio_p99,
            "round_ratio_p50_range": [min(round_ratios), max(round_ratios)],
            "paired_overhead_p50_us": float(np.median(svc - bar) / 1e3),
            "per_row_us_bare_p50": b["p50_us"] / rows,
            "check": {
                "limit": RATIO_LIMIT,
                "passed": bool(ratio_p50 <= RATIO_LIMIT and ratio_p99 <= RATIO_LIMIT),
            },
        }
    return res


def run_breakdown(model: ErrorModel, serving_info, streams: dict[int, list[BodyFrame]]) -> dict:
    """decode -> features -> predict -> encode per frame of each stream, timed per step."""
    clock = time.perf_counter_ns
    ref = serving_info.ref()
    res = {}
    for n_people, frames in streams.items():
        payloads = [BodyFrameMsg(f, t_sent_ns=time.time_ns()).encode() for f in frames]
        tracker = HeuristicsTracker()
        skip = 2 * FPS * N_SENSORS
        steps = {k: array("q") for k in ("decode", "features", "predict", "encode", "total")}
        sizes = array("q")
        for i, payload in enumerate(payloads):
            t0 = clock()
            msg = BodyFrameMsg.decode(payload)
            t1 = clock()
            feats = tracker.features(msg.frame)
            t2 = clock()
            nb = len(msg.frame.bodies)
            if nb:
                errors = model.predict(feats).reshape(nb, JOINT_COUNT)
            else:
                errors = np.zeros((0, JOINT_COUNT))
            t3 = clock()
            RatedFrameMsg(
                frame=msg.frame,
                errors_cm=errors,
                model=ref,
                t_sent_ns=msg.t_sent_ns,
                t_rated_ns=time.time_ns(),
            ).encode()
            t4 = clock()
            if i < skip or nb != n_people:
                continue
            for k, v in zip(steps, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t4 - t0), strict=True):
                steps[k].append(v)
            sizes.append(len(payload))
        res[str(n_people)] = {
            "bodies": n_people,
            "frames_in_stream": len(frames),
            "frames_measured": len(sizes),
            "payload_bytes_median": float(np.median(sizes)) if len(sizes) else None,
            "steps": {k: _stats_us(v) for k, v in steps.items()},
        }
    return res


# ============================================================================ 2. swap stall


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


async def _swap_run(models: list[bytes], frames: list[BodyFrame], plan: dict) -> dict:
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
    v = late_s * 1e3
    return {
        "n": int(v.size),
        "p50_ms": _pct(v, 50),
        "p99_ms": _pct(v, 99),
        "max_ms": float(v.max()) if v.size else float("nan"),
    }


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


# ============================================================================ report


def _share(d: dict) -> str:
    return "-" if d["blocked_share"] is None else f"{d['blocked_share']:.2f}"


def print_report(res: dict) -> None:
    m = res["model"]
    print(
        f"Model: {m['name']} ({m['kind']}, version {m['version']}), {m['trees']} trees x "
        f"{m['leaves_per_tree']} leaves, {m['bytes']:,} bytes, sha256 {m['sha256'][:12]}"
    )
    print(f"  from {m['source']}; swaps alternate it with the same file re-versioned")
    so = res["session_options"]
    print(
        "  session options (service and bare): intra {intra_op_num_threads}, inter "
        "{inter_op_num_threads}, {execution_mode}, allow_spinning {allow_spinning}, "
        "{graph_optimization_level}".format(**so["service"])
        + ("" if so["service"] == so["bare"] else f"  MISMATCH bare: {so['bare']}")
    )
    lat, cfg = res["latency"], res["config"]
    print()
    print(
        f"1. Rating latency per frame, {cfg['rounds']} interleaved rounds (service and bare calls "
        "alternate), us:"
    )
    print(
        "  rows bodies  calls   bare p50    p99   service p50    p99   ratio p50   p99  "
        "[round p50 ratios]  paired +us  check"
    )
    for d in lat.values():
        s, b = d["service"], d["bare"]
        lo, hi = d["round_ratio_p50_range"]
        print(
            f"  {d['rows']:4d} {d['bodies']:6d} {s['n']:6d} {b['p50_us']:10.1f} "
            f"{b['p99_us']:6.0f} {s['p50_us']:13.1f} {s['p99_us']:6.0f} {d['ratio_p50']:11.3f} "
            f"{d['ratio_p99']:5.2f}  [{lo:.3f}-{hi:.3f}]  {d['paired_overhead_p50_us']:+10.1f}  "
            f"{'PASS' if d['check']['passed'] else 'FAIL'}"
        )
    ok = all(d["check"]["passed"] for d in lat.values())
    print(
        f"  target: service <= {RATIO_LIMIT} x bare at p50 and p99 -> "
        f"{'PASS' if ok else 'FAIL'}  (bare per row: "
        + ", ".join(f"{d['per_row_us_bare_p50']:.2f}" for d in lat.values())
        + " us at 25/150/1000 rows)"
    )
    print()
    print(
        "   Per-frame cost of error-predict, 4-sensor stream after 2 s (the tracker has "
        "history), us p50 / p99:"
    )
    print("  frame      frames      decode    features     predict      encode       total")
    for d in res["breakdown"].values():
        st = d["steps"]
        cells = "".join(
            f" {st[k]['p50_us']:6.0f} /{st[k]['p99_us']:4.0f}"
            for k in ("decode", "features", "predict", "encode", "total")
        )
        label = f"{d['bodies']} bod{'y  ' if d['bodies'] == 1 else 'ies'}"
        print(f"  {label} {d['frames_measured']:7d} {cells}")
    for d in res["breakdown"].values():
        tot = d["steps"]["total"]["p50_us"]
        print(
            f"  ({d['bodies']}-body frames: {d['payload_bytes_median']:.0f}-byte payloads; "
            f"4 sensors x 30 fps of them cost {tot * 120 / 1e6 * 100:.1f} % of a core)"
        )
    sw = res["swap"]
    n = sw["swaps"]["n"]
    print()
    print(
        f"2. Event-loop stall during a swap (uvloop; a ticker sleeping {TICK_S * 1e3:g} ms; "
        f"{N_SENSORS} sensors x {FPS} fps rated on the loop; {n} rounds of 3 swaps alternating "
        "two models, each after a quiet window of the same run):"
    )
    print(
        "                                   ticker: wake-ups  late p50   p99    max | per swap max:"
        " p50    max | frame delay p99   max | swap p50   max ms"
    )
    rows = (
        ("no swap (quiet windows)", sw["quiet"], None),
        ("ModelSlot.swap", sw["swaps"], sw["swaps"]),
        ("staged (steps timed)", sw["staged"], sw["staged"]),
        ("staged, no onnx.load+checker", sw["unchecked"], sw["unchecked"]),
    )
    for label, d, k in rows:
        x, f = d["ticker"], d["frame_start_delay"]
        per = f"{k['per_swap_max_ms_p50']:7.2f} {k['per_swap_max_ms_max']:6.2f}" if k else " " * 14
        dur = f"{k['duration_ms_p50']:9.1f} {k['duration_ms_max']:5.1f}" if k else ""
        print(
            f"  {label:<30} {x['n']:19d} {x['p50_ms']:9.2f} {x['p99_ms']:6.2f} {x['max_ms']:6.2f} |"
            f"{' ' * 14}{per} | {f['p99_ms']:15.2f} {f['max_ms']:5.2f} |{dur}"
        )
    chk = sw["check"]
    print(
        f"  target: stall (max ticker lateness during a ModelSlot.swap) < {STALL_LIMIT_MS:g} ms -> "
        f"{'PASS' if chk['passed'] else 'FAIL'} (worst swap {chk['worst_swap_max_ms']:.2f} ms, "
        f"median swap {chk['median_swap_max_ms']:.2f} ms; "
        f"quiet max {sw['quiet']['ticker']['max_ms']:.2f} ms)"
    )
    print()
    print(
        f"   The steps of load_error_model in the {n} staged swaps (each timed in the worker "
        "thread), with the ticker running:"
    )
    print(
        f"  {'':<34} {'---------------------- staged swaps -----------------------':<72}"
        "-- without checker --"
    )
    print(
        f"  {'step':<34} duration p50  max ms  loop blocked p50 ms  share  "
        "max late p50  max ms   share  max late p50"
    )
    un = sw["steps_unchecked"]
    for name, d in sw["steps"].items():
        u = un.get(name)
        print(
            f"  {name:<34} {d['duration_ms_p50']:12.2f} {d['duration_ms_max']:7.2f} "
            f"{d['blocked_ms_p50']:20.2f} {_share(d):>6} {d['max_late_ms_p50']:13.2f} "
            f"{d['max_late_ms_max']:7.2f}   "
            + (f"{_share(u):>5} {u['max_late_ms_p50']:13.2f}" if u else f"{'-':>5} {'-':>13}")
        )
    print(
        "  (blocked = the ticker's late time inside the step; share = blocked / duration: ~1 = the "
        f"loop could not run during the step, it holds the GIL; a free loop shows "
        f"{sw['quiet_blocked_share']:.2f} (timer granularity + rating); switch interval "
        f"{sw['switch_interval_ms']:g} ms)"
    )
    alone = sw["standalone_ms"]
    print(
        "  alone in the main thread (no loop, median ms): "
        + ", ".join(f"{k} {v:.1f}" for k, v in alone.items())
    )
    ld = res["load"]
    print()
    print(
        f"Load average (1/5/15 min) before {ld['loadavg_start']}, after {ld['loadavg_end']}; "
        f"CPU of other processes: latency {ld['latency']['other_cores']} cores, breakdown "
        f"{ld['breakdown']['other_cores']}, swaps {ld['swap']['other_cores']} (of {os.cpu_count()})"
    )


def plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(12, 8))
    (ax1, ax2), (ax3, ax4) = axes
    lat = list(res["latency"].values())
    x = np.arange(len(lat))
    bars = (
        ("bare", "p50", "#9ecae1"),
        ("bare", "p99", "#3182bd"),
        ("service", "p50", "#fdae6b"),
        ("service", "p99", "#e6550d"),
    )
    for j, (mode, q, color) in enumerate(bars):
        vals = [d[mode][f"{q}_us"] / 1e3 for d in lat]
        pos = x + (j - 1.5) * 0.2
        ax1.bar(pos, vals, 0.2, color=color, label=f"{mode} {q}")
        for px, v in zip(pos, vals, strict=True):
            ax1.text(px, v, f"{v:.2f}", ha="center", va="bottom", fontsize=6)
    ax1.set_yscale("log")
    ax1.set_xticks(
        x,
        [f"{d['rows']} rows ({d['bodies']} bod.)\nratio p50 {d['ratio_p50']:.2f}" for d in lat],
        fontsize=8,
    )
    ax1.set_ylabel("ms per frame (log)")
    ax1.set_title("1. Rating latency: ErrorModel.predict vs bare session.run", fontsize=9)
    ax1.legend(fontsize=7)

    bd = list(res["breakdown"].values())
    parts = (
        ("decode", "#6baed6"),
        ("features", "#74c476"),
        ("predict", "#fd8d3c"),
        ("encode", "#9e9ac8"),
    )
    bottom = np.zeros(len(bd))
    for k, color in parts:
        vals = np.array([d["steps"][k]["p50_us"] / 1e3 for d in bd])
        ax2.bar(np.arange(len(bd)), vals, 0.5, bottom=bottom, color=color, label=k)
        for i, v in enumerate(vals):
            ax2.text(i, bottom[i] + v / 2, f"{v:.2f}", ha="center", va="center", fontsize=7)
        bottom += vals
    ax2.set_xticks(np.arange(len(bd)), [f"{d['bodies']}-body frame" for d in bd])
    ax2.set_ylabel("ms per frame (p50 of each step)")
    ax2.set_title("Per-frame cost of error-predict", fontsize=9)
    ax2.legend(fontsize=7)

    tl = res["swap_timeline"]
    for s0, s1 in tl["swaps"]:
        ax3.axvspan(s0, s1, color="#fcbba1", lw=0)
    for s0, s1 in tl["staged"]:
        ax3.axvspan(s0, s1, color="#c6dbef", lw=0)
    for s0, s1 in tl["unchecked"]:
        ax3.axvspan(s0, s1, color="#c7e9c0", lw=0)
    t_s, late_ms = np.array(tl["t_s"]), np.array(tl["late_ms"])
    top = 30.0
    over = late_ms > top
    ax3.plot(t_s[~over], late_ms[~over], ".", ms=2, color="k")
    ax3.plot(t_s[over], np.full(over.sum(), top), "^", ms=4, color="k")
    ax3.set_ylim(-1.5, top + 1.5)
    ax3.axhline(STALL_LIMIT_MS, color="r", ls="dotted", lw=1)
    ax3.set_xlabel("s (red: ModelSlot.swap, blue: staged, green: staged without onnx checker)")
    ax3.set_ylabel("ticker lateness (ms)")
    ax3.set_title(
        "2. Event-loop lateness (1 ms ticker) during the swap run\n(every 25th wake-up and all "
        f"late by > 1.5 ms; ^ = over {top:g} ms)",
        fontsize=8,
    )

    steps = res["swap"]["steps"]
    names = list(steps)[::-1]
    ys = np.arange(len(names))
    dur = [steps[n]["duration_ms_p50"] for n in names]
    blk = [steps[n]["blocked_ms_p50"] for n in names]
    ax4.barh(ys + 0.2, dur, 0.4, color="#bdbdbd", label="step duration (p50)")
    ax4.barh(ys - 0.2, blk, 0.4, color="#e6550d", label="event loop blocked in the step (p50)")
    for i in range(len(names)):
        ax4.text(dur[i], i + 0.2, f" {dur[i]:.1f}", va="center", fontsize=6)
        ax4.text(blk[i], i - 0.2, f" {blk[i]:.1f}", va="center", fontsize=6)
    ax4.set_yticks(ys, names, fontsize=7)
    ax4.set_xlabel(
        "ms (staged swaps; free loop: blocked ≈ "
        f"{res['swap']['quiet_blocked_share']:.2f} x duration)"
    )
    ax4.set_title("Which step of load_error_model blocks the loop", fontsize=9)
    ax4.legend(fontsize=7, loc="lower right")
    m = res["model"]
    fig.suptitle(
        f"FusionKit error model {m['name']} ({m['trees']} trees, {m['bytes'] / 1e6:.2f} MB), "
        f"{res['date'][:10]}, load {res['load']['loadavg_start'][0]:.1f}",
        fontsize=9,
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, help="latency rounds (10)")
    parser.add_argument("--swaps", type=int, help="swap rounds (10; 3 swaps each)")
    default_model = DEFAULT_MODEL.relative_to(ROOT)
    parser.add_argument("--model", type=Path, help=f"model file ({default_model})")
    parser.add_argument("--synthetic", action="store_true", help="build the synthetic model")
    parser.add_argument(
        "--switch-interval",
        type=float,
        metavar="MS",
        help="sys.setswitchinterval for the run, ms (Python's default: 5)",
    )
    parser.add_argument("--quick", action="store_true", help="smoke run, outputs in the temp dir")
    parser.add_argument("--json", type=Path, help=f"result file ({DEFAULT_JSON.relative_to(ROOT)})")
    parser.add_argument("--png", type=Path, help=f"chart ({DEFAULT_PNG.relative_to(ROOT)})")
    args = parser.parse_args(argv)
    quick = args.quick
    tmp = Path(tempfile.gettempdir())
    json_path = args.json or (tmp / "bench-rating-quick.json" if quick else DEFAULT_JSON)
    png_path = args.png or (tmp / "bench-rating-quick.png" if quick else DEFAULT_PNG)
    scale = 0.2 if quick else 1.0
    plan = {
        "rounds": args.rounds or (2 if quick else 10),
        "calls": {25: int(1000 * scale), 150: int(300 * scale), 1000: int(100 * scale)},
        "pool": 64,
        "swaps": args.swaps or (3 if quick else 10),
        "quiet_s": 0.5 if quick else 1.0,
        "settle_s": 0.3,
    }

    if args.switch_interval is not None:
        sys.setswitchinterval(args.switch_interval / 1e3)
    load_start = os.getloadavg()
    progress(f"load average {load_start}; simulating 4-sensor streams (1 and 6 people)")
    sim_s = 6.0 if quick else 20.0
    frames_1p = simulate_frames(1, sim_s, seed=0)
    frames_6p = simulate_frames(6, sim_s / 2, seed=1)

    model_path = args.model or DEFAULT_MODEL
    if not args.synthetic and model_path.is_file():
        data, source = model_path.read_bytes(), str(model_path)
    else:
        why = "--synthetic" if args.synthetic else f"{model_path} does not exist"
        progress(f"building the synthetic model ({why}): {SYN_TREES} trees x {SYN_LEAVES} leaves")
        data = build_synthetic_model(frames_6p)
        source = f"synthetic, built by the benchmark ({why})"
    model = load_error_model(data, source=source)
    info = describe_model(data, model, source)
    data_b = second_model(data)
    progress(
        f"model {info['name']} {info['version']}: {info['trees']} trees, {info['bytes']:,} bytes, "
        f"sha256 {info['sha256'][:12]} ({source})"
    )
    bare = bare_session(data)
    options = {
        "service": session_options_of(model._session),
        "bare": session_options_of(bare),
    }

    progress("features of the simulated streams")
    feats_1p, feats_6p = stream_features(frames_1p), stream_features(frames_6p)
    pools = batch_pools(feats_1p, feats_6p, plan["pool"])
    progress(f"1. latency: {plan['rounds']} rounds x {plan['calls']} paired calls")
    with _LoadMeter() as lm_lat:
        lat = summarise_latency(run_latency(model, bare, pools, plan))
    progress("   per-frame breakdown (decode, features, predict, encode)")
    ctx = types.SimpleNamespace(name="error-predict", instance="bench")
    with _LoadMeter() as lm_bd:
        breakdown = run_breakdown(model, _info(ctx, model), {1: frames_1p, 6: frames_6p})
    progress(f"2. swap stall: {plan['swaps']} rounds of 3 swaps (slot, staged, unchecked)")
    with _LoadMeter() as lm_sw, asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
        raw = runner.run(_swap_run([data, data_b], frames_1p, plan))
    swap = summarise_swaps(raw)
    swap["standalone_ms"] = standalone_costs(data, 5 if quick else 15)
    load_end = os.getloadavg()

    res = {
        "benchmark": "bench/bench_rating.py",
        "command": "python bench/bench_rating.py" + "".join(f" {a}" for a in sys.argv[1:]),
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
        },
        "versions": versions(
            "onnxruntime", "onnx", "onnxmltools", "lightgbm", "uvloop", "orjson", "numpy"
        ),
        "config": {
            "quick": quick,
            **{k: v for k, v in plan.items() if k != "calls"},
            "calls_per_round": {str(k): v for k, v in plan["calls"].items()},
            "batches": [{"rows": r, "bodies": b} for r, b in BATCHES],
            "features": list(FEATURES),
            "tick_s": TICK_S,
            "fps": FPS,
            "sensors": N_SENSORS,
            "swap_margin_s": SWAP_MARGIN_S,
            "simulated_s": {"1_person": sim_s, "6_people": sim_s / 2},
        },
        "model": info,
        "session_options": options,
        "load": {
            "loadavg_start": [round(x, 2) for x in load_start],
            "loadavg_end": [round(x, 2) for x in load_end],
            "latency": lm_lat.result,
            "breakdown": lm_bd.result,
            "swap": lm_sw.result,
        },
        "latency": lat,
        "breakdown": breakdown,
        "swap": swap,
        "swap_timeline": timeline(raw),
    }
    print_report(res)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(res, indent=1, default=float) + "\n")
    plot(res, png_path)
    progress(f"wrote {json_path} and {png_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
