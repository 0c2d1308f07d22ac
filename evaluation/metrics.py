"""Retrieval metrics: average precision over the full ranking, mAP, recall@k.

Rules (documented for reproducibility):
- Ties are broken pessimistically: among equal similarities, non-positives rank before positives, so a
  model gets no credit from ties (a constant descriptor scores the lowest possible AP).
- Queries without positives have AP = NaN and are excluded from mAP and recall@k; their count is returned.
- AP is ``trapezoidal`` by default, as cirtorch computes it (Radenović et al., the paper's "mAP as in"): the
  area under the PR curve by trapezoids between consecutive positives. ``non_interpolated`` is the mean of
  the precisions at each positive (TREC-style); it is lower by the half-steps the trapezoids add.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from colonmapper.conf import load_conf

_AP = load_conf("eval", "ap")  # the paper's (cirtorch's) trapezoidal rule

AP_MODES = ("trapezoidal", "non_interpolated")


def _ranks_of_positives(sim_row: np.ndarray, positives: np.ndarray) -> np.ndarray:
    """0-based ranks of the positives in the ranking by descending similarity, ties pessimistic."""
    is_pos = np.zeros(len(sim_row), bool)
    is_pos[positives] = True
    order = np.lexsort((is_pos, -sim_row))  # primary: -sim ascending; secondary: negatives (False) first
    return np.flatnonzero(is_pos[order])


def average_precision(sim_row: np.ndarray, positives: Sequence[int], ap: str = _AP) -> float:
    """AP of one query (NaN without positives); ``ap`` one of ``AP_MODES``."""
    pos = np.unique(np.asarray(positives, dtype=np.int64))
    if len(pos) == 0:
        return float("nan")
    ranks = _ranks_of_positives(np.asarray(sim_row, dtype=np.float64), pos).astype(np.float64)
    j = np.arange(len(ranks), dtype=np.float64)
    after = (j + 1) / (ranks + 1)  # precision just after the j-th positive
    if ap == "non_interpolated":
        return float(after.mean())
    if ap == "trapezoidal":
        before = np.where(ranks == 0, 1.0, j / np.maximum(ranks, 1))  # precision just before it
        return float(((before + after) / 2).mean())
    raise ValueError(f"ap='{ap}': expected one of {', '.join(AP_MODES)}")


def mean_average_precision(
    similarity: np.ndarray, positives: Sequence[Sequence[int]], ap: str = _AP
) -> tuple[float, np.ndarray]:
    """mAP over queries with positives and the per-query AP (NaN where a query has none).

    ``similarity`` is (Q, N); ``positives[q]`` holds the database indices of query q's positives.
    """
    similarity = np.asarray(similarity)
    if similarity.ndim != 2 or similarity.shape[0] != len(positives):
        raise ValueError(f"similarity {similarity.shape} does not match {len(positives)} queries")
    aps = np.array([average_precision(similarity[q], positives[q], ap) for q in range(len(positives))])
    valid = ~np.isnan(aps)
    return (float(aps[valid].mean()) if valid.any() else float("nan")), aps


def recall_per_query(
    similarity: np.ndarray, positives: Sequence[Sequence[int]], ks: Sequence[int] = (1, 5, 10)
) -> dict[int, np.ndarray]:
    """Per query and k: 1.0 when a positive is among its top-k (ties pessimistic), 0.0 when not, NaN for a query
    without positives (the suite's records keep these, to resample them)."""
    similarity = np.asarray(similarity, dtype=np.float64)
    out = {k: np.full(len(positives), np.nan) for k in ks}
    for q, pos in enumerate(positives):
        pos = np.unique(np.asarray(pos, dtype=np.int64))
        if len(pos) == 0:
            continue
        first = _ranks_of_positives(similarity[q], pos)[0]
        for k in ks:
            out[k][q] = float(first < k)
    return out


def recall_at_k(
    similarity: np.ndarray, positives: Sequence[Sequence[int]], ks: Sequence[int] = (1, 5, 10)
) -> dict[int, float]:
    """Fraction of queries (with positives) that have a positive among their top-k, for each k."""
    per = recall_per_query(similarity, positives, ks)
    return {k: (float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")) for k, v in per.items()}


def similarity_matrix(queries: np.ndarray, database: np.ndarray, device: str = "cpu") -> np.ndarray:
    """Exact dot-product similarities (Q, N), on CPU (numpy matmul) or a torch device."""
    if device == "cpu":
        return np.asarray(queries, np.float32) @ np.asarray(database, np.float32).T
    import torch  # only for device=cuda/mps: localize and the CPU path import no torch

    q = torch.as_tensor(queries, device=device)
    d = torch.as_tensor(database, device=device)
    return (q @ d.T).cpu().numpy()
