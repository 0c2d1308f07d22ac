"""Link rules (hand-set weights, the learned verifier, the graded temporal prior and alignment): recall at precision
>= 0.95 on held-out test patients.

A cohort of phantom patients (256 px, 300 frames per phase, two explorations each, as cluster_linking's held-out
ones), each exploration reconstructed by COLMAP (deterministic). Every cluster pair of every exploration is scored
once by ``link_sequence`` with ``--checkpoint`` (the shipped phantom backbone by default), SIFT verification of each
cluster's ``--candidates`` most similar clusters, and the priors; fewer candidates are the same scores with the pairs
past that rank left unverified. The verifier (logistic regression, linking/verifier.py) is fitted on the training
patients in each of the ``LEARNED`` ways (classes balanced or not, its L2 strength); every rule's threshold is the
lowest reaching precision 0.95 on the validation patients (the hand-set rule, fitted on nothing, also on training
and validation patients together); the learned fit and candidates with the best validation recall are chosen, and
the same fit without the ``sequence`` feature measures what the order of the matched frames adds. The graded
temporal prior and alignment (link.temporal_full, link.alignment) are rescored from the same pairs over ``GRID``,
their settings chosen on the validation patients by the hand-set rule's recall at precision 0.95, then measured
with the hand-set rule and the chosen learned fit against the rows without them (``PREVIOUS``: the settings the
pairs were scored with). The test patients measure every row; where recall is lost is shown by the test links'
ground-truth overlap. Intervals: a bootstrap over test patients (pairs of one patient resampled together).

    python benchmarks/link_verifier.py [--train 700,701,702] [--val 710,711,712,713] [--test 720,721,722]
                                       [--candidates 12] [--save verifier.json]

``--save FILE`` writes the verifier chosen on validation (``link.verifier=FILE``).
Prints a table, writes benchmarks/results/link_verifier.json and docs/link_verifier_pr.png.
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import patient_difference, patient_resamples, report  # noqa: E402

from colonmapper.colmap_covis import (  # noqa: E402
    cluster_overlap_from_groundtruth,
    load_covis,
    reconstruct_all,  # noqa: E402
)
from colonmapper.colmap_covis import default_conf as covis_default  # noqa: E402
from colonmapper.linking import (  # noqa: E402
    add_alignment,
    add_temporal,
    choose_threshold,
    cluster_frames,
    confidence,
    fit_verifier,
    link_curve,
    link_default_conf,
    link_sequence,
    pr_figure,
    probability,
    save_verifier,
    turning_point,
)
from colonmapper.models import load_descriptor  # noqa: E402
from colonmapper.phantom import generate_cohort  # noqa: E402
from colonmapper.pr import at_threshold  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".cache" / "link_cohort"
PRECISION = 0.95
BOOTSTRAP = 1000


def cohort_covis(seed: int) -> list[Path]:
    """The patient's two explorations rendered and reconstructed by COLMAP (once, under .cache/): their covis.npz
    files (an exploration COLMAP could not reconstruct is left out, with a warning)."""
    covis_dir = DATA / "covis" / f"patient_{seed:04d}"
    done = sorted(covis_dir.glob("exploration_*/covis.npz"))
    if len(done) == 2:
        return done
    explorations = generate_cohort({"image_size": 256, "frames_per_phase": 300}, DATA / "patients", [seed], 2)
    rows = reconstruct_all(
        [str(e) for e in explorations], covis_dir, {**covis_default, "deterministic": True}, workers=2
    )
    out = []
    for e, row in zip(explorations, rows):
        if "error" in row:
            logging.warning("%s: %s", e, row["error"])
        else:
            out.append(covis_dir / e.name / "covis.npz")
    return out


def cohort_pairs(seeds: list[int], candidates: int, describer, name: str = "phantom") -> dict[int, list[dict]]:
    """Every cluster pair of each patient's two explorations, scored once per describer and kept under .cache/."""
    out = {}
    for seed in seeds:
        tag = "" if name == "phantom" else f"_{name}"  # the shipped phantom backbone's files keep their first name
        cache = DATA / "pairs" / f"patient_{seed:04d}_c{candidates}{tag}.json"
        if cache.is_file():
            out[seed] = json.loads(cache.read_text())
            continue
        pairs = []
        for covis in cohort_covis(seed):
            t0 = time.time()
            res = link_sequence(covis, describer, {"candidates": candidates}, "cpu")
            logging.info(
                "%s: %d clusters, %d pairs, %.0f s", covis, res["clusters"], len(res["pairs"]), time.time() - t0
            )
            pairs += [{**p, "sequence": covis.parent.name} for p in res["pairs"]]
        cache.parent.mkdir(parents=True, exist_ok=True)
        cache.write_text(json.dumps(pairs))
        out[seed] = pairs
    return out


#: the learned verifier's fits (linking/verifier.py fit_verifier options), one chosen on the validation patients
LEARNED = {
    "learned, balanced": {"balanced": True},
    "learned, calibrated": {"balanced": False},
    "learned, calibrated, C=0.1": {"balanced": False, "c": 0.1},
}
#: ground-truth overlap bands of the test links: where recall is lost (gt_overlap 0.3 makes a link)
BANDS = ((0.3, 0.5), (0.5, 0.7), (0.7, 1.01))


def cohort_overlap(seed: int, pairs: list[dict]) -> np.ndarray:
    """Each pair's ground-truth tissue overlap (the most any two of its clusters' frames share), in pair order."""
    per_sequence = {}
    for covis in cohort_covis(seed):
        c = load_covis(covis)
        per_sequence[covis.parent.name] = cluster_overlap_from_groundtruth(c, c["sequence"])
    return np.array([per_sequence[p["sequence"]][(p["cluster_a"], p["cluster_b"])] for p in pairs])


def overlap_bands(kept: dict, overlap: dict[int, np.ndarray]) -> dict:
    """Test recall of a rule at its threshold by the links' ground-truth overlap, and the overlaps of its false links."""
    s = np.concatenate([kept["score"][i] for i in sorted(overlap)])
    t = np.concatenate([kept["truth"][i] for i in sorted(overlap)])
    ov = np.concatenate([overlap[i] for i in sorted(overlap)])
    linked = s >= kept["threshold"]
    out = {}
    for lo, hi in BANDS:
        band = t & (ov >= lo) & (ov < hi)
        out[f"[{lo}, {min(hi, 1.0)}]"] = {"links": int(band.sum()), "found": int((band & linked).sum())}
    out["false links' overlaps"] = sorted(round(float(v), 3) for v in ov[linked & ~t])
    return out


def with_candidates(pairs: list[dict], k: int) -> list[dict]:
    """The pairs as a run verifying only each cluster's ``k`` most similar clusters would have scored them."""
    out = []
    for p in pairs:
        if p["rank"] > k:
            p = {**p, "inliers": 0, "inliers_best": 0, "matched_frames": [], "verification": 0.0}
        out.append(p)
    return out


#: link's settings before graded temporal and alignment: what the cached pairs were scored with
PREVIOUS = {"temporal_gap": 10, "temporal_full": 10, "run_gap": 10, "alignment": False, "threshold": 0.5,
            "weights": {"descriptor": 1.0, "verification": 1.0, "temporal": 0.5, "mirror": 0.5, "alignment": 0.0}}  # fmt: skip
#: the settings tried on the validation patients with the hand-set rule (the other link settings at their defaults)
GRID = {
    "temporal_full": (4, 5, 6),  # neighbours in time this close are surely one place
    "temporal_gap": (6, 8, 10),  # ... and not at all from this gap on
    "temporal": (0.5, 1.0, 2.0, 3.0),  # the temporal prior's weight
    "mirror": (0.0, 0.5),  # the linear mirror's weight
    "alignment": (0.0, 1.0, 1.5, 3.0),  # alignment's weight (0: off)
    "anchor_threshold": (0.58, 0.65),
}


def sequence_geometry(seed: int) -> dict[str, tuple]:
    """Each exploration's (cluster frames, turn, first frame, last frame): what the priors are computed from."""
    out = {}
    for covis in cohort_covis(seed):
        c = load_covis(covis)
        out[covis.parent.name] = (cluster_frames(c), turning_point(c["sequence"], c["frame_ids"], "auto"),
                                  float(c["frame_ids"].min()), float(c["frame_ids"].max()))  # fmt: skip
    return out


def rescored(pairs: dict[int, list[dict]], geometry: dict[int, dict], conf: dict) -> dict[int, list[dict]]:
    """The pairs with the temporal prior and alignment as ``link_sequence`` computes them with ``conf`` (copies,
    in pair order; descriptor, verification and mirror stay as scored)."""
    conf = {**link_default_conf, **conf}
    out = {}
    for seed, ps in pairs.items():
        ps = [dict(p) for p in ps]
        for name, (clusters, turn, start, end) in geometry[seed].items():
            mine = [p for p in ps if p["sequence"] == name]
            add_temporal(mine, clusters, conf)
            add_alignment(mine, clusters, turn, start, end, conf)
        out[seed] = ps
    return out


def grid_settings(point: dict) -> dict:
    """link's conf for one point of :data:`GRID` (runs cut as the pairs were scored)."""
    weights = {**PREVIOUS["weights"], **{k: point[k] for k in ("temporal", "mirror", "alignment")}}
    return {"temporal_full": point["temporal_full"], "temporal_gap": point["temporal_gap"],
            "run_gap": PREVIOUS["run_gap"], "alignment": point["alignment"] > 0,
            "anchor_threshold": point["anchor_threshold"], "weights": weights}  # fmt: skip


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
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--train", default="700,701,702")
    ap.add_argument("--val", default="710,711,712,713")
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
    overlap = {i: cohort_overlap(i, pairs["test"][i]) for i in seeds["test"]}
    # the pairs as each number of candidates verifies them, and their truth: shared by every rule at that number
    geometry = {i: sequence_geometry(i) for s in seeds.values() for i in s}
    split_at = {
        k: {s: rescored({i: with_candidates(p, k) for i, p in pairs[s].items()}, geometry, PREVIOUS) for s in pairs}
        for k in ks
    }
    truth_at = {
        k: {s: {i: np.array([p["truth"] for p in ps], bool) for i, ps in by.items()} for s, by in split.items()}
        for k, split in split_at.items()
    }
    rows, curves, kept, differences = [], {}, {}, {}

    def evaluate(
        name: str, k: int, rule, threshold_from: tuple[str, ...] = ("val",), verifier=None, split=None, fixed=None
    ) -> None:
        """One rule's row: its threshold on ``threshold_from`` patients (or ``fixed``: as given, its recall there
        on them), measured on the test patients (``split``: the pairs with other parts, by default those of ``k``
        candidates)."""
        split, truth = split or split_at[k], truth_at[k]
        score = {s: {i: rule(ps) for i, ps in split[s].items()} for s in split}
        chosen_s = np.concatenate([v for s in threshold_from for v in score[s].values()])
        chosen_t = np.concatenate([v for s in threshold_from for v in truth[s].values()])
        if fixed is None:
            thr, chosen_recall = choose_threshold(chosen_s, chosen_t, PRECISION)
        else:
            thr, chosen_recall = float(fixed), at_threshold(chosen_s, chosen_t, float(fixed))["recall"]
        test = measure(score["test"], truth["test"], thr)
        test_s = np.concatenate(list(score["test"].values()))
        test_t = np.concatenate(list(truth["test"].values()))
        _, oracle = choose_threshold(test_s, test_t, PRECISION)
        curve = link_curve(test_s, test_t)
        curves[f"{name}, {k} candidates"] = curve
        kept[(name, k, "+".join(threshold_from))] = {"score": score["test"], "truth": truth["test"], "threshold": thr,
                                                      "verifier": verifier}  # fmt: skip
        rows.append(
            {
                "rule": name,
                "candidates": k,
                "threshold from": "+".join(threshold_from) if fixed is None else "conf/link.yaml",
                "its threshold (P>=0.95)": round(thr, 4),
                "its recall there": round(chosen_recall, 3),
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

    def learned(k: int, split=None, **fit) -> tuple:
        train = [p for ps in (split or split_at[k])["train"].values() for p in ps]
        v = fit_verifier(train, np.concatenate(list(truth_at[k]["train"].values())), **fit)
        return (lambda ps: probability(v, ps)), v

    def hand_set(ps: list[dict]) -> np.ndarray:
        return np.array([confidence(p, PREVIOUS["weights"]) for p in ps])

    for k in ks:
        evaluate("hand-set weights", k, hand_set)
        evaluate("hand-set weights", k, hand_set, ("train", "val"))
        for variant, fit in LEARNED.items():
            rule, v = learned(k, **fit)
            evaluate(variant, k, rule, verifier=v)
    candidates = [r for r in rows if r["rule"] in LEARNED]
    # on validation; a tie: fewer matches, then the variant listed first
    best = max(candidates, key=lambda r: (r["its recall there"], -r["candidates"], -list(LEARNED).index(r["rule"])))
    bk, bname = best["candidates"], best["rule"]
    ablation = f"{bname}, without sequence"
    rule, v = learned(bk, **LEARNED[bname], without=("sequence",))
    evaluate(ablation, bk, rule, verifier=v)
    hk = min(ks)
    # graded temporal prior and alignment: their settings chosen on the validation patients with the hand-set rule
    grid = []
    for values in itertools.product(*GRID.values()):
        point = dict(zip(GRID, values))
        if point["temporal_gap"] <= point["temporal_full"] or (point["alignment"] == 0 and point["anchor_threshold"]
                                                                != GRID["anchor_threshold"][0]):  # fmt: skip
            continue  # an empty band, or anchors for no alignment
        conf = grid_settings(point)
        val = rescored(split_at[hk]["val"], geometry, conf)
        s_val = np.concatenate([[confidence(p, conf["weights"]) for p in val[i]] for i in seeds["val"]])
        t_val = np.concatenate([truth_at[hk]["val"][i] for i in seeds["val"]])
        grid.append({**point, "val recall at P>=0.95": round(choose_threshold(s_val, t_val, PRECISION)[1], 3)})
    # the highest validation recall; a tie: the first in the grid's order (the smaller weights)
    pick = max(range(len(grid)), key=lambda i: (grid[i]["val recall at P>=0.95"], -i))
    point = {k: grid[pick][k] for k in GRID}
    new_conf = grid_settings(point)
    new_split = {s: rescored(split_at[hk][s], geometry, new_conf) for s in split_at[hk]}
    graded = "hand-set, graded temporal + alignment"
    evaluate(graded, hk, lambda ps: np.array([confidence(p, new_conf["weights"]) for p in ps]), split=new_split)
    rule, v = learned(hk, new_split, **LEARNED[bname])
    evaluate(f"{bname}, graded temporal + alignment", hk, rule, verifier=v, split=new_split)
    # link's defaults as conf/link.yaml sets them, its threshold included (what `colonmapper link` does)
    defaults = {s: rescored(split_at[hk][s], geometry, {}) for s in split_at[hk]}
    evaluate("link's defaults", hk, lambda ps: np.array([confidence(p, link_default_conf["weights"]) for p in ps]),
             split=defaults, fixed=link_default_conf["threshold"])  # fmt: skip
    # what alignment adds: the chosen settings with its weight 0 (no anchors, no map), the threshold again on val
    unaligned = grid_settings({**point, "alignment": 0.0})
    unaligned_split = {s: rescored(split_at[hk][s], geometry, unaligned) for s in split_at[hk]}
    evaluate("hand-set, graded temporal", hk, lambda ps: np.array([confidence(p, unaligned["weights"]) for p in ps]),
             split=unaligned_split)  # fmt: skip

    def compare(a: tuple, b: tuple) -> dict:
        """Test recall of row ``a`` minus row ``b``, each a (rule, candidates, threshold from) key of ``kept``."""
        x, y = kept[a], kept[b]
        return {"test recall": paired_recall_difference(x["score"], y["score"], x["truth"], x["threshold"],
                                                        y["threshold"])}  # fmt: skip

    differences[f"{bname} (chosen) - hand-set, {bk} candidates"] = compare(
        (bname, bk, "val"), ("hand-set weights", bk, "val")
    )
    differences[f"{bname} - {ablation}"] = compare((bname, bk, "val"), (ablation, bk, "val"))
    if len(ks) > 1:
        differences[f"{bname}, {ks[-1]} - {ks[0]} candidates"] = compare((bname, ks[-1], "val"), (bname, ks[0], "val"))
    differences[f"hand-set, threshold on train+val - on val, {hk} candidates"] = compare(
        ("hand-set weights", hk, "train+val"), ("hand-set weights", hk, "val")
    )
    differences[f"{graded} - hand-set, {hk} candidates"] = compare((graded, hk, "val"), ("hand-set weights", hk, "val"))
    differences[f"{graded} - hand-set, graded temporal, {hk} candidates"] = compare(
        (graded, hk, "val"), ("hand-set, graded temporal", hk, "val")
    )
    differences[f"{bname}, graded temporal + alignment - {bname}, {hk} candidates"] = compare(
        (f"{bname}, graded temporal + alignment", hk, "val"), (bname, hk, "val")
    )
    for what, per in differences.items():
        for metric, d in per.items():
            lo, hi = d["interval"]
            print(f"{what}, {metric}: {d['difference']:+.3f} [{lo:+.3f}, {hi:+.3f}] {d['verdict']}")
    by_overlap = {
        f"{name}, {k} candidates": overlap_bands(kept[(name, k, "val")], overlap)
        for name, k in (("hand-set weights", hk), (bname, bk), (graded, hk))
    }
    pr_figure(curves, ROOT / "docs" / f"{args.name}_pr.png", "cluster links, test patients")
    if args.save:
        chosen = kept[(bname, bk, "val")]
        save_verifier({**chosen["verifier"], "threshold": chosen["threshold"], "fitted_on": {
            **chosen["verifier"]["fitted_on"], "patients": seeds["train"], "threshold_from": seeds["val"],
            "candidates": bk, "describer": args.checkpoint}}, args.save)  # fmt: skip
    report(
        args.name,
        rows,
        {
            "seeds": seeds,
            "checkpoint": args.checkpoint,
            "precision_target": PRECISION,
            "chosen": {"rule": bname, "candidates": bk},
            "graded": {"chosen on val": point, "conf": new_conf, "grid": grid},
            "comparisons": differences,
            "by_overlap": by_overlap,
            "command": " ".join(["python benchmarks/link_verifier.py", *sys.argv[1:]]),
        },
    )


if __name__ == "__main__":
    main()
