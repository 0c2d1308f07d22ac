"""Streaming node creation (the paper's rules, with the public code's variants as options).

Frames arrive one at a time with their descriptor. A node starts with the next image; incoming images
are skipped while their similarity to the node's last image exceeds ``s_skip`` (at most ``n_skip`` in a
row); the next one is matched against the node's last image: more than ``min_matches`` adds it, fewer
closes the node, and the next incoming image starts another one (``on_failed_match=drop``; ``start``
lets the failed image itself start it). A node closes at ``max_images``; a closed node with fewer than
``min_images`` is discarded; every kept node links to the previously kept one. ``docs/fidelity.md`` lists
each rule with the paper's words and the authors' code.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from colonmapper.errors import ColonMapperError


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
    min_frame_gap: int = 0  # public code: 4 (an addition needs >= 4 stream frames since the last one)
    min_gap_rule: str = "skip"  # skip: a frame too soon is skipped | close: it closes the node (public code)
    n_skip_count: str = "paper"  # paper: match after n_skip skips | public: match the n_skip-th similar frame
    on_failed_match: str = "drop"  # drop (paper, public code): the next frame starts a node | start: this one
    keep_last_node: bool = True  # public code: false (the node open at the end is never inserted)

    def __post_init__(self) -> None:
        for key, allowed in (
            ("compare", ("last", "all")),
            ("match_against", ("last", "middle")),
            ("min_gap_rule", ("skip", "close")),
            ("n_skip_count", ("paper", "public")),
            ("on_failed_match", ("drop", "start")),
        ):
            if getattr(self, key) not in allowed:
                raise ColonMapperError(f"mapping.{key}='{getattr(self, key)}': expected {' or '.join(allowed)}")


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
        self.last_update = -1  # stream position of the current node's start or last addition
        self.dropped_last: list[int] = []

    def _close(self) -> None:
        node = self.current
        self.current = None
        self.skipped = 0
        if node is None:
            return
        node.images = []  # only the open node's images are ever matched: a long video's map holds no pixels
        if len(node.frames) < self.cfg.min_images:
            self.discarded.append(node.frames)
            return
        self.nodes.append(node)
        if len(self.nodes) > 1:
            self.edges.append((len(self.nodes) - 2, len(self.nodes) - 1))

    def _start(self, frame: int, desc: np.ndarray, image) -> None:
        self.current = Node([frame], [desc], [image])
        self.skipped = 0
        self.last_update = self.frames_seen - 1

    def _match(self, image) -> bool:
        node, c = self.current, self.cfg
        ref = node.images[len(node.images) // 2] if c.match_against == "middle" else node.images[-1]
        self.matches_called += 1
        return self.matcher(ref, image) > c.min_matches

    def _append(self, frame: int, descriptor: np.ndarray, image) -> str:
        node = self.current
        node.frames.append(frame)
        node.descriptors.append(descriptor)
        node.images.append(image)
        self.skipped = 0
        self.last_update = self.frames_seen - 1
        if len(node.frames) >= self.cfg.max_images:
            self._close()
            return "add+close"
        return "add"

    def _fail(self, frame: int, descriptor: np.ndarray, image) -> str:
        self._close()
        if self.cfg.on_failed_match == "start":
            self._start(frame, descriptor, image)
            return "close+start"
        return "close"

    def add(self, frame: int, descriptor: np.ndarray, image=None) -> str:
        """Consume one frame; returns what happened: start | skip | add | add+close | close | close+start."""
        self.frames_seen += 1
        if self.current is None:
            self._start(frame, descriptor, image)
            return "start"
        node, c = self.current, self.cfg
        if c.compare == "all":
            sim = float(np.max(np.stack(node.descriptors) @ descriptor))
        else:
            sim = float(node.descriptors[-1] @ descriptor)
        too_soon = bool(c.min_frame_gap) and (self.frames_seen - 1 - self.last_update) < c.min_frame_gap
        similar = sim > c.s_skip or (too_soon and c.min_gap_rule == "skip")
        if similar:
            if c.n_skip_count == "paper":
                if self.skipped < c.n_skip:
                    self.skipped += 1
                    return "skip"
            else:  # the authors' count: the n_skip-th similar frame is the one matched
                self.skipped += 1
                if self.skipped < c.n_skip:
                    return "skip"
                self.skipped = 0
            # skipped long enough: match this frame (the gap rule does not apply here in either count)
            if self._match(image):
                return self._append(frame, descriptor, image)
            return self._fail(frame, descriptor, image)
        if self._match(image) and not (too_soon and c.min_gap_rule == "close"):
            return self._append(frame, descriptor, image)
        return self._fail(frame, descriptor, image)

    def finish(self) -> list[Node]:
        """Close the open node (or, with ``keep_last_node=false``, leave it out as the public code does)."""
        if self.cfg.keep_last_node:
            self._close()
        elif self.current is not None:
            self.dropped_last = list(self.current.frames)
            self.current = None
        return self.nodes
