"""CLI of ``colonmapper train`` (also under torchrun for DDP)."""

from __future__ import annotations

import json

from omegaconf import DictConfig, OmegaConf

from colonmapper.errors import ColonMapperError

from .pretrain import pretrain
from .trainer import train


def run(cfg: DictConfig) -> None:
    covis = [cfg.data.covis] if isinstance(cfg.data.covis, str) else list(cfg.data.covis)
    if not covis:
        raise ColonMapperError("train needs data.covis=[covis.npz,...]")
    conf = {"mining": OmegaConf.to_container(cfg.mining), "optim": OmegaConf.to_container(cfg.optim),
            "train": OmegaConf.to_container(cfg.train), "augment": OmegaConf.to_container(cfg.augment)}
    monitor = OmegaConf.to_container(cfg.data.monitor) if cfg.data.get("monitor") else None
    res = train(OmegaConf.to_container(cfg.model), covis, cfg.out, conf, cfg.data.val_benchmark, cfg.device,
                resume="force" if str(cfg.resume) == "force" else bool(cfg.resume), monitor=monitor)
    print(json.dumps({"best_val_map": res["best_val_map"], "epochs": res["epochs"]}))
    print(f"wrote {cfg.out}/best.pt, last.pt, history.json, tb/")


def run_pretrain(cfg: DictConfig) -> None:
    conf = {k: OmegaConf.to_container(cfg[k]) if isinstance(cfg[k], DictConfig) else cfg[k]
            for k in ("patients", "first_seed", "phantom", "model", "training")}
    best = pretrain(conf, cfg.out, cfg.device, resume=bool(cfg.resume))
    print(f"wrote {best}: start a training from it with model.pretrained={best}")
