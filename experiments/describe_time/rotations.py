"""Rotation-averaged descriptors (``model.views``): does describing each frame at several rolls (0 / 180 or
0 / 90 / 180 / 270 degrees, the descriptors averaged and normalised again) tell places apart better than one view?

A colonoscope rolls about its axis, and the phantom's two explorations of a patient pass one place at different
rolls; the backbone is trained with roll augmentation, but a convolutional feature is not rotation invariant. Every
averaged row is compared with the same model on one view (paired: the same patients and queries, the suite's
measurement and intervals). Chosen on the validation patients (``--split val``); the test patients measure it once.
Every row describes with the checkpoint's weights at its views, whatever views the checkpoint itself records (the
shipped ``phantom`` records 2), and keeps the checkpoint's thresholds; ``--calibrated`` adds a checkpoint of the
same weights at more views with thresholds fitted at those views (``colonmapper export format=checkpoint views=2``,
then ``colonmapper calibrate``), compared with the one-view row too.

    python experiments/describe_time/rotations.py --split val
    python experiments/describe_time/rotations.py --split test --views 1,2 --name rotations_test
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import logging
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import SUITE_KEYS, print_comparisons, report, suite_metrics  # noqa: E402

from colonmapper.conf import merge_conf  # noqa: E402
from colonmapper.models import fingerprint, global_descriptors, model_fingerprint, set_views  # noqa: E402
from colonmapper.runtime import resolve_device  # noqa: E402
from colonmapper.suite import compare_records, evaluate_patient, open_network, prepare_cohort, summarize  # noqa: E402
from colonmapper.suite import default_conf as suite_default  # noqa: E402

logger = logging.getLogger("rotations")


def at_views(base, views: int):
    """The suite's describer of ``base``'s weights describing at ``views`` rolls, its thresholds kept; the
    descriptors are cached under their own fingerprint."""
    net = copy.deepcopy(base.network)
    set_views(net, views)
    net.fingerprint = model_fingerprint(net)
    return dataclasses.replace(
        base, name="1 view" if views == 1 else f"{views} views", describe=lambda imgs: global_descriptors(net, imgs), fingerprint=net.fingerprint,
        network=net,
    )  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--split", choices=("val", "test"), default="val")
    ap.add_argument("--checkpoint", default="phantom", help="the model (default: the shipped backbone)")
    ap.add_argument("--views", default="1,2,4", help="comma-separated view counts, each 1, 2 or 4; 1 is the baseline")
    ap.add_argument(
        "--calibrated", default=None, help="a checkpoint of the same weights at more views, calibrated there"
    )
    ap.add_argument("--name", default=None, help="results/<name>.json (default rotations_<split>)")
    args = ap.parse_args()
    views = [int(v) for v in args.views.split(",")]
    if not set(views) <= {1, 2, 4} or 1 not in views:
        ap.error("--views: each of 1, 2, 4, and 1 (the baseline) among them")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    conf = merge_conf(suite_default, {"split": args.split})
    patients = prepare_cohort(conf)
    base = at_views(open_network(args.checkpoint, None, str(resolve_device("auto")), "1 view"), 1)
    cache_root = Path(conf["cohort"]["dir"]) / "descriptors"
    describers = {v: at_views(base, v) for v in views}  # keyed as the rows name them: 1, 2, 4
    calibrated = None
    if args.calibrated:
        cal = open_network(args.calibrated, None, str(resolve_device("auto")), "")
        if fingerprint(cal.network.state_dict()) != base.fingerprint or cal.network.views == 1:
            ap.error(f"--calibrated {args.calibrated}: expected the checkpoint's weights at more than one view")
        cal = dataclasses.replace(cal, name=f"{cal.network.views} views, calibrated")
        describers[cal.name] = cal
        calibrated = {"entry": args.calibrated, "fingerprint": cal.fingerprint}
    records: dict = {}
    for v, d in describers.items():
        records[v] = [evaluate_patient(d, p, conf, cache_root) for p in patients]
        logger.info("%s: %s", d.name, suite_metrics(summarize(records[v])))
    rows = [{"views": v, **suite_metrics(summarize(r))} for v, r in records.items()]
    comparisons = {}
    for v, d in describers.items():
        if v != 1:
            c = compare_records(records[v], records[1], conf["bootstrap"])
            comparisons[f"{d.name} - 1 view"] = {k: c[k] for k in SUITE_KEYS}
    print_comparisons(comparisons)
    report(
        args.name or f"rotations_{args.split}",
        rows,
        {
            "split": args.split,
            "seeds": [p.seed for p in patients],
            "checkpoint": {"entry": args.checkpoint, "fingerprint": base.fingerprint, "input_size": base.input_size},
            "calibrated": calibrated,
            "comparisons": comparisons,
            "bootstrap": conf["bootstrap"],
            "command": " ".join(["python experiments/describe_time/rotations.py", *sys.argv[1:]]),
        },
    )


if __name__ == "__main__":
    main()
