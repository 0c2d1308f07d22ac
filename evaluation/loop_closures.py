"""Loop closures of a map grown online, scored against the phantom's ground-truth coverage.

Two nodes image the same place when some image of one and some image of the other overlap by at least ``overlap``
(:func:`colonmapper.phantom.covisibility.covisibility`, the retrieval benchmarks' positive rule). A loop-closure edge
is correct when its two nodes do; a revisit is a node that images the place of a node at least ``min_gap`` nodes
older, and it is found when a correct edge reaches it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from colonmapper.conf import load_conf
from colonmapper.phantom import covisibility, load_coverage


def node_overlap(topomap, seq_dir: str | Path) -> np.ndarray:
    """(n, n) overlap of every two nodes: the best overlap between an image of one and an image of the other."""
    ids, occ = load_coverage(seq_dir)
    row = {int(f): i for i, f in enumerate(ids)}
    img_occ = occ[[row[int(f)] for f in topomap.image_frames]]
    ov = covisibility(img_occ, img_occ)
    ptr = topomap.node_ptr[:-1]
    return np.maximum.reduceat(np.maximum.reduceat(ov, ptr, axis=0), ptr, axis=1)


def loop_closure_scores(
    topomap,
    loops: list[tuple[int, int]],
    seq_dir: str | Path,
    min_gap: int,
    overlap: float = load_conf("benchmark", "overlap"),
    node_ov: np.ndarray | None = None,
) -> dict:
    """Precision of the edges (a, b), and recall over the revisit nodes (every b with a true older place).
    ``node_ov``: the map's :func:`node_overlap`, when several edge sets of one map are scored."""
    ov = node_overlap(topomap, seq_dir) if node_ov is None else node_ov
    n = topomap.num_nodes
    older = np.arange(n)[None, :] <= np.arange(n)[:, None] - min_gap  # [b, a]: a at least min_gap nodes older
    revisits = np.flatnonzero((older & (ov >= overlap)).any(1))
    correct = [(int(a), int(b)) for a, b in loops if ov[a, b] >= overlap]
    found = {b for _, b in correct}
    return {
        "edges": len(loops),
        "correct": len(correct),
        "precision": len(correct) / len(loops) if loops else None,
        "revisit_nodes": int(len(revisits)),
        "revisits_found": int(len(found & set(revisits.tolist()))),
        "recall": len(found & set(revisits.tolist())) / len(revisits) if len(revisits) else None,
        "overlap": overlap,
        "min_gap": min_gap,
        "nodes": n,
    }
