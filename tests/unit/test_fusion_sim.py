"""The fuser core on the seeded simulated rig (registered by the registrar core, rated by the
shipped ONNX model), scored against the simulator's truth."""

from __future__ import annotations

import numpy as np
import pytest

from fusionkit.errormodel.rating import load_default_model
from fusionkit.evaluation.fusion import EvalSpec, prepare, run_config, score_baselines, summarise
from fusionkit.fusion.settings import FuserSettings


@pytest.fixture(scope="module")
def prepared():
    spec = EvalSpec(participants=1, duration_s=30.0, registration_s=30.0, seed=3)
    return prepare(spec, load_default_model())


@pytest.fixture(scope="module")
def final(prepared):
    return summarise(run_config(prepared, FuserSettings())["errors_cm"])


def test_every_sensor_is_registered_for_the_evaluation(prepared):
    assert set(prepared.registrations) == {s.sensor_id for s in prepared.rig.sensors}
    for rot, trans in prepared.registration_errors.values():
        assert rot < 1.5 and trans < 3.0


def test_fused_error_is_below_the_best_single_sensor_for_every_joint_group(prepared, final):
    base = score_baselines(prepared)
    sensors = {k: summarise(v) for k, v in base.items() if k.startswith("sensor:")}
    best = min(sensors.values(), key=lambda s: s["mean_cm"])
    for group, s in final["per_group"].items():
        best_here = min(v["per_group"][group]["mean_cm"] for v in sensors.values())
        assert s["mean_cm"] < best_here, group
    assert final["mean_cm"] < 0.35 * best["mean_cm"]
    tracked = summarise(base["tracked_mean"])
    assert final["mean_cm"] < 0.5 * tracked["mean_cm"]


def test_bone_model_beats_joint_model(prepared, final):
    joint = summarise(run_config(prepared, FuserSettings(data_model="joint"))["errors_cm"])
    assert final["mean_cm"] < joint["mean_cm"]
    assert np.isfinite(joint["mean_cm"])


def test_the_online_evaluations_mesh_gets_an_environment_of_its_own(monkeypatch):
    """eval --online hands the supervisor an explicit environment: no FUSIONKIT_* setting of
    the caller's reaches the mesh it starts, and the process environment is left alone."""
    import os

    from fusionkit.evaluation.online_live import mesh_environment

    monkeypatch.setenv("FUSIONKIT_RATE_HZ", "90")
    before = dict(os.environ)
    env = mesh_environment(os.environ, FUSIONKIT_STATE_DIR="/tmp/state")
    assert env["FUSIONKIT_STATE_DIR"] == "/tmp/state" and "FUSIONKIT_RATE_HZ" not in env
    assert env["PATH"] == os.environ["PATH"]
    assert dict(os.environ) == before
