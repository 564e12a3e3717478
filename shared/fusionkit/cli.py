"""The ``fusionkit`` command line.

fusionkit sim report [--json PATH] [--png PATH] [--duration S] [--seed N]
fusionkit simulate --out FILE [--duration S] [--sensors N] [--people N] [--motion TYPE]
fusionkit up [--port P] [--sensors N] [--people N] [--motion TYPE] [--only SERVICE,...]
fusionkit sub KEYEXPR [--count N] [--timeout S]     fusionkit get SELECTOR     fusionkit ps
fusionkit registration show|reset|set|main|freeze|unfreeze ...
fusionkit registration eval [--json PATH] [--png PATH] [--duration S] [--seed N] ...
fusionkit eval [--json PATH] [--md PATH] [--png-dir DIR] [--seed N] [--participants N]
               [--duration S] [--rig default|wide] [--registration registrar|truth] [--quick]
fusionkit eval --online [--duration S] [--seed N] [--json PATH] [--md PATH]
fusionkit eval markers [--json PATH] [--md PATH] [--png-dir DIR] [--seed N] [--quick] ...
fusionkit train [--out DIR] [--json PATH] ...       fusionkit model ship DIR_OR_FILE
fusionkit capture start|stop|list [--url URL]     fusionkit export RECORDING --bvh DIR [--json DIR]
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path
from typing import TypedDict

__all__ = ["main"]


def _progress_bar(total_s: float, desc: str):
    from tqdm import tqdm

    bar = tqdm(
        total=round(total_s), unit="sim s", desc=desc, file=sys.stderr, disable=None, leave=False
    )

    def update(done_s: float) -> None:
        bar.update(round(done_s) - bar.n)

    return bar, update


def _stage_bar(desc: str):
    """A progress bar for callbacks ``progress(stage, fraction_done)`` (fraction in [0, 1]);
    the bar shows the stage. A bare ``progress(fraction)`` is accepted too."""
    from tqdm import tqdm

    bar = tqdm(
        total=100,
        desc=desc,
        file=sys.stderr,
        disable=None,
        leave=False,
        bar_format="{desc}: {percentage:3.0f}%|{bar}| [{elapsed}<{remaining}]",
    )

    def update(stage, fraction: float | None = None) -> None:
        if fraction is None and isinstance(stage, (int, float)):
            stage, fraction = None, stage
        if stage is not None:
            bar.set_description_str(f"{desc}: {stage}", refresh=False)
        if fraction is not None:
            bar.n = round(100 * min(max(float(fraction), 0.0), 1.0), 1)
        bar.refresh()

    return bar, update


class _QuickEval(TypedDict):
    participants: int
    duration_s: float


#: ``fusionkit eval --quick``: 1 participant x 20 s.
QUICK_EVAL: _QuickEval = {"participants": 1, "duration_s": 20.0}
#: ``fusionkit eval --rig``: the half-size of the square people move in (m).
EVAL_RIGS = {"default": 1.5, "wide": 2.0}


def _eval_spec(args: argparse.Namespace):
    from fusionkit.evaluation.fusion import EvalSpec

    if args.quick and (args.participants is not None or args.duration is not None):
        raise ValueError(
            "--quick means 1 participant x 20 s; leave out --participants and --duration"
        )
    default = EvalSpec()
    participants = QUICK_EVAL["participants"] if args.quick else args.participants
    duration = QUICK_EVAL["duration_s"] if args.quick else args.duration
    return EvalSpec(
        participants=participants if participants is not None else default.participants,
        duration_s=duration if duration is not None else default.duration_s,
        seed=args.seed,
        area_half_m=EVAL_RIGS[args.rig],
        registration=args.registration,
    )


#: Options of the offline evaluation that ``eval --online`` does not take: (flag, its default).
_NOT_ONLINE = {
    "quick": ("--quick", False),
    "participants": ("--participants", None),
    "rig": ("--rig", "default"),
    "registration": ("--registration", "registrar"),
    "png_dir": ("--png-dir", None),
    "model": ("--model", None),
}


def _cmd_eval_online(args: argparse.Namespace) -> int:
    import os

    import orjson

    from fusionkit.errormodel.rating import load_default_model
    from fusionkit.evaluation.online import OnlineSpec, evaluate_online, format_online

    given = [
        flag for name, (flag, default) in _NOT_ONLINE.items() if getattr(args, name) != default
    ]
    if given:
        raise ValueError(
            f"--online runs the mesh of `fusionkit up` (its rig, its registrar, the model "
            f"error-predict serves); leave out {', '.join(given)}"
        )
    spec = OnlineSpec(duration_s=args.duration or OnlineSpec.duration_s, seed=args.seed)
    model = load_default_model()  # what error-predict serves by default
    log = Path(args.json).with_suffix(".mesh.log") if args.json else None
    bar, update = _stage_bar("eval --online")
    try:
        with bar:
            report = evaluate_online(spec, model, progress=update, log_path=log)
    except KeyboardInterrupt:
        print("fusionkit eval --online: interrupted; the mesh is stopped", file=sys.stderr)
        return 130
    except RuntimeError as e:
        print(f"fusionkit: error: {e}", file=sys.stderr)
        return 1
    table = format_online(report)
    print(table)
    for path, data in (
        (args.json, orjson.dumps(report, option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY)),
        (args.md, (table + "\n").encode()),
    ):
        if path:
            out = Path(path)
            out.parent.mkdir(parents=True, exist_ok=True)
            tmp = out.with_name(out.name + ".tmp")
            tmp.write_bytes(data)
            os.replace(tmp, out)
            print(f"wrote {out}")
    if log:
        print(f"wrote {log}")
    return 0 if report["agrees"] else 1


def _cmd_eval(args: argparse.Namespace) -> int:
    from fusionkit.errormodel.onnx_model import load_error_model_file
    from fusionkit.errormodel.rating import load_default_model
    from fusionkit.evaluation.fusion import evaluate
    from fusionkit.evaluation.fusion_report import format_report, write_report

    if args.online:
        return _cmd_eval_online(args)
    spec = _eval_spec(args)  # refuses bad combinations before any work
    model = load_error_model_file(args.model) if args.model else load_default_model()
    bar, update = _stage_bar("evaluating")
    with bar:
        report = evaluate(spec, model, progress=update)
    print(format_report(report))
    md = Path(args.md) if args.md else (Path(args.json).with_suffix(".md") if args.json else None)
    if args.json or args.md or args.png_dir:
        for path in write_report(report, args.json, md, args.png_dir):
            print(f"wrote {path}")
    return 0


def _write_json_and_png(report: dict, json_path: str | None, png_path: str | None, plot) -> None:
    """The report as JSON at ``json_path`` and ``plot(report, png)`` at ``png_path`` (default:
    beside the JSON), each only when it has a path."""
    import orjson

    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_bytes(orjson.dumps(report, option=orjson.OPT_INDENT_2))
        print(f"\nwrote {json_path}")
    png = (
        Path(png_path) if png_path else (Path(json_path).with_suffix(".png") if json_path else None)
    )
    if png:
        png.parent.mkdir(parents=True, exist_ok=True)
        plot(report, png)
        print(f"wrote {png}")


def _cmd_sim_report(args: argparse.Namespace) -> int:
    from fusionkit.evaluation.sim_report import calibration_report, format_report, plot_per_joint
    from fusionkit.sim.rig import default_rig

    spec = default_rig(n_sensors=args.sensors, seed=args.seed)
    bar, update = _progress_bar(args.duration, "simulating")
    with bar:
        report = calibration_report(spec, args.duration, progress=update)
    print(format_report(report))
    _write_json_and_png(report, args.json, args.png, plot_per_joint)
    return 0


def _cmd_registration_eval(args: argparse.Namespace) -> int:
    from fusionkit.errormodel.onnx_model import load_error_model_file
    from fusionkit.errormodel.rating import load_default_model
    from fusionkit.evaluation.registration import evaluate
    from fusionkit.evaluation.registration_report import format_report, plot_convergence
    from fusionkit.registration.registrar import RegistrarSettings
    from fusionkit.sim.rig import default_rig

    rig = default_rig(
        n_sensors=args.sensors, n_people=args.people, motion=args.motion, seed=args.seed
    )
    model = load_error_model_file(args.model) if args.model else load_default_model()
    settings = RegistrarSettings(
        main_sensor=rig.sensors[0].sensor_id,
        user_mode=args.user_mode,
        depth_bias=args.depth_bias,
        joint_refinement=not args.no_joint_refinement,
    )
    bar, update = _progress_bar(args.duration, "registering")
    with bar:
        result = evaluate(rig, args.duration, model, settings, progress=update)
    report = result.to_json()
    print(format_report(report))
    _write_json_and_png(report, args.json, args.png, plot_convergence)
    return 0


def _cmd_simulate(args: argparse.Namespace) -> int:
    from fusionkit.sim.record import write_simulation
    from fusionkit.sim.rig import default_rig

    spec = default_rig(
        n_sensors=args.sensors, n_people=args.people, motion=args.motion, seed=args.seed
    )
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    bar, update = _progress_bar(args.duration, "simulating")
    with bar:
        counts = write_simulation(spec, args.duration, Path(args.out), progress=update)
    print(
        f"wrote {args.out}: {counts['bodies']} body frames from {args.sensors} sensors, "
        f"{counts['truth']} truth frames"
    )
    if args.ntu:
        from fusionkit.formats.ntu import write_ntu_skeleton
        from fusionkit.formats.recording_reader import read_recording

        out = Path(args.ntu)
        out.mkdir(parents=True, exist_ok=True)
        by_sensor = read_recording(args.out, include_truth=False).frames_by_sensor()
        for camera, frames in enumerate(by_sensor.values(), start=1):
            path = out / f"S001C{camera:03d}P001R001A001.skeleton"
            write_ntu_skeleton(path, frames)
            print(f"wrote {path}: {len(frames)} frames")
    return 0


def _cmd_up(args: argparse.Namespace) -> int:
    import asyncio
    import os

    from fusionkit.interrupt import stop_quietly_while_starting

    # Ctrl-C before the supervisor handles it (it starts no child before): exit 0, quietly
    stop_quietly_while_starting()
    from fusionkit.markers.definitions import RIGID_FILE_NAME
    from fusionkit.mesh.config import state_dir
    from fusionkit.supervisor import Supervisor, define_simulated_props, embedded_default

    only = _names(args.only) if args.only else None
    procs = embedded_default(
        port=args.port,
        sensors=args.sensors,
        people=args.people,
        motion=args.motion,
        seed=args.seed,
        log_format=args.log_format,
        only=only,
        http_port=args.http_port,
        fusionkit_port=args.fusionkit_port,
        sensor_port=args.sensor_port,
        markers=args.markers,
        spares=_names(args.spares),
        **({} if args.images_nice is None else {"images_nice": args.images_nice}),
    )
    print(
        f"fusionkit up: {', '.join(p.name for p in procs)} on tcp/127.0.0.1:{args.port} "
        "(Ctrl-C stops all)",
        file=sys.stderr,
    )
    if args.markers and any(p.name == "fuser" for p in procs):
        rigid = state_dir(os.environ) / RIGID_FILE_NAME  # where the fuser reads them
        defined = define_simulated_props(rigid, args.people)
        if defined:
            print(
                f"fusionkit up: defined the simulated props {', '.join(defined)} as rigid bodies "
                f"in {rigid} (`fusionkit rigid list`, `fusionkit rigid remove NAME`)",
                file=sys.stderr,
            )
    if any(p.name == "exporter" for p in procs):
        print(f"fusionkit up: open http://127.0.0.1:{args.http_port}/", file=sys.stderr)
    return asyncio.run(Supervisor(procs).run())


def _names(text: str) -> list[str]:
    """``a,b`` -> ``["a", "b"]``; ``none`` or nothing -> ``[]``."""
    names = [s.strip() for s in text.split(",") if s.strip()]
    return [] if names == ["none"] else names


def _cmd_supervise(args: argparse.Namespace) -> int:
    import asyncio

    from fusionkit.interrupt import stop_quietly_while_starting

    stop_quietly_while_starting()
    from fusionkit.supervisor import ServiceProcess, Supervisor, available

    if not available(args.module):
        print(f"fusionkit supervise: no module {args.module!r}", file=sys.stderr)
        return 2
    if args.spare and not available(f"{args.module}.service"):
        # only a service's entry point (fusionkit.mesh.entry, which runs a package's service
        # module) waits as a spare; anything else would simply run twice
        print(
            f"fusionkit supervise: --spare needs a service package (with a service module, "
            f"like fusionkit_services.kinect_capture); {args.module!r} is not one: --no-spare",
            file=sys.stderr,
        )
        return 2
    name = args.name or args.module.rsplit(".", 1)[-1].replace("_", "-")
    proc = ServiceProcess(name, args.module, tuple(args.args), args.nice, args.spare)
    return asyncio.run(Supervisor([proc]).run())


def _cmd_train(args: argparse.Namespace) -> int:
    import dataclasses
    import shlex

    import orjson

    from fusionkit.errormodel.dataset import StudyConfig
    from fusionkit.errormodel.rating import default_models_dir
    from fusionkit.errormodel.train import TrainConfig, train
    from fusionkit.evaluation.errormodel_report import write_outputs

    study = StudyConfig(seed=args.seed)
    if args.minutes is not None:
        per = args.minutes * 60 / (len(study.participants) * len(study.motions))
        study = dataclasses.replace(study, seconds_per_motion=per)
    cfg = TrainConfig(study=study, seed=args.seed)
    out = None if args.out == "none" else Path(args.out)
    if out is not None and out.resolve() == default_models_dir().resolve():
        raise ValueError(
            f"--out {args.out} is the shipped models folder; train into another folder, then "
            "`fusionkit model ship DIR` (it validates the models before it replaces them)"
        )
    result = train(cfg, progress=True)
    report = result.report
    if out is not None:
        from fusionkit.atomic import write_atomic
        from fusionkit.errormodel.ship import MODEL_CARD, export_models, model_card

        shipped = export_models(result, out)
        report["shipped"] = shipped
        command = " ".join(["fusionkit train", *map(shlex.quote, args.argv_rest)])
        card = write_atomic(out / MODEL_CARD, model_card(report, shipped, command.strip()).encode())
        for kind, s in shipped.items():
            print(
                f"wrote {s['path']} ({kind}, sha256 {s['sha256'][:12]}, "
                f"ONNX vs native max {s['max_abs_diff_cm']:.1e} cm)"
            )
        print(
            f"wrote {card}; `fusionkit model ship {shlex.quote(str(out))}` makes them the "
            "shipped default"
        )
    m = report["models"]
    print(
        f"mean error {report['mean_error_cm']:.2f} cm; offsets (cm): "
        + ", ".join(
            f"{k} {m[k]['offset_cm']:.2f}" for k in ("state_linear", "linear", "gamma", "boosting")
        )
        + "; paper 8.5 / 6.4 / 4.4 / 3.2"
    )
    if args.json:
        for path in write_outputs(report, args.json, args.png_dir):
            print(f"wrote {path}")
    else:
        print(
            orjson.dumps(report["models"]["boosting"], option=orjson.OPT_INDENT_2).decode()[:2000]
        )
    return 0


def _cmd_model_ship(args: argparse.Namespace) -> int:
    from fusionkit.errormodel.rating import default_models_dir
    from fusionkit.errormodel.ship import ship_models

    target = Path(args.models_dir) if args.models_dir else default_models_dir()
    for s in ship_models(args.source, target):
        was = f"replaces {s['replaced_sha256'][:12]}" if s["replaced_sha256"] else "new"
        what = "model card" if s["kind"] == "card" else f"{s['kind']} {s['version']}"
        print(f"shipped {s['path']} ({what}, sha256 {s['sha256'][:12]}, {was})")
    print("running error-predict instances keep their model: `fusionkit model swap` changes it")
    return 0


def _add_model_ship(model: argparse.ArgumentParser) -> None:
    """``fusionkit model ship``, beside ``model show|swap`` (which cli_mesh adds)."""
    commands = next(a for a in model._actions if isinstance(a, argparse._SubParsersAction))
    ship = commands.add_parser(
        "ship",
        help="replace the shipped models (models/) with trained ones, validated first",
        description="The one way to replace the shipped models: each error-{kind}.onnx at "
        "SOURCE is validated (file contract, golden probe, edge rows) and must hold the kind "
        "its name says; only when all pass is each written atomically into the models folder, "
        "with SOURCE's model card (README.md) when SOURCE is a folder.",
    )
    ship.add_argument(
        "source", metavar="DIR_OR_FILE", help="a `fusionkit train --out` folder, or one file"
    )
    ship.add_argument(
        "--models-dir",
        help="the shipped models folder to replace (default: the package's, models/ in a checkout)",
    )
    ship.set_defaults(func=_cmd_model_ship)


def _positive(kind):
    def parse(text: str):
        value = kind(text)
        if value <= 0:
            raise argparse.ArgumentTypeError(f"must be positive, got {text}")
        return value

    return parse


def _participants(text: str) -> int:
    value = int(text)
    if not 1 <= value <= 5:
        raise argparse.ArgumentTypeError(f"must be between 1 and 5, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    from fusionkit.sim.motion import MOTION_TYPES  # numpy: imported when a parser is built
    from fusionkit.supervisor import DEFAULT_SPARES

    parser = argparse.ArgumentParser(prog="fusionkit", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    sim = sub.add_parser("sim", help="the simulated rig")
    sim_sub = sim.add_subparsers(dest="sim_command", required=True)
    rep = sim_sub.add_parser("report", help="simulated Kinect error beside the paper's figures")
    rep.add_argument("--json", help="write the figures as JSON here (and a PNG beside it)")
    rep.add_argument("--png", help="write the per-joint bar chart here")
    rep.add_argument(
        "--duration", type=_positive(float), default=300.0, help="simulated seconds (default 300)"
    )
    rep.add_argument("--sensors", type=_positive(int), default=4)
    rep.add_argument("--seed", type=int, default=0)
    rep.set_defaults(func=_cmd_sim_report)

    simulate = sub.add_parser("simulate", help="simulate the rig into a recording file")
    simulate.add_argument("--out", required=True, help="recording path (.jsonl or .jsonl.gz)")
    simulate.add_argument("--duration", type=_positive(float), default=120.0)
    simulate.add_argument("--sensors", type=_positive(int), default=4)
    simulate.add_argument("--people", type=int, default=1)
    simulate.add_argument("--motion", choices=(*MOTION_TYPES, "mocap"), default="natural")
    simulate.add_argument("--seed", type=int, default=0)
    simulate.add_argument(
        "--ntu",
        metavar="DIR",
        help="also write each sensor's frames as an NTU RGB+D .skeleton file here "
        "(S001C00kP001R001A001: camera k is kinect-(k-1); for fusionkit import ntu)",
    )
    simulate.set_defaults(func=_cmd_simulate)

    tr = sub.add_parser(
        "train", help="simulate the error study, fit and compare the 4 error models, export ONNX"
    )
    tr.add_argument("--json", help="write the report here (tables and PNGs beside it)")
    tr.add_argument("--png-dir", help="where the PNGs go (default: beside the JSON)")
    tr.add_argument(
        "--out",
        metavar="DIR",
        default="out/models",
        help="write error-boosting.onnx, error-gamma.onnx and their model card here ('none': "
        "do not export). Default: out/models under the current directory, a scratch folder "
        "(git ignores out/ in a checkout) that is never the shipped models/: a run changes no "
        "shipped file; `fusionkit model ship DIR` puts validated models in service",
    )
    tr.add_argument("--minutes", type=_positive(float), help="simulated study minutes (21)")
    tr.add_argument("--seed", type=int, default=0)
    tr.set_defaults(func=_cmd_train)

    up = sub.add_parser(
        "up",
        help="run every service on this machine (the embedded default)",
        epilog="State (the registration, rigid bodies, captures) is kept in $FUSIONKIT_STATE_DIR, "
        "else $XDG_STATE_HOME/fusionkit, else ~/.local/state/fusionkit (registration.json: "
        "docs/registration.md); delete it, or point FUSIONKIT_STATE_DIR elsewhere, to start "
        "unregistered.",
    )
    up.add_argument("--port", type=int, default=7447, help="the seed's loopback port (7447)")
    up.add_argument("--sensors", type=_positive(int), default=4)
    up.add_argument("--people", type=_positive(int), default=1)
    up.add_argument("--motion", choices=(*MOTION_TYPES, "mocap"), default="natural")
    up.add_argument("--seed", type=int, default=0)
    up.add_argument("--only", metavar="SERVICE,...", help="start only these services")
    up.add_argument("--log-format", choices=("text", "json"), default="text")
    up.add_argument(
        "--markers",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="render the IR + depth images, run marker-extract and track the simulated props "
        "as rigid bodies (on; about one more core: --no-markers for the skeletons alone; "
        "docs/markers.md)",
    )
    up.add_argument(
        "--images-nice",
        type=int,
        choices=range(20),
        metavar="N",
        help="how much nicer (0..19) the image processes run than the rest (5: on a loaded "
        "machine the images thin out, the skeletons keep real time; 0 on a machine with "
        "cores to spare)",
    )
    up.add_argument(
        "--http-port", type=int, default=8083, help="the exporter's viewer and REST API (8083)"
    )
    up.add_argument(
        "--fusionkit-port", type=int, default=8082, help="its FusionKit fused WebSocket (8082)"
    )
    up.add_argument(
        "--sensor-port", type=int, default=8081, help="its FusionKit per-sensor WebSocket (8081)"
    )
    up.add_argument(
        "--spares",
        metavar="SERVICE,...",
        default=",".join(DEFAULT_SPARES),
        help="the services that keep a warm spare, which runs at once when the service dies "
        f"(about 60-100 MB each; 'none': no spares; default {','.join(DEFAULT_SPARES)})",
    )
    up.set_defaults(func=_cmd_up)

    sv = sub.add_parser(
        "supervise",
        help="run one service on this machine, restarted when it exits (a warm spare by default)",
        description="Run `python -m MODULE ARGS...` as `fusionkit up` runs each of its services: "
        "restarted when it exits (with a backoff), every line prefixed, Ctrl-C or SIGTERM stops "
        "it; with a warm spare (an interpreter that has done the service's imports and waits), a "
        "restart takes the service's own start, not a fresh interpreter's. For a camera host: "
        "`fusionkit supervise fusionkit_services.kinect_capture --source kinect ...`.",
    )
    sv.add_argument("--name", help="the name its lines are printed with (default from MODULE)")
    sv.add_argument(
        "--spare",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="keep a warm spare (on; about 60-100 MB of memory)",
    )
    sv.add_argument(
        "--nice", type=int, choices=range(20), default=0, metavar="N", help="run N nicer (0)"
    )
    sv.add_argument("module", help="the service, e.g. fusionkit_services.kinect_capture")
    sv.add_argument("args", nargs=argparse.REMAINDER, help="the service's own flags")
    sv.set_defaults(func=_cmd_supervise)

    fe = sub.add_parser(
        "eval",
        help="the fuser on the simulated rig against the truth, beside the paper's Table 1",
    )
    fe.add_argument("--json", help="write the report here (the Markdown and the PNGs beside it)")
    fe.add_argument("--md", help="write the Markdown report here (default: beside the JSON)")
    fe.add_argument("--png-dir", help="where the PNGs go (default: beside the JSON or Markdown)")
    fe.add_argument("--seed", type=int, default=0)
    fe.add_argument(
        "--participants",
        type=_participants,
        help="participants of different builds, 1-5 (default 3)",
    )
    fe.add_argument(
        "--duration",
        type=_positive(float),
        help="simulated seconds per participant (120); with --online: seconds scored after "
        "every sensor is registered (30)",
    )
    fe.add_argument(
        "--rig",
        choices=tuple(EVAL_RIGS),
        default="default",
        help="default: people within a 3 x 3 m square all 4 sensors see; wide: the 4 x 4 m "
        "area of `fusionkit up`",
    )
    fe.add_argument(
        "--registration",
        choices=("registrar", "truth"),
        default="registrar",
        help="place the sensors by the registrar's estimate (default) or the true extrinsics",
    )
    fe.add_argument("--quick", action="store_true", help="1 participant x 20 s (a smoke check)")
    fe.add_argument("--model", help="error model file (default: models/error-boosting.onnx)")
    fe.add_argument(
        "--online",
        action="store_true",
        help="run the mesh of `fusionkit up` (fresh state, free loopback port), score its fused "
        "frames after registration, and compare with the same run offline",
    )
    fe.set_defaults(func=_cmd_eval)
    from fusionkit.evaluation.markers_cli import add_eval_markers  # argparse only: lazy

    add_eval_markers(fe, _stage_bar)

    from fusionkit.cli_capture import add_capture_commands
    from fusionkit.cli_mesh import add_mesh_commands
    from fusionkit.cli_offline import add_offline_commands

    add_capture_commands(sub)
    add_offline_commands(sub)

    reg = add_mesh_commands(sub)
    _add_model_ship(sub.choices["model"])
    ev = reg.add_parser(
        "eval",
        help="register the simulated rig offline and compare with its true extrinsics",
    )
    ev.add_argument("--json", help="write the report here (and the convergence PNG beside it)")
    ev.add_argument("--png", help="write the convergence plot here")
    ev.add_argument(
        "--duration", type=_positive(float), default=30.0, help="simulated seconds (default 30)"
    )
    ev.add_argument("--sensors", type=_positive(int), default=4)
    ev.add_argument("--people", type=_positive(int), default=1)
    ev.add_argument("--motion", choices=(*MOTION_TYPES, "mocap"), default="natural")
    ev.add_argument("--seed", type=int, default=0)
    # the names alone (registration.vocabulary): registration.state would import scipy
    from fusionkit.registration.vocabulary import USER_MODES

    ev.add_argument("--user-mode", choices=USER_MODES, default="auto")
    ev.add_argument(
        "--depth-bias",
        choices=("prior", "pooled", "per-pair", "off"),
        default="prior",
        help="how the joints' depth bias is corrected (default: the camera model's prior)",
    )
    ev.add_argument(
        "--no-joint-refinement",
        action="store_true",
        help="keep each sensor's chained transform (no refinement over all pairs)",
    )
    ev.add_argument("--model", help="error model file (default: models/error-boosting.onnx)")
    ev.set_defaults(func=_cmd_registration_eval)
    return parser


def main(argv: list[str] | None = None) -> int:
    import signal

    from fusionkit.interrupt import stop_quietly_while_starting

    argv = sys.argv[1:] if argv is None else argv
    # a Ctrl-C while the parser's modules are imported: exit 0, no traceback; the caller's
    # handler is back before the command runs (its own Ctrl-C handling: `sub` ends with 0,
    # `eval --online` stops its mesh; `up` guards its own start the same way)
    previous = signal.getsignal(signal.SIGINT)
    stop_quietly_while_starting()
    try:
        args = build_parser().parse_args(argv)
    finally:
        if previous is not None and signal.getsignal(signal.SIGINT) is not previous:
            with contextlib.suppress(ValueError):  # not the main thread: nothing was set
                signal.signal(signal.SIGINT, previous)
    args.argv_rest = argv[1:]  # for records of the exact command (model card)
    try:
        return args.func(args)
    except BrokenPipeError:  # the reader went away (e.g. `| head`): not an error of ours
        sys.stderr.close()
        return 0
    except (ValueError, OSError) as e:
        print(f"fusionkit: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
