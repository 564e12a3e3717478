"""examples/raw_client.py (zenoh only, no fusionkit import) against a real loopback mesh.

mesh-clock (the seed), kinect-capture (2 simulated sensors), error-predict, the registrar and
the fuser run in-process, each with its own session (``run_service``); the example runs as a
subprocess connecting to the seed, as docs/clients.md tells a user to run it. Its output is
checked against what the test's own session sees on the same mesh: every fused user it prints
is the fuser's (same frame, same head), the registrations are the registrar's, the alive
services are the ones running, the model is the one served.
"""

from __future__ import annotations

import ast
import asyncio
import contextlib
import importlib.util
import re
import signal
import subprocess
import sys
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import pytest

from fusionkit.mesh.bridge import AsyncSubscriber, LatchedPublisher, aget
from fusionkit.mesh.keys import KeySpace
from fusionkit.mesh.messages import FusedFrameMsg, ModelInfoMsg, RegistrationStateMsg
from fusionkit.mesh.service import ServiceContext
from fusionkit.mesh.session import MeshSettings, close_session, open_session, zenoh_config
from fusionkit.skeleton import JointType
from fusionkit_services.error_predict.service import PredictConfig
from fusionkit_services.error_predict.service import main as predict_main
from fusionkit_services.fuser.service import FuserConfig
from fusionkit_services.fuser.service import main as fuser_main
from fusionkit_services.kinect_capture.service import CaptureConfig
from fusionkit_services.kinect_capture.service import main as capture_main
from fusionkit_services.mesh_clock.service import main as clock_main
from fusionkit_services.registrar.service import RegistrarConfig
from fusionkit_services.registrar.service import main as registrar_main
from tests.integration.meshutil import async_wait_until, free_port, loopback_pair, run_service

pytestmark = [pytest.mark.integration, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "raw_client.py"
KEYS = KeySpace()
SENSORS = {"kinect-0", "kinect-1"}
SERVICES = {"mesh-clock", "kinect-capture", "error-predict", "registrar", "fuser", "probe"}
#: Fused users the client is asked to print before it exits.
USERS = 20
#: Seconds a wait may go without progress (no new fused frame, no new line from the client)
#: before it fails: a guard against a hang, not a claim about this machine's speed.
STALL_S = 30.0
#: Malformed fused users put beside the fuser's (user key -> payload).
BAD_USERS = {
    "998": b'{"type": "fused_user", "v": 2, "user_id": 998}',
    "999": b'{"type": "fused_user", "v": 1, "user_id": 999}',
}
#: The client prints positions in mm (3 decimals of a metre); the wire carries 0.1 mm.
PRINT_TOL_M = 0.0006


@dataclass(frozen=True)
class Run:
    """What the client printed and what the test's own session saw meanwhile."""

    returncode: int
    lines: list[str]
    stderr: str
    heads: dict[tuple[int, int], tuple[float, ...]]  # (frame seq, user id) -> head, m
    frame_users: dict[int, int]  # frame seq -> number of users
    state: RegistrationStateMsg
    model: ModelInfoMsg
    watched: tuple[int, list[str], str]  # the second client's exit code, lines, stderr


class Client:
    """The example as a subprocess; its stdout lines collected as they come."""

    def __init__(self, *args: str):
        self.args, self.lines = args, []
        self.proc: asyncio.subprocess.Process | None = None
        self._reader: asyncio.Future | None = None

    async def start(self) -> Client:
        self.proc = await asyncio.create_subprocess_exec(
            sys.executable, str(EXAMPLE), *self.args,
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE, cwd=ROOT,
        )  # fmt: skip
        self._reader = asyncio.ensure_future(self._read())
        return self

    async def _read(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        async for raw in self.proc.stdout:
            self.lines.append(raw.decode().rstrip("\n"))

    async def printed(self, line: str) -> None:
        """Wait for ``line``; fails after STALL_S s without a new line of output."""
        await async_wait_until(
            lambda: line in self.lines, STALL_S, 0.05, progress=lambda: len(self.lines),
            what=f"raw_client to print {line!r}",
        )  # fmt: skip

    def interrupt(self) -> None:
        """Ctrl-C."""
        assert self.proc is not None
        self.proc.send_signal(signal.SIGINT)

    async def kill(self) -> None:
        """Kill it if it still runs (a test that failed midway leaves no process behind)."""
        if self.proc is not None and self.proc.returncode is None:
            self.proc.kill()
            await self.proc.wait()

    async def finish(self) -> tuple[int, list[str], str]:
        """Wait for the end; fails after STALL_S s without a new line; always reaped."""
        proc, reader = self.proc, self._reader
        assert proc is not None and reader is not None and proc.stderr is not None
        try:
            await async_wait_until(
                lambda: proc.returncode is not None and reader.done(),
                STALL_S,
                0.05,
                progress=lambda: len(self.lines),
                what=f"raw_client {' '.join(self.args)} to finish",
            )
        finally:
            if proc.returncode is None:
                proc.kill()
            await proc.wait()
            reader.cancel()
        return proc.returncode, self.lines, (await proc.stderr.read()).decode()


async def _client(*args: str) -> tuple[int, list[str], str]:
    """Run the example to its end."""
    return await (await Client(*args).start()).finish()


async def _probe(ctx: ServiceContext) -> None:
    """A service that only lives (its liveliness token) until stopped."""
    await ctx.stop.wait()


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Run:
    """The mesh, the client run once against it, and the test session's view of the mesh."""
    state_file = tmp_path_factory.mktemp("registrar") / "registration.json"
    seed_settings, peer = loopback_pair()
    cap = CaptureConfig(sensors=len(SENSORS), seed=2, clock_samples=4, truth=False)
    reg = RegistrarConfig(main_sensor="kinect-0", state_file=str(state_file))

    async def main() -> Run:
        async with (
            run_service("mesh-clock", seed_settings, clock_main),
            run_service("error-predict", peer, partial(predict_main, cfg=PredictConfig())),
            run_service("registrar", peer, partial(registrar_main, cfg=reg)),
            run_service("fuser", peer, partial(fuser_main, cfg=FuserConfig(clock=False))),
            run_service("kinect-capture", peer, partial(capture_main, cfg=cap)),
        ):
            session = await open_session(peer)
            heads: dict[tuple[int, int], tuple[float, ...]] = {}
            frame_users: dict[int, int] = {}

            async def record(sub: AsyncSubscriber) -> None:
                async for r in sub:
                    m = FusedFrameMsg.decode(r.payload)
                    frame_users[m.seq] = len(m.users)
                    for u in m.users:
                        heads[m.seq, u.user_id] = tuple(u.positions[JointType.Head])

            probe = contextlib.AsyncExitStack()
            watcher = Client("--connect", peer.connect[0], "--frame-every", "0")
            sub = AsyncSubscriber(session, KEYS.fused_frame(), maxlen=10_000)
            recorder = asyncio.ensure_future(record(sub))
            try:
                await async_wait_until(
                    lambda: len(heads) >= 10,
                    STALL_S,
                    progress=lambda: len(frame_users),
                    what="fused frames with a user",
                )
                # Two bad "users" the client must name and skip (latched: it gets them first).
                bad = [LatchedPublisher(session, KEYS.fused_user(u)) for u in BAD_USERS]
                for pub, payload in zip(bad, BAD_USERS.values(), strict=True):
                    pub.put(payload)
                # A second client watches a service come and go, and stops on Ctrl-C.
                await probe.enter_async_context(run_service("probe", peer, _probe))
                await watcher.start()
                code, lines, err = await _client(
                    "--connect", peer.connect[0], "--users", str(USERS), "--frame-every", "10",
                )  # fmt: skip
                await watcher.printed("alive probe/t")
                await probe.aclose()
                await watcher.printed("left probe/t")
                watcher.interrupt()
                watched = await watcher.finish()
                state = RegistrationStateMsg.decode(
                    (await aget(session, KEYS.registrar_state()))[0].payload
                )
                model = ModelInfoMsg.decode((await aget(session, KEYS.model_active()))[0].payload)
                for pub in bad:
                    pub.close()
            finally:
                await watcher.kill()
                await probe.aclose()
                recorder.cancel()
                sub.close()
                await close_session(session)
            return Run(code, lines, err, heads, frame_users, state, model, watched)

    return asyncio.run(main())


def _matches(lines: list[str], pattern: str) -> list[re.Match]:
    return [m for m in (re.match(pattern, line) for line in lines) if m]


def test_the_example_imports_nothing_but_zenoh_and_the_standard_library():
    tree = ast.parse(EXAMPLE.read_text())
    imported = {
        (n.module if isinstance(n, ast.ImportFrom) else a.name).split(".")[0]
        for n in ast.walk(tree)
        if isinstance(n, ast.Import | ast.ImportFrom)
        for a in n.names
    }
    assert imported - set(sys.stdlib_module_names) - {"__future__"} == {"zenoh"}


def test_its_zenoh_config_is_the_one_fusionkit_up_gives_its_services():
    """The example's config keys against fusionkit.mesh.session's, as `fusionkit up` runs a
    service (--listen, --connect, --no-multicast)."""
    spec = importlib.util.spec_from_file_location("raw_client", EXAMPLE)
    assert spec is not None and spec.loader is not None
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    seed, listen = ["tcp/127.0.0.1:7447"], ["tcp/127.0.0.1:0"]
    ours = example.mesh_config(seed, listen, "peer")
    theirs = zenoh_config(MeshSettings(listen=tuple(listen), connect=tuple(seed), multicast=False))
    keys = ("mode", "connect/endpoints", "listen/endpoints", "scouting/multicast/enabled",
            "scouting/gossip/enabled", "scouting/gossip/multihop")  # fmt: skip
    assert {k: ours.get_json(k) for k in keys} == {k: theirs.get_json(k) for k in keys}


def test_it_prints_the_fusers_users_frame_by_frame(run: Run):
    assert run.returncode == 0, run.stderr + "\n".join(run.lines)
    users = _matches(
        run.lines, r"user (\d+) seq (\d+) t_ns \d+ head \[(\S+), (\S+), (\S+)\] m .* sensors (\S+)$"
    )
    assert len(users) == USERS
    seen = [(int(m[2]), int(m[1])) for m in users]
    recorded = [k for k in seen if k in run.heads]
    # The test's own subscriber may lose a frame under load; the client's users are the fuser's.
    assert len(recorded) >= 0.8 * USERS, (seen, sorted(run.heads)[-5:])
    for m in users:
        key = (int(m[2]), int(m[1]))
        if key in run.heads:
            printed = [float(m[i]) for i in (3, 4, 5)]
            off = max(abs(a - b) for a, b in zip(printed, run.heads[key], strict=True))
            assert off <= PRINT_TOL_M, (key, printed, run.heads[key])
        assert set(m[6].split(",")) <= SENSORS
    seqs = [s for s, _ in seen]
    assert seqs == sorted(seqs), "fused users out of order"


def test_it_queries_the_last_fused_frame_and_prints_received_ones(run: Run):
    queried = _matches(run.lines, r"frame queried seq (\d+) t_ns \d+ users (\d+) ")
    assert len(queried) == 1
    seq, n = int(queried[0][1]), int(queried[0][2])
    assert run.frame_users.get(seq, n) == n and seq <= max(run.frame_users)
    received = _matches(run.lines, r"frame received seq (\d+) .* rate_hz 30 approach (\w+) ")
    assert received, "no received frame printed (one in every 10)"
    assert any(int(m[1]) in run.frame_users for m in received), "not the fuser's frames"


def test_it_prints_every_sensors_registration_as_the_registrar_has_it(run: Run):
    regs = _matches(run.lines, r"registration (\S+) (\S+) main (\S+) source (\S+) ")
    assert {m[1] for m in regs} == SENSORS == {s.sensor_id for s in run.state.sensors}
    statuses = {"unregistered", "converging", "registered", "stale"}
    assert all(m[2] in statuses and m[3] == "kinect-0" for m in regs)
    main = [m for m in regs if m[1] == "kinect-0"]
    assert [(m[2], m[4]) for m in main] == [("registered", "main")]


def test_it_sees_every_running_service_alive(run: Run):
    alive = _matches(run.lines, r"alive ([\w.-]+)/([\w.-]+)$")
    assert {m[1] for m in alive} == SERVICES and {m[2] for m in alive} == {"t"}
    assert not _matches(run.lines, r"left ")


def test_it_sees_a_service_leave_and_stops_cleanly_on_ctrl_c(run: Run):
    code, lines, err = run.watched
    assert code == 0, err
    assert lines.index("alive probe/t") < lines.index("left probe/t")
    assert "Traceback" not in err, err


def test_it_names_the_served_error_model_and_its_status(run: Run):
    active = _matches(
        run.lines, r"model active (\S+) (\S+) \((\w+)\) sha256 ([0-9a-f]{12}) by (\S+)$"
    )
    assert [(m[1], m[4], m[5]) for m in active] == [
        (run.model.name, run.model.sha256[:12], "error-predict/t")
    ]
    status = _matches(run.lines, r"model status accepted true: .* since start \(no swap yet\)$")
    assert len(status) == 1, "a plain get of models/error/status got no answer"
    assert not _matches(run.lines, r"note no answer ")


def test_malformed_users_are_named_and_skipped_and_the_client_goes_on(run: Run):
    errors = [line for line in run.lines if line.startswith("error ")]
    assert sorted(errors) == [
        "error fusionkit/fused/users/998: schema version 2; this client reads 1",
        "error fusionkit/fused/users/999: malformed fused_user: KeyError 'seq'",
    ]
    assert len(_matches(run.lines, r"user \d+ seq ")) == USERS


def test_without_a_mesh_it_says_nothing_answered_and_gives_up_at_its_timeout():
    async def main():
        return await _client(
            "--connect", f"tcp/127.0.0.1:{free_port()}", "--users", "1", "--timeout", "1",
            "--query-timeout", "0.5",
        )  # fmt: skip

    code, lines, err = asyncio.run(main())
    assert code == 1, err
    assert any(line.startswith("note joined as") and "with 0 peers" in line for line in lines)
    assert "note no answer on fusionkit/registrar/state (is that service running?)" in lines
    assert lines[-1] == "note timed out after 1 s with 0 users printed"


def test_a_malformed_endpoint_is_refused_with_exit_code_2():
    async def main():
        return await _client("--connect", "127.0.0.1:7447")  # no protocol

    code, _lines, err = asyncio.run(main())
    assert code == 2, err
    assert "'127.0.0.1:7447' is not a Zenoh endpoint <protocol>/<address>" in err


def test_ctrl_c_stops_it_even_when_it_was_started_with_sigint_ignored():
    """A background job of a non-interactive shell (a script, CI) starts with SIGINT ignored,
    and Python installs no KeyboardInterrupt then: the client must still stop on Ctrl-C."""
    proc = subprocess.Popen(
        [sys.executable, str(EXAMPLE), "--connect", f"tcp/127.0.0.1:{free_port()}"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=ROOT,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
    )
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline().decode()  # it is running (joined, or waiting for peers)
        assert first.startswith("note"), first
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=60) == 0  # a guard against a hang, not a speed claim
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
