"""CLI of ``colonmapper localize``: parses the config and calls :func:`colonmapper.localization.step.localize`."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from colonmapper.thresholds import describe as describe_thresholds

from .step import localize
from .viewer import write_viewer


def run(cfg: DictConfig) -> None:
    summary = localize(
        cfg.map,
        cfg.sequence,
        cfg.out,
        OmegaConf.to_container(cfg.filter),
        cfg.checkpoint,
        cfg.descriptors,
        str(cfg.aggregation),
        cfg.format,
        cfg.frames,
        cfg.reject,
        cfg.labels,
        cfg.labels_frames,
        cfg.label_map,
        cfg.si_threshold,
        str(cfg.si_reject),
        str(cfg.thresholds),
        bool(cfg.pr_public_grid),
        cfg.device,
        bool(cfg.overwrite),
        int(cfg.get("hloc_pairs", 0) or 0),
    )
    th = summary["thresholds"]
    print(describe_thresholds(th) + ("" if cfg.checkpoint else " (descriptors= carries no checkpoint thresholds)"))
    out = Path(cfg.out)
    print((out / "table.md").read_text())
    print(f"wrote {out}/summary.json, frames.csv, pr.png, probability.png")


def view(cfg: DictConfig) -> None:
    """``colonmapper view dir=DIR``: parses and calls :func:`colonmapper.localization.viewer.write_viewer`."""
    out = write_viewer(cfg.dir, cfg.out, int(cfg.thumb), bool(cfg.overwrite))
    print(f"wrote {out} (open it in a browser; no server needed)")
