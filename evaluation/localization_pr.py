"""Precision/recall of localization against region labels, swept over the acceptance threshold.

A frame is correct when the region label of its accepted node equals the frame's label. Precision =
TP / accepted; recall = TP / frames whose label is not ``none``. ``none`` frames are processed but
excluded from both P and R (the paper's protocol).
"""

from __future__ import annotations

import numpy as np

from colonmapper.pr import pr_area


def pr_curve(
    pred_labels: np.ndarray, confidence: np.ndarray, true_labels: np.ndarray, rejected: np.ndarray | None = None
) -> dict:
    """Sweep the threshold over every confidence value (the whole range: nothing truncates the curve).

    Returns recall and precision arrays (by decreasing threshold), thresholds, and the area under the
    curve (step-wise, precision at each recall increment; the standard AP integration).
    """
    pred_labels = np.asarray(pred_labels)
    true_labels = np.asarray(true_labels)
    conf = np.asarray(confidence, dtype=np.float64).copy()
    keep = true_labels != "none"
    if rejected is not None:
        conf[np.asarray(rejected, bool)] = -np.inf  # a rejected frame is never accepted
    conf, pred, true = conf[keep], pred_labels[keep], true_labels[keep]
    n_pos = len(true)
    if n_pos == 0:
        return {"recall": np.zeros(0), "precision": np.zeros(0), "thresholds": np.zeros(0), "area": float("nan")}
    order = np.argsort(-conf, kind="stable")
    correct = (pred[order] == true[order]) & np.isfinite(conf[order])
    accepted = np.isfinite(conf[order])
    tp = np.cumsum(correct)
    acc = np.cumsum(accepted)
    # one point per distinct threshold: the last index of each run of equal confidences
    c_sorted = conf[order]
    with np.errstate(invalid="ignore"):  # rejected frames are -inf: -inf - -inf is NaN, a cut dropped just below
        last = np.r_[np.flatnonzero(np.diff(c_sorted) != 0), len(c_sorted) - 1]
    last = last[accepted[last]]
    recall = tp[last] / n_pos
    precision = np.where(acc[last] > 0, tp[last] / np.maximum(acc[last], 1), 1.0)
    return {"recall": recall, "precision": precision, "thresholds": c_sorted[last], "area": pr_area(recall, precision)}


def precision_recall_at(pred_labels, accepted, true_labels) -> tuple[float, float]:
    """P and R of one operating point (the run-time decisions)."""
    pred_labels, true_labels = np.asarray(pred_labels), np.asarray(true_labels)
    accepted = np.asarray(accepted, bool)
    keep = true_labels != "none"
    acc = accepted & keep
    tp = int(np.sum(acc & (pred_labels == true_labels)))
    n_acc = int(acc.sum())
    if not keep.any():  # no labelled frame: neither is defined (written as null)
        return float("nan"), float("nan")
    return (tp / n_acc if n_acc else 1.0), tp / int(keep.sum())


def pr_curve_public_grid(
    pred_labels: np.ndarray, confidence: np.ndarray, true_labels: np.ndarray, eligible: np.ndarray | None = None
) -> dict:
    """The PR sweep of the authors' evaluation scripts, for comparison with their figures.

    Scores are written rounded to 3 decimals and swept over the thresholds 0.01, 0.02, ..., 0.99; a frame is
    accepted when its rounded score is >= the threshold and it was ``eligible`` (localized at run time: a
    Bayes frame below the run-time acceptance threshold was written as not localized, so the curve is
    truncated there). Precision is 1 where nothing is accepted. Area as in :func:`pr_curve`.
    """
    pred_labels, true_labels = np.asarray(pred_labels), np.asarray(true_labels)
    conf = np.round(np.asarray(confidence, dtype=np.float64), 3)
    ok = np.ones(len(conf), bool) if eligible is None else np.asarray(eligible, bool)
    keep = true_labels != "none"
    n_pos = int(keep.sum())
    thresholds = np.round(np.arange(0.01, 1.0, 0.01), 2)[::-1]  # decreasing: recall grows along the curve
    if n_pos == 0:
        return {"recall": np.zeros(0), "precision": np.zeros(0), "thresholds": thresholds, "area": float("nan")}
    correct = pred_labels == true_labels
    recall, precision = [], []
    for t in thresholds:
        acc = keep & ok & (conf >= t)
        tp = int(np.sum(acc & correct))
        recall.append(tp / n_pos)
        precision.append(tp / int(acc.sum()) if acc.any() else 1.0)
    recall, precision = np.array(recall), np.array(precision)
    return {"recall": recall, "precision": precision, "thresholds": thresholds, "area": pr_area(recall, precision)}


def shift_agreement(reported: np.ndarray, truth: np.ndarray, valid: np.ndarray, max_shift: int = 6):
    """For each shift k in -max_shift..max_shift: (hits, total) of "what is reported at step t equals the truth at
    step t - k", over the steps whose truth is ``valid``. Sum them over runs, then :func:`best_lag`."""
    reported, truth, valid = np.asarray(reported), np.asarray(truth), np.asarray(valid, bool)
    hits, total = np.zeros(2 * max_shift + 1), np.zeros(2 * max_shift + 1)
    for i, k in enumerate(range(-max_shift, max_shift + 1)):
        if abs(k) >= len(truth):
            continue
        a, b, ok = (
            (reported[k:], truth[: len(truth) - k], valid[: len(truth) - k])
            if k >= 0
            else (reported[:k], truth[-k:], valid[-k:])
        )
        hits[i], total[i] = np.sum(a[ok] == b[ok]), ok.sum()
    return hits, total


def best_lag(hits: np.ndarray, total: np.ndarray) -> dict:
    """How many steps the reported answer trails the truth: the shift of highest agreement (ties: the smallest
    |k|); with its agreement and the agreement at shift 0."""
    max_shift = (len(hits) - 1) // 2
    agree = hits / np.maximum(total, 1)
    shifts = np.arange(-max_shift, max_shift + 1)
    best = int(shifts[np.lexsort((np.abs(shifts), -np.round(agree, 12)))[0]])
    return {"lag_query_steps": best, "agreement_at_lag": float(agree.max()), "agreement_at_0": float(agree[max_shift])}
