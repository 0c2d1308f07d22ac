"""Localize a query sequence in a map with the four methods (SI, SI+R, Bayes, Bayes+R) and evaluate P/R."""

from __future__ import annotations

import csv
import io
import logging
from pathlib import Path

import numpy as np

from colonmapper.conf import load_conf
from colonmapper.evaluation import (
    best_lag,
    pr_curve,
    pr_curve_public_grid,
    precision_recall_at,
    shift_agreement,
)
from colonmapper.index import build_index, index_conf, resolve_kind
from colonmapper.outputs import save_npz_atomic, write_json_atomic, write_text_atomic
from colonmapper.runtime import progress

from .bayes import (
    FILTER_DEFAULTS,
    BayesFilter,
    node_scores,
    reject_test,
    retrieved_node_scores,
    single_image,
    single_image_rejected,
)
from .figures import pr_figure, probability_figure

logger = logging.getLogger(__name__)

METHODS = ("SI", "SI+R", "Bayes", "Bayes+R")
TOP_K_NODES = int(load_conf("filter/default", "top_k"))  # the nodes the likelihood scores (a faiss k must cover them)


QUERY_CHUNK = 512


def localize_descriptors(
    topomap,
    query_desc: np.ndarray,
    reject_desc: np.ndarray | None,
    params: dict,
    si_threshold: float,
    si_reject: str = load_conf("localize", "si_reject"),
    index: dict | None = None,
) -> dict:
    """Run all four methods over the query descriptors (frames in order). Returns per-frame arrays.

    ``params`` go to :class:`BayesFilter` (``decision``, ``initial`` included); ``si_reject`` is the SI+R rule
    (``max``: the paper's, ``top3``: the Bayes filter's). Bayes+R rejects by the mean of the top ``reject_k``.
    ``index`` (conf/index.yaml's keys) says how map images are searched: exact below its crossover size.
    """
    nodes = topomap.node_descriptors()
    bf = BayesFilter(nodes, None, **params)
    bfr = BayesFilter(nodes, reject_desc, **params)
    scores_all, index_kind = map_node_scores(topomap, query_desc, index)
    rej_k = params.get("reject_k", FILTER_DEFAULTS["reject_k"])
    n = len(query_desc)
    out = {m: {"node": np.zeros(n, int), "score": np.zeros(n), "accepted": np.zeros(n, bool)} for m in METHODS}
    rejected = np.zeros(n, bool)
    rejected_si = np.zeros(n, bool)
    top7 = np.zeros((n, min(7, topomap.num_nodes)))
    p_sum_best = np.zeros(n)
    posterior = np.zeros((n, topomap.num_nodes), np.float32)  # Bayes+R's belief per frame (the replay viewer)
    for t in progress(range(n), desc="localize"):
        s = scores_all[t]
        if reject_desc is not None and len(reject_desc):
            rs = reject_desc @ query_desc[t]
            rejected[t] = reject_test(s, rs, rej_k)
            rejected_si[t] = single_image_rejected(s, rs, si_reject, rej_k)
        node, score, acc = single_image(s, si_threshold)
        for m in ("SI", "SI+R"):
            out[m]["node"][t], out[m]["score"][t] = node, score
        out["SI"]["accepted"][t] = acc
        out["SI+R"]["accepted"][t] = acc and not rejected_si[t]
        r = bf.step_scores(s, False)
        out["Bayes"]["node"][t], out["Bayes"]["score"][t], out["Bayes"]["accepted"][t] = r.node, r.score, r.accepted
        r2 = bfr.step_scores(s, bool(rejected[t]))
        out["Bayes+R"]["node"][t], out["Bayes+R"]["score"][t] = r2.node, r2.score
        out["Bayes+R"]["accepted"][t] = r2.accepted
        top7[t] = np.sort(s)[::-1][: top7.shape[1]]
        p_sum_best[t] = r2.score
        posterior[t] = r2.posterior
    return {
        "index": index_kind,
        "posterior": posterior,
        "methods": out,
        "rejected": rejected,
        "rejected_si": rejected_si,
        "top7": top7,
        "p_sum": p_sum_best,
        "scores": scores_all,
    }


def map_node_scores(topomap, query_desc: np.ndarray, index: dict | None = None) -> tuple[np.ndarray, str]:
    """(node scores of every query (F, n), the index kind that gave them). Exact: a matmul over all map images and
    a segmented max, QUERY_CHUNK queries at a time (queries x map images at once grows with the square of a video's
    length: 160 MB at 20 000 frames). Otherwise each query's ``index.k`` best images from a faiss index."""
    conf = index_conf(index)
    kind = resolve_kind(len(topomap.image_desc), conf)
    if not len(query_desc):
        return np.zeros((0, topomap.num_nodes), np.float32), kind
    if kind == "exact":
        parts = [
            node_scores(query_desc[i : i + QUERY_CHUNK], topomap.image_desc, topomap.node_ptr)
            for i in range(0, len(query_desc), QUERY_CHUNK)
        ]
        return np.concatenate(parts), kind
    largest = int(np.diff(topomap.node_ptr).max()) if topomap.num_nodes else 0
    if int(conf["k"]) < TOP_K_NODES * largest and int(conf["k"]) < len(topomap.image_desc):
        # fewer images than the top-7 nodes could hold: the likelihood's top 7 may miss nodes exact search finds
        logger.warning("index.k=%d is below %d x the largest node's %d images: the top-%d nodes may differ from exact "
                       "search's (conf/index.yaml)", int(conf["k"]), TOP_K_NODES, largest, TOP_K_NODES)  # fmt: skip
    built = build_index(topomap.image_desc, conf)
    scores, ids = built.search(query_desc, min(int(conf["k"]), len(topomap.image_desc)))
    return retrieved_node_scores(scores, ids, topomap.node_ptr), kind


def method_rejected(result: dict, method: str) -> np.ndarray | None:
    """The frames a method rejected: SI+R by its rule, Bayes+R by the filter's; None without a reject node."""
    if method == "SI+R":
        return result.get("rejected_si", result["rejected"])
    return result["rejected"] if method == "Bayes+R" else None


def evaluate_localization(
    topomap, result: dict, frame_ids: np.ndarray, labels: dict[int, str], public_grid: bool = False
) -> dict:
    """PR curve, its area and the operating point per method; ``public_grid`` adds ``pr_auc_public_grid``, the
    area of the authors' sweep (:func:`pr_curve_public_grid`)."""
    true = np.array([labels.get(int(f), "none") for f in frame_ids])
    summary = {}
    for m in METHODS:
        r = result["methods"][m]
        pred = np.asarray(topomap.node_labels)[r["node"]]
        rej = method_rejected(result, m)
        curve = pr_curve(pred, r["score"], true, rej)
        p, rc = precision_recall_at(pred, r["accepted"], true)
        keep = true != "none"
        summary[m] = {
            "pr_auc": curve["area"],
            "precision": p,
            "recall": rc,
            # the region of the reported node, accepted or not: what the filter gets right, apart from its confidence
            "top1_accuracy": float(np.mean(pred[keep] == true[keep])) if keep.any() else float("nan"),
            # query steps the reported region trails the labels by (the shift of best agreement; 0: no lag)
            "lag_query_steps": best_lag(*shift_agreement(pred, true, keep))["lag_query_steps"] if keep.any() else None,
            "curve": {"recall": curve["recall"].tolist(), "precision": curve["precision"].tolist()},
        }
        if public_grid:
            # what the authors' scripts wrote as localized: SI every frame not rejected, Bayes what it accepted
            eligible = r["accepted"] if m.startswith("Bayes") else (~rej if rej is not None else None)
            summary[m]["pr_auc_public_grid"] = pr_curve_public_grid(pred, r["score"], true, eligible)["area"]
    summary["frames"] = int(len(frame_ids))
    summary["labelled_frames"] = int(np.sum(true != "none"))
    if summary["labelled_frames"] == 0:
        logger.warning(
            "no query frame has a region label: PR areas, precision and recall need labels (labels=FILE, a "
            "frame,label CSV); frames.csv still gives each frame's node and the map frames it holds"
        )
    summary["rejected_frames"] = int(result["rejected"].sum())
    summary["rejected_frames_si"] = int(method_rejected(result, "SI+R").sum())
    return summary


def _num(v) -> str:
    return "n/a (no labels)" if v is None or not np.isfinite(v) else f"{v:.3f}"


def write_outputs(
    out: Path,
    topomap,
    result: dict,
    summary: dict,
    frame_ids: np.ndarray,
    labels: dict[int, str],
    overwrite: bool = True,
) -> None:

    out.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(
        ["frame", "label", "rejected"]
        + [f"{m}_{k}" for m in METHODS for k in ("node", "score", "accepted")]
        + ["Bayes+R_map_frames"]
    )
    # a frame the labels file does not name is "none" (excluded from P/R); with no labels at all, "unlabelled"
    missing = "none" if labels else "unlabelled"
    first = topomap.image_frames[topomap.node_ptr[:-1]]
    last = topomap.image_frames[topomap.node_ptr[1:] - 1]
    for t, f in enumerate(frame_ids):
        row = [int(f), labels.get(int(f), missing), int(result["rejected"][t])]
        for m in METHODS:
            r = result["methods"][m]
            row += [int(r["node"][t]), f"{r['score'][t]:.4f}", int(r["accepted"][t])]
        node = int(result["methods"]["Bayes+R"]["node"][t])
        row.append(f"{int(first[node])}-{int(last[node])}")  # which map frames the matched node holds
        w.writerow(row)
    write_text_atomic(out / "frames.csv", buf.getvalue(), overwrite)
    table = [
        "| method | PR area | precision | recall | top-1 accuracy | lag (query steps) |",
        "|---|---|---|---|---|---|",
    ]
    for m in METHODS:
        s = summary[m]
        lag = "n/a" if s.get("lag_query_steps") is None else str(s["lag_query_steps"])
        cells = [m] + [_num(s.get(k)) for k in ("pr_auc", "precision", "recall", "top1_accuracy")] + [lag]
        table.append("| " + " | ".join(cells) + " |")
    write_text_atomic(out / "table.md", "\n".join(table) + "\n", overwrite)
    save_npz_atomic(
        out / "trace.npz",
        frame_ids=np.asarray(frame_ids, np.int64),
        posterior=result["posterior"].astype(np.float16),  # what a person looks at, not what is computed with
        p_sum=result["p_sum"].astype(np.float32),
        rejected=result["rejected"],
    )
    pr_figure(summary, out / "pr.png")
    probability_figure(topomap, result, frame_ids, labels, out / "probability.png")
    write_json_atomic(out / "summary.json", summary, overwrite)  # last: a rerun checks it
