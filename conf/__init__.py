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

__all__ = ["compose_conf", "load_conf", "merge_conf"]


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


def compose_conf(name: str, overrides: dict | None = None) -> dict:
    """A command's whole config as the CLI composes it, for a library call: ``conf/<name>.yaml`` with its defaults
    list (``common``, each config group's default option under its key, shared files such as ``/index@index``),
    then ``overrides`` merged over it, then checked (colonmapper/schema.py), so that a step called from Python
    takes and refuses what the command does. Hydra's own keys are left out; a ``preset`` is the CLI's."""
    raw = OmegaConf.to_container(OmegaConf.load(files(__name__) / f"{name}.yaml"), resolve=False)
    out: dict = {}
    own = {k: v for k, v in raw.items() if k != "defaults"}
    for entry in raw.get("defaults", []) or []:
        if entry == "_self_":
            out = merge_conf(out, own)
            continue
        if isinstance(entry, str):  # a file: `common`, `/bootstrap@_here_`, `/index@index`
            path, _, package = entry.lstrip("/").partition("@")
            part = _load(path)
            if path == "common":
                part = {k: v for k, v in part.items() if k != "hydra"}
            out = merge_conf(out, part if package in ("", "_here_") else _nest(package, part))
            continue
        ((group, option),) = entry.items()  # a group's default: `filter: default`, `matcher@link.matcher: sift`
        folder, _, package = group.lstrip("/").partition("@")
        if option is None or folder in ("preset", "hydra") or folder.startswith("override "):
            continue
        out = merge_conf(out, _nest(package or folder, _load(f"{folder}/{option}")))
    if "_self_" not in (raw.get("defaults") or []):
        out = merge_conf(out, own)
    conf = merge_conf(out, overrides)
    missing = [k for k, v in conf.items() if v == "???"]
    if missing:
        from colonmapper.errors import ColonMapperError

        raise ColonMapperError(f"{name}: missing required key '{missing[0]}' (pass {missing[0]}=...)")
    from colonmapper.schema import check_options  # the rules, beside the CLI's

    check_options(conf, name)
    return conf


def _nest(dotted: str, value: dict) -> dict:
    for part in reversed(dotted.split(".")):
        value = {part: value}
    return value
