"""Endoscope masks: the valid-pixel region (circular field of view, no black corners).

One API used by COLMAP feature extraction, the matchers and descriptor extraction: masks are
``(H, W)`` uint8 arrays, 255 where pixels are valid.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

import cv2
import numpy as np

from colonmapper.errors import ColonMapperError


def estimate_mask(frames: Iterable[np.ndarray], threshold: int = 12, erode: int = 2) -> np.ndarray:
    """Estimate the valid region from a sample of RGB frames.

    A pixel is valid when it is brighter than ``threshold`` in at least a quarter of the samples
    (the black corners stay black in all of them); the largest connected component is kept and
    holes are filled, then the mask is eroded by ``erode`` pixels to drop the dim rim.
    """
    stack = [np.asarray(f).max(axis=2) if np.asarray(f).ndim == 3 else np.asarray(f) for f in frames]
    if not stack:
        raise ColonMapperError("cannot estimate a mask from zero frames")
    bright = (np.stack(stack) > threshold).mean(axis=0) >= 0.25
    mask = bright.astype(np.uint8) * 255
    n, cc, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n > 1:
        largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        mask = np.where(cc == largest, 255, 0).astype(np.uint8)
    # fill holes: flood the outside from the border, everything else is inside
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    filled = np.zeros_like(mask)
    cv2.drawContours(filled, contours, -1, 255, thickness=cv2.FILLED)
    return erode_mask(filled, erode)


def erode_mask(mask: np.ndarray, margin: int) -> np.ndarray:
    if margin <= 0:
        return mask
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin + 1, 2 * margin + 1))
    return cv2.erode(mask, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0)


def load_mask(path: str | Path, shape: tuple[int, int] | None = None, erode: int = 0) -> np.ndarray:
    """Load a mask PNG (non-zero = valid); with ``shape=(H, W)`` a size mismatch is an error."""
    path = Path(path)
    if not path.is_file():
        raise ColonMapperError(f"{path}: mask file not found")
    mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if mask is None:
        raise ColonMapperError(f"{path}: mask is not a readable image")
    if shape is not None and tuple(mask.shape) != tuple(shape):
        raise ColonMapperError(f"{path}: mask is {mask.shape[1]}x{mask.shape[0]} but frames are {shape[1]}x{shape[0]}")
    return erode_mask(np.where(mask > 0, 255, 0).astype(np.uint8), erode)


def resolve_mask(spec: str | None, sequence, erode: int = 2, samples: int = 20) -> np.ndarray | None:
    """``spec``: None/'none' (no mask), 'auto' (estimate from the sequence, or its shipped mask.png), or a PNG path."""
    if spec is None or str(spec).lower() in ("none", "null", ""):
        return None
    shape = sequence.image_shape
    if str(spec).lower() == "auto":
        shipped = Path(sequence.root) / "mask.png"
        if shipped.is_file():
            return load_mask(shipped, shape, erode)
        ids = sequence.frame_ids[np.linspace(0, len(sequence) - 1, min(samples, len(sequence))).astype(int)]
        return estimate_mask((sequence.read(int(i)) for i in ids), erode=erode)
    return load_mask(spec, shape, erode)


def resize_mask(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize to ``(W, H)`` keeping it binary."""
    return np.where(cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST) > 0, 255, 0).astype(np.uint8)
