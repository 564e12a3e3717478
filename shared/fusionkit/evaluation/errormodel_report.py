"""`fusionkit train` output: the training report as markdown tables and PNGs.

* the overall offsets of the four models beside the paper's (8.5 / 6.4 / 4.4 / 3.2 cm);
* the per-joint offsets in the layout of the paper's Table 1 (left/right pooled);
* the influence of each heuristic per joint (Figure 3) and the explained error;
* PNGs: the per-joint offsets of each model, and Figure-3 style stacked influence bars.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fusionkit.skeleton import JOINT_GROUPS, JOINT_NAMES

__all__ = ["format_report", "plot_offsets", "plot_influence", "write_outputs", "PNG_NAMES"]

_MODELS = ("state_linear", "linear", "gamma", "boosting")
_HEURISTIC_LABELS = {
    "state": "tracking state",
    "distance_m": "distance",
    "fov_x": "horizontal FoV",
    "fov_y": "vertical FoV",
    "rotation_deg": "user rotation",
    "jitter_cm": "jitter",
    "bone_length_dev_cm": "bone length",
    "bone_view_angle_deg": "bone angle",
    "partner_distance_cm": "partner distance",
}
_COLORS = ("#8c8c8c", "#4a7ab5", "#e0a030", "#c0392b")
#: PNG file names written by :func:`write_outputs`.
PNG_NAMES = {"offsets": "errormodel_offsets.png", "influence": "errormodel_influence.png"}


def _f(v, digits: int = 2) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def _pct(v) -> str:
    return "–" if v is None else f"{100 * v:.0f} %"


def format_report(r: dict) -> str:
    """The report as markdown: overall offsets beside the paper, Table-1 groups, influences."""
    p, m, d = r["paper"], r["models"], r["dataset"]
    lines = [
        "# Error models: predicted vs measured joint error",
        "",
        f"Simulated study: {len(d['participants'])} participants x {len(d['motions'])} motions, "
        f"{d['minutes']:.1f} min, {len(d['sensors'])} sensors; {d['frames']} sensor frames, "
        f"{d['body_frames']} tracked body frames, {d['rows']} joint rows kept "
        f"(every {d['frame_stride']}. frame). Leave-one-participant-out cross-validation; "
        f"seed {r['seed']}, study seed {r.get('study_seed', r['seed'])}.",
        "",
        "| figure | sim | paper |",
        "|---|---:|---:|",
        f"| mean measured error (cm) | {r['mean_error_cm']:.2f} | {p['mean_error_cm']:.1f} |",
    ]
    for k in _MODELS:
        lines.append(f"| offset `{k}` (cm) | {m[k]['offset_cm']:.2f} | {p['offset_cm'][k]:.1f} |")
    lines.append(
        f"| offset, joint mean only (cm) | {r['baseline_joint_mean']['offset_cm']:.2f} | – |"
    )
    h = r["highlights"]
    lines += [
        f"| gamma, central joints (cm) | {h['gamma_central_cm']:.2f} | "
        f"{p['gamma_central_cm']:.1f} |",
        f"| gamma, wrists (cm) | {h['gamma_wrist_cm']:.2f} | {p['gamma_wrist_cm']:.1f} |",
        f"| boosting, spine shoulder + neck (cm) | {h['boosting_spine_shoulder_neck_cm']:.2f} | "
        f"{p['boosting_spine_shoulder_neck_cm']:.1f} |",
        f"| boosting, wrists + feet (cm) | {h['boosting_wrists_feet_cm']:.2f} | "
        f"{p['boosting_wrists_feet_cm']:.1f} |",
        f"| explained, wrists | {_pct(h['explained_wrist'])} | {_pct(p['explained_wrist'])} |",
        f"| explained, neck | {_pct(h['explained_neck'])} | {_pct(p['explained_neck'])} |",
        f"| joints where user rotation has the highest influence | "
        f"{h['rotation_top_joints']} / 25 | {p['rotation_top_joints']} / 25 |",
        "",
        f"Ranking (worst to best): {' > '.join(r['ranking'])}; as in the paper: "
        f"{'yes' if r['ranking_as_in_paper'] else 'no'}."
        + (f" {r['ranking_explanation']}." if r["ranking_explanation"] else ""),
        "",
        f"Boosting: **{r['boosting_choice']['chosen']}**. {r['boosting_choice']['reason']}.",
        "",
        "## Offset per joint group (cm, layout of the paper's Table 1)",
        "",
        "| joint group | " + " | ".join(_MODELS) + " | explained |",
        "|---|" + "---:|" * (len(_MODELS) + 1),
    ]
    for g, js in JOINT_GROUPS.items():
        ex = [r["explained"][JOINT_NAMES[j]] for j in js]
        ex_mean = None if any(v is None for v in ex) else float(np.mean(ex))
        cells = [_f(m[k]["per_group_offset_cm"][g]) for k in _MODELS]
        lines.append(f"| {g} | " + " | ".join(cells) + f" | {_pct(ex_mean)} |")
    lines.append("| all joints | " + " | ".join(_f(m[k]["offset_cm"]) for k in _MODELS) + " | |")
    lines += [
        "",
        "## Offset per tracking state (cm)",
        "",
        "| state | rows | " + " | ".join(_MODELS) + " |",
        "|---|---:|" + "---:|" * len(_MODELS),
    ]
    for s, n in m["boosting"]["per_state_rows"].items():
        cells = [_f(m[k]["per_state_offset_cm"].get(s)) for k in _MODELS]
        lines.append(f"| {s} | {n} | " + " | ".join(cells) + " |")
    heur = list(next(iter(r["influence_share"].values())))
    lines += [
        "",
        "## Influence of the heuristics per joint (Figure 3)",
        "",
        "Share of each joint's explained error (%); explained = "
        + r["definitions"]["explained"]
        + ".",
        "",
        "| joint | explained | " + " | ".join(_HEURISTIC_LABELS.get(x, x) for x in heur) + " |",
        "|---|---:|" + "---:|" * len(heur),
    ]
    for jn in JOINT_NAMES:
        sh = r["influence_share"][jn]
        lines.append(
            f"| {jn} | {_pct(r['explained'][jn])} | "
            + " | ".join(f"{100 * sh[x]:.0f}" for x in heur)
            + " |"
        )
    lines += [
        "",
        "## Time per stage (s)",
        "",
        "| stage | s |",
        "|---|---:|",
        *(f"| {k} | {v:.1f} |" for k, v in r["seconds"].items()),
    ]
    return "\n".join(lines) + "\n"


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_offsets(r: dict, path: Path) -> None:
    """Grouped bars: the cross-validated offset per joint of each model, with the overall mean."""
    plt = _plt()
    names = list(JOINT_NAMES)
    x = np.arange(len(names))
    w = 0.8 / len(_MODELS)
    fig, ax = plt.subplots(figsize=(12, 4.6), dpi=110)
    for i, (k, c) in enumerate(zip(_MODELS, _COLORS, strict=True)):
        pj = r["models"][k]["per_joint_offset_cm"]
        vals = [np.nan if pj[n] is None else pj[n] for n in names]
        ax.bar(
            x + (i - 1.5) * w, vals, w, color=c, label=f"{k} ({r['models'][k]['offset_cm']:.1f})"
        )
    ax.set_xticks(x, names, rotation=60, ha="right", fontsize=8)
    ax.set_ylabel("offset |predicted - measured| (cm)")
    ax.set_title(
        "Cross-validated offset per joint (leave one participant out); "
        f"mean measured error {r['mean_error_cm']:.1f} cm"
    )
    ax.legend(loc="upper left", fontsize=8, title="model (mean cm)", title_fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_influence(r: dict, path: Path) -> None:
    """Figure 3: per joint, stacked influences of the heuristics summing to the explained error."""
    plt = _plt()
    names = list(JOINT_NAMES)
    heur = list(next(iter(r["influence"].values())))
    cmap = plt.get_cmap("tab10")
    fig, ax = plt.subplots(figsize=(12, 4.6), dpi=110)
    bottom = np.zeros(len(names))
    for i, hname in enumerate(heur):
        vals = np.array([100 * r["influence"][n][hname] for n in names])
        ax.bar(
            names,
            vals,
            0.75,
            bottom=bottom,
            color=cmap(i),
            label=_HEURISTIC_LABELS.get(hname, hname),
        )
        bottom += vals
    ax.set_xticks(range(len(names)), names, rotation=60, ha="right", fontsize=8)
    ax.set_ylabel("influence (% of the error offset explained)")
    ax.set_ylim(0, 100)
    ax.set_title("Influence of the heuristics on the tracking error (boosting model, permutation)")
    ax.legend(loc="upper right", fontsize=7, ncol=4)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_outputs(report: dict, json_path, png_dir=None) -> list[Path]:
    """Write ``json_path`` (the report), the markdown tables beside it (``.md``) and the two PNGs
    into ``png_dir`` (default: beside the JSON). Returns the paths written."""
    import orjson

    json_path = Path(json_path)
    png_dir = Path(png_dir) if png_dir is not None else json_path.parent
    json_path.parent.mkdir(parents=True, exist_ok=True)
    png_dir.mkdir(parents=True, exist_ok=True)
    json_path.write_bytes(
        orjson.dumps(report, option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY)
    )
    md = json_path.with_suffix(".md")
    md.write_text(format_report(report))
    offsets_png, influence_png = png_dir / PNG_NAMES["offsets"], png_dir / PNG_NAMES["influence"]
    plot_offsets(report, offsets_png)
    plot_influence(report, influence_png)
    return [json_path, md, offsets_png, influence_png]
