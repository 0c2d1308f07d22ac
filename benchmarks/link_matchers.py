"""Which matcher tells linked clusters apart: SIFT, RootSIFT, DISK + LightGlue on the same candidate cluster pairs.

On the link cohort's validation patients. Each matcher verifies the pairs through ``link_sequence`` with the same describer (the shipped phantom backbone),
images per cluster and candidates, so every matcher sees the same candidate pairs (the same descriptor ranks) and
the same images. What is compared is the matcher's evidence alone, a pair's ``verify_rank``-th best inlier count
over its image grid (unverified pairs: 0): its average precision over all cluster pairs, its recall of the true
links at precision >= 0.95 (its own threshold: a comparison of matchers, not a threshold for test), and the time per
image pair. Differences against SIFT: a bootstrap over patients. LoFTR is not measured: no installed package ships
its weights. The cohort is rendered at 256 px, so SIFT's default (``image_size: null``) is already its native
resolution.

    python benchmarks/link_matchers.py [--patients 710,711] [--images 4] [--candidates 3] [--max-keypoints 512]
                                       [--name link_matchers]

The matcher is chosen on validation patients; ``--patients 720,721,722 --name link_matchers_test`` measures the
choice on the test patients.

Needs the link cohort of benchmarks/link_verifier.py (built here when absent; about 10 minutes a patient).
Prints a table, writes benchmarks/results/link_matchers.json and docs/link_matchers_pr.png.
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
from _common import patient_difference, report  # noqa: E402
from link_verifier import DATA, PRECISION, cohort_covis  # noqa: E402

from colonmapper.colmap_covis import load_covis  # noqa: E402
from colonmapper.conf import load_conf  # noqa: E402
from colonmapper.data import open_sequence, resolve_mask  # noqa: E402
from colonmapper.linking import choose_threshold, link_curve, link_sequence, pr_figure  # noqa: E402
from colonmapper.mapping import build_matcher  # noqa: E402
from colonmapper.models import load_descriptor  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BOOTSTRAP = 1000


def variants(max_keypoints: int) -> dict[str, dict]:
    """name -> matcher config: conf/matcher/<name>.yaml with the variant's changes."""
    sift = load_conf("matcher/sift")
    return {
        "SIFT": sift,
        "RootSIFT": {**sift, "root": True},
        "DISK + LightGlue": {**load_conf("matcher/disk_lightglue"), "max_keypoints": max_keypoints},
    }


class Timed:
    """A matcher whose calls are counted and timed."""

    def __init__(self, matcher):
        self.matcher, self.calls, self.seconds = matcher, 0, 0.0

    def __call__(self, a: np.ndarray, b: np.ndarray) -> int:
        t0 = time.perf_counter()
        n = self.matcher(a, b)
        self.seconds += time.perf_counter() - t0
        self.calls += 1
        return n


def verified_pairs(seed: int, name: str, matcher_conf: dict, link_conf: dict, describer) -> dict:
    """The patient's cluster pairs as ``link_sequence`` scores them with this matcher (kept under .cache/)."""
    tag = "_".join(f"{k}{v}" for k, v in sorted(link_conf.items()))
    cache = DATA / "matchers" / f"patient_{seed:04d}_{name.replace(' ', '').replace('+', '_')}_{tag}.json"
    if cache.is_file():
        return json.loads(cache.read_text())
    pairs, calls, seconds = [], 0, 0.0
    for covis in cohort_covis(seed):
        seq = open_sequence(load_covis(covis)["sequence"])
        matcher = Timed(build_matcher(matcher_conf, resolve_mask("auto", seq), "cpu"))
        res = link_sequence(covis, describer, {**link_conf, "matcher": matcher_conf}, "cpu", matcher=matcher)
        pairs += [
            {k: p.get(k, 0) for k in ("cluster_a", "cluster_b", "rank", "inliers", "truth")} for p in res["pairs"]
        ]
        calls, seconds = calls + matcher.calls, seconds + matcher.seconds
        logging.info("%s %s: %d image pairs, %.0f s", covis.parent, name, matcher.calls, matcher.seconds)
    out = {"pairs": pairs, "image_pairs": calls, "seconds": seconds}
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_text(json.dumps(out))
    return out


def evidence(runs: dict[int, dict], ids) -> tuple[np.ndarray, np.ndarray]:
    """(each pair's inlier evidence, its truth) over the patients ``ids`` together."""
    s = np.concatenate([[float(p["inliers"]) for p in runs[i]["pairs"]] for i in ids])
    t = np.concatenate([[bool(p["truth"]) for p in runs[i]["pairs"]] for i in ids])
    return s, t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--patients", default="710,711", help="the link cohort's validation patients")
    # a 4 x 4 grid of each of 3 candidates: LightGlue takes about a second an image pair on these 2 cores
    ap.add_argument("--images", type=int, default=4, help="images per cluster (link.images_per_cluster)")
    ap.add_argument("--candidates", type=int, default=3, help="clusters verified per cluster (link.candidates)")
    ap.add_argument("--max-keypoints", type=int, default=512, help="DISK keypoints per image")
    ap.add_argument("--checkpoint", default="phantom", help="the describer that ranks candidates")
    ap.add_argument("--name", default="link_matchers", help="results/<name>.json and docs/<name>_pr.png")
    args = ap.parse_args()
    for option in ("images", "candidates", "max_keypoints"):
        if getattr(args, option) < 1:
            ap.error(f"--{option.replace('_', '-')} must be >= 1")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    seeds = [int(s) for s in args.patients.split(",")]
    describer = load_descriptor(args.checkpoint, "cpu")
    link_conf = {"images_per_cluster": args.images, "candidates": args.candidates}
    runs = {
        name: {s: verified_pairs(s, name, conf, link_conf, describer) for s in seeds}
        for name, conf in variants(args.max_keypoints).items()
    }
    rows, curves, comparisons = [], {}, {}
    for name, per in runs.items():
        s, t = evidence(per, seeds)
        curve = link_curve(s, t)
        thr, recall = choose_threshold(s, t, PRECISION)
        curves[name] = curve
        calls, seconds = sum(r["image_pairs"] for r in per.values()), sum(r["seconds"] for r in per.values())
        rows.append(
            {
                "matcher": name,
                "AP (inliers alone)": round(curve["ap"], 3),
                "recall at P>=0.95": round(recall, 3),
                "its inlier threshold": thr,
                "links": int(t.sum()),
                "pairs": int(len(t)),
                "verified pairs": int(sum(p["rank"] <= args.candidates for r in per.values() for p in r["pairs"])),
                "image pairs matched": calls,
                "ms per image pair": round(1000 * seconds / max(calls, 1), 1),
            }
        )
    for name in runs if len(seeds) > 1 else ():  # one patient has no interval over patients
        if name == "SIFT":
            continue

        def ap_diff(ids, a=runs[name], b=runs["SIFT"]) -> float:
            return link_curve(*evidence(a, ids))["ap"] - link_curve(*evidence(b, ids))["ap"]

        def recall_diff(ids, a=runs[name], b=runs["SIFT"]) -> float:
            return choose_threshold(*evidence(a, ids), PRECISION)[1] - choose_threshold(*evidence(b, ids), PRECISION)[1]

        comparisons[f"{name} - SIFT"] = {
            "AP (inliers alone)": patient_difference(seeds, ap_diff, BOOTSTRAP),
            "recall at P>=0.95": patient_difference(seeds, recall_diff, BOOTSTRAP),
        }
    for what, per in comparisons.items():
        for metric, d in per.items():
            lo, hi = d["interval"]
            print(f"{what}, {metric}: {d['difference']:+.3f} [{lo:+.3f}, {hi:+.3f}] {d['verdict']}")
    pr_figure(curves, ROOT / "docs" / f"{args.name}_pr.png", f"matcher evidence, patients {args.patients}")
    report(
        args.name,
        rows,
        {
            "patients": seeds,
            "link": link_conf,
            "checkpoint": args.checkpoint,
            "comparisons": comparisons,
            "command": " ".join(["python benchmarks/link_matchers.py", *sys.argv[1:]]),
        },
    )


if __name__ == "__main__":
    main()
