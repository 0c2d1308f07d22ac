"""Automatic cluster linking on the phantom: precision/recall of `colonmapper link` against ground truth.

On the demo's patient (``make demo`` first: its phantom, COLMAP clusters and trained checkpoint), both explorations
reconstructed by COLMAP (exploration_01 is reconstructed here when missing, deterministically); every cluster pair
of each is scored once per describer (trained, phantom-pretrained start, untrained, handcrafted tiny images) with
every part computed, then each variant re-weights the parts: descriptor only, + verification (SIFT), + the
temporal prior, + the mirror prior, all. Ground truth: clusters whose frames share >= 30 % tissue.

The link settings (conf/link.yaml) were chosen on the validation patients of ``benchmarks/link_verifier.py``; the
demo's patient and two more (``--heldout``, rendered and reconstructed like the demo's under
DEMO/benchmarks/link_patients, about 6 min each the first time) are patients they were not chosen on.
Matcher results are shared between describers (the same image pair is matched once).

    python benchmarks/cluster_linking.py [--demo demo_out] [--heldout 21,33]

Prints a table, writes benchmarks/results/cluster_linking.json and docs/links_pr.png.
"""

from __future__ import annotations

import argparse
import hashlib
import logging
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402

from colonmapper.colmap_covis import default_conf as covis_default  # noqa: E402
from colonmapper.colmap_covis import (
    load_covis,  # noqa: E402
    reconstruct_all,  # noqa: E402
)
from colonmapper.data import open_sequence, resolve_mask  # noqa: E402
from colonmapper.evaluation import untrained_model  # noqa: E402
from colonmapper.linking import confidence, link_curve, link_default_conf, link_sequence, pr_figure  # noqa: E402
from colonmapper.mapping import build_matcher  # noqa: E402
from colonmapper.models import (
    load_descriptor,  # noqa: E402
    phantom_weights,  # noqa: E402
)
from colonmapper.phantom import generate_cohort  # noqa: E402
from colonmapper.pr import at_threshold  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# the parts at their default weights (conf/link.yaml), added one by one: each ablation keeps the others' weights
_W = dict(link_default_conf["weights"])
VARIANTS = {
    "descriptor": {"descriptor": _W["descriptor"]},
    "+ verification": {k: _W[k] for k in ("descriptor", "verification")},
    "+ verification + temporal": {k: _W[k] for k in ("descriptor", "verification", "temporal")},
    "+ verification + mirror": {k: _W[k] for k in ("descriptor", "verification", "mirror")},
    "all (default)": _W,
}
THRESHOLD = link_default_conf["threshold"]


def max_recall_at(curve: dict, precision: float) -> tuple[float, float | None]:
    """The highest recall whose precision is at least ``precision``, and the confidence threshold giving it."""
    best, thr = 0.0, None
    for p, r, t in zip(curve["precision"], curve["recall"], curve["thresholds"]):
        if p >= precision and r > best:
            best, thr = r, t
    return best, thr


def reconstruct(sequences: list[Path], covis_dir: Path) -> list[Path]:
    """The covis.npz of each sequence, COLMAP run (deterministic, as the demo) where it is missing."""
    out = []
    for seq in sequences:
        f = covis_dir / seq.name / "covis.npz"
        if not f.is_file():
            logging.info("reconstructing %s with COLMAP (deterministic, as the demo)", seq)
            conf = {**covis_default, "deterministic": True}
            rows = reconstruct_all([str(seq)], covis_dir, conf, workers=1, resume=True)
            if "error" in rows[0]:
                raise SystemExit(rows[0]["error"])
        out.append(f)
    return out


def heldout_covis(demo: Path, seeds: list[int]) -> list[Path]:
    """Patients the link settings were not chosen on, rendered as the demo's (256 px, 300 frames per phase)."""
    root = demo / "benchmarks" / "link_patients"
    files = []
    for seed in seeds:
        explorations = generate_cohort({"image_size": 256, "frames_per_phase": 300}, root, [seed], explorations=2)
        files += reconstruct(explorations, root / "covis" / explorations[0].parent.name)
    return files


class SharedMatcher:
    """One sequence's matcher whose results are kept, so the describers' runs match each image pair once."""

    def __init__(self, covis_path: Path):
        seq = open_sequence(load_covis(covis_path)["sequence"])
        self.matcher = build_matcher(dict(link_default_conf["matcher"]), resolve_mask("auto", seq), "cpu")
        self.counts: dict[tuple[bytes, bytes], int] = {}

    def __call__(self, img0: np.ndarray, img1: np.ndarray) -> int:
        key = (
            hashlib.blake2b(img0.tobytes(), digest_size=16).digest(),
            hashlib.blake2b(img1.tobytes(), digest_size=16).digest(),
        )
        if key not in self.counts:
            self.counts[key] = int(self.matcher(img0, img1))
        return self.counts[key]


def score(files: list[Path], describers: dict, matchers: dict) -> dict[str, tuple[list[dict], float]]:
    """Every cluster pair of the sequences, scored by each describer, with the seconds it took."""
    scored = {}
    for dname, describer in describers.items():
        t0 = time.time()
        pairs = []
        for f in files:
            if f not in matchers:  # one per sequence, kept across describers
                matchers[f] = SharedMatcher(f)
            pairs += link_sequence(f, describer, {}, "cpu", matchers[f])["pairs"]
        scored[dname] = (pairs, time.time() - t0)
    return scored


def row(patients: str, dname: str, vname: str, pairs: list[dict], weights: dict) -> tuple[dict, dict]:
    truth = np.array([p["truth"] for p in pairs])
    scores = np.array([confidence(p, weights) for p in pairs])
    curve = link_curve(scores, truth)
    at = at_threshold(scores, truth, THRESHOLD)
    r95, t95 = max_recall_at(curve, 0.95)
    return {
        "patients": patients,
        "descriptor": dname,
        "parts": vname,
        "AP": round(curve["ap"], 3),
        f"precision@{THRESHOLD:g}": round(at["precision"], 3),
        f"recall@{THRESHOLD:g}": round(at["recall"], 3),
        f"false links@{THRESHOLD:g}": at["false_links"],
        f"missed links@{THRESHOLD:g}": at["missed_links"],
        "recall at precision>=0.95": round(r95, 3),
        "its threshold": None if t95 is None else round(t95, 3),
    }, curve


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demo", default=str(ROOT / "demo_out"))
    ap.add_argument("--heldout", default="21,33", help="patient seeds the settings were not chosen on ('' for none)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    demo = Path(args.demo)
    best = demo / "train" / "best.pt"
    if not best.is_file():
        raise SystemExit(f"{best}: run `make demo` first")
    seeds = [int(s) for s in args.heldout.split(",") if s.strip()]
    demo_files = reconstruct([demo / "phantom" / n for n in ("exploration_00", "exploration_01")], demo / "covis")
    heldout_files = heldout_covis(demo, seeds)
    describers = {
        "trained": load_descriptor(best, "cpu"),
        "phantom-pretrained": load_descriptor(phantom_weights(), "cpu"),
        "untrained": untrained_model(str(best), "cpu")[0],
        "handcrafted (tiny images)": None,
    }
    matchers: dict = {}
    rows, curves, sets = [], {}, {}
    for patients, files, variants in [
        ("demo", demo_files, VARIANTS),
        (f"held out ({', '.join(map(str, seeds))})", heldout_files, {"all (default)": VARIANTS["all (default)"]}),
    ]:
        if not files:
            continue
        scored = score(files, describers, matchers)
        for dname, (pairs, seconds) in scored.items():
            for vname, weights in variants.items():
                r, curve = row(patients, dname, vname, pairs, weights)
                rows.append({**r, "seconds (all parts)": round(seconds, 1)})
                if (patients.startswith("demo") and dname == "trained") or vname == "all (default)":
                    curves[f"{patients.split(' (')[0]}, {dname}: {vname}"] = curve
        truth = [p["truth"] for p in next(iter(scored.values()))[0]]
        sets[patients] = {
            "sequences": [str(f) for f in files],
            "true_links": int(sum(truth)),
            "cluster_pairs": len(truth),
        }
    pr_figure(
        {
            k: v
            for k, v in curves.items()
            if k.startswith("demo, trained:") or k.startswith(("held out, trained:", "held out, phantom-pretrained:"))
        },
        ROOT / "docs" / "links_pr.png",
        "cluster links on the phantom",
    )
    report(
        "cluster_linking",
        rows,
        {
            "patient_sets": sets,
            "conf": link_default_conf,
            "note": "ColonSLAM reports 0.90 precision / 0.70 recall relating submaps on EndoMapper: their data, not ours",
        },
    )


if __name__ == "__main__":
    main()
