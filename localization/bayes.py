"""The Bayes filter over map nodes (linear-colon transition, top-k likelihood, reject node, p_sum window).

The transition model and the fitted likelihoods are :mod:`colonmapper.belief` (shared with the calibration that
fits them); this module is the streaming filter, the paper's likelihood and the decisions.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from colonmapper.belief import (
    calibrated_likelihood,
    near_counts,
    paper_likelihood,
    predict,
    rank_likelihood,
    tempered_likelihood,
    transition_weights,
    window_sum,
)
from colonmapper.conf import load_conf
from colonmapper.errors import ColonMapperError
from colonmapper.schema import DECISIONS, LIKELIHOODS, REJECT_RULES
from colonmapper.thresholds import PAPER_THRESHOLDS

#: Paper defaults per aggregation: likelihood low-score threshold/value and single-image acceptance (from the
#: one table of the paper's thresholds, ``colonmapper.thresholds``).
PAPER_FILTER_THRESHOLDS = {agg: {k: v for k, v in th.items() if k != "s_skip"} for agg, th in PAPER_THRESHOLDS.items()}
# the CLI's filter settings (conf/localize.yaml) are the defaults below
FILTER_DEFAULTS = load_conf("filter/default")
_NETVLAD = PAPER_FILTER_THRESHOLDS[
    "netvlad"
]  # the thresholds that conf leaves to the checkpoint: the paper's NetVLAD ones


def node_scores(descriptors: np.ndarray, image_desc: np.ndarray, node_ptr: np.ndarray) -> np.ndarray:
    """Node scores, the best dot product over each node's images: (n,) for one descriptor, (F, n) for F of them.

    One product with all map images, then a segmented max (a node's images are contiguous, ``node_ptr`` bounds
    them). The one place node scores are computed: the filter, the runner and the baselines use it.
    """
    return np.maximum.reduceat(np.asarray(descriptors, np.float32) @ image_desc.T, node_ptr[:-1], axis=-1)


def retrieved_node_scores(scores: np.ndarray, ids: np.ndarray, node_ptr: np.ndarray) -> np.ndarray:
    """Node scores (F, n) from each descriptor's k best map images (an index's answer, best first): a node's best
    retrieved image, and for a node none of whose images came back, the lowest retrieved score (its true score is
    at most that). With k >= 7 x the largest node, the top-7 nodes the likelihood keeps are exact ones."""
    n = len(node_ptr) - 1
    image_node = np.repeat(np.arange(n), np.diff(node_ptr))
    found = ids >= 0
    floor = np.where(found, scores, np.inf).min(1)
    out = np.repeat(floor[:, None], n, 1).astype(np.float32)
    rows = np.repeat(np.arange(len(ids)), ids.shape[1])[found.ravel()]
    np.maximum.at(out, (rows, image_node[ids[found]]), scores[found])
    return out


def reject_test(scores: np.ndarray, reject_scores: np.ndarray, k: int = 3) -> bool:
    """The paper's reject node: the mean of the top-k reject-image scores beats the mean of the top-k node scores."""
    return top_mean(scores, k) < top_mean(reject_scores, k)


def top_mean(x: np.ndarray, k: int = 3) -> float:
    k = min(k, len(x))
    return float(np.partition(x, len(x) - k)[len(x) - k :].mean())


def initial_belief(n: int, initial: str = FILTER_DEFAULTS["initial"]) -> np.ndarray:
    """The belief before the first frame: ``uniform``, or ``node:K`` (the authors' scripts: every node 1/n,
    node K set to 0.9, then normalised; K may be negative, counted from the last node as Python does)."""
    p = np.full(n, 1.0 / n)
    if initial == "uniform":
        return p
    if not initial.startswith("node:"):
        raise ColonMapperError(f"initial='{initial}': expected uniform or node:K")
    try:
        k = int(initial[5:])
    except ValueError:
        raise ColonMapperError(f"initial='{initial}': K must be an integer node index") from None
    if not -n <= k < n:
        raise ColonMapperError(f"initial='{initial}': the map has {n} nodes")
    p[k] = 0.9
    return p / p.sum()


def decide(posterior: np.ndarray, p_sum: np.ndarray, w: int, decision: str) -> tuple[int, float]:
    """Which node to report and its acceptance score.

    ``p_sum`` (the paper): the node of highest summed probability, scored by that sum. Its window is truncated
    at the map ends, so it never reports one of the first or last ``w`` nodes.
    ``posterior``: the posterior's mode, scored by the p_sum around it.
    ``window_mode``: scored by the highest p_sum, reporting the posterior's mode inside that winning window
    (the map ends can be reported).
    """
    if decision == "p_sum":
        best = int(np.argmax(p_sum))
        return best, float(p_sum[best])
    if decision == "posterior":
        best = int(np.argmax(posterior))
        return best, float(p_sum[best])
    if decision == "window_mode":
        centre = int(np.argmax(p_sum))
        lo, hi = max(0, centre - w), min(len(posterior), centre + w + 1)
        return lo + int(np.argmax(posterior[lo:hi])), float(p_sum[centre])
    raise ColonMapperError(f"decision='{decision}': expected one of {', '.join(DECISIONS)}")


@dataclass
class StepResult:
    posterior: np.ndarray
    p_sum: np.ndarray
    node: int  # the reported node (see ``decide``)
    score: float  # its acceptance score (a p_sum)
    accepted: bool
    rejected: bool
    node_scores: np.ndarray


class BayesFilter:
    """Streaming localization: ``step(descriptor)`` per frame.

    Args:
        node_descriptors: list of per-node (k_i, D) descriptor matrices (L2-normalised rows).
        reject_descriptors: optional (r, D) descriptors of wall/fluid images (the reject node).
        alpha, m: transition parameters (paper 0.05, 2).
        top_k, rest: likelihood parameters (paper 7, 0.2).
        score_threshold, low_score: top-k scores below the threshold get the low value
            (NetVLAD 0.5 -> 0.3, GeM 0.9 -> 0.5).
        reject_k: top scores averaged for the reject test (paper 3).
        w: p_sum half-window (paper 3); p_sum_threshold: acceptance (paper 0.5).
        decision: ``p_sum`` (paper), ``posterior`` or ``window_mode``; see :func:`decide`.
        initial: ``uniform`` or ``node:K``; see :func:`initial_belief`.
        likelihood: ``paper`` (the top-k rule above); ``calibrated``: every node's score turned into
            p(same place | score) by the checkpoint's monotone fit ``likelihood_table``
            (:func:`colonmapper.belief.calibrated_likelihood`), so the update multiplies probabilities;
            ``tempered``: :func:`tempered_likelihood` with temperature ``tau`` over the ``top_k`` best nodes;
            ``rank``: :func:`rank_likelihood` with the checkpoint's ``rank_table``. Both floored at
            ``likelihood_floor``; ``tau`` and the table are fitted on training data by ``colonmapper calibrate``.
        transition: ``fixed`` (``alpha`` and ``m`` as given); the options' ``fitted`` is resolved to the
            checkpoint's values before the filter is built.
    """

    def __init__(
        self,
        node_descriptors: Sequence[np.ndarray],
        reject_descriptors: np.ndarray | None = None,
        *,
        alpha: float = FILTER_DEFAULTS["alpha"],
        m: int = FILTER_DEFAULTS["m"],
        top_k: int = FILTER_DEFAULTS["top_k"],
        rest: float = FILTER_DEFAULTS["rest"],
        score_threshold: float = _NETVLAD["score_threshold"],
        low_score: float = _NETVLAD["low_score"],
        reject_k: int = FILTER_DEFAULTS["reject_k"],
        w: int = FILTER_DEFAULTS["w"],
        p_sum_threshold: float = FILTER_DEFAULTS["p_sum_threshold"],
        decision: str = FILTER_DEFAULTS["decision"],
        initial: str = FILTER_DEFAULTS["initial"],
        likelihood: str = FILTER_DEFAULTS["likelihood"],
        likelihood_table: dict | None = None,
        tau: float | None = FILTER_DEFAULTS["tau"],
        likelihood_floor: float = FILTER_DEFAULTS["likelihood_floor"],
        rank_table: Sequence[float] | None = None,
        transition: str = FILTER_DEFAULTS["transition"],
    ):
        if len(node_descriptors) == 0:
            raise ValueError("BayesFilter needs at least one node")
        if transition != "fixed":  # `fitted` is a checkpoint's (m, alpha): colonmapper.thresholds.filter_params
            raise ColonMapperError(
                f"transition='{transition}': the filter takes m and alpha; a checkpoint's fitted ones are filled in "
                "by colonmapper.thresholds.filter_params (filter.transition=fitted in localize, suite, live)"
            )
        self.n = len(node_descriptors)
        sizes = np.array([len(d) for d in node_descriptors])
        self.node_ptr = np.r_[0, np.cumsum(sizes)]
        self.image_desc = np.ascontiguousarray(np.concatenate(node_descriptors).astype(np.float32))
        self.image_node = np.repeat(np.arange(self.n), sizes)
        self.reject = (
            None
            if reject_descriptors is None or len(reject_descriptors) == 0
            else np.asarray(reject_descriptors, np.float32)
        )
        self.alpha, self.m, self.top_k, self.rest = alpha, m, top_k, rest
        self.score_threshold, self.low_score, self.reject_k = score_threshold, low_score, reject_k
        self.w, self.p_sum_threshold = w, p_sum_threshold
        if decision not in DECISIONS:
            raise ColonMapperError(f"decision='{decision}': expected one of {', '.join(DECISIONS)}")
        self.decision, self.initial = decision, initial
        if likelihood == "auto":  # given no thresholds to resolve it (thresholds.filter_params does)
            likelihood = "rank" if rank_table else "paper"
        if likelihood not in LIKELIHOODS:
            raise ColonMapperError(f"likelihood='{likelihood}': expected one of {', '.join(LIKELIHOODS)}")
        if likelihood == "calibrated":
            calibrated_likelihood(np.zeros(1), likelihood_table)  # refuse a missing table now
        if likelihood == "tempered" and not (tau is not None and np.isfinite(tau) and tau > 0):
            raise ColonMapperError(
                f"likelihood=tempered needs a temperature > 0 (filter.tau={tau}): set filter.tau or calibrate the "
                "checkpoint (colonmapper calibrate fits tau)"
            )
        if likelihood == "rank" and not rank_table:
            raise ColonMapperError(
                "likelihood=rank needs a calibrated checkpoint (colonmapper calibrate fits its table)"
            )
        if not (np.isfinite(likelihood_floor) and 0 < likelihood_floor <= 1):
            raise ColonMapperError(f"filter.likelihood_floor={likelihood_floor}: expected a number in (0, 1]")
        self.likelihood, self.likelihood_table = likelihood, likelihood_table
        self.tau, self.likelihood_floor, self.rank_table = tau, likelihood_floor, rank_table
        initial_belief(self.n, initial)  # refuse a bad value now, not at the first reset
        self.counts = near_counts(self.n, m)
        self.weights = transition_weights(self.n, alpha, m)
        self.reset()

    def reset(self) -> None:
        self.posterior = initial_belief(self.n, self.initial)

    def add_node(self, descriptors: np.ndarray) -> None:
        """Append a node (a map growing while it is localized in): it enters the belief with the mass a uniform
        belief would give it, the others scaled to make room, so no earlier evidence is lost."""
        descriptors = np.asarray(descriptors, np.float32).reshape(-1, self.image_desc.shape[1])
        if len(descriptors) == 0:
            raise ValueError("a node needs at least one image")
        self.image_desc = np.ascontiguousarray(np.concatenate([self.image_desc, descriptors]))
        self.image_node = np.concatenate([self.image_node, np.full(len(descriptors), self.n)])
        self.node_ptr = np.r_[self.node_ptr, self.node_ptr[-1] + len(descriptors)]
        self.n += 1
        self.counts = near_counts(self.n, self.m)
        self.weights = transition_weights(self.n, self.alpha, self.m)
        self.posterior = np.r_[self.posterior * (1 - 1.0 / self.n), 1.0 / self.n]

    def scores(self, descriptor: np.ndarray) -> np.ndarray:
        return node_scores(descriptor, self.image_desc, self.node_ptr)

    def is_rejected(self, scores: np.ndarray, descriptor: np.ndarray) -> bool:
        if self.reject is None:
            return False
        return reject_test(scores, self.reject @ np.asarray(descriptor, np.float32), self.reject_k)

    def step(self, descriptor: np.ndarray, scores: np.ndarray | None = None) -> StepResult:
        scores = self.scores(descriptor) if scores is None else scores
        rejected = self.is_rejected(scores, descriptor)
        return self.step_scores(scores, rejected)

    def step_scores(self, scores: np.ndarray, rejected: bool = False) -> StepResult:
        """The filter's own work given node scores: prediction, update, p_sum, decision."""
        prior = predict(self.posterior, self.alpha, self.m, weights=self.weights)
        if rejected:
            post = prior
        else:
            if self.likelihood == "calibrated":
                lik = calibrated_likelihood(scores, self.likelihood_table)
            elif self.likelihood == "tempered":
                lik = tempered_likelihood(scores, self.tau, self.likelihood_floor, self.top_k)
            elif self.likelihood == "rank":
                lik = rank_likelihood(scores, self.rank_table, self.likelihood_floor)
            else:
                lik = paper_likelihood(
                    scores, self.top_k, self.rest, score_threshold=self.score_threshold, low_score=self.low_score
                )
            post = prior * lik
            total = post.sum()
            post = post / total if total > 0 else np.full(self.n, 1.0 / self.n)
        self.posterior = post
        p_sum = window_sum(post, self.w)
        best, score = decide(post, p_sum, self.w, self.decision)
        return StepResult(post, p_sum, best, score, (score > self.p_sum_threshold) and not rejected, rejected, scores)


def single_image_rejected(scores: np.ndarray, reject_scores: np.ndarray, rule: str = "max", k: int = 3) -> bool:
    """SI+R: ``max`` (the paper: the highest score comes from the reject node) or ``top3`` (the Bayes filter's
    rule: the mean of the top-k reject scores beats the mean of the top-k node scores)."""
    if rule == "max":
        return bool(np.max(reject_scores) > np.max(scores))
    if rule == "top3":
        return reject_test(scores, reject_scores, k)
    raise ColonMapperError(f"si_reject='{rule}': expected one of {', '.join(REJECT_RULES)}")


def single_image(
    scores: np.ndarray, threshold: float = PAPER_THRESHOLDS["netvlad"]["si_threshold"]
) -> tuple[int, float, bool]:
    """The single-image baseline: best node by score, accepted above the threshold."""
    best = int(np.argmax(scores))
    return best, float(scores[best]), bool(scores[best] > threshold)
