"""Paper thresholds vs thresholds calibrated to the checkpoint vs the calibrated likelihood.

Uses the demo's trained checkpoint (``make demo`` first: ``demo_out/train/best.pt``, calibrated at the end of its
training) on (1) the demo's own map and queries and (2) a held-out phantom patient the model never saw (seed 11):
a map of exploration_01's withdrawal, queries from its entry (intra) and from exploration_00's withdrawal (cross).
Reports the PR area and the operating point of SI, SI+R, Bayes, Bayes+R for each threshold set, and the map's node
statistics with the paper's and the calibrated ``s_skip`` at the paper's ``n_skip=7``. Copies the calibration
figure to ``docs/calibration.png``.

    python benchmarks/calibration.py [--demo demo_out] [--work /tmp/calibration_bench]
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import cv2  # noqa: E402
import numpy as np  # noqa: E402
from _common import report  # noqa: E402

from colonmapper.data import open_sequence, read_labels  # noqa: E402
from colonmapper.demo import compare_threshold_sets  # noqa: E402
from colonmapper.errors import ColonMapperError  # noqa: E402
from colonmapper.mapping import MapperConfig, SiftMatcher, build_map, load_map  # noqa: E402
from colonmapper.models import global_descriptors, load_descriptor  # noqa: E402
from colonmapper.phantom import generate  # noqa: E402
from colonmapper.thresholds import paper_thresholds  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
METHODS = ("SI", "SI+R", "Bayes", "Bayes+R")


def localize_rows(case: str, topo, model, reject, queries) -> list[dict]:
    rows = []
    for name, seq in queries:
        ids, q = global_descriptors(model, seq)
        labels = seq.labels() or {}
        for set_name, res in compare_threshold_sets(topo, q, reject, ids, labels, model).items():
            row = {"case": case, "query": name, "thresholds": set_name}
            for m in METHODS:
                row[f"{m} area"] = res[m]["pr_auc"]
                row[f"{m} P/R"] = f"{res[m]['precision']:.2f}/{res[m]['recall']:.2f}"
            rows.append(row)
    return rows


def map_with(seq, desc, mask, s_skip: float, n_skip: int, fingerprint: str):
    topo, stats = build_map(
        seq,
        desc,
        SiftMatcher(mask),
        MapperConfig(s_skip=s_skip, n_skip=n_skip, min_matches=10),
        fingerprint,
        seq.labels(),
    )
    return topo, stats


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--demo", default=str(ROOT / "demo_out"))
    ap.add_argument("--work", default="/tmp/calibration_bench")
    ap.add_argument("--seed", type=int, default=11)
    args = ap.parse_args()
    demo, work = Path(args.demo), Path(args.work)
    ck = demo / "train" / "best.pt"
    if not ck.is_file():
        sys.exit(f"{ck}: not found; run `make demo` first")
    model = load_descriptor(ck)
    if not model.thresholds or model.thresholds.get("source") != "calibrated":
        sys.exit(f"{ck}: not calibrated; run `colonmapper calibrate checkpoint={ck} covis=[...]`")
    th, paper = model.thresholds, paper_thresholds(model.config["aggregation"])
    reject_demo = global_descriptors(model, np.stack([img for _, img in open_sequence(demo / "phantom" / "reject")]))

    # 1. the demo's own map and queries
    ph = demo / "phantom"
    n = len(read_labels(ph / "exploration_01" / "labels.csv")) // 2
    topo = load_map(demo / "map" / "map.npz", model.fingerprint)
    rows = localize_rows(
        "demo",
        topo,
        model,
        reject_demo,
        [
            ("intra", open_sequence(ph / "exploration_01", frames=f"0:{n}:5")),
            ("cross", open_sequence(ph / "exploration_00", frames=f"{n}:{2 * n}:5")),
        ],
    )

    # 2. a held-out patient
    held = work / f"patient_{args.seed}"
    if not (held / "summary.json").is_file():
        generate(
            {
                "patient": {"seed": args.seed},
                "explorations": 2,
                "image_size": 256,
                "frames_per_phase": n,
                "reject": {"count": 25, "seed_offset": 1000},
            },
            held,
            overwrite=True,
        )
    e0, e1 = held / "exploration_00", held / "exploration_01"
    seq_map = open_sequence(e1, frames=f"{n}:{2 * n}")
    _, desc = global_descriptors(model, seq_map)
    mask = cv2.imread(str(e1 / "mask.png"), 0)
    reject = global_descriptors(model, np.stack([img for _, img in open_sequence(held / "reject")]))
    node_rows = []
    settings = [("demo setting (n_skip=0: s_skip unused)", th["s_skip"], 0)]
    settings += [
        (name, value, n_skip)
        for n_skip in (7, 2)
        for name, value in (("paper", paper["s_skip"]), ("calibrated", th["s_skip"]))
    ]
    for s_name, s_skip, n_skip in settings:
        try:
            topo_h, stats = map_with(seq_map, desc, mask, s_skip, n_skip, model.fingerprint)
        except ColonMapperError as e:  # e.g. every node closes before 3 images: the setting gives no map
            node_rows.append({"s_skip": s_name, "value": s_skip, "n_skip": n_skip, "nodes": 0, "error": str(e)})
            continue
        node_rows.append(
            {
                "s_skip": s_name,
                "value": s_skip,
                "n_skip": n_skip,
                "nodes": stats["nodes"],
                "images_per_node": stats["images_per_node_mean"],
                "discarded": stats["discarded_nodes"],
                "regions": len(stats["regions"]),
                "region_names": ",".join(stats["regions"]),
            }
        )
        if n_skip == 0:
            topo_loc = topo_h
    rows += localize_rows(
        f"held-out patient {args.seed}",
        topo_loc,
        model,
        reject,
        [("intra", open_sequence(e1, frames=f"0:{n}:5")), ("cross", open_sequence(e0, frames=f"{n}:{2 * n}:5"))],
    )
    (ROOT / "docs").mkdir(exist_ok=True)
    shutil.copyfile(demo / "train" / "calibration.png", ROOT / "docs" / "calibration.png")
    report(
        "calibration",
        rows,
        {
            "node_statistics": node_rows,
            "thresholds": {
                "paper": paper,
                "calibrated": {k: th[k] for k in ("s_skip", "score_threshold", "low_score", "si_threshold")},
                "stats": th["stats"],
            },
        },
    )
    for r in node_rows:
        print(r)


if __name__ == "__main__":
    main()
