"""CLI of ``colonmapper localize``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf

from colonmapper.data import load_frame_labels, open_sequence
from colonmapper.errors import ColonMapperError
from colonmapper.thresholds import describe as describe_thresholds
from colonmapper.thresholds import resolve_thresholds
from colonmapper.utils import check_output

from .run import evaluate_localization, localize_descriptors, write_outputs


def run(cfg: DictConfig) -> None:
    from colonmapper.mapping import load_map
    from colonmapper.models import cached_descriptors, describe_images, load_descriptor, load_store
    from colonmapper.models.extract import store_fingerprint

    out = Path(cfg.out)
    check_output(out / "summary.json", bool(cfg.overwrite))
    if cfg.checkpoint:
        model = load_descriptor(cfg.checkpoint, device=cfg.device)
        fp = model.fingerprint
        agg = model.config["aggregation"]
    elif cfg.descriptors:
        model, fp, agg = None, None, cfg.aggregation
    else:
        raise ColonMapperError("localize needs checkpoint=... or descriptors=... (a descriptor store)")
    if fp is None:  # a descriptor store must come from the model that built the map
        fp = store_fingerprint(cfg.descriptors)
    topomap = load_map(cfg.map, fingerprint=fp)
    seq = open_sequence(cfg.sequence, format=cfg.format, frames=cfg.frames)
    if model is not None:
        ids, q = cached_descriptors(model, seq, out / "query_descriptors.npz")
    else:
        ids_all, d_all = load_store(cfg.descriptors)
        pos = {int(f): i for i, f in enumerate(ids_all)}
        missing = [int(f) for f in seq.frame_ids if int(f) not in pos]
        if missing:
            raise ColonMapperError(f"{cfg.descriptors}: no descriptor for frame {missing[0]}")
        ids = seq.frame_ids
        q = d_all[[pos[int(f)] for f in ids]]
    reject = None
    if cfg.reject:
        if model is None:
            raise ColonMapperError("reject images need checkpoint=... to be described")
        rseq = open_sequence(cfg.reject)
        reject = describe_images(model, np.stack([img for _, img in rseq]))
    th = resolve_thresholds(getattr(model, "thresholds", None), agg, str(cfg.thresholds))
    print(describe_thresholds(th) + ("" if model is not None else " (descriptors= carries no checkpoint thresholds)"))
    params = OmegaConf.to_container(cfg.filter)
    if params.get("likelihood") == "calibrated":
        params["likelihood_table"] = th.get("likelihood")
    params["score_threshold"] = params.get("score_threshold") or th["score_threshold"]
    params["low_score"] = params.get("low_score") or th["low_score"]
    si = cfg.si_threshold if cfg.si_threshold is not None else th["si_threshold"]
    result = localize_descriptors(topomap, q, reject, params, si, str(cfg.si_reject))
    labels = (
        load_frame_labels(cfg.labels, None, cfg.labels_frames, cfg.label_map) if cfg.labels else (seq.labels() or {})
    )
    summary = evaluate_localization(topomap, result, ids, labels, public_grid=bool(cfg.pr_public_grid))
    summary["rules"] = {
        "decision": params["decision"],
        "initial": params["initial"],
        "si_reject": cfg.si_reject,
        "si_threshold": si,
        "p_sum_threshold": params["p_sum_threshold"],
        "likelihood": params.get("likelihood", "paper"),
    }
    summary["thresholds"] = {k: th[k] for k in ("source", "s_skip", "score_threshold", "low_score", "si_threshold")}
    write_outputs(out, topomap, result, summary, ids, labels)
    print((out / "table.md").read_text())
    print(f"wrote {out}/summary.json, frames.csv, pr.png, probability.png")
