"""Hydra configs shipped inside the package (pkg://colonmapper.conf), and the one source of every default.

The YAML files here are what the CLI composes and what the library reads: a stage's ``default_conf`` is
:func:`load_conf` of its file, so a default is written once, in the YAML beside its comment.
"""

from __future__ import annotations

import copy
from functools import lru_cache
from importlib.resources import files
from typing import Any

from omegaconf import OmegaConf

__all__ = ["load_conf", "merge_conf"]


@lru_cache(maxsize=None)
def _load(name: str) -> dict:
    group, _, _ = name.rpartition("/")
    raw = OmegaConf.to_container(OmegaConf.load(files(__name__) / f"{name}.yaml"), resolve=False)
    out: dict = {}
    # a group option may compose another of its group first (mining/easy.yaml: defaults [hard, _self_]) or a
    # shared file placed here (conf/model/*.yaml: defaults [/model_defaults@_here_, _self_])
    for entry in raw.pop("defaults", []) or []:
        if not isinstance(entry, str) or entry == "_self_":
            continue  # other groups (`- common`, `- model: r50_netvlad`) are the CLI's composition, not a default
        if entry.startswith("/") and entry.endswith("@_here_"):
            out = OmegaConf.to_container(OmegaConf.merge(out, _load(entry[1 : -len("@_here_")])))
        elif group:
            out = OmegaConf.to_container(OmegaConf.merge(out, _load(f"{group}/{entry}")))
    merged = OmegaConf.merge(out, raw)
    return OmegaConf.to_container(merged, resolve=False)


def load_conf(name: str, key: str | None = None) -> Any:
    """``conf/<name>.yaml`` as plain containers (a fresh copy): its ``defaults`` list composed within its group,
    ``key`` (dotted) selecting a section. E.g. ``load_conf("mining/hard")``, ``load_conf("train", "train")``."""
    node: Any = _load(name)
    for part in key.split(".") if key else []:
        node = node[part]
    return copy.deepcopy(node)


def merge_conf(base: dict, override: dict | None) -> dict:
    """``base`` with ``override`` merged in recursively (OmegaConf's merge), as plain containers."""
    merged = OmegaConf.merge(OmegaConf.create(base), OmegaConf.create(override or {}))
    return OmegaConf.to_container(merged)
