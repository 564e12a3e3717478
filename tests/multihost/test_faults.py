"""Faults across two emulated hosts (issue 17): the mesh recovers, and by how much it is hurt.

Host B (10.77.0.2) runs the cameras: two simulated capture processes of one rig (kinect-0,1
and kinect-2,3, one scene time base through ``--start-at``). Host A (10.77.0.1) runs the rest:
mesh-clock (the seed), error-predict, the registrar, the active fuser, and a ``fusionkit sub``
of the fused frames, whose lines are timed as they arrive; a standby fuser runs on host B.
One run, in turn:

1. the link between the hosts cut for 5 s and restored (``ip link set ... down / up``);
2. a capture process SIGKILLed: each runs under ``fusionkit supervise``, as on a camera host,
   whose warm spare takes over;
3. the registrar SIGKILLed and started again;
4. the active fuser SIGKILLed (the standby, on host B, takes over);
5. the killed fuser restarted (a standby), and the hosts partitioned for 15 s, past Zenoh's
   lease, and healed (each side elects a fuser; healed, the younger steps down);
6. the clock host (also the seed) SIGKILLed and restarted 5 s later.

Each fault's figures (the gap in fused frames with users, the time to recover, whether the
registration and the user ids survived) are printed (``pytest -s -m alone``; with
``FUSIONKIT_TEST_LOAD=N``, beside N busy processes) and
docs/reliability.md records them; what is asserted is the recovery and what must survive,
with deadlines that follow the mesh's progress, not the figures' targets (a loaded machine
is slower, never wrong). Marked ``alone``: it runs after the suite, by itself.
"""

from __future__ import annotations

import calendar
import json
import os
import re
import signal
import sys
import time

import pytest

from tests.integration.meshutil import wait_until
from tests.multihost.netns import A_ADDRESS, B_ADDRESS, SEED, Host, diagnostics

#: alone: README's test command runs it in a pass of its own, after the suite (pyproject.toml)
pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.alone]

#: Seconds without progress before a wait fails (a hang, not a slow machine).
STALL_S = 60.0
CUT_S = 5.0
#: A partition: longer than Zenoh's lease (10 s), so each side sees the other's tokens go.
PARTITION_S = 15.0
SENSORS_1 = ("kinect-0", "kinect-1")
SENSORS_2 = ("kinect-2", "kinect-3")


def _service(host: Host, module: str, instance: str, *args: str) -> list[str]:
    listen = f"tcp/{host.address}:0"
    return [
        sys.executable, "-m", f"fusionkit_services.{module}", "--listen", listen,
        "--connect", SEED, "--no-multicast", "--instance", instance, *args,
    ]  # fmt: skip


class FusedFrames:
    """The frames (fused, or one sensor's) ``fusionkit sub`` printed on host A, with their
    arrival times."""

    def __init__(self, sub):
        self.sub = sub
        self._parsed: list[tuple[int, dict]] = []

    def all(self) -> list[tuple[int, dict]]:
        for t, line in self.sub.timed[len(self._parsed) :]:
            payload = json.loads(line)["payload"]
            self._parsed.append((t, json.loads(payload) if isinstance(payload, str) else payload))
        return self._parsed

    def since(self, t_ns: int) -> list[tuple[int, dict]]:
        return [(t, f) for t, f in self.all() if t >= t_ns]

    def count(self) -> int:
        return len(self.sub.timed)


def _sensors(frames) -> set[str]:
    return {s for _, f in frames for u in f["users"] for s in u["sensors"]}


def _ids(frames) -> set[int]:
    return {u["user_id"] for _, f in frames for u in f["users"]}


def _logged_after_s(proc, text: str, t0_ns: int) -> float | None:
    """Seconds from ``t0_ns`` to the first log line of ``proc`` (or of a service it
    supervises) holding ``text`` and stamped after it (by the line's own UTC time stamp,
    ``2026-12-21T15:37:01.123Z ...``), None without one."""
    for line in [*proc.stderr, *(ln for _, ln in proc.timed)]:
        stamp = re.search(r"(\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d)\.(\d{3})Z", line)
        if stamp and text in line:
            t = calendar.timegm(time.strptime(stamp[1], "%Y-%m-%dT%H:%M:%S")) + int(stamp[2]) / 1e3
            if t >= t0_ns / 1e9:
                return t - t0_ns / 1e9
    return None


def _supervised_pid(proc, name: str) -> int:
    """The pid of the service ``fusionkit supervise --name {name}`` runs now: its last
    ``[pid N]`` (a start) or ``[the warm spare runs: pid N]`` line."""
    pids = [m[1] for _, ln in proc.timed if ln.startswith(f"{name} ")
            and (m := re.search(r"\[(?:pid|the warm spare runs: pid) (\d+)\]", ln))]  # fmt: skip
    assert pids, f"{proc.name}: no pid printed\n" + "\n".join(ln for _, ln in proc.timed[-20:])
    return int(pids[-1])


def _first_from_all(frames) -> int:
    """The arrival (ns) of the first frame fused from all four sensors, registered."""
    every = {*SENSORS_1, *SENSORS_2}
    return next(t for t, f in frames if f["registered"] and _sensors([(t, f)]) == every)


def _largest_gap_s(frames, t0: int, t1: int) -> float:
    """The longest time (s) in [t0, t1] between frames with users (the edges count)."""
    t = [t0, *(t for t, f in frames if f["users"] and t0 <= t <= t1), t1]
    return max(b - a for a, b in zip(t, t[1:], strict=False)) / 1e9


def test_the_mesh_recovers_from_a_cut_link_a_killed_capture_registrar_and_fuser(
    hosts, processes, background_load
):
    a, b = hosts.a, hosts.b
    start_at = time.time_ns() + 8_000_000_000  # one scene for both capture processes
    rig = ("--source", "sim", "--seed", "0", "--start-at", str(start_at))
    seed_argv = [sys.executable, "-m", "fusionkit_services.mesh_clock", "--listen", SEED,
                 "--no-multicast", "--instance", "clock"]  # fmt: skip
    seed = processes("mesh-clock", a, seed_argv)
    wait_until(lambda: a.listening(7447) or not seed.running(), STALL_S, 0.1, what="the seed")
    assert seed.running(), seed.tail()
    sub = processes(
        "fusionkit sub",
        a,
        [sys.executable, "-m", "fusionkit.cli", "sub", "fusionkit/fused/frame", "--connect",
         SEED, "--listen", f"tcp/{A_ADDRESS}:0", "--no-multicast"],
    )  # fmt: skip
    ep = processes("error-predict", a, _service(a, "error_predict", "ep"))
    registrar_argv = _service(a, "registrar", "reg", "--main-sensor", "kinect-0")
    registrar = processes("registrar", a, registrar_argv)
    active = processes("fuser a", a, _service(a, "fuser", "a", "--no-clock"))
    wait_until(lambda: any("serving" in ln for ln in active.stderr), STALL_S, 0.1, what="fuser a")
    # the standby runs beside the cameras: a partition then leaves a fuser on each side
    standby = processes("fuser b", b, _service(b, "fuser", "b", "--no-clock"))
    capture_argv = [
        _service(b, "kinect_capture", "c1", *rig, "--sensor-id", SENSORS_1[0], "--sensor-id",
                 SENSORS_1[1]),
        _service(b, "kinect_capture", "c2", *rig, "--sensor-id", SENSORS_2[0], "--sensor-id",
                 SENSORS_2[1], "--no-truth"),
    ]  # fmt: skip
    # each under `fusionkit supervise`, as on a camera host: restarted, a warm spare waiting
    supervise = [sys.executable, "-m", "fusionkit.cli", "supervise", "--name"]
    captures = [
        processes(f"capture c{i + 1}", b, [*supervise, f"c{i + 1}", *argv[2:]])  # no python -m
        for i, argv in enumerate(capture_argv)
    ]
    everyone = [seed, sub, ep, registrar, active, standby, *captures]
    frames = FusedFrames(sub)
    # one sensor of the capture process killed below: its frames are timed as they arrive
    kinect_2 = FusedFrames(processes("fusionkit sub kinect-2", a, [
        sys.executable, "-m", "fusionkit.cli", "sub", f"fusionkit/sensors/{SENSORS_2[0]}/bodies",
        "--connect", SEED, "--listen", f"tcp/{A_ADDRESS}:0", "--no-multicast"]))  # fmt: skip
    figures: dict[str, dict] = {"load": {"busy_processes": background_load}}

    def registered_from_all(t0: int) -> bool:
        fs = [(t, f) for t, f in frames.since(t0) if f["registered"] and f["users"]]
        return len(fs) >= 30 and _sensors(fs[-30:]) == {*SENSORS_1, *SENSORS_2}

    def until(pred, what: str, cap_s: float = 300.0) -> None:
        """Wait for ``pred``: fail after STALL_S s without a new fused frame with users, or
        after ``cap_s`` in all (frames with users keep coming while a sensor stays away)."""
        cap = time.monotonic() + cap_s

        def capped():
            assert time.monotonic() < cap, f"{what}: not within {cap_s:.0f} s"
            return pred()

        def with_users() -> int:
            return sum(1 for _, f in frames.all() if f["users"])

        try:
            wait_until(capped, STALL_S, 0.05, what=what, progress=with_users)
        except AssertionError as exc:
            print("\nfault figures so far:", json.dumps(figures, indent=1))
            raise AssertionError(f"{exc}\n{diagnostics(everyone)}") from None

    # every sensor registered and fused (the registrar's first solve: about 25 s here)
    until(lambda: registered_from_all(0), "users fused from all four sensors, registered")
    ids_before = _ids(frames.all()[-30:])

    # 1. the link cut for 5 s
    t_cut = time.time_ns()
    hosts.set_link(up=False)
    time.sleep(CUT_S)
    t_up = time.time_ns()
    hosts.set_link(up=True)
    until(lambda: any(f["users"] for _, f in frames.since(t_up)), "fused users after the link")
    t_fresh = next(t for t, f in frames.since(t_up) if f["users"])
    until(lambda: registered_from_all(t_up), "all four sensors again after the link")
    # (5 s without any sensor is past the user timeout: the person comes back under a new id)
    figures["link cut 5 s"] = {
        "resumed_after_link_up_s": (t_fresh - t_up) / 1e9,
        "all_four_after_link_up_s": (_first_from_all(frames.since(t_up)) - t_up) / 1e9,
        "frames_with_users_while_cut": sum(
            1 for t, f in frames.all() if t_cut + 1e9 <= t < t_up and f["users"]
        ),
        "new_user_id": sorted(_ids(frames.since(t_fresh)[:30]) - ids_before) != [],
    }
    ids_before = _ids(frames.all()[-30:])

    # 2. a capture process killed; its supervisor's warm spare takes over
    until(lambda: any("waiting]" in ln for _, ln in captures[1].timed), "c2's warm spare")
    t_kill = time.time_ns()
    os.kill(_supervised_pid(captures[1], "c2"), signal.SIGKILL)

    def from_2(frame) -> bool:
        return bool(set(SENSORS_2) & _sensors([frame]))

    def first_new_bodies() -> tuple[int, dict] | None:
        """The first body frame of kinect-2 with a body captured after the kill: the restarted
        process's (the killed one captured nothing after it)."""
        return next(((t, f) for t, f in kinect_2.since(t_kill)
                     if f["t_capture_ns"] > t_kill and f["bodies"]), None)  # fmt: skip

    until(lambda: first_new_bodies() is not None, "a body from the restarted capture")
    t_bodies, new_bodies = first_new_bodies() or (0, {})
    # fused from it: the first fused frame with its sensors at or after that capture
    until(
        lambda: any(from_2((t, f)) for t, f in frames.since(t_bodies)
                    if f["t_ns"] >= new_bodies["t_capture_ns"]),
        "the restarted capture's sensors fused",
    )  # fmt: skip
    t_back = next(t for t, f in frames.since(t_bodies)
                  if from_2((t, f)) and f["t_ns"] >= new_bodies["t_capture_ns"])  # fmt: skip
    with_2 = [(t, f) for t, f in frames.all() if from_2((t, f))]
    # the fused output over the 3 s after the restarted sensors joined
    until(lambda: len(frames.since(t_back)) >= 90, "3 s of fused frames after the rejoin")
    rejoined = frames.since(t_back)[:90]
    figures["capture process killed"] = {
        "largest_gap_with_users_s": _largest_gap_s(frames.all(), t_kill, t_back),
        # (the spare's session, then it publishes on its cached clock until its first poll)
        "restarted_started_after_kill_s": _logged_after_s(captures[1], "started", t_kill),
        "restarted_publishing_after_kill_s": _logged_after_s(captures[1], "publishing", t_kill),
        # (then the tracker acquires the person: 6-18 frames)
        "restarted_bodies_after_kill_s": (t_bodies - t_kill) / 1e9,
        "restarted_fused_after_kill_s": (t_back - t_kill) / 1e9,
        # (the fuser bridges a sensor's silence up to its sensor timeout, 0.5 s)
        "largest_gap_with_its_sensors_s": _largest_gap_s(with_2, t_kill, t_back),
        "ids_seen": sorted(_ids(frames.since(t_kill))),  # the others still see the person
        "frames_with_two_users_in_3_s_after": sum(len(f["users"]) > 1 for _, f in rejoined),
        "users_after": sorted({len(f["users"]) for _, f in rejoined[-30:]}),
    }

    # 3. the registrar killed and restarted: the registration survives
    registrar.kill()
    t_reg = time.time_ns()
    registrar = processes("registrar again", a, registrar_argv)
    everyone.append(registrar)
    until(
        lambda: any("serving" in ln for ln in registrar.stderr) and registered_from_all(t_reg),
        "the registrar restored and every sensor fused, registered",
    )
    unregistered = [f for _, f in frames.since(t_reg) if not f["registered"]]
    figures["registrar killed"] = {"unregistered_frames_after": len(unregistered)}

    # 4. the active fuser killed: the standby publishes, with the same user ids
    ids_now = _ids(frames.all()[-30:])
    epoch_a = frames.all()[-1][1]["epoch_ns"]
    t_fuser = time.time_ns()
    active.kill()
    until(
        lambda: sum(1 for _, f in frames.since(t_fuser) if f["epoch_ns"] != epoch_a) >= 30,
        "30 fused frames from the standby",
    )
    last_a = max(t for t, f in frames.all() if f["epoch_ns"] == epoch_a)
    from_b = [(t, f) for t, f in frames.since(t_fuser) if f["epoch_ns"] != epoch_a]
    figures["active fuser killed"] = {
        "gap_s": (from_b[0][0] - last_a) / 1e9,
        "ids_kept": _ids(from_b[:30]) == ids_now,
    }

    epoch_b = from_b[-1][1]["epoch_ns"]

    # 5. a partition longer than Zenoh's lease (10 s), then healed: fuser a, restarted on host
    # A, is the youngest and a standby; cut off from b, it is elected on its side; healed, it
    # steps down again, and every process of host B rejoins the mesh on its own
    active = processes("fuser a again", a, _service(a, "fuser", "a", "--no-clock"))
    everyone.append(active)
    until(lambda: any("standby" in ln for ln in active.stderr), "fuser a a standby")
    hosts.set_link(up=False)
    time.sleep(PARTITION_S)
    t_heal = time.time_ns()
    hosts.set_link(up=True)
    until(
        lambda: sum(1 for _, f in frames.since(t_heal) if f["users"]) >= 30,
        "users fused again after the heal",
    )
    t_users = next(t for t, f in frames.since(t_heal) if f["users"])
    # both fusers publish until the younger one's next election check: then b's frames alone
    until(
        lambda: {f["epoch_ns"] for _, f in frames.since(t_heal)[-30:]} == {epoch_b},
        "the younger fuser stepped down after the heal",
    )
    after = frames.since(t_heal)
    elected_a = [t for t, f in frames.all() if t_heal - PARTITION_S * 1e9 <= t and
                 f["epoch_ns"] not in (epoch_a, epoch_b)]  # fmt: skip
    figures["partition 15 s, healed"] = {
        "fuser_a_elected_in_partition": bool(elected_a),
        "users_after_heal_s": (t_users - t_heal) / 1e9,
        "both_fusers_published_after_heal_s": max(
            [(t - t_heal) / 1e9 for t in elected_a if t >= t_heal], default=0.0
        ),
        "epochs_in_last_30": sorted({f["epoch_ns"] for _, f in after[-30:]}),
    }

    # 6. the clock host (also the seed) killed for 5 s, and restarted: nothing stamps mesh time
    # per frame from it (every node keeps its last offset), so fusion goes on
    seed.kill()
    t_clock = time.time_ns()
    time.sleep(CUT_S)
    seed = processes("mesh-clock again", a, seed_argv)
    everyone.append(seed)
    t_clock_up = time.time_ns()
    until(
        lambda: sum(1 for _, f in frames.since(t_clock_up) if f["users"]) >= 30,
        "users fused after the clock host's restart",
    )
    figures["clock host killed 5 s"] = {
        "largest_gap_with_users_s": _largest_gap_s(frames.all(), t_clock, t_clock_up),
        "frames_with_users_while_down": sum(
            1 for t, f in frames.all() if t_clock <= t < t_clock_up and f["users"]
        ),
    }

    figures["load"]["loadavg_1min_at_end"] = round(os.getloadavg()[0], 1)
    print("\nfault figures:", json.dumps(figures, indent=1))
    # one person: once recovered, one fused user (a restarted sensor joins the track)
    assert figures["capture process killed"]["users_after"] == [1], figures
    assert not unregistered, f"{len(unregistered)} frames unregistered after the restart"
    assert ids_now and _ids(from_b[:30]) == ids_now
    # healed, the older fuser alone publishes
    assert figures["partition 15 s, healed"]["epochs_in_last_30"] == [epoch_b], figures
    for proc in (seed, ep, registrar, standby, active, *captures):
        assert proc.running(), f"{proc.name} died\n{proc.tail()}"
    for proc in captures:  # a supervisor stops its service and its spare, and exits 0
        assert proc.interrupt() == 0, proc.tail()
    _ = B_ADDRESS  # B's services listen on its address (``_service``)
