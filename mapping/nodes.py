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

from colonmapper.conf import load_conf
from colonmapper.errors import ColonMapperError
from colonmapper.thresholds import PAPER_THRESHOLDS


@dataclass
class Node:
    frames: list[int] = field(default_factory=list)
    descriptors: list[np.ndarray] = field(default_factory=list)
    images: list[np.ndarray] = field(default_factory=list)
    keyframes: list[np.ndarray] = field(default_factory=list)  # first, middle, last image, when the builder keeps them


_MAPPING = load_conf("mapping/default")  # the CLI's mapping settings are the defaults below


@dataclass
class MapperConfig:
    # the two thresholds conf/mapping/default.yaml leaves to the checkpoint and the matcher: the paper's NetVLAD s_skip
    # (GeM 0.92) and LoFTR's match count (the SIFT matcher has its own calibrated value)
    s_skip: float = PAPER_THRESHOLDS["netvlad"]["s_skip"]
    n_skip: int = _MAPPING["n_skip"]  # EndoMapper 7, C3VD 10
    min_matches: int = load_conf("matcher/loftr", "min_matches")
    max_images: int = _MAPPING["max_images"]
    min_images: int = _MAPPING["min_images"]
    compare: str = _MAPPING["compare"]  # last (paper) | all (public code: similarity to every image of the node)
    match_against: str = _MAPPING["match_against"]  # last (paper) | middle (public code on C3VD)
    min_frame_gap: int = _MAPPING["min_frame_gap"]  # public code: 4 (>= 4 stream frames since the last addition)
    min_gap_rule: str = _MAPPING["min_gap_rule"]  # skip: a frame too soon is skipped | close: it closes the node
    n_skip_count: str = _MAPPING["n_skip_count"]  # paper: match after n_skip skips | public: the n_skip-th similar
    on_failed_match: str = _MAPPING["on_failed_match"]  # drop (paper, public code): the next frame starts a node
    keep_last_node: bool = _MAPPING["keep_last_node"]  # public code: false (the node open at the end is dropped)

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


def keyframe_positions(size: int) -> list[int]:
    """The positions, among a node's ``size`` images, of the keyframes online mapping verifies loop closures
    against: the first, the middle and the last."""
    return sorted({0, size // 2, size - 1})


class MapBuilder:
    """The node rules over a stream of frames. ``keep_keyframes``: each kept node keeps its first, middle and last
    image (online mapping verifies loop closures against them); otherwise a closed node holds no pixels."""

    def __init__(
        self,
        matcher: Callable[[np.ndarray, np.ndarray], int],
        config: MapperConfig | None = None,
        keep_keyframes: bool = False,
    ):
        self.matcher = matcher
        self.cfg = config or MapperConfig()
        self.keep_keyframes = keep_keyframes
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
        if self.keep_keyframes and node.images and node.images[0] is not None:
            node.keyframes = [node.images[k] for k in keyframe_positions(len(node.images))]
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
