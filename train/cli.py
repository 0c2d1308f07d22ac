"""CLI of ``colonmapper train`` (also under torchrun for DDP)."""

from __future__ import annotations

import json
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from colonmapper.errors import ColonMapperError

from .calibrate import calibrate
from .pretrain import pretrain
from .trainer import train


def _paths(value) -> list[str]:
    """A path option given as one path or as a list (``x.npz`` or ``[a.npz,b.npz]``; null: none)."""
    return [value] if isinstance(value, str) else list(value or [])


def run(cfg: DictConfig) -> None:
    covis = _paths(cfg.data.covis)
    if not covis:
        raise ColonMapperError("train needs data.covis=[covis.npz,...]")
    conf = {
        "mining": OmegaConf.to_container(cfg.mining),
        "optim": OmegaConf.to_container(cfg.optim),
        "train": OmegaConf.to_container(cfg.train),
        "augment": OmegaConf.to_container(cfg.augment),
    }
    monitor = OmegaConf.to_container(cfg.data.monitor) if cfg.data.get("monitor") else None
    cross = _paths(cfg.data.cross_covis)
    res = train(
        OmegaConf.to_container(cfg.model),
        covis,
        cfg.out,
        conf=conf,
        data={"val_benchmark": cfg.data.val_benchmark, "monitor": monitor, "cross_covis": cross or None},
        device=cfg.device,
        resume="force" if str(cfg.resume) == "force" else bool(cfg.resume),
        calibrate=bool(cfg.calibrate),
    )
    print(json.dumps({"best_val_map": res["best_val_map"], "chosen_by": res["chosen_by"], "epochs": res["epochs"]}))
    print(
        f"wrote {cfg.out}/best.pt, last.pt, history.json, tb/"
        + (", calibration.json, calibration.png" if cfg.calibrate else "")
    )


def run_calibrate(cfg: DictConfig) -> None:
    covis = _paths(cfg.covis)
    if not covis:
        raise ColonMapperError("calibrate needs covis=[covis.npz,...]: the data the checkpoint trained on")
    th = calibrate(
        cfg.checkpoint,
        covis,
        conf=OmegaConf.to_container(cfg.calibration),
        out_dir=cfg.out,
        device=cfg.device,
        overwrite=bool(cfg.overwrite),
    )
    s = th["stats"]
    print(
        f"{s['positives']} positive / {s['negatives']} negative node scores (medians {s['positive_median']:.3f} / "
        f"{s['negative_median']:.3f}, Youden J {s['youden_j']:.3f})"
    )
    print(
        f"s_skip {th['s_skip']:.3f}  si_threshold {th['si_threshold']:.3f}  score_threshold "
        f"{th['score_threshold']:.3f}  low_score {th['low_score']:.3f}  likelihood: isotonic"
    )
    out = cfg.out or str(Path(cfg.checkpoint).parent)
    print(f"wrote the thresholds into {cfg.checkpoint}; {out}/calibration.json, calibration.png")


def run_pretrain(cfg: DictConfig) -> None:
    conf = {
        k: OmegaConf.to_container(cfg[k]) if isinstance(cfg[k], DictConfig) else cfg[k]
        for k in ("patients", "first_seed", "first_seed_v2", "explorations", "val_step", "phantom", "model", "training")
    }
    best = pretrain(conf, cfg.out, device=cfg.device, resume=bool(cfg.resume))
    print(f"wrote {best}: start a training from it with model.pretrained={best}")
