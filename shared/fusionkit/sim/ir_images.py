"""Simulated Kinect v2 IR and depth images: 512 x 424, IR in 13 bits, depth in millimetres.

Each sensor sees a static room (floor, four walls, ceiling) through its real intrinsics and lens
distortion (one ray per pixel, from ``cv2.undistortPoints``); the room's IR and depth images
are rendered once. Every frame copies them and draws only what changes, in a small window
around each reflector (a marker, a shiny spot, a patch sphere, a facing sensor's emitter):

* **the blob**: pixel coverage of the sphere's disc (an anti-aliased edge one pixel wide),
  times a retro-reflective return falling with the square of the distance and the lens's
  vignetting; it saturates at 8191, so a marker's blob has a hard core and partial edge pixels
  (its size in pixels follows from its diameter and distance);
* **partial occlusion**: each pixel's ray against the people's body volumes (capsules along
  their bones) nearer than the marker; covered pixels lose the marker and see the body's depth,
  which shifts the blob's centroid and puts wrong depths into its corona;
* **the depth on the marker is invalid** (0) where the return overwhelms the ToF pixel (over
  ``invalid_above``, the halo included);
* **the corona**: a ring (``corona_px`` wide) of valid depth around that at the depth of the
  marker's front, with the Kinect's depth noise (growing with distance and towards the image
  edge), a few multipath outliers, and beyond it a ring of **flying pixels** mixing the
  corona's depth with the room's;
* **IR interference**: a facing sensor's emitter is a bright static blob, and its light raises
  the depth noise of the sensor it faces;
* **the field-of-view edge**: stronger distortion and vignetting; a blob cut by the border.

The room's own pixels carry no fresh noise per frame (a static background, rendered once);
people appear only as occluders and as carriers of reflective patches, not as IR or depth
surfaces of their own. Pixel convention (the Kinect SDK's mirrored view): a camera-space point
(X left, Y up, Z forward, m) is the OpenCV point (X, -Y, Z), i.e. u grows with X, v with -Y.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from fusionkit.frames import Intrinsics
from fusionkit.geometry import RigidTransform

__all__ = [
    "IR_SATURATION",
    "ImageParams",
    "SensorImager",
    "body_capsules",
    "project_points",
    "pixel_rays",
    "camera_to_cv",
]

#: The Kinect v2 IR image's 13 bits of dynamic range.
IR_SATURATION = 8191


@dataclass(frozen=True)
class ImageParams:
    """The image simulator's physics (defaults: docs/simulator.md, "IR and depth images").

    return_at_1m: IR counts of a fully covered marker pixel at 1 m (retro-reflective: several
    times saturation, so partial pixels saturate too). invalid_above: a pixel whose marker
    return exceeds this many counts has no valid depth. corona_px / flying_px: widths (px) of
    the valid ring and of the flying-pixel ring beyond it; flying_share: share of the latter's
    pixels that mix depths. halo_share / halo_px: the lens's scatter around a blob (a share of
    the return, decaying by e every halo_px pixels), which gives the saturated blob a graded
    edge. depth_sigma_mm: depth noise at 1 m on the optical axis; it grows by
    ``(1 + far_gain (z - 1)^2) (1 + edge_gain r^2)`` (z m, r the normalised image radius).
    multipath_share: corona pixels pushed 20-80 mm away. interference_gain: depth noise factor
    while a facing sensor's emitter is in view. room_half_m / room_height_m: the room.
    """

    return_at_1m: float = 30.0 * IR_SATURATION
    invalid_above: float = 0.6 * IR_SATURATION
    corona_px: float = 3.0
    flying_px: float = 1.0
    flying_share: float = 0.6
    depth_sigma_mm: float = 1.2
    far_gain: float = 0.25
    edge_gain: float = 1.0
    multipath_share: float = 0.04
    interference_gain: float = 1.3
    ir_noise: float = 0.01
    halo_share: float = 0.05
    halo_px: float = 1.5
    room_half_m: float = 5.0
    room_height_m: float = 3.0
    max_depth_mm: int = 8000


def camera_to_cv(points: np.ndarray) -> np.ndarray:
    """Kinect camera space (X left, Y up, Z forward) -> the OpenCV point of the mirrored
    image (X, -Y, Z); (..., 3) -> (..., 3). Its own inverse."""
    out = np.array(points, dtype=np.float64, copy=True)
    out[..., 1] *= -1.0
    return out


def project_points(intr: Intrinsics, points: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of camera-space points (N, 3) m, with the lens distortion."""
    if len(points) == 0:
        return np.zeros((0, 2))
    uv, _ = cv2.projectPoints(
        camera_to_cv(points).reshape(-1, 1, 3),
        np.zeros(3),
        np.zeros(3),
        intr.camera_matrix(),
        np.asarray(intr.dist, float),
    )
    return uv.reshape(-1, 2)


def pixel_rays(intr: Intrinsics) -> np.ndarray:
    """(H, W, 3) float64 unit rays in camera space through every pixel centre."""
    v, u = np.mgrid[0 : intr.height, 0 : intr.width].astype(np.float64)
    pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    xy = cv2.undistortPoints(pts, intr.camera_matrix(), np.asarray(intr.dist, float)).reshape(-1, 2)
    rays = camera_to_cv(np.column_stack([xy, np.ones(len(xy))]))
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    return rays.reshape(intr.height, intr.width, 3)


#: Body volumes: (from joint, to joint, radius m); the torso's radius comes from the build.
_CAPSULES = (
    (0, 20, None),  # SpineBase -> SpineShoulder (torso)
    (20, 3, 0.09),  # SpineShoulder -> Head
    (4, 5, 0.05),  # ShoulderLeft -> ElbowLeft
    (5, 6, 0.04),  # ElbowLeft -> WristLeft
    (6, 21, 0.035),  # WristLeft -> HandTipLeft
    (8, 9, 0.05),
    (9, 10, 0.04),
    (10, 23, 0.035),
    (12, 13, 0.07),  # HipLeft -> KneeLeft
    (13, 14, 0.05),  # KneeLeft -> AnkleLeft
    (16, 17, 0.07),
    (17, 18, 0.05),
)


def body_capsules(joints: np.ndarray, torso_radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """People's body volumes: joints (P, 25, 3) and torso radii (P,) -> segments (C, 2, 3) and
    radii (C,), in the joints' frame."""
    seg, rad = [], []
    for p in range(joints.shape[0]):
        for a, b, r in _CAPSULES:
            seg.append((joints[p, a], joints[p, b]))
            rad.append(torso_radii[p] if r is None else r)
    if not seg:
        return np.zeros((0, 2, 3)), np.zeros(0)
    return np.asarray(seg, float), np.asarray(rad, float)


def _ray_segment(rays: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest approach of rays from the origin (N, 3, unit) to segments a-b (N, 3) each: the
    distance (N,) and the ray parameter (range, m) there (N,)."""
    e = b - a
    be = np.einsum("ij,ij->i", rays, e)
    ee = np.einsum("ij,ij->i", e, e)
    da = np.einsum("ij,ij->i", rays, a)
    ea = np.einsum("ij,ij->i", e, a)
    # minimise |t d - a - s e|^2 over the line t and the segment s in [0, 1]
    den = np.maximum(ee - be * be, 1e-12)
    s = np.clip((da * be - ea) / den, 0.0, 1.0)
    q = a + s[:, None] * e
    t = np.maximum(np.einsum("ij,ij->i", rays, q), 0.0)
    gap = t[:, None] * rays - q
    return np.sqrt(np.einsum("ij,ij->i", gap, gap)), t


class SensorImager:
    """One sensor's IR/depth renderer: the static room once, then reflectors per frame.

    intr: the sensor's intrinsics (512 x 424, distortion). cam2world: its true pose.
    """

    def __init__(
        self,
        intr: Intrinsics,
        cam2world: RigidTransform,
        params: ImageParams | None = None,
        seed: int = 0,
    ):
        self.intr, self.p = intr, params or ImageParams()
        self.cam2world, self.world2cam = cam2world, cam2world.inverse()
        self.rays = pixel_rays(intr)
        self.pixel_rad = 1.0 / intr.fx  # angular size of a pixel (rad), near the axis
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 11]))
        h, w = intr.height, intr.width
        v, u = np.mgrid[0:h, 0:w]
        # normalised radius from the image centre, 1 at the corners (noise, vignetting)
        self._r2 = (((u - intr.cx) / (w / 2)) ** 2 + ((v - intr.cy) / (h / 2)) ** 2) / 2.0
        self.background_ir, self.background_depth = self._room()
        self.noise_gain = 1.0  # raised by a facing sensor's emitter (interference)

    def _room(self) -> tuple[np.ndarray, np.ndarray]:
        """The room's IR (uint16) and depth (uint16 mm) images, by one ray cast per pixel."""
        p = self.p
        R, o = self.cam2world.rotation, self.cam2world.translation
        d = self.rays.reshape(-1, 3) @ R.T  # world directions
        best = np.full(len(d), np.inf)
        albedo = np.zeros(len(d))
        cos_in = np.zeros(len(d))
        planes = [  # (axis, coordinate, albedo)
            (1, 0.0, 0.30),
            (1, p.room_height_m, 0.55),
            (0, p.room_half_m, 0.5),
            (0, -p.room_half_m, 0.5),
            (2, p.room_half_m, 0.45),
            (2, -p.room_half_m, 0.45),
        ]
        with np.errstate(divide="ignore", invalid="ignore"):
            for axis, c, alb in planes:
                t = (c - o[axis]) / d[:, axis]
                hit = (t > 0) & (t < best)
                best = np.where(hit, t, best)
                albedo = np.where(hit, alb, albedo)
                cos_in = np.where(hit, np.abs(d[:, axis]), cos_in)
        z = best * self.rays.reshape(-1, 3)[:, 2]  # z-depth (m) = range * ray z
        depth = np.where(np.isfinite(z) & (z * 1000 < p.max_depth_mm), z * 1000, 0.0)
        # IR: the emitter's light on a diffuse surface, falling with distance squared
        ir = 6000.0 * albedo * cos_in / np.maximum(best, 0.3) ** 2
        ir = ir * (1.0 + 0.05 * self.rng.standard_normal(len(ir)))  # fixed texture
        h, w = self.intr.height, self.intr.width
        ir_img = np.clip(ir, 0, IR_SATURATION).astype(np.uint16).reshape(h, w)
        return ir_img, np.round(depth).astype(np.uint16).reshape(h, w)

    def depth_sigma_m(self, z_m: np.ndarray, r2: np.ndarray) -> np.ndarray:
        """Kinect depth noise (m, 1 sigma) at z-depth z_m and normalised image radius^2 r2."""
        p = self.p
        far = 1.0 + p.far_gain * (np.asarray(z_m) - 1.0) ** 2
        return p.depth_sigma_mm * 1e-3 * far * (1.0 + p.edge_gain * r2) * self.noise_gain

    def render(
        self,
        reflectors: np.ndarray,
        capsules: np.ndarray | None = None,
        capsule_radii: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One frame: IR (424, 512) uint16, depth (424, 512) uint16 mm, visibility (R,).

        reflectors: (R, 4) centre (camera space, m) and diameter (m). capsules: (C, 2, 3)
        body segments in camera space with radii (C,) m. visibility: the share of each
        reflector's disc that is in the image and not covered (0 for one behind the camera).

        All reflectors are drawn in one vectorised pass over the pixels of their windows (the
        room's pixels elsewhere are the background's, copied).
        """
        ir = self.background_ir.copy()
        depth = self.background_depth.copy()
        vis = np.zeros(len(reflectors))
        win = self._windows(np.asarray(reflectors, float))
        if win is None:
            return ir, depth, vis
        self._draw_all(ir, depth, vis, win, capsules, capsule_radii)
        return ir, depth, vis

    def _windows(self, refl: np.ndarray):
        """The pixels (flat indices) of every visible reflector's window, far to near, with
        the reflector each belongs to; None if no reflector is in view."""
        p, h, w = self.p, self.intr.height, self.intr.width
        c = refl[:, :3]
        dist = np.linalg.norm(c, axis=1)
        r = refl[:, 3] / 2
        ok = (c[:, 2] > 0.3) & (dist > r)
        if not ok.any():
            return None
        uv = np.full((len(c), 2), -1e9)
        uv[ok] = project_points(self.intr, c[ok])
        alpha = np.arcsin(np.clip(r / np.maximum(dist, 1e-9), 0, 1))  # angular radii
        gain = p.return_at_1m / np.maximum(dist, 0.1) ** 2
        bloom = p.halo_px * np.log(np.maximum(gain * p.halo_share / p.invalid_above, 1.0))
        reach = alpha / self.pixel_rad + bloom + p.corona_px + p.flying_px + 2
        half = np.ceil(reach).astype(int)
        idx, owner = [], []
        for i in np.argsort(-dist):  # far to near: a nearer reflector's depth is written last
            if not ok[i]:
                continue
            u0, v0 = int(round(uv[i, 0])), int(round(uv[i, 1]))
            x0, x1 = max(u0 - half[i], 0), min(u0 + half[i] + 1, w)
            y0, y1 = max(v0 - half[i], 0), min(v0 + half[i] + 1, h)
            if x0 >= x1 or y0 >= y1:
                continue
            idx.append((np.arange(y0, y1)[:, None] * w + np.arange(x0, x1)[None, :]).ravel())
            owner.append(np.full(idx[-1].size, i))
        if not idx:
            return None
        return np.concatenate(idx), np.concatenate(owner), c, dist, r, alpha

    def _draw_all(self, ir, depth, vis, win, caps, crad) -> None:
        p = self.p
        idx, own, c, dist, r, alpha = win
        n = len(idx)
        rays = self.rays.reshape(-1, 3)[idx]
        ch = c[own] / dist[own, None]
        # angle between each pixel's ray and its reflector's centre: the chord (small angles)
        diff = rays - ch
        theta = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        # signed distance of each pixel centre to the disc's edge, in pixels (< 0 inside)
        edge_px = (theta - alpha[own]) / self.pixel_rad
        cover = np.minimum(np.maximum(0.5 - edge_px, 0.0), 1.0)
        occ, occ_range = self._occlusion(rays, own, c, dist, r, caps, crad)
        seen = cover * (1.0 - occ)
        full = np.pi * (alpha / self.pixel_rad) ** 2
        vis[:] = np.minimum(np.bincount(own, seen, len(vis)) / np.maximum(full, 1e-9), 1.0)
        u01 = self.rng.random((4, n))
        noise = self.rng.standard_normal((2, n))
        # retro-reflective return: inverse square with distance, cos^4 vignetting
        gain = p.return_at_1m / dist**2 * (c[:, 2] / dist) ** 4
        # the lens's scatter around the bright disc: a halo decaying by e every halo_px pixels
        halo = p.halo_share * np.exp(-np.maximum(edge_px, 0.0) / p.halo_px) * (1.0 - occ)
        ret = gain[own] * (seen + halo) * (1.0 + p.ir_noise * noise[1])
        flat_ir = ir.reshape(-1)
        bg = flat_ir[idx].astype(np.float64)
        # overlapping windows: the brightest return wins (every value is >= the background)
        lit = np.minimum(bg + np.maximum(ret, 0.0), IR_SATURATION).astype(np.uint16)
        np.maximum.at(flat_ir, idx, lit)

        flat_d = depth.reshape(-1)
        d_bg = flat_d[idx].astype(np.float64)
        r2 = self._r2.reshape(-1)[idx]
        clear = occ < 0.5
        # no valid depth where the return overwhelms the ToF pixel: out to edge_inv pixels
        # past the disc's edge, where the halo falls below invalid_above
        halo_peak = gain * p.halo_share
        edge_inv = np.where(
            halo_peak > p.invalid_above,
            p.halo_px * np.log(np.maximum(halo_peak, 1e-9) / p.invalid_above),
            0.5 - p.invalid_above / np.maximum(gain, 1e-9),
        )[own]
        # the corona: valid depth at the marker's front surface (range dist - r along each ray)
        z_front = (dist - r)[own] * rays[:, 2]
        z = z_front + self.depth_sigma_m(z_front, r2) * noise[0]
        z = z + (u01[0] < p.multipath_share) * (0.02 + 0.06 * u01[1])  # multipath outliers
        beyond = edge_px - edge_inv  # pixels past the invalid region's edge
        ring = (beyond > 0) & (beyond <= p.corona_px) & clear
        # flying pixels: a mix of the corona's depth and the room's beyond the ring
        fly = (
            (beyond > p.corona_px)
            & (beyond <= p.corona_px + p.flying_px)
            & (u01[2] < p.flying_share)
            & clear
            & (d_bg > 0)
        )
        d = np.where(ring, z * 1000.0, u01[3] * z_front * 1000.0 + (1 - u01[3]) * d_bg)
        body = ~clear  # an occluding body: its own depth, with noise
        zb = np.where(body, occ_range, 0.0) * rays[:, 2]
        d = np.where(body, (zb + self.depth_sigma_m(zb, r2) * noise[0]) * 1000.0, d)
        write = ring | fly | body
        # windows are in far-to-near order: a nearer reflector's depth is assigned last
        flat_d[idx[write]] = np.minimum(np.maximum(np.round(d[write]), 0), 65535)
        flat_d[idx[(beyond <= 0) & clear & (seen + halo > 0)]] = 0

    def _occlusion(self, rays, own, c, dist, r, caps, crad):
        """Per window pixel: the share (0..1) covered by a body nearer than its reflector and
        the range (m) of the nearest covering body (inf where none)."""
        n = len(rays)
        occ, rng_m = np.zeros(n), np.full(n, np.inf)
        if caps is None or len(caps) == 0:
            return occ, rng_m
        caps, crad = np.asarray(caps, float), np.asarray(crad, float)
        ch = c / dist[:, None]
        # which capsules can cover each reflector at all: sample each along its length
        s = np.linspace(0.0, 1.0, 9)
        pts = caps[:, 0, None, :] + s[None, :, None] * (caps[:, 1] - caps[:, 0])[:, None, :]
        t = np.einsum("csk,rk->rcs", pts, ch)  # (R, C, 9) along each reflector's ray
        perp = np.linalg.norm(pts[None] - t[..., None] * ch[:, None, None, :], axis=-1)
        length = np.linalg.norm(caps[:, 1] - caps[:, 0], axis=1)
        reach = crad + length / 16 + 0.01
        hit = (perp < reach[None, :, None] + r[:, None, None]) & (t > 0) & (t < dist[:, None, None])
        near = np.argwhere(hit.any(axis=2))  # (pairs, 2): reflector, capsule
        if len(near) == 0:
            return occ, rng_m
        # every (pixel, capsule) pair of a reflector with a near capsule
        order = np.argsort(own, kind="stable")
        starts = np.searchsorted(own[order], np.arange(len(dist) + 1))
        pix = np.concatenate([order[starts[i] : starts[i + 1]] for i, _ in near])
        cap = np.concatenate([np.full(starts[i + 1] - starts[i], k) for i, k in near])
        gap, t_k = _ray_segment(rays[pix], caps[cap, 0], caps[cap, 1])
        in_front = t_k < (dist - r)[own[pix]]
        # anti-aliased coverage: the capsule's edge in pixels at its range
        cov = np.clip(0.5 + (crad[cap] - gap) / (np.maximum(t_k, 0.1) * self.pixel_rad), 0, 1)
        cov = np.where(in_front, cov, 0.0)
        surface = t_k - np.sqrt(np.maximum(crad[cap] ** 2 - gap**2, 0.0))
        np.maximum.at(occ, pix, cov)
        np.minimum.at(rng_m, pix, np.where(cov > 0.5, surface, np.inf))
        return occ, rng_m
