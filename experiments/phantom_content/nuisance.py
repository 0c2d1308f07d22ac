"""How far a photometric change moves a descriptor, against how far the camera's own motion moves it.

Between two explorations of a patient the phantom changes tint, gain, light and vessel visibility; a real colon
changes white balance and light between sessions. A descriptor that moves more under such a change than between
two frames of the same place cannot match the place across explorations. For each model, on every 8th frame of
the validation patients' first exploration: the mean cosine distance (1 - d . d') between a frame's descriptor and
that of the same frame changed by each nuisance, beside the distance between frames 8 apart (the same stretch of
colon, a little later) and between any two frames of the exploration (the scale of "another place").

    python experiments/phantom_content/nuisance.py [--checkpoints phantom,untrained] [--input-size 160]
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402

from colonmapper.data import open_sequence  # noqa: E402
from colonmapper.evaluation import untrained_model  # noqa: E402
from colonmapper.models import global_descriptors, open_describer, resolve_checkpoint  # noqa: E402
from colonmapper.suite import default_conf, prepare_cohort  # noqa: E402

STEP = 8  # frames between a frame and its "a little later" neighbour


def nuisances(rng: np.random.Generator, n: int) -> dict[str, object]:
    """name -> function of a float image batch (N, H, W, 3) in [0, 1]; tint draws are fixed per image."""
    tints = rng.uniform(0.9, 1.1, (n, 1, 1, 3)).astype(np.float32)  # the phantom's range between explorations
    return {
        "tint +-10 % per channel": lambda x: x * tints,
        "gain x0.85": lambda x: x * 0.85,
        "gain x1.15": lambda x: x * 1.15,
        "gamma 1.2": lambda x: x**1.2,
        "blur sigma 1 px": lambda x: np.stack([cv2.GaussianBlur(i, (0, 0), 1.0) for i in x]),
    }


def frames_of(patient, step: int = STEP) -> np.ndarray:
    seq = open_sequence(patient.exploration(0))
    ids = np.asarray(seq.frame_ids)[::step]
    return np.stack([seq.read(int(f)) for f in ids]).astype(np.float32) / 255.0


def open_model(name: str, input_size: int):
    model = untrained_model(str(resolve_checkpoint("phantom")), "cpu")[0] if name == "untrained" else None
    model = model or open_describer(name, "cpu")
    model.input_size = (input_size, input_size)
    return model


def measure(model, images: np.ndarray, changes: dict) -> dict[str, float]:
    base = global_descriptors(model, images)
    sims = base @ base.T
    off = sims[~np.eye(len(base), dtype=bool)]
    row = {
        "frames 8 apart": float(np.mean(1 - np.sum(base[1:] * base[:-1], 1))),
        "any two frames (median)": float(np.median(1 - off)),
    }
    for name, change in changes.items():
        moved = global_descriptors(model, np.clip(change(images), 0, 1).astype(np.float32))
        row[name] = float(np.mean(1 - np.sum(moved * base, 1)))
    return row


def model_arguments(description: str, name: str) -> argparse.Namespace:
    """The options of a benchmark that measures several models at one input: --checkpoints, --names, --input-size,
    --name (its results file), --split (validation or test patients of the suite cohort)."""
    ap = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoints", default="phantom,untrained", help="comma-separated: .pt files, phantom, untrained")
    ap.add_argument("--names", default=None, help="comma-separated display names")
    ap.add_argument("--input-size", type=int, default=160, help="square network input")
    ap.add_argument("--name", default=name, help="results/<name>.json")
    ap.add_argument("--split", default="val", choices=("val", "test"), help="the suite cohort's patients measured")
    args = ap.parse_args()
    if (args.names and len(args.names.split(",")) != len(args.checkpoints.split(","))) or args.input_size < 32:
        ap.error("--names needs one name per checkpoint; --input-size >= 32")
    return args


def main() -> None:
    args = model_arguments(__doc__, "nuisance")
    checkpoints = args.checkpoints.split(",")
    names = args.names.split(",") if args.names else checkpoints
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    patients = prepare_cohort({**default_conf, "split": args.split})  # the split's patients
    images = [frames_of(p) for p in patients]
    changes = [nuisances(np.random.default_rng(p.seed), len(x)) for p, x in zip(patients, images)]
    rows = []
    for ck, name in zip(checkpoints, names):
        model = open_model(ck, args.input_size)
        per_patient = [measure(model, x, c) for x, c in zip(images, changes)]
        row = {"model": name, **{k: float(np.mean([r[k] for r in per_patient])) for k in per_patient[0]}}
        row["tint / frames 8 apart"] = row["tint +-10 % per channel"] / row["frames 8 apart"]
        rows.append(row)
    report(
        args.name,
        rows,
        {
            "patients": [p.seed for p in patients],
            "frames_per_patient": [len(x) for x in images],
            "input_size": args.input_size,
            "metric": "mean cosine distance 1 - d . d' (descriptors L2-normalised)",
            "command": " ".join(["python experiments/phantom_content/nuisance.py", *sys.argv[1:]]),
        },
    )


if __name__ == "__main__":
    main()
