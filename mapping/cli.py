"""CLI of ``colonmapper map``: parses the config and calls :mod:`colonmapper.mapping.step`."""

from __future__ import annotations

import json

from omegaconf import DictConfig, OmegaConf

from colonmapper.errors import ColonMapperError
from colonmapper.thresholds import describe as describe_thresholds

from .step import map_canonical, map_sequence


def run(cfg: DictConfig) -> None:
    if cfg.get("canonical"):
        r = map_canonical(
            cfg.checkpoint,
            cfg.canonical,
            cfg.out,
            cfg.get("node_labels"),
            cfg.label_map,
            cfg.device,
            bool(cfg.overwrite),
        )
        print(f"wrote {r['map']} (canonical map of {cfg.canonical}, {r['nodes']} nodes)")
        return
    if not cfg.sequence:
        raise ColonMapperError("map needs sequence=DIR (a sequence to map) or canonical=MAP.npz (a map to re-describe)")
    r = map_sequence(
        cfg.checkpoint,
        cfg.sequence,
        cfg.out,
        OmegaConf.to_container(cfg.matcher),
        OmegaConf.to_container(cfg.mapping),
        cfg.format,
        cfg.frames,
        cfg.mask,
        cfg.labels,
        cfg.labels_frames,
        cfg.label_map,
        cfg.get("node_labels"),
        str(cfg.thresholds),
        cfg.device,
        bool(cfg.overwrite),
    )
    print(describe_thresholds(r["thresholds"]))
    print(json.dumps({k: v for k, v in r["stats"].items() if k not in ("matcher", "s_skip", "thresholds")}))
    print(f"wrote {r['map']} and {r['figure']}")
