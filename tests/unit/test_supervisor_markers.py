"""``fusionkit up --markers``: the processes the embedded default runs for marker tracking."""

from fusionkit.supervisor import embedded_default


def _arg(args: tuple[str, ...], flag: str) -> str:
    return args[args.index(flag) + 1]


def test_without_markers_no_images_are_rendered_and_no_marker_extract_runs():
    procs = {p.name: p for p in embedded_default()}
    assert "marker-extract" not in procs and "kinect-images" not in procs
    assert "--images" not in procs["kinect-capture"].args
    assert "--start-at" not in procs["kinect-capture"].args


def test_with_markers_a_second_capture_of_the_same_rig_renders_the_images():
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
