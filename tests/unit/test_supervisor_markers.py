"""``fusionkit up`` (markers on by default): the processes the embedded default runs for
marker tracking, and the simulated props it defines as rigid bodies."""

import time

import numpy as np
import pytest

from fusionkit.markers.definitions import load_definitions, save_definitions
from fusionkit.markers.rigid import RigidBodyDefinition
from fusionkit.sim.props import default_props
from fusionkit.supervisor import IMAGES_NICE, define_simulated_props, embedded_default


def _arg(args: tuple[str, ...], flag: str) -> str:
    return args[args.index(flag) + 1]


def test_without_markers_no_images_are_rendered_and_no_marker_extract_runs():
    procs = {p.name: p for p in embedded_default(markers=False)}
    assert "marker-extract" not in procs and "kinect-images" not in procs
    assert "--images" not in procs["kinect-capture"].args
    # the scene still starts at a given moment: a restarted capture rejoins it
    start = int(_arg(procs["kinect-capture"].args, "--start-at"))
    assert 0 < start - time.time_ns() < 3e9


def test_with_markers_a_second_capture_of_the_same_rig_renders_the_images():
    assert {"marker-extract", "kinect-images"} <= {p.name for p in embedded_default()}
    procs = {p.name: p for p in embedded_default(sensors=3, seed=5, markers=True)}
    bodies, images = procs["kinect-capture"].args, procs["kinect-images"].args
    assert procs["kinect-images"].module == procs["kinect-capture"].module
    assert "marker-extract" in procs
    # the same rig at the same moments, in two instances of their own
    for flag in ("--sensors", "--seed", "--people", "--motion", "--start-at"):
        assert _arg(bodies, flag) == _arg(images, flag)
    assert _arg(bodies, "--instance") != _arg(images, "--instance")
    assert "--images" in images and "--no-bodies" in images and "--no-truth" in images
    assert "--images" not in bodies


@pytest.mark.parametrize("people", [1, 2])
def test_up_defines_the_simulated_props_once_and_never_replaces_a_users_file(tmp_path, people):
    path = tmp_path / "state" / "rigid_bodies.toml"
    names = define_simulated_props(path, people)
    props = default_props(people)
    assert names == [p.name for p in props]
    # a valid definitions file, as `fusionkit rigid define` writes it, the fuser's threshold
    loaded = load_definitions(path, 0.015)
    assert [b.name for b in loaded] == names
    for b, p in zip(loaded, props, strict=True):  # the props' layouts (up to where they sit)
        want = np.linalg.norm(np.array(p.markers)[:, None] - np.array(p.markers)[None], axis=-1)
        np.testing.assert_allclose(b.distances(), want, atol=1e-4)
    # the user's own definitions stay: nothing written, nothing replaced
    mine = RigidBodyDefinition.from_markers(
        "mine", [[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.17, 0.0]]
    )
    save_definitions(path, [mine])
    assert define_simulated_props(path, people) == []
    assert [b.name for b in load_definitions(path, 0.015)] == ["mine"]


def test_only_without_marker_extract_renders_no_images():
    procs = {p.name for p in embedded_default(only=["mesh-clock", "kinect-capture"], markers=True)}
    assert procs == {"mesh-clock", "kinect-capture"}
    only = ["kinect-capture", "marker-extract"]
    with_extract = {p.name for p in embedded_default(only=only, markers=True)}
    assert with_extract == {"kinect-capture", "kinect-images", "marker-extract"}


def test_the_images_yield_the_cpu_to_the_body_frames():
    """Where the machine cannot keep up with everything, the images thin out: the two image
    processes run IMAGES_NICE nicer than the rest of the mesh, and inside them the rendering
    and the extraction run on worker threads IMAGES_NICE nicer than their event loops."""
    procs = {p.name: p for p in embedded_default(markers=True)}
    nice = " ".join(("--worker-nice", str(IMAGES_NICE)))
    for name, proc in procs.items():
        if name in ("kinect-images", "marker-extract"):
            assert proc.nice == IMAGES_NICE > 0 and nice in " ".join(proc.args), name
        else:
            assert proc.nice == 0 and "--worker-nice" not in proc.args, name


def test_up_names_the_images_niceness_it_defaults_to(capsys):
    from fusionkit.cli import main

    with pytest.raises(SystemExit):
        main(["up", "--help"])
    assert f"({IMAGES_NICE}: on a loaded machine" in " ".join(capsys.readouterr().out.split())
    with pytest.raises(ValueError, match="images_nice: must be 0..19"):
        embedded_default(markers=True, images_nice=20)
