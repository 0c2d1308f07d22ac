"""CLI of ``colonmapper eval`` (retrieval table) and ``colonmapper benchmark`` (build a benchmark file)."""

from __future__ import annotations

import logging
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from colonmapper.data import open_sequence, parse_frames
from colonmapper.errors import ColonMapperError
from colonmapper.outputs import check_output

from .benchmark import build_groundtruth_benchmark, build_paper_benchmark, save_benchmark
from .run import evaluate

logger = logging.getLogger(__name__)


def run(cfg: DictConfig) -> None:
    benches = [cfg.benchmark] if isinstance(cfg.benchmark, str) else list(cfg.benchmark)
    evaluate(benches, cfg.out, OmegaConf.to_container(cfg, resolve=True))
    print((Path(cfg.out) / "table.md").read_text())
    print(f"wrote {cfg.out}/table.md, table.csv, results.json")


def build(cfg: DictConfig) -> None:
    check_output(cfg.out, bool(cfg.overwrite))
    name = cfg.name or Path(cfg.out).stem  # the table's column: intra.json -> intra
    if cfg.protocol == "groundtruth":
        q = open_sequence(cfg.query)
        d = open_sequence(cfg.database)
        qf = q.frame_ids[parse_frames(cfg.query_frames, len(q))]
        df = d.frame_ids[parse_frames(cfg.database_frames, len(d))]
        bench = build_groundtruth_benchmark(
            name, cfg.query, qf, cfg.database, df, float(cfg.overlap), int(cfg.min_frame_gap)
        )
    elif cfg.protocol == "paper":
        bench = build_paper_benchmark(
            name,
            cfg.database_covis,
            cfg.get("query_covis"),
            cfg.get("positives_csv"),
            int(cfg.queries_per_cluster),
            int(cfg.seed),
            bool(cfg.link_positives),
        )
    else:
        raise ColonMapperError(f"protocol '{cfg.protocol}': expected groundtruth or paper")
    save_benchmark(cfg.out, bench, overwrite=bool(cfg.overwrite))
    print(f"wrote {cfg.out}: {len(bench['queries'])} queries, {len(bench['database'])} database images")
