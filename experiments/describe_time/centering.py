"""Sequence-centred retrieval: each descriptor minus the mean of its exploration (over the benchmark's frames of that
exploration), normalised again, against the raw descriptors, for the shipped backbone and the untrained network.

Between two explorations of a patient the phantom changes light power, tint, gain, vessel visibility and
specularity: a shift every frame of one exploration shares. Centring each exploration on its own mean removes it
without labels. The option was chosen on the validation patients (``--split val``); the test patients measure it
once. Each centred row is compared with the same model uncentred (paired: same patients, same queries).

    python experiments/describe_time/centering.py            # validation, then test
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import print_comparisons, report  # noqa: E402

from colonmapper.suite import compare_records, load_records, records_file, run_suite  # noqa: E402

KEYS = ("retrieval.intra.mAP", "retrieval.cross.mAP")
MODELS = ("phantom-pretrained", "untrained")


def measure(split: str, center: str, input_size: int, tmp: Path) -> tuple[dict, dict[str, list[dict]]]:
    out = tmp / f"{split}_{center}"
    conf = {"checkpoints": ["phantom"], "baselines": ["untrained"], "split": split, "center": center,
            "input_size": input_size}  # fmt: skip
    summary = run_suite(conf, out, overwrite=True)
    return summary, {m: load_records(records_file(out, m)) for m in MODELS}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--splits", default="val,test", help="comma-separated: val, test")
    ap.add_argument("--input-size", type=int, default=160, help="square network input (the shipped backbone's)")
    ap.add_argument("--name", default="centering", help="results/<name>.json")
    args = ap.parse_args()
    splits = args.splits.split(",")
    if not set(splits) <= {"val", "test"} or args.input_size < 32:
        ap.error("--splits takes val and/or test; --input-size >= 32")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    rows, comparisons, seeds = [], {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for split in splits:
            runs = {c: measure(split, c, args.input_size, Path(tmp)) for c in ("none", "sequence")}
            seeds[split] = runs["none"][0]["seeds"]["measured"]
            untrained = {c: runs[c][0]["models"]["untrained"]["pooled"]["retrieval"]["cross"]["mAP"] for c in runs}
            for c, (summary, _) in runs.items():
                for m in MODELS:
                    r = summary["models"][m]["pooled"]["retrieval"]
                    rows.append({
                        "split": split, "model": m, "center": c,
                        "mAP intra": r["intra"]["mAP"], "mAP cross": r["cross"]["mAP"],
                        "cross / untrained raw": r["cross"]["mAP"] / untrained["none"],
                        "cross / untrained same centring": r["cross"]["mAP"] / untrained[c],
                    })  # fmt: skip
            boot = runs["none"][0]["bootstrap"]
            for m in MODELS:
                d = compare_records(runs["sequence"][1][m], runs["none"][1][m], boot)
                comparisons[f"{split}: {m} sequence - none"] = {k: d[k] for k in KEYS}
    print_comparisons(comparisons)
    report(
        args.name,
        rows,
        {
            "seeds": seeds,
            "comparisons": comparisons,
            "chosen_on": "val",
            "command": " ".join(["python experiments/describe_time/centering.py", *sys.argv[1:]]),
        },
    )


if __name__ == "__main__":
    main()
