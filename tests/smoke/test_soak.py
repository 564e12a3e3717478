"""The soak's quick run (issue 17: "a 2-minute --quick in CI"): ``fusionkit up`` with 3 people
for 2 minutes, every service's resident memory read every 5 s; none grows more than 50 MB
after the first minute, none dies, and Ctrl-C ends ``up`` with exit 0. The 30-minute run and
its figures: ``python bench/bench_soak.py`` (docs/reliability.md). Marked ``alone``: memory
and timing of a whole mesh, not shared with the suite's load."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.alone]


def test_two_minutes_of_fusionkit_up_keep_every_services_memory_bounded(tmp_path):
    out = tmp_path / "soak.json"
    cmd = [sys.executable, str(ROOT / "bench" / "bench_soak.py"), "--quick", "--json", str(out)]
    cmd += ["--png", str(tmp_path / "soak.png")]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    said = f"exit {run.returncode}\n{run.stdout}\n{run.stderr[-3000:]}"
    res = json.loads(out.read_text())
    print(run.stdout)
    # every service of the embedded default was read, none died, Ctrl-C ended it cleanly
    assert {"kinect-capture", "registrar", "fuser", "error-predict", "exporter"} <= set(
        res["services"]
    ), said
    assert not res["died"] and res["ctrl_c_exit"] == 0, said
    for name, s in res["services"].items():
        assert s["growth_mb"] <= res["limit_mb"], (name, s, said)
    assert run.returncode == 0, said
