"""Phantom version 2, the mucosa: vessel trees and landmarks baked per patient, the examination's preparation.

Sources (see also :mod:`.anatomy`):
  [Lai09] Lai et al. 2009, Gastrointest Endosc, PMC2763922: the Boston Bowel Preparation Scale, 0-3 per segment
      (right, transverse, left), total 6.0 +- 1.6 over 633 screening colonoscopies.
  [Rauch21] Rauch & Harders, Eurographics 2021 short paper: colon vessel networks as branching trees.
  [Cotton] Cotton & Williams: smooth rectal mucosa with visible vessels; the hepatic flexure's bluish colour.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .anatomy import AnatomicalPatient
from .appearance import TextureAtlas, _periodic_noise
from .geometry import SEGMENTS

#: Vessel roots per 10 mm of colon (both sides of the mesenteric taenia): colonic vessels (vasa recta) leave the
#: mesentery and run around the wall [Gray]; the rectum's submucosal network is denser and more visible [Cotton].
VESSEL_ROOTS_PER_10MM = 1.6
RECTUM_VESSEL_VISIBILITY = 1.7
RECTUM_VESSEL_DENSITY = 1.1  # 1 + the share of roots moved into the rectum (it is a tenth of the colon: ~2x dense)
#: The hepatic flexure's bluish tint (the liver behind a thin wall) [Cotton]: a blend weight at the flexure,
#: fading over this many millimetres each side.
HEPATIC_TINT = (np.array([0.62, 0.55, 0.78], np.float32), 0.35, 45.0)
#: Residue per Boston score [Lai09]: 3 the whole mucosa seen, no residue; 2 minor staining and small fragments;
#: 1 parts not seen for staining, stool or opaque liquid; 0 solid stool. The fractions of wall covered are the
#: stated reading of those definitions (the scale gives none): residue, then staining.
RESIDUE_FRACTION = {3: 0.0, 2: 0.03, 1: 0.12, 0: 0.35}
STAINING_FRACTION = {3: 0.0, 2: 0.12, 1: 0.3, 0: 0.45}
#: Score probabilities per segment: mean 2.0 and sd 0.9 each, so the three-part total is 6.0 +- 1.6 [Lai09]
#: when the parts are independent.
BOSTON_P = np.array([0.06, 0.22, 0.38, 0.34])
STOOL_COLOUR = np.array([0.42, 0.24, 0.09], np.float32)
STAIN_COLOUR = np.array([0.8, 0.55, 0.3], np.float32)


@dataclass
class MucosaAtlas(TextureAtlas):
    """:class:`TextureAtlas` plus per-row vessel visibility and a landmark colour layer (rgb, weight)."""

    vessel_gain: np.ndarray | None = None  # (rows,)
    landmark_rgb: np.ndarray | None = None  # (rows, cols, 3)
    landmark_w: np.ndarray | None = None  # (rows, cols)
    tint_w: np.ndarray | None = None  # (rows,) hepatic flexure tint weight
    deep_vessels: np.ndarray | None = None  # (rows, cols): blurred, larger submucosal vessels


def bake_mucosa(rng: np.random.Generator, patient: AnatomicalPatient, ds: float = 0.25, cols: int = 768) -> MucosaAtlas:
    """The patient's mucosa: fine multi-scale texture (as version 1: SIFT needs it), vessel trees, landmarks."""
    rows = int(np.ceil(patient.length / ds)) + 2
    fbm = np.zeros((rows, cols), np.float32)
    for cell, amp in ((160, 0.45), (64, 0.4), (24, 0.4), (10, 0.45), (5, 0.4)):
        fbm += amp * _periodic_noise(rng, rows, cols, cell, cell)
    fbm = np.clip(fbm / 1.2, -1, 1)
    # vessels: trees drawn on a canvas wider than the circumference, folded back (theta wraps)
    pad = cols // 4
    canvas = np.zeros((rows, cols + 2 * pad), np.float32)
    px_s = 1.0 / ds
    n_roots = int(patient.length / 10 * VESSEL_ROOTS_PER_10MM)
    mesenteric = patient.taeniae_phase  # the taenia mesocolica: vessels enter the wall there
    rectum_end = patient.boundaries[1]
    for _ in range(n_roots):
        s = rng.uniform(0, patient.length)
        if s > rectum_end and rng.random() < RECTUM_VESSEL_DENSITY - 1:  # the rectum's denser network
            s = rng.uniform(0, rectum_end)
        r = float(np.interp(s, patient.s, patient.radius))
        px_theta = cols / (2 * np.pi * max(r, 5.0))  # atlas columns per mm around the wall
        col = pad + ((mesenteric + rng.normal(0, 0.5)) % (2 * np.pi)) / (2 * np.pi) * cols
        heading = (0.0 if rng.random() < 0.5 else np.pi) + rng.normal(0, 0.35)  # around the wall
        length = rng.uniform(25, 60) * px_s
        _tree(rng, canvas, np.array([col, s * px_s]), heading, rng.uniform(2.0, 3.6), length, px_s, px_theta / px_s)
    vessels = canvas[:, pad : pad + cols].copy()
    vessels[:, :pad] = np.maximum(vessels[:, :pad], canvas[:, pad + cols :])
    vessels[:, -pad:] = np.maximum(vessels[:, -pad:], canvas[:, :pad])
    deep = cv2.GaussianBlur(_periodic_noise(rng, rows, cols, 40, 40), (0, 0), 3)
    deep = np.clip(1 - np.abs(deep) * 6, 0, 1) ** 3  # broad, faint submucosal veins
    spots = np.zeros((rows, cols), np.float32)
    k = int(rows * cols / 1500)
    spots[rng.integers(0, rows, k), rng.integers(0, cols, k)] = rng.uniform(0.4, 1.0, k)
    spots = cv2.GaussianBlur(spots, (0, 0), 1.5)
    spots /= spots.max() + 1e-6
    s_rows = np.arange(rows) * ds
    gain = np.where(patient.region_of(s_rows) == 0, RECTUM_VESSEL_VISIBILITY, 1.0).astype(np.float32)
    colour, weight, fade = HEPATIC_TINT
    tint_w = (weight * np.clip(1 - np.abs(s_rows - patient.flexures["hepatic"]) / fade, 0, 1)).astype(np.float32)
    lm_rgb, lm_w = _landmark_layer(rng, patient, rows, cols, ds)
    return MucosaAtlas(
        ds=ds,
        fbm=fbm,
        vessels=np.clip(vessels, 0, 1),
        spots=spots,
        vessel_gain=gain,
        landmark_rgb=lm_rgb,
        landmark_w=lm_w,
        tint_w=tint_w,
        deep_vessels=deep.astype(np.float32),
    )


def _tree(
    rng: np.random.Generator,
    canvas: np.ndarray,
    start: np.ndarray,
    heading: float,
    width_px: float,
    length_px: float,
    px_s: float,
    col_per_row: float,
) -> None:
    """A branching vessel [Rauch21]: a random walk in millimetres of wall (a 2 mm step is ``2 * px_s`` atlas rows
    or ``2 * px_s * col_per_row`` columns) that forks, each branch thinner and shorter, drawn on ``canvas``."""
    p = start.astype(float)
    travelled = 0.0
    pts = [p.copy()]
    step = 2.0 * px_s
    stack = []
    while True:
        while travelled < length_px:
            heading += rng.normal(0, 0.22)
            p = p + step * np.array([np.cos(heading) * col_per_row, np.sin(heading)])
            pts.append(p.copy())
            travelled += step
            if len(stack) < 40 and rng.random() < 0.11 and width_px > 1.0:
                side = 1 if rng.random() < 0.5 else -1
                stack.append((p.copy(), heading + side * rng.uniform(0.45, 1.1), width_px * 0.7, length_px * 0.55))
        poly = np.round(np.array(pts) * 4).astype(np.int32)
        cv2.polylines(canvas, [poly], False, 1.0, max(1, int(round(width_px))), cv2.LINE_AA, shift=2)
        if not stack:
            return
        p, heading, width_px, length_px = stack.pop()
        travelled, pts = 0.0, [p.copy()]


def _landmark_layer(rng, patient: AnatomicalPatient, rows: int, cols: int, ds: float):
    """Colour of the landmarks over the atlas: the ileocecal valve's yellowish lips and slit, the appendiceal
    orifice, polyps (redder, own texture), diverticula (dark mouths)."""
    rgb = np.zeros((rows, cols, 3), np.float32)
    w = np.zeros((rows, cols), np.float32)
    for m in patient.landmarks:
        r = float(np.interp(m.s, patient.s, patient.radius))
        half_rows = int((m.size * 1.6) / ds) + 2
        half_cols = int((m.size * 1.6) / (2 * np.pi * r) * cols) + 2
        r0, c0 = int(m.s / ds), int(m.theta / (2 * np.pi) * cols)
        rr = np.arange(r0 - half_rows, r0 + half_rows + 1)
        cc = np.arange(c0 - half_cols, c0 + half_cols + 1)
        keep = (rr >= 0) & (rr < rows)
        rr = rr[keep]
        ds_mm = (rr[:, None] - r0) * ds
        dt_mm = (cc[None, :] - c0) / cols * 2 * np.pi * r
        d = np.hypot(ds_mm, dt_mm) / m.size
        ccw = cc % cols
        if m.kind == "ileocecal_valve":
            colour, weight = np.array([0.92, 0.72, 0.45], np.float32), np.clip(1.2 - d, 0, 1) * 0.7
            slit = (np.abs(ds_mm) < 1.2) & (np.abs(dt_mm) < 0.7 * m.size)
            weight = np.where(slit, 1.0, weight)
            colour_map = np.where(slit[..., None], np.array([0.12, 0.05, 0.04], np.float32), colour)
        elif m.kind in ("appendix", "diverticulum"):
            weight = np.clip(1.3 - d, 0, 1)
            colour_map = np.broadcast_to(np.array([0.15, 0.06, 0.05], np.float32), (*d.shape, 3))
        else:  # polyp
            weight = np.clip(1.1 - d, 0, 1) * 0.8
            colour_map = np.array([0.9, 0.35, 0.3], np.float32) * (0.8 + 0.2 * rng.random((*d.shape, 1)))
        colour_map = np.asarray(colour_map, np.float32)
        sub_w = w[np.ix_(rr, ccw)]
        upd = weight > sub_w
        sub_rgb = rgb[np.ix_(rr, ccw)]
        sub_rgb[upd] = colour_map[upd]
        rgb[np.ix_(rr, ccw)] = sub_rgb
        w[np.ix_(rr, ccw)] = np.maximum(sub_w, weight)
    return rgb, w


def draw_boston(rng: np.random.Generator) -> dict[str, int]:
    """One examination's Boston scores: right (cecum, ascending), transverse, left (descending to rectum)."""
    return {part: int(rng.choice(4, p=BOSTON_P)) for part in ("right", "transverse", "left")}


BOSTON_PART = {
    "cecum": "right",
    "ascending": "right",
    "transverse": "transverse",
    "descending": "left",
    "sigmoid": "left",
    "rectum": "left",
}


@dataclass
class Preparation:
    """Where this examination's residue and staining lie on the wall (per atlas cell, 0..1)."""

    scores: dict[str, int]
    residue: np.ndarray  # (rows, cols) float32
    staining: np.ndarray


def draw_preparation(
    rng: np.random.Generator, patient: AnatomicalPatient, shape: tuple[int, int], ds: float, scores: dict[str, int]
) -> Preparation:
    """Residue and staining laid by thresholding smooth noise at the scores' fractions, segment by segment: each
    examination draws them anew, so they lie elsewhere every time."""
    rows, cols = shape
    region = patient.region_of(np.arange(rows) * ds)
    res_frac = np.array([RESIDUE_FRACTION[scores[BOSTON_PART[k]]] for k in SEGMENTS], np.float32)[region]
    stain_frac = np.array([STAINING_FRACTION[scores[BOSTON_PART[k]]] for k in SEGMENTS], np.float32)[region]
    n1 = 0.6 * _periodic_noise(rng, rows, cols, 40, 40) + 0.4 * _periodic_noise(rng, rows, cols, 12, 12)
    n2 = _periodic_noise(rng, rows, cols, 120, 120)
    # the noise's quantile per row gives the wanted covered fraction
    q = np.sort(n1[:: max(1, rows // 400)].ravel())
    thr_res = np.interp(1 - res_frac, np.linspace(0, 1, len(q)), q)
    q2 = np.sort(n2[:: max(1, rows // 400)].ravel())
    thr_st = np.interp(1 - stain_frac, np.linspace(0, 1, len(q2)), q2)
    residue = np.clip((n1 - thr_res[:, None]) * 8, 0, 1) * (res_frac[:, None] > 0)
    staining = np.clip((n2 - thr_st[:, None]) * 4, 0, 1) * (stain_frac[:, None] > 0)
    return Preparation(scores=scores, residue=residue.astype(np.float32), staining=staining.astype(np.float32))


@dataclass
class ExamAppearance:
    """Version 2's per-examination appearance: version 1's factors with another examination's white balance, and
    the preparation. Same interface as :class:`Appearance` (``albedo_atlas``, ``light_power``, ...)."""

    tint: np.ndarray
    vessel_visibility: float
    light_power: float
    gain: float
    specular: float
    preparation: Preparation

    def albedo_atlas(self, atlas: MucosaAtlas) -> np.ndarray:
        base = np.array([0.86, 0.46, 0.40], np.float32) * self.tint
        vessel_color = np.array([0.5, 0.85, 0.8], np.float32)  # dark red: green and blue absorbed, some red
        deep_color = np.array([0.25, 0.35, 0.1], np.float32)  # bluish veins: red absorbed more than blue
        alb = base[None, None] * (0.66 + 0.45 * atlas.fbm[..., None])
        vis = self.vessel_visibility * atlas.vessel_gain[:, None, None]
        alb = alb - np.clip(vis * atlas.vessels[..., None], 0, 1) * vessel_color * alb
        alb = alb - 0.35 * vis * atlas.deep_vessels[..., None] * deep_color * alb
        alb = alb - 0.6 * atlas.spots[..., None] * np.array([0.5, 0.8, 0.8], np.float32) * alb
        tw = atlas.tint_w[:, None, None]
        alb = alb * (1 - tw) + tw * HEPATIC_TINT[0] * alb.mean(-1, keepdims=True) / 0.55
        lw = atlas.landmark_w[..., None]
        alb = alb * (1 - lw) + lw * atlas.landmark_rgb * (0.85 + 0.3 * atlas.fbm[..., None] * 0.5)
        st = self.preparation.staining[..., None]
        alb = alb * (1 - 0.5 * st) + 0.5 * st * STAIN_COLOUR * alb.mean(-1, keepdims=True) / 0.5
        re = self.preparation.residue[..., None]
        alb = alb * (1 - re) + re * STOOL_COLOUR * (0.75 + 0.35 * atlas.fbm[..., None])
        return np.clip(alb, 0.02, 1.0).astype(np.float32)


def make_exam_appearance(rng: np.random.Generator, preparation: Preparation) -> ExamAppearance:
    """Another examination's camera and light: white balance +-15 % per channel (another processor's setting;
    version 1 drew +-10 %), light power and gain +-25 % and +-15 %, speculars 0.3-1.0."""
    return ExamAppearance(
        tint=rng.uniform(0.85, 1.15, 3).astype(np.float32),
        vessel_visibility=float(rng.uniform(0.6, 1.2)),
        light_power=float(rng.uniform(0.75, 1.25)),
        gain=float(rng.uniform(0.85, 1.15)),
        specular=float(rng.uniform(0.3, 1.0)),
        preparation=preparation,
    )
