"""The registration evaluation as people read it: a table per sensor and a convergence plot."""

from __future__ import annotations

from pathlib import Path

__all__ = ["format_report", "plot_convergence"]


def _num(v, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def format_report(report: dict) -> str:
    """Markdown: the final error of every sensor against the truth, and the run's settings."""
    lines = [
        f"Registration of {report['sensors_total']} simulated sensors, "
        f"{report['people']} person(s) in {', '.join(report['motion'])} movement, "
        f"{report['duration_s']:.0f} s, seed {report['seed']}; main sensor "
        f"{report['main_sensor']}.",
        "",
        "| sensor | status | path | rotation error (deg) | translation error (cm) "
        "| registered after (s) | RMS residual (cm) | samples |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for s, v in report["sensors"].items():
        poor = " (poor diversity)" if v["poor_diversity"] and v["path"] else ""
        lines.append(
            f"| {s} | {v['status']}{poor} "
            f"| {' > '.join(v['path']) or '-'} | {_num(v['rotation_error_deg'], '.2f')} "
            f"| {_num(v['translation_error_cm'], '.2f')} "
            f"| {_num(v['seconds_to_registered'], '.0f')} | {_num(v['rms_cm'], '.2f')} "
            f"| {v['samples']} |"
        )
    lines += [
        "",
        f"worst rotation error {_num(report['worst_rotation_error_deg'], '.2f')} deg, worst "
        f"translation error {_num(report['worst_translation_error_cm'], '.2f')} cm; all "
        f"registered after {_num(report['seconds_to_registered'], '.0f')} s. Depth bias "
        f"used (trunk, girdle, limbs): "
        + ", ".join(f"{100 * b:.2f}" for b in report["depth_bias_m"])
        + " cm.",
    ]
    return "\n".join(lines)


def plot_convergence(report: dict, path: str | Path) -> Path:
    """Rotation and translation error of every sensor against time (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_r, ax_t) = plt.subplots(1, 2, figsize=(11, 4))
    for s, v in report["sensors"].items():
        tr = v["trace"]
        if s == report["main_sensor"]:
            continue
        (line,) = ax_r.plot(tr["t_s"], tr["rotation_error_deg"], label=s)
        ax_t.plot(tr["t_s"], tr["translation_error_cm"], label=s, color=line.get_color())
        if v["seconds_to_registered"] is not None:
            for ax in (ax_r, ax_t):
                ax.axvline(v["seconds_to_registered"], color=line.get_color(), ls=":", lw=1)
    for ax, name, bar in (
        (ax_r, "rotation error (deg)", 1.0),
        (ax_t, "translation error (cm)", 3.0),
    ):
        ax.axhline(bar, color="k", ls="--", lw=1, label=f"target {bar:g}")
        ax.set_xlabel("time since start (s)")
        ax.set_ylabel(name)
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
    ax_t.legend(fontsize=8)
    fig.suptitle(
        f"Skeleton-based registration, {report['sensors_total']} sensors, seed {report['seed']} "
        "(dotted: registered)"
    )
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
