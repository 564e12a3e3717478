"""The simulated rig with IR and depth images: props with markers carried by the people, stray
reflections, the facing sensors' emitters, and every sensor's images at its own frame times.

:class:`MarkerRigSim` runs a :class:`~fusionkit.sim.rig.RigSimulator` (the same people, clocks
and frame times as the skeleton simulation) and renders, for each sensor frame, what that
sensor's IR and depth cameras see (:mod:`fusionkit.sim.ir_images`). Truth is kept apart: the
props' poses and the markers' world positions at the rig's truth rate (120 Hz), and per frame
which markers each sensor could see; the images themselves are all a sensor reports.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from fusionkit.sim.ir_images import ImageParams, SensorImager, body_capsules
from fusionkit.sim.props import (
    PatchSpec,
    PropSpec,
    default_props,
    default_stray_spots,
    marker_positions,
    patch_positions,
    prop_poses,
)
from fusionkit.sim.rig import RigSimulator, RigSpec, SimChunk

__all__ = ["MarkerScene", "ImageFrame", "MarkerChunk", "MarkerRigSim", "default_scene"]


@dataclass(frozen=True)
class MarkerScene:
    """What reflects IR in the rig. stray_spots: (S, 4) static shiny spots, world position and
    diameter (m). emitter_diameter_m: a facing sensor's emitter seen as a bright disc (0: off).
    facing_deg: a sensor faces another when it points within this angle of it."""

    props: tuple[PropSpec, ...]
    stray_spots: np.ndarray
    patches: tuple[PatchSpec, ...] = ()
    emitter_diameter_m: float = 0.04
    facing_deg: float = 30.0
    image: ImageParams = field(default_factory=ImageParams)


def default_scene(n_people: int = 1, seed: int = 0) -> MarkerScene:
    """Three props (:func:`~fusionkit.sim.props.default_props`), six shiny spots and a
    reflective strip on the first person's right shin."""
    return MarkerScene(default_props(n_people), default_stray_spots(seed), (PatchSpec(),))


@dataclass(frozen=True)
class ImageFrame:
    """One sensor frame: seq, capture time on the node's clock (what the sensor stamps), true
    capture time, IR (424, 512) uint16 and depth (424, 512) uint16 mm.

    A lazy frame (``MarkerRigSim.step(..., lazy=True)``) has ``ir`` and ``depth`` None and
    renders them when :meth:`images` is first called: a live source renders only the frames it
    will send."""

    sensor_id: str
    seq: int
    t_capture_ns: int
    t_true_ns: int
    ir: np.ndarray | None
    depth: np.ndarray | None
    render: Callable[[], tuple[np.ndarray, np.ndarray]] | None = field(default=None, repr=False)

    def images(self) -> tuple[np.ndarray, np.ndarray]:
        """(ir, depth), rendered now if the frame is lazy (once; later calls reuse them)."""
        if self.ir is None or self.depth is None:
            assert self.render is not None
            ir, depth = self.render()
            object.__setattr__(self, "ir", ir)
            object.__setattr__(self, "depth", depth)
            object.__setattr__(self, "render", None)
        assert self.ir is not None and self.depth is not None
        return self.ir, self.depth


@dataclass
class MarkerChunk:
    """A span of simulated time with images.

    sim: the skeleton simulation's chunk (bodies, truth joints). truth_t_ns: (N,) truth times;
    markers_world: (N, M, 3) true marker centres; prop_rotation (N, B, 3, 3) / prop_position
    (N, B, 3): true prop poses (prop2world); marker_prop: (M,) which prop each marker is on;
    marker_diameter_m: (M,). frames: per sensor its image frames; markers_cam: per sensor
    (K, M, 3) true marker centres in its camera space at its frames; visible: per sensor
    (K, M) share of each marker's disc in view and uncovered. Truth, never a sensor's output.
    """

    sim: SimChunk
    truth_t_ns: np.ndarray
    markers_world: np.ndarray
    prop_rotation: np.ndarray
    prop_position: np.ndarray
    marker_prop: np.ndarray
    marker_diameter_m: np.ndarray
    frames: dict[str, list[ImageFrame]]
    markers_cam: dict[str, np.ndarray]
    visible: dict[str, np.ndarray]


class MarkerRigSim:
    """A :class:`RigSimulator` with images; ``step`` like it. Same seed, same images."""

    def __init__(self, spec: RigSpec, scene: MarkerScene | None = None, observe: bool = True):
        """observe: also the sensors' body frames (:class:`RigSimulator`)."""
        self.spec = spec
        self.scene = scene or default_scene(len(spec.people), spec.seed)
        self.rig = RigSimulator(spec, observe)
        self.torso = np.array([p.build.torso_radius_m for p in spec.people], float)
        self.imagers = [
            SensorImager(s.intrinsics, s.cam2world, self.scene.image, seed=spec.seed * 100 + i)
            for i, s in enumerate(spec.sensors)
        ]
        # static reflectors of each sensor (world): the shiny spots and facing emitters
        self.static = [self._static(i) for i in range(len(spec.sensors))]

    def _static(self, i: int) -> np.ndarray:
        """(R, 4) the static reflectors sensor i sees (world); raises its depth noise when a
        facing sensor's emitter is among them (IR interference)."""
        sc, me = self.scene, self.spec.sensors[i]
        out = [np.asarray(sc.stray_spots, float).reshape(-1, 4)]
        if sc.emitter_diameter_m > 0:
            for j, other in enumerate(self.spec.sensors):
                if j == i:
                    continue
                to_me = np.asarray(me.position) - np.asarray(other.position)
                fwd = other.cam2world.rotation[:, 2]
                cos = float(fwd @ to_me / np.linalg.norm(to_me))
                if cos >= np.cos(np.radians(sc.facing_deg)):
                    out.append(np.array([[*other.position, sc.emitter_diameter_m]]))
                    self.imagers[i].noise_gain = sc.image.interference_gain
        return np.concatenate(out)

    def walk(
        self, duration_s: float, step_s: float = 2.0, lazy: bool = False
    ) -> Iterator[tuple[MarkerChunk, float]]:
        """The next ``duration_s`` seconds in chunks of at most ``step_s`` (memory: a chunk
        holds every sensor's images): yields (chunk, seconds simulated so far)."""
        done = 0.0
        while done < duration_s - 1e-9:
            step = min(step_s, duration_s - done)
            chunk = self.step(step, lazy)
            done += step
            yield chunk, done

    def skip(self, duration_s: float) -> None:
        """Move the scene on unobserved (:meth:`RigSimulator.skip`; the props follow the
        people, so they are where they would be)."""
        self.rig.skip(duration_s)

    def step(self, duration_s: float, lazy: bool = False) -> MarkerChunk:
        """Simulate the next ``duration_s`` seconds, with every sensor's images.

        lazy: leave each frame's images to be rendered when asked for (``ImageFrame.images``);
        their ``visible`` rows are then NaN, and the render noise follows the order they are
        asked for (eager frames are rendered in order: same seed, same images)."""
        sc = self.scene
        chunk = self.rig.step(duration_s)
        R, t = prop_poses(sc.props, chunk.truth_positions)
        world, dia, owner = marker_positions(sc.props, R, t)
        frames: dict[str, list[ImageFrame]] = {}
        cams: dict[str, np.ndarray] = {}
        visible: dict[str, np.ndarray] = {}
        for i, s in enumerate(self.spec.sensors):
            sch = chunk.sensors[s.sensor_id]
            joints = sch.truth_world  # (K, P, 25, 3) at this sensor's capture times
            Rk, tk = prop_poses(sc.props, joints)
            mk, _, _ = marker_positions(sc.props, Rk, tk)  # (K, M, 3)
            patch = patch_positions(sc.patches, joints)  # (K, S, 4)
            w2c = self.imagers[i].world2cam
            cam = _to_cam(w2c, mk)
            cams[s.sensor_id] = cam
            vis = np.zeros(cam.shape[:2])
            out = []
            for k in range(len(sch.seq)):
                refl = np.concatenate(
                    [
                        np.column_stack([cam[k], dia]),
                        _with_size(_to_cam(w2c, patch[k, :, :3]), patch[k, :, 3]),
                        _with_size(_to_cam(w2c, self.static[i][:, :3]), self.static[i][:, 3]),
                    ]
                )
                seg, rad = body_capsules(joints[k], self.torso)
                seg_cam = _to_cam(w2c, seg.reshape(-1, 3)).reshape(seg.shape)
                head = (s.sensor_id, int(sch.seq[k]), int(sch.t_capture_ns[k]))
                if lazy:
                    vis[k] = np.nan
                    render = partial(_render_images, self.imagers[i], refl, seg_cam, rad)
                    out.append(ImageFrame(*head, int(sch.t_true_ns[k]), None, None, render))
                    continue
                ir, depth, v = self.imagers[i].render(refl, seg_cam, rad)
                vis[k] = v[: cam.shape[1]]
                out.append(ImageFrame(*head, int(sch.t_true_ns[k]), ir, depth))
            frames[s.sensor_id], visible[s.sensor_id] = out, vis
        return MarkerChunk(chunk, chunk.truth_t_ns, world, R, t, owner, dia, frames, cams, visible)


def _render_images(imager: SensorImager, refl, seg_cam, rad) -> tuple[np.ndarray, np.ndarray]:
    ir, depth, _ = imager.render(refl, seg_cam, rad)
    return ir, depth


def _to_cam(world2cam, points: np.ndarray) -> np.ndarray:
    """World points (..., 3) -> camera space: p_cam = R p_world + t of world2cam."""
    return points @ world2cam.rotation.T + world2cam.translation


def _with_size(points: np.ndarray, diameters: np.ndarray) -> np.ndarray:
    return np.column_stack([points.reshape(-1, 3), np.asarray(diameters).reshape(-1)])
