"""Triplet training loop with mining, validation by mAP, exact resume, DDP and TensorBoard."""

# the step functions pretrain and calibrate are exported under their modules' names: without these, a
# ``from colonmapper.train import pretrain`` gets the module and a call fails
from .calibrate import calibrate
from .pretrain import RECIPE_AUGMENT, covis_file, cross_covis_file, held_out_benchmark, prepare_cohort, pretrain
from .trainer import ImageBank, best_epoch_of, default_conf, describe_bank, train, trained_epochs

__all__ = [
    "best_epoch_of",
    "calibrate",
    "describe_bank",
    "covis_file",
    "cross_covis_file",
    "held_out_benchmark",
    "prepare_cohort",
    "pretrain",
    "train",
    "trained_epochs",
    "default_conf",
    "ImageBank",
    "RECIPE_AUGMENT",
]
