"""CLI of ``colonmapper covis`` (``covis suggest`` and ``link`` are in :mod:`colonmapper.mapping.cli`)."""

from __future__ import annotations

import logging
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from colonmapper.errors import ColonMapperError
from colonmapper.outputs import write_json_atomic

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
    failed = [r for r in rows if "error" in r]
    if len(failed) == len(rows):
        raise ColonMapperError("no sequence could be reconstructed")
    if failed:  # exit 2, so that a script or a sweep sees it; the others are kept and a rerun skips them
        raise ColonMapperError(
            f"{len(failed)} of {len(rows)} sequences failed ({failed[0]['sequence']} first); the others are in {out}, "
            f"a rerun redoes only the failed ones"
        )
