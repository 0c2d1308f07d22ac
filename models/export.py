"""Step of ``colonmapper export``: a checkpoint's extractor as ONNX, TorchScript or a checkpoint at other views.

Its own module, torch imported at its top: ``extract``, ``map`` and ``localize`` run from an ONNX file without torch,
and never import this one."""

from __future__ import annotations

import logging
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from colonmapper.errors import ColonMapperError
from colonmapper.outputs import check_output
from colonmapper.schema import compose_conf

from .checkpoint import export_onnx, export_torchscript, load_descriptor, model_fingerprint, save_checkpoint
from .networks import check_views, set_views

EXPORT_FORMATS = ("onnx", "torchscript", "checkpoint")
logger = logging.getLogger(__name__)


def export(checkpoint: str | Path, out: str | Path, conf: dict | None = None) -> dict:
    """The checkpoint's extractor as ONNX or TorchScript (``format=auto``: by ``out``'s suffix), or as a checkpoint;
    ``views`` (1, 2, 4; None: the checkpoint's) describes at that many rolls. ``conf``: conf/export.yaml's keys
    (``format``, ``frame_size``, ``views``, ``overwrite``), merged over it and checked as the command checks them.
    Returns what was written.

    Thresholds calibrated at other views do not fit the new scores: they are left out (``colonmapper calibrate``
    fits them again)."""
    c = compose_conf("export", {**(conf or {}), "checkpoint": str(checkpoint), "out": str(out)})
    format, views, overwrite = str(c["format"]), c["views"], bool(c["overwrite"])
    frame_size = None if c["frame_size"] is None else tuple(int(v) for v in c["frame_size"])
    fmt = ("onnx" if Path(out).suffix.lower() == ".onnx" else "torchscript") if format == "auto" else format
    if fmt not in EXPORT_FORMATS:
        raise ColonMapperError(f"export: format must be auto, {', '.join(EXPORT_FORMATS)}, got {format!r}")
    if fmt == "checkpoint" and frame_size is not None:
        raise ColonMapperError("export: frame_size is for onnx and torchscript; a checkpoint resizes any frame itself")
    check_output(out, overwrite)
    model = load_descriptor(checkpoint, device="cpu")
    if views is not None and check_views(int(views), model.input_size) != model.views:
        source = {"checkpoint": str(checkpoint), "fingerprint": model.fingerprint, "views": model.views}
        set_views(model, int(views))
        model.fingerprint = model_fingerprint(model)
        model.provenance = {**model.provenance, "views_from": source}
        if model.thresholds:
            logger.warning(
                "%s: its thresholds were calibrated at %d view(s); %s leaves them out (fit them again: "
                "colonmapper calibrate checkpoint=... covis=[...])",
                checkpoint,
                source["views"],
                out,
            )
            model.thresholds = None
    if fmt == "checkpoint":
        path = save_checkpoint(
            model, out, provenance=model.provenance, thresholds=model.thresholds, overwrite=overwrite
        )
    else:
        writer = export_onnx if fmt == "onnx" else export_torchscript
        path = writer(model, out, frame_size=frame_size, overwrite=overwrite)
    return {
        "out": str(path),
        "format": fmt,
        "frame_size": list(frame_size or model.input_size),
        "dim": int(model.dim),
        "views": model.views,
        "fingerprint": model.fingerprint,
    }


def run(cfg: DictConfig) -> None:
    """``colonmapper export``: the composed config passed through to :func:`export`."""
    w = export(cfg.checkpoint, cfg.out, OmegaConf.to_container(cfg, resolve=True))
    h, wd = w["frame_size"]
    views = f", {w['views']} views" if w["views"] != 1 else ""
    print(
        f"wrote {w['out']} ({w['format']}; images (B, 3, {h}, {wd}) in [0, 1] -> descriptors (B, {w['dim']}){views}; "
        f"fingerprint {w['fingerprint']})"
    )
