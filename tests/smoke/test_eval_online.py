"""``fusionkit eval --online``: the live mesh (its own free loopback port and a fresh state dir)
scored after registration agrees with the same run offline, and leaves no process behind."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import orjson
import pytest

from fusionkit.mesh.service import SUPERVISOR_PID_ENV

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def _children_of(pid: int) -> list[int]:
    """Processes (of this user) started by the supervisor ``pid``: their environment names it."""
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            env = (d / "environ").read_bytes().split(b"\0")
        except OSError:
            continue
        if f"{SUPERVISOR_PID_ENV}={pid}".encode() in env:
            found.append(int(d.name))
    return found


def test_eval_online_agrees_with_the_offline_run(tmp_path, state_dir, record_property):
    out = tmp_path / "online.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "fusionkit.cli", "eval", "--online", "--duration", "15"]
        + ["--json", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        stdout, stderr = proc.communicate(timeout=150)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    text = stdout.decode() + stderr.decode()[-3000:]
    assert proc.returncode in (0, 1), text  # 1: ran, but the verdict is "disagrees"
    report = orjson.loads(out.read_bytes())
    on, off = report["online"], report["offline"]
    for name in ("mean_cm", "frames_scored"):
        record_property(f"online_{name}", on and on[name])
        record_property(f"offline_{name}", off and off[name])
    for side in (on, off):
        assert math.isfinite(side["mean_cm"]) and 0 < side["mean_cm"] < 6, text
        assert side["frames_scored"] >= 0.9 * 15 * 30, text  # 30 Hz for 15 s, every one scored
    assert report["agrees"], text
    assert proc.returncode == 0, text
    assert "| mean error (cm) |" in stdout.decode() and "**agrees**" in stdout.decode()
    assert (
        report["seconds_to_registered"] > 0 and report["window_s"][1] - report["window_s"][0] == 15
    )
    assert not report["mesh"]["restarts"], report["mesh"]
    assert out.with_suffix(".mesh.log").is_file()
    # its own state dir: the test's (the default of the services it starts) stays untouched
    assert not (state_dir / "registration.json").exists()
    assert not _children_of(proc.pid), "services of the evaluation still running"
