"""The offline path with no Python of the user's (issue 15): NTU RGB+D files of a simulated
3-camera take (written here in the data set's layout, so the truth is known) imported as one
recording, registered, and fused: ``fusionkit import ntu``, ``fusionkit register``,
``fusionkit fuse``. And the errors a user meets on the way, each naming what is wrong.

The issue's target is every camera within 2 degrees and 3 cm on a 2-3 s take. A 3 s take
holds about 270 samples per pair, under the registrar's 300 before a first solve, which
``register`` says and ``--min-samples`` lowers; what it then reaches (converging: 3 s of one
person is too little pose diversity for "registered") is asserted as a plausible registration
(3 degrees, 8 cm: a wrong one is tens of degrees off), and the figures are printed (``-s``;
docs/recording-format.md records them)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fusionkit.cli import main
from fusionkit.export.capture_json import read_capture
from fusionkit.formats.ntu import read_ntu_skeleton
from fusionkit.formats.recording_reader import read_recording
from fusionkit.geometry import quat_to_matrix

pytestmark = pytest.mark.integration

#: A seed no other test simulates.
SEED = 23
TAKE = "S001P001R001A001"


@pytest.fixture(scope="module")
def take(tmp_path_factory):
    """A simulated 3 s take (3 cameras, one person), its recording with the truth, and its
    three .skeleton files (``fusionkit simulate --ntu``)."""
    d = tmp_path_factory.mktemp("ntu")
    sim = d / "sim.jsonl.gz"
    argv = ["simulate", "--sensors", "3", "--people", "1", "--duration", "3", "--seed"]
    assert main([*argv, str(SEED), "--out", str(sim), "--ntu", str(d / "ntu")]) == 0
    files = sorted((d / "ntu").glob("*.skeleton"))
    assert [f.name for f in files] == [f"S001C00{k}P001R001A001.skeleton" for k in (1, 2, 3)]
    return d, read_recording(sim), files


def _true_sensor2main(rec, sensor: str) -> tuple[np.ndarray, np.ndarray]:
    """The simulator's sensor -> main (kinect-0) camera transform: R (3, 3), t (3,) m."""
    truth = rec.truth_extrinsics[0].sensors
    main, cam = truth["kinect-0"].cam2world, truth[sensor].cam2world
    return main.rotation.T @ cam.rotation, main.rotation.T @ (cam.translation - main.translation)


def test_import_register_and_fuse_a_take_with_no_python(take, capsys):
    d, sim, files = take
    rec_path = d / "take.jsonl.gz"
    assert main(["import", "ntu", *map(str, files), "--out", str(rec_path)]) == 0
    said = capsys.readouterr().out
    assert TAKE in said and "kinect-2" in said
    rec = read_recording(rec_path)
    # C001..C003 -> kinect-0..2; frame i of each camera at i / 30 s, the files' bodies as read
    assert [s.sensor_id for s in rec.sensors] == ["kinect-0", "kinect-1", "kinect-2"]
    assert rec.meta["take"] == TAKE and not rec.truth_extrinsics  # nothing of the truth
    for i, path in enumerate(files):
        frames = rec.frames(f"kinect-{i}")
        from_file = read_ntu_skeleton(path, f"kinect-{i}")
        assert len(frames) == len(from_file)
        assert [f.t_capture_ns for f in frames] == [round(k * 1e9 / 30) for k in range(len(frames))]
        assert [len(f.bodies) for f in frames] == [len(f.bodies) for f in from_file]

    report_path, state = d / "registration.json", d / "registration-state.json"
    argv = ["register", str(rec_path), "--json", str(report_path)]
    assert main(argv) == 0
    report = json.loads(report_path.read_text())
    for s in ("kinect-1", "kinect-2"):  # too few samples for a first solve, and it says so
        e = report["sensors"][s]
        assert e["status"] == "unregistered" and "--min-samples" in e["reason"], e
    argv += ["--min-samples", "150", "--save", str(state)]
    assert main(argv) == 0
    report = json.loads(report_path.read_text())
    assert report["main_sensor"] == "kinect-0"
    figures = {}
    for s in ("kinect-1", "kinect-2"):
        e = report["sensors"][s]
        assert {"status", "quaternion", "translation_m", "rms_cm", "samples"} <= set(e)
        assert e["status"] != "unregistered", e
        assert ("reason" in e) == (e["status"] != "registered")
        R_true, t_true = _true_sensor2main(sim, s)
        R = quat_to_matrix(e["quaternion"])
        deg = np.degrees(np.arccos(np.clip((np.trace(R_true.T @ R) - 1) / 2, -1, 1)))
        cm = 100 * np.linalg.norm(np.array(e["translation_m"]) - t_true)
        figures[s] = (e["status"], round(float(deg), 2), round(float(cm), 2), e["samples"])
        assert deg < 3.0 and cm < 8.0, figures
    print("\nregistration of the 3 s take (status, degrees, cm, samples):", figures)

    fused = d / "fused.jsonl.gz"
    argv = ["fuse", str(rec_path), "--out", str(fused), "--registration", str(state)]
    assert main(argv) == 0
    cap = read_capture(fused)
    with_users = [f for f in cap.frames if f["users"]]
    assert len(cap.frames) == pytest.approx(90, abs=3)
    assert len(with_users) >= 0.8 * len(cap.frames)  # the person is in view nearly throughout
    assert {len(f["users"]) for f in with_users} == {1}  # exactly one user, every frame
    assert all(f["registered"] for f in cap.frames)  # placed by the file from the first frame
    assert {s for f in with_users for u in f["users"] for s in u["sensors"]} == {
        "kinect-0", "kinect-1", "kinect-2"
    }  # fmt: skip


def test_the_offline_commands_name_what_is_wrong(take, tmp_path, capsys):
    d, _sim, files = take
    bad_name = tmp_path / "camera1.skeleton"
    bad_name.write_text(files[0].read_text())
    assert main(["import", "ntu", str(bad_name), "--out", str(tmp_path / "r.jsonl")]) == 2
    assert "camera1.skeleton" in capsys.readouterr().err
    # one camera twice for a take
    twin = tmp_path / "x" / files[0].name
    twin.parent.mkdir()
    twin.write_text(files[0].read_text())
    assert main(["import", "ntu", str(files[0]), str(twin), "--out", str(tmp_path)]) == 2
    assert f"camera 1 of take {TAKE}" in capsys.readouterr().err
    # a truncated file: its name and line
    cut = tmp_path / "S002C001P001R001A001.skeleton"
    cut.write_text("\n".join(files[0].read_text().split("\n")[:100]))
    assert main(["import", "ntu", str(cut), "--out", str(tmp_path / "cut.jsonl")]) == 1
    err = capsys.readouterr().err
    assert cut.name in err and "line" in err
    assert not (tmp_path / "cut.jsonl").exists()  # nothing half-written
    # two takes into one file
    other = tmp_path / "S001C002P001R001A002.skeleton"
    other.write_text(files[1].read_text())
    argv = ["import", "ntu", str(files[0]), str(other), "--out", str(tmp_path / "two.jsonl")]
    assert main(argv) == 2
    assert "2 takes" in capsys.readouterr().err
    # fusing with a registration file that is not there, or is not one
    missing = tmp_path / "none.json"
    out = tmp_path / "f.jsonl"
    argv = ["fuse", str(files[0]), "--out", str(out), "--registration", str(missing)]
    assert main(argv) == 2
    assert "none.json" in capsys.readouterr().err
    junk = tmp_path / "junk.json"
    junk.write_text("{not json")
    argv = ["fuse", str(d / "sim.jsonl.gz"), "--out", str(out), "--registration", str(junk)]
    assert main(argv) == 2
    assert "junk.json" in capsys.readouterr().err
    assert not out.exists()
