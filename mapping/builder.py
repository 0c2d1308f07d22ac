"""Streaming node creation (the paper's rules, with the public code's variants as options).

Frames arrive one at a time with their descriptor. A node starts with the next image; incoming images
are skipped while their similarity to the node's last image exceeds ``s_skip`` (at most ``n_skip`` in a
row); the next one is matched against the node's last image: more than ``min_matches`` adds it, fewer
closes the node and the image starts the next one. A node closes at ``max_images``; a closed node with
fewer than ``min_images`` is discarded; every kept node links to the previously kept one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np


@dataclass
class Node:
    frames: list[int] = field(default_factory=list)
    descriptors: list[np.ndarray] = field(default_factory=list)
    images: list[np.ndarray] = field(default_factory=list)


@dataclass
class MapperConfig:
    s_skip: float = 0.6  # NetVLAD 0.6, GeM 0.92
    n_skip: int = 7  # EndoMapper 7, C3VD 10
    min_matches: int = 100  # LoFTR matches of the paper; the SIFT matcher uses its calibrated value
    max_images: int = 10
    min_images: int = 3
    compare: str = "last"  # last (paper) | all (public code: similarity to every image of the node)
    match_against: str = "last"  # last (paper) | middle (public code on C3VD)
    min_frame_gap: int = 0  # public code: at least 3 frames between additions


class MapBuilder:
    def __init__(self, matcher: Callable[[np.ndarray, np.ndarray], int], config: MapperConfig | None = None):
        self.matcher = matcher
        self.cfg = config or MapperConfig()
        self.nodes: list[Node] = []
        self.edges: list[tuple[int, int]] = []
        self.discarded: list[list[int]] = []
        self.current: Node | None = None
        self.skipped = 0
        self.frames_seen = 0
        self.matches_called = 0

    def _close(self) -> None:
        node = self.current
        self.current = None
        self.skipped = 0
        if node is None:
            return
        if len(node.frames) < self.cfg.min_images:
            self.discarded.append(node.frames)
            return
        self.nodes.append(node)
        if len(self.nodes) > 1:
            self.edges.append((len(self.nodes) - 2, len(self.nodes) - 1))

    def _start(self, frame: int, desc: np.ndarray, image) -> None:
        self.current = Node([frame], [desc], [image])
        self.skipped = 0

    def add(self, frame: int, descriptor: np.ndarray, image=None) -> str:
        """Consume one frame; returns what happened: start | skip | add | close+start | add+close."""
        self.frames_seen += 1
        if self.current is None:
            self._start(frame, descriptor, image)
            return "start"
        node, c = self.current, self.cfg
        if c.compare == "all":
            sim = float(np.max(np.stack(node.descriptors) @ descriptor))
        else:
            sim = float(node.descriptors[-1] @ descriptor)
        too_close = c.min_frame_gap and frame - node.frames[-1] < c.min_frame_gap
        if (sim > c.s_skip or too_close) and self.skipped < c.n_skip:
            self.skipped += 1
            return "skip"
        ref = node.images[len(node.images) // 2] if c.match_against == "middle" else node.images[-1]
        self.matches_called += 1
        n_matches = self.matcher(ref, image)
        if n_matches > c.min_matches:
            node.frames.append(frame)
            node.descriptors.append(descriptor)
            node.images.append(image)
            self.skipped = 0
            if len(node.frames) >= c.max_images:
                self._close()
                return "add+close"
            return "add"
        self._close()
        self._start(frame, descriptor, image)
        return "close+start"

    def finish(self) -> list[Node]:
        self._close()
        return self.nodes
