"""Phantom version 2, one examination: what changes between two colonoscopies of one patient.

Drawn per exploration from its own random stream: the bowel preparation (:mod:`.mucosa`), the insufflation's
distension, the mobile colon's position, the patient's position (where gravity puts the fluid), lens soiling
and another examination's light. Sources:
  [Lai09] see :mod:`.mucosa`.
  [Gray] the transverse and sigmoid colon hang on mesenteries and move; the ascending and descending colon are
      retroperitoneal and fixed; the transverse colon can sag into the pelvis.
  [Fenlon] semilunar folds are "variable functional entities": they look different between supine and prone
      scans of one patient; under-distension thickens them (CT colonography texts).
  [EndoMapper] Azagra et al. 2023, Sci Data: fluid, reflections, fast motion, occlusions, water on the lens.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field, fields

import numpy as np
from scipy.ndimage import gaussian_filter1d

from . import anatomy as an
from . import mucosa as mu
from .anatomy import FOLD_MAX_FRACTION, TAENIA_WIDTH_MM, AnatomicalPatient
from .geometry import SEGMENTS, Deformation
from .mucosa import Preparation, draw_boston

#: Insufflation: the lumen's radius scale per examination (one draw) and per segment (sd 4 %). No source gives a
#: number for one patient's two examinations; +-15 % is a stated reading of "under-distended" against "well
#: distended" lumens.
DISTENSION = (0.85, 1.15)
#: A fold's height grows by this much per unit of under-distension (0.85 -> +22 %) and its thickness by this
#: much (0.85 -> +15 %) [Fenlon: under-distension thickens folds]; each fold also varies on its own (log-normal,
#: sd 0.2) [Fenlon].
FOLD_DISTENSION_GAIN = (1.5, 1.0)
FOLD_VARIABILITY = 0.2
#: Mobility (mm): the transverse colon sags along gravity, the sigmoid loop moves in any direction; tens of mm
#: [Gray]; the fixed segments move only with breathing (3 mm).
TRANSVERSE_SAG_MM = (10.0, 60.0)
SIGMOID_SHIFT_MM = (10.0, 40.0)
FIXED_WOBBLE_MM = 3.0
#: Patient positions and their probability: colonoscopy starts in the left lateral position and often turns the
#: patient supine (stated reason: common practice). Gravity in body axes (x left, y cranial, z anterior).
POSITIONS = {
    "left_lateral": (0.5, (1.0, 0.0, 0.0)),
    "supine": (0.35, (0.0, 0.0, -1.0)),
    "right_lateral": (0.15, (-1.0, 0.0, 0.0)),
}
#: Lens soiling events per 100 frames (mucus or debris on the lens for a few frames) [EndoMapper]: more with a
#: poorer preparation.
LENS_EVENTS_PER_100 = (0.3, 1.5)
#: Residue lumps stand this high off the wall (mm): fragments of stool are a few millimetres thick.
RESIDUE_HEIGHT_MM = 2.0


@dataclass
class ExaminedColon(AnatomicalPatient):
    """The patient as one examination finds it: distended radius and an (s, theta) height map (mm into the lumen)
    of its folds, landmarks and residue. Quacks as :class:`Patient` for the renderer and the trajectory."""

    height: np.ndarray | None = None  # (rows, cols) mm
    height_ds: float = 0.5
    distension: dict[str, float] = field(default_factory=dict)

    def wall_radius(self, s: np.ndarray, theta: np.ndarray, wave: np.ndarray | float = 0.0) -> np.ndarray:
        base = self.sample(self.radius, s)
        rows, cols = self.height.shape
        x = np.clip(np.asarray(s, np.float64) / self.height_ds, 0, rows - 1.000001)
        y = (np.asarray(theta, np.float64) % (2 * np.pi)) / (2 * np.pi) * cols
        i, j = np.floor(x).astype(int), np.floor(y).astype(int) % cols
        wx, wy = x - i, y - np.floor(y)
        j1 = (j + 1) % cols
        h = (
            self.height[i, j] * (1 - wx) * (1 - wy)
            + self.height[i + 1, j] * wx * (1 - wy)
            + self.height[i, j1] * (1 - wx) * wy
            + self.height[i + 1, j1] * wx * wy
        )
        # the taeniae pull the wall in a little along three bands (the haustra bulge between them)
        dth = np.angle(np.exp(1j * 3 * (np.asarray(theta) - self.taeniae_phase))) / 3
        band = np.exp(-((dth * base / (TAENIA_WIDTH_MM / 2)) ** 2)) * self.sample(self.taenia_strength, s)
        # the transverse colon's triangle: the wall drawn towards the chord between two taeniae
        phi = np.angle(np.exp(1j * 3 * (np.asarray(theta) - self.taeniae_phase - np.pi / 3))) / 3
        chord = np.cos(np.pi / 3) / np.cos(phi)
        base = base * (1 - self.sample(self.triangle, s) * (1 - chord))
        r = base * (1 - 0.05 * band) - h
        return np.maximum(r, 0.25 * base) * (1 + wave)


class TableDeformation(Deformation):
    """A deformation given as a per-arc-length table of (N1, N2) offsets, plus version 1's peristalsis."""

    def __init__(self, s: np.ndarray, offsets: np.ndarray, peristalsis: Deformation):
        super().__init__(
            peristalsis.amp * 0,
            peristalsis.wavelength,
            peristalsis.phase,
            peristalsis.peristalsis_amp,
            peristalsis.peristalsis_wavelength,
            peristalsis.peristalsis_period,
        )
        self.s_table, self.offsets = s, offsets

    def offset(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, np.float64)
        return np.stack([np.interp(s, self.s_table, self.offsets[:, k]) for k in range(2)], axis=-1)


@dataclass
class Examination:
    """What one examination drew (recorded in phantom.json)."""

    position: str
    gravity: np.ndarray
    boston: dict[str, int]
    distension: dict[str, float]
    transverse_sag_mm: float
    sigmoid_shift_mm: float
    fluid_pools: np.ndarray  # (n, 2): centre s and half-length (mm)
    lens_rate_per_100: float

    def record(self) -> dict:
        return {
            "position": self.position,
            "gravity": self.gravity.tolist(),
            "boston": self.boston,
            "boston_total": int(sum(self.boston.values())),
            "distension": {k: round(v, 4) for k, v in self.distension.items()},
            "transverse_sag_mm": round(self.transverse_sag_mm, 2),
            "sigmoid_shift_mm": round(self.sigmoid_shift_mm, 2),
            "fluid_pools_mm": self.fluid_pools.round(2).tolist(),
            "lens_events_per_100_frames": round(self.lens_rate_per_100, 3),
        }


def _bump(s: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """0 at a mobile segment's fixed ends, 1 in its middle."""
    u = np.clip((s - lo) / max(hi - lo, 1e-6), 0, 1)
    return np.sin(np.pi * u) ** 2


def _mobility(rng: np.random.Generator, patient: AnatomicalPatient, gravity: np.ndarray, base: Deformation):
    b = patient.boundaries
    s = patient.s
    sag = float(rng.uniform(*TRANSVERSE_SAG_MM))
    shift = float(rng.uniform(*SIGMOID_SHIFT_MM))
    direction = rng.normal(0, 1, 3)
    direction /= np.linalg.norm(direction)
    world = (sag * _bump(s, b[3], b[4]))[:, None] * gravity[None] + (shift * _bump(s, b[1], b[2]))[:, None] * direction
    wobble = base.offset(s) * (FIXED_WOBBLE_MM / max(np.abs(base.amp).sum(), 1e-6))
    # into the ring frames (N1, N2); the along-axis part only slides tissue along itself
    offsets = np.stack([(world * patient.normal1).sum(1), (world * patient.normal2).sum(1)], 1) + wobble
    return TableDeformation(s, offsets, base), sag, shift


def _pools(rng: np.random.Generator, patient: AnatomicalPatient, gravity: np.ndarray, count: int) -> np.ndarray:
    """Fluid collects at the colon's low points for this patient position."""
    height = gaussian_filter1d(-(patient.centre @ gravity), 20 / patient.ds)
    inner = (patient.s > 150) & (patient.s < patient.length - 100)
    minima = np.flatnonzero(inner[1:-1] & (height[1:-1] <= height[:-2]) & (height[1:-1] <= height[2:])) + 1
    if len(minima) == 0:
        minima = np.flatnonzero(inner)[[int(np.argmin(height[inner]))]]
    order = minima[np.argsort(height[minima])][: max(count, 1)]
    return np.stack([patient.s[order], rng.uniform(15, 35, len(order))], 1)[:count]


def _paint_height(
    patient: AnatomicalPatient,
    rng: np.random.Generator,
    distension: dict[str, float],
    residue: np.ndarray,
    residue_ds: float,
    ds: float = 0.5,
    cols: int = 360,
) -> np.ndarray:
    """Folds (scaled by this examination's distension and their own variability), landmarks and residue lumps."""
    rows = int(np.ceil(patient.length / ds)) + 2
    height = np.zeros((rows, cols), np.float32)
    col_theta = (np.arange(cols) + 0.5) / cols * 2 * np.pi
    gain_h, gain_w = FOLD_DISTENSION_GAIN
    for f in patient.folds:
        seg = SEGMENTS[int(patient.region_of(f.s))]
        d = distension[seg]
        h = f.height * np.exp(rng.normal(0, FOLD_VARIABILITY)) * (1 + gain_h * (1 - d))
        h = min(h, FOLD_MAX_FRACTION * float(np.interp(f.s, patient.s, patient.radius)) * d)
        w = f.half_thickness * (1 + gain_w * (1 - d))
        dth = np.angle(np.exp(1j * (col_theta - f.theta)))
        inside = np.abs(dth) < f.half_span
        if not inside.any():
            continue
        cc = np.flatnonzero(inside)
        prof = (1 - (dth[cc] / f.half_span) ** 2) ** 0.6  # a crescent: tallest midway, nothing at its horns
        crest = f.s + f.tilt * dth[cc]
        r0 = int(max(0, (f.s - abs(f.tilt) * f.half_span - 3 * w) / ds))
        r1 = int(min(rows - 1, (f.s + abs(f.tilt) * f.half_span + 3 * w) / ds)) + 1
        srow = np.arange(r0, r1) * ds
        patch = h * prof[None] * np.exp(-(((srow[:, None] - crest[None]) / w) ** 2))
        height[r0:r1, cc] = np.maximum(height[r0:r1, cc], patch)
    for m in patient.landmarks:
        r = float(np.interp(m.s, patient.s, patient.radius))
        r0, r1 = int(max(0, (m.s - 3 * m.size) / ds)), int(min(rows - 1, (m.s + 3 * m.size) / ds)) + 1
        srow = np.arange(r0, r1) * ds
        dt = np.angle(np.exp(1j * (col_theta - m.theta))) * r
        bump = m.height * np.exp(-((srow[:, None] - m.s) ** 2 + dt[None] ** 2) / m.size**2)
        height[r0:r1] += bump.astype(np.float32)
    # residue lumps: the preparation's residue, resampled onto this grid
    step = max(1, int(round(ds / residue_ds)))
    col_step = max(1, residue.shape[1] // cols)
    lumps = residue[::step, ::col_step][:rows, :cols]
    height[: len(lumps), : lumps.shape[1]] += RESIDUE_HEIGHT_MM * lumps
    return height


def examine(
    patient: AnatomicalPatient,
    rng: np.random.Generator,
    base: Deformation,
    atlas_shape: tuple[int, int],
    atlas_ds: float,
    preparation_of,
) -> tuple[ExaminedColon, TableDeformation, Examination, Preparation]:
    """Draw one examination of ``patient``; ``preparation_of(scores)`` lays its residue on the atlas grid."""
    name = rng.choice(list(POSITIONS), p=[v[0] for v in POSITIONS.values()])
    gravity = np.array(POSITIONS[name][1], float)
    boston = draw_boston(rng)
    prep: Preparation = preparation_of(boston)
    overall = rng.uniform(*DISTENSION)
    distension = {k: float(overall * rng.normal(1.0, 0.04)) for k in SEGMENTS}
    region = patient.region_of(patient.s)
    k = int(40 / patient.ds) | 1
    scale = np.array([distension[k_] for k_ in SEGMENTS])[region]
    scale = np.convolve(np.pad(scale, k // 2, mode="edge"), np.ones(k) / k, mode="valid")
    deform, sag, shift = _mobility(rng, patient, gravity, base)
    mean_score = float(np.mean(list(boston.values())))
    n_pools = int(np.clip(rng.poisson(1 + 1.5 * (3 - mean_score)), 1, 6))  # opaque liquid with a poorer prep
    pools = _pools(rng, patient, gravity, n_pools)
    lo, hi = LENS_EVENTS_PER_100
    lens = float(lo + (hi - lo) * (3 - mean_score) / 3)
    height = _paint_height(patient, rng, distension, prep.residue, atlas_ds)
    colon = ExaminedColon(
        **{f.name: getattr(patient, f.name) for f in fields(patient)} | {"radius": patient.radius * scale},
        height=height,
        distension=distension,
    )
    exam = Examination(name, gravity, boston, distension, sag, shift, pools, lens)
    return colon, deform, exam, prep


def _patient_factors() -> list[tuple[str, str, str, str]]:
    """What one patient draws (fixed across its examinations): (drawn per, factor, magnitude, source)."""
    return [
        (
            "patient",
            "total length",
            f"{an.TOTAL_LENGTH[0]:.0f} +- {an.TOTAL_LENGTH[1]:.0f} mm, {an.TOTAL_LENGTH[2]:.0f}-{an.TOTAL_LENGTH[3]:.0f}",
            "Utano 2021",
        ),
        (
            "patient",
            "segment lengths",
            ", ".join(f"{k} {a:.0f}-{b:.0f}" for k, (a, b) in an.SEGMENT_LENGTHS.items()) + " mm, scaled to the total",
            "Gray (anatomy texts)",
        ),
        (
            "patient",
            "lumen radius",
            ", ".join(f"{k} {v:.0f}" for k, v in an.SEGMENT_RADII.items()) + " mm; patient sd 8 %, segment sd 6 %",
            "Gray: cecum widest, transverse < 6 cm; spread a stated choice",
        ),
        (
            "patient",
            "acute flexures",
            f"{an.ACUTE_FLEXURES_PER_M:.2f} per metre: splenic, hepatic, sigmoid-descending, cecal, loops of the sigmoid and transverse",
            "Khashab 2009",
        ),
        (
            "patient",
            "fold height",
            ", ".join(f"{k} {m:.1f} +- {s:.1f}" for k, (m, s) in an.FOLD_HEIGHT.items())
            + f" mm, at most {an.FOLD_MAX_FRACTION:.0%} of the lumen",
            "Thompson 2016 (sigmoid and cecum: nearest measured segment)",
        ),
        (
            "patient",
            "haustra",
            ", ".join(f"{k} {v:.0%}" for k, v in an.FOLD_PRESENCE.items())
            + " of folds present; sigmoid fading to none in its distal fifth; rectum smooth",
            "Gray / fluoroscopy anatomy",
        ),
        (
            "patient",
            "fold spacing",
            ", ".join(f"{k} {v:.0f}" for k, v in an.FOLD_SPACING.items())
            + " mm mean, gamma shape 4 (uneven), per haustral row",
            "stated: haustra 1-3 cm, sigmoid folds more frequent",
        ),
        (
            "patient",
            "fold shape",
            f"crescents between the three taeniae ({an.TAENIA_WIDTH_MM:.0f} mm bands), half-thickness {an.FOLD_HALF_THICKNESS[0]}-{an.FOLD_HALF_THICKNESS[1]} mm, 12 % cross a taenia",
            "DESIGN.md sources; thickness stated",
        ),
        (
            "patient",
            "transverse lumen",
            f"triangular: the wall drawn {an.TRANSVERSE_TRIANGLE:.0%} of the way to the chords between the taeniae",
            "Cotton; the fraction a stated reading",
        ),
        (
            "patient",
            "flexures",
            f"within {an.FLEXURE_ZONE_MM:.0f} mm of the hepatic and splenic flexures folds 30 % taller, tilted, 30 % crossing",
            "Cotton: complex folds; numbers stated",
        ),
    ]


def _wall_factors() -> list[tuple[str, str, str, str]]:
    """The patient's wall: rectal valves, landmarks, vessels, colour."""
    return [
        (
            "patient",
            "rectal valves",
            ", ".join(f"{s:.0f} mm {side} {h:.0%} of the radius" for s, side, h in an.RECTAL_VALVES),
            "Gray: Houston / Kohlrausch folds",
        ),
        (
            "patient",
            "landmarks",
            f"ileocecal valve, appendiceal orifice; polyps Poisson({an.POLYPS_PER_PATIENT}) {an.POLYP_SIZE_MM[0]:.0f}-{an.POLYP_SIZE_MM[1]:.0f} mm; diverticula Poisson({an.DIVERTICULA_PER_PATIENT}), 70 % sigmoid",
            "Cotton; prevalences stated",
        ),
        (
            "patient",
            "vessels",
            f"branching trees from the mesenteric taenia, {mu.VESSEL_ROOTS_PER_10MM} roots per 10 mm, the rectum's about twice as dense and x{mu.RECTUM_VESSEL_VISIBILITY} visible",
            "Rauch & Harders 2021; Cotton",
        ),
        (
            "patient",
            "hepatic flexure tint",
            f"bluish blend {mu.HEPATIC_TINT[1]:.0%} fading over {mu.HEPATIC_TINT[2]:.0f} mm",
            "Cotton",
        ),
    ]


def _examination_factors() -> list[tuple[str, str, str, str]]:
    """What each examination draws anew."""
    ex = sys.modules[__name__]
    return [
        (
            "examination",
            "bowel preparation",
            "Boston 0-3 per part (right, transverse, left), p = "
            + ", ".join(f"{p:.2f}" for p in mu.BOSTON_P)
            + "; residue "
            + ", ".join(f"{k}: {v:.0%}" for k, v in mu.RESIDUE_FRACTION.items())
            + " of the wall",
            "Lai 2009; coverage a stated reading of the scale",
        ),
        (
            "examination",
            "distension",
            f"radius x {ex.DISTENSION[0]}-{ex.DISTENSION[1]} (segment sd 4 %); folds taller x(1 + {ex.FOLD_DISTENSION_GAIN[0]}(1 - d)), thicker x(1 + {ex.FOLD_DISTENSION_GAIN[1]}(1 - d)), each fold log-normal sd {ex.FOLD_VARIABILITY}",
            "Fenlon (CT colonography): folds are variable functional entities",
        ),
        (
            "examination",
            "mobility",
            f"transverse sags {ex.TRANSVERSE_SAG_MM[0]:.0f}-{ex.TRANSVERSE_SAG_MM[1]:.0f} mm along gravity, sigmoid moves {ex.SIGMOID_SHIFT_MM[0]:.0f}-{ex.SIGMOID_SHIFT_MM[1]:.0f} mm, fixed segments {ex.FIXED_WOBBLE_MM:.0f} mm",
            "Gray: mesenteric vs retroperitoneal segments",
        ),
        (
            "examination",
            "patient position",
            ", ".join(f"{k} {p:.0%}" for k, (p, _) in ex.POSITIONS.items())
            + "; fluid pools at the colon's low points for it, more with a poorer preparation",
            "stated: common practice",
        ),
        (
            "examination",
            "lens, light",
            f"mucus or debris on the lens {ex.LENS_EVENTS_PER_100[0]}-{ex.LENS_EVENTS_PER_100[1]} events per 100 frames; white balance +-15 %, light +-25 %, gain +-15 %, speculars 0.3-1.0; version 1's blur, red-outs, close-ups, exposure faults",
            "EndoMapper (Azagra 2023)",
        ),
    ]


def factor_table() -> list[dict]:
    """Every factor of version 2 with its magnitude and source, as docs/phantom.md lists them (read from the
    generator's own constants, so the page cannot drift from the code)."""
    rows = _patient_factors() + _wall_factors() + _examination_factors()
    return [{"drawn per": a, "factor": b, "magnitude": c, "source": d} for a, b, c, d in rows]
