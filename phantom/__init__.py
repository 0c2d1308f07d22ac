"""Procedural colon phantom with exact ground truth: geometry, texture, trajectories, rendering."""

from .anatomy import FOLD_HEIGHT, KHASHAB_FLEXURES, TOTAL_LENGTH, make_anatomical_patient
from .appearance import bake_atlas
from .camera import pixel_rays, project
from .covisibility import covisibility, load_coverage, paired_covisibility
from .examination import factor_table
from .generate import (
    UNVERSIONED,
    default_conf,
    examination_of,
    generate,
    generate_cohort,
    generator_fingerprint,
    recorded_version,
)
from .geometry import SEGMENTS, make_patient
from .roles import RESERVED, check_disjoint, seeds_in_provenance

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
    "RESERVED",
    "UNVERSIONED",
    "recorded_version",
    "examination_of",
    "generator_fingerprint",
    "make_anatomical_patient",
    "factor_table",
    "FOLD_HEIGHT",
    "KHASHAB_FLEXURES",
    "TOTAL_LENGTH",
]
