"""Procedural colon phantom with exact ground truth: geometry, texture, trajectories, rendering."""

from .appearance import bake_atlas
from .camera import pixel_rays, project
from .covisibility import covisibility, load_coverage, paired_covisibility
from .generate import default_conf, generate, generate_cohort
from .geometry import SEGMENTS, make_patient
from .roles import check_disjoint, seeds_in_provenance

__all__ = [
    "SEGMENTS",
    "make_patient",
    "bake_atlas",
    "pixel_rays",
    "project",
    "generate",
    "generate_cohort",
    "default_conf",
    "covisibility",
    "paired_covisibility",
    "load_coverage",
    "check_disjoint",
    "seeds_in_provenance",
]
