"""Closing the loop: training on automatic cluster links instead of ground-truth ones, and one self-training round.

On the demo's patient (``make demo`` first): the demo trains on exploration_00's COLMAP clusters with the ground
truth standing in for the person who links them. Here the same training (the demo's settings, seed and
validation patient) runs three more times with links from `colonmapper link` (all parts, default threshold):

- ``auto (pretrained)``: links decided with the phantom-pretrained start, what a user has before any training;
- ``auto (self-trained)``: links decided with the model trained on those links, then trained again from the start;
- ``no links``: no cluster linked at all (every other cluster is a negative source), the floor.

Each row: link precision/recall against ground truth, the frame pairs the wrong links turned from admissible
negatives into excluded pairs (false links) and from excluded into admissible negatives although they show the same
place (missed links), and the held-out mAP (the demo's intra and cross benchmarks: exploration_01).

    python benchmarks/link_training.py [--demo demo_out]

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

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402

from colonmapper.colmap_covis import read_cluster_links, write_pairs_csv  # noqa: E402
from colonmapper.colmap_covis.covisibility import cluster_links_from_groundtruth, load_covis  # noqa: E402
from colonmapper.colmap_covis.link import link  # noqa: E402
from colonmapper.conf import load_conf  # noqa: E402
from colonmapper.demo import demo_train_conf  # noqa: E402
from colonmapper.evaluation.run import evaluate  # noqa: E402
from colonmapper.mining import build_index, negative_mask  # noqa: E402
from colonmapper.models import read_checkpoint  # noqa: E402
from colonmapper.models.networks import phantom_weights  # noqa: E402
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
    args = ap.parse_args()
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
        link([str(covis)], work / f"links_{name}", checkpoint, {}, "cpu", overwrite=True)
        return read_cluster_links(work / f"links_{name}" / "exploration_00" / "cluster_links.csv")

    rows = []

    def run(name: str, links: list[tuple[int, int]]) -> str:
        t0 = time.time()
        folder = links_folder(work / name, covis, links)
        mask = admissible(folder)
        run_dir = work / f"train_{name}"
        train(model_conf, [str(folder)], run_dir, conf, val, "cpu", resume=True, calibrate=False)
        res = evaluate(
            benches, [str(run_dir / "best.pt")], [], work / f"eval_{name}", "cpu", names=[name], overwrite=True
        )
        got = set(links)
        rows.append(
            {
                "links from": name,
                "links": len(got),
                "link precision": round(len(got & truth) / max(1, len(got)), 3) if got else None,
                "link recall": round(len(got & truth) / max(1, len(truth)), 3),
                "true negatives excluded (false links)": int((gt_mask & ~mask).sum()),
                "same place made negative (missed links)": int((~gt_mask & mask).sum()),
                "mAP intra": round(next(r["mAP"] for r in res if r["benchmark"] == "intra"), 3),
                "mAP cross": round(next(r["mAP"] for r in res if r["benchmark"] == "cross"), 3),
                "minutes": round((time.time() - t0) / 60, 1),
            }
        )
        logging.info("%s", rows[-1])
        return str(run_dir / "best.pt")

    run("ground truth", sorted(truth))
    first = run("auto (pretrained)", auto_links("pretrained", str(phantom_weights())))
    run("auto (self-trained)", auto_links("self", first))
    run("no links", [])
    report(
        "link_training",
        rows,
        {"true_links": len(truth), "clusters": int(len(np.unique(c["cluster"][c["cluster"] >= 0])))},
    )


if __name__ == "__main__":
    main()
