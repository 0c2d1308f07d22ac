"""``colonmapper localize`` as a function of plain arguments: a map, a checkpoint (or a descriptor store) and a
query sequence in; ``summary.json``, ``frames.csv``, ``table.md`` and the figures out."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from colonmapper.data import load_frame_labels, open_sequence
from colonmapper.errors import ColonMapperError
from colonmapper.hloc import image_name, write_pairs
from colonmapper.index import index_conf
from colonmapper.mapping import load_map
from colonmapper.models import global_descriptors, load_store, open_describer, store_fingerprint
from colonmapper.outputs import prepare_output_dir
from colonmapper.schema import compose_conf
from colonmapper.thresholds import filter_params, resolve_thresholds
from colonmapper.thresholds import summary as threshold_summary

from .bayes import FILTER_DEFAULTS, initial_belief
from .run import evaluate_localization, localize_descriptors, write_outputs

logger = logging.getLogger(__name__)

LOCALIZE_OUTPUTS = ["summary.json", "frames.csv", "table.md", "trace.npz", "pr.png", "probability.png"]


def write_localize_pairs(path: Path, topomap, seq, ids: np.ndarray, query_desc: np.ndarray, k: int) -> Path:
    """``query map_image`` lines: each query's ``k`` most similar map images (names relative to each sequence's
    root; map images without a recorded path are ``frame_<id>``)."""
    sims = query_desc @ topomap.image_desc.T
    top = np.argsort(-sims, axis=1, kind="stable")[:, : min(k, sims.shape[1])]
    paths = topomap.image_paths or [""] * len(topomap.image_frames)
    map_names = [p or f"frame_{int(f)}" for p, f in zip(paths, topomap.image_frames)]
    return write_pairs(path, [(image_name(seq, f), map_names[j]) for f, row in zip(ids, top) for j in row])


def query_descriptors(model, descriptors: str | None, seq, store: Path) -> tuple[np.ndarray, np.ndarray]:
    """The query frames' ids and descriptors: described by ``model`` (cached in ``store``), or read from the
    descriptor store ``descriptors``, which must hold every frame."""
    if model is not None:
        return global_descriptors(model, seq, store=store)
    ids_all, d_all = load_store(descriptors)
    pos = {int(f): i for i, f in enumerate(ids_all)}
    missing = [int(f) for f in seq.frame_ids if int(f) not in pos]
    if missing:
        raise ColonMapperError(f"{descriptors}: no descriptor for frame {missing[0]}")
    ids = seq.frame_ids
    return ids, d_all[[pos[int(f)] for f in ids]]


def localization_rules(result: dict, params: dict, si: float, si_reject: str, filter_conf: dict | None) -> dict:
    """The rules a localization ran under, as its summary records them."""
    return {
        "index": result["index"],
        "decision": params["decision"],
        "initial": params["initial"],
        "si_reject": si_reject,
        "si_threshold": si,
        "p_sum_threshold": params["p_sum_threshold"],
        "likelihood": params.get("likelihood", FILTER_DEFAULTS["likelihood"]),
        "tau": params.get("tau"),
        "transition": {
            "m": params.get("m", FILTER_DEFAULTS["m"]),
            "alpha": params.get("alpha", FILTER_DEFAULTS["alpha"]),
            "source": (filter_conf or {}).get("transition", FILTER_DEFAULTS["transition"]),
        },  # fmt: skip
    }


def localize(map_path: str, sequence: str, out: str | Path, conf: dict | None = None) -> dict:
    """Localize ``sequence`` in the map with SI, SI+R, Bayes and Bayes+R; returns the summary (also written).

    ``conf``: conf/localize.yaml's keys (``checkpoint`` or ``descriptors``, ``frames``, ``reject``, ``labels``,
    ``filter``, ``index``, ...), merged over it and checked as the command checks them. ``hloc_pairs=k`` also writes
    ``pairs-localize.txt``: each query's k most similar map images, in hloc's format, for a matcher to verify."""
    c = compose_conf("localize", {**(conf or {}), "map": str(map_path), "sequence": str(sequence), "out": str(out)})
    checkpoint, descriptors, aggregation = c["checkpoint"], c["descriptors"], str(c["aggregation"])
    format, frames, reject, labels = c["format"], c["frames"], c["reject"], c["labels"]
    si_threshold, si_reject, thresholds = c["si_threshold"], str(c["si_reject"]), str(c["thresholds"])
    filter_conf, device, overwrite = c["filter"], c["device"], bool(c["overwrite"])
    hloc_pairs, public_grid = int(c["hloc_pairs"] or 0), bool(c["pr_public_grid"])
    index = index_conf(c["index"])  # checked before any work

    # every file it writes is checked, not only the last (descriptor stores are caches, checked by their content)
    out = prepare_output_dir(out, LOCALIZE_OUTPUTS + (["pairs-localize.txt"] if hloc_pairs > 0 else []), overwrite)
    if checkpoint:
        model = open_describer(checkpoint, device)  # a checkpoint (torch) or an ONNX export (no torch)
        fp, agg = model.fingerprint, model.config["aggregation"]
    elif descriptors:
        model, agg = None, aggregation
        fp = store_fingerprint(descriptors)  # a descriptor store must come from the model that built the map
    else:
        raise ColonMapperError("localize needs checkpoint=... or descriptors=... (a descriptor store)")
    topomap = load_map(map_path, fingerprint=fp if model is not None else None)
    if model is None and topomap.fingerprint != fp:
        raise ColonMapperError(
            f"{descriptors}: descriptors of model {fp}, but {map_path} was built with model {topomap.fingerprint};"
            f" extract the store with the map's checkpoint"
        )
    full = open_sequence(sequence, format=format)
    seq = full.subset(frames) if frames else full
    # labels before any work: a file naming frames the sequence lacks is refused before describing it
    frame_labels = (
        load_frame_labels(labels, full.frame_ids, c["labels_frames"], c["label_map"])
        if labels
        else (seq.labels() or {})
    )
    # the filter's options before any frame is described: a fit the checkpoint lacks, a start node the map lacks
    th = resolve_thresholds(getattr(model, "thresholds", None), agg, thresholds)
    try:
        params = filter_params(th, filter_conf)
    except ColonMapperError as e:
        raise ColonMapperError(f"{checkpoint or descriptors}: {e}") from None
    try:
        initial_belief(topomap.num_nodes, params.get("initial", FILTER_DEFAULTS["initial"]))
    except ColonMapperError as e:
        raise ColonMapperError(f"{map_path}: filter.{e}") from None
    ids, q = query_descriptors(model, descriptors, seq, out / "query_descriptors.npz")
    if q.shape[1] != topomap.image_desc.shape[1]:
        raise ColonMapperError(
            f"{map_path}: map descriptors have dimension {topomap.image_desc.shape[1]}, the query's "
            f"{q.shape[1]} ({checkpoint or descriptors})"
        )
    reject_desc = None
    if not reject:
        logger.warning(
            "no reject images (reject=DIR): SI+R and Bayes+R will equal SI and Bayes; give a folder of about 25 "
            "images of walls, fluid and red-outs from the same endoscope"
        )
    if reject:
        if model is None:
            raise ColonMapperError("reject images need checkpoint=... to be described")
        reject_desc = global_descriptors(model, np.stack([img for _, img in open_sequence(reject)]))
    si = si_threshold if si_threshold is not None else th["si_threshold"]
    result = localize_descriptors(topomap, q, reject_desc, params, si, si_reject, index)
    summary = evaluate_localization(topomap, result, ids, frame_labels, public_grid=public_grid)
    summary["rules"] = localization_rules(result, params, si, si_reject, filter_conf)
    summary["thresholds"] = threshold_summary(th)
    summary["inputs"] = {"map": str(Path(map_path).resolve()), "sequence": str(Path(sequence).resolve()),
                         "format": format, "frames": frames}  # fmt: skip
    if hloc_pairs > 0:
        summary["hloc_pairs"] = str(write_localize_pairs(out / "pairs-localize.txt", topomap, seq, ids, q, hloc_pairs))
    write_outputs(out, topomap, result, summary, ids, frame_labels)
    return summary
