"""Camera calibrations as published with endoscopy datasets, and what the later stages need from them.

Read here:

- C3VD's omnidirectional calibration (``cfhq190l_omnidirectional_values.txt`` in the
  ``cfhq190l_omnidirectional_params`` download): Scaramuzza's model, whitespace-separated
  ``width height cx cy a0 a2 a3 a4 c d e`` (11 values; a 12-value form with ``a1`` after ``a0`` is read too).
  A pixel (u, v) gives ``(u - cx, v - cy) = [[c, d], [e, 1]] @ (x, y)``, rho = |(x, y)|, and the ray
  (x, y, a0 + a1 rho + a2 rho^2 + a3 rho^3 + a4 rho^4), as in C3VD's own loader.
- Pinhole text files: ``fx fy cx cy`` (4 values), ``width height fx fy cx cy`` (6), OpenCV's
  ``fx fy cx cy k1 k2 p1 p2`` (8) or a 3x3 K matrix (9). C3VD's older pinhole file could not be confirmed from
  public sources: these are the layouts a user is likely to hold.
- This project's ``intrinsics.json`` (the phantom's, or any dict with ``model`` and COLMAP parameters).

COLMAP has no Scaramuzza camera: :func:`fit_opencv_fisheye` fits its OPENCV_FISHEYE model (equidistant
angle plus four odd-power terms) to the calibration and reports the worst pixel error of the fit.
"""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path

import numpy as np

from colonmapper.errors import ColonMapperError
from colonmapper.outputs import write_text_atomic

logger = logging.getLogger(__name__)

#: Names under which C3VD ships its omnidirectional calibration (the zip's folder and its text file).
C3VD_CALIBRATION_GLOBS = (
    "*omnidirectional_values*.txt",
    "*omnidirectional_params*/*values*.txt",
    "calib*/*omnidirectional_params*/*values*.txt",
)


def read_calibration(path: str | Path) -> dict:
    """Intrinsics dict from a calibration file (C3VD omnidirectional, a pinhole text file or intrinsics JSON)."""
    path = Path(path)
    if not path.is_file():
        raise ColonMapperError(f"{path}: calibration file not found")
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise ColonMapperError(f"{path}: calibration file is not text") from None
    if path.suffix.lower() == ".json" or text.lstrip().startswith("{"):
        try:
            intr = json.loads(text)
        except json.JSONDecodeError as e:
            raise ColonMapperError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None
        if not isinstance(intr, dict) or "model" not in intr:
            raise ColonMapperError(f"{path}: intrinsics JSON needs a 'model' key")
        return {**intr, "source": str(path)}
    try:
        vals = [float(v) for v in re.split(r"[,\s]+", text.strip()) if v]
    except ValueError:
        raise ColonMapperError(f"{path}: calibration values are not numbers") from None
    if len(vals) in (11, 12):
        return scaramuzza_intrinsics(vals, source=str(path))
    if len(vals) in (4, 6, 8, 9):
        return _pinhole_intrinsics(vals, str(path))
    raise ColonMapperError(
        f"{path}: {len(vals)} values; expected C3VD's omnidirectional calibration "
        f"(11: width height cx cy a0 a2 a3 a4 c d e) or a pinhole file (4, 6, 8 or 9 values)"
    )


def scaramuzza_intrinsics(vals: list[float], source: str = "") -> dict:
    """Intrinsics of Scaramuzza's model from C3VD's value order, with the COLMAP camera fitted to it."""
    if len(vals) == 11:
        w, h, cx, cy, a0, a2, a3, a4, c, d, e = vals
        a1 = 0.0
    else:
        w, h, cx, cy, a0, a1, a2, a3, a4, c, d, e = vals
    intr = {
        "model": "scaramuzza",
        "width": int(w),
        "height": int(h),
        "cx": cx,
        "cy": cy,
        "poly": [a0, a1, a2, a3, a4],
        "stretch": [c, d, e],
        "source": source,
    }
    params, err = fit_opencv_fisheye(intr)
    intr.update(colmap_model="OPENCV_FISHEYE", colmap_params=params, colmap_fit_error_px=err)
    return intr


def _pinhole_intrinsics(vals: list[float], source: str) -> dict:
    if len(vals) == 9:
        k = np.array(vals).reshape(3, 3)
        fx, fy, cx, cy, dist, size = k[0, 0], k[1, 1], k[0, 2], k[1, 2], [], {}
    elif len(vals) == 6:
        w, h, fx, fy, cx, cy = vals
        dist, size = [], {"width": int(w), "height": int(h)}
    else:
        fx, fy, cx, cy, *dist = vals
        size = {}
    model = "OPENCV" if dist else "PINHOLE"
    return {
        "model": "pinhole",
        **size,
        "fx": fx,
        "fy": fy,
        "cx": cx,
        "cy": cy,
        "distortion": list(dist),
        "colmap_model": model,
        "colmap_params": [fx, fy, cx, cy, *dist],
        "source": source,
    }


def find_calibration(seq_dir: Path) -> Path | None:
    """A calibration file shipped beside a sequence: its ``intrinsics.json``, or C3VD's in it or its parent."""
    if (seq_dir / "intrinsics.json").is_file():
        return seq_dir / "intrinsics.json"
    for folder in (seq_dir, seq_dir.parent):
        for pattern in C3VD_CALIBRATION_GLOBS:
            hits = sorted(folder.glob(pattern))
            if hits:
                return hits[0]
    return None


def _scaramuzza_theta(intr: dict, rho: np.ndarray) -> np.ndarray:
    """Angle from the optical axis of the ray at undistorted radius ``rho`` (Scaramuzza's model)."""
    z = np.polynomial.polynomial.polyval(rho, intr["poly"])
    return np.arctan2(rho, z)


def _max_rho(intr: dict) -> float:
    """Largest radius (in stretched pixels) inside the image over which the model's angle still grows."""
    w, h = intr["width"], intr["height"]
    corner = float(np.hypot(max(intr["cx"], w - 1 - intr["cx"]), max(intr["cy"], h - 1 - intr["cy"])))
    rho = np.linspace(0, corner, 2000)
    grows = np.diff(_scaramuzza_theta(intr, rho)) > 0
    stop = int(np.argmin(grows)) if not grows.all() else len(grows)
    return float(rho[max(stop, 1)])


def fit_opencv_fisheye(intr: dict, samples: int = 400) -> tuple[list[float], float]:
    """COLMAP's OPENCV_FISHEYE parameters (fx, fy, cx, cy, k1..k4) closest to a Scaramuzza camera.

    OPENCV_FISHEYE maps a ray at angle theta to radius f * (theta + k1 theta^3 + ... + k4 theta^9): linear in
    (f, f k1, ..., f k4), fitted by least squares over the image's radii. The stretch matrix's off-diagonal
    terms (about 0.003 for C3VD's colonoscope) have no counterpart and are dropped; ``c`` scales fx.
    Returns the parameters and the worst pixel error of the fit over the pixels inside the field of view.
    """
    rho = np.linspace(1e-3, _max_rho(intr), samples)
    theta = _scaramuzza_theta(intr, rho)
    basis = np.stack([theta ** (2 * k + 1) for k in range(5)], axis=1)
    coef, *_ = np.linalg.lstsq(basis, rho, rcond=None)
    f = float(coef[0])
    k = [float(v / f) for v in coef[1:]]
    c, d, e = intr["stretch"]
    params = [f * c, f, float(intr["cx"]), float(intr["cy"]), *k]
    return params, fisheye_fit_error(intr, params)


def fisheye_fit_error(intr: dict, params: list[float]) -> float:
    """Worst pixel distance between where a Scaramuzza camera and an OPENCV_FISHEYE camera image the same rays."""
    w, h = intr["width"], intr["height"]
    u, v = np.meshgrid(np.linspace(0, w - 1, 64), np.linspace(0, h - 1, 64))
    pix = np.stack([u.ravel(), v.ravel()], 1)
    rays = scaramuzza_rays(intr, pix)
    inside = np.linalg.norm(_unstretch(intr, pix), axis=1) <= _max_rho(intr)
    proj = project_opencv_fisheye(params, rays[inside])
    return float(np.max(np.linalg.norm(proj - pix[inside], axis=1))) if inside.any() else 0.0


def _unstretch(intr: dict, pix: np.ndarray) -> np.ndarray:
    c, d, e = intr["stretch"]
    a_inv = np.linalg.inv(np.array([[c, d], [e, 1.0]]))
    return (pix - [intr["cx"], intr["cy"]]) @ a_inv.T


def scaramuzza_rays(intr: dict, pix: np.ndarray) -> np.ndarray:
    """Unit rays (N, 3) of pixels (N, 2) under Scaramuzza's model (x right, y down, z forward)."""
    xy = _unstretch(intr, np.asarray(pix, np.float64))
    rho = np.linalg.norm(xy, axis=1)
    z = np.polynomial.polynomial.polyval(rho, intr["poly"])
    rays = np.concatenate([xy, z[:, None]], axis=1)
    return rays / np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-12)


def project_opencv_fisheye(params: list[float], rays: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of camera-frame rays under COLMAP's OPENCV_FISHEYE model."""
    fx, fy, cx, cy, k1, k2, k3, k4 = params
    r = np.hypot(rays[:, 0], rays[:, 1])
    theta = np.arctan2(r, rays[:, 2])
    t2 = theta * theta
    theta_d = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
    s = np.where(r > 1e-12, theta_d / np.maximum(r, 1e-12), 0.0)
    return np.stack([fx * rays[:, 0] * s + cx, fy * rays[:, 1] * s + cy], axis=1)


def ray_map(intr: dict) -> np.ndarray:
    """Unit ray of every pixel, (H, W, 3), for the models this project reads (fisheye, pinhole, scaramuzza)."""
    h, w = int(intr["height"]), int(intr["width"])
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel()], 1)
    model = intr.get("model")
    if model == "scaramuzza":
        rays = scaramuzza_rays(intr, pix)
    elif model in ("fisheye", "pinhole"):
        x = (pix[:, 0] - intr["cx"]) / intr["fx"]
        y = (pix[:, 1] - intr["cy"]) / intr["fy"]
        if model == "fisheye":  # equidistant: the radius is the angle
            ang = np.hypot(x, y)
            s = np.where(ang > 1e-12, np.sin(ang) / np.maximum(ang, 1e-12), 1.0)
            rays = np.stack([x * s, y * s, np.cos(ang)], axis=1)
        else:
            if intr.get("distortion"):
                logger.warning("%s: lens distortion ignored in back-projection", intr.get("source", "intrinsics"))
            rays = np.stack([x, y, np.ones_like(x)], axis=1)
            rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    else:
        raise ColonMapperError(f"{intr.get('source', 'intrinsics')}: camera model '{model}' cannot back-project")
    return rays.reshape(h, w, 3)


def backproject(depth_mm: np.ndarray, intr: dict) -> np.ndarray:
    """Camera-frame points (H, W, 3) in mm from a z-depth map; NaN depth (invalid) gives NaN points."""
    rays = ray_map(intr)
    if rays.shape[:2] != depth_mm.shape:
        raise ColonMapperError(
            f"{intr.get('source', 'intrinsics')}: calibration is {rays.shape[1]}x{rays.shape[0]} "
            f"but the depth map is {depth_mm.shape[1]}x{depth_mm.shape[0]}"
        )
    with np.errstate(invalid="ignore", divide="ignore"):
        return rays * (depth_mm / rays[..., 2])[..., None]


def scaramuzza_from_equidistant(f: float, width: int, height: int, cx: float, cy: float, fov_deg: float) -> dict:
    """A Scaramuzza model of an equidistant fisheye (the phantom's camera), as C3VD would publish it.

    z(rho) = rho / tan(rho / f) is fitted with C3VD's terms (a0, a2, a3, a4) over the field of view, so
    the phantom's known camera can go through the same reader, fit and COLMAP path as a C3VD calibration.
    """
    rho = np.linspace(1e-3, f * np.deg2rad(fov_deg) / 2, 400)
    z = rho / np.tan(rho / f)
    basis = np.stack([np.ones_like(rho), rho**2, rho**3, rho**4], axis=1)
    a0, a2, a3, a4 = np.linalg.lstsq(basis, z, rcond=None)[0]
    return scaramuzza_intrinsics([width, height, cx, cy, a0, a2, a3, a4, 1.0, 0.0, 0.0])


def write_c3vd_calibration(path: str | Path, intr: dict, overwrite: bool = False) -> Path:
    """Write a Scaramuzza intrinsics dict in C3VD's 11-value text layout."""
    a0, a1, a2, a3, a4 = intr["poly"]
    if a1:
        raise ColonMapperError("C3VD's calibration layout has no a1 term")
    vals = [intr["width"], intr["height"], intr["cx"], intr["cy"], a0, a2, a3, a4, *intr["stretch"]]
    text = " ".join(repr(float(v)) if i > 1 else str(int(v)) for i, v in enumerate(vals)) + "\n"
    return write_text_atomic(path, text, overwrite=overwrite)
