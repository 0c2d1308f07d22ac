"""One bounded cache of decoded frames, shared by training (its image bank) and evaluation."""

from __future__ import annotations

from collections import OrderedDict

import cv2
import numpy as np

from .sequence import Sequence, open_sequence


class FrameCache:
    """Decoded RGB frames by (sequence, frame) at one size, the least recently used dropped past ``max_bytes``.

    An EndoMapper video holds 10^4-10^5 frames at 1440x1080: nothing that reads frames may keep them all.
    ``size``: (height, width), an int for a square, or None to keep each frame's own size; frames of another
    size are resized with area interpolation (what a descriptor's input resize would average anyway).
    Evicted frames are decoded again when asked for, to the same pixels.
    """

    def __init__(self, size: tuple[int, int] | int | None = None, max_bytes: float = 512 << 20):
        self.size = (int(size), int(size)) if isinstance(size, int) else (tuple(size) if size else None)
        self.max_bytes = float(max_bytes)
        self.data: OrderedDict[tuple[str, int], np.ndarray] = OrderedDict()
        self.nbytes = 0
        self._sequences: dict[str, Sequence] = {}

    def sequence(self, path: str) -> Sequence:
        """The opened sequence (opened once: a video keeps its decoder position)."""
        seq = self._sequences.get(path)
        if seq is None:
            seq = self._sequences[path] = open_sequence(path)
        return seq

    def frame(self, seq: str, frame: int) -> np.ndarray:
        """One frame (H, W, 3) uint8."""
        key = (seq, int(frame))
        img = self.data.get(key)
        if img is not None:
            self.data.move_to_end(key)
            return img
        img = self.sequence(seq).read(int(frame))
        if self.size is not None and img.shape[:2] != self.size:
            img = cv2.resize(img, (self.size[1], self.size[0]), interpolation=cv2.INTER_AREA)
        self.data[key] = img
        self.nbytes += img.nbytes
        while self.nbytes > self.max_bytes and len(self.data) > 1:
            _, old = self.data.popitem(last=False)
            self.nbytes -= old.nbytes
        return img

    def get(self, seq: str, frames: list[int]) -> np.ndarray:
        """Frames of one sequence, stacked (N, H, W, 3) uint8."""
        return np.stack([self.frame(seq, f) for f in frames])
