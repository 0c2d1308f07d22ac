"""``colonmapper map`` as a function of plain arguments: a checkpoint and a sequence (or a canonical map) in, the
map file, its figure and its statistics out (hloc's ``main(conf, paths) -> output``)."""

from __future__ import annotations

import logging
from importlib.resources import files
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from colonmapper.data import import_node_range_labels, load_frame_labels, open_sequence, resolve_mask
from colonmapper.errors import ColonMapperError
from colonmapper.models import describer_device, global_descriptors, open_describer
from colonmapper.outputs import prepare_output_dir, write_json_atomic
from colonmapper.schema import compose_conf
from colonmapper.thresholds import describe as describe_thresholds
from colonmapper.thresholds import resolve_thresholds

from .build import build_map, reextract
from .figures import map_figure
from .mapfile import load_map
from .matchers import build_matcher
from .nodes import MapperConfig

logger = logging.getLogger(__name__)


def matcher_defaults(name: str) -> dict:
    """The shipped ``conf/matcher/<name>.yaml``."""
    return OmegaConf.to_container(OmegaConf.load(files("colonmapper.conf") / "matcher" / f"{name}.yaml"))


def matcher_threshold(matcher_conf: dict, used: str) -> int:
    """``min_matches`` of the matcher that runs: the configured one, or, where ``name=auto`` fell back to
    another matcher, that matcher's shipped default (LoFTR's 100 would close every SIFT node)."""
    if matcher_conf.get("name") != used:
        return int(matcher_defaults(used)["min_matches"])
    return int(matcher_conf["min_matches"])


def mapper_config(mapping_conf: dict, matcher_conf: dict, matcher_name: str, thresholds: dict) -> MapperConfig:
    """The node rules of ``mapping_conf`` (conf/mapping/*.yaml) with their nulls resolved, for ``map`` and
    ``live`` alike: ``s_skip`` from the checkpoint's thresholds, ``min_matches`` from the matcher that runs."""
    params = dict(mapping_conf)
    if params.get("s_skip") is None:
        params["s_skip"] = thresholds["s_skip"]
    if params.get("min_matches") is None:
        params["min_matches"] = matcher_threshold(matcher_conf, matcher_name)
    return MapperConfig(**params)


def apply_node_labels(topomap, path: str, label_map: str | None = None) -> None:
    """Replace the majority labels by a node-range label file (the authors' ``labels_*.txt``); nodes it
    does not name become ``none``."""
    by_node = import_node_range_labels(path, topomap.num_nodes, label_map)
    topomap.node_labels = np.array([by_node.get(i, "none") for i in range(topomap.num_nodes)])


def map_canonical(canonical: str, out: str | Path, conf: dict | None = None) -> dict:
    """The nodes and images of an existing map, described by ``conf["checkpoint"]``; writes ``out/map.npz``.
    ``conf``: conf/map.yaml's keys, merged over it and checked as the command checks them."""
    c = compose_conf("map", {**(conf or {}), "canonical": str(canonical), "out": str(out)})
    overwrite = bool(c["overwrite"])
    out = prepare_output_dir(out, ["map.npz"], overwrite)
    m = reextract(load_map(canonical), open_describer(str(c["checkpoint"]), c["device"]))
    if c["node_labels"]:
        apply_node_labels(m, c["node_labels"], c["label_map"])
    m.save(out / "map.npz", overwrite=overwrite)
    return {"map": out / "map.npz", "nodes": m.num_nodes}


def map_sequence(sequence: str, out: str | Path, conf: dict | None = None) -> dict:
    """Build a map of ``sequence``; writes ``map.npz``, ``map.png``, ``map_stats.json`` and ``descriptors.npz``
    under ``out`` and returns their paths, the statistics and the thresholds used. ``conf``: conf/map.yaml's keys
    (``checkpoint``, ``frames``, ``matcher``, ``mapping``, ``labels``, ...), merged over it and checked as the
    command checks them."""
    c = compose_conf("map", {**(conf or {}), "sequence": str(sequence), "out": str(out)})
    checkpoint, format, frames, mask, device = str(c["checkpoint"]), c["format"], c["frames"], c["mask"], c["device"]
    labels, label_map, node_labels, thresholds = c["labels"], c["label_map"], c["node_labels"], str(c["thresholds"])
    matcher_conf, mapping_conf, overwrite = c["matcher"], c["mapping"], bool(c["overwrite"])
    out = prepare_output_dir(out, ["map.npz", "map.png", "map_stats.json"], overwrite)  # every file it writes
    model = open_describer(checkpoint, device)  # a checkpoint (torch) or an ONNX export (no torch)
    full = open_sequence(sequence, format=format)
    seq = full.subset(frames) if frames else full
    min_images = int(mapping_conf["min_images"])
    if len(seq) < min_images:  # before any frame is described
        raise ColonMapperError(
            f"{sequence}: {len(seq)} frame(s){' selected' if frames else ''}; a node needs at least "
            f"mapping.min_images={min_images}"
        )
    # labels before any work: a file naming frames the sequence lacks is refused before describing it
    frame_labels = (
        load_frame_labels(labels, full.frame_ids, c["labels_frames"], label_map) if labels else (seq.labels() or {})
    )
    matcher = build_matcher(matcher_conf, resolve_mask(mask, seq), device=describer_device(model))
    th = resolve_thresholds(model.thresholds, model.config["aggregation"], thresholds)
    logger.info("%s", describe_thresholds(th))
    config = mapper_config(mapping_conf, matcher_conf, matcher.name, th)
    _, desc = global_descriptors(model, seq, store=out / "descriptors.npz")
    m, stats = build_map(seq, desc, matcher, config, model.fingerprint, frame_labels)
    if node_labels:
        apply_node_labels(m, node_labels, label_map)
        stats["regions"] = sorted(set(m.node_labels.tolist()))
        stats["node_labels"] = str(node_labels)
    # map.npz last: it is what a rerun checks, so a failure before it (a full disk) leaves nothing that refuses one
    map_figure(m, out / "map.png", sequence=full)
    stats = {**stats, "matcher": matcher.name, "s_skip": config.s_skip, "thresholds": th["source"]}
    write_json_atomic(out / "map_stats.json", stats)
    m.save(out / "map.npz", overwrite=overwrite)
    return {"map": out / "map.npz", "figure": out / "map.png", "stats": stats, "thresholds": th}
