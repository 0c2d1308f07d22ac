"""The filter's probabilistic model, pure numpy: the linear-colon transition and the fitted likelihoods.

The transition ``p(S_t=i | S_t-1=j) = (1-alpha)/|N_j|`` for ``|i-j| <= m`` and ``alpha/(n-|N_j|)`` otherwise
(``N_j`` the nodes within m of j, fewer at the map ends) is banded plus uniform, so one prediction is
two windowed sums by cumulative sums: O(n), never an n x n matrix.

Shared core, not the localization stage's own: ``colonmapper calibrate`` fits the likelihood and the transition on
training data with these same functions that the filter (``localization/bayes.py``) runs.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np


def window_sum(x: np.ndarray, radius: int) -> np.ndarray:
    """sum_{|k-i| <= radius} x_k, truncated at the ends: a 'same' convolution with ones, whose zero padding adds
    nothing (the window never wraps); a cumulative sum where the map is shorter than the window."""
    n = len(x)
    if radius == 0:
        return np.asarray(x, np.float64).copy()
    if n >= 2 * radius + 1:  # one C loop, no index arrays: the filter's step runs this twice per frame
        return np.convolve(np.asarray(x, np.float64), np.ones(2 * radius + 1), mode="same")
    c = np.concatenate([[0.0], np.cumsum(x)])
    i = np.arange(n)
    return c[np.minimum(i + radius + 1, n)] - c[np.maximum(i - radius, 0)]


def near_counts(n: int, m: int) -> np.ndarray:
    """|N_j|: how many nodes lie within m of node j."""
    i = np.arange(n)
    return np.minimum(i + m, n - 1) - np.maximum(i - m, 0) + 1


def transition_weights(n: int, alpha: float = 0.05, m: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Per source node j: the mass it gives each node within m, and each node beyond (they depend on n only)."""
    counts = near_counts(n, m)
    far = n - counts
    near_w = np.where(far > 0, (1 - alpha), 1.0) / counts  # with no far nodes all mass stays near
    far_w = np.where(far > 0, alpha / np.maximum(far, 1), 0.0)
    return near_w, far_w


def predict(
    prior: np.ndarray,
    alpha: float = 0.05,
    m: int = 2,
    counts: np.ndarray | None = None,
    weights: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """One prediction step with the linear-colon transition model, O(n). ``weights``: :func:`transition_weights`
    computed once for the map (``counts`` is kept for callers that pass it)."""
    near_w, far_w = transition_weights(len(prior), alpha, m) if weights is None else weights
    a = near_w * prior
    b = far_w * prior
    return window_sum(a, m) + (b.sum() - window_sum(b, m))


def transition_matrix(n: int, alpha: float = 0.05, m: int = 2) -> np.ndarray:
    """The dense matrix T[i, j] = p(i | j), for tests and small maps only."""
    counts = near_counts(n, m)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    near = np.abs(i - j) <= m
    far = n - counts
    T = np.where(
        near,
        np.where(far > 0, 1 - alpha, 1.0) / counts[None, :],
        np.where(far > 0, alpha / np.maximum(far, 1), 0.0)[None, :],
    )
    return T


def tempered_likelihood(scores: np.ndarray, tau: float, floor: float = 1e-3, top_k: int | None = None) -> np.ndarray:
    """exp((s - max s) / tau), floored: score differences kept at the descriptor's own scale (a GeM's top scores lie
    within a few hundredths of each other, where the paper's rule makes them all alike). ``top_k``: nodes outside
    the k best get the floor. The floor keeps one frame from zeroing a node's belief."""
    scores = np.asarray(scores, np.float64)
    if top_k is not None and top_k < len(scores):  # O(n): only the k best are found, not a full sort
        top = np.argpartition(-scores, top_k - 1)[:top_k]
        lik = np.zeros(len(scores))
        lik[top] = np.exp((scores[top] - scores[top].max()) / tau)
    else:
        lik = np.exp((scores - scores.max()) / tau)
    return np.maximum(lik, floor)


def rank_likelihood(scores: np.ndarray, table: Sequence[float], floor: float = 1e-3) -> np.ndarray:
    """p(true node | its rank among the frame's node scores), a table fitted on training data (rank 0 the best;
    ranks past the table take its last value)."""
    table = np.asarray(table, np.float64)
    scores = np.asarray(scores)
    lik = np.full(len(scores), max(float(table[-1]), floor))
    head = min(len(table) - 1, len(scores))  # ranks the table tells apart; every later one takes its last value
    if head:
        top = np.argpartition(-scores, head - 1)[:head] if head < len(scores) else np.arange(len(scores))
        top = top[np.argsort(-scores[top], kind="stable")]
        lik[top] = np.maximum(table[:head], floor)
    return lik
