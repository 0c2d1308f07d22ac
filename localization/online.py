"""The online mapper of ``colonmapper live`` without a map: the node rules on the stream (topological SLAM), the
Bayes filter over the nodes closed so far, and loop closures verified by the local-feature matcher."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from colonmapper.linking import fit_logistic, load_logistic, logistic_probability, resolve_verifier
from colonmapper.mapping import MapBuilder, MapperConfig, assemble_map, node_labels_by_majority
from colonmapper.models import shipped_file

from .bayes import BayesFilter

#: the old walk's nodes per new node a track may follow (faster is a fit of two chance matches, not a camera)
MAX_TRACK_SLOPE = 1.5
#: how far from the track's centre a candidate counts (old nodes); farther, and where there is no track, count this
FAR_FROM_TRACK = 5
LOOP_VERIFIER = ("colonmapper-loop-verifier", 1)
#: loop verifiers this package ships (``models/weights``), by the name ``loop.verifier`` takes: ``phantom``, fitted
#: for ``checkpoint=phantom`` with SIFT at 256 px on phantom training patients (benchmarks/live.py)
SHIPPED_LOOP_VERIFIERS = {"phantom": "phantom_loop_verifier.json"}
#: a candidate old node's evidence when the open node closes, as :meth:`LoopCloser.candidate_features` computes it
LOOP_FEATURES = (
    "inliers_best",  # the most inliers of one of the node's frames against the old node's keyframes, log
    "inliers_second",  # the second most (a chance match comes alone), log
    "passes",  # the node's frames past loop.min_matches, log
    "passes_floor",  # the node's frames past the track's floor (loop.track_matches), log
    "share",  # the share of the node's frames that checked this old node
    "predicted",  # the share of its checks made because the track predicted it
    "rank",  # its best descriptor rank among the scored candidates (candidates + 1 where only predicted), log
    "score",  # its best descriptor score (the filter's node score: the checkpoint's scale)
    "track_distance",  # old nodes from the track's centre, at most FAR_FROM_TRACK (also where there is no track)
    "tracking",  # 1 where a recent revisit gives a track
    "size",  # frames of the node, log
)


def loop_settings(loop_conf: dict, node_matches: int) -> dict:
    """The loop-closure settings the online mapper takes from conf/live.yaml's ``loop`` block: ``min_matches`` as
    given (0 included), or with null ``match_factor`` x the inliers a node's next image needs; ``track_matches``
    is ``track_factor`` x those inliers."""
    loop = {k: v for k, v in loop_conf.items() if k not in ("match_factor", "track_factor")}
    if loop["min_matches"] is None:
        loop["min_matches"] = round(float(loop_conf["match_factor"]) * node_matches)
    loop["track_matches"] = round(float(loop_conf["track_factor"]) * node_matches)
    return loop


class LoopCloser:
    """Which old nodes each frame is checked against, and, as each node closes, the old node it revisits.

    A frame is checked against the ``candidates`` old nodes of the best descriptor scores, and, once a revisit was
    found in the last ``track_nodes`` nodes, against the old node the track predicts and ``track_radius`` either
    side: the withdrawal walks back through the entry's places in order, so the revisits found so far say where the
    next one is (``track_slope`` old nodes per new node while one revisit gives no direction). When a node closes it
    revisits the old node of the most inliers among those that passed: a scored candidate needs more than
    ``min_matches`` inliers in ``frames`` of the node's frames (a chance match comes alone), a predicted one more
    than ``track_matches`` in ``track_frames``. Nodes between two revisits at most ``fill`` + 1 apart are linked to
    the old nodes between theirs (the views in between lost their matches, not their place).

    With a ``verifier`` (:func:`load_loop_verifier`'s) a node revisits the candidate of the highest probability
    when it reaches the verifier's threshold instead: the floors then only shape its evidence
    (:data:`LOOP_FEATURES`).

    Every check is recorded as [frame, old node, inliers, the node it joined (None: none kept), step, rank (0:
    predicted by the track, k: the k-th best descriptor score), descriptor score (None: not given)]; every
    candidate of a closed node as (node, old node, its features, the verifier's probability or None) in
    ``evidence``."""

    def __init__(self, rule: dict, verifier: dict | None = None):
        self.min_gap, self.min_matches = int(rule["min_gap"]), int(rule["min_matches"])
        self.k, self.frames = int(rule["candidates"]), int(rule["frames"])
        self.track_nodes, self.track_radius = int(rule["track_nodes"]), int(rule["track_radius"])
        self.track_matches, self.track_frames = int(rule["track_matches"]), int(rule["track_frames"])
        self.track_slope, self.fill = float(rule["track_slope"]), int(rule["fill"])
        self.verifier = verifier
        self.revisits: list[tuple[int, int]] = []  # (node, the old node it revisits), in the order found
        self.records: list[list] = []
        self.open: list[list] = []  # the open node's checks
        self.evidence: list[tuple[int, int, list[float], float | None]] = []

    def centre(self, node: int) -> int | None:
        """The old node the track predicts ``node`` revisits (None without a recent revisit)."""
        recent = [(b, a) for b, a in self.revisits if node - b <= self.track_nodes]
        if not recent:
            return None
        (b0, a0), (b1, a1) = recent[0], recent[-1]
        slope = (a1 - a0) / (b1 - b0) if b1 != b0 else self.track_slope
        return round(a1 + min(max(slope, -MAX_TRACK_SLOPE), MAX_TRACK_SLOPE) * (node - b1))

    def predicted(self, node: int, oldest: int) -> list[int]:
        """The old nodes (index < ``oldest``) the track predicts ``node`` revisits: none without a recent revisit."""
        centre = self.centre(node)
        if centre is None:
            return []
        return [a for a in range(centre - self.track_radius, centre + self.track_radius + 1) if 0 <= a < oldest]

    def candidates(self, node_scores: np.ndarray, closed: int) -> list[tuple[int, int]]:
        """(old node, rank) a frame is checked against while node ``closed`` (the count of closed nodes) is open:
        the track's predictions (rank 0), then the best descriptor scores not among them (ranks 1..candidates)."""
        oldest = closed - self.min_gap
        if oldest <= 0:
            return []
        out = [(a, 0) for a in self.predicted(closed, oldest)]
        taken = {a for a, _ in out}
        order = np.argsort(-np.asarray(node_scores[:oldest]), kind="stable")[: self.k]
        return out + [(int(a), r + 1) for r, a in enumerate(order) if int(a) not in taken]

    def check(
        self, frame: int, step: int, candidates: list[tuple[int, int]], inliers, scores: np.ndarray | None = None
    ) -> list[tuple[int, int]]:
        """Record the checks of one frame (``inliers(old node) -> int``; ``scores``: the frame's descriptor scores of
        the nodes); (old node, inliers) of those that passed."""
        passed = []
        for a, rank in candidates:
            n = int(inliers(a))
            score = None if scores is None else round(float(scores[a]), 6)
            self.open.append([frame, a, n, None, step, rank, score])
            if n > (self.track_matches if rank == 0 else self.min_matches):
                passed.append((a, n))
        return passed

    def candidate_features(self, node: int, checks: list[list]) -> dict[int, list[float]]:
        """The :data:`LOOP_FEATURES` of each old node the closing ``node``'s ``checks`` met."""
        frames = len({c[0] for c in checks})
        centre = self.centre(node)
        by_old: dict[int, list[list]] = {}
        for c in checks:
            by_old.setdefault(c[1], []).append(c)
        out = {}
        for a, cs in by_old.items():
            n = sorted((c[2] for c in cs), reverse=True)
            scored = [c[5] for c in cs if c[5] > 0]
            scores = [c[6] for c in cs if c[6] is not None]
            out[a] = [
                math.log1p(n[0]),
                math.log1p(n[1] if len(n) > 1 else 0),
                math.log1p(sum(v > self.min_matches for v in n)),
                math.log1p(sum(v > self.track_matches for v in n)),
                len(cs) / frames,
                sum(c[5] == 0 for c in cs) / len(cs),
                math.log1p(min(scored) if scored else self.k + 1),
                max(scores) if scores else 0.0,
                float(FAR_FROM_TRACK if centre is None else min(abs(a - centre), FAR_FROM_TRACK)),
                float(centre is not None),
                math.log1p(frames),
            ]
        return out

    def close(self, node: int | None) -> list[tuple[int, int]]:
        """The open node closed as ``node`` (None: it was too short to keep): its loop-closure edges (old node,
        node), those it fills in included."""
        checks, self.open = self.open, []
        for c in checks:
            c[3] = node
        self.records += checks
        if node is None or not checks:
            return []
        features = self.candidate_features(node, checks)
        olds = sorted(features)
        if self.verifier is not None:
            prob = logistic_probability(self.verifier, [features[a] for a in olds])
            self.evidence += [(node, a, features[a], float(p)) for a, p in zip(olds, prob)]
            ok = [(float(p), a) for a, p in zip(olds, prob) if p >= float(self.verifier["threshold"])]
        else:
            self.evidence += [(node, a, features[a], None) for a in olds]
            passes: dict[int, list[int]] = {}
            for _, a, n, _, _, rank, *_ in checks:
                need, frames = (self.track_matches, self.track_frames) if rank == 0 else (self.min_matches, self.frames)
                passes.setdefault(a, [frames, 0, 0])
                passes[a][1] += n > need
                passes[a][2] = max(passes[a][2], n)
            ok = [(best, a) for a, (frames, count, best) in passes.items() if count >= frames]
        if not ok:
            return []
        old = max(ok)[1]
        edges = []
        if self.revisits and 1 < node - self.revisits[-1][0] <= self.fill + 1:
            b0, a0 = self.revisits[-1]
            for b in range(b0 + 1, node):
                a = round(a0 + (old - a0) * (b - b0) / (node - b0))
                if a <= b - self.min_gap:
                    edges.append((a, b))
        self.revisits.append((node, old))
        return edges + [(old, node)]


def replay_loop_closures(
    rule: dict,
    steps: list[list],
    node_scores: Callable[[int, int], np.ndarray],
    inliers: Callable[[int, int], int],
    verifier: dict | None = None,
) -> tuple[list[tuple[int, int]], list[list], list[tuple]]:
    """The loop closures the online mapper makes with ``rule`` (:func:`loop_settings`'s) and ``verifier``, from a
    run's ``loop_steps`` (summary.json: [frame, nodes closed, the node it joined] per step; the node rules do not
    depend on the loop settings) without its matching: ``node_scores(frame, closed)`` the frame's descriptor scores
    of the first ``closed`` nodes, ``inliers(old node, frame)`` the matcher's best over that node's keyframes.
    Returns the edges, the check records and each candidate's evidence (:class:`LoopCloser`'s); other settings are
    so scored from one table of inliers, and a verifier is fitted on the evidence."""
    closer, edges, group = LoopCloser(rule, verifier), [], object()
    for step, (frame, closed, joined) in enumerate(steps):
        if joined != group and step:  # the frames of one open node run until the node it joined changes
            edges += closer.close(group)
        group = joined
        scores = node_scores(int(frame), int(closed))
        checked = closer.candidates(scores, int(closed))
        closer.check(int(frame), step, checked, lambda a, f=int(frame): inliers(a, f), scores)
    edges += closer.close(None if not steps else group)
    return edges, closer.records, closer.evidence


def fit_loop_verifier(evidence: list[tuple], truth, c: float = 1.0, balanced: bool = False) -> dict:
    """A loop verifier (logistic regression, linking/verifier.py's model) of ``truth`` (one per candidate: does the
    node revisit that old node) on the candidates' evidence (:func:`replay_loop_closures`' third part), fitted on
    training patients; choose its ``threshold`` on validation patients (benchmarks/live.py)."""
    return fit_logistic([e[2] for e in evidence], truth, LOOP_FEATURES, LOOP_VERIFIER, c=c, balanced=balanced)


def load_loop_verifier(name: str | Path) -> dict:
    """The loop verifier ``loop.verifier`` names (a file, or a shipped name: :data:`SHIPPED_LOOP_VERIFIERS`),
    checked (refused in one line: missing, another format)."""
    if str(name) in SHIPPED_LOOP_VERIFIERS:
        name = shipped_file(SHIPPED_LOOP_VERIFIERS[str(name)])
    path = resolve_verifier(name, "loop.verifier", "loop verifier", "benchmarks/live.py --save-verifier")
    return load_logistic(path, LOOP_VERIFIER, LOOP_FEATURES, "loop verifier")


class OnlineMapper:
    """The node rules on the stream, the Bayes filter over the nodes closed so far, and verified loop closures."""

    overlaps = True  # its matching runs beside the next frame's describing (live's ``pipeline``)

    def __init__(
        self,
        matcher,
        config: MapperConfig,
        reject_desc,
        params: dict,
        labels: dict,
        loop: dict,
        verifier: dict | None = None,
    ):
        self.builder = MapBuilder(matcher, config, keep_keyframes=True)
        self.matcher, self.config, self.reject_desc, self.params = matcher, config, reject_desc, params
        self.labels = labels
        self.closer = LoopCloser(loop, verifier)
        self.filter: BayesFilter | None = None
        self.node_labels: list[str] = []
        self.loops: list[tuple[int, int]] = []
        # per step [frame, nodes closed, the node it joined (None: none kept)]: replay_loop_closures' input
        self.steps: list[list] = []
        self._unsettled = 0  # steps of the open node
        self._discarded = 0

    @property
    def num_nodes(self) -> int:
        return 0 if self.filter is None else self.filter.n

    @property
    def candidates(self) -> list[list]:
        """Every check so far (:class:`LoopCloser`'s records; the open node's joined None)."""
        return self.closer.records + self.closer.open

    def step(self, index: int, desc: np.ndarray, image: np.ndarray):
        """Localize the frame against the map so far, check it against old nodes, then let the node rules take it.
        Returns the filter's result and the old node this frame matched best among its passing checks (None)."""
        result, seen = None, None
        if self.filter is not None:
            result = self.filter.step(desc)
            nodes = self.builder.nodes

            def inliers(j: int) -> int:  # one view of a place can miss what another sees: the best keyframe
                return max((self.matcher(k, image) for k in nodes[j].keyframes), default=0)

            checked = self.closer.candidates(result.node_scores, self.filter.n)
            passed = self.closer.check(index, len(self.steps), checked, inliers, result.node_scores)
            if passed:
                seen = max(passed, key=lambda p: p[1])[0]
        self.steps.append([index, self.num_nodes, None])
        self.builder.add(index, desc, image)
        self._absorb()
        return result, seen

    def prepare(self, image: np.ndarray):
        """What of ``image`` can be found before its turn, in the describer's thread: the matcher's features (None
        where the matcher finds none ahead)."""
        ahead = getattr(self.matcher, "features_ahead", None)
        return None if ahead is None else ahead(image)

    def locate(self, index: int, desc: np.ndarray, image: np.ndarray, prepared=None):
        """``step`` as the live loop takes it: (result, loop node, the region of the answer), and the record's
        extra fields (the map's size, the revisit found). ``prepared``: what ``prepare`` found of ``image``."""
        if prepared is not None:
            self.matcher.remember(image, prepared)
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
        summary["loop_steps"] = self.steps
        summary["loop_min_matches"] = self.closer.min_matches
        summary["loop_track_matches"] = self.closer.track_matches
        v = self.closer.verifier
        summary["loop_verifier"] = None if v is None else {"threshold": v["threshold"], "fitted_on": v["fitted_on"]}
        if self.num_nodes:
            m = assemble_map(self.builder.nodes, self.builder.edges + self.loops, sequence, self.config, fingerprint,
                             self.labels)  # fmt: skip
            m.params = {**m.params, "online": True, "loop_closures": [list(e) for e in self.loops]}
            summary["map"] = str(m.save(out / "map.npz", overwrite=True))

    def _absorb(self) -> None:
        if len(self.builder.discarded) > self._discarded:  # the open node was too short: its checks join none
            self._discarded = len(self.builder.discarded)
            self._close(None)
        for node in self.builder.nodes[self.num_nodes :]:
            d = np.stack(node.descriptors)
            if self.filter is None:
                self.filter = BayesFilter([d], self.reject_desc, **self.params)
            else:
                self.filter.add_node(d)
            new = self.filter.n - 1
            self.node_labels += node_labels_by_majority([np.asarray(node.frames)], self.labels)
            keep = getattr(self.matcher, "keep", None)  # every later frame may be checked against its keyframes
            for k in node.keyframes if keep is not None else ():
                keep(k)
            self.loops += self._close(new)

    def finish(self) -> None:
        self.builder.finish()
        self._absorb()
        self._close(None)  # checked while no node was open: they joined none

    def _close(self, node: int | None) -> list[tuple[int, int]]:
        """The open node closed as ``node`` (None: not kept): its steps joined it; its loop closures."""
        for s in self.steps[self._unsettled :]:
            s[2] = node
        self._unsettled = len(self.steps)
        return self.closer.close(node)
