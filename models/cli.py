"""CLI of ``colonmapper extract``: the composed config passed through to the step (``export``: models/export.py)."""

from __future__ import annotations

from omegaconf import DictConfig, OmegaConf

from .step import extract as extract_step


def extract(cfg: DictConfig) -> None:
    sequences = cfg.sequence if isinstance(cfg.sequence, str) else list(cfg.sequence)
    written = extract_step(sequences, cfg.out, OmegaConf.to_container(cfg, resolve=True))
    for w in written:
        kind = " (hloc global descriptors)" if w["kind"] == "hloc" else ""
        print(f"{w['sequence']}: {w['frames']} descriptors of dim {w['dim']} -> {w['store']}{kind}")
