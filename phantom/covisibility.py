"""Ground-truth covisibility from the phantom's per-frame coverage of material coordinates.

Two frames are covisible when they see the same tissue: the overlap of their occupied (s, theta) bins,
``|A & B| / min(|A|, |B|)``. Material coordinates are attached to the tissue, so this holds across
explorations of one patient despite their different deformations.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from colonmapper.errors import ColonMapperError
from colonmapper.outputs import load_npz


def load_coverage(seq_dir: str | Path, min_fraction: float = 0.004) -> tuple[np.ndarray, np.ndarray]:
    """Frame ids and binary occupancy (N, B): a bin counts when it holds >= ``min_fraction`` of the hit pixels."""
    path = Path(seq_dir) / "coverage.npz"
    if not path.is_file():
        raise ColonMapperError(f"{path}: no ground-truth coverage (only phantom sequences carry one)")
    z = load_npz(path)
    counts = z["counts"].astype(np.float32)
    tot = counts.sum(1, keepdims=True)
    occ = (counts >= np.maximum(min_fraction * tot, 1)) & (tot > 0)
    return z["frame_ids"].astype(np.int64), occ


def _overlap(inter: np.ndarray, size_a: np.ndarray, size_b: np.ndarray) -> np.ndarray:
    """``|A & B| / min(|A|, |B|)``, 0 where a frame sees nothing."""
    denom = np.minimum(size_a, size_b)
    return np.where(denom > 0, inter / np.maximum(denom, 1), 0.0)


def covisibility(occ_a: np.ndarray, occ_b: np.ndarray) -> np.ndarray:
    """Overlap in [0, 1] between every frame of A and of B, (Na, Nb), by one matrix product."""
    a = occ_a.astype(np.float32)
    b = occ_b.astype(np.float32)
    return _overlap(a @ b.T, a.sum(1)[:, None], b.sum(1)[None, :])


def paired_covisibility(occ_a: np.ndarray, occ_b: np.ndarray) -> np.ndarray:
    """Overlap in [0, 1] of row i of A with row i of B, (N,): the diagonal of :func:`covisibility` without the
    N x N product."""
    a = occ_a.astype(np.float32)
    b = occ_b.astype(np.float32)
    return _overlap((a * b).sum(1), a.sum(1), b.sum(1))
