"""Ray-cast rendering of the colon with Embree: light at the camera, inverse-square falloff, speculars.

Each frame builds a small mesh window around the camera (so the tissue can move: deformation and
peristalsis) and casts one ray per pixel. Hits carry material coordinates (s, theta), which index the
baked texture atlas (cv2.remap) and give the per-frame coverage used for ground-truth covisibility.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from embreex import rtcore_scene as rtcs
from embreex.mesh_construction import TriangleMesh

from .appearance import Appearance, TextureAtlas
from .camera import pixel_rays
from .geometry import Deformation, Patient, deformed_centre, grid_triangles, tube_window

#: Coverage grid over material coordinates used for ground-truth covisibility.
COVER_DS_MM = 10.0
COVER_THETA_BINS = 12
COVER_MAX_DIST_MM = 120.0


def _rotate(v: np.ndarray, axis: np.ndarray, ang: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    return v * np.cos(ang) + np.cross(axis, v) * np.sin(ang) + axis * (axis @ v) * (1 - np.cos(ang))


def camera_pose(
    patient: Patient,
    deform: Deformation,
    s: float,
    offset: np.ndarray,
    yaw: float,
    pitch: float,
    roll: float,
    retro: float,
) -> np.ndarray:
    """Camera-to-world 4x4 (OpenCV axes: x right, y down, z forward)."""
    c0 = deformed_centre(patient, deform, np.array([s]))[0]
    ahead = deformed_centre(patient, deform, np.array([min(s + 15.0, patient.length)]))[0]
    fwd = ahead - c0
    fwd /= np.linalg.norm(fwd)
    n1 = patient.sample(patient.normal1, s)
    n1 = n1 - fwd * (n1 @ fwd)
    n1 /= np.linalg.norm(n1)
    n2 = np.cross(fwd, n1)
    r = float(patient.sample(patient.radius, s))
    pos = c0 + r * (offset[0] * n1 + offset[1] * n2)
    if retro:
        fwd = _rotate(fwd, n1, retro)  # bend the tip back towards the anus
        pos = pos + r * 0.4 * np.sin(min(retro, np.pi / 2)) * n2
    fwd = _rotate(fwd, n2, yaw)
    fwd = _rotate(fwd, n1, pitch)
    x = np.cross(n1, fwd)
    if np.linalg.norm(x) < 1e-6:
        x = n2
    x /= np.linalg.norm(x)
    x = _rotate(x, fwd, roll)
    y = np.cross(fwd, x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, fwd, pos
    return pose


@dataclass
class FrameOutput:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth_mm: np.ndarray  # (H, W) float32, z-depth, 0 where nothing is hit or outside the FOV
    coverage: np.ndarray  # (S_bins * T_bins,) uint16 pixel counts per material bin
    fluid_fraction: float


class Renderer:
    def __init__(
        self,
        patient: Patient,
        deform: Deformation,
        atlas: TextureAtlas,
        appearance: Appearance,
        intrinsics: dict,
        fluid_pools: np.ndarray | None = None,
        ring_step: float = 1.5,
        n_theta: int = 128,
        window_mm: tuple[float, float] = (110.0, 230.0),
        gravity: np.ndarray | None = None,
        *,
        version: int,
    ):
        self.patient, self.deform, self.app, self.intr = patient, deform, appearance, intrinsics
        self.albedo = appearance.albedo_atlas(atlas)
        self.albedo_cols = self.albedo.shape[1]
        if version >= 2:  # the seam column repeated: bilinear texturing across theta = 0 reads tissue, not black
            self.albedo = np.ascontiguousarray(np.concatenate([self.albedo, self.albedo[:, :1]], axis=1))
        self.atlas_ds = atlas.ds
        self.rays, self.fov = pixel_rays(intrinsics)
        self.ring_step, self.n_theta, self.window = ring_step, n_theta, window_mm
        self.fluid_pools = np.zeros((0, 2)) if fluid_pools is None else np.asarray(fluid_pools)
        # version 2: the examination's gravity; rings attached to the tissue
        self.gravity, self.attached_rings = gravity, version >= 2
        self.lens_spots: dict[int, tuple] = {}  # version 2: frame -> mucus or debris on the lens (generate.lens_events)
        h, w = self.fov.shape
        yy, xx = np.mgrid[0:h, 0:w]
        rr = np.hypot((xx - intrinsics["cx"]) / (w / 2), (yy - intrinsics["cy"]) / (h / 2))
        self.vignette = (np.clip(1 - 0.35 * rr**2, 0.2, 1)).astype(np.float32)
        self.n_s_bins = int(np.ceil(patient.length / COVER_DS_MM))
        self._tri_cache: dict[tuple[int, int], np.ndarray] = {}

    def _triangles(self, rows: int, cols: int) -> np.ndarray:
        key = (rows, cols)
        if key not in self._tri_cache:
            self._tri_cache[key] = grid_triangles(rows, cols)
        return self._tri_cache[key]

    def _fluid(self, s_hit: np.ndarray, t_hit: np.ndarray) -> np.ndarray:
        """Which hit points lie in a fluid pool: pools sit on the gravity-low side of the wall (world -y is down)."""
        fluid = np.zeros(len(s_hit), bool)
        for s0, half in self.fluid_pools:
            near = np.abs(s_hit - s0) < half
            if near.any():
                n1 = self.patient.sample(self.patient.normal1, s_hit[near])
                n2 = self.patient.sample(self.patient.normal2, s_hit[near])
                if self.gravity is None:
                    low = np.arctan2(-n2[:, 1], -n1[:, 1])  # angle of world-down in the ring's frame
                else:
                    low = np.arctan2(n2 @ self.gravity, n1 @ self.gravity)
                dth = np.angle(np.exp(1j * (t_hit[near] - low)))
                depth_frac = 1 - np.abs(s_hit[near] - s0) / half
                fluid[np.flatnonzero(near)[np.abs(dth) < 0.9 * depth_frac]] = True
        return fluid

    def _sensor(self, img: np.ndarray, flags: dict[str, bool], rng: np.random.Generator) -> np.ndarray:
        """Linear radiance (H, W, 3) to the camera's 8-bit RGB: tone curve, the frame's artefacts, noise, gamma."""
        h, w = self.fov.shape
        gain = 1.4 * self.app.gain * (2.6 if flags.get("overexposed") else 0.3 if flags.get("underexposed") else 1.0)
        img = 1 - np.exp(-gain * img)  # soft tone curve, highlights saturate like a real sensor
        if flags.get("redout"):
            red = np.array([0.95, 0.25, 0.18], np.float32)
            img = cv2.GaussianBlur(img, (0, 0), 12) * 0.3 + red * (0.7 + 0.1 * rng.standard_normal((h, w, 1)))
        if flags.get("motion_blur"):
            k = int(rng.integers(5, 13))
            ker = np.zeros((k, k), np.float32)
            ker[k // 2] = 1.0 / k
            M = cv2.getRotationMatrix2D(((k - 1) / 2, (k - 1) / 2), float(rng.uniform(0, 180)), 1.0)
            ker = cv2.warpAffine(ker, M, (k, k))
            img = cv2.filter2D(img, -1, ker / max(ker.sum(), 1e-6))
        lens = flags.get("lens_spot")
        if lens:  # mucus or debris on the lens (version 2): a soft, translucent blot
            x, y, rad, dark = lens
            blot = np.zeros((h, w), np.float32)
            cv2.circle(blot, (int(x * w), int(y * h)), max(2, int(rad * w)), 1.0, -1, cv2.LINE_AA)
            blot = cv2.GaussianBlur(blot, (0, 0), max(1.0, rad * w / 3))[..., None]
            colour = np.array([0.35, 0.25, 0.1], np.float32) if dark else np.array([0.92, 0.9, 0.82], np.float32)
            img = img * (1 - 0.75 * blot) + 0.75 * blot * (cv2.GaussianBlur(img, (0, 0), 6) * 0.4 + 0.6 * colour)
        bubbles = flags.get("bubbles", False)
        if bubbles:
            for _ in range(int(rng.integers(6, 20))):
                c = (int(rng.uniform(0.2, 0.8) * w), int(rng.uniform(0.5, 0.95) * h))
                rad = int(rng.uniform(0.015, 0.06) * w) + 1
                cv2.circle(img, c, rad, (0.95, 0.93, 0.85), 1, cv2.LINE_AA)
                cv2.circle(img, (c[0] - rad // 3, c[1] - rad // 3), max(1, rad // 4), (1, 1, 1), -1, cv2.LINE_AA)
        img = img + rng.normal(0, 0.008, img.shape).astype(np.float32)
        img = np.clip(img, 0, 1) ** (1 / 1.6)
        img[~self.fov] = 0
        return (img * 255 + 0.5).astype(np.uint8)

    def _coverage(self, dist: np.ndarray, s_hit: np.ndarray, t_hit: np.ndarray, flags: dict[str, bool]) -> np.ndarray:
        """Wall bins (along the colon x around it) seen closer than ``COVER_MAX_DIST_MM``: the ground truth's
        covisibility."""
        cov_mask = dist < COVER_MAX_DIST_MM
        sb = np.clip((s_hit[cov_mask] / COVER_DS_MM).astype(int), 0, self.n_s_bins - 1)
        tb = np.clip((t_hit[cov_mask] / (2 * np.pi) * COVER_THETA_BINS).astype(int), 0, COVER_THETA_BINS - 1)
        coverage = np.bincount(sb * COVER_THETA_BINS + tb, minlength=self.n_s_bins * COVER_THETA_BINS)
        if flags.get("redout"):
            coverage[:] = 0  # nothing recognisable is visible
        return coverage

    def render(
        self, pose: np.ndarray, s_cam: float, t: float, flags: dict[str, bool], rng: np.random.Generator
    ) -> FrameOutput:
        verts, normals, S, TH = tube_window(
            self.patient,
            self.deform,
            s_cam - self.window[0],
            s_cam + self.window[1],
            t,
            self.ring_step,
            self.n_theta,
            self.attached_rings,
        )
        rows, cols = S.shape
        tris = self._triangles(rows, cols)
        scene = rtcs.EmbreeScene()
        TriangleMesh(scene, verts.reshape(-1, 3).astype(np.float32), tris)
        h, w = self.fov.shape
        R, origin = pose[:3, :3], pose[:3, 3]
        dirs = (self.rays.reshape(-1, 3) @ R.T.astype(np.float32)).astype(np.float32)
        fov = self.fov.ravel()
        d_in = np.ascontiguousarray(dirs[fov])
        o_in = np.ascontiguousarray(np.broadcast_to(origin.astype(np.float32), d_in.shape))
        res = scene.run(o_in, d_in, output=1)
        prim = res["primID"]
        hit = prim >= 0
        idx_fov = np.flatnonzero(fov)
        idx = idx_fov[hit]
        tv = tris[prim[hit]]
        u, v = res["u"][hit], res["v"][hit]
        w0 = 1 - u - v
        Sf, Tf, Nf = S.ravel(), TH.ravel(), normals.reshape(-1, 3)
        s_hit = w0 * Sf[tv[:, 0]] + u * Sf[tv[:, 1]] + v * Sf[tv[:, 2]]
        t_hit = w0 * Tf[tv[:, 0]] + u * Tf[tv[:, 1]] + v * Tf[tv[:, 2]]
        n_hit = w0[:, None] * Nf[tv[:, 0]] + u[:, None] * Nf[tv[:, 1]] + v[:, None] * Nf[tv[:, 2]]
        n_hit /= np.linalg.norm(n_hit, axis=1, keepdims=True) + 1e-9
        dist = res["tfar"][hit]
        ray = d_in[hit]

        # texture lookup through the atlas
        map_x = np.full(h * w, -1, np.float32)
        map_y = np.full(h * w, -1, np.float32)
        cols_a = self.albedo_cols
        map_x[idx] = (t_hit / (2 * np.pi) * cols_a) % cols_a
        map_y[idx] = s_hit / self.atlas_ds
        albedo = cv2.remap(
            self.albedo,
            map_x.reshape(h, w),
            map_y.reshape(h, w),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        ).reshape(-1, 3)[idx]

        fluid = self._fluid(s_hit, t_hit)
        if fluid.any():
            albedo[fluid] = np.array([0.78, 0.62, 0.28], np.float32) * (0.9 + 0.1 * albedo[fluid, :1] / 0.8)

        cos_i = np.clip(-(n_hit * ray).sum(1), 0, 1).astype(np.float32)
        fall = self.app.light_power * (20.0 / np.maximum(dist, 2.0)) ** 2
        spec_strength = np.where(fluid, 1.5, 1.0) * self.app.specular
        spec = spec_strength * cos_i ** np.where(fluid, 120, 40)
        lin = albedo * (0.08 + 0.92 * cos_i)[:, None] * fall[:, None] + (spec * fall)[:, None] * 0.9
        img = np.zeros((h * w, 3), np.float32)
        img[idx] = lin
        img = img.reshape(h, w, 3) * self.vignette[..., None]

        rgb = self._sensor(img, flags, rng)
        depth = np.zeros(h * w, np.float32)
        depth[idx] = dist * (self.rays.reshape(-1, 3)[idx, 2])
        coverage = self._coverage(dist, s_hit, t_hit, flags)
        return FrameOutput(
            rgb=rgb,
            depth_mm=depth.reshape(h, w),
            coverage=np.minimum(coverage, 65535).astype(np.uint16),
            fluid_fraction=float(fluid.mean()) if len(fluid) else 0.0,
        )
