"""A learned link verifier: the probability that two clusters (or a frame and a map node) are one place, from the
evidence ``link`` gathers for a candidate pair, by logistic regression fitted on training patients' ground truth.
The logistic part (:func:`fit_logistic`, :func:`logistic_probability`, :func:`load_logistic`) takes any feature
set: ``live``'s loop verifier (localization/online.py) is the same model over a candidate old node's evidence.

Stored as JSON (its features, their standardisation, the coefficients, and the threshold chosen on validation
patients): no pickle, readable by anyone, a few hundred bytes beside the checkpoint it was fitted with.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from colonmapper.conf import load_conf
from colonmapper.errors import ColonMapperError
from colonmapper.outputs import write_json_atomic
from colonmapper.pr import precision_recall

FORMAT, VERSION = "colonmapper-link-verifier", 3

#: a candidate pair's evidence, as :func:`pair_features` reads it from a pair of ``link_sequence``
FEATURES = (
    "descriptor",  # the pair's descriptor similarity, min-max scaled over the sequence's pairs
    "rank",  # the pair's descriptor rank among each cluster's candidates (the better of the two), log
    "verification",  # the scaled rank-th best inlier count
    "inliers",  # the rank-th best inlier count, log
    "inliers_best",  # the best inlier count, log
    "matched",  # image pairs above the chance floor (the spread of the evidence over the clusters), log
    "sequence",  # matched image pairs on one run ordered in both clusters (a revisit walked in order), log
    "temporal",  # the temporal prior: 1 for clusters within link.temporal_full frames, 0 from link.temporal_gap on
    "mirror",  # the entry/withdrawal mirror prior
    "alignment",  # the mirror re-placed through the anchors (0 where link.alignment is off)
    "size_small",  # frames of the smaller cluster, log
    "size_large",  # frames of the larger cluster, log
)


def sequence_run(matched: list) -> int:
    """The most matched image pairs (frame a, frame b, inliers) on one chain ordered in both clusters, the same way
    (a break between neighbouring views) or opposite ways (entry and withdrawal pass a place in reverse order): a
    revisit is a run of frames meeting consecutive places, as sequence matching has it; chance matches scatter."""
    if not matched:
        return 0
    pts = sorted({(int(a), int(b)) for a, b, *_ in matched})
    best = 1
    for sign in (1, -1):
        run = [1] * len(pts)
        for i, (ai, bi) in enumerate(pts):
            for j in range(i):
                aj, bj = pts[j]
                if aj < ai and sign * (bi - bj) > 0:
                    run[i] = max(run[i], run[j] + 1)
        best = max(best, max(run))
    return best


def pair_features(pair: dict) -> list[float]:
    """The :data:`FEATURES` of one pair (a part the run did not compute counts 0)."""

    def log(v) -> float:
        return math.log1p(max(0.0, float(v or 0)))

    sizes = sorted((int(pair.get("size_a", 0)), int(pair.get("size_b", 0))))
    return [
        float(pair.get("descriptor") or 0.0),
        log(pair.get("rank", 0)),
        float(pair.get("verification") or 0.0),
        log(pair.get("inliers", 0)),
        log(pair.get("inliers_best", 0)),
        log(len(pair.get("matched_frames", ()))),
        log(sequence_run(pair.get("matched_frames", ()))),
        float(pair.get("temporal") or 0.0),
        float(pair.get("mirror") or 0.0),
        float(pair.get("alignment") or 0.0),
        log(sizes[0]),
        log(sizes[1]),
    ]


def fit_logistic(
    x: np.ndarray,
    truth: np.ndarray,
    features: tuple[str, ...],
    kind: tuple[str, int],
    c: float = 1.0,
    seed: int = load_conf("common", "seed"),
    balanced: bool = False,
    without: tuple[str, ...] = (),
) -> dict:
    """Logistic regression of ``truth`` on the rows of ``x`` (one column per name of ``features``; standardised, L2
    strength ``1/c``), as a JSON-able dict of ``kind`` (format, version). ``balanced`` and ``without``: as
    :func:`fit_verifier` has them. Its ``threshold`` is 0.5 until :func:`choose_threshold`."""
    from sklearn.linear_model import LogisticRegression

    x, y = np.asarray(x, np.float64).reshape(len(truth), len(features)), np.asarray(truth, bool)
    if len(x) == 0 or y.all() or not y.any():
        raise ColonMapperError(f"{kind[0]}: needs linked and unlinked candidates to fit (ground truth of both kinds)")
    unknown = sorted(set(without) - set(features))
    if unknown:
        raise ColonMapperError(f"{kind[0]}: no feature {unknown[0]!r} to leave out (features: {', '.join(features)})")
    used = np.array([f not in without for f in features])
    mean, scale = x.mean(0), x.std(0)
    scale[scale == 0] = 1.0
    lr = LogisticRegression(C=c, class_weight="balanced" if balanced else None, max_iter=1000, random_state=seed)
    lr.fit(((x - mean) / scale)[:, used], y)
    coef = np.zeros(len(features))
    coef[used] = lr.coef_[0]
    return {
        "format": kind[0],
        "version": kind[1],
        "features": list(features),
        "mean": mean.tolist(),
        "scale": scale.tolist(),
        "coef": coef.tolist(),
        "intercept": float(lr.intercept_[0]),
        "threshold": 0.5,
        "fitted_on": {
            "pairs": int(len(y)),
            "links": int(y.sum()),
            "c": float(c),
            "balanced": bool(balanced),
            "without": list(without),
        },
    }


def logistic_probability(verifier: dict, x: np.ndarray) -> np.ndarray:
    """p(true) of each row of ``x`` (the verifier's features as columns)."""
    x = np.asarray(x, np.float64).reshape(-1, len(verifier["coef"]))
    if not len(x):
        return np.zeros(0)
    z = ((x - np.asarray(verifier["mean"])) / np.asarray(verifier["scale"])) @ np.asarray(verifier["coef"])
    from scipy.special import expit  # the logistic function without overflow for rows far from the boundary

    return expit(z + float(verifier["intercept"]))


def fit_verifier(
    pairs: list[dict],
    truth: np.ndarray,
    c: float = 1.0,
    seed: int = load_conf("common", "seed"),
    balanced: bool = False,
    without: tuple[str, ...] = (),
) -> dict:
    """Logistic regression of ``truth`` on the pairs' features (standardised; L2 strength ``1/c``).

    ``balanced`` False: the pairs as they come, so the probabilities are calibrated to the training patients'
    share of links. True: links and non-links weigh the same; the probabilities are then those of a half-linked
    world, and a threshold for precision 0.95 lands among the few pairs near 1 (on the phantom's validation
    patients it kept a fifth of the links against two fifths calibrated: benchmarks/link_verifier.py).
    ``without``: features left out of the fit (coefficients 0), to measure what they add. Returns the verifier as
    a JSON-able dict, its ``threshold`` 0.5 until :func:`choose_threshold`."""
    x = np.array([pair_features(p) for p in pairs], np.float64)
    return fit_logistic(x, truth, FEATURES, (FORMAT, VERSION), c, seed, balanced, without)


def probability(verifier: dict, pairs: list[dict]) -> np.ndarray:
    """p(one place) of each pair."""
    return logistic_probability(verifier, np.array([pair_features(p) for p in pairs], np.float64))


def choose_threshold(scores: np.ndarray, truth: np.ndarray, precision: float) -> tuple[float, float]:
    """(the lowest threshold whose links reach ``precision``, the recall it gives): on validation patients. With
    no threshold reaching it, (the highest score + a margin: nothing is linked, 0.0)."""
    scores, truth = np.asarray(scores, float), np.asarray(truth, bool)
    curve = precision_recall(scores, truth)
    ranked = curve["thresholds"]
    best, thr = 0.0, float(scores.max() + 1e-6) if len(scores) else 1.0
    for i, (p, r, t) in enumerate(zip(curve["precision"], curve["recall"], ranked)):
        if i + 1 < len(ranked) and ranked[i + 1] == t:
            continue  # a threshold keeps every tie
        if p >= precision and truth.any() and r >= best:
            best, thr = float(r), float(t)
    return thr, best


def save_verifier(verifier: dict, path: str | Path) -> Path:
    return write_json_atomic(path, verifier)


def load_logistic(path: str | Path, kind: tuple[str, int], features: tuple[str, ...], what: str) -> dict:
    """A verifier JSON of ``kind`` (format, version), checked: its features are ``features``, its numbers whole."""
    path = Path(path)
    try:
        v = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ColonMapperError(f"{path}: not a {what} ({e})") from None
    if not isinstance(v, dict) or v.get("format") != kind[0]:
        raise ColonMapperError(f"{path}: not a {what} (format is not {kind[0]!r})")
    if v.get("version") != kind[1]:
        raise ColonMapperError(f"{path}: {what} version {v.get('version')}, this colonmapper reads {kind[1]}")
    if list(v.get("features", [])) != list(features):
        raise ColonMapperError(f"{path}: its features {v.get('features')} are not this colonmapper's {list(features)}")
    n = len(features)

    def finite(x) -> bool:  # a JSON number (not a string, a boolean or null), finite
        return type(x) in (int, float) and math.isfinite(x)

    if any(not isinstance(v.get(k), list) or len(v[k]) != n or not all(map(finite, v[k]))
           for k in ("mean", "scale", "coef")):  # fmt: skip
        raise ColonMapperError(f"{path}: mean, scale and coef must each hold {n} finite numbers")
    if any(x == 0 for x in v["scale"]):
        raise ColonMapperError(f"{path}: a feature's scale is 0 (it would divide by zero)")
    if not finite(v.get("intercept")):
        raise ColonMapperError(f"{path}: intercept must be a finite number")
    if not (finite(v.get("threshold")) and 0.0 <= v["threshold"] <= 1.0):
        raise ColonMapperError(f"{path}: threshold must be a number in [0, 1] (it is {v.get('threshold')!r})")
    return v


def load_verifier(path: str | Path) -> dict:
    """A link verifier JSON, checked: its format and version, and the features this code computes."""
    return load_logistic(path, (FORMAT, VERSION), FEATURES, "link verifier")


def resolve_verifier(
    name: str | Path, option: str = "link.verifier", what: str = "link verifier", fitted_by: str = "fit_verifier"
) -> Path:
    """The verifier file ``option`` names, refused in one line when it is not there."""
    path = Path(name)
    if not path.is_file():
        raise ColonMapperError(f"{path}: {what} not found ({option}=FILE.json, fitted by {fitted_by})")
    return path
