"""The thresholds mapping and localization use, and where they come from: the paper's, or a checkpoint's own.

The paper chose its constants by hand for its ResNet-50 models trained on EndoMapper. ``colonmapper calibrate``
(run at the end of ``train`` too) fits them to a checkpoint from its training data and stores them in it,
under ``thresholds`` with ``source: calibrated``; converted paper checkpoints carry ``source: paper``.
This module has no torch: the localization package imports it as is.
"""

from __future__ import annotations

import logging

from .conf import load_conf
from .errors import ColonMapperError

logger = logging.getLogger(__name__)

#: The paper's values per aggregation: mapping's skip similarity, the likelihood's low-score rule, and the
#: single-image acceptance. The one source of these numbers.
PAPER_THRESHOLDS: dict[str, dict[str, float]] = {
    "netvlad": {"s_skip": 0.6, "score_threshold": 0.5, "low_score": 0.3, "si_threshold": 0.55},
    "gem": {"s_skip": 0.92, "score_threshold": 0.9, "low_score": 0.5, "si_threshold": 0.85},
}
THRESHOLD_KEYS = ("s_skip", "score_threshold", "low_score", "si_threshold")
CHOICES = ("checkpoint", "paper")


def paper_thresholds(aggregation: str) -> dict:
    """The paper's thresholds for an aggregation (NetVLAD's for anything else), marked as such."""
    values = PAPER_THRESHOLDS.get(aggregation, PAPER_THRESHOLDS["netvlad"])
    return {**values, "source": "paper", "aggregation": aggregation}


def resolve_thresholds(stored: dict | None, aggregation: str, choice: str = "checkpoint") -> dict:
    """The set a run uses: ``checkpoint`` (the checkpoint's own when it has them, else the paper's) or ``paper``."""
    if choice not in CHOICES:
        raise ColonMapperError(f"thresholds='{choice}': expected one of {', '.join(CHOICES)}")
    if choice == "checkpoint" and stored:
        missing = [k for k in THRESHOLD_KEYS if k not in stored]
        if missing:
            raise ColonMapperError(f"the checkpoint's thresholds lack {', '.join(missing)}: recalibrate it")
        return dict(stored)
    return paper_thresholds(aggregation)


def summary(th: dict) -> dict:
    """What outputs record of the set a run used: its source and the four values."""
    return {"source": th.get("source"), **{k: th[k] for k in THRESHOLD_KEYS}}


def filter_params(th: dict, conf: dict | None = None) -> dict:
    """Bayes filter options from a threshold set: ``conf``'s own values win, the set fills ``score_threshold`` and
    ``low_score``, and ``likelihood=calibrated`` gets the set's fitted table."""
    params = dict(conf or {})
    params.setdefault("likelihood", load_conf("filter/default", "likelihood"))  # the filter's default: resolved here
    if params.get("likelihood") == "auto":  # the rank likelihood where the checkpoint has its fitted table
        params["likelihood"] = "rank" if th.get("rank_likelihood") else "paper"
        logger.info("likelihood=auto: %s", params["likelihood"] + ("" if th.get("rank_likelihood") else
                    " (the checkpoint has no fitted rank table: colonmapper calibrate fits one)"))  # fmt: skip
    params["score_threshold"] = params.get("score_threshold") or th["score_threshold"]
    params["low_score"] = params.get("low_score") or th["low_score"]
    if params.get("likelihood") == "calibrated":
        params["likelihood_table"] = th.get("likelihood")
    if params.get("likelihood") == "tempered" and params.get("tau") is None:
        params["tau"] = th.get("tau")  # fitted on the training data (colonmapper calibrate); None is refused later
    if params.get("likelihood") == "rank":
        params["rank_table"] = th.get("rank_likelihood")
    if params.get("transition") == "fitted":
        fit = th.get("transition")
        if not fit:
            raise ColonMapperError(
                "filter.transition=fitted needs a checkpoint calibrated with its transition fit (colonmapper "
                "calibrate overwrite=true fits one)"
            )
        params["m"], params["alpha"], params["transition"] = int(fit["m"]), float(fit["alpha"]), "fixed"
        logger.info("transition fitted on the training data: m %d, alpha %.3f", params["m"], params["alpha"])
    return params


def describe(th: dict) -> str:
    """One line saying which thresholds a run uses."""
    vals = ", ".join(f"{k} {th[k]:.3f}" for k in THRESHOLD_KEYS)
    return f"thresholds: {th.get('source', '?')} ({vals})"
