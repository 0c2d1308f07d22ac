"""CLI of ``colonmapper extract`` and ``export``: the composed config turned into the step's arguments."""

from __future__ import annotations

from omegaconf import DictConfig, OmegaConf

from .step import export as export_step
from .step import extract as extract_step


def extract(cfg: DictConfig) -> None:
    sequences = cfg.sequence if isinstance(cfg.sequence, str) else list(cfg.sequence)
    written = extract_step(sequences, cfg.out, OmegaConf.to_container(cfg, resolve=True))
    for w in written:
        kind = " (hloc global descriptors)" if w["kind"] == "hloc" else ""
        print(f"{w['sequence']}: {w['frames']} descriptors of dim {w['dim']} -> {w['store']}{kind}")


def export(cfg: DictConfig) -> None:
    frame_size = None if cfg.frame_size is None else [int(v) for v in cfg.frame_size]
    w = export_step(
        cfg.checkpoint,
        cfg.out,
        format=str(cfg.format),
        frame_size=frame_size,
        views=None if cfg.get("views") is None else int(cfg.views),
        overwrite=bool(cfg.overwrite),
    )
    h, wd = w["frame_size"]
    views = f", {w['views']} views" if w["views"] != 1 else ""
    print(
        f"wrote {w['out']} ({w['format']}; images (B, 3, {h}, {wd}) in [0, 1] -> descriptors (B, {w['dim']}){views}; "
        f"fingerprint {w['fingerprint']})"
    )
