"""The online mapper of ``colonmapper live`` without a map: the node rules on the stream (topological SLAM), the
Bayes filter over the nodes closed so far, and loop closures verified by the local-feature matcher."""

from __future__ import annotations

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


class OnlineMapper:
    """The node rules on the stream, the Bayes filter over the nodes closed so far, and verified loop closures."""

    def __init__(self, matcher, config: MapperConfig, reject_desc, params: dict, labels: dict, loop: dict):
        self.builder = MapBuilder(matcher, config, keep_keyframes=True)
        self.matcher, self.config, self.reject_desc, self.params = matcher, config, reject_desc, params
        self.labels, self.min_gap, self.loop_matches = labels, int(loop["min_gap"]), int(loop["min_matches"])
        self.filter: BayesFilter | None = None
        self.node_labels: list[str] = []
        self.loops: list[tuple[int, int]] = []
        self.pending: set[int] = set()  # old nodes the open node was verified to revisit
        # every checked revisit: [frame, old node, matcher inliers, the node it joined (None: none kept)], so that
        # another loop.min_matches can be scored without a rerun (benchmarks/live.py chooses it so)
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
            j = result.node
            if result.accepted and self.filter.n - 1 - j >= self.min_gap:
                # one view of a place can miss what another sees: the best of the node's keyframes
                best = max((self.matcher(k, image) for k in self.builder.nodes[j].keyframes), default=0)
                self._open.append([index, j, int(best), None])
                if best > self.loop_matches:
                    loop = j
                    self.pending.add(j)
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
