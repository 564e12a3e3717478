"""The paper's figures and the numbers of ``fusionkit eval``'s report, shared by its Markdown
(:mod:`.fusion_report`) and its plots (:mod:`.fusion_plots`).

:data:`PAPER`: Table 1 and the "System" paragraph's figures; :func:`table1_row`: a summary's
(mean, SD) for a Table 1 row; the formatting helpers show a missing figure as "—".
"""

from __future__ import annotations

import math

from fusionkit.skeleton import JOINT_GROUPS, JOINT_NAMES

__all__ = ["PAPER", "table1_row"]

#: The paper's figures (Table 1 and the "System" paragraph); used where a report lacks them.
#: The paper's Table 1 (cm): FusionKit mean, SD; tracked joints mean, SD.
_TABLE1 = {
    "Head": (2.66, 2.65, 2.79, 2.46),
    "Neck": (1.43, 1.94, 2.795, 2.61),
    "Spine Shoulder": (1.28, 1.71, 2.04, 2.59),
    "Shoulder l/r": (1.27, 1.90, 5.51, 4.33),
    "Elbow l/r": (3.32, 2.31, 12.70, 8.95),
    "Wrist l/r": (4.37, 2.64, 16.13, 14.51),
    "Spine Mid": (1.06, 1.92, 2.37, 2.40),
    "Spine Base": (1.90, 1.74, 1.78, 2.52),
    "Hip l/r": (2.54, 2.19, 6.13, 2.93),
    "Knee l/r": (3.04, 2.14, 9.67, 4.49),
    "Ankle l/r": (2.74, 2.74, 9.76, 6.12),
    "Foot l/r": (3.60, 2.59, 13.87, 7.65),
    "Mean": (2.64, 2.41, 8.38, 8.41),
}

#: The paper's figures (Table 1 and the "System" paragraph); used where a report lacks them.
PAPER: dict = {
    "table1": {
        g: dict(
            zip(("fusionkit_cm", "fusionkit_sd_cm", "tracked_cm", "tracked_sd_cm"), v, strict=True)
        )
        for g, v in _TABLE1.items()
    },
    "reduction_vs_best_single": 0.78,
    "reduction_vs_tracked_mean": 0.68,
    "ranking": "bone > joint; outlier >= best > weighted",
    # "reduced by 9.4 cm in mean (around 78%)" and "by 5.7 cm (around 68%)": the best single
    # Kinect was about 2.64 + 9.4 cm; the text's 5.7 cm vs Table 1's 8.38 - 2.64 = 5.74 cm.
    "best_single_reduction_cm": 9.4,
    "tracked_reduction_cm": 5.7,
    # "a mean error of around 2.6 cm compared to 3.3 cm using the joint model" (outlier fusion)
    "combinations_cm": {"bone/outlier": 2.6, "joint/outlier": 3.3},
}

_DASH = "—"
_TABLE1_JOINTS = tuple(j for js in JOINT_GROUPS.values() for j in js)


# --- numbers ---------------------------------------------------------------------------------


def _ok(v) -> bool:
    return v is not None and isinstance(v, (int, float)) and math.isfinite(v)


def _f(v, digits: int = 2) -> str:
    return f"{v:.{digits}f}" if _ok(v) else _DASH


def _signed(v, digits: int = 2) -> str:
    return f"{v:+.{digits}f}" if _ok(v) else _DASH


def _pct(v, digits: int = 1) -> str:
    return f"{100 * v:.{digits}f} %" if _ok(v) else _DASH


def _mean(s: dict | None):
    return s.get("mean_cm") if s else None


def _sd(s: dict | None):
    return s.get("sd_cm") if s else None


def _cov(s: dict | None) -> str:
    return _pct(s.get("coverage"), 0) if s else _DASH


def _paper(report: dict) -> dict:
    """The report's paper figures, completed with :data:`PAPER` where it lacks some."""
    p = dict(PAPER)
    p.update(report.get("paper") or {})
    t = dict(PAPER["table1"])
    t.update((report.get("paper") or {}).get("table1") or {})
    p["table1"] = t
    return p


def _delta(a, b):
    return a - b if _ok(a) and _ok(b) else None


def table1_row(s: dict | None, group: str) -> tuple[float | None, float | None]:
    """(mean, SD) in cm of summary ``s`` for a Table-1 row: a joint group or "Mean".

    "Mean" is over the joints of the 12 rows, as the paper's: the summary's ``per_group["Mean"]``
    if it has one, else its overall ``mean_cm`` / ``sd_cm`` (which evaluate() takes over those
    joints), else pooled from the per-joint means and SDs (equal samples per joint)."""
    if not s:
        return None, None
    g = (s.get("per_group") or {}).get(group)
    if g is not None:
        return g.get("mean_cm"), g.get("sd_cm")
    if group != "Mean":
        return None, None
    if _ok(s.get("mean_cm")):
        return s.get("mean_cm"), s.get("sd_cm")
    pj = s.get("per_joint") or {}
    found = [pj.get(JOINT_NAMES[j]) for j in _TABLE1_JOINTS]
    rows = [r for r in found if r and _ok(r.get("mean_cm")) and _ok(r.get("sd_cm"))]
    if not rows:
        return None, None
    m = sum(r["mean_cm"] for r in rows) / len(rows)
    second = sum(r["sd_cm"] ** 2 + r["mean_cm"] ** 2 for r in rows) / len(rows)
    return m, math.sqrt(max(second - m * m, 0.0))


def _reduction(report: dict, key: str, baseline: dict | None):
    v = report.get(key)
    if _ok(v):
        return v
    f, b = _mean(report.get("final")), _mean(baseline)
    return 1 - f / b if _ok(f) and _ok(b) and b > 0 else None


def _nan(v) -> float:
    return float(v) if _ok(v) else float("nan")


def _delay_items(report: dict) -> list[tuple[float, dict | None]]:
    items = []
    for k, s in (report.get("delays") or {}).items():
        try:
            d = float(s["delay_ms"]) if s and _ok(s.get("delay_ms")) else float(k)
        except ValueError:
            continue
        items.append((d, s))
    return sorted(items, key=lambda x: x[0])
