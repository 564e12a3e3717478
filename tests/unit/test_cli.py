"""The command line: sim report and simulate, end to end on short runs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fusionkit.cli import main
from fusionkit.formats.recording import read_recording
from fusionkit.sim.mocap import MocapPlayer, load_clip
from fusionkit.skeleton import JOINT_NAMES
from tests.integration.meshutil import free_port


def test_sim_report_writes_json_with_the_paper_figures_and_a_png(tmp_path, capsys):
    out = tmp_path / "new-folder" / "r.json"
    assert main(["sim", "report", "--json", str(out), "--duration", "40"]) == 0
    report = json.loads(out.read_text())
    assert set(report["per_joint_cm"]) == set(JOINT_NAMES)
    assert 0 < report["tracked_mean_cm"] < report["single_kinect_mean_cm"]
    assert report["right_wrist_cm"] > 2 * report["spine_cm"]
    png = out.with_suffix(".png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "single Kinect, mean joint error" in capsys.readouterr().out


def test_simulate_writes_a_recording_whose_frames_and_truth_read_back(tmp_path):
    out = tmp_path / "run.jsonl.gz"
    assert (
        main(
            [
                "simulate",
                "--out",
                str(out),
                "--duration",
                "3",
                "--sensors",
                "2",
                "--people",
                "2",
                "--seed",
                "7",
            ]
        )
        == 0
    )
    rec = read_recording(out)
    assert [s.sensor_id for s in rec.sensors] == ["kinect-0", "kinect-1"]
    for sid in ("kinect-0", "kinect-1"):
        frames = rec.frames(sid)
        assert 85 <= len(frames) <= 95  # 3 s at 30 fps
        assert [f.seq for f in frames] == list(range(frames[0].seq, frames[0].seq + len(frames)))
    assert 355 <= len(rec.truth) <= 361  # 120 Hz
    assert rec.truth[0].positions.shape == (2, 25, 3)
    assert set(rec.truth_extrinsics[0].sensors) == {"kinect-0", "kinect-1"}
    blind = read_recording(out, include_truth=False)
    assert len(blind.truth) == 0 and len(blind.truth_extrinsics) == 0


def test_simulate_refuses_a_bad_duration_with_a_message(capsys):
    with pytest.raises(SystemExit):
        main(["simulate", "--out", "x.jsonl", "--duration", "-1"])
    assert "must be positive" in capsys.readouterr().err


def test_mocap_player_plays_the_bundled_clip_without_jumps():
    """Forwards then backwards: consecutive frames at 240 Hz never move a joint > 5 cm."""
    clip = load_clip()
    player = MocapPlayer(clip, 240.0, xz=(0.5, -0.5), yaw=1.0)
    frames = np.concatenate([player.joints(1000) for _ in range(12)])  # > one full cycle
    step = np.linalg.norm(np.diff(frames, axis=0), axis=-1).max()
    assert step < 0.05
    assert frames[:, :, 1].min() > -0.05  # on the floor, not below it


def test_sub_that_hears_nothing_says_so_and_fails(capsys):
    """A real peer session on loopback (no multicast, nobody to hear): `fusionkit sub --count`
    that gets nothing exits 1 naming the key and the wait, not silently."""
    port = free_port()
    rc = main(
        ["sub", "fusionkit/nothing/here", "--count", "1", "--timeout", "0.5",
         "--listen", f"tcp/127.0.0.1:{port}", "--no-multicast"]
    )  # fmt: skip
    assert rc == 1
    assert "no message on fusionkit/nothing/here in 0.5 s" in capsys.readouterr().err
