"""Aggregation heads and losses on one budget: GeM, NetVLAD, MixVPR, BoQ (triplet loss) and GeM with the
multi-similarity loss, each trained the same way from the shipped backbone, measured on the validation patients.

Every row starts from the shipped phantom backbone's convolutional weights with a new head (GeM's exponent
included), trains on the same pretraining-cohort patients (conf/pretrain.yaml's, two explorations each with their
cross-exploration positives) with the same mining, queries, steps, learning rate and seed (no validation while it
trains: its ``best.pt`` is the epoch of lowest training loss), and is scored by the
suite on the validation patients (``split=val``): retrieval intra / cross mAP, the top-1 / top-7 gap and how often
the true node scores best. Validation patients choose; none of these numbers is a test result. The first row is the
shipped backbone itself, untouched. ``--rows "gem lr 2e-5,gem frozen up to layer2"`` also runs the
fine-tuning variants (a lower learning rate, more frozen layers), written as ``--name heads_finetune``, and
``--rows "BN statistics only (no optimiser step),gem BN statistics fixed,gem lr 2e-5 BN statistics fixed" --name
heads_bn`` what BatchNorm statistics alone do (``model.bn_statistics=fixed`` keeps the start's).

    python experiments/heads/heads.py [--queries 300] [--epochs 2] [--input-size 160] [--rows gem,mixvpr] [--name heads]
"""

from __future__ import annotations

import argparse
import logging
import shlex
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402

from colonmapper.conf import load_conf, merge_conf  # noqa: E402
from colonmapper.mining import build_index  # noqa: E402
from colonmapper.models import load_descriptor, save_checkpoint  # noqa: E402
from colonmapper.suite import run_suite  # noqa: E402
from colonmapper.train import (  # noqa: E402
    ImageBank,  # noqa: E402
    covis_file,
    cross_covis_file,
    prepare_cohort,
    train,  # noqa: E402
)

# name -> (model overrides, training overrides)
ROWS = {
    "gem": ({"aggregation": "gem"}, {}),
    "netvlad": ({"aggregation": "netvlad", "num_clusters": 32}, {}),
    "mixvpr": ({"aggregation": "mixvpr"}, {}),
    "boq": ({"aggregation": "boq"}, {}),
    "gem + multi-similarity": ({"aggregation": "gem"}, {"train": {"loss": "multisimilarity"}}),
    # how to fine-tune without undoing the start (the rows above all move away from it)
    "gem lr 2e-5": ({"aggregation": "gem"}, {"optim": {"lr": 2.0e-5}}),
    "gem frozen up to layer2": ({"aggregation": "gem", "freeze": "layer2"}, {}),
    "gem BN statistics fixed": ({"aggregation": "gem", "bn_statistics": "fixed"}, {}),
    "gem lr 2e-5 BN statistics fixed": ({"aggregation": "gem", "bn_statistics": "fixed"}, {"optim": {"lr": 2.0e-5}}),
}
# the same images through the start in training mode, no optimiser step: what the BatchNorm statistics alone change
BN_DRIFT = "BN statistics only (no optimiser step)"
DEFAULT_ROWS = ("gem", "netvlad", "mixvpr", "boq", "gem + multi-similarity")


def suite_row(name: str, checkpoint: str, out: Path, input_size: int) -> dict:
    """Retrieval and the descriptor's diagnostics of one checkpoint on the validation patients."""
    s = run_suite({"checkpoints": [checkpoint], "names": [name], "baselines": [], "split": "val",
                   "input_size": input_size, "bootstrap": {"samples": 200}}, out, overwrite=True)  # fmt: skip
    p = s["models"][name]["pooled"]
    return {
        "row": name,
        "val mAP intra": p["retrieval"]["intra"]["mAP"],
        "val mAP cross": p["retrieval"]["cross"]["mAP"],
        "true node best": p["diagnostics"]["all"]["true_node_scores_best"],
        "top1-top7 gap": p["diagnostics"]["all"]["median_gap_top1_top7"],
    }


def bn_drift_row(covis: list[str], cross: list[str], size: list[int], args, out: Path) -> dict:
    """The shipped backbone after as many training-mode forward passes as the rows' steps (batches of 8 tuples of
    7 images, drawn from the same training images), with no optimiser step: only BatchNorm statistics move."""
    index = build_index(covis, 1, 30, cross)
    model = load_descriptor("phantom")
    model.input_size = tuple(size)
    bank = ImageBank(index, model.input_size)
    rng = np.random.default_rng(0)
    steps = args.epochs * -(-args.queries // 8)
    model.train()
    with torch.no_grad():
        for _ in range(steps):
            model(bank.get(rng.choice(len(index), (8, 7))).float() / 255)
    out.mkdir(parents=True, exist_ok=True)
    save_checkpoint(model.eval(), out / "bn.pt")
    return suite_row(BN_DRIFT, str(out / "bn.pt"), out / "suite", args.input_size)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--queries", type=int, default=300, help="training queries per epoch")
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--input-size", type=int, default=160)
    ap.add_argument("--patients", type=int, default=8, help="pretraining-cohort patients to train on")
    ap.add_argument("--rows", default=",".join(DEFAULT_ROWS), help="comma-separated names of ROWS")
    ap.add_argument("--name", default="heads", help="results/<name>.json")
    ap.add_argument("--cohort", default=".cache/pretrain_cohort")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    names = [n.strip() for n in args.rows.split(",")]
    unknown = [n for n in names if n not in ROWS and n != BN_DRIFT]
    if unknown:
        sys.exit(f"--rows: unknown {unknown}; expected names of {list(ROWS)}")
    pc = load_conf("pretrain")
    seeds = [int(pc["first_seed"]) + i for i in range(int(pc["patients"]) + 1)]
    dirs = prepare_cohort(Path(args.cohort) / "phantom", seeds, pc["phantom"], 2)[: 2 * args.patients]
    covis = [str(covis_file(d)) for d in dirs]
    cross = [str(cross_covis_file(d)) for d in dirs if not d.name.endswith("_00")]
    size = [args.input_size, args.input_size]
    recipe = merge_conf(
        pc["training"],
        {"mining": {"queries_per_epoch": args.queries, "remine_every": args.queries},
         "train": {"epochs": args.epochs, "patience": args.epochs}, "optim": {"warmup_steps": 20}},
    )  # fmt: skip
    rows, details = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        # the start itself, head and all, untouched: what the shipped backbone gives before any of these trainings
        rows.append(suite_row("shipped phantom backbone (no training)", "phantom", Path(tmp) / "ref", args.input_size))
        for name in names:
            if name == BN_DRIFT:
                rows.append(bn_drift_row(covis, cross, size, args, Path(tmp) / "bn"))
                continue
            m_over, t_over = ROWS[name]
            model = {"arch": "resnet18", "crop": "layer3", "input_size": size, "pretrained": "phantom", **m_over}
            run_dir = Path(tmp) / name.replace(" ", "_").replace("+", "")
            t0 = time.time()
            res = train(model, covis, run_dir, conf=merge_conf(recipe, t_over), device="auto", resume=False,
                        data={"cross_covis": cross}, calibrate=False)  # fmt: skip
            train_s = time.time() - t0
            row = suite_row(name, str(run_dir / "best.pt"), Path(tmp) / "suite" / run_dir.name, args.input_size)
            row.update(dim=load_descriptor(run_dir / "best.pt").dim, **{"final loss": res["history"][-1]["loss"]},
                       **{"train s": round(train_s)})  # fmt: skip
            rows.append(row)
            details[name] = {"model": model, "history": res["history"]}
            logging.info("%s: cross %.3f intra %.3f (%.0f s)", name, rows[-1]["val mAP cross"],
                         rows[-1]["val mAP intra"], train_s)  # fmt: skip
    report(
        args.name,
        rows,
        {
            "budget": {"queries_per_epoch": args.queries, "epochs": args.epochs, "input_size": size,
                       "patients": seeds[: args.patients], "start": "phantom (backbone only; every head new)"},
            "split": "val",
            "val_seeds": load_conf("suite")["cohort"]["val_seeds"],
            "recipe": recipe,
            "details": details,
            "command": shlex.join(["python", "experiments/heads/heads.py", *sys.argv[1:]]),
        },
    )  # fmt: skip


if __name__ == "__main__":
    main()
