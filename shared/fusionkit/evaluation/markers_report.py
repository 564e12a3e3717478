"""``fusionkit eval markers`` as people read it: the Markdown report with issue 13's acceptance
targets beside the figures, and the PNGs (single-sensor error against depth; per-body errors).

The report dict is the one of :func:`fusionkit.evaluation.markers_eval.evaluate_markers`.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["PNG_SUFFIXES", "TARGETS", "acceptance", "format_report", "write_report"]

#: File name suffixes of the PNGs (``{stem}-{suffix}.png``).
PNG_SUFFIXES = ("error-vs-depth", "bodies")


def _f(v, fmt: str = ".2f", unit: str = "") -> str:
    return "-" if v is None else f"{format(v, fmt)}{unit}"


def _pct(v) -> str:
    return "-" if v is None else f"{100 * v:.1f} %"


#: Issue 13's acceptance: (target, the report's figure (dotted key), "<=", "<" or ">=", the
#: bound: a number or another figure's key, the figure's unit).
TARGETS = (
    ("fused marker error <= 1.0 cm", "markers.fused_mean_cm", "<=", 1.0, "cm"),
    (
        "fused below the best single sensor (all fused markers vs its own)",
        "markers.fused_mean_cm",
        "<",
        "markers.best_single_mean_cm",
        "cm",
    ),
    # the like-for-like comparison: the fused error on the (frame, marker) pairs the best
    # sensor gave alone; the row above also counts the markers only poorer sensors see
    (
        "fused below the best single sensor (on the markers it sees)",
        "markers.fused_on_best_single_markers_cm",
        "<",
        "markers.best_single_mean_cm",
        "cm",
    ),
    ("marker registration <= 0.5 deg", "registration.marker.worst_rotation_deg", "<=", 0.5, "deg"),
    ("marker registration <= 1 cm", "registration.marker.worst_translation_cm", "<=", 1.0, "cm"),
    ("rigid position <= 1.0 cm", "rigid.position_mean_cm", "<=", 1.0, "cm"),
    ("rigid orientation <= 2 deg", "rigid.orientation_mean_deg", "<=", 2.0, "deg"),
    ("identification >= 99 %", "rigid.identification_rate", ">=", 0.99, "%"),
    ("zero swaps", "rigid.swaps", "<=", 0, ""),
    ("detection precision >= 99 % (after the mask)", "detection.precision", ">=", 0.99, "%"),
)


def _get(report: dict, dotted: str):
    value = report
    for key in dotted.split("."):
        value = value[key]
    return value


def _figure(value, unit: str) -> str:
    if value is None:
        return "-"
    return _pct(value) if unit == "%" else f"{value:.3g} {unit}".strip()


def _holds(report: dict, key: str, op: str, bound) -> bool:
    """Whether the figure at ``key`` meets ``op bound`` (a missing figure does not)."""
    value = _get(report, key)
    limit = _get(report, bound) if isinstance(bound, str) else bound
    holds = value is not None and limit is not None
    if holds:
        holds = {"<=": value <= limit, "<": value < limit, ">=": value >= limit}[op]
    return bool(holds)


def acceptance(report: dict) -> dict[str, bool]:
    """Each acceptance target of issue 13 -> whether this report meets it."""
    return {name: _holds(report, key, op, bound) for name, key, op, bound, _ in TARGETS}


def _acceptance_rows(report: dict) -> list[str]:
    rows = []
    for name, key, op, bound, unit in TARGETS:
        shown = _figure(_get(report, key), unit)
        if isinstance(bound, str):
            shown += f" vs {_figure(_get(report, bound), unit)}"
            if bound == "markers.best_single_mean_cm":
                shown += f" ({report['markers']['best_single_sensor']})"
        ok = _holds(report, key, op, bound)
        rows.append(f"| {name} | {shown} | {'yes' if ok else '**no**'} |")
    return rows


def format_report(report: dict) -> str:
    """Markdown: acceptance, detection, markers, registration, rigid bodies."""
    r, det, mk, rg = report, report["detection"], report["markers"], report["registration"]
    quick = " (--quick: a smoke check, not the acceptance run)" if r["quick"] else ""
    lines = [
        f"# Markers and rigid bodies against the truth, seed {r['seed']}{quick}",
        "",
        f"Simulated marker rig: {r['sensors']} sensors, {r['people']} people; props run "
        f"{r['duration_s']:g} s (wand, tool, headset; shiny spots, a reflective strip, "
        f"emitters), registration run {r['registration_s']:g} s (one marker in a hand). "
        f"Automatic mask from {r['mask_frames']} empty-room frames. Simplifications: "
        f"{r['simplifications']}.",
        "",
        "## Acceptance (issue 13)",
        "",
        "| target | measured | holds |",
        "| --- | --- | --- |",
    ]
    lines += _acceptance_rows(r)
    lines += [
        "",
        "## Detection (per sensor, after the mask)",
        "",
        "| sensor | frames | recall | precision | false positives | mean error (cm) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for s, v in det["per_sensor"].items():
        lines.append(
            f"| {s} | {v['frames']} | {_pct(v['recall'])} | {_pct(v['precision'])} "
            f"| {v['false_positives']} | {_f(v['error_mean_cm'])} |"
        )
    lines.append(
        f"| all | | {_pct(det['recall'])} | {_pct(det['precision'])} | {det['false_positives']} "
        f"| {_f(det['single_mean_cm'])} |"
    )
    lines += ["", "Single-sensor error against depth:", ""]
    lines += ["| depth (m) | detections | mean (cm) | p95 (cm) | predicted mean (cm) |"]
    lines += ["| --- | --- | --- | --- | --- |"]
    for b in det["error_by_depth"]:
        lo, hi = b["depth_m"]
        lines.append(
            f"| {lo:.1f}-{hi:.1f} | {b['count']} | {b['mean_cm']:.2f} | {b['p95_cm']:.2f} "
            f"| {b['predicted_mean_cm']:.2f} |"
        )
    lines += [
        "",
        "## Fused markers",
        "",
        f"Fused (all sensors): mean {_f(mk['fused_mean_cm'])} cm, median "
        f"{_f(mk['fused_median_cm'])} cm over {mk['fused_count']} fused markers, "
        f"{mk['fused_phantoms']} phantoms (farther than 5 cm from every true marker). Each "
        "sensor fused alone: "
        + ", ".join(
            f"{s} {_f(m)} cm ({mk['single_count'][s]})" for s, m in mk["single_mean_cm"].items()
        )
        + f". Best single: {mk['best_single_sensor']} {_f(mk['best_single_mean_cm'])} cm; the "
        f"fused error on the same frames and markers: {_f(mk['fused_on_best_single_markers_cm'])} "
        "cm.",
        "",
        "## Registration (each sensor to kinect-0, at the end of the run)",
        "",
        "| sensor | marker: rotation (deg) | translation (cm) | status | samples | frames used "
        "/ refused (several markers) / empty | skeleton: rotation (deg) | translation (cm) "
        "| status |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for s, m in rg["marker"]["sensors"].items():
        k = rg["skeleton"]["sensors"].get(s, {})
        lines.append(
            f"| {s} | {_f(m['rotation_deg'], '.3f')} | {_f(m['translation_cm'])} | "
            f"{m['status']} | {m['samples']} | {m['frames_used']} / {m['frames_refused']} / "
            f"{m['frames_empty']} | {_f(k.get('rotation_deg'), '.3f')} | "
            f"{_f(k.get('translation_cm'))} | {k.get('status', '-')} |"
        )
    lines += [
        f"| worst | {_f(rg['marker']['worst_rotation_deg'], '.3f')} | "
        f"{_f(rg['marker']['worst_translation_cm'])} | | | {rg['marker']['frames_used']} / "
        f"{rg['marker']['frames_refused']} / {rg['marker']['frames_empty']} | "
        f"{_f(rg['skeleton']['worst_rotation_deg'], '.3f')} | "
        f"{_f(rg['skeleton']['worst_translation_cm'])} | |",
        "",
        f"Registrar: pairs solved from {rg['registrar_min_samples']} samples.",
        "",
        "## Rigid bodies",
        "",
        "| body | markers | frames found | identification | mislabelled | position mean "
        "(cm) | p95 | orientation mean (deg) | median | jitter at rest: position SD (mm) "
        "| orientation SD (deg) | rest |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, b in r["rigid"]["per_body"].items():
        j = b["jitter"]
        rest = f"{j['rest_periods']} periods, {j['rest_s']:g} s" if j["rest_periods"] else "none"
        lines.append(
            f"| {name} | {b['markers']} | {b['frames_found']} | {_pct(b['identification_rate'])} "
            f"| {b['frames_mislabelled']} | {_f(b['position_mean_cm'])} "
            f"| {_f(b['position_p95_cm'])} | {_f(b['orientation_mean_deg'])} "
            f"| {_f(b['orientation_median_deg'])} | {_f(j['position_sd_mm'])} "
            f"| {_f(j['orientation_sd_deg'])} | {rest} |"
        )
    rig = r["rigid"]
    lines += [
        "",
        f"All bodies: position {_f(rig['position_mean_cm'])} cm, orientation "
        f"{_f(rig['orientation_mean_deg'])} deg, identification "
        f"{_pct(rig['identification_rate'])}, swaps {rig['swaps']}. Rest: "
        f"{rig['jitter_rest_rule']} (from the truth); a body with no such period has no "
        "jitter figure ('none').",
    ]
    return "\n".join(lines) + "\n"


def _plot_error_vs_depth(report: dict, plt, path: Path) -> None:
    bins = report["detection"]["error_by_depth"]
    fig, ax = plt.subplots(figsize=(7, 4))
    mid = [(b["depth_m"][0] + b["depth_m"][1]) / 2 for b in bins]
    ax.plot(mid, [b["mean_cm"] for b in bins], "o-", color="#2c7fb8", label="single sensor, mean")
    ax.plot(mid, [b["p95_cm"] for b in bins], "s:", color="#2c7fb8", label="single sensor, p95")
    ax.plot(
        mid, [b["predicted_mean_cm"] for b in bins], "^--", color="#e0a030", label="error model"
    )
    fused = report["markers"]["fused_mean_cm"]
    if fused is not None:
        ax.axhline(fused, color="#c0392b", lw=1.5, label=f"fused, mean {fused:.2f} cm")
    ax.axhline(1.0, color="k", ls="--", lw=1, label="target 1 cm (fused)")
    for x, b in zip(mid, bins, strict=True):
        ax.annotate(str(b["count"]), (x, b["mean_cm"]), fontsize=7, textcoords="offset points",
                    xytext=(0, 6), ha="center")  # fmt: skip
    ax.set_xlabel("depth from the sensor (m)")
    ax.set_ylabel("marker position error (cm)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"Marker error against depth, seed {report['seed']} (numbers: detections)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_bodies(report: dict, plt, path: Path) -> None:
    rigid = report["rigid"]
    fig, (ax_p, ax_o) = plt.subplots(1, 2, figsize=(11, 4))
    for name, tr in rigid["traces"].items():
        (line,) = ax_p.plot(tr["t_s"], tr["position_cm"], ".", ms=2, label=name)
        ax_o.plot(tr["t_s"], tr["orientation_deg"], ".", ms=2, color=line.get_color(), label=name)
    for ax, unit, bar in ((ax_p, "position error (cm)", 1.0), (ax_o, "orientation error (deg)", 2)):
        ax.axhline(bar, color="k", ls="--", lw=1, label=f"target {bar:g} (mean)")
        ax.set_xlabel("time (s)")
        ax.set_ylabel(unit)
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, markerscale=4)
    fig.suptitle(
        f"Rigid bodies against the truth, seed {report['seed']}: mean "
        + ", ".join(
            f"{n} {_f(b['position_mean_cm'])} cm / {_f(b['orientation_mean_deg'])} deg"
            for n, b in rigid["per_body"].items()
        )
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(
    report: dict,
    json_path: str | Path | None = None,
    md_path: str | Path | None = None,
    png_dir: str | Path | None = None,
) -> list[Path]:
    """Write the JSON (atomically), the Markdown and the PNGs (into ``png_dir``, default
    beside the JSON, else the Markdown; named ``{stem}-{suffix}.png`` after the first of
    them, else ``markers-eval``). Returns the paths written."""
    from fusionkit.evaluation.fusion_report import write_text_reports

    markdown = format_report(report) if md_path is not None else ""
    written, out, stem = write_text_reports(
        report, markdown, json_path, md_path, png_dir, "markers-eval"
    )
    if out is None:
        return written
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    for suffix, plot in zip(PNG_SUFFIXES, (_plot_error_vs_depth, _plot_bodies), strict=True):
        path = out / f"{stem}-{suffix}.png"
        plot(report, plt, path)
        written.append(path)
    return written
