"""``fusionkit eval``'s report (fusionkit.evaluation.fusion_report) on synthetic report dicts
built to the spec of fusionkit.evaluation.fusion.evaluate, the ``eval`` arguments, and (slow)
the command end to end."""

from __future__ import annotations

import copy
import json
import os

import numpy as np
import pytest

from fusionkit.cli import build_parser, main
from fusionkit.evaluation.fusion_report import (
    PAPER,
    format_report,
    plot_report,
    rank_combinations,
    table1_row,
    write_report,
)
from fusionkit.skeleton import JOINT_GROUPS, JOINT_NAMES

SENSORS = ("k0", "k1", "k2", "k3")


def summary(mean: float, sd: float | None = None, coverage: float = 1.0) -> dict:
    """A summary whose joints spread around ``mean`` (wrists and feet worse, spine better)."""
    sd = mean * 0.8 if sd is None else sd
    scale = {n: 1.0 for n in JOINT_NAMES}
    for n in JOINT_NAMES:
        if "Wrist" in n or "Foot" in n or "Hand" in n:
            scale[n] = 1.5
        elif "Spine" in n or n == "Neck":
            scale[n] = 0.6
    k = mean / np.mean(list(scale.values()))
    per_joint = {n: {"mean_cm": k * scale[n], "sd_cm": sd} for n in JOINT_NAMES}
    per_group = {
        g: {
            "mean_cm": float(np.mean([per_joint[JOINT_NAMES[j]]["mean_cm"] for j in js])),
            "sd_cm": sd,
        }
        for g, js in JOINT_GROUPS.items()
    }
    return {
        "mean_cm": mean,
        "sd_cm": sd,
        "coverage": coverage,
        "per_joint": per_joint,
        "per_group": per_group,
    }


def make_report() -> dict:
    combos = {
        "joint/best": 3.4,
        "joint/weighted": 3.9,
        "joint/outlier": 3.3,
        "bone/best": 2.7,
        "bone/weighted": 3.1,
        "bone/outlier": 2.6,
    }
    final = summary(2.6, 2.2, 0.99) | {"ids_per_session": [1, 1, 2], "extra_users": 3}
    filters = {
        "kalman_output": summary(2.9) | {"state": "off"},
        "bone_lengths": summary(2.75) | {"state": "off"},
        "kalman_input": summary(2.5) | {"state": "on"},
        "unmirror": None,
    }
    return {
        "spec": {
            "sensors": 4,
            "participants": 3,
            "duration_s": 120.0,
            "seed": 0,
            "area_half_m": 1.5,
            "registration": "registrar",
            "registration_s": 40.0,
            "motion": "natural",
        },
        "registration": {
            "k0": {"rotation_error_deg": 0.0, "translation_error_cm": 0.0},
            "k1": {"rotation_error_deg": 0.41, "translation_error_cm": 1.2},
            "k2": {"rotation_error_deg": 0.55, "translation_error_cm": 1.9},
            "k3": {"rotation_error_deg": 0.30, "translation_error_cm": 0.8},
        },
        "settings": {
            "rate_hz": 30.0,
            "delay_s": 0.035,
            "sensor_lag_s": 0.03,
            "data_model": "bone",
            "approach": "outlier",
            "weight_power": 2.0,
            "filters": {"kalman_output": True, "bone_lengths": True, "kalman_input": False},
        },
        "final": final,
        "best_single": summary(11.0, 9.0, 0.93) | {"sensor": "k2"},
        "sensors": {s: summary(11.0 + k, 9.0, 0.9) for k, s in enumerate(SENSORS)},
        "tracked_mean": summary(8.0, 8.0),
        "caon": summary(7.5),
        "kitsikidis": None,
        "combinations": {k: summary(v) for k, v in combos.items()},
        "filters": filters,
        "variants": {
            "paper weights (power 1)": summary(2.8) | {"change": {"weight_power": 1.0}},
            "no lag compensation": summary(3.2) | {"change": {"sensor_lag_s": 0.0}},
            "true registration": summary(2.4) | {"change": {}},
        },
        "delays": {
            str(d): summary(m) | {"delay_ms": d}
            for d, m in ((0, 3.5), (17, 2.9), (35, 2.6), (70, 2.55))
        },
        "reduction_vs_best_single": 1 - 2.6 / 11.0,
        "reduction_vs_tracked_mean": 1 - 2.6 / 8.0,
        "paper": {
            "table1": PAPER["table1"],
            "reduction_vs_best_single": 0.78,
            "reduction_vs_tracked_mean": 0.68,
            "ranking": "bone > joint; outlier >= best > weighted",
        },
        "seconds": 123.4,
    }


def set_combo(report: dict, key: str, mean: float) -> None:
    report["combinations"][key] = summary(mean)


def test_report_has_the_table1_rows_and_the_papers_columns():
    text = format_report(make_report())
    for g in JOINT_GROUPS:
        assert f"| {g} |" in text, g
    assert "| **Mean** |" in text
    rows = {line.split("|")[1].strip(): line for line in text.splitlines() if line.startswith("|")}
    # the paper's FusionKit and Tracked Joints columns beside ours
    assert "| 2.66 | 2.65 | 2.79 | 2.46 |" in rows["Head"]
    assert "| 2.64 | 2.41 | 8.38 | 8.41 |" in rows["**Mean**"]
    assert "| 4.37 | 2.64 | 16.13 | 14.51 |" in rows["Wrist l/r"]


def test_headline_reductions_beside_the_papers():
    text = format_report(make_report())
    assert "76.4 %" in text and "78 %" in text  # 1 - 2.6 / 11 vs the paper's
    assert "67.5 %" in text and "68 %" in text  # 1 - 2.6 / 8
    assert "2.60 ± 2.20" in text and "2.64 ± 2.41" in text
    assert "best single Kinect (k2)" in text
    assert "(8.40 cm)" in text  # 11.0 - 2.6 in cm


def test_reductions_are_computed_when_the_report_lacks_them():
    r = make_report()
    del r["reduction_vs_best_single"]
    r["reduction_vs_tracked_mean"] = None
    text = format_report(r)
    assert "76.4 %" in text and "67.5 %" in text


def test_ranking_as_in_the_paper():
    r = make_report()
    rank = rank_combinations(r)
    assert rank["ranking"] == "bone > joint; outlier > best > weighted"
    assert rank["as_in_paper"] is True and rank["best"] == "bone/outlier"
    text = format_report(r)
    assert "The same ranking as the paper's." in text
    assert "**2.60**" in text  # the best combination is marked


def test_ranking_sentence_says_where_joint_beats_bone():
    r = make_report()
    for ap, v in (("best", 2.2), ("weighted", 2.9), ("outlier", 2.1)):
        set_combo(r, f"joint/{ap}", v)
    rank = rank_combinations(r)
    assert rank["ranking"].startswith("joint > bone;")
    assert rank["as_in_paper"] is False
    assert "the joint model beats the bone model" in rank["sentence"]
    assert "It differs from the paper's" in rank["sentence"]
    assert "joint model is the more accurate one here" in rank["sentence"]
    assert rank["best"] == "joint/outlier"
    assert "**2.10**" in format_report(r)


def test_ranking_sentence_says_when_weighted_is_not_worst_or_best_beats_outlier():
    r = make_report()
    set_combo(r, "bone/best", 3.5)  # bone: outlier 2.6 < weighted 3.1 < best 3.5
    rank = rank_combinations(r)
    assert (
        "with the bone model weighted (3.10 cm) is not the worst: best 3.50 cm" in rank["sentence"]
    )
    r = make_report()
    set_combo(r, "bone/best", 2.5)  # best beats outlier 2.6
    set_combo(r, "joint/best", 3.2)  # and 3.3
    rank = rank_combinations(r)
    assert rank["ranking"] == "bone > joint; best > outlier > weighted"
    assert "with the bone model best beats outlier by 0.10 cm" in rank["sentence"]
    assert "with the joint model best beats outlier by 0.10 cm" in rank["sentence"]
    assert rank["as_in_paper"] is False


def test_ranking_ties_and_missing_combinations():
    r = make_report()
    set_combo(r, "joint/best", 3.3)  # ties joint/outlier; averaged approaches stay ordered
    assert "outlier" in rank_combinations(r)["ranking"]
    r["combinations"]["bone/weighted"] = None
    rank = rank_combinations(r)
    # bone lacks an approach: approaches are ranked over the joint model only
    assert rank["ranking"] == "bone > joint; best = outlier > weighted"
    r["combinations"] = {k: None for k in r["combinations"]}
    rank = rank_combinations(r)
    assert rank["ranking"] is None and "cannot be ranked" in rank["sentence"]
    assert "| joint | — | — | — (paper ≈ 3.3) |" in format_report(r)


def test_filters_variants_delays_and_registration_sections():
    text = format_report(make_report())
    lines = text.splitlines()

    def row(first: str) -> str:
        return next(line for line in lines if line.startswith(f"| {first} |"))

    assert row("kalman_output").split("|")[2:4] == [" on ", " off "]
    assert row("kalman_output").endswith("| +0.30 |")
    assert row("kalman_input").endswith("| -0.10 |")
    assert row("unmirror").count("—") >= 4  # a null summary
    assert "`weight_power=1.0`" in row("paper weights (power 1)")
    assert row("no lag compensation").endswith("| +0.60 |")
    assert row("35 (final)").startswith("| 35 (final) | 2.60 |")
    assert row("0").endswith("| +0.90 |")
    assert row("k2").startswith("| k2 | 0.55 | 1.90 |")
    assert row("Kitsikidis et al. 2014").startswith("| Kitsikidis et al. 2014 | — | — | — |")
    assert "| sensor k3 | 14.00 |" in text


def test_null_summaries_everywhere_are_dashes():
    r = make_report()
    for k in ("final", "best_single", "tracked_mean", "caon"):
        r[k] = None
    r["reduction_vs_best_single"] = r["reduction_vs_tracked_mean"] = None
    r["delays"]["17"] = None
    text = format_report(r)
    assert "| fused skeleton, mean ± SD (cm) | — ± — |" in text
    assert "| Head | — | — | — | — | — | 2.66 |" in text
    assert "| 17 | — |" in text


def test_table1_mean_row_is_the_summary_mean_or_pooled_from_the_joints():
    s = summary(3.0, 1.0)
    del s["per_group"]
    assert table1_row(s, "Mean") == (3.0, 1.0)
    assert table1_row(s | {"per_group": {"Mean": {"mean_cm": 2.0, "sd_cm": 0.5}}}, "Mean") == (
        2.0,
        0.5,
    )
    s["mean_cm"] = None
    m, sd = table1_row(s, "Mean")
    joints = [JOINT_NAMES[j] for js in JOINT_GROUPS.values() for j in js]
    means = np.array([s["per_joint"][n]["mean_cm"] for n in joints])
    assert len(joints) == 19
    assert m == pytest.approx(means.mean())
    assert sd == pytest.approx(np.sqrt(1.0 + means.var()))
    assert table1_row(s, "Head") == (None, None)
    assert table1_row(None, "Mean") == (None, None)


def test_plot_report_writes_non_empty_pngs(tmp_path):
    r = make_report()
    r["combinations"]["joint/best"] = None
    paths = plot_report(r, tmp_path / "png", "ev")
    assert [p.name for p in paths] == [
        "ev-groups.png",
        "ev-combinations.png",
        "ev-delays.png",
        "ev-filters.png",
    ]
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5000


def test_write_report_json_with_numpy_values_md_and_pngs(tmp_path):
    r = make_report()
    r["final"]["mean_cm"] = np.float64(2.6)
    r["final"]["ids_per_session"] = np.array([1, 1, 2])
    r["seconds"] = np.float32(1.5)
    out = tmp_path / "out" / "eval.json"
    written = write_report(r, out, tmp_path / "eval.md")
    back = json.loads(out.read_text())
    assert back["final"]["mean_cm"] == 2.6 and back["final"]["ids_per_session"] == [1, 1, 2]
    assert back["seconds"] == 1.5
    assert (tmp_path / "eval.md").read_text() == format_report(r)
    assert out.parent / "eval-groups.png" in written and len(written) == 6
    assert not list(out.parent.glob(".*tmp"))  # no temporary file left behind
    umask = os.umask(0)
    os.umask(umask)
    assert out.stat().st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's 0600


def test_eval_arguments():
    p = build_parser()
    a = p.parse_args(["eval"])
    assert (a.rig, a.registration, a.seed, a.quick) == ("default", "registrar", 0, False)
    a = p.parse_args(["eval", "--rig", "wide", "--registration", "truth", "--participants", "2"])
    assert (a.rig, a.registration, a.participants) == ("wide", "truth", 2)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--rig", "huge"], "invalid choice: 'huge'"),
        (["--registration", "guess"], "invalid choice: 'guess'"),
        (["--participants", "0"], "between 1 and 5"),
        (["--participants", "6"], "between 1 and 5"),
        (["--duration", "-3"], "must be positive"),
    ],
)
def test_eval_refuses_bad_arguments(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        main(["eval", *argv])
    assert e.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("extra", [["--duration", "30"], ["--participants", "2"]])
def test_eval_quick_with_a_size_is_refused_before_any_work(extra, capsys):
    assert main(["eval", "--quick", *extra]) == 2
    assert "--quick means 1 participant x 20 s" in capsys.readouterr().err


def test_eval_spec_from_arguments():
    from fusionkit.cli import _eval_spec

    p = build_parser()
    spec = _eval_spec(p.parse_args(["eval", "--quick", "--seed", "3"]))
    assert (spec.participants, spec.duration_s, spec.seed, spec.area_half_m) == (1, 20.0, 3, 1.5)
    spec = _eval_spec(p.parse_args(["eval", "--rig", "wide", "--registration", "truth"]))
    assert (spec.area_half_m, spec.registration, spec.participants) == (2.0, "truth", 3)


def test_eval_progress_bar_shows_the_stage_and_clamps_the_fraction():
    from fusionkit.cli import _stage_bar

    bar, update = _stage_bar("evaluating")
    with bar:
        update("registration", 0.5)
        assert (bar.n, bar.desc) == (50.0, "evaluating: registration")
        update("fusing", 1.5)  # a stage may restart at 0 or overshoot: the bar follows, clamped
        assert (bar.n, bar.desc) == (100.0, "evaluating: fusing")
        update(0.25)  # a bare fraction
        assert (bar.n, bar.desc) == (25.0, "evaluating: fusing")


@pytest.mark.slow
def test_eval_quick_end_to_end(tmp_path, capsys):
    out = tmp_path / "x.json"
    assert main(["eval", "--quick", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["spec"]["participants"] == 1 and report["spec"]["duration_s"] == 20
    text = capsys.readouterr().out
    assert "## Table 1" in text and "| **Mean** |" in text
    assert "| **Mean** |" in (tmp_path / "x.md").read_text()
    assert format_report(copy.deepcopy(report))  # the JSON read back formats too (nulls)
    for suffix in ("groups", "combinations", "delays", "filters"):
        assert (tmp_path / f"x-{suffix}.png").stat().st_size > 0
