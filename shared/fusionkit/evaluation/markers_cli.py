"""The options and the command of ``fusionkit eval markers`` (:mod:`.markers_eval`,
:mod:`.markers_report`), which :mod:`fusionkit.cli` wires under ``fusionkit eval``.

fusionkit eval markers [--json PATH] [--md PATH] [--png-dir DIR] [--seed N] [--quick]
                       [--duration S] [--registration-duration S]

Imports stay lazy: the evaluation (numpy, OpenCV, scipy) loads only when the command runs, so
building the parser costs ``fusionkit`` nothing.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

__all__ = ["add_eval_markers"]


def _positive_seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text}")
    return value


def _spec(args: argparse.Namespace):
    import dataclasses

    from fusionkit.evaluation.markers_eval import QUICK, MarkersEvalSpec

    if args.quick:
        given = [
            flag
            for flag, value in (
                ("--duration", args.duration),
                ("--registration-duration", args.registration_duration),
            )
            if value is not None
        ]
        if given:
            raise ValueError(
                f"--quick means {QUICK.duration_s:g} s of props and {QUICK.registration_s:g} s "
                f"of registration; leave out {', '.join(given)}"
            )
        return dataclasses.replace(QUICK, seed=args.seed)
    default = MarkersEvalSpec()
    return MarkersEvalSpec(
        seed=args.seed,
        duration_s=args.duration if args.duration is not None else default.duration_s,
        registration_s=args.registration_duration
        if args.registration_duration is not None
        else default.registration_s,
    )


def _cmd_eval_markers(args: argparse.Namespace, stage_bar: Callable) -> int:
    spec = _spec(args)  # refuses bad combinations before any work
    from fusionkit.evaluation.markers_eval import evaluate_markers
    from fusionkit.evaluation.markers_report import format_report, write_report

    bar, update = stage_bar("eval markers")
    with bar:
        report = evaluate_markers(spec, progress=update)
    print(format_report(report))
    md = Path(args.md) if args.md else (Path(args.json).with_suffix(".md") if args.json else None)
    if args.json or args.md or args.png_dir:
        for path in write_report(report, args.json, md, args.png_dir):
            print(f"wrote {path}", file=sys.stderr)
    return 0


def add_eval_markers(eval_parser: argparse.ArgumentParser, stage_bar: Callable) -> None:
    """``fusionkit eval markers`` under ``fusionkit eval`` (whose own options stay its own);
    stage_bar: the CLI's progress bar for ``progress(stage, fraction)`` callbacks."""
    what = eval_parser.add_subparsers(dest="eval_what", metavar="{markers}")
    ev = what.add_parser(
        "markers",
        help="markers, marker registration and rigid bodies on the simulated marker rig",
        description="One run of the simulated marker rig (4 sensors, 2 people carrying a wand, "
        "a tool and a headset; stray reflections) through marker-extract's core with the "
        "automatic mask, the marker fusion and the rigid bodies, and one run with a single "
        "marker for the registrar's marker method beside skeleton registration; scored "
        "against the truth (docs/markers.md, 'Evaluation').",
    )
    ev.add_argument("--json", help="write the report here (the Markdown and the PNGs beside it)")
    ev.add_argument("--md", help="write the Markdown report here (default: beside the JSON)")
    ev.add_argument("--png-dir", help="where the PNGs go (default: beside the JSON or Markdown)")
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument(
        "--duration",
        type=_positive_seconds,
        help="simulated seconds of the props run (default 10)",
    )
    ev.add_argument(
        "--registration-duration",
        type=_positive_seconds,
        help="simulated seconds of the one-marker registration run (default 120)",
    )
    ev.add_argument(
        "--quick",
        action="store_true",
        help="3 s of props, 8 s of registration from 5 samples a pair (a smoke check)",
    )
    ev.set_defaults(func=lambda args: _cmd_eval_markers(args, stage_bar))
