"""bench_rating's part 1 and its inputs: the simulated 4-sensor streams and their features, the
models (the shipped one, or a synthetic stand-in; its re-versioned twin for the swaps; a bare
session with the service's options), and the rating latency (service path against bare
``InferenceSession.run``) with the per-frame breakdown of error-predict (see ``bench_rating``'s
docstring)."""

from __future__ import annotations

import time
from array import array

import numpy as np
import onnx
import onnxruntime as ort
from benchutil import pct, progress, stats

from fusionkit.errormodel import onnx_model as om
from fusionkit.errormodel.onnx_model import ErrorModel, ModelMeta
from fusionkit.frames import BodyFrame
from fusionkit.heuristics import HeuristicsTracker
from fusionkit.mesh.messages import BodyFrameMsg, RatedFrameMsg
from fusionkit.skeleton import JOINT_COUNT

#: (rows, bodies) of the latency batches.
BATCHES = ((25, 1), (150, 6), (1000, 40))
RATIO_LIMIT = 1.5
FPS = 30
N_SENSORS = 4
#: The synthetic model (the shape of the shipped one: train.BoostingParams has 31 leaves).
SYN_TREES, SYN_LEAVES, SYN_ROWS = 300, 31, 60_000


def stats_us(values_ns) -> dict:
    """Count, mean, p50, p99, max of nanoseconds, in us."""
    return stats(values_ns, 1e3, "us")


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
            out[rows]["round_p50"].append((pct(svc, 50) / 1e3, pct(bar, 50) / 1e3))
        progress(f"  latency round {r + 1}/{rounds} done")
    return out


def summarise_latency(raw: dict) -> dict:
    res = {}
    for rows, bodies in BATCHES:
        d = raw[rows]
        svc = np.frombuffer(d["service"], dtype=np.int64)
        bar = np.frombuffer(d["bare"], dtype=np.int64)
        s, b = stats_us(svc), stats_us(bar)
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
            "steps": {k: stats_us(v) for k, v in steps.items()},
        }
    return res
