"""Bayesian localization over a topological map, single-image baselines, figures."""

from colonmapper.belief import near_counts, paper_likelihood, predict, transition_matrix, window_sum

from .bayes import (
    DECISIONS,
    FILTER_DEFAULTS,
    PAPER_FILTER_THRESHOLDS,
    REJECT_RULES,
    BayesFilter,
    StepResult,
    decide,
    initial_belief,
    node_scores,
    reject_test,
    single_image,
    single_image_rejected,
)
from .live import live
from .online import (
    LOOP_FEATURES,
    LoopCloser,
    fit_loop_verifier,
    load_loop_verifier,
    loop_settings,
    replay_loop_closures,
)
from .run import METHODS, evaluate_localization, localize_descriptors, method_rejected, write_outputs
from .step import localize
from .validation import localization_validator
from .viewer import write_viewer

__all__ = [
    "live",
    "localization_validator",
    "LOOP_FEATURES",
    "LoopCloser",
    "fit_loop_verifier",
    "load_loop_verifier",
    "loop_settings",
    "replay_loop_closures",
    "FILTER_DEFAULTS",
    "method_rejected",
    "write_outputs",
    "write_viewer",
    "BayesFilter",
    "StepResult",
    "predict",
    "transition_matrix",
    "paper_likelihood",
    "node_scores",
    "reject_test",
    "window_sum",
    "near_counts",
    "single_image",
    "single_image_rejected",
    "decide",
    "initial_belief",
    "DECISIONS",
    "REJECT_RULES",
    "PAPER_FILTER_THRESHOLDS",
    "METHODS",
    "localize_descriptors",
    "localize",
    "evaluate_localization",
]
