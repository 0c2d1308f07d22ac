"""Procedural colon phantom with exact ground truth: geometry, texture, trajectories, rendering."""

from .covisibility import covisibility, load_coverage, paired_covisibility
from .generate import default_conf, generate, generate_cohort
from .roles import check_disjoint, seeds_in_provenance

__all__ = [
    "generate",
    "generate_cohort",
    "default_conf",
    "covisibility",
    "paired_covisibility",
    "load_coverage",
    "check_disjoint",
    "seeds_in_provenance",
]
