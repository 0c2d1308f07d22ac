"""Endoscope cameras: equidistant fisheye (about 140 degrees) or pinhole, with their intrinsics."""

from __future__ import annotations

import numpy as np

from colonmapper.conf import load_conf

_CAMERA = load_conf("phantom", "camera")  # conf/phantom.yaml


def make_intrinsics(
    model: str = _CAMERA["model"], width: int = 256, height: int = 256, fov_deg: float = _CAMERA["fov_deg"]
) -> dict:
    """Intrinsics dict written as ``intrinsics.json``; also usable as a COLMAP camera.

    fisheye: equidistant r = f * angle, the field-of-view circle slightly inside the frame so the corners
    are black like a real endoscope image; COLMAP model OPENCV_FISHEYE with zero distortion.
    """
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    half = np.deg2rad(fov_deg) / 2
    if model == "fisheye":
        f = 0.5 * min(width, height) * 1.02 / half  # FOV circle a bit larger than the short side: corners black
        return {
            "model": "fisheye",
            "colmap_model": "OPENCV_FISHEYE",
            "width": width,
            "height": height,
            "fx": f,
            "fy": f,
            "cx": cx,
            "cy": cy,
            "fov_deg": fov_deg,
            "colmap_params": [f, f, cx, cy, 0.0, 0.0, 0.0, 0.0],
        }
    if model == "pinhole":
        f = 0.5 * width / np.tan(min(half, np.deg2rad(60)))
        return {
            "model": "pinhole",
            "colmap_model": "PINHOLE",
            "width": width,
            "height": height,
            "fx": f,
            "fy": f,
            "cx": cx,
            "cy": cy,
            "fov_deg": float(2 * np.rad2deg(np.arctan(0.5 * width / f))),
            "colmap_params": [f, f, cx, cy],
        }
    raise ValueError(f"camera model '{model}': expected fisheye or pinhole")


def pixel_rays(intr: dict) -> tuple[np.ndarray, np.ndarray]:
    """Unit ray directions in the camera frame (x right, y down, z forward), (H, W, 3), and the FOV mask."""
    h, w = intr["height"], intr["width"]
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    x = (u - intr["cx"]) / intr["fx"]
    y = (v - intr["cy"]) / intr["fy"]
    if intr["model"] == "fisheye":
        r = np.hypot(x, y)
        ang = r  # equidistant
        valid = ang <= np.deg2rad(intr["fov_deg"]) / 2
        s = np.where(r > 1e-12, np.sin(ang) / np.maximum(r, 1e-12), 1.0)
        d = np.stack([x * s, y * s, np.cos(ang)], axis=-1)
    else:
        d = np.stack([x, y, np.ones_like(x)], axis=-1)
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        valid = np.ones((h, w), bool)
    return d.astype(np.float32), valid


def project(intr: dict, pts_cam: np.ndarray) -> np.ndarray:
    """Project camera-frame points (N, 3) to pixels (N, 2)."""
    x, y, z = pts_cam[:, 0], pts_cam[:, 1], pts_cam[:, 2]
    if intr["model"] == "fisheye":
        r = np.hypot(x, y)
        ang = np.arctan2(r, z)
        s = np.where(r > 1e-12, ang / np.maximum(r, 1e-12), 0.0)
        return np.stack([intr["fx"] * x * s + intr["cx"], intr["fy"] * y * s + intr["cy"]], axis=1)
    return np.stack([intr["fx"] * x / z + intr["cx"], intr["fy"] * y / z + intr["cy"]], axis=1)
