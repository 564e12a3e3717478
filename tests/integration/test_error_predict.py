"""error-predict on real Zenoh sessions: capture -> rated frames, hot-swap, refused models.

The services run in-process, each with its own session (``fusionkit.mesh.service.serve``).
Every rated frame is checked against an independent recomputation: the body frames the test
received, run through a fresh HeuristicsTracker and the model the frame names.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
from collections.abc import Callable
from functools import partial

import numpy as np
import pytest

from fusionkit.errormodel import load_error_model
from fusionkit.heuristics import HeuristicsTracker
from fusionkit.mesh.bridge import AsyncSubscriber, aget, control_publisher, latched_subscriber
from fusionkit.mesh.keys import KeySpace
from fusionkit.mesh.messages import (
    BodyFrameMsg,
    ModelInfoMsg,
    ModelStatusMsg,
    ModelSwapMsg,
    RatedFrameMsg,
    ServiceStatsMsg,
)
from fusionkit.mesh.session import close_session, open_session
from fusionkit_services.error_predict.service import PredictConfig
from fusionkit_services.error_predict.service import main as predict_main
from fusionkit_services.kinect_capture.service import CaptureConfig
from fusionkit_services.kinect_capture.service import main as capture_main
from fusionkit_services.mesh_clock.service import main as clock_main
from tests.integration.meshutil import async_wait_until, loopback_pair, run_service
from tests.modelutil import boosting_bytes, handmade

pytestmark = [pytest.mark.integration, pytest.mark.slow]

KEYS = KeySpace()

#: Seconds a wait may go without progress (no new rated frame, no status) before it fails: a
#: guard against a hang, not a claim about this machine's speed.
STALL_S = 20.0


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """Two different real models in a models directory, plus their bytes."""
    d = tmp_path_factory.mktemp("models")
    a, b = boosting_bytes(seed=1, name="model-a"), boosting_bytes(seed=2, name="model-b")
    (d / "a.onnx").write_bytes(a)
    (d / "b.onnx").write_bytes(b)
    return d, a, b


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


@contextlib.asynccontextmanager
async def _mesh(models_dir, sensors=2):
    """mesh-clock, kinect-capture (sim) and error-predict, and a session for the test."""
    clock, peer = loopback_pair()
    cap = CaptureConfig(sensors=sensors, seed=2, clock_samples=4, truth=False)
    pred = PredictConfig(model="a.onnx", models_dir=str(models_dir))
    async with (
        run_service("mesh-clock", clock, clock_main),
        run_service("error-predict", peer, partial(predict_main, cfg=pred)),
        run_service("kinect-capture", peer, partial(capture_main, cfg=cap)),
    ):
        session = await open_session(peer)
        try:
            yield session
        finally:
            await close_session(session)


class _Recorder:
    """Body frames and rated frames as the test session receives them."""

    def __init__(self, session):
        self.bodies: dict[tuple[str, int], BodyFrameMsg] = {}
        self.order: list[tuple[str, int]] = []
        self.rated: list[RatedFrameMsg] = []
        self._subs = [
            AsyncSubscriber(session, KEYS.sensor_bodies("*"), maxlen=10_000),
            AsyncSubscriber(session, KEYS.sensor_rated("*"), maxlen=10_000),
        ]
        self._tasks = [
            asyncio.ensure_future(self._bodies(self._subs[0])),
            asyncio.ensure_future(self._rated(self._subs[1])),
        ]

    async def _bodies(self, sub):
        async for r in sub:
            m = BodyFrameMsg.decode(r.payload)
            key = (m.frame.sensor_id, m.frame.seq)
            self.bodies[key] = m
            self.order.append(key)

    async def _rated(self, sub):
        async for r in sub:
            self.rated.append(RatedFrameMsg.decode(r.payload))

    async def rated_at_least(self, n: int) -> None:
        """Wait for `n` rated frames in all; fails only after STALL_S s without a new one,
        saying whether body frames still came (which service stopped)."""
        bodies = len(self.order)
        try:
            await async_wait_until(
                lambda: len(self.rated) >= n,
                STALL_S,
                what=f"{n} rated frames",
                progress=lambda: len(self.rated),
            )
        except AssertionError as exc:
            raise AssertionError(
                f"{exc}; body frames seen meanwhile: {len(self.order) - bodies}"
            ) from None

    def close(self):
        for t in self._tasks:
            t.cancel()
        for s in self._subs:
            s.close()


async def _status(status, about: Callable[[ModelStatusMsg], bool]) -> ModelStatusMsg:
    """The first model status on the latched subscriber `status` that is `about` something."""

    async def first() -> ModelStatusMsg:
        async for r in status:
            m = ModelStatusMsg.decode(r.payload)
            if about(m):
                return m
        raise AssertionError("the model status subscriber closed")

    return await asyncio.wait_for(first(), STALL_S)


async def _upload(session, data: bytes, name: str) -> ModelStatusMsg:
    """Upload the model ``data`` as ``name`` (``fusionkit model swap FILE``'s key) and wait
    for the status of its swap."""
    status = latched_subscriber(session, KEYS.model_status())
    pub = control_publisher(session, KEYS.model_upload())
    try:
        pub.put(data, attachment=name.encode())
        return await _status(status, lambda m: _sha(data)[:12] in m.candidate)
    finally:
        pub.undeclare()
        status.close()


def _check_against_recomputation(rec: _Recorder, models: dict[str, bytes]) -> dict[str, int]:
    """Every rated frame's errors equal its named model's prediction; returns frames per model.

    The service's tracker sees the body frames it rates, in order (a frame dropped by its
    hand-over or skipped as stale never reaches the tracker), so a fresh tracker fed the rated
    frames in the same order computes the same heuristics. Frames the test missed at its start
    (before its subscriber was live) are skipped together with everything before.
    """
    loaded = {sha: load_error_model(data, source=sha[:8]) for sha, data in models.items()}
    rated = {(m.frame.sensor_id, m.frame.seq): m for m in rec.rated}
    tracker = HeuristicsTracker()
    per_model = dict.fromkeys(models, 0)
    first_seq: dict[str, int] = {}
    for key in rec.order:
        sid, seq = key
        if key not in rated:  # not rated: the service's tracker never saw it either
            continue
        first_seq.setdefault(sid, seq)
        body = rec.bodies[key]
        features = tracker.features(body.frame)
        if seq < first_seq[sid] + 3:  # the tracker's history warms up
            continue
        m = rated[key]
        assert m.frame.t_capture_ns == body.frame.t_capture_ns
        assert m.errors_cm.shape == (len(body.frame.bodies), 25)
        if not len(features):
            continue
        expected = loaded[m.model.sha256].predict(features).reshape(m.errors_cm.shape)
        np.testing.assert_allclose(m.errors_cm, expected, atol=0.006)  # wire: 0.01 cm
        per_model[m.model.sha256] += 1
    return per_model


async def _service_drops(session) -> int:
    """Frames the mesh says it did not rate, from a query of the services' stats:
    error-predict's drops (its subscriber's and its rating hand-over's drop-oldest buffers:
    ``dropped``) and frames it skipped as waiting too long for the rating thread
    (``frames_stale``), and kinect-capture's frames skipped as too late to send
    (``frames_stale``) or never made (``frames_skipped``: the simulated scene skipped on
    after a stall of a second or more, which a loaded CI machine produces)."""
    total = 0
    for service, counters in (
        ("error-predict", ("dropped", "frames_stale")),
        ("kinect-capture", ("frames_stale", "frames_skipped")),
    ):
        replies = await aget(session, KEYS.stats(service, "*"))
        stats = [ServiceStatsMsg.decode(r.payload) for r in replies if r.ok]
        assert stats, f"{service} answered no stats query"
        total += sum(int(s.counters.get(c, 0)) for s in stats for c in counters)
    return total


def _gap_free(rated: list[RatedFrameMsg], skip: int = 10, counted_drops: int = 0) -> None:
    """Per sensor, the rated frames' sequence numbers run without a gap, except for frames the
    service counted as dropped: on a machine too loaded to rate every frame in time the
    bounded hand-over drops the oldest and says so, which is the designed behaviour; a frame
    lost silently (to a swap, say) is a failure."""
    lost = {}
    for sid in {m.frame.sensor_id for m in rated}:
        seqs = [m.frame.seq for m in rated if m.frame.sensor_id == sid][skip:]
        assert seqs == sorted(seqs), f"{sid}: rated frames out of order"
        lost[sid] = seqs[-1] - seqs[0] + 1 - len(seqs)
    assert sum(lost.values()) <= counted_drops, (
        f"lost rated frames {lost}, but error-predict counted only {counted_drops} dropped"
    )


def test_capture_to_rated_frames_rated_by_the_served_model(models):
    models_dir, a, _b = models

    async def run():
        async with _mesh(models_dir) as session:
            rec = _Recorder(session)
            await rec.rated_at_least(90)
            replies = await aget(session, KEYS.model_active())
            status = await aget(session, KEYS.model_status())  # before any swap
            rec.close()
            return rec, replies, status, await _service_drops(session)

    rec, replies, status, drops = asyncio.run(run())
    info = ModelInfoMsg.decode(replies[0].payload)
    assert info.sha256 == _sha(a) and info.name == "model-a"
    # A plain get of the latched status key answers, before any swap with the start's model.
    assert [r.key for r in status] == [KEYS.model_status()]
    started = ModelStatusMsg.decode(status[0].payload)
    assert started.accepted and "since start" in started.message and "a.onnx" in started.candidate
    assert started.serving is not None and started.serving.sha256 == _sha(a)
    assert {m.model.sha256 for m in rec.rated} == {_sha(a)}
    assert all(m.t_rated_ns is None or m.t_rated_ns >= m.frame.t_capture_ns for m in rec.rated)
    _gap_free(rec.rated, counted_drops=drops)
    per_model = _check_against_recomputation(rec, {_sha(a): a})
    assert per_model[_sha(a)] >= 30


def test_a_swap_during_the_stream_loses_no_frame_and_never_mixes_models(models):
    models_dir, a, b = models

    async def run():
        async with _mesh(models_dir, sensors=4) as session:
            rec = _Recorder(session)
            await rec.rated_at_least(120)
            m = await _upload(session, b, "b.onnx")
            await rec.rated_at_least(len(rec.rated) + 120)
            rec.close()
            drops = await _service_drops(session)
            return rec, m, drops

    rec, status, drops = asyncio.run(run())
    assert status.accepted, status.message
    assert status.serving.sha256 == _sha(b)
    _gap_free(rec.rated, counted_drops=drops)
    # per sensor, frames switch from model a to model b once and never back
    for sid in {m.frame.sensor_id for m in rec.rated}:
        shas = [m.model.sha256 for m in rec.rated if m.frame.sensor_id == sid]
        switch = shas.index(_sha(b))
        assert set(shas[:switch]) == {_sha(a)} and set(shas[switch:]) == {_sha(b)}, sid
    per_model = _check_against_recomputation(rec, {_sha(a): a, _sha(b): b})
    assert per_model[_sha(a)] >= 30 and per_model[_sha(b)] >= 30


def test_bad_models_are_refused_and_the_old_one_keeps_serving(models, tmp_path):
    models_dir, a, _b = models
    good = a
    bad = {
        "corrupt": b"\x08\x07garbage" * 100,
        "truncated": good[: len(good) // 2],
        "narrow": handmade(0.1, width=8),
        "nan": handmade(float("nan"), probe_y=np.zeros(25)),
    }

    async def run():
        async with _mesh(models_dir, sensors=1) as session:
            rec = _Recorder(session)
            status = latched_subscriber(session, KEYS.model_status())
            await rec.rated_at_least(30)
            pub = control_publisher(session, KEYS.model_upload())
            outcomes = {}
            for name, data in bad.items():
                pub.put(data, attachment=name.encode())
                outcomes[name] = await _status(status, lambda m, name=name: name in m.candidate)
            swap = control_publisher(session, KEYS.model_swap())
            swap.put(ModelSwapMsg("../outside.onnx").encode())
            outcomes["escape"] = await _status(status, lambda m: "outside" in m.candidate)
            asked = await aget(session, KEYS.model_status())  # the last outcome, by query
            outcomes["queried"] = ModelStatusMsg.decode(asked[0].payload)
            await rec.rated_at_least(len(rec.rated) + 30)
            rec.close()
            drops = await _service_drops(session)
            pub.undeclare()
            swap.undeclare()
            status.close()
            return rec, outcomes, drops

    rec, outcomes, drops = asyncio.run(run())
    reasons = {name: m.message for name, m in outcomes.items()}
    assert all(not m.accepted for m in outcomes.values()), reasons
    assert all(m.serving.sha256 == _sha(a) for m in outcomes.values())
    assert "not an ONNX model" in reasons["corrupt"]
    assert "input width 8" in reasons["narrow"]
    assert "NaN" in reasons["nan"]
    assert "leaves the models directory" in reasons["escape"]
    assert outcomes["queried"] == outcomes["escape"]
    assert {m.model.sha256 for m in rec.rated} == {_sha(a)}
    _gap_free(rec.rated, counted_drops=drops)


def test_a_restart_serves_the_model_of_the_last_swap_and_a_spoilt_save_is_set_aside(
    models, state_dir
):
    """Issue 17: a restarted error-predict went back to its start-time model after a swap.
    The accepted model is saved in the state dir; the next start serves it (and rates with
    it); a saved file that no longer validates is moved aside, said, and ``--model`` served."""
    models_dir, a, b = models
    saved = state_dir / "error-predict-t.onnx"

    async def swap_to_b() -> ModelStatusMsg:
        async with _mesh(models_dir, sensors=1) as session:
            rec = _Recorder(session)
            await rec.rated_at_least(10)
            m = await _upload(session, b, "b.onnx")
            rec.close()
            return m

    async def restarted() -> tuple[ModelInfoMsg, list[RatedFrameMsg]]:
        async with _mesh(models_dir, sensors=1) as session:
            rec = _Recorder(session)
            await rec.rated_at_least(10)
            active = ModelInfoMsg.decode((await aget(session, KEYS.model_active()))[0].payload)
            rec.close()
            return active, rec.rated

    assert asyncio.run(swap_to_b()).accepted
    assert saved.read_bytes() == b and "b.onnx" in saved.with_suffix(".source").read_text()
    active, rated = asyncio.run(restarted())  # --model is a.onnx: the swap wins
    assert active.sha256 == _sha(b) and "saved at a swap" in active.source
    assert {m.model.sha256 for m in rated} == {_sha(b)}
    saved.write_bytes(b[: len(b) // 2])  # a save spoilt on the disk
    active, rated = asyncio.run(restarted())
    assert active.sha256 == _sha(a) and {m.model.sha256 for m in rated} == {_sha(a)}
    assert not saved.exists()
    assert saved.with_suffix(".onnx.refused").read_bytes() == b[: len(b) // 2]
