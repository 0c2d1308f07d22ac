"""Tissue texture baked per patient into an (s, theta) atlas, and per-exploration appearance changes."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


def _periodic_noise(rng: np.random.Generator, rows: int, cols: int, cell_rows: int, cell_cols: int) -> np.ndarray:
    """Band-limited noise in [-1, 1], periodic in columns (theta), by bicubic upsampling of a random grid."""
    gr = max(2, rows // cell_rows + 3)
    gc = max(3, cols // cell_cols)
    grid = rng.uniform(-1, 1, (gr, gc)).astype(np.float32)
    grid = np.concatenate([grid[:, -2:], grid, grid[:, :2]], axis=1)  # wrap in theta
    up_c = cols / gc
    big = cv2.resize(grid, (int(round((gc + 4) * up_c)), int(round(gr * cell_rows))), interpolation=cv2.INTER_CUBIC)
    off = int(round(2 * up_c))
    return np.clip(big[:rows, off : off + cols], -1, 1)


@dataclass
class TextureAtlas:
    """Per-patient texture layers over material coordinates: rows = s (``ds`` mm), cols = theta in [0, 2pi)."""

    ds: float
    fbm: np.ndarray
    vessels: np.ndarray
    spots: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return self.fbm.shape


def bake_atlas(rng: np.random.Generator, length_mm: float, ds: float = 0.25, cols: int = 768) -> TextureAtlas:
    """Contrast at several scales: fbm (mucosa), ridged noise (vessels), blobs (spots)."""
    rows = int(np.ceil(length_mm / ds)) + 2
    fbm = np.zeros((rows, cols), np.float32)
    # strong fine octaves: the mucosa must carry SIFT-scale contrast (COLMAP needs it)
    for cell, amp in ((160, 0.5), (64, 0.45), (24, 0.45), (10, 0.5), (5, 0.45)):
        fbm += amp * _periodic_noise(rng, rows, cols, cell, cell)
    fbm = np.clip(fbm / 1.2, -1, 1)
    vessels = np.zeros((rows, cols), np.float32)
    for cell, w in ((48, 1.0), (18, 0.7), (8, 0.45)):
        n = _periodic_noise(rng, rows, cols, cell, cell)
        vessels = np.maximum(vessels, w * (1 - np.abs(n)) ** 10)
    pts = np.zeros((rows, cols), np.float32)
    k = int(rows * cols / 250)
    pts[rng.integers(0, rows, k), rng.integers(0, cols, k)] = rng.uniform(0.5, 1.0, k)
    spots = cv2.GaussianBlur(pts, (0, 0), 2.0)
    spots /= spots.max() + 1e-6
    return TextureAtlas(ds=ds, fbm=fbm, vessels=vessels, spots=spots)


@dataclass
class Appearance:
    """What changes between two explorations of one patient ("two weeks later")."""

    tint: np.ndarray  # (3,) multiplier
    vessel_visibility: float
    light_power: float
    gain: float
    specular: float

    def albedo_atlas(self, atlas: TextureAtlas) -> np.ndarray:
        base = np.array([0.86, 0.46, 0.40], np.float32) * self.tint
        vessel_color = np.array([0.35, 0.85, 0.85], np.float32)  # absorbed in G and B: dark red lines
        spot_color = np.array([0.5, 0.8, 0.8], np.float32)
        alb = base[None, None] * (0.62 + 0.55 * atlas.fbm[..., None])
        alb = alb - self.vessel_visibility * atlas.vessels[..., None] * vessel_color * alb
        alb = alb - 0.9 * atlas.spots[..., None] * spot_color * alb
        return np.clip(alb, 0.02, 1.0).astype(np.float32)


def make_appearance(rng: np.random.Generator, vary: bool = True) -> Appearance:
    if not vary:
        return Appearance(np.ones(3, np.float32), 1.0, 1.0, 1.0, 0.6)
    return Appearance(
        tint=rng.uniform(0.9, 1.1, 3).astype(np.float32),
        vessel_visibility=float(rng.uniform(0.6, 1.2)),
        light_power=float(rng.uniform(0.8, 1.2)),
        gain=float(rng.uniform(0.85, 1.15)),
        specular=float(rng.uniform(0.3, 0.9)),
    )
