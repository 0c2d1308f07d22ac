"""The Bayes filter's three decision rules side by side: p_sum (the paper: argmax of the summed probability),
posterior (argmax of the posterior, scored by its p_sum) and window_mode (accepted by the highest p_sum, the
posterior's mode inside that window), on the demo's map and query frames (intra and cross), with the PR area
over every distinct score and over the authors' 0.01 grid, plus how often each rule reports a map end.

    make demo && python benchmarks/decision_rules.py [--demo demo_out]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402

from colonmapper.data import open_sequence, read_labels  # noqa: E402
from colonmapper.localization import (  # noqa: E402
    DECISIONS,  # noqa: E402
    evaluate_localization,
    localize_descriptors,
)
from colonmapper.mapping import load_map  # noqa: E402
from colonmapper.models import global_descriptors, load_descriptor, load_store  # noqa: E402
from colonmapper.thresholds import paper_thresholds  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demo", default="demo_out", help="a finished `colonmapper demo` output folder")
    args = ap.parse_args()
    demo = Path(args.demo)
    if not (demo / "summary.json").is_file():
        sys.exit(f"{demo}: no finished demo here (run `make demo` first)")
    model = load_descriptor(demo / "train" / "best.pt")
    topo = load_map(demo / "map" / "map.npz", model.fingerprint)
    th = paper_thresholds(model.config["aggregation"])  # the rules are compared under the paper's thresholds
    reject = global_descriptors(model, np.stack([img for _, img in open_sequence(demo / "phantom" / "reject")]))
    ends = set(range(3)) | set(range(topo.num_nodes - 3, topo.num_nodes))
    rows = []
    for case, seq in (("intra", "exploration_01"), ("cross", "exploration_00")):
        ids, q = load_store(demo / "localization" / case / "query_descriptors.npz")
        labels = read_labels(demo / "phantom" / seq / "labels.csv")
        for decision in DECISIONS:
            params = {"score_threshold": th["score_threshold"], "low_score": th["low_score"], "decision": decision}
            res = localize_descriptors(topo, q, reject, params, th["si_threshold"])
            summ = evaluate_localization(topo, res, ids, labels, public_grid=True)
            for m in ("Bayes", "Bayes+R"):
                nodes = res["methods"][m]["node"]
                rows.append(
                    {
                        "query": case,
                        "decision": decision,
                        "method": m,
                        "pr_auc": summ[m]["pr_auc"],
                        "pr_auc_public_grid": summ[m]["pr_auc_public_grid"],
                        "precision": summ[m]["precision"],
                        "recall": summ[m]["recall"],
                        "reports_map_end": float(np.mean([int(n) in ends for n in nodes])),
                    }
                )
    report(
        "decision_rules",
        rows,
        {
            "demo": str(demo),
            "nodes": topo.num_nodes,
            "map_end_nodes": sorted(ends),
            "frames": {"intra": "0:300:5", "cross": "300:600:5"},
        },
    )


if __name__ == "__main__":
    main()
