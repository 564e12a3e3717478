"""``fusionkit eval --online``: the live mesh (its own free loopback port and a fresh state dir)
scored after registration agrees with the same run offline whenever it kept real time (on a
machine too busy for it, the report must say so and why), and leaves no process behind.

How long the run takes depends on the machine's load, so the test sets no deadline for it:
the evaluation bounds each live stage itself (the mesh to start, every sensor to register, the
window to be measured) and fails with a message when one is not reached. The test only stops a
run that has hung: one whose process has used no CPU and written nothing for ``STALL_S`` s.
"""

from __future__ import annotations

import contextlib
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import orjson
import pytest

from fusionkit.evaluation.online_scoring import MAX_EXTRA_READ_AHEAD_MS
from tests.smoke.procutil import kill_tree, supervised_by

pytestmark = [pytest.mark.integration, pytest.mark.slow]

#: Seconds without progress (CPU time used by the evaluation, bytes written to its output or
#: its mesh's log) after which the run is taken to hang; its stages wait at most 120 s each,
#: and while waiting it keeps reading the mesh's frames.
STALL_S = 90.0
#: A backstop for CI's budget, far beyond a run on a loaded machine (a few minutes).
BACKSTOP_S = 1200.0


def _cpu_ticks(pid: int) -> int | None:
    """User + system CPU time of process `pid` (clock ticks), or None once it is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat.rsplit(")", 1)[1].split()  # after "pid (comm)": state is field 3
    return int(fields[11]) + int(fields[12])  # fields 14 and 15: utime, stime


def _wait_while_progressing(proc: subprocess.Popen, files: list[Path]) -> float:
    """Wait for `proc` to exit while it makes progress; its run time (s). Fails after
    STALL_S s without progress (see the module docstring) or after BACKSTOP_S s in all."""
    t0 = time.monotonic()
    last, stalled_since = None, t0
    while proc.poll() is None:
        now = time.monotonic()
        seen = (_cpu_ticks(proc.pid), *(f.stat().st_size if f.exists() else 0 for f in files))
        if seen != last:
            last, stalled_since = seen, now
        assert now - stalled_since < STALL_S, f"no progress for {STALL_S:g} s: hung ({seen})"
        assert now - t0 < BACKSTOP_S, f"still running after {BACKSTOP_S:g} s"
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(1.0)
    return time.monotonic() - t0


def test_eval_online_agrees_with_the_offline_run(tmp_path, state_dir, record_property):
    out = tmp_path / "online.json"
    stdout_path, stderr_path = tmp_path / "stdout.txt", tmp_path / "stderr.txt"
    with open(stdout_path, "wb") as stdout_file, open(stderr_path, "wb") as stderr_file:
        proc = subprocess.Popen(
            [sys.executable, "-m", "fusionkit.cli", "eval", "--online", "--duration", "15"]
            + ["--json", str(out)],
            stdout=stdout_file,
            stderr=stderr_file,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
            start_new_session=True,  # its own process group: killed whole if it hangs
        )
    try:
        seconds = _wait_while_progressing(
            proc, [stdout_path, stderr_path, out.with_suffix(".mesh.log")]
        )
        left_behind = supervised_by(proc.pid)  # at its exit, before any clean-up here
    finally:
        kill_tree(proc.pid)  # nothing of a failed run stays behind
        proc.wait()
    record_property("seconds", round(seconds, 1))
    stdout, stderr = stdout_path.read_bytes(), stderr_path.read_bytes()
    text = stdout.decode() + stderr.decode()[-3000:]
    assert proc.returncode in (0, 1), text  # 1: ran, but the verdict is "disagrees"
    report = orjson.loads(out.read_bytes())
    on, off = report["online"], report["offline"]
    for name in ("mean_cm", "frames_scored"):
        record_property(f"online_{name}", on and on[name])
        record_property(f"offline_{name}", off and off[name])
    rt = report["real_time"]
    record_property("kept_real_time", rt["kept_real_time"])
    full = 0.9 * 15 * 30  # 30 Hz for 15 s, every one scored
    for side in (on, off):
        assert math.isfinite(side["mean_cm"]) and side["mean_cm"] > 0, text
        assert side["frames_scored"] > 0, text
    assert off["mean_cm"] < 6 and off["frames_scored"] >= full, text
    # registration is not a real-time task: the live registrar places every sensor well
    for sensor, err in on["registration"].items():
        assert err["rotation_error_deg"] < 1 and err["translation_error_cm"] < 3, (sensor, err)
    assert "| mean error (cm) |" in stdout.decode()
    if rt["kept_real_time"]:
        # the live mesh had the CPU it needed: it fuses as well as the cores do offline
        assert on["mean_cm"] < 6 and on["frames_scored"] >= full, text
        assert report["agrees"], text
        assert proc.returncode == 0, text
        assert "**agrees**" in stdout.decode() and "kept real time" in stdout.decode()
    else:
        # a machine too busy for the services (this suite beside another, say): the mesh
        # skipped, missed or dropped work, or its fuser read inputs that had not arrived yet
        # (extrapolated), counted, and the report says the comparison is void
        late = rt["read_ahead_beyond_offline_ms"] > MAX_EXTRA_READ_AHEAD_MS
        assert rt["frames_stale"] > 0 or rt["ticks_missed"] > 0 or rt["dropped"] or late, rt
        assert "fell behind real time" in stdout.decode(), text
    assert (
        report["seconds_to_registered"] > 0 and report["window_s"][1] - report["window_s"][0] == 15
    )
    assert not report["mesh"]["restarts"], report["mesh"]
    assert out.with_suffix(".mesh.log").is_file()
    # its own state dir: the test's (the default of the services it starts) stays untouched
    assert not (state_dir / "registration.json").exists()
    assert not left_behind, "services of the evaluation still running"
