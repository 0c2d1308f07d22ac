"""Patient geometry: a seeded centreline through the anatomical segments and a tube mesh around it.

Units are millimetres. The tube is parametrised by material coordinates: arc length ``s`` from the anus
(s = 0) to the cecum cap (s = L) and angle ``theta``. Meshes are built per frame in a window around the
camera, so an exploration's deformation and peristaltic waves move the tissue while its material
coordinates (and so its texture and labels) stay attached.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from colonmapper.conf import load_conf

_PHANTOM = load_conf("phantom")  # conf/phantom.yaml: the patient and its deformation

#: Regions from the anus inwards (s increasing); labels are reported in REGIONS' vocabulary.
SEGMENTS = ("rectum", "sigmoid", "descending", "transverse", "ascending", "cecum")
#: Fraction of the total length per segment and mean radius (mm), roughly adult anatomy.
SEGMENT_FRACTIONS = np.array([0.11, 0.27, 0.17, 0.30, 0.10, 0.05])
SEGMENT_RADII = np.array([24.0, 16.0, 19.0, 24.0, 28.0, 32.0])
#: Haustral fold depth (fraction of the radius) per segment: the rectum is smooth, the transverse deepest.
SEGMENT_FOLDS = np.array([0.02, 0.10, 0.13, 0.17, 0.14, 0.08])

# Rough anatomical control points (mm) from the anus to the cecum: rectum up, an S-shaped sigmoid,
# descending up the left side, a sagging transverse, ascending down the right side.
_CONTROL = np.array(
    [
        [0, 0, 0],
        [0, 60, -20],
        [10, 120, -10],
        [60, 150, 20],
        [120, 130, 50],
        [165, 170, 25],
        [135, 225, -5],
        [95, 255, 0],
        [100, 320, 10],
        [110, 400, 20],
        [100, 455, 40],
        [40, 430, 70],
        [-40, 385, 90],
        [-120, 400, 70],
        [-190, 440, 40],
        [-210, 415, 20],
        [-205, 350, 10],
        [-198, 290, 0],
        [-192, 255, -5],
    ],
    dtype=np.float64,
)


def _parallel_transport(tangents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Twist-free normal frames along a polyline (rotation-minimising)."""
    n = len(tangents)
    n1 = np.zeros_like(tangents)
    ref = np.array([0.0, 0.0, 1.0]) if abs(tangents[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    v = ref - tangents[0] * (ref @ tangents[0])
    n1[0] = v / np.linalg.norm(v)
    for i in range(1, n):
        v = n1[i - 1] - tangents[i] * (n1[i - 1] @ tangents[i])
        n1[i] = v / np.linalg.norm(v)
    n2 = np.cross(tangents, n1)
    return n1, n2


@dataclass
class Patient:
    """Seeded colon geometry with per-arc-length tables sampled every ``ds`` mm."""

    seed: int
    length: float
    s: np.ndarray  # (K,) arc length samples
    centre: np.ndarray  # (K, 3)
    tangent: np.ndarray
    normal1: np.ndarray
    normal2: np.ndarray
    radius: np.ndarray  # (K,) mean radius incl. folds and end caps
    fold_phase: np.ndarray  # (K,) haustral fold profile in [0, 1]
    fold_depth: np.ndarray  # (K,)
    taeniae_phase: float
    boundaries: np.ndarray  # (7,) arc length where each segment starts, plus L

    @property
    def ds(self) -> float:
        return float(self.s[1] - self.s[0])

    def region_of(self, s: np.ndarray | float) -> np.ndarray:
        """Index into SEGMENTS for arc length(s)."""
        return np.clip(np.searchsorted(self.boundaries, np.asarray(s), side="right") - 1, 0, len(SEGMENTS) - 1)

    def sample(self, table: np.ndarray, s: np.ndarray | float) -> np.ndarray:
        """Linear interpolation of a per-sample table at arc length(s)."""
        x = np.clip(np.asarray(s, dtype=np.float64) / self.ds, 0, len(self.s) - 1.000001)
        i = np.floor(x).astype(int)
        w = x - i
        if table.ndim == 1:
            return table[i] * (1 - w) + table[i + 1] * w
        return table[i] * (1 - w)[..., None] + table[i + 1] * w[..., None]

    def wall_radius(self, s: np.ndarray, theta: np.ndarray, wave: np.ndarray | float = 0.0) -> np.ndarray:
        """Radius at material coordinates: segment radius, haustral folds, three taeniae, peristalsis."""
        base = self.sample(self.radius, s)
        fold = self.sample(self.fold_phase, s) * self.sample(self.fold_depth, s)
        taeniae = 0.5 * (1 + np.cos(3 * (theta - self.taeniae_phase)))  # 1 at the three bands
        # folds are interrupted at the taeniae, which pull the wall in slightly (triangular section)
        r = base * (1 - fold * (1 - taeniae**4)) * (1 - 0.05 * taeniae**8)
        return r * (1 + wave)


def make_patient(seed: int = _PHANTOM["patient"]["seed"], length_mm: float | None = None, ds: float = 1.0) -> Patient:
    rng = np.random.default_rng(seed)
    length = float(length_mm if length_mm is not None else rng.uniform(1250, 1550))
    pts = _CONTROL + rng.normal(0, 8, _CONTROL.shape) * np.r_[0, np.ones(len(_CONTROL) - 1)][:, None]
    chord = np.r_[0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
    spline = CubicSpline(chord, pts, bc_type="natural")
    fine = np.linspace(0, chord[-1], 20000)
    p = spline(fine)
    arc = np.r_[0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]
    scale = length / arc[-1]
    s = np.arange(0, length + 1e-9, ds)
    centre = np.stack([np.interp(s / scale, arc, p[:, k]) for k in range(3)], axis=1) * scale
    tangent = np.gradient(centre, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    n1, n2 = _parallel_transport(tangent)

    frac = SEGMENT_FRACTIONS * rng.uniform(0.9, 1.1, len(SEGMENT_FRACTIONS))
    boundaries = np.r_[0, np.cumsum(frac / frac.sum())] * length
    region = np.clip(np.searchsorted(boundaries, s, side="right") - 1, 0, len(SEGMENTS) - 1)
    radii = SEGMENT_RADII * rng.uniform(0.9, 1.1, len(SEGMENT_RADII))
    # smooth piecewise-constant radius with a ~40 mm window
    raw = radii[region]
    k = int(40 / ds) | 1
    radius = np.convolve(np.pad(raw, k // 2, mode="edge"), np.ones(k) / k, mode="valid")
    # end caps: the cecum is a closed dome, the anal canal closes too
    cap = radius[-1]
    t = np.clip((s - (length - cap)) / cap, 0, 1)
    radius = radius * np.sqrt(np.clip(1 - t**2, 0.0004, 1))
    t0 = np.clip((15.0 - s) / 15.0, 0, 1)
    radius = radius * np.sqrt(np.clip(1 - t0**2, 0.0004, 1))

    # haustral folds: patient-specific spacing, sharp ridges (a fold is a thin inward ridge)
    spacing = rng.uniform(22, 34)
    jitter = np.cumsum(rng.normal(0, 0.08, len(s))) * ds / spacing
    phase = (s / spacing + jitter) % 1.0
    fold_phase = np.exp(-(((phase - 0.5) / 0.07) ** 2))
    fold_depth = SEGMENT_FOLDS[region] * rng.uniform(0.85, 1.15)
    fold_depth = np.convolve(np.pad(fold_depth, k // 2, mode="edge"), np.ones(k) / k, mode="valid")
    return Patient(
        seed=seed,
        length=length,
        s=s,
        centre=centre,
        tangent=tangent,
        normal1=n1,
        normal2=n2,
        radius=radius,
        fold_phase=fold_phase,
        fold_depth=fold_depth,
        taeniae_phase=float(rng.uniform(0, 2 * np.pi)),
        boundaries=boundaries,
    )


@dataclass
class Deformation:
    """A smooth per-exploration displacement of the centreline (a few mm) plus peristaltic waves."""

    amp: np.ndarray  # (3, 2) amplitudes (mm) for N1/N2
    wavelength: np.ndarray  # (3,)
    phase: np.ndarray  # (3, 2)
    peristalsis_amp: float
    peristalsis_wavelength: float
    peristalsis_period: float

    def offset(self, s: np.ndarray) -> np.ndarray:
        """(len(s), 2) displacement along (N1, N2)."""
        s = np.asarray(s, dtype=np.float64)[..., None, None]
        return (self.amp * np.sin(2 * np.pi * s / self.wavelength[:, None] + self.phase)).sum(axis=-2)

    def wave(self, s: np.ndarray, t: float) -> np.ndarray:
        return self.peristalsis_amp * np.sin(
            2 * np.pi * (s / self.peristalsis_wavelength - t / self.peristalsis_period)
        )


def make_deformation(
    rng: np.random.Generator,
    amplitude_mm: float = _PHANTOM["deformation"]["amplitude_mm"],
    peristalsis: float = _PHANTOM["deformation"]["peristalsis"],
    enabled: bool = True,
) -> Deformation:
    if not enabled:
        return Deformation(np.zeros((3, 2)), np.ones(3), np.zeros((3, 2)), 0.0, 1.0, 1.0)
    return Deformation(
        amp=rng.normal(0, amplitude_mm / 2, (3, 2)),
        wavelength=rng.uniform(150, 450, 3),
        phase=rng.uniform(0, 2 * np.pi, (3, 2)),
        peristalsis_amp=peristalsis,
        peristalsis_wavelength=rng.uniform(60, 120),
        peristalsis_period=rng.uniform(40, 80),
    )


def deformed_centre(patient: Patient, deform: Deformation, s: np.ndarray) -> np.ndarray:
    off = deform.offset(s)
    return (
        patient.sample(patient.centre, s)
        + off[..., :1] * patient.sample(patient.normal1, s)
        + off[..., 1:] * patient.sample(patient.normal2, s)
    )


def tube_window(
    patient: Patient,
    deform: Deformation,
    s_lo: float,
    s_hi: float,
    t: float,
    ring_step: float = 1.5,
    n_theta: int = 128,
    attached: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Vertices (R, T+1, 3), normals (R, T+1, 3) and material coordinates of the tube between s_lo and s_hi.

    The seam column is duplicated (theta = 0 and 2*pi) so that barycentric interpolation of theta never wraps.
    ``attached``: rings at multiples of ``ring_step`` (phantom version 2), so a thin fold is sampled at the same
    tissue in every frame instead of shimmering as the window moves.
    """
    s_lo = max(0.0, s_lo)
    s_hi = min(patient.length, s_hi)
    if attached:
        s_lo = np.ceil(s_lo / ring_step) * ring_step
    s = np.arange(s_lo, s_hi + 1e-6, ring_step)
    if attached and s_hi - s[-1] > 1e-6:
        s = np.r_[s, s_hi]  # the last ring at the window's end: at the cecal pole it closes the colon
    theta = np.linspace(0, 2 * np.pi, n_theta + 1)
    c = deformed_centre(patient, deform, s)
    n1 = patient.sample(patient.normal1, s)
    n2 = patient.sample(patient.normal2, s)
    S, TH = np.meshgrid(s, theta, indexing="ij")
    r = patient.wall_radius(S, TH, deform.wave(S, t))
    dirs = np.cos(TH)[..., None] * n1[:, None] + np.sin(TH)[..., None] * n2[:, None]
    verts = c[:, None] + r[..., None] * dirs
    # normals point into the lumen (towards the camera), from the grid's tangents
    d_s = np.gradient(verts, axis=0)
    d_t = np.gradient(verts, axis=1)
    d_t[:, 0] = d_t[:, -1] = verts[:, 1] - verts[:, -2]
    normals = np.cross(d_t, d_s)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True) + 1e-12
    flip = np.sum(normals * dirs, axis=-1) > 0
    normals[flip] *= -1
    return verts, normals, S, TH


def grid_triangles(rows: int, cols: int) -> np.ndarray:
    """Two triangles per grid cell of a (rows, cols) vertex grid, row-major vertex ids."""
    r, c = np.meshgrid(np.arange(rows - 1), np.arange(cols - 1), indexing="ij")
    a = (r * cols + c).ravel()
    b, d, e = a + 1, a + cols, a + cols + 1
    return np.concatenate([np.stack([a, d, b], 1), np.stack([b, d, e], 1)]).astype(np.int32)
