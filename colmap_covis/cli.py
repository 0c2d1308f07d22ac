"""CLI of ``colonmapper covis`` and ``colonmapper covis suggest``."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf

from colonmapper.errors import ColonMapperError
from colonmapper.utils import write_json_atomic

from .model_import import import_models
from .reconstruct import default_conf, reconstruct_all

logger = logging.getLogger(__name__)


def run(cfg: DictConfig) -> None:
    seqs = [cfg.sequences] if isinstance(cfg.sequences, str) else list(cfg.sequences)
    if not seqs:
        raise ColonMapperError("covis needs sequences=[DIR,...]")
    out = Path(cfg.out)
    conf = {
        **default_conf,
        **OmegaConf.to_container(cfg.colmap),
        "device": cfg.device,
        "verbose": cfg.verbose,
        "calibration": cfg.calibration,
        "pose_order": cfg.pose_order,
    }
    if cfg.import_models:
        rows = []
        for s in seqs:
            try:
                rows.append(import_models(s, out / Path(s).name, cfg.model_path, int(conf["min_shared_points"])))
            except ColonMapperError as e:
                logger.error("%s", e)
                rows.append({"sequence": s, "error": str(e)})
    else:
        rows = reconstruct_all(seqs, out, conf, cfg.frames, int(cfg.workers), resume=not bool(cfg.overwrite))
    write_json_atomic(out / "summary.json", {"sequences": rows})
    for r in rows:
        if "error" in r:
            print(f"{r['sequence']}: FAILED: {r['error']}")
        else:
            extra = (
                f" pair precision {r['pair_precision']:.3f} recall {r['pair_recall']:.3f}"
                if "pair_precision" in r
                else ""
            )
            print(
                f"{r['sequence']}: {r['registered']}/{r['frames']} registered, {r['clusters']} cluster(s), "
                f"{r['pairs']} pairs, {r.get('seconds', 0):.1f} s{extra}"
            )
    print(f"wrote {out}/summary.json")
    if all("error" in r for r in rows):
        raise ColonMapperError("no sequence could be reconstructed")


def suggest(cfg: DictConfig) -> None:
    """Rank cluster pairs of one sequence by descriptor similarity and write image grids to inspect."""
    import cv2

    from colonmapper.data import open_sequence

    from .covisibility import load_covis

    covis = load_covis(cfg.covis)
    seq = open_sequence(covis["sequence"])
    reg = covis["cluster"] >= 0
    frames, clusters = covis["frame_ids"][reg], covis["cluster"][reg]
    if len(np.unique(clusters)) < 2:
        raise ColonMapperError(f"{cfg.covis}: fewer than two clusters, nothing to link")
    sample = np.concatenate(
        [frames[clusters == c][:: max(1, int((clusters == c).sum()) // 8)] for c in np.unique(clusters)]
    )
    imgs = np.stack([seq.read(int(f)) for f in sample])
    if cfg.checkpoint:
        from colonmapper.models import describe_images, load_descriptor

        desc = describe_images(load_descriptor(cfg.checkpoint, cfg.device), imgs)
    else:  # a simple baseline: normalised tiny grey images
        tiny = np.stack(
            [cv2.resize(cv2.cvtColor(i, cv2.COLOR_RGB2GRAY), (16, 16)).ravel().astype(np.float32) for i in imgs]
        )
        tiny -= tiny.mean(1, keepdims=True)
        desc = tiny / (np.linalg.norm(tiny, axis=1, keepdims=True) + 1e-6)
    sc = clusters[np.searchsorted(frames, sample)]
    sim = desc @ desc.T
    cands = []
    us = np.unique(sc)
    for i, a in enumerate(us):
        for b in us[i + 1 :]:
            block = sim[np.ix_(sc == a, sc == b)]
            k = np.unravel_index(np.argmax(block), block.shape)
            cands.append((float(block[k]), int(a), int(b), int(sample[sc == a][k[0]]), int(sample[sc == b][k[1]])))
    cands.sort(reverse=True)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = ["rank,cluster_a,cluster_b,similarity,frame_a,frame_b"]
    for r, (s, a, b, fa, fb) in enumerate(cands[: int(cfg.top)]):
        rows.append(f"{r},{a},{b},{s:.4f},{fa},{fb}")
        grid = np.concatenate([seq.read(fa), seq.read(fb)], 1)
        cv2.imwrite(str(out / f"pair_{r:03d}_c{a}_c{b}.png"), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))
    (out / "suggestions.csv").write_text("\n".join(rows) + "\n")
    print(
        f"wrote {out}/suggestions.csv and {min(len(cands), int(cfg.top))} pair images; confirmed links go to "
        f"a cluster_links CSV (cluster_a,cluster_b)"
    )
