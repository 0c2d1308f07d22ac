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

    loop = OmegaConf.to_container(cfg.loop)
    summary = live_step(
        str(cfg.checkpoint),
        cfg.source,
        OmegaConf.to_container(cfg.filter),
        cfg.map,
        cfg.out,
        emit=None if cfg.out else emit,
        every=int(cfg.every),
        realtime=bool(cfg.realtime),
        source_fps=cfg.source_fps,
        folder_fps=float(cfg.folder_fps),
        format=str(cfg.format),
        reject=cfg.reject,
        labels=cfg.labels,
        thresholds=str(cfg.thresholds),
        stall_timeout=float(cfg.stall_timeout),
        max_frames=cfg.max_frames,
        allow_stretch=bool(cfg.allow_stretch),
        matcher_conf=OmegaConf.to_container(cfg.matcher),
        mapping_conf=OmegaConf.to_container(cfg.mapping),
        loop_conf={k: v for k, v in loop.items() if v is not None},
        mask=str(cfg.mask),
        serve=cfg.serve,
        linger=float(cfg.linger),
        warn_drop_rate=float(cfg.warn_drop_rate),
        threads=None if cfg.threads is None else int(cfg.threads),
        device=cfg.device,
        overwrite=bool(cfg.overwrite),
    )
    if cfg.out:
        lat = summary["latency_ms"]["p95"]
        print(
            f"{summary['processed']} frames answered, {summary['dropped']} dropped ({summary['drop_rate']:.1%}), "
            f"p95 latency {'-' if lat is None else f'{lat:.1f} ms'}; wrote {cfg.out}/frames.jsonl, summary.json"
            + (", map.npz" if summary.get("nodes") is not None else "")
        )
