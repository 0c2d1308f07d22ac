"""Phantom version 2, the patient: a colon built from measured anatomy (what stays fixed between examinations).

Units are millimetres; material coordinates as in :mod:`.geometry` (arc length ``s`` from the anus, angle
``theta``). Every magnitude names its source; where the sources give no number the comment says why the value
was chosen. Nothing here was chosen by looking at a retrieval or localization result (docs/phantom.md).

Sources:
  [Thompson16] Thompson et al. 2016, J Colon Rectal Cancer: haustral fold height by segment, 2,079 folds.
  [Utano21] Utano et al. 2021, PMC8891197: total length 150.3 +- 18.5 cm (110-196).
  [Khashab09] Khashab et al. 2009, Endoscopy 41:674: 189.5 +- 26.3 cm with 10.9 +- 2.4 acute-angle flexures.
  [Gray] anatomy texts (Gray's Anatomy; fluoroscopy anatomy): segment lengths, diameters, taeniae, haustra
      fixed in the right and transverse colon, intermittent in the descending and proximal sigmoid, absent
      in the lower sigmoid and rectum; three transverse rectal (Houston / Kohlrausch) folds.
  [Cotton] Cotton & Williams, Practical Gastrointestinal Endoscopy: the ileocecal valve and appendiceal orifice
      as the definite landmarks, the triangular transverse lumen, the hepatic flexure's bluish colour.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d

from .geometry import SEGMENTS, Patient, _parallel_transport

#: Segment lengths (mm) drawn per patient, as (low, high) of a uniform draw, then scaled so that the total is the
#: patient's length [Gray: rectum 15-18 cm, sigmoid about 40, descending about 25, transverse 30-60; ascending
#: 15-20; cecum about 6].
SEGMENT_LENGTHS = {
    "rectum": (150.0, 180.0),
    "sigmoid": (330.0, 470.0),
    "descending": (220.0, 280.0),
    "transverse": (300.0, 600.0),
    "ascending": (150.0, 200.0),
    "cecum": (50.0, 70.0),
}
#: Total length [Utano21]: mean, sd, clipped to the observed range.
TOTAL_LENGTH = (1503.0, 185.0, 1100.0, 1960.0)
#: Mean lumen radius (mm) per segment, insufflated: the cecum widest (< 9 cm diameter), the transverse < 6 cm,
#: the descending and sigmoid narrower, the rectal ampulla wide [Gray]. A patient draws one scale (sd 8 %) and
#: each segment its own (sd 6 %): no source gives the spread, this one keeps the segments' order.
SEGMENT_RADII = {
    "rectum": 24.0,
    "sigmoid": 17.0,
    "descending": 19.0,
    "transverse": 24.0,
    "ascending": 28.0,
    "cecum": 33.0,
}
#: Haustral fold height (mm), mean and sd [Thompson16]: ascending, transverse, descending. The cecum has the
#: ascending colon's folds; the sigmoid continues the descending colon's (no measurement: the nearest one).
FOLD_HEIGHT = {
    "cecum": (14.62, 5.47),
    "ascending": (14.62, 5.47),
    "transverse": (9.49, 3.65),
    "descending": (6.53, 3.12),
    "sigmoid": (6.53, 3.12),
}
#: Probability that a haustral fold is present where one would be: fixed in the right and transverse colon,
#: intermittent in the descending and proximal sigmoid, fading to none in the lower sigmoid [Gray]. The sigmoid's
#: value is at its proximal end and falls linearly to 0 at its distal fifth.
FOLD_PRESENCE = {"cecum": 1.0, "ascending": 1.0, "transverse": 1.0, "descending": 0.6, "sigmoid": 0.5}
#: Mean distance (mm) between consecutive folds of one haustral row (between two taeniae); gaps are gamma
#: distributed with shape 4 (sd half the mean), so the spacing is uneven. No source gives a number: haustra are
#: "1-3 cm" sacculations [Gray]; the sigmoid's folds are the more frequent [DESIGN.md's sources].
FOLD_SPACING = {"cecum": 26.0, "ascending": 26.0, "transverse": 24.0, "descending": 22.0, "sigmoid": 17.0}
#: Half-thickness of a fold (mm) at its base: folds are thin shelves, 3-6 mm thick (stated reason: endoscopic
#: images show them several times thinner than the haustra are long).
FOLD_HALF_THICKNESS = (1.6, 3.0)
#: A fold never closes more than this fraction of the lumen (a taller measured fold is capped: the lumen stays
#: passable, as every measured colon was).
FOLD_MAX_FRACTION = 0.6
#: Within this distance (mm) of the hepatic and splenic flexures folds are 30 % taller, twice as likely to cross a
#: taenia, and tilted: the flexures' "complex folds" [Cotton]. No source gives a number.
FLEXURE_ZONE_MM = 45.0
#: The three transverse rectal folds (Houston valves): distance from the anal verge (mm) and side; the middle
#: (Kohlrausch) fold is the largest, on the right [Gray: about 5-7, 8-9 and 10-12 cm].
RECTAL_VALVES = ((60.0, "left", 0.28), (85.0, "right", 0.38), (112.0, "left", 0.3))
#: The transverse colon's triangular lumen [Cotton]: its wall is pulled towards the chords between the taeniae by
#: this fraction of the way (0: round, 1: a triangle with the taeniae at its corners); a rounded triangle, as
#: endoscopic images show it (stated reading; no source gives a number).
TRANSVERSE_TRIANGLE = 0.35
#: Width (mm) of a taenia coli [DESIGN.md: about 1 cm bands]; the taeniae fade over the distal sigmoid.
TAENIA_WIDTH_MM = 10.0
#: Acute-angle flexures per metre of colon [Khashab09: 10.9 +- 2.4 in 1.895 m, the same rate for shorter colons].
ACUTE_FLEXURES_PER_M = 10.9 / 1.895
KHASHAB_FLEXURES = ACUTE_FLEXURES_PER_M
#: Polyps per patient (Poisson) and their size (mm); about a third of screening patients have an adenoma,
#: most under 10 mm (stated reason: screening prevalence).
POLYPS_PER_PATIENT = 0.5
POLYP_SIZE_MM = (4.0, 12.0)
#: Diverticula per patient (Poisson), 70 % of them in the sigmoid (stated reason: western diverticulosis is
#: left-sided and common after 50).
DIVERTICULA_PER_PATIENT = 2.0


@dataclass
class Fold:
    """One haustral fold: a crescent between (or across) taeniae."""

    s: float  # arc length of its crest (mm)
    theta: float  # angle of its middle (rad)
    half_span: float  # half of its arc (rad)
    height: float  # mm at its middle, before the examination's distension
    half_thickness: float  # mm
    tilt: float  # mm of s per rad of angle: a fold is not exactly perpendicular to the axis


@dataclass
class Landmark:
    """A local bump (polyp, ileocecal valve) or pit (diverticulum, appendiceal orifice) of the wall."""

    kind: str  # polyp | diverticulum | ileocecal_valve | appendix
    s: float
    theta: float
    size: float  # mm: the feature's radius on the wall
    height: float  # mm into the lumen (negative: a pit)


@dataclass
class AnatomicalPatient(Patient):
    """A :class:`Patient` with its folds and landmarks as lists (the tables stay per-arc-length)."""

    folds: list[Fold] = field(default_factory=list)
    landmarks: list[Landmark] = field(default_factory=list)
    taenia_strength: np.ndarray | None = None  # (K,) 1 where the taeniae are distinct, 0 in the rectum
    triangle: np.ndarray | None = None  # (K,) how triangular the lumen is (TRANSVERSE_TRIANGLE in the transverse)
    flexures: dict[str, float] = field(default_factory=dict)  # named flexure -> arc length
    acute_flexures: list[float] = field(default_factory=list)  # arc lengths of the drawn acute bends
    segment_lengths: dict[str, float] = field(default_factory=dict)


def _segment_lengths(rng: np.random.Generator, total: float) -> dict[str, float]:
    raw = {k: rng.uniform(*v) for k, v in SEGMENT_LENGTHS.items()}
    fixed = ("rectum", "cecum")  # the rectum and cecum keep their length; the rest share the remainder
    rest = total - sum(raw[k] for k in fixed)
    mobile = sum(v for k, v in raw.items() if k not in fixed)
    return {k: (v if k in fixed else v * rest / mobile) for k, v in raw.items()}


def _polyline_length(p: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def _spline_points(ctrl: np.ndarray, n: int = 400) -> np.ndarray:
    chord = np.r_[0, np.cumsum(np.linalg.norm(np.diff(ctrl, axis=0), axis=1))]
    return CubicSpline(chord, ctrl, bc_type="natural")(np.linspace(0, chord[-1], n))


def _fit_length(make, target: float, lo: float = 0.0, hi: float = 1.0) -> np.ndarray:
    """Control points ``make(b)`` whose spline is ``target`` long, by bisection on ``b`` (length grows with b)."""
    while _polyline_length(_spline_points(make(hi))) < target and hi < 64:
        hi *= 2
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if _polyline_length(_spline_points(make(mid))) < target:
            lo = mid
        else:
            hi = mid
    return make(0.5 * (lo + hi))


def _centreline_controls(
    rng: np.random.Generator, lengths: dict[str, float], n_bends: tuple[int, int]
) -> tuple[list[np.ndarray], list[str]]:
    """Control points per segment in body axes (x to the patient's left, y cranial, z anterior), each segment's
    spline fitted to its drawn length; the mobile segments (sigmoid, transverse) take their length in loops and
    sag, as a long transverse colon droops and a long sigmoid loops [Gray]."""
    segs: list[np.ndarray] = []
    # rectum: up and back along the sacrum, then forward to the rectosigmoid junction
    rect = lambda b: np.array([[0, 0, 0], [0, 0.35, -0.25], [0.05, 0.7, -0.38], [0.12, 1.0, -0.2]]) * b  # noqa: E731
    segs.append(_fit_length(rect, lengths["rectum"], 0, 400))
    start = segs[-1][-1]
    # sigmoid: from the rectosigmoid junction to the left iliac fossa, a loop rising into the abdomen; its extra
    # acute bends (drawn below) are curls of this loop
    end = start + np.array([75.0, 45.0, 5.0]) + rng.normal(0, 8, 3)
    n_curls = n_bends[0]
    curl_u = np.sort(rng.uniform(0.2, 0.8, n_curls))
    curl_dir = rng.normal(0, 1, (n_curls, 3)) * np.array([1.0, 0.6, 1.0])

    def sigmoid(b: float) -> np.ndarray:
        u = np.linspace(0, 1, 9)
        base = start + np.outer(u, end - start)
        lift = np.sin(np.pi * u)[:, None] * np.array([-0.35, 0.55, 0.75]) * b  # medially, up and forward
        curls = sum(
            0.45 * b * np.exp(-(((u - cu) / 0.09) ** 2))[:, None] * cd / np.linalg.norm(cd)
            for cu, cd in zip(curl_u, curl_dir)
        )
        return base + lift + curls

    segs.append(_fit_length(sigmoid, lengths["sigmoid"], 0, 200))
    # descending: straight up the left flank to the splenic flexure, slightly posterior (retroperitoneal)
    d0 = segs[-1][-1]
    desc = lambda b: (
        d0
        + np.array([[0, 0, 0], [0.04, 0.5, -0.05], [0.02, 1.0, 0.02]]) * b
        + np.array(  # noqa: E731
            [[0, 0, 0], [rng_d[0], 0, rng_d[1]], [0, 0, 0]]
        )
    )
    rng_d = rng.normal(0, 6, 2)
    segs.append(_fit_length(desc, lengths["descending"], 0, 500))
    # transverse: from the splenic flexure (the highest point) across to the hepatic flexure, sagging down and
    # forward by whatever its length asks; the splenic flexure is the acute bend that ends the descending colon
    s0 = segs[-1][-1]
    width = rng.uniform(170, 220)
    s1 = s0 + np.array([-width, -rng.uniform(15, 35), rng.uniform(-5, 10)])
    extra_t = n_bends[1]  # acute bends of a redundant transverse colon
    v_u = np.sort(rng.uniform(0.3, 0.7, extra_t))

    def transverse(b: float) -> np.ndarray:
        u = np.linspace(0, 1, 11)
        base = s0 + np.outer(u, s1 - s0)
        hook = np.array([[0, 0, 0], [-8, 25, 25]] + [[0, 0, 0]] * 9, float)  # the splenic flexure's acute bend
        sag = np.sin(np.pi * u)[:, None] * np.array([0.0, -0.8, 0.6]) * b
        vee = sum(0.35 * b * np.exp(-(((u - vu) / 0.08) ** 2))[:, None] * np.array([0, -1.0, 0.3]) for vu in v_u)
        return base + hook + sag + vee

    segs.append(_fit_length(transverse, lengths["transverse"], 0, 300))
    # hepatic flexure, ascending colon down the right flank, cecum below it
    h0 = segs[-1][-1]
    asc = lambda b: h0 + np.array([[0, 0, 0], [-0.12, 0.12, -0.08], [-0.1, -0.5, -0.12], [-0.05, -1.0, -0.05]]) * b  # noqa: E731
    segs.append(_fit_length(asc, lengths["ascending"], 0, 500))
    c0 = segs[-1][-1]
    cec = lambda b: c0 + np.array([[0, 0, 0], [0.1, -0.5, 0.1], [0.2, -1.0, 0.15]]) * b  # noqa: E731
    segs.append(_fit_length(cec, lengths["cecum"], 0, 400))
    return segs, list(SEGMENTS)


def _arc_length_resample(centre: np.ndarray, ds: float, total: float) -> np.ndarray:
    """The polyline re-sampled every ``ds`` of its arc length by a cubic spline (a linear one kinks at every vertex),
    scaled to ``total``."""
    arc = np.r_[0, np.cumsum(np.linalg.norm(np.diff(centre, axis=0), axis=1))]
    keep = np.r_[True, np.diff(arc) > 0.2 * ds]  # near-duplicate points would kink the spline
    scale = total / arc[-1]
    s = np.arange(len(centre)) * ds
    return CubicSpline(arc[keep], centre[keep])(np.clip(s / scale, 0, arc[-1])) * scale


def _make_passable(centre: np.ndarray, radius: np.ndarray, ds: float, iterations: int = 60) -> np.ndarray:
    """A centreline a tube of ``radius`` can follow: bends no tighter than 1.15 radii (a tighter one folds the wall
    through itself) and distant parts of the colon kept a few millimetres apart (organs push each other aside,
    they do not interpenetrate). Smoothing where a bend is too tight, pushing apart where parts touch."""
    total = (len(centre) - 1) * ds
    c = gaussian_filter1d(centre, 3 / ds, axis=0, mode="nearest")
    sub = np.arange(0, len(c), max(1, int(5 / ds)))
    anchor = np.clip(np.arange(len(c)) * ds / 30.0, 0, 1)[:, None]  # the anus stays where it is

    def smooth_tight(c: np.ndarray, sigma_mm: float = 6.0) -> tuple[np.ndarray, bool]:
        t = np.gradient(c, axis=0) / ds
        t /= np.linalg.norm(t, axis=1, keepdims=True)
        curv = np.linalg.norm(np.gradient(t, axis=0), axis=1) / ds
        tight = curv * radius > 1 / 1.15
        tight[:20] = False
        if not tight.any():
            return c, False
        w = np.clip(3 * gaussian_filter1d(tight.astype(float), 15 / ds), 0, 1)[:, None]
        return c * (1 - w) + gaussian_filter1d(c, sigma_mm / ds, axis=0, mode="nearest") * w, True

    for _ in range(iterations):
        c, moved = smooth_tight(c)
        p = c[sub]
        d = p[:, None] - p[None]
        dist = np.linalg.norm(d, axis=-1)
        far = np.abs(sub[:, None] - sub[None]) * ds > 3 * (radius[sub][:, None] + radius[sub][None])
        need = radius[sub][:, None] + radius[sub][None] + 4.0
        close = far & (dist < need)
        if close.any():
            push = ((need - dist) * close / np.maximum(dist, 1e-6))[..., None] * d
            shift = 0.5 * push.sum(1)
            full = np.stack([np.interp(np.arange(len(c)), sub, shift[:, k]) for k in range(3)], 1)
            c = c + gaussian_filter1d(full, 10 / ds, axis=0, mode="nearest") * anchor
            moved = True
        c = _arc_length_resample(c, ds, total)
        if not moved:
            break
    for i in range(iterations):  # the last pushes may leave a bend too tight: smoothing only, ever wider
        c, moved = smooth_tight(c, 6.0 + i)
        if not moved:
            break
        c = _arc_length_resample(c, ds, total)
    return c


def _acute_bends(centre: np.ndarray, ds: float, window_mm: float = 40.0, min_gap_mm: float = 90.0) -> list[float]:
    """Arc lengths where the centreline turns by more than 90 degrees within ``window_mm`` each side: the
    acute-angle flexures as CT colonography counts them [Khashab09]."""
    k = int(window_mm / ds)
    t = np.gradient(centre, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    cosang = np.full(len(centre), 1.0)
    cosang[k:-k] = np.sum(t[: -2 * k] * t[2 * k :], axis=1)
    idx = np.flatnonzero(cosang < 0)
    bends: list[float] = []
    for i in idx:
        s = i * ds
        if bends and s - bends[-1] < min_gap_mm:
            if cosang[i] < cosang[int(bends[-1] / ds)]:
                bends[-1] = s
            continue
        bends.append(s)
    return bends


def _draw_folds(
    rng: np.random.Generator, boundaries: np.ndarray, radius_at, flexures: dict[str, float], taeniae_phase: float
) -> list[Fold]:
    """Haustral folds row by row (the three haustral rows between the taeniae), each fold its own crescent."""
    folds: list[Fold] = []
    s_sig0, s_sig1 = boundaries[1], boundaries[2]
    for row in range(3):
        centre_theta = taeniae_phase + (row + 0.5) * 2 * np.pi / 3  # midway between two taeniae
        s = boundaries[1] + rng.uniform(0, 15)
        while True:
            seg = SEGMENTS[int(np.clip(np.searchsorted(boundaries, s, side="right") - 1, 0, 5))]
            if seg == "rectum":
                s += 10
                continue
            gap = rng.gamma(4.0, FOLD_SPACING[seg] / 4.0)
            s += gap
            if s > boundaries[6] - 25:  # the cecal pole is smooth
                break
            seg = SEGMENTS[int(np.clip(np.searchsorted(boundaries, s, side="right") - 1, 0, 5))]
            presence = FOLD_PRESENCE.get(seg, 0.0)
            if seg == "sigmoid":  # fading along the sigmoid, none in its distal fifth
                frac = (s - s_sig0) / (s_sig1 - s_sig0)
                presence *= float(np.clip((frac - 0.2) / 0.8, 0, 1))
            near_flexure = min(abs(s - flexures["hepatic"]), abs(s - flexures["splenic"])) < FLEXURE_ZONE_MM
            if rng.random() >= presence:
                continue
            mean, sd = FOLD_HEIGHT[seg]
            h = float(rng.normal(mean, sd))
            while h < 1.0:  # a truncated normal: a fold lower than 1 mm is not a fold
                h = float(rng.normal(mean, sd))
            if near_flexure:
                h *= 1.3
            h = min(h, FOLD_MAX_FRACTION * radius_at(s))
            crosses = rng.random() < (0.3 if near_flexure else 0.12)  # a fold that runs across a taenia
            half_span = (np.pi / 3) * rng.uniform(0.65, 1.0) * (1.8 if crosses else 1.0)
            folds.append(
                Fold(
                    s=float(s),
                    theta=float(centre_theta + rng.normal(0, 0.12) + (np.pi / 3 if crosses else 0.0)),
                    half_span=float(half_span),
                    height=h,
                    half_thickness=float(rng.uniform(*FOLD_HALF_THICKNESS)),
                    tilt=float(rng.normal(0, 6.0 if near_flexure else 2.0)),
                )
            )
    # the rectal valves: shelves across about half the circumference, left or right
    for s, side, frac in RECTAL_VALVES:
        theta = taeniae_phase + (0.0 if side == "left" else np.pi)  # a body side, fixed per patient
        folds.append(
            Fold(
                s=s + float(rng.normal(0, 6)),
                theta=float(theta),
                half_span=float(np.pi * 0.55),
                height=frac * radius_at(s),
                half_thickness=float(rng.uniform(2.5, 3.5)),
                tilt=0.0,
            )
        )
    folds.sort(key=lambda f: f.s)
    return folds


def _draw_landmarks(rng: np.random.Generator, boundaries: np.ndarray, length: float, radius_at) -> list[Landmark]:
    marks = []
    # the ileocecal valve: a thick lipped fold on the medial wall at the cecum's top [Cotton]
    s_icv = boundaries[5] + rng.uniform(8, 18)
    marks.append(
        Landmark(
            "ileocecal_valve", float(s_icv), float(rng.uniform(0, 2 * np.pi)), 13.0, float(0.35 * radius_at(s_icv))
        )
    )
    # the appendiceal orifice: a small pit near the cecal pole where the taeniae converge [Cotton]
    marks.append(Landmark("appendix", float(length - rng.uniform(8, 14)), float(rng.uniform(0, 2 * np.pi)), 4.0, -3.0))
    for _ in range(int(rng.poisson(POLYPS_PER_PATIENT))):
        s = float(rng.uniform(boundaries[0] + 40, length - 30))
        size = float(rng.uniform(*POLYP_SIZE_MM))
        marks.append(Landmark("polyp", s, float(rng.uniform(0, 2 * np.pi)), size / 2, 0.7 * size))
    for _ in range(int(rng.poisson(DIVERTICULA_PER_PATIENT))):
        seg = 1 if rng.random() < 0.7 else 2  # sigmoid, else descending
        s = float(rng.uniform(boundaries[seg], boundaries[seg + 1]))
        marks.append(Landmark("diverticulum", s, float(rng.uniform(0, 2 * np.pi)), float(rng.uniform(2.0, 4.0)), -4.0))
    return marks


def make_anatomical_patient(seed: int, length_mm: float | None = None, ds: float = 1.0) -> AnatomicalPatient:
    """The patient of phantom version 2 for ``seed``: centreline, segment lengths and radii, folds, landmarks."""
    rng = np.random.default_rng([seed, 20])
    mean, sd, lo, hi = TOTAL_LENGTH
    total = float(length_mm) if length_mm is not None else float(np.clip(rng.normal(mean, sd), lo, hi))
    if length_mm is not None and total < 300:
        raise ValueError(f"phantom version 2 needs a colon of at least 300 mm (got {total:g})")
    lengths = _segment_lengths(rng, total)
    # acute flexures at [Khashab09]'s rate per metre; four are fixed (sigmoid-descending, splenic, hepatic and the
    # cecum's turn), the others are loops of the mobile segments, three in five in the sigmoid
    n_acute = int(round(rng.normal(ACUTE_FLEXURES_PER_M * total / 1000, 2.4 * total / 1895)))
    extra = max(0, n_acute - 4)
    in_sigmoid = int(rng.binomial(extra, 0.6))
    segs, _ = _centreline_controls(rng, lengths, (in_sigmoid, extra - in_sigmoid))
    # one spline through every segment's points (junctions shared), re-sampled by arc length
    pts = np.concatenate([segs[0]] + [sg[1:] for sg in segs[1:]])
    knots = np.cumsum([0] + [len(sg) - 1 for sg in segs])
    chord = np.r_[0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
    spline = CubicSpline(chord, pts, bc_type="natural")
    fine_u = np.linspace(0, chord[-1], 40000)
    fine = spline(fine_u)
    arc = np.r_[0, np.cumsum(np.linalg.norm(np.diff(fine, axis=0), axis=1))]
    scale = total / arc[-1]  # the joined spline differs from the pieces by a little: keep the drawn total exactly
    s = np.arange(0, total + 1e-9, ds)
    centre = np.stack([np.interp(s / scale, arc, fine[:, k]) for k in range(3)], axis=1) * scale
    boundaries = np.interp(chord[knots], fine_u, arc) * scale
    boundaries[0], boundaries[-1] = 0.0, total
    region = np.clip(np.searchsorted(boundaries, s, side="right") - 1, 0, len(SEGMENTS) - 1)
    patient_scale = rng.normal(1.0, 0.08)
    radii = np.array([SEGMENT_RADII[k] for k in SEGMENTS]) * patient_scale * rng.normal(1.0, 0.06, len(SEGMENTS))
    k = int(40 / ds) | 1
    radius = np.convolve(np.pad(radii[region], k // 2, mode="edge"), np.ones(k) / k, mode="valid")
    centre = _make_passable(centre, radius, ds)
    tangent = np.gradient(centre, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    n1, n2 = _parallel_transport(tangent)
    cap = radius[-1]
    t = np.clip((s - (s[-1] - cap)) / cap, 0, 1)  # closed at the last sample: the pole has no hole
    radius = radius * np.sqrt(np.clip(1 - t**2, 0.0004, 1))
    t0 = np.clip((15.0 - s) / 15.0, 0, 1)
    radius = radius * np.sqrt(np.clip(1 - t0**2, 0.0004, 1))
    # the taeniae: distinct from the cecum to the upper sigmoid, fading over the sigmoid, none in the rectum
    sig0, sig1 = boundaries[1], boundaries[2]
    taenia = np.clip((s - sig0) / (0.6 * (sig1 - sig0)), 0, 1)
    triangle = np.convolve(np.pad(np.where(region == 3, TRANSVERSE_TRIANGLE, 0.0), k // 2, mode="edge"), np.ones(k) / k,
                           mode="valid")  # fmt: skip

    def radius_at(x: float) -> float:
        return float(np.interp(x, s, radius))

    flexures = {"splenic": float(boundaries[3]), "hepatic": float(boundaries[4])}
    taeniae_phase = float(rng.uniform(0, 2 * np.pi))
    folds = _draw_folds(rng, boundaries, radius_at, flexures, taeniae_phase)
    landmarks = _draw_landmarks(rng, boundaries, total, radius_at)
    return AnatomicalPatient(
        seed=seed,
        length=total,
        s=s,
        centre=centre,
        tangent=tangent,
        normal1=n1,
        normal2=n2,
        radius=radius,
        fold_phase=np.zeros_like(s),
        fold_depth=np.zeros_like(s),
        taeniae_phase=taeniae_phase,
        boundaries=boundaries,
        folds=folds,
        landmarks=landmarks,
        taenia_strength=taenia,
        triangle=triangle,
        flexures=flexures,
        acute_flexures=_acute_bends(centre, ds),
        segment_lengths={k: float(boundaries[i + 1] - boundaries[i]) for i, k in enumerate(SEGMENTS)},
    )


def anatomy_record(patient: AnatomicalPatient) -> dict:
    """What the patient drew, for phantom.json and the realism report (docs/phantom.md)."""
    heights: dict[str, list[float]] = {}
    for f in patient.folds:
        heights.setdefault(SEGMENTS[int(patient.region_of(f.s))], []).append(round(f.height, 2))
    return {
        "length_mm": round(patient.length, 1),
        "segment_lengths_mm": {k: round(v, 1) for k, v in patient.segment_lengths.items()},
        "acute_flexures_mm": [round(s, 1) for s in patient.acute_flexures],
        "flexures_mm": {k: round(v, 1) for k, v in patient.flexures.items()},
        "fold_heights_mm": heights,
        "landmarks": [
            {"kind": m.kind, "s_mm": round(m.s, 1), "theta": round(m.theta, 3), "size_mm": round(m.size, 1)}
            for m in patient.landmarks
        ],
    }
