"""Linking a training exploration's clusters: which COLMAP clusters image one place (``colonmapper link``), the
candidates a person confirms (``covis suggest``, ``label``), and the verifier that decides a link."""

from .labelling import label
from .link import (
    add_alignment,
    add_temporal,
    cluster_frames,
    confidence,
    link,
    link_curve,
    link_sequence,
    pr_figure,
    temporal_prior,
    turning_point,
)
from .link import default_conf as link_default_conf  # conf/link.yaml's link block with its matcher
from .suggest import suggest_links, tiny_image_descriptors
from .verifier import (
    choose_threshold,
    fit_logistic,
    fit_verifier,
    load_logistic,
    load_verifier,
    logistic_probability,
    probability,
    resolve_verifier,
    save_verifier,
)

__all__ = [
    "add_alignment",
    "add_temporal",
    "choose_threshold",
    "cluster_frames",
    "confidence",
    "fit_logistic",
    "fit_verifier",
    "label",
    "link",
    "link_curve",
    "link_default_conf",
    "link_sequence",
    "load_logistic",
    "load_verifier",
    "logistic_probability",
    "pr_figure",
    "probability",
    "resolve_verifier",
    "save_verifier",
    "suggest_links",
    "temporal_prior",
    "tiny_image_descriptors",
    "turning_point",
]
