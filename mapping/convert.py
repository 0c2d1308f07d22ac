"""Step of ``colonmapper convert``: published files into ColonMapper's formats, chosen by content. The authors'
canonical map (a pickle, read without running it) becomes a map file; ColonMapper's release (dvgl layout) or a
cirtorch checkpoint (Morlana et al. 2021) becomes a checkpoint.

Its own module, torch imported at its top (checkpoints): ``map`` and ``localize`` run from an ONNX file without
torch, and never import this one."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from colonmapper.errors import ColonMapperError
from colonmapper.models import convert_checkpoint, read_checkpoint
from colonmapper.outputs import check_output
from colonmapper.schema import compose_conf

from .public_maps import NotACanonicalMap, convert_public_map, is_public_map


def convert(src: str | Path, out: str | Path, conf: dict | None = None) -> dict:
    """``src`` converted into ``out``; ``conf``: conf/convert.yaml's keys (``checkpoint``, ``sequence_root``,
    ``arch``, ``input_size``, ``overwrite``), merged over it and checked as the command checks them. Returns what
    was written: ``{"out", "kind": "map" | "checkpoint", "fingerprint" (maps) or "layout" (checkpoints)}``."""
    c = compose_conf("convert", {**(conf or {}), "src": str(src), "out": str(out)})
    overwrite = bool(c["overwrite"])
    check_output(out, overwrite)
    src = Path(src)
    if not src.is_file():
        raise ColonMapperError(f"{src}: file not found")
    if is_public_map(src):
        try:
            fp = read_checkpoint(c["checkpoint"])["fingerprint"] if c.get("checkpoint") else "imported"
            written = convert_public_map(
                src, out, fingerprint=fp, sequence_root=c.get("sequence_root"), overwrite=overwrite
            )
            return {"out": str(written), "kind": "map", "fingerprint": fp}
        except NotACanonicalMap:
            pass  # a pickle, but an old-style torch file: convert it as a checkpoint
    written, layout = convert_checkpoint(
        src, out, arch=c["arch"], input_size=tuple(c["input_size"]), overwrite=overwrite
    )
    return {"out": str(written), "kind": "checkpoint", "layout": layout}


def run(cfg: DictConfig) -> None:
    """``colonmapper convert``: the composed config passed through to :func:`convert`."""
    w = convert(cfg.src, cfg.out, OmegaConf.to_container(cfg, resolve=True))
    if w["kind"] == "map":
        print(f"wrote {w['out']} (canonical map; descriptors of model {w['fingerprint']})")
    else:
        print(f"wrote {w['out']} ({w['layout']} layout)")
