"""Retrieval benchmarks and metrics (mAP, recall@k); localization precision/recall curves."""

from .benchmark import (
    build_groundtruth_benchmark,
    build_paper_benchmark,
    load_benchmark,
    merge_benchmarks,
    save_benchmark,
)
from .metrics import average_precision, mean_average_precision, recall_at_k, similarity_matrix

__all__ = [
    "average_precision",
    "mean_average_precision",
    "recall_at_k",
    "similarity_matrix",
    "build_groundtruth_benchmark",
    "build_paper_benchmark",
    "load_benchmark",
    "merge_benchmarks",
    "save_benchmark",
]
