"""Automatic cluster linking: which COLMAP clusters of a sequence image the same colon place.

The covis stage leaves a colonoscopy in many clusters (15 on the demo's 600 frames); training needs to know which
of them are the same place, or the same tissue seen twice (entry and withdrawal) is mined as a negative of
itself. A person links them by hand (the paper labelled 1.3k pairs); this step decides from three sources, each
an option whose effect ``benchmarks/cluster_linking.py`` measures:

(a) descriptor similarity between the clusters, aggregated over evenly spaced images of each (the mean of the
    ``top_images`` best image-to-cluster similarities, both ways), min-max scaled over the sequence's pairs;
(b) verification by the local-feature matcher on every image pair of each cluster's best candidates: the
    ``verify_rank``-th best inlier count (one lucky image pair makes no link), above ``verify_floor`` (what
    unrelated clusters reach by chance), over twice the matcher's ``min_matches``, capped at 1;
(c) priors of a colonoscopy: clusters with frames within ``temporal_full`` of each other, less surely up to
    ``temporal_gap`` (COLMAP broke between neighbouring views), and the entry/withdrawal mirror around the turning
    point (the cecum): a place met at position p of the entry is met again near p of the withdrawal (a cluster may
    hold several runs of frames, cut where they lie over ``run_gap`` frames apart);
(d) alignment: the withdrawal does not walk back at the entry's pace (it pauses, goes back and forth), so the
    links a first pass is sure of pin matched (entry frame, withdrawal frame) pairs, a monotone map through them
    places every entry frame in the withdrawal, and a pair's alignment says how close its runs lie under it.

A pair's confidence is the weighted mean of the enabled parts; pairs at or above ``threshold`` are links (with
alignment, a first pass without it chooses the anchors). Where
ground truth exists (the phantom's coverage, C3VD), each pair's truth and the precision/recall are reported.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np

from colonmapper.colmap_covis import (
    cluster_links_from_groundtruth,
    linked_clusters,
    load_covis,
    pair_overlap_from_groundtruth,
    write_pairs_csv,
)
from colonmapper.conf import load_conf, merge_conf
from colonmapper.data import open_sequence, read_labels, resolve_mask
from colonmapper.errors import ColonMapperError
from colonmapper.evaluation import average_precision
from colonmapper.mapping import REGION_COLORS, TopoMap, build_matcher, node_labels_by_majority, relative_image_paths
from colonmapper.models import describer_device, global_descriptors, open_describer
from colonmapper.outputs import (
    atomic_path,
    check_output,
    check_writable,
    prepare_output_dir,
    write_json_atomic,
    write_text_atomic,
)
from colonmapper.pr import at_threshold, pr_plot, precision_recall
from colonmapper.runtime import progress, pyplot

from .suggest import tiny_image_descriptors
from .verifier import load_verifier, probability, resolve_verifier

logger = logging.getLogger(__name__)

#: conf/link.yaml's ``link`` block with its matcher (conf/matcher/sift.yaml)
default_conf = {**load_conf("link", "link"), "matcher": load_conf("matcher/sift")}
PARTS = ("descriptor", "verification", "temporal", "mirror", "alignment")


def cluster_frames(covis: dict) -> dict[int, np.ndarray]:
    """Registered frames of each cluster, in frame order."""
    reg = covis["cluster"] >= 0
    frames, cl = covis["frame_ids"][reg], covis["cluster"][reg]
    return {int(c): np.sort(frames[cl == c]) for c in np.unique(cl)}


def evenly(frames: np.ndarray, n: int) -> np.ndarray:
    """At most ``n`` frames spread evenly over ``frames`` (the first and the last included)."""
    if len(frames) <= n:
        return frames
    return frames[np.unique(np.round(np.linspace(0, len(frames) - 1, n)).astype(int))]


def aggregate_similarity(da: np.ndarray, db: np.ndarray, top: int) -> tuple[float, tuple[int, int]]:
    """Similarity of two clusters from their images' descriptors: every image's best similarity to the other
    cluster, both ways, and the mean of the ``top`` best (one lucky pair does not make a link); with the indices
    of the most similar image pair."""
    sim = da @ db.T
    best = np.r_[sim.max(1), sim.max(0)]
    i, j = np.unravel_index(int(np.argmax(sim)), sim.shape)
    return float(np.sort(best)[-max(1, top) :].mean()), (int(i), int(j))


def turning_point(seq_dir: str | Path, frame_ids: np.ndarray, turn: str | int) -> float:
    """The frame where the scope turns from entry to withdrawal: the given frame, or (``auto``) the middle of the
    labelled cecum when the sequence has region labels, else the middle of the sequence."""
    if str(turn) != "auto":
        try:
            return float(turn)
        except ValueError:
            raise ColonMapperError(f"link.turn='{turn}': expected auto or a frame number") from None
    labels_file = Path(seq_dir) / "labels.csv"
    if labels_file.is_file():
        labels = read_labels(labels_file)
        cecum = [f for f, r in labels.items() if r == "cecum"]
        if cecum:
            return float(np.median(cecum))
    return float((frame_ids.min() + frame_ids.max()) / 2)


def segments(frames: np.ndarray, gap: int) -> list[np.ndarray]:
    """A cluster's frames cut into runs where consecutive frames lie more than ``gap`` apart (COLMAP may register
    the start and the end of an exploration, both in the rectum, in one model)."""
    cuts = np.flatnonzero(np.diff(frames) > gap) + 1
    return np.split(frames, cuts)


def temporal_prior(a: np.ndarray, b: np.ndarray, gap: int, full: int | None = None) -> float:
    """How surely two clusters are one place because COLMAP broke between neighbouring views: 1 when a frame of one
    lies within ``full`` frames of a frame of the other (views that close share tissue), falling linearly to 0 at
    ``gap`` frames (a longer break: the scope may have turned away); ``full`` None: 1 up to ``gap``, then 0."""
    j = np.clip(np.searchsorted(b, a), 1, len(b) - 1) if len(b) > 1 else np.zeros(len(a), int)
    nearest = float(np.minimum(np.abs(a - b[j]), np.abs(a - b[np.maximum(j - 1, 0)])).min())
    full = gap if full is None else min(int(full), gap)
    if nearest <= full:
        return 1.0
    return 0.0 if nearest >= gap else float((gap - nearest) / (gap - full))


def add_temporal(pairs: list[dict], clusters: dict[int, np.ndarray], conf: dict) -> None:
    """Adds ``temporal`` to the pairs of one sequence: :func:`temporal_prior` with ``conf``'s gaps (None with
    ``conf["temporal_prior"]`` off)."""
    gap, full = int(conf["temporal_gap"]), int(conf["temporal_full"])
    for p in pairs:
        fa, fb = clusters[p["cluster_a"]], clusters[p["cluster_b"]]
        p["temporal"] = temporal_prior(fa, fb, gap, full) if conf["temporal_prior"] else None


def opposite_runs(a: np.ndarray, b: np.ndarray, turn: float, gap: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """The (entry run, withdrawal run) pairs of two clusters: a run of one before the turn and a run of the other
    after it (by their medians), the clusters cut into runs by :func:`segments`."""
    out = []
    for ra in segments(a, gap):
        for rb in segments(b, gap):
            ca, cb = float(np.median(ra)), float(np.median(rb))
            if (ca - turn) * (cb - turn) < 0:
                out.append((ra, rb) if ca < turn else (rb, ra))
    return out


def mirror_prior(
    a: np.ndarray, b: np.ndarray, turn: float, start: float, end: float, sigma: float, gap: int = 10
) -> float:
    """How well a run of one cluster in the entry mirrors a run of the other in the withdrawal, the best over runs:
    exp(-d^2 / 2 sigma^2) with d the difference of their positions as fractions of their phases (entry from the
    turn back to the start, withdrawal from the turn on); 0 when no two runs lie on opposite sides of the turn."""
    best = 0.0
    for entry, withdrawal in opposite_runs(a, b, turn, gap):
        pe = (turn - float(np.median(entry))) / max(turn - start, 1.0)
        pw = (float(np.median(withdrawal)) - turn) / max(end - turn, 1.0)
        best = max(best, float(np.exp(-0.5 * ((pe - pw) / sigma) ** 2)))
    return best


def phase_map(anchors: list[tuple[int, int]], turn: float, start: float, end: float) -> Callable:
    """The withdrawal frame where each entry frame's place is met again: a decreasing map through the ``anchors``
    (entry frame, withdrawal frame), the turn (met at once) and the ends (the scope leaves where it came in), by
    isotonic regression (a wrong anchor bends the map locally instead of folding it); linear between them."""
    from sklearn.isotonic import IsotonicRegression

    pts = [(turn, turn), (start, end), *anchors]
    x, y = np.array(pts, float).T
    # the turn and the ends are known better than any one matched frame pair
    weight = np.r_[len(anchors) + 1.0, len(anchors) + 1.0, np.ones(len(anchors))]
    iso = IsotonicRegression(increasing=False).fit(x, y, sample_weight=weight)
    xs = np.unique(x)
    ys = iso.predict(xs)
    return lambda f: np.interp(np.asarray(f, float), xs, ys)


def alignment_prior(
    a: np.ndarray, b: np.ndarray, to_withdrawal: Callable, turn: float, end: float, sigma: float, gap: int = 10
) -> float:
    """How close a run of one cluster in the entry, placed in the withdrawal by ``to_withdrawal``
    (:func:`phase_map`), lies to a run of the other in the withdrawal, the best over runs: exp(-d^2 / 2 sigma^2)
    with d the gap between the placed interval and the run (0 where they overlap) as a fraction of the withdrawal;
    0 when no two runs lie on opposite sides of the turn."""
    best = 0.0
    for entry, withdrawal in opposite_runs(a, b, turn, gap):
        placed = to_withdrawal(entry)
        d = max(0.0, placed.min() - withdrawal.max(), withdrawal.min() - placed.max()) / max(end - turn, 1.0)
        best = max(best, float(np.exp(-0.5 * (d / sigma) ** 2)))
    return best


def anchor_frames(pairs: list[dict], confidences: list[float], turn: float, threshold: float) -> list[tuple[int, int]]:
    """The matched (entry frame, withdrawal frame) pairs of the pairs whose confidence reaches ``threshold``."""
    out = []
    for p, c in zip(pairs, confidences):
        if c < threshold:
            continue
        for fa, fb, _ in p.get("matched_frames", ()):
            if (fa - turn) * (fb - turn) < 0:
                out.append((int(min(fa, fb)), int(max(fa, fb))))
    return out


def add_alignment(
    pairs: list[dict], clusters: dict[int, np.ndarray], turn: float, start: float, end: float, conf: dict
) -> None:
    """Adds ``alignment`` to the pairs of one sequence (None with ``conf["alignment"]`` off): anchors from the pairs
    the weights of the other parts are sure of (``anchor_threshold``), :func:`phase_map` through them,
    :func:`alignment_prior` of every pair."""
    for p in pairs:
        p["alignment"] = None
    if not conf["alignment"]:
        return
    first = [confidence(p, conf["weights"]) for p in pairs]  # alignment is None: it weighs nothing yet
    to_withdrawal = phase_map(anchor_frames(pairs, first, turn, float(conf["anchor_threshold"])), turn, start, end)
    sigma, gap = float(conf["alignment_sigma"]), int(conf["run_gap"])
    for p in pairs:
        p["alignment"] = alignment_prior(clusters[p["cluster_a"]], clusters[p["cluster_b"]], to_withdrawal, turn, end,
                                         sigma, gap)  # fmt: skip


def link_curve(scores: np.ndarray, truth: np.ndarray) -> dict:
    """The PR curve of link confidence against the true links, and its average precision (the retrieval
    benchmarks' non-interpolated AP: each true link's precision, ties counted pessimistically)."""
    ap = average_precision(scores, np.flatnonzero(truth), "non_interpolated") if np.asarray(truth).any() else 0.0
    return {**precision_recall(scores, truth), "ap": ap}


def pr_figure(curves: dict[str, dict], path: str | Path, title: str = "cluster links") -> Path:
    """Precision/recall curves of link confidence (one per variant); dotted: precision 0.95 and recall 0.7, the
    operating point linking aims for (a false link removes true negatives from training)."""
    labelled = {name: {**c, "label": f"{name} (AP {c['ap']:.2f})"} for name, c in curves.items()}
    return pr_plot(labelled, path, title, guides=(0.95, 0.7))


def link_sequence(
    covis_path: str | Path,
    describer,
    conf: dict | None = None,
    device: str = "cpu",
    matcher: Callable | None = None,
) -> dict:
    """Score every cluster pair of one ``covis.npz``; returns ``{"sequence", "clusters", "pairs": [...]}`` where
    each pair has its parts, ``confidence``, ``linked`` and, with ground truth, ``truth``. ``describer``: a
    checkpoint or ONNX describer, or None for tiny-image descriptors; ``matcher``: ``(image, image) -> inliers``,
    by default the one ``conf["matcher"]`` names."""
    conf = merge_conf(default_conf, conf)
    covis = load_covis(covis_path)
    seq = open_sequence(covis["sequence"])
    clusters = cluster_frames(covis)
    if len(clusters) < 2:
        raise ColonMapperError(f"{covis_path}: fewer than two clusters, nothing to link")
    ids = sorted(clusters)
    samples = {c: evenly(clusters[c], int(conf["images_per_cluster"])) for c in ids}
    images = {c: np.stack([seq.read(int(f)) for f in samples[c]]) for c in ids}
    if describer is None:
        desc = {c: tiny_image_descriptors(images[c]) for c in ids}
    else:
        desc = {c: global_descriptors(describer, images[c]) for c in ids}
    pairs = []
    for i, a in enumerate(ids):
        for b in ids[i + 1 :]:
            s, (ia, ib) = aggregate_similarity(desc[a], desc[b], int(conf["top_images"]))
            pairs.append({"cluster_a": a, "cluster_b": b, "similarity": s, "best": [int(ia), int(ib)]})
    sims = np.array([p["similarity"] for p in pairs])
    lo, hi = float(sims.min()), float(sims.max())
    for p in pairs:
        p["descriptor"] = (p["similarity"] - lo) / (hi - lo) if hi > lo else 1.0
    _candidate_ranks(pairs, clusters)
    if conf["verify"]:
        matcher = matcher or build_matcher(dict(conf["matcher"]), resolve_mask("auto", seq), device)
        verify_pairs(pairs, samples, images, matcher, conf)
    turn = turning_point(covis["sequence"], covis["frame_ids"], conf["turn"])
    start, end = float(covis["frame_ids"].min()), float(covis["frame_ids"].max())
    for p in pairs:
        fa, fb = clusters[p["cluster_a"]], clusters[p["cluster_b"]]
        p["mirror"] = (
            mirror_prior(fa, fb, turn, start, end, float(conf["mirror_sigma"]), int(conf["run_gap"]))
            if conf["mirror_prior"]
            else None
        )
    add_temporal(pairs, clusters, conf)
    add_alignment(pairs, clusters, turn, start, end, conf)
    decide(pairs, conf)
    if conf["verify"] and int(conf["positive_inliers"]) > 0 and int(conf["positive_radius"]) > 0:
        densify_matches(pairs, clusters, seq, matcher, int(conf["positive_radius"]), int(conf["positive_inliers"]))
    truth = _truth(covis, float(conf["gt_overlap"]))
    if truth is not None:
        for p in pairs:
            p["truth"] = (p["cluster_a"], p["cluster_b"]) in truth
    res = {"sequence": covis["sequence"], "covis": str(covis_path), "clusters": len(ids), "turn": turn, "pairs": pairs}
    res["positives"] = verified_positives(pairs, int(conf["positive_inliers"]))
    if truth is not None and res["positives"]:
        overlap = pair_overlap_from_groundtruth(covis["sequence"], res["positives"])
        res["positives_precision"] = float(np.mean(overlap >= float(conf["gt_overlap"])))
    res["_described"] = {"frames": clusters, "samples": samples, "descriptors": desc, "seq": seq}  # for the map
    return res


def exploration_map(res: dict, described: dict, fingerprint: str) -> TopoMap:
    """The exploration as a topological map: one node per group of linked clusters (each cluster's described
    images), ordered by first appearance, with an edge between the nodes of clusters that follow each other in
    time; where entry and withdrawal were linked, the edges close a loop. Written in the map format, so that
    ``localize`` and ``view`` use it. ``described``: the ``_described`` entry :func:`link_sequence` returns."""
    d = described
    comps = linked_clusters([(p["cluster_a"], p["cluster_b"]) for p in res["pairs"] if p["linked"]])
    groups: dict[int, list[int]] = {}
    for c in sorted(d["frames"]):
        root = min(comps.get(c, {c}))
        groups.setdefault(root, []).append(c)
    nodes = sorted(groups.values(), key=lambda cs: min(int(d["frames"][c][0]) for c in cs))
    node_of = {c: i for i, cs in enumerate(nodes) for c in cs}
    frames, desc, sizes = [], [], []
    for cs in nodes:
        f = np.concatenate([d["samples"][c] for c in cs])
        order = np.argsort(f, kind="stable")
        frames.append(f[order])
        desc.append(np.concatenate([d["descriptors"][c] for c in cs])[order])
        sizes.append(len(f))
    in_time = sorted(d["frames"], key=lambda c: int(d["frames"][c][0]))
    edges = sorted(
        {tuple(sorted((node_of[a], node_of[b]))) for a, b in zip(in_time, in_time[1:])}
        - {(i, i) for i in range(len(nodes))}
    )
    seq = d["seq"]
    labels_file = Path(res["sequence"]) / "labels.csv"
    labels = read_labels(labels_file) if labels_file.is_file() else {}
    all_frames = np.concatenate(frames)
    return TopoMap(
        node_ptr=np.r_[0, np.cumsum(sizes)],
        image_frames=all_frames,
        image_desc=np.concatenate(desc).astype(np.float32),
        node_labels=np.array(node_labels_by_majority(frames, labels)),
        edges=np.array(edges, np.int64).reshape(-1, 2),
        fingerprint=fingerprint,
        sequence_root=str(seq.source),
        image_paths=relative_image_paths(seq, all_frames),
        params={"source": "colonmapper link", "clusters": res["clusters"]},
    )


def graph_figure(topomap: TopoMap, path: str | Path) -> Path:
    """The exploration graph: nodes in order of first appearance coloured by region, consecutive nodes joined
    below the line, every other edge (a loop: the same place met again) as an arc above it."""
    from matplotlib.patches import Arc  # with pyplot(): only when a figure is drawn

    plt = pyplot()

    n = topomap.num_nodes
    fig, ax = plt.subplots(figsize=(max(6, 0.35 * n), 3.2))
    for a, b in topomap.edges:
        a, b = int(a), int(b)
        if b - a == 1:
            ax.plot([a, b], [0, 0], color="0.6", lw=1.2, zorder=1)
        else:
            ax.add_patch(Arc(((a + b) / 2, 0), b - a, 0.9 * (b - a), theta1=0, theta2=180, color="0.3", lw=1.2))
    colours = [np.array(REGION_COLORS.get(str(lbl), REGION_COLORS["none"])) / 255 for lbl in topomap.node_labels]
    sizes = np.diff(topomap.node_ptr)
    ax.scatter(np.arange(n), np.zeros(n), s=30 + 8 * sizes, c=colours, edgecolors="k", zorder=2)
    for region in dict.fromkeys(str(lbl) for lbl in topomap.node_labels):
        ax.scatter([], [], c=[np.array(REGION_COLORS.get(region, REGION_COLORS["none"])) / 255], label=region)
    ax.set_xlim(-1, n)
    ax.set_ylim(-0.6, max(1.0, 0.5 * n))
    ax.set_yticks([])
    ax.set_xlabel("node (order of first appearance); arcs: loops where the same place is met again")
    ax.legend(fontsize=7, ncol=4, loc="upper left")
    fig.tight_layout()
    with atomic_path(path, overwrite=True) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return Path(path)


def _candidate_ranks(pairs: list[dict], clusters: dict[int, np.ndarray]) -> None:
    """Each pair's ``rank`` (1: the other cluster is the most similar to one of the two) and the clusters' sizes."""
    by_cluster: dict[int, list[dict]] = {}
    for p in pairs:
        by_cluster.setdefault(p["cluster_a"], []).append(p)
        by_cluster.setdefault(p["cluster_b"], []).append(p)
    for ps in by_cluster.values():
        for r, p in enumerate(sorted(ps, key=lambda q: -q["similarity"]), 1):
            p["rank"] = min(p.get("rank", r), r)
    for p in pairs:
        p["size_a"], p["size_b"] = len(clusters[p["cluster_a"]]), len(clusters[p["cluster_b"]])


def decide(pairs: list[dict], conf: dict) -> None:
    """Each pair's ``confidence`` and ``linked``: the verifier's probability and threshold when ``conf["verifier"]``
    names one (mapping/verifier.py), else the weighted mean of the parts against ``conf["threshold"]``."""
    verifier = conf.get("verifier")
    if verifier:
        v = load_verifier(resolve_verifier(verifier)) if not isinstance(verifier, dict) else verifier
        for p, prob in zip(pairs, probability(v, pairs)):
            p["confidence"], p["linked"] = float(prob), bool(prob >= float(v["threshold"]))
        return
    for p in pairs:
        p["confidence"] = confidence(p, conf["weights"])
        p["linked"] = bool(p["confidence"] >= float(conf["threshold"]))


def confidence(pair: dict, weights: dict) -> float:
    """Weighted mean of the parts the pair has (a disabled part is None and weighs nothing)."""
    num = den = 0.0
    for part in PARTS:
        v, w = pair.get(part), float(weights.get(part, 0.0))
        if v is None or w <= 0:
            continue
        num, den = num + w * float(v), den + w
    return num / den if den else 0.0


def verify_pairs(pairs: list[dict], samples: dict, images: dict, matcher: Callable, conf: dict) -> None:
    """Adds ``inliers``, ``inliers_best``, ``verified_frames``, ``matched_frames`` (each image's best partner above
    ``verify_floor``: frame a, frame b, inliers) and ``verification`` to the pairs: the matcher's
    inlier counts over every image pair of each cluster's best candidates (others: 0). The descriptors cannot
    tell which images of two clusters see the same tissue (their similarities lie within 0.96-0.99), so the whole
    grid is matched and a pair's evidence is its ``verify_rank``-th best count: images next to a covisible one are
    covisible too, chance inliers come alone (benchmarks/cluster_linking.py)."""
    floor = float(conf["verify_floor"])
    full = 2.0 * float(conf["matcher"]["min_matches"]) - floor
    k, rank = int(conf["candidates"]), max(1, int(conf["verify_rank"]))
    by_cluster: dict[int, list[dict]] = {}
    for p in pairs:
        by_cluster.setdefault(p["cluster_a"], []).append(p)
        by_cluster.setdefault(p["cluster_b"], []).append(p)
    chosen = {id(p) for ps in by_cluster.values() for p in sorted(ps, key=lambda q: -q["similarity"])[:k]}
    # one array object per image, kept: the SIFT matcher caches features by object (a stack's rows would be new
    # views on every access, and every match would detect again: 5 s instead of under 1 s per cluster pair); pairs
    # come in cluster order, so one cluster's images stay cached across its candidates
    views = {c: list(v) for c, v in images.items()}
    for p in progress([p for p in pairs if id(p) in chosen], desc="verify cluster pairs"):
        a, b = p["cluster_a"], p["cluster_b"]
        counts = np.array([[int(matcher(x, y)) for y in views[b]] for x in views[a]])
        ranked = np.sort(counts, axis=None)[::-1]
        p["inliers"] = int(ranked[min(rank, ranked.size) - 1])
        i, j = np.unravel_index(int(np.argmax(counts)), counts.shape)
        p["inliers_best"], p["verified_frames"] = int(counts[i, j]), [int(samples[a][i]), int(samples[b][j])]
        # each image's best partner in the other cluster, above chance: the frame pairs positives come from
        rows = [(int(samples[a][r]), int(samples[b][c]), int(counts[r, c])) for r, c in enumerate(counts.argmax(1))]
        cols = [(int(samples[a][r]), int(samples[b][c]), int(counts[r, c])) for c, r in enumerate(counts.argmax(0))]
        p["matched_frames"] = sorted({m for m in rows + cols if m[2] > floor})
    for p in pairs:
        p["verification"] = float(np.clip((p.get("inliers", 0) - floor) / full, 0.0, 1.0)) if full > 0 else 0.0


def densify_matches(
    pairs: list[dict], clusters: dict[int, np.ndarray], seq, matcher: Callable, radius: int, min_inliers: int
) -> None:
    """Adds to each linked pair's ``matched_frames`` the registered frames within ``radius`` frames of each of
    its matched frame pairs (at least ``min_inliers``), matched against each other: verification sees only
    evenly spaced images, so it finds a few anchors per place; their neighbours see the same tissue from nearby
    poses and give training many more positives across passes for a few hundred matches per anchor."""
    images: dict[int, np.ndarray] = {}  # one array per frame, kept: the SIFT matcher caches features by object

    def image(f: int) -> np.ndarray:
        if f not in images:
            images[f] = seq.read(f)
        return images[f]

    jobs = []
    for p in pairs:
        anchors = [(a, b) for a, b, n in p.get("matched_frames", ()) if n >= min_inliers] if p["linked"] else []
        if anchors:
            jobs.append((p, anchors))
    for p, anchors in progress(jobs, desc="match around verified pairs"):
        fa, fb = clusters[p["cluster_a"]], clusters[p["cluster_b"]]
        found = {(int(a), int(b)): int(n) for a, b, n in p["matched_frames"]}
        verified = set(found)
        for a0, b0 in anchors:
            for a in fa[np.abs(fa - a0) <= radius]:
                for b in fb[np.abs(fb - b0) <= radius]:
                    if (int(a), int(b)) not in found:
                        found[int(a), int(b)] = int(matcher(image(int(a)), image(int(b))))
        p["matched_frames"] = sorted((a, b, n) for (a, b), n in found.items() if (a, b) in verified or n >= min_inliers)


def verified_positives(pairs: list[dict], min_inliers: int) -> list[tuple[int, int]]:
    """Frame pairs for training (``positives.csv``: query_frame, positive_frame): in every linked cluster pair,
    each verified image and its best partner in the other cluster where they share ``min_inliers`` matcher
    inliers, both ways. Entry and withdrawal see a place from other poses and under other light: the positives
    COLMAP's sequential clusters lack (theirs are neighbouring frames). A frame keeps the partner it shares most
    inliers with (training takes one labelled positive per query); none where ``min_inliers`` is 0."""
    if min_inliers <= 0:
        return []
    best: dict[int, tuple[int, int]] = {}
    for p in pairs:
        if not p["linked"]:
            continue
        for fa, fb, n in p.get("matched_frames", ()):
            if n < min_inliers:
                continue
            for q, pos in ((fa, fb), (fb, fa)):
                if q not in best or n > best[q][1]:
                    best[q] = (pos, n)
    return [(q, best[q][0]) for q in sorted(best)]


def _truth(covis: dict, overlap: float) -> set[tuple[int, int]] | None:
    if not (Path(covis["sequence"]) / "coverage.npz").is_file():
        return None
    return set(cluster_links_from_groundtruth(covis, covis["sequence"], overlap))


def link(
    covis_paths: list[str],
    out: str | Path,
    *,
    checkpoint: str | None = None,
    conf: dict | None = None,
    device: str = "auto",
    into_covis: bool = False,
    overwrite: bool = False,
) -> dict:
    """Link the clusters of every sequence; writes ``out/<sequence>/cluster_links.csv`` (cluster_a, cluster_b,
    confidence: what training reads), ``out/<sequence>/links.json`` (every pair's parts), with a checkpoint
    ``out/<sequence>/map.npz`` and ``graph.png`` (:func:`exploration_map`), ``out/summary.json`` and, with ground
    truth, ``out/pr.png``; returns the summary. With ``link.positive_inliers`` > 0 also
    ``out/<sequence>/positives.csv`` (:func:`verified_positives`). ``into_covis`` also writes each
    ``cluster_links.csv`` (and ``positives.csv``) beside its ``covis.npz`` (refused where one exists: it may be a
    person's)."""
    conf = merge_conf(default_conf, conf)
    if conf.get("verifier") and not isinstance(conf["verifier"], dict):  # read and checked before any work
        conf = {**conf, "verifier": load_verifier(resolve_verifier(conf["verifier"]))}
    names = [Path(p).parent.name for p in covis_paths]
    if len(set(names)) != len(names):
        raise ColonMapperError(f"covis files of one sequence name given twice ({', '.join(names)})")
    # every file it writes, checked before work; the folder claimed against a second writer
    beside = ["cluster_links.csv"] + (["positives.csv"] if int(conf["positive_inliers"]) > 0 else [])
    written = ["summary.json", "pr.png"] + [f"{n}/{f}" for n in names for f in (*beside, "links.json")]
    out = prepare_output_dir(out, written, overwrite)
    if into_covis:
        for p in covis_paths:
            for f in beside:
                check_output(Path(p).parent / f, overwrite)
            check_writable(Path(p).parent / beside[0])  # a read-only covis folder: refused now, not at the end
    describer = open_describer(checkpoint, device) if checkpoint else None
    dev = "cpu" if describer is None else describer_device(describer)
    results = []
    for path, name in zip(covis_paths, names):
        res = link_sequence(path, describer, conf, dev)
        links = [p for p in res["pairs"] if p["linked"]]
        csv = "cluster_a,cluster_b,confidence\n" + "".join(
            f"{p['cluster_a']},{p['cluster_b']},{p['confidence']:.4f}\n" for p in links
        )
        write_text_atomic(out / name / "cluster_links.csv", csv, overwrite=True)
        if into_covis:
            write_text_atomic(Path(path).parent / "cluster_links.csv", csv, overwrite=overwrite)
        if "positives.csv" in beside:
            header = ("query_frame", "positive_frame")
            write_pairs_csv(out / name / "positives.csv", res["positives"], header)
            if into_covis:
                write_pairs_csv(Path(path).parent / "positives.csv", res["positives"], header, overwrite=overwrite)
        described = res.pop("_described")
        if describer is not None:  # a map is queried with the model that described it
            topo = exploration_map(res, described, describer.fingerprint)
            topo.save(out / name / "map.npz", overwrite=True)
            graph_figure(topo, out / name / "graph.png")
            res["map_nodes"] = topo.num_nodes
            res["map_loops"] = int(sum(int(b) - int(a) > 1 for a, b in topo.edges))
        write_json_atomic(out / name / "links.json", res)
        results.append({"name": name, **res})
    summary = {"checkpoint": checkpoint, "conf": conf, "sequences": []}
    for r in results:
        row = {"name": r["name"], "clusters": r["clusters"], "pairs": len(r["pairs"])}
        row["links"] = sum(p["linked"] for p in r["pairs"])
        if "positives.csv" in beside:
            row["positives"] = len(r["positives"])
            if "positives_precision" in r:
                row["positives_precision"] = r["positives_precision"]
        if "map_nodes" in r:
            row.update(map_nodes=r["map_nodes"], map_loops=r["map_loops"])
        summary["sequences"].append(row)
    scored = [p for r in results for p in r["pairs"] if "truth" in p]
    if scored:
        scores = np.array([p["confidence"] for p in scored])
        truth = np.array([p["truth"] for p in scored])
        curve = link_curve(scores, truth)
        summary["evaluation"] = {**at_threshold(scores, truth, float(conf["threshold"])), "ap": curve["ap"]}
        pr_figure({"confidence": curve}, out / "pr.png")
    write_json_atomic(out / "summary.json", summary, overwrite=True)
    return summary
