"""Shipped backbones and input sizes on the held-out test cohort: each (checkpoint, input) pair through the suite,
every pair compared with the first by paired intervals (the same patients and frames; inputs may differ, which
is the question here: which model, at which input, to ship).

    python experiments/backbones/backbones.py --runs phantom@128,phantom@160,phantom@224,.cache/pretrain_v2/train/best.pt@160
    python experiments/backbones/backbones.py --runs phantom@160,.cache/pretrain_v3/train/best.pt@160 --name backbones_v3
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import SUITE_KEYS, print_comparisons, report, suite_metrics  # noqa: E402

from colonmapper.suite import compare_records, load_records, records_file, run_suite  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", required=True, help="comma-separated checkpoint@input (input: a square size)")
    ap.add_argument("--names", default=None, help="comma-separated display names")
    ap.add_argument("--name", default="backbones", help="results/<name>.json")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    runs = [r.rsplit("@", 1) for r in args.runs.split(",")]
    names = args.names.split(",") if args.names else [f"{Path(c).stem if c != 'phantom' else c}@{s}" for c, s in runs]
    rows, summaries, records = [], {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for (ck, size), name in zip(runs, names):
            out = Path(tmp) / name.replace("/", "_")
            s = run_suite({"checkpoints": [ck], "names": [name], "input_size": int(size), "baselines": []}, out,
                          overwrite=True)  # fmt: skip
            summaries[name] = s
            records[name] = load_records(records_file(out, name))
            m = s["models"][name]
            rows.append({"model": name, "fingerprint": m["fingerprint"], **suite_metrics(m["pooled"])})
        first = names[0]
        boot = summaries[first]["bootstrap"]
        comparisons = {}
        for name in names[1:]:
            d = compare_records(records[name], records[first], boot)
            comparisons[f"{name} - {first}"] = {k: d[k] for k in SUITE_KEYS}
    print_comparisons(comparisons)
    report(
        args.name,
        rows,
        {
            "seeds": summaries[first]["seeds"],
            "comparisons": comparisons,
            "pooled": {k: v["models"][k]["pooled"] for k, v in summaries.items()},
            "command": " ".join(["python experiments/backbones/backbones.py", *sys.argv[1:]]),
        },
    )


if __name__ == "__main__":
    main()
