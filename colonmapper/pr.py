"""Precision and recall, in one place: curves over a score, operating points, sets of pairs, and their figure.

Shared core: COLMAP mining (mined pairs against ground truth), linking (link confidence against true links) and
evaluation (localization against region labels, ``evaluation/localization_pr.py``) all measure with these.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .outputs import atomic_path
from .runtime import pyplot


def pr_area(recall: np.ndarray, precision: np.ndarray) -> float:
    """Area under a PR curve given by increasing recall: precision at each recall increment (AP integration)."""
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


def precision_recall(scores: np.ndarray, truth: np.ndarray) -> dict:
    """The PR curve of "score >= t is true" over every threshold (descending scores)."""
    order = np.argsort(-np.asarray(scores), kind="stable")
    t = np.asarray(truth)[order].astype(float)
    tp = np.cumsum(t)
    precision = tp / np.arange(1, len(t) + 1)
    recall = tp / max(1.0, t.sum())
    return {
        "thresholds": np.asarray(scores)[order].tolist(),
        "precision": precision.tolist(),
        "recall": recall.tolist(),
    }


def at_threshold(scores: np.ndarray, truth: np.ndarray, threshold: float) -> dict:
    """Precision and recall of the links a threshold keeps."""
    kept = scores >= threshold
    tp = int((kept & truth).sum())
    return {
        "threshold": float(threshold),
        "links": int(kept.sum()),
        "true_links": int(truth.sum()),
        "precision": tp / max(1, int(kept.sum())) if kept.any() else 1.0,
        "recall": tp / max(1, int(truth.sum())),
        "false_links": int((kept & ~truth).sum()),
        "missed_links": int((~kept & truth).sum()),
    }


def pair_set(pairs: np.ndarray) -> set[tuple[int, int]]:
    return {(int(a), int(b)) for a, b in np.asarray(pairs).reshape(-1, 2)}


def pair_precision_recall(
    mined: np.ndarray,
    gt_overlap: np.ndarray,
    gt_ids: np.ndarray,
    registered: np.ndarray,
    positive_overlap: float = 0.5,
    any_overlap: float = 0.05,
) -> tuple[float, float]:
    """Precision: mined pairs that truly see common tissue (overlap >= any_overlap).
    Recall: pairs of registered frames with overlap >= positive_overlap that were mined."""
    pos = {int(f): i for i, f in enumerate(gt_ids)}
    if len(mined):
        ov = gt_overlap[[pos[int(a)] for a in mined[:, 0]], [pos[int(b)] for b in mined[:, 1]]]
        precision = float(np.mean(ov >= any_overlap))
    else:
        precision = float("nan")
    reg = np.array([pos[int(f)] for f in registered if int(f) in pos])
    if len(reg) < 2:
        return precision, float("nan")
    sub = gt_overlap[np.ix_(reg, reg)]
    iu = np.triu_indices(len(reg), 1)
    want = sub[iu] >= positive_overlap
    got = pair_set(mined)
    rf = np.asarray(registered)[[i for i, f in enumerate(registered) if int(f) in pos]]
    found = np.array([(int(min(rf[i], rf[j])), int(max(rf[i], rf[j]))) in got for i, j in zip(*iu)])
    recall = float(found[want].mean()) if want.any() else float("nan")
    return precision, recall


def pr_plot(
    curves: dict[str, dict],
    path: str | Path,
    title: str | None = None,
    guides: tuple[float | None, float | None] = (None, None),
    styles: dict[str, str] | None = None,
) -> Path:
    """One PR figure: a curve per entry (``recall``, ``precision``, ``label``; an optional operating ``point``
    (recall, precision) drawn on it); ``guides``: a dotted precision and recall the curves are read against."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5, 4), dpi=110)
    for name, c in curves.items():
        line = ax.plot(c["recall"], c["precision"], (styles or {}).get(name, "-"), label=c.get("label", name))[0]
        if c.get("point") is not None:
            ax.plot([c["point"][0]], [c["point"][1]], "o", ms=4, color=line.get_color())
    p_guide, r_guide = guides
    if p_guide is not None:
        ax.axhline(p_guide, color="grey", lw=0.8, ls=":")
    if r_guide is not None:
        ax.axvline(r_guide, color="grey", lw=0.8, ls=":")
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title)
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    with atomic_path(path, overwrite=True) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return Path(path)
