"""Triplet training loop with mining, validation by mAP, exact resume, DDP and TensorBoard."""

from .pretrain import RECIPE_AUGMENT, covis_file, cross_covis_file, held_out_benchmark, prepare_cohort
from .trainer import ImageBank, default_conf, describe_bank, train

__all__ = [
    "describe_bank",
    "covis_file",
    "cross_covis_file",
    "held_out_benchmark",
    "prepare_cohort",
    "train",
    "default_conf",
    "ImageBank",
    "RECIPE_AUGMENT",
]
