"""Localization as a validation score for training: a labelled validation sequence localized on a map whose nodes
no model decides, its PR area the score (``train(data={"validators": ...})`` chooses ``best.pt`` with it)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from colonmapper.data import open_sequence
from colonmapper.errors import ColonMapperError
from colonmapper.mapping import TopoMap
from colonmapper.thresholds import filter_params

from .run import METHODS, evaluate_localization, localize_descriptors

Describe = Callable[[str, list[int]], np.ndarray]


def localization_validator(
    nodes: TopoMap,
    queries: str | Path,
    query_frames: list[int],
    labels: dict[int, str],
    thresholds: dict,
    *,
    reject: str | Path | None = None,
    filter_conf: dict | None = None,
    method: str = "Bayes+R",
) -> Callable[[Describe], float]:
    """A validator: given ``describe(sequence, frames)`` of the model as it is now, the PR area of ``method``
    localizing ``query_frames`` of ``queries`` on ``nodes`` (e.g. :func:`colonmapper.mapping.canonical_nodes`; their
    images, frames of ``nodes.sequence_root``, described anew each time), against
    ``labels``. ``thresholds``: a fixed set (e.g. the start's, or the paper's), so that epochs differ only by their
    descriptors; ``reject``: an image folder for the reject node."""
    if method not in METHODS:
        raise ColonMapperError(f"method='{method}': expected one of {', '.join(METHODS)}")
    if method.endswith("+R") and reject is None:
        raise ColonMapperError(f"{method} needs reject images (reject=FOLDER)")
    labelled = [f for f in query_frames if labels.get(int(f), "none") != "none"]
    if not labelled:
        raise ColonMapperError(f"{queries}: none of the validation queries has a region label")
    if not nodes.sequence_root:
        raise ColonMapperError("the validation map names no sequence_root: its images cannot be described")
    reject_ids = open_sequence(reject).frame_ids if reject is not None else []
    params = filter_params(thresholds, filter_conf)
    frames = [int(f) for f in query_frames]

    def validate(describe: Describe) -> float:
        images = describe(str(nodes.sequence_root), [int(f) for f in nodes.image_frames])
        topo = replace(nodes, image_desc=images, fingerprint="validation")
        q = describe(str(queries), frames)
        rej = describe(str(reject), list(reject_ids)) if reject is not None else None
        result = localize_descriptors(topo, q, rej, params, thresholds["si_threshold"])
        return float(evaluate_localization(topo, result, np.asarray(frames), labels)[method]["pr_auc"])

    return validate
