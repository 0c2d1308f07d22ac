"""Thresholds fitted to a checkpoint from its own training data (``colonmapper calibrate``, and the end of ``train``).

What each later stage compares, and how its threshold is chosen:

- **Node scores** (single-image acceptance, the likelihood's low-score rule): a map node holds a few consecutive
  images and its score is the best over them. So the training frames are cut into pseudo-nodes of
  ``node_size`` consecutive frames, and every query frame scores each pseudo-node by its best image: a positive
  when the node holds a covisible image of the query, a negative when every image in it is an admissible negative
  (the miner's own rule: other, unlinked clusters; never a covisible or stored pair). ``si_threshold`` and
  ``score_threshold`` are the score that best separates the two (Youden's J: the largest TPR - FPR); ``low_score``
  is the median negative score, the value the rule gives an unconvincing node (the paper's 0.3 / 0.5 play this role).
- **Consecutive frames** (mapping's ``s_skip``): a frame at least as similar to the node's last image as the
  median pair of consecutive frames is redundant (``s_skip_quantile``).
- **Transition** (``filter.transition=fitted``): each training sequence is walked as a localization would walk it, a
  query every ``query_step`` images against the sequence's own pseudo-nodes of ``node_frames`` images with those
  within ``min_gap`` images of the query masked (its own passage; what is left to find is the revisit, as a new
  exploration meets a map), and ``m``, ``alpha`` are the grid pair whose filter (the fitted rank likelihood) puts the
  most posterior mass on the covisible nodes (mean log).
- **p(same place | score)** for ``filter.likelihood=calibrated``: isotonic regression of positive-vs-negative on
  the node score, positives and negatives weighted equally (so p = 0.5 where they are equally likely). Isotonic,
  not logistic: it only assumes that a higher score never means a less likely match, and these cosine score
  distributions are skewed and bounded, where a logistic curve's symmetric shape does not fit.
"""

from __future__ import annotations

import logging
from datetime import date
from pathlib import Path

import numpy as np

from colonmapper.belief import predict, rank_likelihood, transition_weights
from colonmapper.conf import load_conf
from colonmapper.data import open_sequence
from colonmapper.errors import ColonMapperError
from colonmapper.mining import build_index, negative_mask
from colonmapper.models import global_descriptors, load_descriptor, set_thresholds
from colonmapper.outputs import atomic_path, prepare_output_file, write_json_atomic
from colonmapper.runtime import pyplot
from colonmapper.thresholds import paper_thresholds

logger = logging.getLogger(__name__)

default_conf = load_conf("calibrate", "calibration")


def youden_threshold(pos: np.ndarray, neg: np.ndarray) -> float:
    """The score t maximising TPR - FPR of "score > t is a match" (midway between the two scores around it)."""
    pos, neg = np.asarray(pos, np.float64), np.asarray(neg, np.float64)
    cand = np.unique(np.r_[pos, neg])
    tpr = 1.0 - np.searchsorted(np.sort(pos), cand, side="right") / len(pos)
    fpr = 1.0 - np.searchsorted(np.sort(neg), cand, side="right") / len(neg)
    k = int(np.argmax(tpr - fpr))
    return float((cand[k] + cand[k + 1]) / 2) if k + 1 < len(cand) else float(cand[k])


def isotonic_fit(x: np.ndarray, y: np.ndarray, w: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Non-decreasing least-squares fit of y on x (pool adjacent violators); returns the fit's knots (x, y)."""
    order = np.argsort(x, kind="stable")
    x, y = np.asarray(x, np.float64)[order], np.asarray(y, np.float64)[order]
    w = np.ones_like(y) if w is None else np.asarray(w, np.float64)[order]
    vals, wts, lo, hi = [], [], [], []
    for i in range(len(x)):
        vals.append(y[i]), wts.append(w[i]), lo.append(x[i]), hi.append(x[i])
        while len(vals) > 1 and vals[-2] > vals[-1]:
            v = (vals[-2] * wts[-2] + vals[-1] * wts[-1]) / (wts[-2] + wts[-1])
            wts[-2] += wts[-1]
            vals[-2], hi[-2] = v, hi[-1]
            del vals[-1], wts[-1], lo[-1], hi[-1]
    knots_x = np.ravel(np.column_stack([lo, hi]))
    knots_y = np.repeat(vals, 2)
    return knots_x, knots_y


def thresholds_from_scores(pos: np.ndarray, neg: np.ndarray, consecutive: np.ndarray, conf: dict | None = None) -> dict:
    """Every threshold from the three score samples (pure numpy: what ``calibrate`` fits after describing)."""
    conf = {**default_conf, **(conf or {})}
    pos, neg, consecutive = (np.asarray(a, np.float64) for a in (pos, neg, consecutive))
    if min(len(pos), len(neg)) < conf["min_pairs"]:
        raise ColonMapperError(
            f"calibration needs at least {conf['min_pairs']} positive and negative node scores "
            f"(got {len(pos)} and {len(neg)}): more covisible frames, or cluster links"
        )
    if len(consecutive) == 0:
        raise ColonMapperError("calibration needs consecutive frames (a sequence of at least 2 frames)")
    t = youden_threshold(pos, neg)
    x = np.r_[pos, neg]
    y = np.r_[np.ones(len(pos)), np.zeros(len(neg))]
    w = np.r_[np.full(len(pos), 0.5 / len(pos)), np.full(len(neg), 0.5 / len(neg))]  # equal priors
    kx, ky = isotonic_fit(x, y, w)
    lo, hi = float(min(x.min(), consecutive.min())), float(max(x.max(), consecutive.max()))
    edges = np.linspace(lo, hi, int(conf["bins"]) + 1)
    return {
        "source": "calibrated",
        "s_skip": float(np.quantile(consecutive, conf["s_skip_quantile"])),
        "si_threshold": t,
        "score_threshold": t,
        "low_score": float(min(np.median(neg), t)),
        "likelihood": {"method": "isotonic", "scores": kx.tolist(), "p_same": ky.tolist(), "floor": conf["floor"]},
        "distributions": {
            "edges": edges.tolist(),
            "positive": np.histogram(pos, edges)[0].tolist(),
            "negative": np.histogram(neg, edges)[0].tolist(),
            "consecutive": np.histogram(consecutive, edges)[0].tolist(),
        },
        "stats": {
            "positives": int(len(pos)),
            "negatives": int(len(neg)),
            "consecutive_pairs": int(len(consecutive)),
            "youden_j": float(np.mean(pos > t) - np.mean(neg > t)),
            "positive_median": float(np.median(pos)),
            "negative_median": float(np.median(neg)),
        },
    }


def subsample(values: np.ndarray, at_most: int, rng: np.random.Generator) -> np.ndarray:
    """``values`` itself when it holds at most ``at_most``, else that many of them drawn without replacement (in
    their order). 25,600 frames give about 80 million negative node scores: the isotonic fit over all of them, in
    Python, filled the memory of the 48-patient pretraining. A random subsample leaves the thresholds where they were up
    to sampling noise (tests/test_calibration.py: 20,000 of 200,000 scores move them by under 5e-3)."""
    if len(values) <= at_most:
        return values
    return values[np.sort(rng.choice(len(values), at_most, replace=False))]


def pseudo_node_bounds(seq_of: np.ndarray, node_size: int) -> np.ndarray:
    """Pseudo-node boundaries over images in sequence order: ``node_size`` images each, never across sequences;
    node j holds images ``ptr[j]`` to ``ptr[j + 1] - 1``."""
    starts = [i for i in range(len(seq_of)) if i == 0 or seq_of[i] != seq_of[i - 1] or i % node_size == 0]
    return np.asarray(starts + [len(seq_of)])


def pseudo_node_matrix(
    sim: np.ndarray, seq_of: np.ndarray, positive: np.ndarray, node_size: int, query_pos: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(queries, pseudo-nodes) best-image scores and whether the node holds a covisible image; a query's own node
    (the one holding image ``query_pos[q]``) is -inf: it would be trivially similar."""
    ptr = pseudo_node_bounds(seq_of, node_size)
    # one reduction per node over every query at once (a loop over queries x nodes took minutes at 25,600 frames)
    scores = np.maximum.reduceat(sim, ptr[:-1], axis=1).astype(np.float64)
    pos = np.logical_or.reduceat(positive, ptr[:-1], axis=1)
    own = np.searchsorted(ptr, np.asarray(query_pos), side="right") - 1
    scores[np.arange(sim.shape[0]), own] = -np.inf
    pos[np.arange(sim.shape[0]), own] = False
    return scores, pos


def pseudo_node_admissible(admissible: np.ndarray, seq_of: np.ndarray, node_size: int) -> np.ndarray:
    """(queries, pseudo-nodes): every image of the node may be a negative of the query."""
    ptr = pseudo_node_bounds(seq_of, node_size)
    return np.logical_and.reduceat(admissible, ptr[:-1], axis=1)


def pseudo_node_scores(
    scores: np.ndarray, positive_nodes: np.ndarray, admissible_nodes: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Positive and negative pseudo-node scores of :func:`pseudo_node_matrix`'s matrix: a node with a covisible image
    is positive, a node whose images are all admissible negatives is negative; a query's own node is neither."""
    valid = np.isfinite(scores)
    return scores[positive_nodes & valid], scores[~positive_nodes & admissible_nodes & valid]


TAU_GRID = np.geomspace(5e-4, 0.2, 64)


def fit_tau(scores: np.ndarray, positive: np.ndarray, grid: np.ndarray = TAU_GRID) -> dict:
    """The temperature of ``exp(s / tau)`` that maximises the mean log-probability of the true (covisible) nodes
    among all of a query's nodes, on the grid; queries without a positive node are left out."""
    keep = positive.any(1) & (~positive).any(1)
    if keep.sum() < 5:
        raise ColonMapperError(f"fitting tau needs queries with positive nodes (got {int(keep.sum())})")
    s, p = scores[keep], positive[keep]
    s = s - np.max(np.where(np.isfinite(s), s, -np.inf), axis=1, keepdims=True)
    ll = []
    for tau in grid:
        z = np.where(np.isfinite(s), s / tau, -np.inf)
        lse_all = np.log(np.sum(np.exp(z), axis=1))
        lse_pos = np.log(np.sum(np.where(p, np.exp(z), 0.0), axis=1) + 1e-300)
        ll.append(float(np.mean(lse_pos - lse_all)))
    k = int(np.argmax(ll))
    return {"tau": float(grid[k]), "mean_log_likelihood": ll[k], "queries": int(keep.sum())}


def fit_rank_table(scores: np.ndarray, positive: np.ndarray, ranks: int = 30) -> list[float]:
    """p(the node at rank r holds a covisible image), r = 0 .. ranks - 1 (the last entry: every rank past it)."""
    keep = positive.any(1)
    order = np.argsort(-scores[keep], axis=1, kind="stable")
    pos_sorted = np.take_along_axis(positive[keep], order, axis=1)
    head = pos_sorted[:, : ranks - 1].mean(0)
    tail = pos_sorted[:, ranks - 1 :].mean() if pos_sorted.shape[1] >= ranks else 0.0
    return [float(v) for v in head] + [float(tail)]


def revisit_walks(
    sim: np.ndarray,
    seq_of: np.ndarray,
    positive: np.ndarray,
    query_img: np.ndarray,
    node_frames: int,
    query_step: int,
    min_gap: int,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per sequence, its queries (1 of ``query_step``, in order) against its own pseudo-nodes of ``node_frames``
    consecutive images: (queries, nodes) best-image scores and whether a node holds a covisible image. Nodes
    within ``min_gap`` images of the query are masked (score -inf, never true): the query's own passage is not a
    place a new exploration would find in a map; its revisits are. ``sim``/``positive``: queries x images, query
    q being image ``query_img[q]``; images in sequence order."""
    walks = []
    for s in np.unique(seq_of):
        imgs = np.flatnonzero(seq_of == s)
        a, b = int(imgs[0]), int(imgs[-1]) + 1
        lo = np.arange(a, b, node_frames)
        hi = np.minimum(lo + node_frames, b) - 1
        qs = np.flatnonzero((query_img >= a) & (query_img < b))[::query_step]
        if len(qs) < 2 or len(lo) < 3:
            continue
        scores = np.maximum.reduceat(sim[qs][:, a:b], lo - a, axis=1).astype(np.float64)
        truth = np.logical_or.reduceat(positive[qs][:, a:b], lo - a, axis=1)
        q = query_img[qs][:, None]
        own = (q >= lo[None] - min_gap) & (q <= hi[None] + min_gap)
        scores[own], truth[own] = -np.inf, False
        walks.append((scores, truth))
    return walks


M_GRID, ALPHA_GRID = (1, 2, 3, 4, 5), (0.01, 0.02, 0.05, 0.1, 0.2)


def fit_transition(
    walks: list[tuple[np.ndarray, np.ndarray]],
    rank_table: list[float],
    floor: float = 1e-3,
    m_grid: tuple[int, ...] = M_GRID,
    alpha_grid: tuple[float, ...] = ALPHA_GRID,
) -> dict:
    """The (m, alpha) of the grid under which the filter, with the rank likelihood, puts the most posterior mass on
    the true nodes of the walks (mean log over the steps that have one; each walk starts uniform)."""
    steps = sum(int(t.any(1).sum()) for _, t in walks)
    if steps < 5:
        raise ColonMapperError(f"fitting the transition needs revisits (got {steps} query steps with a true node)")
    liks = [np.stack([rank_likelihood(row, rank_table, floor) for row in sc]) for sc, _ in walks]
    grid = []
    for m in m_grid:
        for alpha in alpha_grid:
            total = 0.0
            for (_, truth), lik in zip(walks, liks):
                n = truth.shape[1]
                weights = transition_weights(n, alpha, m)
                post = np.full(n, 1.0 / n)
                for t in range(len(truth)):
                    post = predict(post, alpha, m, weights=weights) * lik[t]
                    post /= post.sum()
                    if truth[t].any():
                        total += float(np.log(max(post[truth[t]].sum(), 1e-12)))
            grid.append({"m": int(m), "alpha": float(alpha), "mean_log_posterior": total / steps})
    best = max(grid, key=lambda g: g["mean_log_posterior"])
    return {**best, "steps": steps, "walks": len(walks), "likelihood": "rank", "grid": grid}


def calibrate(
    checkpoint: str | Path,
    covis_files: list[str | Path],
    *,
    conf: dict | None = None,
    out_dir: str | Path | None = None,
    device: str = "auto",
    overwrite: bool = False,
) -> dict:
    """Fit the thresholds of ``checkpoint`` on the frames of ``covis_files`` and store them in it (atomically;
    the weights and their fingerprint are untouched). Writes ``calibration.json`` and ``calibration.png``."""
    conf = {**default_conf, **(conf or {})}
    checkpoint = Path(checkpoint)
    model = load_descriptor(checkpoint, device)  # read once: its thresholds say whether it is calibrated
    stored = model.thresholds
    if stored and stored.get("source") == "calibrated" and not overwrite:
        raise ColonMapperError(f"{checkpoint}: already calibrated (overwrite=true to fit again)")
    if stored and stored.get("source") == "paper" and not overwrite:
        raise ColonMapperError(f"{checkpoint}: carries the paper's thresholds (overwrite=true to replace them)")
    out_dir = Path(out_dir) if out_dir else checkpoint.parent
    if out_dir.exists() and not out_dir.is_dir():
        raise ColonMapperError(f"{out_dir}: output exists and is not a folder (out= names a folder)")
    for name in ("calibration.json", "calibration.png"):  # another model's, perhaps: checked before any work
        prepare_output_file(out_dir / name, overwrite)
    index = build_index([str(c) for c in covis_files])
    rows, descs = sampled_descriptors(model, index, conf)
    desc = np.concatenate(descs)
    consecutive = np.concatenate([np.sum(d[1:] * d[:-1], axis=1) for d in descs if len(d) > 1])
    reg = index.registered[rows]
    q_rows, q_desc = rows[reg], desc[reg]
    sim = q_desc @ desc.T
    positive = index.covisible[q_rows][:, rows].toarray() > 0
    admissible = negative_mask(index, q_rows, rows, "both")
    # query q is image np.flatnonzero(reg)[q] of `rows`: its own node is found by that position, not by q
    matrix, matrix_pos = pseudo_node_matrix(sim, index.seq[rows], positive, int(conf["node_size"]), np.flatnonzero(reg))
    node_ok = pseudo_node_admissible(admissible, index.seq[rows], int(conf["node_size"]))
    pos, neg = pseudo_node_scores(matrix, matrix_pos, node_ok)
    rng = np.random.default_rng(0)
    pos, neg = (subsample(v, int(conf["max_scores"]), rng) for v in (pos, neg))
    th = thresholds_from_scores(pos, neg, consecutive, conf)
    fit_rows = np.sort(subsample(np.arange(len(matrix)), int(conf["max_tau_queries"]), rng))
    fit = fit_tau(matrix[fit_rows], matrix_pos[fit_rows])
    th["tau"] = fit["tau"]
    th["rank_likelihood"] = fit_rank_table(matrix, matrix_pos)
    walks = revisit_walks(sim, index.seq[rows], positive, np.flatnonzero(reg), int(conf["node_frames"]),
                          int(conf["query_step"]), int(conf["min_gap"]))  # fmt: skip
    try:
        th["transition"] = fit_transition(walks, th["rank_likelihood"])
        th["transition"].update(node_frames=int(conf["node_frames"]), query_step=int(conf["query_step"]))
    except ColonMapperError as e:  # sequences without revisits: the rest of the calibration still holds
        logger.warning("%s: %s; filter.transition=fitted will be refused for it", checkpoint, e)
    th["stats"]["tau_fit"] = fit
    th["aggregation"] = model.config["aggregation"]
    th["provenance"] = {"covis": [str(c) for c in covis_files], "frames": int(len(rows)),
                        "node_size": int(conf["node_size"]), "s_skip_quantile": float(conf["s_skip_quantile"]),
                        "fingerprint": model.fingerprint, "date": date.today().isoformat()}  # fmt: skip
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out_dir / "calibration.json", th)
    calibration_figure(th, out_dir / "calibration.png")
    set_thresholds(checkpoint, th)  # last: a run that fails before it leaves the checkpoint as it was
    logger.info("%s: calibrated on %d positive / %d negative node scores: s_skip %.3f, si %.3f, low %.3f",
                checkpoint, len(pos), len(neg), th["s_skip"], th["si_threshold"], th["low_score"])  # fmt: skip
    return th


def sampled_descriptors(model, index, conf: dict) -> tuple[np.ndarray, list[np.ndarray]]:
    """Up to ``max_frames`` frames per sequence, evenly spread (``max_total_frames`` in all): their rows of the
    training index and, per sequence, their descriptors."""
    keep, descs = [], []
    per_sequence = min(int(conf["max_frames"]), max(2, int(conf["max_total_frames"]) // len(index.sequences)))
    for s, root in enumerate(index.sequences):
        rows = np.flatnonzero(index.seq == s)
        rows = rows[np.linspace(0, len(rows) - 1, min(len(rows), per_sequence)).round().astype(int)]
        seq = open_sequence(root)
        seq.frame_ids = index.frame[rows]
        _, d = global_descriptors(model, seq)
        keep.append(rows)
        descs.append(d)
    return np.concatenate(keep), descs


def calibration_figure(th: dict, path: str | Path, paper: dict | None = None) -> Path:
    """Positive / negative node-score and consecutive-frame histograms with the chosen thresholds drawn on."""
    plt = pyplot()
    paper = paper or paper_thresholds(th["aggregation"])
    d = th["distributions"]
    edges = np.asarray(d["edges"])
    centres, width = (edges[1:] + edges[:-1]) / 2, np.diff(edges)
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(12, 4))
    for key, colour in (("positive", "tab:green"), ("negative", "tab:red")):
        h = np.asarray(d[key], float)
        ax.bar(centres, h / max(h.sum(), 1), width, color=colour, alpha=0.5, label=f"{key} node scores")
    ax.axvline(th["si_threshold"], color="k", label=f"calibrated si/score threshold {th['si_threshold']:.3f}")
    ax.axvline(th["low_score"], color="k", ls=":", label=f"calibrated low_score {th['low_score']:.3f}")
    ax.axvline(paper["si_threshold"], color="tab:blue", ls="--", label=f"paper si_threshold {paper['si_threshold']}")
    ax.axvline(
        paper["score_threshold"], color="tab:blue", ls="-.", label=f"paper score_threshold {paper['score_threshold']}"
    )
    lk = th["likelihood"]
    ax_p = ax.twinx()
    ax_p.plot(lk["scores"], lk["p_same"], color="tab:purple", label="p(same place | score), isotonic")
    ax_p.set_ylim(0, 1.02)
    ax_p.set_ylabel("p(same place)")
    ax.set_xlabel("node score (best dot product over a node's images)")
    ax.set_ylabel("fraction")
    ax.legend(loc="upper left", fontsize=7)
    ax_p.legend(loc="center left", fontsize=7)
    h = np.asarray(d["consecutive"], float)
    ax2.bar(centres, h / max(h.sum(), 1), width, color="tab:gray", alpha=0.6, label="consecutive frames")
    ax2.axvline(th["s_skip"], color="k", label=f"calibrated s_skip {th['s_skip']:.3f}")
    ax2.axvline(paper["s_skip"], color="tab:blue", ls="--", label=f"paper s_skip {paper['s_skip']}")
    ax2.set_xlabel("similarity of consecutive frames")
    ax2.legend(fontsize=7)
    fig.suptitle(
        f"calibration of {th.get('aggregation', '?')}: {th['stats']['positives']} positive, "
        f"{th['stats']['negatives']} negative node scores"
    )
    fig.tight_layout()
    with atomic_path(path, overwrite=True) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return Path(path)
