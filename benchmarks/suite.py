"""The shipped models and the baselines on the held-out test cohort (``colonmapper suite``), with paired intervals.

Renders the cohort on the first run (conf/suite.yaml: 6 test and 2 validation phantom patients, 2 explorations of
2 x 400 frames at 256 px each, 25 reject images each; about 35 min on 2 cores, resumable), then evaluates every
network at one input size (128 px, the demo's) so that compared rows see the same input.

    python benchmarks/suite.py                       # writes results/suite.json
    python benchmarks/suite.py --split val           # the validation patients (where settings are chosen)
    python benchmarks/suite.py --checkpoints phantom,runs/x/best.pt --set filter.decision=window_mode
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402

from colonmapper.suite import run_suite  # noqa: E402

METHODS = ("SI", "SI+R", "Bayes", "Bayes+R")


def parse_set(items: list[str]) -> dict:
    """``a.b=value`` pairs (YAML values) as a nested override."""
    out: dict = {}
    for item in items:
        key, _, value = item.partition("=")
        node = out
        *parents, leaf = key.split(".")
        for k in parents:
            node = node.setdefault(k, {})
        node[leaf] = yaml.safe_load(value)
    return out


def rows_of(summary: dict) -> list[dict]:
    rows = []
    for name, m in summary["models"].items():
        p = m["pooled"]
        loc = p["localization"]["all"]
        d = m["methods_compared"]["Bayes+R - SI+R.all.pr_auc"]
        rows.append(
            {
                "model": name,
                "input": "x".join(map(str, m["input_size"])) if m["input_size"] else "-",
                "mAP intra": p["retrieval"]["intra"]["mAP"],
                "mAP cross": p["retrieval"]["cross"]["mAP"],
                **{f"PR {k}": loc[k]["pr_auc"] for k in METHODS},
                "Bayes+R - SI+R": d["difference"],
                "interval": f"[{d['interval'][0]:+.3f}, {d['interval'][1]:+.3f}]",
                "true node best": p["diagnostics"]["all"]["true_node_scores_best"],
                "top1-top7 gap": p["diagnostics"]["all"]["median_gap_top1_top7"],
            }
        )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoints", default="phantom", help="comma-separated: files, phantom, untrained, handcrafted")
    ap.add_argument("--names", default=None, help="comma-separated display names")
    ap.add_argument("--split", default="test", choices=("test", "val"))
    ap.add_argument("--input-size", type=int, default=128)
    ap.add_argument("--name", default=None, help="results file name (default: suite, or suite_val for --split val)")
    ap.add_argument("--set", nargs="*", default=[], help="more suite options, e.g. filter.decision=window_mode")
    ap.add_argument("--out", default=None, help="where the suite writes (default: a temporary folder)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    conf = {
        "checkpoints": args.checkpoints.split(","),
        "names": args.names.split(",") if args.names else None,
        "split": args.split,
        "input_size": args.input_size,
    }
    conf.update(parse_set(args.set))
    with tempfile.TemporaryDirectory() as tmp:
        summary = run_suite(conf, args.out or Path(tmp) / "suite", device="auto", overwrite=True)
    name = args.name or ("suite" if args.split == "test" else "suite_val")
    report(
        name, rows_of(summary), {"suite": summary, "command": " ".join(["python benchmarks/suite.py", *sys.argv[1:]])}
    )


if __name__ == "__main__":
    main()
