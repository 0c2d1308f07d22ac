"""Retrieval benchmarks and metrics (mAP, recall@k); localization precision/recall curves; paired intervals.

``evaluate``, ``model_describer``, ``untrained_model`` (torch) and ``BagOfSiftWords`` (faiss) load on first use
(PEP 562): localize and map import this package where torch is not installed.
"""

from __future__ import annotations

import importlib

from .benchmark import (
    build_groundtruth_benchmark,
    build_paper_benchmark,
    load_benchmark,
    merge_benchmarks,
    save_benchmark,
)
from .bootstrap import describe_difference, full_selection, paired_difference, verdict
from .localization_pr import best_lag, pr_curve, pr_curve_public_grid, precision_recall_at, shift_agreement
from .metrics import average_precision, mean_average_precision, recall_at_k, recall_per_query, similarity_matrix
from .retrieval import (
    CENTERING,
    benchmark_similarity,
    center_by_sequence,
    check_center,
    evaluate_benchmark,
    retrieval_metrics,
)

_LAZY = {
    "evaluate": "run",
    "model_describer": "run",
    "untrained_model": "run",
    "handcrafted_describer": "run",
    "BagOfSiftWords": "handcrafted",
    "loop_closure_scores": "loop_closures",
    "node_overlap": "loop_closures",
}

__all__ = [
    "average_precision",
    "mean_average_precision",
    "recall_at_k",
    "recall_per_query",
    "similarity_matrix",
    "build_groundtruth_benchmark",
    "build_paper_benchmark",
    "load_benchmark",
    "merge_benchmarks",
    "save_benchmark",
    "describe_difference",
    "full_selection",
    "paired_difference",
    "verdict",
    "best_lag",
    "pr_curve",
    "pr_curve_public_grid",
    "precision_recall_at",
    "shift_agreement",
    "CENTERING",
    "benchmark_similarity",
    "center_by_sequence",
    "check_center",
    "evaluate_benchmark",
    "retrieval_metrics",
    *_LAZY,
]


def __getattr__(name: str):
    if name not in _LAZY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
