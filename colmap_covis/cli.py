"""CLI of ``colonmapper covis`` (``covis suggest`` and ``link`` are in :mod:`colonmapper.mapping.cli`)."""

from __future__ import annotations

import json
import logging
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from colonmapper.errors import ColonMapperError
from colonmapper.outputs import locked_file, write_json_atomic

from .model_import import import_models
from .reconstruct import default_conf, reconstruct_all

logger = logging.getLogger(__name__)


def run(cfg: DictConfig) -> None:
    seqs = [cfg.sequences] if isinstance(cfg.sequences, str) else list(cfg.sequences)
    if not seqs:
        raise ColonMapperError("covis needs sequences=[DIR,...]")
    out = Path(cfg.out)
    read_summary(out / "summary.json")  # before hours of COLMAP: the file every run into out= updates at its end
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
    merge_summary(out / "summary.json", rows)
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
        first = failed[0]
        raise ColonMapperError(f"no sequence could be reconstructed ({first['sequence']}: {first['error']})")
    if failed:  # exit 2, so that a script or a sweep sees it; the others are kept and a rerun skips them
        raise ColonMapperError(
            f"{len(failed)} of {len(rows)} sequences failed ({failed[0]['sequence']} first); the others are in {out}, "
            f"a rerun redoes only the failed ones"
        )


def merge_summary(path: Path, rows: list[dict]) -> list[dict]:
    """Write ``rows`` into the ``summary.json`` that every run into one ``out=`` shares: the jobs of a sweep each
    reconstruct their own sequences and update it in turn (a lock), so it ends with every sequence's row. A
    sequence's new row replaces its old one; a file that is not a summary is refused, not replaced."""
    with locked_file(path):
        old = read_summary(path)
        new = {_row_key(r) for r in rows}
        merged = [r for r in old if _row_key(r) not in new] + rows
        write_json_atomic(path, {"sequences": merged})
    return merged


def _row_key(row: dict) -> str:
    return str(row.get("name") or Path(str(row.get("sequence", ""))).name)


def read_summary(path: Path) -> list[dict]:
    """The rows of an existing covis ``summary.json`` ([] when there is none); anything else is refused."""
    if not path.is_file():
        return []
    try:
        rows = json.loads(path.read_text()).get("sequences")
    except (ValueError, AttributeError, UnicodeDecodeError):
        rows = None
    if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
        raise ColonMapperError(
            f'{path}: not a covis summary (expected {{"sequences": [...]}}); move it or give another out='
        )
    return rows
