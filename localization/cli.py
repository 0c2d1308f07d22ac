"""CLI of ``colonmapper localize``: parses the config and calls :func:`colonmapper.localization.step.localize`."""

from __future__ import annotations

import json
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from colonmapper.thresholds import describe as describe_thresholds

from .live import live as live_step
from .step import localize
from .viewer import write_viewer


def run(cfg: DictConfig) -> None:
    summary = localize(cfg.map, cfg.sequence, cfg.out, OmegaConf.to_container(cfg, resolve=True))
    th = summary["thresholds"]
    print(describe_thresholds(th) + ("" if cfg.checkpoint else " (descriptors= carries no checkpoint thresholds)"))
    out = Path(cfg.out)
    print((out / "table.md").read_text())
    print(f"wrote {out}/summary.json, frames.csv, pr.png, probability.png")


def view(cfg: DictConfig) -> None:
    """``colonmapper view dir=DIR``: parses and calls :func:`colonmapper.localization.viewer.write_viewer`."""
    out = write_viewer(cfg.dir, cfg.out, int(cfg.thumb), bool(cfg.overwrite))
    print(f"wrote {out} (open it in a browser; no server needed)")


def live(cfg: DictConfig) -> None:
    """``colonmapper live``: parses and calls :func:`colonmapper.localization.live.live`; each answered frame is a
    JSON line on stdout unless out= takes them."""

    def emit(record: dict) -> None:
        print(json.dumps(record), flush=True)

    summary = live_step(cfg.source, cfg.out, OmegaConf.to_container(cfg, resolve=True), None if cfg.out else emit)
    if cfg.out:
        lat = summary["latency_ms"]["p95"]
        print(
            f"{summary['processed']} frames answered, {summary['dropped']} dropped ({summary['drop_rate']:.1%}), "
            f"p95 latency {'-' if lat is None else f'{lat:.1f} ms'}; wrote {cfg.out}/frames.jsonl, summary.json"
            + (", map.npz" if summary.get("nodes") is not None else "")
        )
