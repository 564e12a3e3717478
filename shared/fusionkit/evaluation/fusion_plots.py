"""``fusionkit eval``'s PNGs (matplotlib, Agg): the per-group errors beside the paper's, the
six combinations, the error against the output delay and what each filter changes.

The report dict is the one of :func:`fusionkit.evaluation.fusion.evaluate`; a missing summary
is drawn as NaN (no bar).
"""

from __future__ import annotations

from pathlib import Path

from fusionkit.evaluation.fusion_paper import (
    _delay_items,
    _delta,
    _f,
    _mean,
    _nan,
    _paper,
    _sd,
    table1_row,
)
from fusionkit.fusion.settings import APPROACHES, DATA_MODELS
from fusionkit.skeleton import JOINT_GROUPS

__all__ = ["PNG_SUFFIXES", "plot_report"]

#: File name suffixes of the PNGs :func:`plot_report` writes (``{stem}-{suffix}.png``).
PNG_SUFFIXES = ("groups", "combinations", "delays", "filters")


def _plot_groups(report: dict, p: dict, plt, path: Path) -> None:
    import numpy as np

    groups = (*JOINT_GROUPS, "Mean")
    sensor = (report.get("best_single") or {}).get("sensor", "?")
    paper_rows = p["table1"]
    summaries = [
        ("fused (final)", report.get("final"), "#c0392b"),
        ("mean of tracked joints", report.get("tracked_mean"), "#e0a030"),
        (f"best single Kinect ({sensor})", report.get("best_single"), "#8c8c8c"),
    ]
    series = [(label, [table1_row(s, g)[0] for g in groups], c) for label, s, c in summaries]
    series.append(
        ("paper FusionKit", [paper_rows.get(g, {}).get("fusionkit_cm") for g in groups], "#4a7ab5")
    )
    x = np.arange(len(groups))
    w = 0.2
    fig, ax = plt.subplots(figsize=(12, 4.5), dpi=110)
    for k, (label, vals, color) in enumerate(series):
        ax.bar(x + (k - 1.5) * w, [_nan(v) for v in vals], w, label=label, color=color)
    ax.set_xticks(x, groups, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("mean error (cm)")
    ax.set_title("Error per joint group (the paper's Table 1 rows)")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _plot_combinations(report: dict, p: dict, plt, path: Path) -> None:
    import numpy as np

    combos = report.get("combinations") or {}
    pc = p.get("combinations_cm") or {}
    x = np.arange(len(APPROACHES))
    w = 0.36
    fig, ax = plt.subplots(figsize=(6.5, 4), dpi=110)
    for k, (dm, color) in enumerate(zip(DATA_MODELS, ("#8c8c8c", "#4a7ab5"), strict=True)):
        vals = [_nan(_mean(combos.get(f"{dm}/{ap}"))) for ap in APPROACHES]
        sds = [_nan(_sd(combos.get(f"{dm}/{ap}"))) for ap in APPROACHES]
        ax.bar(x + (k - 0.5) * w, vals, w, yerr=sds, capsize=3, label=f"{dm} model", color=color)
        for i, ap in enumerate(APPROACHES):
            if f"{dm}/{ap}" in pc:
                ax.plot(
                    x[i] + (k - 0.5) * w,
                    pc[f"{dm}/{ap}"],
                    "k_",
                    ms=18,
                    mew=2,
                    label="paper (approx.)" if k == 0 else None,
                )
    ax.set_xticks(x, APPROACHES)
    ax.set_ylabel("mean error (cm), ± SD")
    ax.set_title("Data models x fusion approaches")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _plot_delays(report: dict, plt, path: Path) -> None:
    items = _delay_items(report)
    d = [x for x, _ in items]
    m = [_nan(_mean(s)) for _, s in items]
    sd = [_nan(_sd(s)) for _, s in items]
    fig, ax = plt.subplots(figsize=(6.5, 4), dpi=110)
    ax.errorbar(d, m, yerr=sd, marker="o", capsize=3, color="#c0392b", label="fused, mean ± SD")
    ax.axvline(35, color="#555", ls="--", lw=1, label="paper's default delay (35 ms)")
    ax.set_xlabel("output delay (ms)")
    ax.set_ylabel("mean error (cm)")
    ax.set_title("Error against the output delay")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _plot_filters(report: dict, plt, path: Path) -> None:
    fm = _mean(report.get("final"))
    rows = [
        (f"{n} {s.get('state', '?') if s else '?'}", _delta(_mean(s), fm))
        for n, s in (report.get("filters") or {}).items()
    ]
    rows += [(n, _delta(_mean(s), fm)) for n, s in (report.get("variants") or {}).items()]
    fig, ax = plt.subplots(figsize=(8, 0.35 * max(len(rows), 1) + 1.4), dpi=110)
    if rows:
        vals = [_nan(v) for _, v in rows]
        colors = ["#c0392b" if v > 0 else "#2e8b57" for v in vals]
        ax.barh(range(len(rows)), vals, color=colors)
        ax.set_yticks(range(len(rows)), [n for n, _ in rows], fontsize=8)
        ax.invert_yaxis()
    ax.axvline(0, color="k", lw=0.8)
    ax.set_xlabel(f"change of the mean error vs the final settings ({_f(fm)} cm), cm")
    ax.set_title("Filters and variants (positive: worse than final)")
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_report(report: dict, directory: str | Path, stem: str) -> list[Path]:
    """Write ``{stem}-groups.png`` (per-group error: fused, tracked mean, best single, paper),
    ``{stem}-combinations.png``, ``{stem}-delays.png`` and ``{stem}-filters.png`` into
    ``directory`` (created). Returns their paths in that order."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    p = _paper(report)
    paths = [directory / f"{stem}-{s}.png" for s in PNG_SUFFIXES]
    _plot_groups(report, p, plt, paths[0])
    _plot_combinations(report, p, plt, paths[1])
    _plot_delays(report, plt, paths[2])
    _plot_filters(report, plt, paths[3])
    return paths
