"""CLI of ``colonmapper phantom``."""

from __future__ import annotations

import json

from omegaconf import DictConfig, OmegaConf

from .generate import generate


def run(cfg: DictConfig) -> None:
    conf = OmegaConf.to_container(cfg, resolve=True)
    out = conf.pop("out")
    for k in ("device", "overwrite", "verbose", "seed"):
        conf.pop(k, None)
    summary = generate(conf, out, overwrite=bool(cfg.overwrite))
    print(json.dumps({k: summary[k] for k in ("frames", "seconds", "frames_per_second")}, indent=None))
    print(f"wrote {out}/summary.json")
