"""``fusionkit up``: every service of the mesh as a supervised child process on this machine.

The embedded default: 4 simulated sensors, one person in natural movement, peer mode on
loopback with multicast off; the registrar takes ``kinect-0`` as the main sensor and keeps
its registration in its default state file (see ``fusionkit_services.registrar``), so a
second ``fusionkit up`` starts registered; the fuser runs with ``--no-clock`` (mesh-clock
hosts the mesh clock). ``mesh-clock`` starts first and listens on
``tcp/127.0.0.1:{port}`` (the seed); every other service listens on a loopback port of its
own and connects to the seed, and gossip links them to each other.

Each child runs in its own process group, so Ctrl-C reaches the supervisor only; it sends
SIGTERM to every child and waits for them (a second Ctrl-C kills them). SIGTERM, not SIGINT:
a service stops on either once it runs, but a child still starting (the interpreter's own
start, its imports: seconds under load) has no handler yet, and SIGINT then printed a
KeyboardInterrupt traceback and failed the child, where SIGTERM ends it quietly; such a child
(exit -15 after the signal) had done nothing yet and counts as stopped cleanly. A child that
exits by itself is restarted with exponential backoff (0.5 s doubling to 30 s; the backoff
resets after a minute of running). Every line a child writes is printed prefixed with its
service name, and each start with the child's pid.

**Warm spares** (``ServiceProcess.spare``; in the embedded default kinect-capture and the
fuser, ``up --spares``): once a child has run :data:`SPARE_AFTER_S`, a second interpreter of
the same service does its imports and waits (:mod:`fusionkit.mesh.entry`). When the child
dies the spare runs at once, with no backoff: the restart costs the service's own start
(opening its session, reading its state), not an interpreter's and its imports (2.5 s of a
restarted capture's 3 s on a loaded 2-core machine). A spare that is not there (the child
died within :data:`SPARE_AFTER_S` of its start, or the spare itself died) means a cold
start with the backoff, so a service failing at start loops no faster than before.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib.util
import os
import signal
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import partial

from fusionkit.mesh.entry import GO, SPARE_ENV, STACKS_SIGNAL, SUPERVISOR_PID_ENV
from fusionkit.mesh.workers import MAX_WORKER_NICE, lower_process_priority

__all__ = [
    "DEFAULT_SPARES",
    "IMAGES_NICE",
    "SERVICE_MODULES",
    "ServiceProcess",
    "Supervisor",
    "define_simulated_props",
    "embedded_default",
]

#: Mesh services in start order: (service name, module). Only those whose module exists run.
SERVICE_MODULES: tuple[tuple[str, str], ...] = (
    ("mesh-clock", "fusionkit_services.mesh_clock"),
    ("kinect-capture", "fusionkit_services.kinect_capture"),
    ("marker-extract", "fusionkit_services.marker_extract"),
    ("error-predict", "fusionkit_services.error_predict"),
    ("registrar", "fusionkit_services.registrar"),
    ("fuser", "fusionkit_services.fuser"),
    ("exporter", "fusionkit_services.exporter"),
)

BACKOFF_START_S = 0.5
BACKOFF_MAX_S = 30.0
BACKOFF_RESET_S = 60.0
#: A spare is started once its service's child has run this long: its imports then do not
#: compete for the CPU with the child's own start, and a service that keeps failing at start
#: does not churn spares (it is restarted cold, with the backoff).
SPARE_AFTER_S = 3.0
STOP_GRACE_S = 10.0
#: How long a child that outlived the grace has to print its threads' stacks before the kill.
STACKS_WAIT_S = 1.0


@dataclass
class _Child:
    """A started child: its process, the label its lines are printed with, its pump."""

    process: asyncio.subprocess.Process
    label: list[str]
    pumped: asyncio.Future = None  # type: ignore[assignment]  # set once the pump starts


@dataclass(frozen=True)
class ServiceProcess:
    """One supervised child: ``python -m {module} {args}``, ``nice`` (0..19) nicer than the
    supervisor against the other children (:func:`~fusionkit.mesh.workers.lower_process_priority`:
    a higher one yields the CPU to them)."""

    name: str
    module: str
    args: tuple[str, ...] = ()
    nice: int = 0
    #: keep a warm spare: a second interpreter that has done the service's imports and waits
    #: (:mod:`fusionkit.mesh.entry`); when the child dies the spare runs at once
    spare: bool = False

    def argv(self) -> list[str]:
        return [sys.executable, "-m", self.module, *self.args]


#: The services of the embedded default that keep a warm spare: the two a restart would leave
#: a gap in the fused output (a capture's sensors; every user, where no standby fuser runs).
DEFAULT_SPARES = ("kinect-capture", "fuser")

#: How much nicer than the mesh the image processes (the rendering kinect-capture and
#: marker-extract) run in the embedded default, and inside them their worker threads than
#: their event loops (``--worker-nice``: a stop, a query or a clock poll is not kept waiting
#: by the process's own rendering).
IMAGES_NICE = 5


def available(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        return False


def embedded_default(
    port: int = 7447,
    sensors: int = 4,
    people: int = 1,
    motion: str = "natural",
    seed: int = 0,
    log_format: str = "text",
    only: Sequence[str] | None = None,
    http_port: int = 8083,
    fusionkit_port: int = 8082,
    sensor_port: int = 8081,
    markers: bool = True,
    images_nice: int = IMAGES_NICE,
    spares: Sequence[str] = DEFAULT_SPARES,
) -> list[ServiceProcess]:
    """The services of the embedded default, wired for loopback; the exporter serves on
    ``http_port`` (the viewer, REST), ``fusionkit_port`` and ``sensor_port`` (the FusionKit
    WebSockets), on 127.0.0.1. markers: a second kinect-capture of the same rig
    ("kinect-images", instance ``images``) renders the IR + depth images (``--images
    --no-bodies``) and marker-extract runs on them (about one more core), both
    ``images_nice`` nicer than the rest (0..19); without it, or when ``only`` leaves
    marker-extract out, neither is started. spares: the services that keep a warm spare
    (:class:`ServiceProcess`; about 60-100 MB of memory each)."""
    if not 0 <= images_nice <= MAX_WORKER_NICE:
        raise ValueError(f"images_nice: must be 0..{MAX_WORKER_NICE}, got {images_nice}")
    # the images are for marker-extract: not rendered when --only leaves it out
    markers = markers and (not only or "marker-extract" in only)
    seed_ep = f"tcp/127.0.0.1:{port}"
    # The rig's scene starts at one given moment: a restarted capture rejoins it rather than
    # playing it again from the start (its people would be new users), and with markers a
    # second kinect-capture of the same rig, rendering the images in a process of its own
    # (the rendering never slows the bodies), plays the same people at the same moments.
    lead_ns = 8_000_000_000 if markers else 1_500_000_000
    start_at = ("--start-at", str(time.time_ns() + lead_ns))
    common = ("--no-multicast", "--instance", "local", "--log-format", log_format)
    peer = ("--listen", "tcp/127.0.0.1:0", "--connect", seed_ep, *common)
    extra = {
        "mesh-clock": ("--listen", seed_ep, *common),
        "kinect-capture": (
            *peer,
            "--source",
            "sim",
            "--sensors",
            str(sensors),
            "--people",
            str(people),
            "--motion",
            motion,
            "--seed",
            str(seed),
            *start_at,
        ),
        # The registration persists in the default state file ($FUSIONKIT_STATE_DIR, else
        # $XDG_STATE_HOME/fusionkit, else ~/.local/state/fusionkit): a later `fusionkit up`
        # restores it at once; `fusionkit registration reset` starts over.
        "registrar": (*peer, "--main-sensor", "kinect-0"),
        # mesh-clock stays the one clock host (and the seed, which must not restart when the
        # fuser does): the fuser polls the clock like a capture node.
        "fuser": (*peer, "--no-clock"),
        "exporter": (
            *peer,
            "--http-port",
            str(http_port),
            "--fusionkit-port",
            str(fusionkit_port),
            "--sensor-port",
            str(sensor_port),
        ),
    }
    known = [name for name, _ in SERVICE_MODULES]
    for what, names in (("service(s)", only or ()), ("spare service(s)", spares)):
        unknown = sorted(set(names) - set(known))
        if unknown:
            raise ValueError(f"unknown {what} {', '.join(unknown)}; known: {', '.join(known)}")
    # inside the image processes their worker threads yield to their own loops, whatever the
    # processes' priority against the rest
    worker_nice = ("--worker-nice", str(IMAGES_NICE))
    procs = []
    for name, module in SERVICE_MODULES:
        if only and name not in only:
            continue
        if name == "marker-extract" and not markers:
            continue  # it would wait for images that only markers on renders
        if not available(module):
            continue
        # the images are best effort: where the machine cannot keep up with both, the body
        # frames (and the skeletons fused from them) keep real time and the images thin out
        args = extra.get(name, peer)
        if name == "marker-extract":
            procs.append(
                ServiceProcess(name, module, (*args, *worker_nice), images_nice, name in spares)
            )
        else:
            procs.append(ServiceProcess(name, module, args, spare=name in spares))
        if name == "kinect-capture" and markers:
            images = [a if a != "local" else "images" for a in extra[name]]  # its own instance
            args = (*images, "--images", "--no-bodies", "--no-truth", *worker_nice)
            procs.append(ServiceProcess("kinect-images", module, args, images_nice))
    return procs


def define_simulated_props(path: os.PathLike | str, people: int) -> list[str]:
    """The embedded default's rigid bodies: when there is no definitions file at ``path`` yet,
    write the simulated rig's props (their marker layouts as a maker's drawing gives them,
    :func:`fusionkit.sim.props.default_props`), as ``fusionkit rigid define`` would from the
    props held still. Returns the names written ([] when the file exists: a user's own
    definitions are never replaced)."""
    from pathlib import Path

    import numpy as np

    from fusionkit.markers.definitions import save_definitions
    from fusionkit.markers.rigid import RigidBodyDefinition
    from fusionkit.sim.props import default_props

    target = Path(path)
    if target.exists():
        return []
    defs = [RigidBodyDefinition(p.name, np.array(p.markers)) for p in default_props(people)]
    save_definitions(target, defs)
    return [d.name for d in defs]


class Supervisor:
    """Start, watch, restart and stop a set of service processes."""

    def __init__(
        self, procs: Sequence[ServiceProcess], out=None, env: Mapping[str, str] | None = None
    ):
        """env: the children's environment (None: this process's, read at each start)."""
        self.procs = list(procs)
        self._env = None if env is None else dict(env)
        self._out = out or sys.stdout
        self._children: dict[str, asyncio.subprocess.Process] = {}
        self._spares: dict[str, _Child] = {}
        self._spawning: dict[str, asyncio.Future] = {}
        self._stopping = asyncio.Event()
        self._width = max((len(p.name) for p in self.procs), default=0)
        self.restarts: dict[str, int] = {p.name: 0 for p in self.procs}

    def _print(self, name: str, text: str) -> None:
        self._out.write(f"{name:<{self._width}} | {text}\n")
        self._out.flush()

    async def _pump(self, label: list[str], stream: asyncio.StreamReader) -> None:
        """Print the child's lines prefixed with ``label[0]`` (a spare's label changes when it
        runs)."""
        while line := await stream.readline():
            self._print(label[0], line.decode(errors="replace").rstrip("\n"))

    async def _spawn(self, proc: ServiceProcess, spare: bool = False) -> _Child:
        process = await asyncio.create_subprocess_exec(
            *proc.argv(),
            stdin=asyncio.subprocess.PIPE if spare else None,  # a spare waits for its GO
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.STDOUT,
            start_new_session=True,  # Ctrl-C goes to the supervisor, which forwards it
            # in the child before exec (after its setsid), so every thread inherits it
            preexec_fn=partial(lower_process_priority, proc.nice) if proc.nice else None,
            # the child stops by itself if this process dies (mesh.service)
            env={
                **(os.environ if self._env is None else self._env),
                "PYTHONUNBUFFERED": "1",
                SUPERVISOR_PID_ENV: str(os.getpid()),
                **({SPARE_ENV: "1"} if spare else {}),
            },
        )
        child = _Child(process, [f"{proc.name} (spare)" if spare else proc.name])
        # its pid: for an operator (or a test) who wants to stop that process alone
        self._print(child.label[0], f"[pid {process.pid}{', waiting' if spare else ''}]")
        assert process.stdout is not None  # stdout=PIPE above
        child.pumped = asyncio.ensure_future(self._pump(child.label, process.stdout))
        if self._stopping.is_set():
            # the stop came while this child was being spawned, so the SIGTERM to every
            # child missed it (seen in CI: a Ctrl-C half a second into ``up`` left the
            # first service running until the kill, and ``up`` exited 1)
            with contextlib.suppress(ProcessLookupError):
                process.send_signal(signal.SIGTERM)
        return child

    async def _keep_spare(self, proc: ServiceProcess) -> None:
        """Start ``proc``'s spare once its child has run :data:`SPARE_AFTER_S`, and again
        whenever the spare itself died (after twice as long each time, up to
        :data:`BACKOFF_MAX_S`: a spare that cannot start does not churn)."""
        wait_s = SPARE_AFTER_S
        while True:
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(wait_s):
                    await self._stopping.wait()
                    return
            spare = self._spares.get(proc.name)
            if spare is not None and spare.process.returncode is None:
                continue  # waiting, as it should
            if spare is not None:  # it died while waiting
                code = spare.process.returncode
                self._print(f"{proc.name} (spare)", f"[exited with code {code}; starting another]")
                wait_s = min(wait_s * 2, BACKOFF_MAX_S)
            # shielded: cancelled mid-spawn (its child died), the spare is still recorded,
            # never left unwatched
            self._spawning[proc.name] = asyncio.ensure_future(self._start_spare(proc))
            await asyncio.shield(self._spawning[proc.name])

    async def _start_spare(self, proc: ServiceProcess) -> None:
        self._spares[proc.name] = await self._spawn(proc, spare=True)

    async def _promote_spare(self, proc: ServiceProcess) -> _Child | None:
        """The waiting spare of ``proc``, told to run; None when there is none alive."""
        spare = self._spares.pop(proc.name, None)
        if spare is None or spare.process.returncode is not None:
            return None
        assert spare.process.stdin is not None  # stdin=PIPE for a spare
        try:
            spare.process.stdin.write(GO)
            await spare.process.stdin.drain()
        except (BrokenPipeError, ConnectionResetError):  # it died just now
            return None
        spare.label[0] = proc.name
        return spare

    async def _supervise(self, proc: ServiceProcess) -> None:
        backoff = BACKOFF_START_S
        while not self._stopping.is_set():
            t_start = time.monotonic()
            child = await self._promote_spare(proc) if proc.spare else None
            if child is None:
                child = await self._spawn(proc)
            else:
                self._print(proc.name, f"[the warm spare runs: pid {child.process.pid}]")
            self._children[proc.name] = child.process
            spare = asyncio.ensure_future(self._keep_spare(proc)) if proc.spare else None
            await asyncio.gather(child.pumped, child.process.wait())
            if spare is not None:
                spare.cancel()
                await asyncio.gather(spare, return_exceptions=True)
                if (spawning := self._spawning.pop(proc.name, None)) is not None:
                    await asyncio.gather(spawning, return_exceptions=True)
            if self._stopping.is_set():
                self._print(proc.name, f"[exited with code {child.process.returncode}]")
                break
            if time.monotonic() - t_start > BACKOFF_RESET_S:
                backoff = BACKOFF_START_S
            self.restarts[proc.name] += 1
            # a spare that waits runs at once; a cold start backs off (a service failing at
            # start never has a spare: it is started after SPARE_AFTER_S of running)
            ready = self._spares.get(proc.name)
            wait_s = 0.0 if ready is not None and ready.process.returncode is None else backoff
            self._print(
                proc.name,
                f"[exited with code {child.process.returncode}; restarting in {wait_s:.1f} s]",
            )
            with contextlib.suppress(TimeoutError):  # not wait_for: see mesh.queries
                async with asyncio.timeout(wait_s):
                    await self._stopping.wait()
            backoff = min(backoff * 2, BACKOFF_MAX_S)
        spare_left = self._spares.get(proc.name)
        if spare_left is not None:  # stopped (SIGTERM) with the others: wait for its exit
            await asyncio.gather(spare_left.pumped, spare_left.process.wait())

    def _signal_all(self, sig: int) -> None:
        """``sig`` to every running child; SIGKILL to each child's whole process group (its
        session: a helper process it started would otherwise keep its output pipe open)."""
        spares = [spare.process for spare in self._spares.values()]
        for child in [*self._children.values(), *spares]:
            if child.returncode is None or sig == signal.SIGKILL:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    if sig == signal.SIGKILL:
                        os.killpg(child.pid, sig)  # start_new_session: pgid == pid
                    else:
                        child.send_signal(sig)

    def stop(self) -> None:
        """First call: SIGTERM to every child (see the module doc); a second call kills
        them."""
        if self._stopping.is_set():
            self._signal_all(signal.SIGKILL)
            return
        self._stopping.set()
        self._signal_all(signal.SIGTERM)

    async def run(self, started: asyncio.Event | None = None) -> int:
        """Run until stopped; returns 0 when every child stopped cleanly after the signal."""
        if not self.procs:
            print("fusionkit up: no services found to start", file=sys.stderr)
            return 1
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, self.stop)
        tasks = []
        for i, proc in enumerate(self.procs):
            tasks.append(asyncio.ensure_future(self._supervise(proc)))
            if i == 0:  # the seed first, so the others find it on their first try
                await asyncio.sleep(0.3)
        if started is not None:
            started.set()
        await self._stopping.wait()
        # asyncio.wait, not wait_for: a timeout must leave the supervising tasks running (they
        # report each child's exit), not cancel them under our feet
        _done, pending = await asyncio.wait(tasks, timeout=STOP_GRACE_S)
        if pending:
            still = [n for n, c in self._children.items() if c.returncode is None]
            self._print(
                "up",
                f"still running after {STOP_GRACE_S:.0f} s: {', '.join(still) or '-'}; "
                "their threads' stacks, then killing",
            )
            self._signal_all(STACKS_SIGNAL)  # where each was: printed through its pipe
            await asyncio.sleep(STACKS_WAIT_S)
            self._signal_all(signal.SIGKILL)
            _done, pending = await asyncio.wait(pending, timeout=STOP_GRACE_S)
            for task in pending:  # an output pipe still held open: stop reading it
                task.cancel()
            await asyncio.gather(*pending, return_exceptions=True)
        codes = [c.returncode for c in self._children.values()]
        # -SIGTERM: ended by the stop signal before it handled signals (still starting)
        return 0 if all(c in (0, -signal.SIGTERM) for c in codes) else 1
