"""The simulated IR and depth images: geometry, the physical causes, determinism, truth apart."""

import numpy as np
import pytest

from fusionkit.markers.extract import extract_blobs
from fusionkit.sim.ir_images import IR_SATURATION, SensorImager, pixel_rays, project_points
from fusionkit.sim.marker_rig import MarkerRigSim
from fusionkit.sim.rig import default_rig


@pytest.fixture(scope="module")
def chunks():
    spec = default_rig(2, 1, seed=4)
    a, b = MarkerRigSim(spec), MarkerRigSim(spec)
    return spec, a, a.step(0.4), b.step(0.4)


def test_frames_come_at_each_sensors_rate_with_13_bit_ir_and_mm_depth(chunks):
    spec, sim, chunk, _ = chunks
    for s in spec.sensors:
        frames = chunk.frames[s.sensor_id]
        assert 11 <= len(frames) <= 13  # 30 fps over 0.4 s
        for f in frames:
            assert f.ir.shape == f.depth.shape == (424, 512)
            assert f.ir.dtype == f.depth.dtype == np.uint16
            assert f.ir.max() <= IR_SATURATION
        seqs = [f.seq for f in frames]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))


def test_the_same_seed_renders_the_same_images(chunks):
    spec, _, a, b = chunks
    sid = spec.sensors[0].sensor_id
    for fa, fb in zip(a.frames[sid], b.frames[sid], strict=True):
        assert np.array_equal(fa.ir, fb.ir) and np.array_equal(fa.depth, fb.depth)


def test_truth_is_kept_apart_and_consistent_with_the_images(chunks):
    spec, sim, chunk, _ = chunks
    n_markers = sum(len(p.markers) for p in sim.scene.props)
    assert chunk.markers_world.shape == (len(chunk.truth_t_ns), n_markers, 3)
    assert chunk.prop_rotation.shape == (len(chunk.truth_t_ns), len(sim.scene.props), 3, 3)
    # the true markers a sensor sees well light its IR image where they project
    s = spec.sensors[0]
    cam, vis = chunk.markers_cam[s.sensor_id], chunk.visible[s.sensor_id]
    k = int(np.argmax((vis > 0.9).sum(axis=1)))
    seen = np.flatnonzero(vis[k] > 0.9)
    assert len(seen) > 0
    uv = np.round(project_points(s.intrinsics, cam[k, seen])).astype(int)
    ir = chunk.frames[s.sensor_id][k].ir
    assert (ir[uv[:, 1], uv[:, 0]] > IR_SATURATION // 2).all()


def test_the_rooms_depth_follows_its_geometry():
    sensor = default_rig(4, 1).sensors[0]
    im = SensorImager(sensor.intrinsics, sensor.cam2world)
    rays = pixel_rays(sensor.intrinsics)
    # the bottom row looks down at the floor (y = 0): depth = z-distance of the ray's hit
    R, o = sensor.cam2world.rotation, sensor.cam2world.translation
    for u in (100, 256, 400):
        d = R @ rays[423, u]
        t = -o[1] / d[1]
        assert im.background_depth[423, u] == pytest.approx(t * rays[423, u, 2] * 1000, abs=1)


def test_blobs_shrink_with_distance_and_saturate_with_no_depth_on_them():
    sensor = default_rig(4, 1).sensors[0]
    im = SensorImager(sensor.intrinsics, sensor.cam2world, seed=1)
    areas = []
    for z in (1.0, 2.0, 4.0):
        ir, depth, _ = im.render(np.array([[0.0, 0.0, z, 0.02]]))
        blobs = extract_blobs(ir)
        assert len(blobs) == 1
        areas.append(int(blobs.area[0]))
        u, v = np.round(blobs.uv[0]).astype(int)
        assert ir[v, u] == IR_SATURATION and depth[v, u] == 0
    assert areas[0] > areas[1] > areas[2]


def test_a_facing_sensor_is_a_static_bright_spot_and_raises_the_depth_noise():
    spec = default_rig(4, 1, seed=0)
    sim = MarkerRigSim(spec)
    # on the default circle every sensor faces the one opposite it
    for i in range(4):
        assert len(sim.static[i]) == len(sim.scene.stray_spots) + 1
        assert sim.imagers[i].noise_gain > 1.0


def test_lazy_frames_render_when_asked_and_only_then():
    spec = default_rig(1, 1, seed=6)
    eager, lazy = MarkerRigSim(spec), MarkerRigSim(spec)
    e, z = eager.step(0.2), lazy.step(0.2, lazy=True)
    sid = spec.sensors[0].sensor_id
    assert all(f.ir is None and f.depth is None for f in z.frames[sid])
    assert np.isnan(z.visible[sid]).all()
    assert np.array_equal(z.markers_cam[sid], e.markers_cam[sid])  # the same truth
    # asked in order, they are the eager frames (the same render noise, drawn in order)
    for fe, fz in zip(e.frames[sid], z.frames[sid], strict=True):
        ir, depth = fz.images()
        assert np.array_equal(ir, fe.ir) and np.array_equal(depth, fe.depth)
        assert fz.images()[0] is ir  # rendered once


def test_a_walk_is_its_steps_in_chunks_of_at_most_the_step():
    spec = default_rig(1, 1, seed=6)
    walked, stepped = MarkerRigSim(spec), MarkerRigSim(spec)
    chunks = list(walked.walk(0.5, step_s=0.2, lazy=True))
    assert [round(done, 9) for _, done in chunks] == [0.2, 0.4, 0.5]
    t = np.concatenate([c.truth_t_ns for c, _ in chunks])
    assert np.all(np.diff(t) > 0)  # one run of time, no chunk repeated or skipped
    for (c, _), s in zip(chunks, (0.2, 0.2, 0.1), strict=True):
        assert np.array_equal(c.markers_world, stepped.step(s, lazy=True).markers_world)
