"""Rotation-averaged descriptors: does describing each frame at several rolls (0 / 180 or 0 / 90 / 180 / 270
degrees, the descriptors averaged and normalised again) tell places apart better than one view?

A colonoscope rolls about its axis, and the phantom's two explorations of a patient pass one place at different
rolls; the backbone is trained with roll augmentation, but a convolutional feature is not rotation invariant. Every
averaged row is compared with the same model on one view (paired: the same patients and queries, the suite's
measurement and intervals). Chosen on the validation patients (``--split val``); the test patients measure it once.

    python benchmarks/rotations.py --split val
    python benchmarks/rotations.py --split test --views 1,4 --name rotations_test
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import print_comparisons, report, suite_metrics  # noqa: E402

from colonmapper.conf import merge_conf  # noqa: E402
from colonmapper.models import describe_array  # noqa: E402
from colonmapper.runtime import resolve_device  # noqa: E402
from colonmapper.suite import compare_records, evaluate_patient, open_network, prepare_cohort, summarize  # noqa: E402
from colonmapper.suite import default_conf as suite_default  # noqa: E402

logger = logging.getLogger("rotations")
KEYS = ("retrieval.intra.mAP", "retrieval.cross.mAP", "localization.all.SI+R.pr_auc", "localization.all.Bayes+R.pr_auc")


def rotation_averaged(model, views: int):
    """images (N, H, W, 3) uint8 -> the mean of the descriptors of ``views`` rolls (multiples of 360 / views
    degrees; square frames, so a quarter turn keeps the shape), normalised."""

    def describe(images: np.ndarray) -> np.ndarray:
        d = sum(describe_array(model, np.ascontiguousarray(np.rot90(images, k * 4 // views, axes=(1, 2))))
                for k in range(views))  # fmt: skip
        return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)

    return describe


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--split", choices=("val", "test"), default="val")
    ap.add_argument("--checkpoint", default="phantom", help="the model (default: the shipped backbone)")
    ap.add_argument("--views", default="1,2,4", help="comma-separated view counts, each 1, 2 or 4; 1 is the baseline")
    ap.add_argument("--name", default=None, help="results/<name>.json (default rotations_<split>)")
    args = ap.parse_args()
    views = [int(v) for v in args.views.split(",")]
    if not set(views) <= {1, 2, 4} or 1 not in views:
        ap.error("--views: each of 1, 2, 4, and 1 (the baseline) among them")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    conf = merge_conf(suite_default, {"split": args.split})
    patients = prepare_cohort(conf)
    base = open_network(args.checkpoint, None, str(resolve_device("auto")), "1 view")
    cache_root = Path(conf["cohort"]["dir"]) / "descriptors"
    records: dict[int, list[dict]] = {}
    for v in views:
        d = base if v == 1 else dataclasses.replace(
            base, name=f"{v} views", describe=rotation_averaged(base.network, v), network=None, fingerprint=None
        )  # fmt: skip
        records[v] = [evaluate_patient(d, p, conf, cache_root) for p in patients]
        logger.info("%d views: %s", v, suite_metrics(summarize(records[v])))
    rows = [{"views": v, **suite_metrics(summarize(r))} for v, r in records.items()]
    comparisons = {}
    for v in views:
        if v != 1:
            c = compare_records(records[v], records[1], conf["bootstrap"])
            comparisons[f"{v} views - 1 view"] = {k: c[k] for k in KEYS}
    print_comparisons(comparisons)
    report(
        args.name or f"rotations_{args.split}",
        rows,
        {
            "split": args.split,
            "seeds": [p.seed for p in patients],
            "checkpoint": {"entry": args.checkpoint, "fingerprint": base.fingerprint, "input_size": base.input_size},
            "comparisons": comparisons,
            "bootstrap": conf["bootstrap"],
            "command": " ".join(["python benchmarks/rotations.py", *sys.argv[1:]]),
        },
    )


if __name__ == "__main__":
    main()
