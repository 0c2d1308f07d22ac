"""Training ablation on a phantom with two training explorations (ResNet-18 + GeM, short CPU runs): the
trained network against the untrained one and the handcrafted baseline, `easy` against `hard` positives,
and same-sequence against other-sequence negatives, on intra- and cross-sequence mAP of a third exploration.

Positives and negatives come from the phantom's ground-truth covisibility (the same file format COLMAP
mining writes) so that the ablation measures the mining rules, not COLMAP's coverage of a short phantom.

    python benchmarks/training_ablation.py [--variants hard/same,easy/same,hard/other] [--epochs 4]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--variants", default="hard/same,easy/same,hard/other")
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--queries", type=int, default=240, help="queries per epoch")
    ap.add_argument("--size", type=int, default=128, help="rendered image and network input size")
    ap.add_argument("--frames-per-phase", type=int, default=300)
    ap.add_argument("--out", default=None, help="keep the phantom, checkpoints and tables here")
    args = ap.parse_args()

    from colonmapper.colmap_covis import groundtruth_covis, save_covis
    from colonmapper.evaluation import build_groundtruth_benchmark, save_benchmark
    from colonmapper.evaluation.cli import evaluate
    from colonmapper.phantom import generate
    from colonmapper.train import train

    tmp = Path(args.out) if args.out else Path(tempfile.mkdtemp())
    n = args.frames_per_phase
    ph = tmp / "phantom"
    if not (ph / "summary.json").is_file():
        generate({"explorations": 3, "image_size": args.size, "frames_per_phase": n,
                  "reject": {"count": 0, "seed_offset": 1000}}, ph, overwrite=True)
    e = [ph / f"exploration_{i:02d}" for i in range(3)]
    covis = []
    for s in e[:2]:  # explorations 0 and 1 train; exploration 2 is held out for the test benchmarks
        covis.append(tmp / "covis" / s.name / "covis.npz")
        save_covis(covis[-1], groundtruth_covis(s), str(s), "groundtruth")
    wd = np.arange(n, 2 * n)
    benches = {
        "val": build_groundtruth_benchmark("val", e[1], wd[::7], e[0], wd[::2], overlap=0.5),
        "intra": build_groundtruth_benchmark("intra", e[2], wd[::5], e[2], np.arange(0, n, 2), overlap=0.5,
                                             min_frame_gap=20),
        "cross": build_groundtruth_benchmark("cross", e[2], wd[::5], e[0], wd[::2], overlap=0.5),
    }
    for name, b in benches.items():
        save_benchmark(tmp / "benchmarks" / f"{name}.json", b)
    model_conf = {"arch": "resnet18", "aggregation": "gem", "input_size": [args.size, args.size], "pretrained": "none",
                  "freeze": "layer1"}
    checkpoints, names, seconds, val = [], [], {}, {}
    for v in args.variants.split(","):
        positive, source = v.split("/")
        conf = {"mining": {"queries_per_epoch": args.queries, "remine_every": args.queries // 2, "neg_pool": 600,
                           "positive": positive, "negatives": {"source": source}},
                "optim": {"lr": 1e-4}, "train": {"epochs": args.epochs, "batch_size": 4, "patience": 5, "seed": 0}}
        t0 = time.perf_counter()
        res = train(model_conf, [str(c) for c in covis], tmp / "train" / v.replace("/", "_"), conf,
                    str(tmp / "benchmarks" / "val.json"), "auto", resume=True)
        seconds[v] = time.perf_counter() - t0
        val[v] = max(h["val_map"] for h in res["history"])
        checkpoints.append(str(tmp / "train" / v.replace("/", "_") / "best.pt"))
        names.append(v)
    rows = evaluate([str(tmp / "benchmarks" / f"{b}.json") for b in ("intra", "cross")], checkpoints,
                    ["untrained", "handcrafted"], tmp / "retrieval", "auto", names=names, overwrite=True)
    table = {}
    for r in rows:
        table.setdefault(r["model"], {})[r["benchmark"]] = r["mAP"]
    out = []
    for model, maps in table.items():
        positive, _, source = model.partition("/")
        out.append({"model": model if not source else "R18-GeM trained", "positive": positive if source else "",
                    "negatives": source, "best_val_mAP": val.get(model), "intra_mAP": maps.get("intra"),
                    "cross_mAP": maps.get("cross"), "train_s": seconds.get(model)})
    report("training_ablation", out, {"epochs": args.epochs, "queries_per_epoch": args.queries, "size": args.size,
                                      "frames_per_phase": n, "covisibility": "groundtruth"})


if __name__ == "__main__":
    main()
