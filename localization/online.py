"""The online mapper of ``colonmapper live`` without a map: the node rules on the stream (topological SLAM), the
Bayes filter over the nodes closed so far, and loop closures verified by the local-feature matcher."""

from __future__ import annotations

import bisect
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from colonmapper.mapping import MapBuilder, MapperConfig, assemble_map, node_labels_by_majority

from .bayes import BayesFilter


def loop_settings(loop_conf: dict, node_matches: int) -> dict:
    """The loop-closure settings the online mapper takes from conf/live.yaml's ``loop`` block: ``min_matches`` as
    given (0 included), or with null ``match_factor`` x the inliers a node's next image needs."""
    loop = {k: v for k, v in loop_conf.items() if k != "match_factor"}
    if loop["min_matches"] is None:
        loop["min_matches"] = round(float(loop_conf["match_factor"]) * node_matches)
    return loop


def revisit_candidates(node_scores: np.ndarray, answer: int | None, oldest: int, extra: int) -> list[tuple[int, int]]:
    """The old nodes (index < ``oldest``) a frame is checked against, as (node, rank): the filter's accepted
    ``answer`` when it is old (rank 0), then the ``extra`` old nodes of the best descriptor scores (ranks 1, 2, ...).
    The filter's answer alone misses a revisit its belief has not yet jumped to (it follows the walk)."""
    if oldest <= 0:
        return []
    out = [(answer, 0)] if answer is not None and answer < oldest else []
    rank = 0
    for j in np.argsort(-np.asarray(node_scores[:oldest]), kind="stable"):
        if rank >= extra:
            break
        if out and out[0] == (int(j), 0):
            continue
        rank += 1
        out.append((int(j), rank))
    return out


def confirmed_nodes(
    checks: Iterable[list], step: int, min_matches: int, run: int, window: int, radius: int
) -> set[int]:
    """The nodes that this step's passing checks confirm as revisits: a check passes with more than ``min_matches``
    inliers, and confirms its node where passing checks of at least ``run`` of the last ``window`` steps (this one
    included) lie within ``radius`` nodes of it. A revisit is a run of frames meeting neighbouring old places (the
    colon is walked in order); a chance match comes alone. ``checks``: records [frame, node, inliers, joined, step, rank]."""
    recent = [c for c in checks if step - window < int(c[4]) <= step and int(c[2]) > min_matches]
    out = set()
    for c in recent:
        if int(c[4]) != step:
            continue
        steps = {int(o[4]) for o in recent if abs(int(o[1]) - int(c[1])) <= radius}
        if len(steps) >= run:
            out.add(int(c[1]))
    return out


def loop_edges(
    checks: list[list], min_matches: int, run: int, window: int, radius: int, candidates: int | None = None
) -> list[tuple[int, int]]:
    """The loop-closure edges (old node, the node the frame joined) the mapper keeps at these settings, from its
    recorded checks (summary.json's ``loop_candidates``): other settings scored without a rerun. ``candidates``:
    keep the checks a run with that ``loop.candidates`` makes (ranks up to it; None: all recorded)."""
    if candidates is not None:
        checks = [c for c in checks if int(c[5]) <= candidates]
    checks = sorted(checks, key=lambda c: int(c[4]))
    steps = [int(c[4]) for c in checks]
    edges = set()
    for step in sorted(set(steps)):
        # the checks of the window ending at this step (a run never looks further back)
        recent = checks[bisect.bisect_right(steps, step - window) : bisect.bisect_right(steps, step)]
        joined = {int(c[1]): c[3] for c in recent if int(c[4]) == step}
        for j in confirmed_nodes(recent, step, min_matches, run, window, radius):
            if joined[j] is not None:
                edges.add((j, int(joined[j])))
    return sorted(edges)


class OnlineMapper:
    """The node rules on the stream, the Bayes filter over the nodes closed so far, and verified loop closures."""

    def __init__(self, matcher, config: MapperConfig, reject_desc, params: dict, labels: dict, loop: dict):
        self.builder = MapBuilder(matcher, config, keep_keyframes=True)
        self.matcher, self.config, self.reject_desc, self.params = matcher, config, reject_desc, params
        self.labels, self.min_gap, self.loop_matches = labels, int(loop["min_gap"]), int(loop["min_matches"])
        self.loop_k, self.loop_run = int(loop["candidates"]), int(loop["run"])
        self.loop_window, self.loop_radius = int(loop["window"]), int(loop["radius"])
        self._steps = 0
        self.filter: BayesFilter | None = None
        self.node_labels: list[str] = []
        self.loops: list[tuple[int, int]] = []
        self.pending: set[int] = set()  # old nodes the open node was verified to revisit
        # every checked revisit: [frame, old node, matcher inliers, the node it joined (None: none kept), step, rank
        # (0: the filter's answer, k: the k-th best-scoring other old node)], so that other loop settings are scored
        # without a rerun (loop_edges; benchmarks/live.py chooses them so)
        self.candidates: list[list] = []
        self._open: list[list] = []
        self._discarded = 0

    @property
    def num_nodes(self) -> int:
        return 0 if self.filter is None else self.filter.n

    def step(self, index: int, desc: np.ndarray, image: np.ndarray):
        """Localize the frame against the map so far, check a revisit, then let the node rules take it."""
        result, loop = None, None
        if self.filter is not None:
            result = self.filter.step(desc)
            oldest = self.filter.n - self.min_gap  # nodes at least min_gap older than the newest
            answer = result.node if result.accepted else None
            checked = []
            for j, rank in revisit_candidates(result.node_scores, answer, oldest, self.loop_k):
                # one view of a place can miss what another sees: the best of the node's keyframes
                best = max((self.matcher(k, image) for k in self.builder.nodes[j].keyframes), default=0)
                checked.append([index, j, int(best), None, self._steps, rank])
            self._open += checked
            recent = self.candidates[-(self.loop_k + 1) * self.loop_window :] + self._open  # <= k + 1 checks a step
            found = confirmed_nodes(recent, self._steps, self.loop_matches, self.loop_run, self.loop_window,
                                    self.loop_radius)  # fmt: skip
            if found:
                loop = max(found, key=lambda j: next(c[2] for c in checked if c[1] == j))
                self.pending |= found
        self._steps += 1
        self.builder.add(index, desc, image)
        self._absorb()
        return result, loop

    def locate(self, index: int, desc: np.ndarray, image: np.ndarray):
        """``step`` as the live loop takes it: (result, loop node, the region of the answer), and the record's
        extra fields (the map's size, the revisit found)."""
        result, loop = self.step(index, desc, image)
        region = self.node_labels[result.node] if result is not None else None
        return result, region, {"nodes": self.num_nodes, "loop": loop}

    @property
    def labels_now(self) -> list[str]:
        return self.node_labels

    def close(self, summary: dict, out: Path | None, sequence, fingerprint: str) -> None:
        """The stream ended: the last node closed, the loop closures into ``summary``, the map into ``out``."""
        self.finish()
        summary["nodes"] = self.num_nodes
        summary["loop_closures"] = [list(e) for e in self.loops]
        summary["loop_candidates"] = self.candidates
        summary["loop_min_matches"] = self.loop_matches
        if self.num_nodes:
            m = assemble_map(self.builder.nodes, self.builder.edges + self.loops, sequence, self.config, fingerprint,
                             self.labels)  # fmt: skip
            m.params = {**m.params, "online": True, "loop_closures": [list(e) for e in self.loops]}
            summary["map"] = str(m.save(out / "map.npz", overwrite=True))

    def _absorb(self) -> None:
        if len(self.builder.discarded) > self._discarded:  # the open node was too short: its revisits go with it
            self._discarded = len(self.builder.discarded)
            self.pending = set()
            self._settle(None)
        for node in self.builder.nodes[self.num_nodes :]:
            d = np.stack(node.descriptors)
            if self.filter is None:
                self.filter = BayesFilter([d], self.reject_desc, **self.params)
            else:
                self.filter.add_node(d)
            new = self.filter.n - 1
            self.node_labels += node_labels_by_majority([np.asarray(node.frames)], self.labels)
            self.loops += [(j, new) for j in sorted(self.pending)]
            self.pending = set()
            self._settle(new)

    def finish(self) -> None:
        self.builder.finish()
        self._absorb()
        self._settle(None)  # checked while no node was open: they joined none

    def _settle(self, node: int | None) -> None:
        """The open node's checked revisits are done: recorded with the node they joined (None: none kept)."""
        for c in self._open:
            c[3] = node
        self.candidates += self._open
        self._open = []
