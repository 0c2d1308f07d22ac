"""CLI of ``colonmapper train`` (also under torchrun for DDP)."""

from __future__ import annotations

import json

from omegaconf import DictConfig, OmegaConf

from colonmapper.errors import ColonMapperError

from .trainer import train


def run(cfg: DictConfig) -> None:
    covis = [cfg.data.covis] if isinstance(cfg.data.covis, str) else list(cfg.data.covis)
    if not covis:
        raise ColonMapperError("train needs data.covis=[covis.npz,...]")
    conf = {"mining": OmegaConf.to_container(cfg.mining), "optim": OmegaConf.to_container(cfg.optim),
            "train": OmegaConf.to_container(cfg.train)}
    res = train(OmegaConf.to_container(cfg.model), covis, cfg.out, conf, cfg.data.val_benchmark, cfg.device,
                resume=bool(cfg.resume))
    print(json.dumps({"best_val_map": res["best_val_map"], "epochs": res["epochs"]}))
    print(f"wrote {cfg.out}/best.pt, last.pt, history.json, tb/")
