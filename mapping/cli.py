"""CLI of ``colonmapper map``."""

from __future__ import annotations

import json
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

import numpy as np

from colonmapper.data import import_node_range_labels, load_frame_labels, open_sequence, resolve_mask
from colonmapper.thresholds import describe as describe_thresholds
from colonmapper.thresholds import resolve_thresholds
from colonmapper.utils import check_output, write_json_atomic

from .build import build_map, reextract
from .nodes import MapperConfig
from .figures import map_figure
from .mapfile import load_map
from .matchers import build_matcher


def _matcher_defaults(name: str) -> dict:
    """The shipped ``conf/matcher/<name>.yaml``."""
    from importlib.resources import files

    return OmegaConf.to_container(OmegaConf.load(files("colonmapper.conf") / "matcher" / f"{name}.yaml"))


def matcher_threshold(matcher_conf: dict, used: str) -> int:
    """``min_matches`` of the matcher that runs: the configured one, or, where ``name=auto`` fell back to
    another matcher, that matcher's shipped default (LoFTR's 100 would close every SIFT node)."""
    if matcher_conf.get("name") != used:
        return int(_matcher_defaults(used)["min_matches"])
    return int(matcher_conf["min_matches"])


def apply_node_labels(topomap, path: str, label_map: str | None = None) -> None:
    """Replace the majority labels by a node-range label file (the authors' ``labels_*.txt``); nodes it
    does not name become ``none``."""
    by_node = import_node_range_labels(path, topomap.num_nodes, label_map)
    topomap.node_labels = np.array([by_node.get(i, "none") for i in range(topomap.num_nodes)])


def run(cfg: DictConfig) -> None:
    from colonmapper.models import cached_descriptors, load_descriptor

    out = Path(cfg.out)
    check_output(out / "map.npz", bool(cfg.overwrite))
    model = load_descriptor(cfg.checkpoint, device=cfg.device)
    if cfg.get("canonical"):
        m = reextract(load_map(cfg.canonical), model)
        if cfg.get("node_labels"):
            apply_node_labels(m, cfg.node_labels, cfg.label_map)
        m.save(out / "map.npz", overwrite=bool(cfg.overwrite))
        print(f"wrote {out / 'map.npz'} (canonical map of {cfg.canonical}, {m.num_nodes} nodes)")
        return
    seq = open_sequence(cfg.sequence, format=cfg.format, frames=cfg.frames)
    mask = resolve_mask(cfg.mask, seq)
    matcher = build_matcher(OmegaConf.to_container(cfg.matcher), mask, device=str(model.mean.device))
    params = OmegaConf.to_container(cfg.mapping)
    th = resolve_thresholds(model.thresholds, model.config["aggregation"], str(cfg.thresholds))
    print(describe_thresholds(th))
    if params.get("s_skip") is None:
        params["s_skip"] = th["s_skip"]
    if params.get("min_matches") is None:
        params["min_matches"] = matcher_threshold(OmegaConf.to_container(cfg.matcher), matcher.name)
    ids, desc = cached_descriptors(model, seq, out / "descriptors.npz")
    labels = (
        load_frame_labels(cfg.labels, None, cfg.labels_frames, cfg.label_map) if cfg.labels else (seq.labels() or {})
    )
    m, stats = build_map(seq, desc, matcher, MapperConfig(**params), model.fingerprint, labels)
    if cfg.get("node_labels"):
        apply_node_labels(m, cfg.node_labels, cfg.label_map)
        stats["regions"] = sorted(set(m.node_labels.tolist()))
        stats["node_labels"] = str(cfg.node_labels)
    m.save(out / "map.npz", overwrite=bool(cfg.overwrite))
    map_figure(m, out / "map.png")
    write_json_atomic(
        out / "map_stats.json",
        {**stats, "matcher": matcher.name, "s_skip": params["s_skip"], "thresholds": th["source"]},
    )
    print(json.dumps(stats))
    print(f"wrote {out / 'map.npz'} and {out / 'map.png'}")
