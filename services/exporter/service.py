"""The exporter coroutine: fused frames (and the mesh's state) -> every output, in one process.

Outputs register in :func:`build_outputs` (one line each, with their option in
:class:`ExporterConfig` and their flag in :func:`add_arguments`); HTTP routes in
``http_app.ROUTE_HOOKS``. Each output gets every fused frame through ``Output.offer`` on the
event loop (services/exporter/output.py).
"""

from __future__ import annotations

import ipaddress
import os
import time
from dataclasses import dataclass
from functools import partial

from aiohttp import web

from fusionkit.mesh.bridge import AsyncSubscriber
from fusionkit.mesh.config import bind_config, config_group, state_dir
from fusionkit.mesh.liveliness import AliveWatcher
from fusionkit.mesh.messages import (
    FusedFrameMsg,
    FusedMarkersMsg,
    ModelStatusMsg,
    RegistrationStateMsg,
    RigidBodyMsg,
    ServiceStatsMsg,
)
from fusionkit.mesh.service import ServiceContext

from . import outputs_udp, outputs_vmc
from .capture import CaptureOutput
from .compat_ws import make_fused_app, make_sensor_app
from .http_app import make_app
from .output import Output
from .state import ExporterState
from .stream import StreamHub

__all__ = ["SERVICE", "ExporterConfig", "add_arguments", "build", "build_outputs", "main"]

SERVICE = "exporter"
#: Fused frames buffered between the bridge and the loop (the newest are kept).
FRAME_BUFFER = 8
#: How long open connections get to finish when the exporter stops.
SHUTDOWN_S = 1.0


@dataclass(frozen=True)
class ExporterConfig:
    """exporter options (``--config`` JSON, ``FUSIONKIT_<NAME>`` env, flags).

    bind: the address every server listens on (127.0.0.1: this machine only; ``0.0.0.0`` or
    a LAN address exposes them, explicitly). fusionkit_port: the compatible fused WebSocket
    (the original's 82). sensor_port: the compatible per-sensor WebSocket (the original's 81).
    http_port: REST ``/api/v1``, the v1 stream, ``GET /frame`` and the viewer.
    compat, sensor_ws, http: each server on or off (``--no-compat``, ``--no-sensor-ws``,
    ``--no-http``). max_clients: WebSocket connections at most per port (more: 503).
    captures: BVH / JSON captures on or off (``--no-captures``); capture_dir: where they are
    written (``--capture-dir``; empty: ``captures/`` in the state directory,
    ``$FUSIONKIT_STATE_DIR`` else ``~/.local/state/fusionkit``, as the registrar's file).
    udp_targets: HOST:PORT targets of the OpenPTrack-style UDP JSON (none: off); udp_mtu: its
    datagrams' payload at most; udp_joints: "opt" or "kinect" names (outputs_udp.py). vmc: the
    VMC avatar output on or off; vmc_target: its Marionette; vmc_user: the driving user (None:
    the lowest id present); vmc_max_bytes: each bundle at most; vmc_floor_y: the floor's height
    in the main sensor's frame (None: estimated from the feet) (outputs_vmc.py).
    """

    bind: str = "127.0.0.1"
    fusionkit_port: int = 8082
    sensor_port: int = 8081
    http_port: int = 8083
    compat: bool = True
    sensor_ws: bool = True
    http: bool = True
    max_clients: int = 256
    captures: bool = True
    capture_dir: str = ""
    udp_targets: tuple[str, ...] = ()
    udp_mtu: int = outputs_udp.DEFAULT_MTU
    udp_joints: str = "opt"
    vmc: bool = False
    vmc_target: str = outputs_vmc.DEFAULT_VMC_TARGET
    vmc_user: int | None = None
    vmc_max_bytes: int = outputs_vmc.DEFAULT_MAX_BYTES
    vmc_floor_y: float | None = None

    def __post_init__(self) -> None:
        try:
            ipaddress.ip_address(self.bind)
        except ValueError:
            raise ValueError(f"bind: expected an IP address, got {self.bind!r}") from None
        for name in ("fusionkit_port", "sensor_port", "http_port"):
            port = getattr(self, name)
            if not 1 <= port <= 65535:
                raise ValueError(f"{name}: expected a TCP port 1..65535, got {port}")
        on = [p for p, use in self._servers() if use]
        if len(set(on)) != len(on):
            raise ValueError(f"fusionkit_port, sensor_port, http_port: must differ, got {on}")
        if not 1 <= self.max_clients <= 10_000:
            raise ValueError(f"max_clients: expected 1..10000, got {self.max_clients}")
        outputs_udp.check_options(self.udp_targets, self.udp_mtu, self.udp_joints)
        outputs_vmc.check_options(
            self.vmc_target, self.vmc_user, self.vmc_max_bytes, self.vmc_floor_y
        )

    def _servers(self) -> list[tuple[int, bool]]:
        return [
            (self.fusionkit_port, self.compat),
            (self.sensor_port, self.sensor_ws),
            (self.http_port, self.http),
        ]


def build_outputs(cfg: ExporterConfig, state: ExporterState) -> list[Output]:
    """Every output that is switched on. AN OUTPUT REGISTERS HERE (one line)."""
    outputs: list[Output] = []
    if cfg.http:
        outputs.append(StreamHub(state, cfg.max_clients))
    if cfg.captures:

        def extras(frame: FusedFrameMsg):  # the markers and rigid bodies that go with a frame
            return state.markers_for(frame), state.rigid_bodies_for(frame)

        # not the working directory by default: `fusionkit up` may be started anywhere
        root = cfg.capture_dir or str(state_dir(os.environ) / "captures")
        outputs.append(CaptureOutput(root, log=state.log, extras=extras))
    if cfg.udp_targets:
        targets = outputs_udp.check_options(cfg.udp_targets, cfg.udp_mtu, cfg.udp_joints)
        outputs.append(outputs_udp.UdpOutput(targets, cfg.udp_mtu, cfg.udp_joints))
    if cfg.vmc:
        target = outputs_vmc.check_options(cfg.vmc_target, cfg.vmc_user, cfg.vmc_max_bytes)
        outputs.append(
            outputs_vmc.VmcOutput(target, cfg.vmc_user, cfg.vmc_max_bytes, cfg.vmc_floor_y)
        )
    return outputs


async def _listen(app: web.Application, host: str, port: int, flag: str, off: str) -> web.AppRunner:
    """Serve ``app`` on host:port; an OSError names the address and the flags to change."""
    runner = web.AppRunner(app, access_log=None, shutdown_timeout=SHUTDOWN_S)
    await runner.setup()
    try:
        await web.TCPSite(runner, host, port, reuse_address=True).start()
    except OSError as exc:
        await runner.cleanup()
        why = exc.strerror or str(exc)
        hint = " (ports below 1024 need privileges)" if port < 1024 else ""
        raise OSError(
            exc.errno,
            f"cannot listen on {host}:{port} ({flag}): {why}{hint}; choose another port with "
            f"{flag} or turn the server off with {off}",
        ) from None
    return runner


async def main(ctx: ServiceContext, cfg: ExporterConfig) -> None:
    keys = ctx.keys
    state = ExporterState(keys, ctx.session, ctx.stats, ctx.log)
    # Subscribers first, so nothing published while the servers start is missed.
    frames = ctx.subscribe(keys.fused_frame(), maxlen=FRAME_BUFFER)
    markers = ctx.subscribe(keys.fused_markers(), maxlen=FRAME_BUFFER)
    stats = ctx.subscribe(keys.stats(), maxlen=64)
    latched = {
        name: AsyncSubscriber(ctx.session, key, maxlen=16, latched=True)
        for name, key in (
            ("registrar", keys.registrar_state()),
            ("model_status", keys.model_status()),
            ("rigid", keys.fused_rigid()),
        )
    }
    for sub in latched.values():
        ctx.on_close(sub.close)
    state.alive = AliveWatcher(ctx.session, keys.alive())
    ctx.on_close(state.alive.close)
    if cfg.sensor_ws:
        raw = (
            (state.bodies, keys.sensor_bodies()),
            (state.rated, keys.sensor_rated()),
            (state.sensor_markers, keys.sensor_markers()),
        )
        for table, key in raw:
            sub = ctx.subscribe(key, maxlen=64)
            ctx.spawn(_keep_raw(state, table, sub), f"raw {key}")

    state.outputs = build_outputs(cfg, state)
    runners: list[web.AppRunner] = []
    started: list[Output] = []
    try:
        for out in state.outputs:
            await out.start()
            started.append(out)
            for name in out.stats():
                ctx.stats.gauge(f"{out.name}_{name}", partial(_stat, out, name))
        servers = (
            (
                cfg.compat,
                partial(make_fused_app, max_clients=cfg.max_clients),
                cfg.fusionkit_port,
                "--fusionkit-port",
                "--no-compat",
            ),
            (
                cfg.sensor_ws,
                partial(make_sensor_app, max_clients=cfg.max_clients),
                cfg.sensor_port,
                "--sensor-port",
                "--no-sensor-ws",
            ),
            (cfg.http, make_app, cfg.http_port, "--http-port", "--no-http"),
        )
        for use, make, port, flag, off in servers:
            if use:
                runners.append(await _listen(make(state), cfg.bind, port, flag, off))
        _spawn_views(ctx, state, stats, latched, markers)
        _log_serving(ctx, cfg)
        async for _r, msg in ctx.decoded(frames, FusedFrameMsg.decode):
            t0 = time.perf_counter_ns()
            state.on_frame(msg)
            ctx.stats.latency.add_ns(time.perf_counter_ns() - t0)
    finally:
        for runner in reversed(runners):
            await runner.cleanup()
        for out in reversed(started):
            try:
                await out.stop()
            except Exception:
                ctx.log.exception("output %s failed to stop", out.name)


def _stat(out: Output, name: str) -> int:
    return int(out.stats().get(name, 0))


async def _keep_raw(state: ExporterState, table: dict, sub: AsyncSubscriber) -> None:
    async for r in sub:
        state.on_raw(table, r.key, r.payload)


def _spawn_views(ctx: ServiceContext, state: ExporterState, stats, latched, markers) -> None:
    """Tasks that keep the state's view of the fused markers and rigid bodies, the registrar,
    the model and the stats current."""

    async def follow(sub, decode, apply) -> None:
        async for _r, msg in ctx.decoded(sub, decode):
            apply(msg)

    def set_attr(name):
        return lambda msg: setattr(state, name, msg)

    ctx.spawn(follow(stats, ServiceStatsMsg.decode, state.on_stats), "stats-view")
    ctx.spawn(follow(markers, FusedMarkersMsg.decode, state.on_fused_markers), "markers-view")
    ctx.spawn(
        follow(latched["rigid"], RigidBodyMsg.decode, state.on_rigid_body), "rigid-bodies-view"
    )
    ctx.spawn(
        follow(latched["registrar"], RegistrationStateMsg.decode, state.on_registration_state),
        "registrar-view",
    )
    ctx.spawn(
        follow(latched["model_status"], ModelStatusMsg.decode, set_attr("model_status")),
        "model-status-view",
    )


def _log_serving(ctx: ServiceContext, cfg: ExporterConfig) -> None:
    host = cfg.bind if ":" not in cfg.bind else f"[{cfg.bind}]"
    fields = {}
    if cfg.http:
        fields["viewer"] = f"http://{host}:{cfg.http_port}/"
    if cfg.compat:
        fields["fusionkit_ws"] = f"ws://{host}:{cfg.fusionkit_port}/"
    if cfg.sensor_ws:
        fields["sensor_ws"] = f"ws://{host}:{cfg.sensor_port}/sensor/<id>"
    if not ipaddress.ip_address(cfg.bind).is_loopback:
        ctx.log.warning("listening beyond this machine on %s (--bind)", cfg.bind)
    ctx.log.info("serving", extra={"fields": fields})


# -- configuration from the command line ------------------------------------------------------


def build(args) -> partial:

    flags = {
        "bind": args.bind,
        "fusionkit_port": args.fusionkit_port,
        "sensor_port": args.sensor_port,
        "http_port": args.http_port,
        "compat": args.compat,
        "sensor_ws": args.sensor_ws,
        "http": args.http,
        "max_clients": args.max_clients,
        "captures": args.captures,
        "capture_dir": args.capture_dir,
        **outputs_udp.flags(args),
        **outputs_vmc.flags(args),
    }
    return bind_config(main, ExporterConfig, args, flags)


def add_arguments(parser) -> None:
    g = config_group(parser, "exporter")
    g.add_argument(
        "--bind",
        metavar="ADDR",
        help="listen address of every server (127.0.0.1; 0.0.0.0 exposes them to the network)",
    )
    g.add_argument(
        "--fusionkit-port", type=int, metavar="PORT", help="compatible fused WebSocket (8082)"
    )
    g.add_argument(
        "--sensor-port", type=int, metavar="PORT", help="compatible per-sensor WebSocket (8081)"
    )
    g.add_argument(
        "--http-port", type=int, metavar="PORT", help="REST, v1 stream and viewer (8083)"
    )
    g.add_argument(
        "--max-clients", type=int, metavar="N", help="WebSocket connections per port at most (256)"
    )
    g.add_argument("--capture-dir", metavar="DIR", help="where captures are written (captures)")
    outputs_udp.add_arguments(g)
    outputs_vmc.add_arguments(g)
    for dest, flag, what in (
        ("compat", "--no-compat", "the compatible fused WebSocket"),
        ("sensor_ws", "--no-sensor-ws", "the compatible per-sensor WebSocket"),
        ("http", "--no-http", "the HTTP port (REST, stream, viewer)"),
        ("captures", "--no-captures", "BVH / JSON captures"),
    ):
        g.add_argument(flag, dest=dest, action="store_const", const=False, help=f"no {what}")
