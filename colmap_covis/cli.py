"""CLI of ``colonmapper covis`` and ``colonmapper covis suggest``."""

from __future__ import annotations

import logging
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from colonmapper.errors import ColonMapperError
from colonmapper.utils import write_json_atomic

from .link import link
from .model_import import import_models
from .reconstruct import default_conf, reconstruct_all
from .suggest import suggest_links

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
    failed = [r for r in rows if "error" in r]
    if len(failed) == len(rows):
        raise ColonMapperError("no sequence could be reconstructed")
    if failed:  # exit 2, so that a script or a sweep sees it; the others are kept and a rerun skips them
        raise ColonMapperError(
            f"{len(failed)} of {len(rows)} sequences failed ({failed[0]['sequence']} first); the others are in {out}, "
            f"a rerun redoes only the failed ones"
        )


def suggest(cfg: DictConfig) -> None:
    """``colonmapper covis suggest``: parses and calls :func:`colonmapper.colmap_covis.suggest.suggest_links`."""
    r = suggest_links(cfg.covis, cfg.out, cfg.checkpoint, int(cfg.top), cfg.device, bool(cfg.overwrite))
    print(
        f"wrote {r['csv']} and {r['images']} pair images; confirmed links go to "
        f"a cluster_links CSV (cluster_a,cluster_b)"
    )


def run_link(cfg: DictConfig) -> None:
    """``colonmapper link``: parses and calls :func:`colonmapper.colmap_covis.link.link`."""
    covis = [cfg.covis] if isinstance(cfg.covis, str) else list(cfg.covis)
    if not covis:
        raise ColonMapperError("link needs covis=[covis.npz,...]")
    s = link(
        covis,
        cfg.out,
        cfg.checkpoint,
        OmegaConf.to_container(cfg.link),
        cfg.device,
        into_covis=bool(cfg.into_covis),
        overwrite=bool(cfg.overwrite),
    )
    for row in s["sequences"]:
        graph = f"; map of {row['map_nodes']} nodes, {row['map_loops']} loop edge(s)" if "map_nodes" in row else ""
        print(f"{row['name']}: {row['clusters']} clusters, {row['links']} links of {row['pairs']} pairs{graph}")
    ev = s.get("evaluation")
    if ev:
        print(
            f"against ground truth: precision {ev['precision']:.3f} recall {ev['recall']:.3f} at threshold "
            f"{ev['threshold']:.2f} ({ev['false_links']} false, {ev['missed_links']} missed), AP {ev['ap']:.3f}"
        )
    print(f"wrote {cfg.out}/<sequence>/cluster_links.csv and links.json, {cfg.out}/summary.json")
