"""Automatic cluster linking on the phantom: precision/recall of `colonmapper link` against ground truth.

On the demo's patient (``make demo`` first: its phantom, COLMAP clusters and trained checkpoint), both explorations
reconstructed by COLMAP (exploration_01 is reconstructed here when missing, deterministically); every cluster pair
of each is scored once per describer (trained, phantom-pretrained start, untrained, handcrafted tiny images) with
every part computed, then each variant re-weights the parts: descriptor only, + verification (SIFT), + the
temporal prior, + the mirror prior, all. Ground truth: clusters whose frames share >= 30 % tissue.

    python benchmarks/cluster_linking.py [--demo demo_out]

Prints a table, writes benchmarks/results/cluster_linking.json and docs/links_pr.png.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402

from colonmapper.colmap_covis import default_conf as covis_default  # noqa: E402
from colonmapper.colmap_covis import reconstruct_all  # noqa: E402
from colonmapper.colmap_covis.link import (  # noqa: E402
    at_threshold,
    confidence,
    default_conf,
    link_sequence,
    pr_figure,
    precision_recall,
)
from colonmapper.evaluation.run import untrained_model  # noqa: E402
from colonmapper.models import load_descriptor  # noqa: E402
from colonmapper.models.networks import phantom_weights  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = {
    "descriptor": {"descriptor": 1.0},
    "+ verification": {"descriptor": 1.0, "verification": 1.0},
    "+ verification + temporal": {"descriptor": 1.0, "verification": 1.0, "temporal": 0.5},
    "+ verification + mirror": {"descriptor": 1.0, "verification": 1.0, "mirror": 0.5},
    "all (default)": dict(default_conf["weights"]),
}


def max_recall_at(curve: dict, precision: float) -> tuple[float, float | None]:
    """The highest recall whose precision is at least ``precision``, and the confidence threshold giving it."""
    best, thr = 0.0, None
    for p, r, t in zip(curve["precision"], curve["recall"], curve["thresholds"]):
        if p >= precision and r > best:
            best, thr = r, t
    return best, thr


def covis_files(demo: Path) -> list[Path]:
    out = []
    for name in ("exploration_00", "exploration_01"):
        f = demo / "covis" / name / "covis.npz"
        if not f.is_file():
            logging.info("reconstructing %s with COLMAP (deterministic, as the demo)", name)
            conf = {**covis_default, "deterministic": True}
            rows = reconstruct_all([str(demo / "phantom" / name)], demo / "covis", conf, workers=1, resume=True)
            if "error" in rows[0]:
                raise SystemExit(rows[0]["error"])
        out.append(f)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demo", default=str(ROOT / "demo_out"))
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    demo = Path(args.demo)
    best = demo / "train" / "best.pt"
    if not best.is_file():
        raise SystemExit(f"{best}: run `make demo` first")
    files = covis_files(demo)
    describers = {
        "trained": load_descriptor(best, "cpu"),
        "phantom-pretrained": load_descriptor(phantom_weights(), "cpu"),
        "untrained": untrained_model(str(best), "cpu")[0],
        "handcrafted (tiny images)": None,
    }
    rows, curves, per_sequence = [], {}, {}
    for dname, describer in describers.items():
        t0 = time.time()
        pairs = []
        for f in files:
            res = link_sequence(f, describer, {}, "cpu")
            per_sequence.setdefault(Path(f).parent.name, {"clusters": res["clusters"], "pairs": len(res["pairs"])})
            pairs += res["pairs"]
        seconds = time.time() - t0
        truth = np.array([p["truth"] for p in pairs])
        for vname, weights in VARIANTS.items():
            scores = np.array([confidence(p, weights) for p in pairs])
            curve = precision_recall(scores, truth)
            at = at_threshold(scores, truth, default_conf["threshold"])
            r95, t95 = max_recall_at(curve, 0.95)
            rows.append(
                {
                    "descriptor": dname,
                    "parts": vname,
                    "AP": round(curve["ap"], 3),
                    "precision@0.5": round(at["precision"], 3),
                    "recall@0.5": round(at["recall"], 3),
                    "false links@0.5": at["false_links"],
                    "missed links@0.5": at["missed_links"],
                    "recall at precision>=0.95": round(r95, 3),
                    "its threshold": None if t95 is None else round(t95, 3),
                    "seconds (all parts)": round(seconds, 1),
                }
            )
            if dname == "trained" or vname == "all (default)":
                curves[f"{dname}: {vname}"] = curve
    pr_figure(
        {k: v for k, v in curves.items() if k.startswith("trained") or k.endswith("all (default)")},
        ROOT / "docs" / "links_pr.png",
        "cluster links on the phantom (2 explorations)",
    )
    report(
        "cluster_linking",
        rows,
        {
            "sequences": per_sequence,
            "true_links": int(truth.sum()),
            "cluster_pairs": len(truth),
            "conf": default_conf,
            "note": "ColonSLAM reports 0.90 precision / 0.70 recall relating submaps on EndoMapper: their data, not ours",
        },
    )


if __name__ == "__main__":
    main()
