"""Bayesian localization over a topological map, single-image baselines, figures."""

from .bayes import (MODEL_DEFAULTS, BayesFilter, StepResult, likelihood, near_counts, node_scores, predict,
                    single_image, transition_matrix, window_sum)
from .run import METHODS, evaluate_localization, localize_descriptors

__all__ = ["BayesFilter", "StepResult", "predict", "transition_matrix", "likelihood", "node_scores", "window_sum",
           "near_counts", "single_image", "MODEL_DEFAULTS", "METHODS", "localize_descriptors", "evaluate_localization"]
