"""Closing the loop: training on automatic cluster links instead of ground-truth ones, and one self-training round.

On the demo's patient (``make demo`` first): the demo trains on exploration_00's COLMAP clusters with the links
`colonmapper link` decides with the phantom-pretrained start (``links=auto``, the default). Here the same training
(the demo's settings and validation patient) runs with four link sets:

- ``ground truth``: the phantom's, standing in for the person who links clusters by hand (``links=groundtruth``);
- ``auto (pretrained)``: links decided with the phantom-pretrained start, what a user has before any training
  (with the demo's seed, this row reproduces the demo's trained model);
- ``auto (self-trained)``: links decided with the model trained on those links, then trained again from the start;
- ``no links``: no cluster linked at all (every other cluster is a negative source), the floor.

Each row: link precision/recall against ground truth, the frame pairs the wrong links turned from admissible
negatives into excluded pairs (false links) and from excluded into admissible negatives although they show the same
place (missed links), and the held-out mAP (the demo's intra and cross benchmarks: exploration_01), for each
training seed (``--seeds``; the demo's is 0) and their mean.

    python experiments/link_training/link_training.py [--demo demo_out] [--seeds 0,1]

Prints a table, writes benchmarks/results/link_training.json.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402

from colonmapper.colmap_covis import cluster_links_from_groundtruth, load_covis, read_cluster_links, write_pairs_csv  # noqa: E402  # noqa: E402
from colonmapper.conf import load_conf  # noqa: E402
from colonmapper.demo import demo_train_conf  # noqa: E402
from colonmapper.evaluation import evaluate  # noqa: E402
from colonmapper.linking import link  # noqa: E402
from colonmapper.mining import build_index, negative_mask  # noqa: E402
from colonmapper.models import (
    phantom_weights,  # noqa: E402
    read_checkpoint,  # noqa: E402
)
from colonmapper.train import train  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def links_folder(work: Path, covis: Path, links: list[tuple[int, int]]) -> Path:
    """A covis folder of its own (covis.npz copied) holding these links: what the trainer reads."""
    d = work / "exploration_00"
    d.mkdir(parents=True, exist_ok=True)
    shutil.copy(covis, d / "covis.npz")
    write_pairs_csv(d / "cluster_links.csv", links, ("cluster_a", "cluster_b"))
    return d / "covis.npz"


def admissible(covis_file: Path) -> np.ndarray:
    """(N, N) where a registered frame may be another's negative, as mining decides it from clusters and links."""
    index = build_index([str(covis_file)])
    rows = np.arange(len(index))
    return negative_mask(index, rows, rows, "same")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demo", default=str(ROOT / "demo_out"))
    ap.add_argument("--seeds", default="0,1", help="training seeds (the demo trains with 0)")
    args = ap.parse_args()
    seeds = [int(x) for x in args.seeds.split(",")]
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    demo = Path(args.demo).resolve()
    covis = demo / "covis" / "exploration_00" / "covis.npz"
    work = demo / "link_training"
    if not (demo / "train" / "best.pt").is_file():
        raise SystemExit(f"{demo / 'train' / 'best.pt'}: run `make demo` first")
    c = load_covis(covis)
    truth = set(cluster_links_from_groundtruth(c, c["sequence"]))
    model_conf = read_checkpoint(demo / "train" / "best.pt")["config"]
    conf = demo_train_conf(load_conf("demo", "train"))
    benches = [str(demo / "benchmarks" / "intra.json"), str(demo / "benchmarks" / "cross.json")]
    val = str(demo / "benchmarks" / "val.json")
    gt_file = links_folder(work / "groundtruth", covis, sorted(truth))
    gt_mask = admissible(gt_file)

    def auto_links(name: str, checkpoint: str) -> list[tuple[int, int]]:
        link([str(covis)], work / f"links_{name}", checkpoint=checkpoint, conf={}, device="cpu", overwrite=True)
        return read_cluster_links(work / f"links_{name}" / "exploration_00" / "cluster_links.csv")

    rows = []

    def run(name: str, links: list[tuple[int, int]]) -> str:
        """Train with these links under each seed; returns the first seed's best.pt (the demo's seed first)."""
        folder = links_folder(work / name, covis, links)
        mask = admissible(folder)
        got = set(links)
        row = {
            "links from": name,
            "links": len(got),
            "link precision": round(len(got & truth) / max(1, len(got)), 3) if got else None,
            "link recall": round(len(got & truth) / max(1, len(truth)), 3),
            "true negatives excluded (false links)": int((gt_mask & ~mask).sum()),
            "same place made negative (missed links)": int((~gt_mask & mask).sum()),
        }
        t0, maps, checkpoints = time.time(), {"intra": [], "cross": []}, []
        for seed in seeds:
            run_dir = work / f"train_{name}" if seed == 0 else work / f"train_{name}_seed{seed}"
            seed_conf = {**conf, "train": {**conf["train"], "seed": seed}}
            train(
                model_conf,
                [str(folder)],
                run_dir,
                conf=seed_conf,
                data={"val_benchmark": val},
                device="cpu",
                resume=True,
                calibrate=False,
            )
            res = evaluate(
                benches,
                work / f"eval_{name}_{seed}",
                {"checkpoints": [str(run_dir / "best.pt")], "baselines": [], "device": "cpu", "names": [name],
                 "overwrite": True},
            )  # fmt: skip
            for bench in maps:
                maps[bench].append(next(r["mAP"] for r in res if r["benchmark"] == bench))
            checkpoints.append(str(run_dir / "best.pt"))
        for bench, values in maps.items():
            row[f"mAP {bench} per seed"] = [round(v, 3) for v in values]
            row[f"mAP {bench}"] = round(float(np.mean(values)), 3)
        row["minutes"] = round((time.time() - t0) / 60, 1)
        rows.append(row)
        logging.info("%s", row)
        return checkpoints[0]

    run("ground truth", sorted(truth))
    first = run("auto (pretrained)", auto_links("pretrained", str(phantom_weights())))
    run("auto (self-trained)", auto_links("self", first))
    run("no links", [])
    report(
        "link_training",
        rows,
        {
            "true_links": len(truth),
            "clusters": int(len(np.unique(c["cluster"][c["cluster"] >= 0]))),
            "seeds": seeds,
        },
    )


if __name__ == "__main__":
    main()
