"""Triplet training loop with mining, validation by mAP, exact resume, DDP and TensorBoard."""

from .trainer import ImageBank, default_conf, train

__all__ = ["train", "default_conf", "ImageBank"]
