"""Procedural colon phantom with exact ground truth: geometry, texture, trajectories, rendering."""

from .covisibility import covisibility, load_coverage
from .generate import default_conf, generate, generate_cohort

__all__ = ["generate", "generate_cohort", "default_conf", "covisibility", "load_coverage"]
