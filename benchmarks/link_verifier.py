"""The learned link verifier against the hand-set rule: recall at precision >= 0.95 on held-out test patients.

A cohort of phantom patients (256 px, 300 frames per phase, two explorations each, as cluster_linking's held-out
ones), each exploration reconstructed by COLMAP (deterministic). Every cluster pair of every exploration is scored
once by ``link_sequence`` with ``--checkpoint`` (the shipped phantom backbone by default), SIFT verification of each cluster's ``--candidates``
most similar clusters, and the priors; fewer candidates are the same scores with the pairs past that rank left
unverified. The verifier (logistic regression, mapping/verifier.py) is fitted on the training patients; every
rule's threshold is the lowest reaching precision 0.95 on the validation patients; the test patients measure it.
Intervals: a bootstrap over test patients (pairs of one patient resampled together).

    python benchmarks/link_verifier.py [--train 700,701,702] [--val 710,711] [--test 720,721,722] [--candidates 12]
                                       [--save verifier.json]

``--save FILE`` writes the verifier of the variant chosen on validation (``link.verifier=FILE``).
Prints a table, writes benchmarks/results/link_verifier.json and docs/link_verifier_pr.png.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import patient_difference, patient_resamples, report  # noqa: E402

from colonmapper.colmap_covis import default_conf as covis_default  # noqa: E402
from colonmapper.colmap_covis import reconstruct_all  # noqa: E402
from colonmapper.linking import (  # noqa: E402
    choose_threshold,
    confidence,
    fit_verifier,
    link_curve,
    link_default_conf,
    link_sequence,
    pr_figure,
    probability,
    save_verifier,
)
from colonmapper.models import load_descriptor  # noqa: E402
from colonmapper.phantom import generate_cohort  # noqa: E402
from colonmapper.pr import at_threshold  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".cache" / "link_cohort"
PRECISION = 0.95
BOOTSTRAP = 1000


def cohort_pairs(seeds: list[int], candidates: int, describer, name: str = "phantom") -> dict[int, list[dict]]:
    """Every cluster pair of each patient's two explorations, scored once per describer and kept under .cache/."""
    out = {}
    for seed in seeds:
        tag = "" if name == "phantom" else f"_{name}"  # the shipped phantom backbone's files keep their first name
        cache = DATA / "pairs" / f"patient_{seed:04d}_c{candidates}{tag}.json"
        if cache.is_file():
            out[seed] = json.loads(cache.read_text())
            continue
        explorations = generate_cohort({"image_size": 256, "frames_per_phase": 300}, DATA / "patients", [seed], 2)
        covis_dir = DATA / "covis" / f"patient_{seed:04d}"
        rows = reconstruct_all(
            [str(e) for e in explorations], covis_dir, {**covis_default, "deterministic": True}, workers=2
        )
        pairs = []
        for e, row in zip(explorations, rows):
            if "error" in row:
                logging.warning("%s: %s", e, row["error"])
                continue
            t0 = time.time()
            res = link_sequence(covis_dir / e.name / "covis.npz", describer, {"candidates": candidates}, "cpu")
            logging.info("%s: %d clusters, %d pairs, %.0f s", e, res["clusters"], len(res["pairs"]), time.time() - t0)
            pairs += [{**p, "sequence": e.name} for p in res["pairs"]]
        cache.parent.mkdir(parents=True, exist_ok=True)
        cache.write_text(json.dumps(pairs))
        out[seed] = pairs
    return out


def with_candidates(pairs: list[dict], k: int) -> list[dict]:
    """The pairs as a run verifying only each cluster's ``k`` most similar clusters would have scored them."""
    out = []
    for p in pairs:
        if p["rank"] > k:
            p = {**p, "inliers": 0, "inliers_best": 0, "matched_frames": [], "verification": 0.0}
        out.append(p)
    return out


def pooled(scores: dict[int, np.ndarray], truth: dict[int, np.ndarray], threshold: float, ids) -> dict:
    """Precision and recall of ``scores >= threshold`` over the pairs of the patients ``ids`` together."""
    return at_threshold(np.concatenate([scores[i] for i in ids]), np.concatenate([truth[i] for i in ids]), threshold)


def measure(scores: dict[int, np.ndarray], truth: dict[int, np.ndarray], threshold: float) -> dict:
    """Pooled precision / recall of ``scores >= threshold`` over patients, with bootstrap intervals over patients."""

    def pr(ids) -> tuple[float, float]:
        at = pooled(scores, truth, threshold, ids)
        return at["precision"], at["recall"]

    ids = sorted(scores)
    precision, recall = pr(ids)
    lo, hi = np.percentile(patient_resamples(ids, pr, BOOTSTRAP), [2.5, 97.5], axis=0)
    return {"precision": precision, "precision_interval": [float(lo[0]), float(hi[0])], "recall": recall,
            "recall_interval": [float(lo[1]), float(hi[1])]}  # fmt: skip


def paired_recall_difference(a: dict, b: dict, truth: dict, thr_a: float, thr_b: float) -> dict:
    """Test recall of rule a minus rule b at their validation thresholds, with a bootstrap interval over patients
    (both rules scored on the same resample)."""

    def diff(ids) -> float:
        return pooled(a, truth, thr_a, ids)["recall"] - pooled(b, truth, thr_b, ids)["recall"]

    return patient_difference(sorted(truth), diff, BOOTSTRAP)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train", default="700,701,702")
    ap.add_argument("--val", default="710,711")
    ap.add_argument("--test", default="720,721,722")
    ap.add_argument("--candidates", type=int, default=12, help="clusters verified per cluster (fewer are emulated)")
    ap.add_argument(
        "--checkpoint", default="phantom", help="the describer that ranks candidates (a shipped name or a file)"
    )
    ap.add_argument("--name", default="link_verifier", help="results/<name>.json and docs/<name>_pr.png")
    ap.add_argument("--save", default=None, help="write the verifier chosen on validation to this JSON file")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    seeds = {k: [int(s) for s in getattr(args, k).split(",")] for k in ("train", "val", "test")}
    describer = load_descriptor(args.checkpoint, "cpu")
    pairs = {k: cohort_pairs(v, args.candidates, describer, Path(args.checkpoint).stem) for k, v in seeds.items()}
    ks = sorted({min(link_default_conf["candidates"], args.candidates), args.candidates})
    rows, curves, verifiers, kept, differences = [], {}, {}, {}, {}
    for k in ks:
        split = {s: {i: with_candidates(p, k) for i, p in pairs[s].items()} for s in pairs}
        train = [p for ps in split["train"].values() for p in ps]
        verifier = fit_verifier(train, np.array([p["truth"] for p in train]))
        rules = {
            "hand-set weights": lambda ps: np.array([confidence(p, link_default_conf["weights"]) for p in ps]),
            "learned verifier": lambda ps, v=verifier: probability(v, ps),
        }
        for name, rule in rules.items():
            score = {s: {i: rule(ps) for i, ps in split[s].items()} for s in split}
            truth = {s: {i: np.array([p["truth"] for p in ps], bool) for i, ps in split[s].items()} for s in split}
            val_s = np.concatenate(list(score["val"].values()))
            val_t = np.concatenate(list(truth["val"].values()))
            thr, val_recall = choose_threshold(val_s, val_t, PRECISION)
            test = measure(score["test"], truth["test"], thr)
            test_s = np.concatenate(list(score["test"].values()))
            test_t = np.concatenate(list(truth["test"].values()))
            _, oracle = choose_threshold(test_s, test_t, PRECISION)
            curve = link_curve(test_s, test_t)
            curves[f"{name}, {k} candidates"] = curve
            kept[(name, k)] = (score["test"], truth["test"], thr)
            if name == "learned verifier":
                verifiers[k] = {**verifier, "threshold": thr}
            rows.append(
                {
                    "rule": name,
                    "candidates": k,
                    "val threshold (P>=0.95)": round(thr, 4),
                    "val recall": round(val_recall, 3),
                    "test precision": round(test["precision"], 3),
                    "test precision 95% interval": [round(v, 3) for v in test["precision_interval"]],
                    "test recall": round(test["recall"], 3),
                    "test recall 95% interval": [round(v, 3) for v in test["recall_interval"]],
                    "test AP": round(curve["ap"], 3),
                    "test recall at P>=0.95 (its own threshold)": round(oracle, 3),
                    "test links": int(test_t.sum()),
                    "test pairs": int(len(test_t)),
                }
            )
    for k in ks:
        (a, truth_t, ta), (b, _, tb) = kept[("learned verifier", k)], kept[("hand-set weights", k)]
        differences[f"learned - hand-set, {k} candidates"] = {
            "test recall": paired_recall_difference(a, b, truth_t, ta, tb)
        }
    if len(ks) > 1:
        (a, truth_t, ta), (b, _, tb) = kept[("learned verifier", ks[-1])], kept[("learned verifier", ks[0])]
        differences[f"learned, {ks[-1]} - {ks[0]} candidates"] = {
            "test recall": paired_recall_difference(a, b, truth_t, ta, tb)
        }
    for what, per in differences.items():
        for metric, d in per.items():
            lo, hi = d["interval"]
            print(f"{what}, {metric}: {d['difference']:+.3f} [{lo:+.3f}, {hi:+.3f}] {d['verdict']}")
    pr_figure(curves, ROOT / "docs" / f"{args.name}_pr.png", "cluster links, test patients")
    learned = [r for r in rows if r["rule"] == "learned verifier"]
    best = max(learned, key=lambda r: (r["val recall"], -r["candidates"]))  # on validation; a tie: fewer matches
    if args.save:
        save_verifier({**verifiers[best["candidates"]], "fitted_on": {
            **verifiers[best["candidates"]]["fitted_on"], "patients": seeds["train"], "threshold_from": seeds["val"],
            "candidates": best["candidates"], "describer": args.checkpoint}}, args.save)  # fmt: skip
    report(
        args.name,
        rows,
        {
            "seeds": seeds,
            "checkpoint": args.checkpoint,
            "precision_target": PRECISION,
            "chosen": {"rule": best["rule"], "candidates": best["candidates"]},
            "comparisons": differences,
            "reproduce": " ".join(["python benchmarks/link_verifier.py", *sys.argv[1:]]),
        },
    )


if __name__ == "__main__":
    main()
