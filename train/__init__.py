"""Triplet training loop with mining, validation by mAP, exact resume, DDP and TensorBoard."""

from .pretrain import RECIPE_AUGMENT
from .trainer import ImageBank, default_conf, train

__all__ = ["train", "default_conf", "ImageBank", "RECIPE_AUGMENT"]
