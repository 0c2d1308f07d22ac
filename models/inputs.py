"""A frame at a model's input: the one resize rule (the sequence loader's and a single frame's), and the check that
it squashes rather than crops. Torch-free: the ONNX describer and the batched extractor both use it."""

from __future__ import annotations

import logging

import cv2
import numpy as np

logger = logging.getLogger(__name__)

ASPECT_TOLERANCE = 0.02


def resize_to_input(image: np.ndarray, size) -> np.ndarray:
    """A uint8 frame at the model's input ``size`` = (H, W) as the sequence loader makes it (``INTER_AREA``): the one
    rule, so that a frame described alone (live) gets the descriptor a batch of the sequence gives it."""
    if size is None or image.shape[:2] == tuple(int(v) for v in size):
        return image
    return cv2.resize(image, (int(size[1]), int(size[0])), interpolation=cv2.INTER_AREA)


def aspect_differs(shape: tuple[int, int], input_size) -> bool:
    """Frames of ``shape`` = (H, W) would be squashed, not cropped, into the model's input (H, W)."""
    (h, w), (mh, mw) = shape, (int(v) for v in input_size)
    return abs((w / h) / (mw / mh) - 1) > ASPECT_TOLERANCE


def warn_aspect(sequence, input_size) -> None:
    """Say so when frames are resized to a model input of another aspect ratio: they are squashed, not cropped."""
    if input_size is None or not len(sequence):
        return
    h, w = sequence.image_shape
    mh, mw = (int(v) for v in input_size)
    if aspect_differs((h, w), input_size):
        logger.warning(
            "%s: frames of %dx%d are resized to the model's input %dx%d: their aspect ratio changes (train and "
            "describe at an input of the frames' shape, e.g. model.input_size=[%d,%d], to keep it)",
            sequence.root, w, h, mw, mh, mh, round(mh * w / h),
        )  # fmt: skip
