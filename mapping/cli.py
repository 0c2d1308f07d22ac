"""CLI of ``colonmapper map``: the composed config passed through to the step (``convert``, which needs torch, is
mapping/convert.py; ``link``, ``covis suggest`` and ``label`` are linking/cli.py)."""

from __future__ import annotations

import json

from omegaconf import DictConfig, OmegaConf

from colonmapper.errors import ColonMapperError
from colonmapper.thresholds import describe as describe_thresholds

from .step import map_canonical, map_sequence


def run(cfg: DictConfig) -> None:
    conf = OmegaConf.to_container(cfg, resolve=True)
    if cfg.get("canonical"):
        r = map_canonical(cfg.canonical, cfg.out, conf)
        print(f"wrote {r['map']} (canonical map of {cfg.canonical}, {r['nodes']} nodes)")
        return
    if not cfg.sequence:
        raise ColonMapperError("map needs sequence=DIR (a sequence to map) or canonical=MAP.npz (a map to re-describe)")
    r = map_sequence(cfg.sequence, cfg.out, conf)
    print(describe_thresholds(r["thresholds"]))
    print(json.dumps({k: v for k, v in r["stats"].items() if k not in ("matcher", "s_skip", "thresholds")}))
    print(f"wrote {r['map']} and {r['figure']}")
