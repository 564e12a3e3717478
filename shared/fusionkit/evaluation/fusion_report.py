"""``fusionkit eval`` output: the fusion evaluation as people read it, beside the paper.

* the headline: the fused skeleton's error, the best single Kinect's and the mean of tracked
  joints, and the reductions beside the paper's (78 %, 68 %, 2.64 cm);
* the paper's Table 1 layout (12 joint groups + Mean) with the paper's columns beside ours;
* the baselines (each sensor, tracked mean, Caon et al., Kitsikidis et al.);
* the six combinations of data model x fusion approach, and their ranking against the paper's;
* what each filter and variant changes, the error against the output delay, and the
  registration errors the run started from;
* PNGs (matplotlib, Agg) of the per-group errors, the combinations, the delays and the filters
  (:mod:`.fusion_plots`; the paper's figures and the shared number formatting:
  :mod:`.fusion_paper`);
* :func:`write_report`: the JSON (atomically), the Markdown and the PNGs.

The report dict is the one of :func:`fusionkit.evaluation.fusion.evaluate`; any summary in it may
be ``None`` (a method that produced no output), shown as "—".
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fusionkit.atomic import write_atomic
from fusionkit.evaluation.fusion_paper import (
    _DASH,
    PAPER,
    _cov,
    _delay_items,
    _delta,
    _f,
    _mean,
    _ok,
    _paper,
    _pct,
    _reduction,
    _sd,
    _signed,
    table1_row,
)
from fusionkit.evaluation.fusion_plots import PNG_SUFFIXES, plot_report
from fusionkit.fusion.settings import APPROACHES, DATA_MODELS
from fusionkit.skeleton import JOINT_GROUPS

__all__ = [
    "PAPER",
    "PNG_SUFFIXES",
    "format_report",
    "plot_report",
    "rank_combinations",
    "table1_row",
    "write_report",
]

#: Ranks within this many cm are reported as equal ("=").
TIE_CM = 0.005


# --- the ranking of the six combinations -----------------------------------------------------


def _order(means: dict[str, float]) -> str:
    """'a > b = c' from {name: mean}, best (lowest error) first."""
    items = sorted(means.items(), key=lambda kv: kv[1])
    out = items[0][0]
    for (_, prev), (name, v) in zip(items, items[1:], strict=False):
        out += f" {'=' if v - prev <= TIE_CM else '>'} {name}"
    return out


def rank_combinations(report: dict) -> dict:
    """The ranking of data models and approaches from the six combinations' means.

    Returns {"ranking": "bone > joint; outlier > best > weighted" or None, "data_models": {dm:
    mean over the approaches}, "approaches": {ap: mean over the data models}, "best": the best
    combination or None, "as_in_paper": bool or None, "differences": [plain sentences],
    "sentence": the text for the report}. Data models are compared over the approaches both have,
    approaches over the data models that have all three; "as in the paper" checks, per approach,
    bone below joint and, per data model, weighted the worst and outlier at or below best."""
    combos = report.get("combinations") or {}
    m = {
        (dm, ap): _mean(combos.get(f"{dm}/{ap}"))
        for dm in DATA_MODELS
        for ap in APPROACHES
        if _ok(_mean(combos.get(f"{dm}/{ap}")))
    }
    paper = _paper(report)["ranking"]
    out: dict[str, Any] = {
        "ranking": None,
        "data_models": {},
        "approaches": {},
        "best": None,
        "as_in_paper": None,
        "differences": [],
    }
    if m:
        out["best"] = "/".join(min(m, key=m.__getitem__))
    both = [ap for ap in APPROACHES if all((dm, ap) in m for dm in DATA_MODELS)]
    full = [dm for dm in DATA_MODELS if all((dm, ap) in m for ap in APPROACHES)]
    if not both or not full:
        out["sentence"] = (
            "The data models and approaches cannot be ranked: "
            f"{len(m)} of the 6 combinations produced output. The paper's ranking: {paper}."
        )
        return out
    dms = {dm: sum(m[dm, ap] for ap in both) / len(both) for dm in DATA_MODELS}
    aps = {ap: sum(m[dm, ap] for dm in full) / len(full) for ap in APPROACHES}
    out["data_models"], out["approaches"] = dms, aps
    out["ranking"] = f"{_order(dms)}; {_order(aps)}"

    diffs = []
    for ap in both:
        b, j = m["bone", ap], m["joint", ap]
        if b > j + TIE_CM:
            diffs.append(
                f"with the {ap} approach the joint model beats the bone model "
                f"({j:.2f} vs {b:.2f} cm)"
            )
        elif abs(b - j) <= TIE_CM:
            diffs.append(f"with the {ap} approach the bone and joint models tie ({b:.2f} cm)")
    for dm in full:
        w = m[dm, "weighted"]
        worse = [ap for ap in ("best", "outlier") if m[dm, ap] >= w - TIE_CM]
        if worse:
            diffs.append(
                f"with the {dm} model weighted ({w:.2f} cm) is not the worst: "
                + ", ".join(f"{ap} {m[dm, ap]:.2f} cm" for ap in worse)
            )
        o, bst = m[dm, "outlier"], m[dm, "best"]
        if o > bst + TIE_CM:
            diffs.append(
                f"with the {dm} model best beats outlier by {o - bst:.2f} cm "
                f"({100 * (o - bst) / o:.0f} %; the paper found outlier a little more accurate, "
                "not significantly)"
            )
    out["differences"] = diffs
    out["as_in_paper"] = not diffs
    best_dm = min(dms, key=dms.__getitem__)
    sentence = (
        f"Ranking here: {out['ranking']} (data models by their mean over the approaches: "
        + ", ".join(f"{k} {v:.2f} cm" for k, v in dms.items())
        + "; approaches by their mean over the data models: "
        + ", ".join(f"{k} {v:.2f} cm" for k, v in aps.items())
        + f"). The paper's: {paper}. "
    )
    if not diffs:
        sentence += "The same ranking as the paper's."
    else:
        sentence += "It differs from the paper's: " + "; ".join(diffs) + "."
        if best_dm != "bone":
            sentence += " Overall the joint model is the more accurate one here, unlike the paper."
    out["sentence"] = sentence
    return out


# --- Markdown --------------------------------------------------------------------------------


def _spec_line(report: dict) -> str:
    s = report.get("spec") or {}
    reg = s.get("registration", "?")
    reg_text = (
        f"registration estimated by the registrar from a {s.get('registration_s', 0):.0f} s walk"
        if reg == "registrar"
        else f"registration: {reg}"
    )
    return (
        f"Simulated rig: {s.get('sensors', '?')} sensors, {s.get('participants', '?')} "
        f"participant(s) x {s.get('duration_s', 0):.0f} s of {s.get('motion', '?')} movement in "
        f"a {2 * s.get('area_half_m', 0):.1f} m square, seed {s.get('seed', '?')}; {reg_text}. "
        f"Evaluation took {_f(report.get('seconds'), 0)} s."
    )


def _settings_line(report: dict) -> str:
    st = report.get("settings") or {}
    if not st:
        return ""
    fl = st.get("filters") or {}
    on = [k for k, v in fl.items() if v is True]
    return (
        f"Final settings: {st.get('data_model')} model, {st.get('approach')} approach, weight "
        f"power {st.get('weight_power')}, {st.get('rate_hz')} Hz, delay "
        f"{1000 * st.get('delay_s', 0):.0f} ms, sensor lag {1000 * st.get('sensor_lag_s', 0):.0f} "
        f"ms; filters on: {', '.join(on) or 'none'}."
    )


def _headline(report: dict, p: dict) -> list[str]:
    final, best, tm = report.get("final"), report.get("best_single"), report.get("tracked_mean")
    pt = p["table1"]["Mean"]
    red_b = _reduction(report, "reduction_vs_best_single", best)
    red_t = _reduction(report, "reduction_vs_tracked_mean", tm)
    paper_best = pt["fusionkit_cm"] + p["best_single_reduction_cm"]
    sensor = best.get("sensor", "?") if best else "?"
    lines = [
        "## Headline",
        "",
        "| figure | here | paper |",
        "| --- | ---: | ---: |",
        f"| fused skeleton, mean ± SD (cm) | {_f(_mean(final))} ± {_f(_sd(final))} "
        f"| {pt['fusionkit_cm']:.2f} ± {pt['fusionkit_sd_cm']:.2f} |",
        f"| best single Kinect ({sensor}), mean (cm) | {_f(_mean(best))} "
        f"| ≈ {paper_best:.1f} (2.64 + 9.4) |",
        f"| mean of tracked joints, mean (cm) | {_f(_mean(tm))} | {pt['tracked_cm']:.2f} |",
        f"| reduction vs the best single Kinect | {_pct(red_b)} "
        f"({_f(_delta(_mean(best), _mean(final)))} cm) "
        f"| {_pct(p['reduction_vs_best_single'], 0)} ({p['best_single_reduction_cm']:.1f} cm) |",
        f"| reduction vs the mean of tracked joints | {_pct(red_t)} "
        f"({_f(_delta(_mean(tm), _mean(final)))} cm) "
        f"| {_pct(p['reduction_vs_tracked_mean'], 0)} ({p['tracked_reduction_cm']:.1f} cm) |",
        f"| ticks with a fused user | {_cov(final)} | {_DASH} |",
    ]
    if final and final.get("ids_per_session") is not None:
        ids = final["ids_per_session"]
        lines.append(
            f"| user ids per session (1: one id throughout) | {', '.join(map(str, ids))} "
            f"| {_DASH} |"
        )
    if final and final.get("extra_users") is not None:
        lines.append(
            f"| extra users (user-ticks beyond the one person) | {final['extra_users']} | {_DASH} |"
        )
    return lines


def _table1(report: dict, p: dict) -> list[str]:
    final, tm, best = report.get("final"), report.get("tracked_mean"), report.get("best_single")
    lines = [
        "## Table 1: error per joint group (cm)",
        "",
        "| joint | fused | SD | tracked joints | SD | best single | paper FusionKit | SD "
        "| paper tracked joints | SD |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for g in (*JOINT_GROUPS, "Mean"):
        fm, fs = table1_row(final, g)
        tmm, tms = table1_row(tm, g)
        bm, _ = table1_row(best, g)
        pg = p["table1"].get(g, {})
        name = f"**{g}**" if g == "Mean" else g
        lines.append(
            f"| {name} | {_f(fm)} | {_f(fs)} | {_f(tmm)} | {_f(tms)} | {_f(bm)} "
            f"| {_f(pg.get('fusionkit_cm'))} | {_f(pg.get('fusionkit_sd_cm'))} "
            f"| {_f(pg.get('tracked_cm'))} | {_f(pg.get('tracked_sd_cm'))} |"
        )
    note = (
        "Mean: over the joints of the 12 rows, as the paper's (the hands, hand tips and thumbs "
        "are not in Table 1)."
    )
    return [*lines, "", note]


def _baselines(report: dict, p: dict) -> list[str]:
    pt = p["table1"]["Mean"]
    best = report.get("best_single")
    rows = [(f"best single Kinect ({best.get('sensor', '?') if best else '?'})", best, None)]
    rows += [(f"sensor {sid}", s, None) for sid, s in (report.get("sensors") or {}).items()]
    rows += [
        ("mean of tracked joints (paper's baseline)", report.get("tracked_mean"), pt["tracked_cm"]),
        ("Caon et al. 2011", report.get("caon"), None),
        ("Kitsikidis et al. 2014", report.get("kitsikidis"), None),
        ("FusionKit, final settings", report.get("final"), pt["fusionkit_cm"]),
    ]
    lines = [
        "## Baselines",
        "",
        "| method | mean (cm) | SD (cm) | coverage | paper mean (cm) |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    for name, s, pm in rows:
        lines.append(f"| {name} | {_f(_mean(s))} | {_f(_sd(s))} | {_cov(s)} | {_f(pm)} |")
    return lines


def _combinations(report: dict, p: dict) -> list[str]:
    combos = report.get("combinations") or {}
    r = rank_combinations(report)
    lines = [
        "## Data models x fusion approaches (mean error, cm; best in bold)",
        "",
        "| data model | " + " | ".join(APPROACHES) + " |",
        "| --- |" + " ---: |" * len(APPROACHES),
    ]
    pc = p.get("combinations_cm") or {}
    for dm in DATA_MODELS:
        cells = []
        for ap in APPROACHES:
            key = f"{dm}/{ap}"
            text = _f(_mean(combos.get(key)))
            if key == r["best"]:
                text = f"**{text}**"
            if key in pc:
                text += f" (paper ≈ {pc[key]:.1f})"
            cells.append(text)
        lines.append(f"| {dm} | " + " | ".join(cells) + " |")
    return [*lines, "", r["sentence"]]


def _change_text(change) -> str:
    if not isinstance(change, dict) or not change:
        return _DASH

    def flat(d, prefix=""):
        for k, v in d.items():
            if isinstance(v, dict):
                yield from flat(v, f"{prefix}{k}.")
            else:
                yield f"{prefix}{k}={str(v).lower() if isinstance(v, bool) else v}"

    return ", ".join(f"`{x}`" for x in flat(change))


def _filters(report: dict) -> list[str]:
    fm = _mean(report.get("final"))
    lines = [
        "## Filters and variants",
        "",
        "Each row is the final settings with one thing changed; change = its mean minus the "
        f"final {_f(fm)} cm (positive: worse than the final settings).",
        "",
        "| filter | final | in this run | mean (cm) | SD (cm) | coverage | change (cm) |",
        "| --- | --- | --- | ---: | ---: | ---: | ---: |",
    ]
    for name, s in (report.get("filters") or {}).items():
        state = s.get("state") if s else None
        flipped: dict[str | None, str] = {"on": "off", "off": "on"}
        final_state = flipped.get(state, _DASH)
        lines.append(
            f"| {name} | {final_state} | {state or _DASH} | {_f(_mean(s))} | {_f(_sd(s))} "
            f"| {_cov(s)} | {_signed(_delta(_mean(s), fm))} |"
        )
    lines += [
        "",
        "| variant | settings changed | mean (cm) | SD (cm) | coverage | change (cm) |",
        "| --- | --- | ---: | ---: | ---: | ---: |",
    ]
    for name, s in (report.get("variants") or {}).items():
        lines.append(
            f"| {name} | {_change_text(s.get('change') if s else None)} | {_f(_mean(s))} "
            f"| {_f(_sd(s))} | {_cov(s)} | {_signed(_delta(_mean(s), fm))} |"
        )
    return lines


def _delays(report: dict) -> list[str]:
    fm = _mean(report.get("final"))
    st = report.get("settings") or {}
    current = 1000 * st["delay_s"] if _ok(st.get("delay_s")) else None
    lines = [
        "## Error against the output delay",
        "",
        "The output is fused at t - delay (the paper's default: 35 ms).",
        "",
        "| delay (ms) | mean (cm) | SD (cm) | coverage | change (cm) |",
        "| ---: | ---: | ---: | ---: | ---: |",
    ]
    for d, s in _delay_items(report):
        mark = " (final)" if current is not None and abs(d - current) < 0.5 else ""
        lines.append(
            f"| {d:.0f}{mark} | {_f(_mean(s))} | {_f(_sd(s))} | {_cov(s)} "
            f"| {_signed(_delta(_mean(s), fm))} |"
        )
    return lines


def _registration(report: dict) -> list[str]:
    lines = [
        "## Registration the fusion ran on",
        "",
        "| sensor | rotation error (deg) | translation error (cm) |",
        "| --- | ---: | ---: |",
    ]
    regs = report.get("registration") or {}
    for sid, r in regs.items():
        r = r or {}
        lines.append(
            f"| {sid} | {_f(r.get('rotation_error_deg'))} | {_f(r.get('translation_error_cm'))} |"
        )
    missing = [s for s in (report.get("sensors") or {}) if s not in regs]
    if missing:
        lines += ["", f"Not registered (left out of the fusion): {', '.join(missing)}."]
    return lines


def format_report(report: dict) -> str:
    """The report as Markdown: headline, Table 1, baselines, combinations and their ranking,
    filters and variants, delays, registration."""
    p = _paper(report)
    parts = [
        [
            "# FusionKit evaluation: the fused skeleton against the simulator's truth",
            "",
            _spec_line(report),
            _settings_line(report),
        ],
        _headline(report, p),
        _table1(report, p),
        _baselines(report, p),
        _combinations(report, p),
        _filters(report),
        _delays(report),
        _registration(report),
    ]
    return "\n\n".join("\n".join(x for x in part if x is not None) for part in parts) + "\n"


# --- files -----------------------------------------------------------------------------------


def _default(obj):
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (set, frozenset, tuple)):
        return list(obj)
    raise TypeError(f"not JSON-serialisable: {type(obj).__name__}")


def report_json(report: dict) -> bytes:
    """The report as indented JSON (numpy arrays and scalars converted, NaN as null)."""
    import orjson

    return orjson.dumps(
        report,
        default=_default,
        option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS,
    )


def write_text_reports(
    report: dict,
    markdown: str,
    json_path: str | Path | None,
    md_path: str | Path | None,
    png_dir: str | Path | None,
    default_stem: str,
) -> tuple[list[Path], Path | None, str]:
    """An evaluation's JSON (atomically) to ``json_path`` and its ``markdown`` to ``md_path``;
    returns (the paths written, where its PNGs go: ``png_dir``, else beside the JSON, else
    beside the Markdown, None without any of the three; their stem: the JSON's or the
    Markdown's, else ``default_stem``)."""
    written = []
    if json_path is not None:
        written.append(write_atomic(Path(json_path), report_json(report)))
    if md_path is not None:
        written.append(write_atomic(Path(md_path), markdown.encode()))
    first = next((Path(x) for x in (json_path, md_path) if x is not None), None)
    if png_dir is None and first is not None:
        png_dir = first.parent
    stem = first.stem if first is not None else default_stem
    return written, None if png_dir is None else Path(png_dir), stem


def write_report(
    report: dict,
    json_path: str | Path | None = None,
    md_path: str | Path | None = None,
    png_dir: str | Path | None = None,
    stem: str | None = None,
) -> list[Path]:
    """Write the JSON (atomically) to ``json_path``, the Markdown to ``md_path`` and the PNGs
    into ``png_dir`` (default: beside the JSON, else beside the Markdown; none without any of
    the three), named after ``stem`` (default: the JSON's or the Markdown's stem, else
    "fusion-eval"). Returns the paths written."""
    markdown = format_report(report) if md_path is not None else ""
    written, png_dir, default = write_text_reports(
        report, markdown, json_path, md_path, png_dir, "fusion-eval"
    )
    if png_dir is not None:
        written += plot_report(report, png_dir, stem or default)
    return written
