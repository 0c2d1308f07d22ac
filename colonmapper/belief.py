"""The filter's probabilistic model, pure numpy: the linear-colon transition and every likelihood
(the paper's top-k rule, the calibrated, tempered and rank ones).

The transition ``p(S_t=i | S_t-1=j) = (1-alpha)/|N_j|`` for ``|i-j| <= m`` and ``alpha/(n-|N_j|)`` otherwise
(``N_j`` the nodes within m of j, fewer at the map ends) is banded plus uniform, so one prediction is
two windowed sums by cumulative sums: O(n), never an n x n matrix.

Shared core, not the localization stage's own: ``colonmapper calibrate`` fits the likelihood and the transition on
training data with these same functions that the filter (``localization/bayes.py``) runs.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from colonmapper.conf import load_conf
from colonmapper.errors import ColonMapperError

_FILTER = load_conf("filter/default")  # the transition's alpha and m, the likelihoods' top_k, rest and floor
_CALIBRATED_FLOOR = load_conf("calibrate", "calibration.floor")  # conf/calibrate.yaml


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


def transition_weights(n: int, alpha: float = _FILTER["alpha"], m: int = _FILTER["m"]) -> tuple[np.ndarray, np.ndarray]:
    """Per source node j: the mass it gives each node within m, and each node beyond (they depend on n only)."""
    counts = near_counts(n, m)
    far = n - counts
    near_w = np.where(far > 0, (1 - alpha), 1.0) / counts  # with no far nodes all mass stays near
    far_w = np.where(far > 0, alpha / np.maximum(far, 1), 0.0)
    return near_w, far_w


def predict(
    prior: np.ndarray,
    alpha: float = _FILTER["alpha"],
    m: int = _FILTER["m"],
    counts: np.ndarray | None = None,
    weights: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """One prediction step with the linear-colon transition model, O(n). ``weights``: :func:`transition_weights`
    computed once for the map (``counts`` is kept for callers that pass it)."""
    near_w, far_w = transition_weights(len(prior), alpha, m) if weights is None else weights
    a = near_w * prior
    b = far_w * prior
    return window_sum(a, m) + (b.sum() - window_sum(b, m))


def transition_matrix(n: int, alpha: float = _FILTER["alpha"], m: int = _FILTER["m"]) -> np.ndarray:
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


def paper_likelihood(
    scores: np.ndarray,
    top_k: int = _FILTER["top_k"],
    rest: float = _FILTER["rest"],
    *,
    score_threshold: float,
    low_score: float,
) -> np.ndarray:
    """The paper's likelihood: keep the top-k node scores, the rest ``rest``; top-k scores below
    ``score_threshold`` become ``low_score`` (the checkpoint's thresholds or the paper's for its head:
    :mod:`colonmapper.thresholds`)."""
    n = len(scores)
    lik = np.full(n, rest, dtype=np.float64)
    k = min(top_k, n)
    top = np.argpartition(-scores, k - 1)[:k] if k < n else np.arange(n)
    lik[top] = np.where(scores[top] < score_threshold, low_score, scores[top])
    return lik


def calibrated_likelihood(scores: np.ndarray, table: dict) -> np.ndarray:
    """p(same place | node score) by the monotone fit stored in a checkpoint (``table``: ``scores``, ``p_same``),
    kept inside [``floor``, 1 - ``floor``] so that no single frame can zero a node's belief."""
    if not table or "scores" not in table:
        raise ColonMapperError("likelihood=calibrated needs a calibrated checkpoint (colonmapper calibrate)")
    floor = float(table.get("floor", _CALIBRATED_FLOOR))  # a table written before floor was stored
    p = np.interp(scores, np.asarray(table["scores"], np.float64), np.asarray(table["p_same"], np.float64))
    return np.clip(p, floor, 1.0 - floor)


def tempered_likelihood(
    scores: np.ndarray, tau: float, floor: float = _FILTER["likelihood_floor"], top_k: int | None = None
) -> np.ndarray:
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


def rank_likelihood(
    scores: np.ndarray, table: Sequence[float], floor: float = _FILTER["likelihood_floor"]
) -> np.ndarray:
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
