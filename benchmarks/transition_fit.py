"""The filter's transition (m, alpha) fitted on a checkpoint's training data (``filter.transition=fitted``).

Calibrates a copy of the checkpoint on the phantom pretraining cohort it was trained on (conf/pretrain.yaml's
patients, rendered into ``--cohort`` when missing): each training exploration walked as a localization would walk
it (a query every 5 images against the exploration's own pseudo-nodes of 12 images, its own passage masked), and
the grid pair whose rank-likelihood filter puts the most posterior mass on the covisible nodes. The table is the
whole grid (mean log posterior of the true nodes, higher is better).

    python benchmarks/transition_fit.py [--checkpoint phantom] [--cohort .cache/pretrain_cohort]
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402

from colonmapper.conf import load_conf  # noqa: E402
from colonmapper.models import resolve_checkpoint  # noqa: E402
from colonmapper.train import (  # noqa: E402
    calibrate,  # noqa: E402
    covis_file,
    prepare_cohort,
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="phantom")
    ap.add_argument("--cohort", default=".cache/pretrain_cohort")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    pc = load_conf("pretrain")
    seeds = [int(pc["first_seed"]) + i for i in range(int(pc["patients"]) + 1)]
    dirs = prepare_cohort(Path(args.cohort) / "phantom", seeds, pc["phantom"], int(pc["explorations"]))
    train_dirs = dirs[: -int(pc["explorations"])]  # the last patient validated the pretraining: not fitted on
    with tempfile.TemporaryDirectory() as tmp:
        ck = Path(tmp) / "model.pt"
        shutil.copy(resolve_checkpoint(args.checkpoint), ck)
        th = calibrate(ck, [str(covis_file(d)) for d in train_dirs], device="auto", overwrite=True, out_dir=tmp)
    fit = th["transition"]
    paper = load_conf("filter/default")
    rows = [
        {**g, "chosen": "yes" if (g["m"], g["alpha"]) == (fit["m"], fit["alpha"]) else "",
         "paper": "yes" if (g["m"], g["alpha"]) == (paper["m"], paper["alpha"]) else ""}
        for g in fit["grid"]
    ]  # fmt: skip
    report(
        "transition_fit",
        rows,
        {
            "checkpoint": args.checkpoint,
            "fitted": {k: v for k, v in fit.items() if k != "grid"},
            "paper": {"m": paper["m"], "alpha": paper["alpha"]},
            "trained_on_phantom_seeds": seeds[:-1],
            "command": " ".join(["python benchmarks/transition_fit.py", *sys.argv[1:]]),
        },
    )
    print(f"fitted m {fit['m']}, alpha {fit['alpha']} (paper: m {paper['m']}, alpha {paper['alpha']})")


if __name__ == "__main__":
    main()
