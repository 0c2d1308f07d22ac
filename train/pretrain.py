"""A phantom-pretrained backbone: the stand-in for ImageNet weights where none can be downloaded.

Renders a cohort of synthetic patients (one exploration each, patients never used elsewhere), takes the
phantom's ground-truth covisibility as positives, and trains the descriptor from random weights with the
from-scratch recipe (augmentation, warm-up and cosine decay); the last patient is held out for validation.
``model.pretrained=OUT/train/best.pt`` then starts any training from its backbone.

    colonmapper pretrain out=pretrained patients=16
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from colonmapper.colmap_covis import groundtruth_covis, groundtruth_cross_covis, save_covis, save_cross_covis
from colonmapper.conf import load_conf, merge_conf
from colonmapper.errors import ColonMapperError
from colonmapper.evaluation import build_groundtruth_benchmark, merge_benchmarks, save_benchmark
from colonmapper.phantom import generate_cohort

from .trainer import train

logger = logging.getLogger(__name__)


RECIPE_AUGMENT = load_conf("augment/colonoscopy")  # the recipe's augmentation

_training = load_conf("pretrain", "training")
# conf/pretrain.yaml without what only the CLI has (out, resume); its training.augment composes RECIPE_AUGMENT, its
# training.mining and training.optim their groups (mining/easy, optim/adam) under the recipe's keys, as the CLI does
default_conf = {
    **{k: v for k, v in load_conf("pretrain").items() if k not in ("out", "resume")},
    "training": {
        **_training,
        "augment": RECIPE_AUGMENT,
        "mining": merge_conf(load_conf("mining/easy"), _training["mining"]),
        "optim": merge_conf(load_conf("optim/adam"), _training["optim"]),
    },
    # its model section composes conf/model/r18_gem.yaml, as the CLI does: every model option has its default
    "model": merge_conf(load_conf("model/r18_gem"), load_conf("pretrain", "model")),
}


def prepare_cohort(out: str | Path, seeds: list[int], phantom_conf: dict, explorations: int = 1) -> list[Path]:
    """Render the patients (reused when present) and write ground-truth covisibility next to them; returns
    the exploration folders."""
    dirs = generate_cohort(phantom_conf, Path(out), seeds, explorations)
    for d in dirs:
        cov = d.parent / "covis" / d.name / "covis.npz"
        if not cov.is_file():
            save_covis(cov, groundtruth_covis(d), str(d), "groundtruth")
        first = d.parent / "exploration_00"
        if d != first and not cross_covis_file(d).is_file():  # pairs with the patient's first exploration
            save_cross_covis(cross_covis_file(d), groundtruth_cross_covis(first, d), "groundtruth")
    return dirs


def cross_covis_file(exploration: Path) -> Path:
    """Ground-truth pairs between a patient's first exploration and this one (written by :func:`prepare_cohort`)."""
    return exploration.parent / "covis" / f"cross_00_{exploration.name[-2:]}.npz"


def covis_file(exploration: Path) -> Path:
    """Where :func:`prepare_cohort` writes an exploration's ground-truth covisibility."""
    return exploration.parent / "covis" / exploration.name / "covis.npz"


def held_out_benchmark(name: str, exploration: Path, frames_per_phase: int, step: int = 5) -> dict:
    """Withdrawal queries (1 in ``step``) against entry images (1 in 2) of one exploration: intra-sequence retrieval."""
    n = frames_per_phase
    return build_groundtruth_benchmark(
        name, exploration, np.arange(n, 2 * n, step), exploration, np.arange(0, n, 2), overlap=0.5, min_frame_gap=20
    )


def pretrain(
    conf: dict | None,
    out: str | Path,
    *,
    device: str = "auto",
    resume: bool = True,
    monitor: dict[str, str] | None = None,
) -> Path:
    """Render the cohort, train, and return the path of the best checkpoint (``out/train/best.pt``);
    ``monitor`` as in :func:`colonmapper.train.train` (held-out curves).

    With ``explorations: 2`` each patient has two explorations and the ground-truth pairs between them are positives
    too (``cross_covis``): the appearance change between explorations that a cross-exploration query meets."""
    conf = merge_conf(default_conf, conf)
    out = Path(out)
    n_expl = int(conf.get("explorations", 1))
    if n_expl not in (1, 2):
        raise ColonMapperError(f"explorations={n_expl}: expected 1 or 2")
    first = int(conf["first_seed_v2"] if int(conf["phantom"]["version"]) == 2 else conf["first_seed"])
    seeds = [first + i for i in range(int(conf["patients"]) + 1)]
    dirs = prepare_cohort(out / "phantom", seeds, conf["phantom"], n_expl)
    train_dirs, val_dirs = dirs[:-n_expl], dirs[-n_expl:]
    n = int(conf["phantom"]["frames_per_phase"])
    val = held_out_benchmark("val", val_dirs[0], n, step=int(conf.get("val_step", 5)))
    if n_expl == 2:  # the validation patient's other exploration against its first: what cross mAP measures
        wd = np.arange(n, 2 * n)
        step = int(conf.get("val_step", 5))
        cross = build_groundtruth_benchmark("val_cross", val_dirs[1], wd[::step], val_dirs[0], wd[::2], overlap=0.5)
        val = merge_benchmarks("val", [val, cross])
    val_path = save_benchmark(out / "val.json", val)
    logger.info(
        "pretraining on %d phantom patients (seeds %d..%d, %d exploration(s) each), validating on patient %d",
        len(train_dirs) // n_expl,
        seeds[0],
        seeds[-2],
        n_expl,
        seeds[-1],
    )
    train(
        dict(conf["model"]),
        [str(covis_file(d)) for d in train_dirs],
        out / "train",
        conf=conf["training"],
        data={
            "val_benchmark": str(val_path),
            "monitor": monitor,
            "cross_covis": [str(cross_covis_file(d)) for d in train_dirs if not d.name.endswith("_00")] or None,
        },
        device=device,
        resume=resume,
    )
    return out / "train" / "best.pt"
