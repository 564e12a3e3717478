"""``fusionkit eval markers``: the quick run end to end (every acceptance key of issue 13, the
Markdown, the PNGs), bad flag values refused naming them, and the jitter-at-rest rule on a
body whose truth and reports are known."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusionkit.cli import main
from fusionkit.evaluation.markers_eval import MarkersEvalSpec, _jitter, _Truth
from fusionkit.evaluation.markers_report import PNG_SUFFIXES, TARGETS, acceptance, format_report

FRACTIONS = ("detection.precision", "detection.recall", "rigid.identification_rate")
ERRORS = (
    "markers.fused_mean_cm",
    "markers.best_single_mean_cm",
    "registration.marker.worst_rotation_deg",
    "registration.marker.worst_translation_cm",
    "rigid.position_mean_cm",
    "rigid.orientation_mean_deg",
)


def _get(report: dict, dotted: str):
    value = report
    for key in dotted.split("."):
        value = value[key]
    return value


@pytest.mark.slow
def test_quick_run_gives_every_acceptance_key_the_markdown_and_the_pngs(tmp_path, capsys):
    out = tmp_path / "m.json"
    assert main(["eval", "markers", "--quick", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    for key in FRACTIONS:
        assert 0.0 <= _get(report, key) <= 1.0, key
    for key in ERRORS:
        value = _get(report, key)
        assert math.isfinite(value) and value > 0, (key, value)
    assert isinstance(report["rigid"]["swaps"], int) and report["rigid"]["swaps"] >= 0
    assert report["registration"]["marker"]["worst_rotation_deg"] <= 180
    # after the mask the room's strays are gone: what is left are merged or moving blobs
    assert report["detection"]["precision"] > 0.95
    # every registration frame is counted once: used, refused (several markers) or empty
    reg = report["registration"]["marker"]
    frames = reg["frames_used"] + reg["frames_refused"] + reg["frames_empty"]
    assert abs(frames - 4 * 30 * report["registration_s"]) <= 8
    for name, body in report["rigid"]["per_body"].items():
        assert body["frames_found"] > 0, name
    md = (tmp_path / "m.md").read_text()
    assert "## Acceptance (issue 13)" in md and "--quick" in md
    assert md == format_report(copy.deepcopy(report))  # the JSON read back formats alike
    assert "## Acceptance (issue 13)" in capsys.readouterr().out
    for suffix in PNG_SUFFIXES:
        assert (tmp_path / f"m-{suffix}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the acceptance verdicts follow the figures
    good = copy.deepcopy(report)
    good["markers"].update(fused_mean_cm=0.5, best_single_mean_cm=0.6)
    good["registration"]["marker"].update(worst_rotation_deg=0.2, worst_translation_cm=0.5)
    good["rigid"].update(
        position_mean_cm=0.5, orientation_mean_deg=1.0, identification_rate=0.995, swaps=0
    )
    good["detection"]["precision"] = 0.995
    assert all(acceptance(good).values()) and len(acceptance(good)) == len(TARGETS)
    good["rigid"]["swaps"] = 1
    assert [k for k, ok in acceptance(good).items() if not ok] == ["zero swaps"]


@pytest.mark.parametrize(
    ("argv", "named"),
    [
        (["--duration", "-1"], "--duration"),
        (["--duration", "nan"], "--duration"),
        (["--registration-duration", "ten"], "--registration-duration"),
        (["--seed", "x"], "--seed"),
    ],
)
def test_a_bad_flag_value_is_refused_naming_it(argv, named, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["eval", "markers", *argv])
    assert exc.value.code == 2
    assert f"argument {named}" in capsys.readouterr().err


def test_quick_with_a_length_is_refused_before_any_work(capsys):
    assert main(["eval", "markers", "--quick", "--registration-duration", "30"]) == 2
    assert "leave out --registration-duration" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"duration_s": 0.5}, "duration_s"),
        ({"registration_s": float("inf")}, "registration_s"),
        ({"n_sensors": 1}, "n_sensors"),
        ({"min_samples": 2}, "min_samples"),
    ],
)
def test_a_bad_spec_is_refused_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=f"^{field}:"):
        MarkersEvalSpec(**kwargs)


def test_jitter_is_the_sd_of_the_reports_over_the_rest_period_only():
    """A 3-marker body still for 1.2 s, then moving at 1 m/s; reports at 30 Hz off by 3 mm
    with 2 mm of noise per axis and 0.5 degrees about each axis: the jitter is that noise (not
    the bias), over the rest."""
    rng = np.random.default_rng(3)
    t_ns = np.arange(0, 2_400_000_000, 8_333_333, dtype=np.int64)  # 120 Hz truth
    ts = t_ns / 1e9
    shift = np.where(ts > 1.2, ts - 1.2, 0.0)[:, None] * np.array([1.0, 0.0, 0.0])
    local = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.15, 0.0]])
    markers = local[None] + np.array([0.0, 1.0, 2.5]) + shift[:, None]
    rotations = np.broadcast_to(np.eye(3), (len(t_ns), 1, 3, 3)).copy()
    truth = _Truth(t_ns, markers, rotations, np.zeros(3, int))
    rec = []
    for t in range(0, 2_300_000_000, 33_333_333):
        e = np.array([0.003, 0.0, 0.0]) + rng.normal(0, 0.002, 3)  # a 3 mm bias and noise
        R_err = Rotation.from_rotvec(np.radians(rng.normal(0, 0.5, 3))).as_matrix()
        rec.append((t, float(np.linalg.norm(e)), 0.0, e, R_err))
    j = _jitter(rec, truth, 0)
    assert j["rest_periods"] == 1 and 1.0 <= j["rest_s"] <= 1.25
    assert j["position_sd_mm"] == pytest.approx(2 * math.sqrt(3), rel=0.3)
    # the angle of a rotation of sd 0.5 deg about each of 3 axes: rms 0.5 sqrt(3) deg
    assert j["orientation_sd_deg"] == pytest.approx(0.5 * math.sqrt(3), rel=0.3)
    moving = _jitter(rec[40:], truth, 0)  # only the moving part: no rest, no figure
    assert moving["rest_periods"] == 0 and moving["position_sd_mm"] is None
