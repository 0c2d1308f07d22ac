"""``colonmapper frames``: parses the config and calls :func:`colonmapper.data.frames.extract_frames`."""

from __future__ import annotations

from omegaconf import DictConfig

from .frames import extract_frames


def run_frames(cfg: DictConfig) -> None:
    r = extract_frames(cfg.video, cfg.out, cfg.frames, str(cfg.ext), bool(cfg.overwrite))
    w, h = r["size"]
    print(f"wrote {r['frames']} frames of {w}x{h} to {r['out']}")
