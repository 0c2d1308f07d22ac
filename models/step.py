"""Step functions of ``colonmapper extract`` and ``export``: plain arguments in, what they wrote out."""

from __future__ import annotations

import logging
from pathlib import Path

from colonmapper.conf import load_conf
from colonmapper.data import open_sequence
from colonmapper.errors import ColonMapperError
from colonmapper.hloc import image_name, write_global_descriptors
from colonmapper.outputs import check_output, prepare_output_file
from colonmapper.schema import compose_conf

from .describer import extract_all, open_describer, sequence_descriptors

HLOC_SUFFIXES = (".h5", ".hdf5")
EXPORT_FORMATS = ("onnx", "torchscript", "checkpoint")
logger = logging.getLogger(__name__)
_EXPORT = load_conf("export")


def extract(sequences: str | list[str], out: str | Path, conf: dict | None = None) -> list[dict]:
    """Descriptors of every frame of each sequence, into a descriptor store (``.npz``, reused by map and localize)
    or hloc's global-descriptor file (``.h5``); one store per sequence when ``out`` is a folder. ``conf``:
    conf/extract.yaml's keys (``checkpoint``, ``frames``, ``store``, ``batch_size``, ...), merged over it and
    checked as the command checks them. Returns, per sequence, the store written, its kind, the frame count and the
    descriptor dimension."""
    given = [str(sequences)] if isinstance(sequences, (str, Path)) else [str(s) for s in sequences]
    c = compose_conf("extract", {**(conf or {}), "sequence": given, "out": str(out)})
    checkpoint, format, frames, store = str(c["checkpoint"]), c["format"], c["frames"], str(c["store"])
    batch_size, num_workers, device, overwrite = int(c["batch_size"]), c["num_workers"], c["device"], c["overwrite"]
    seqs = [sequences] if isinstance(sequences, (str, Path)) else list(sequences)
    out = Path(out)
    kind = "hloc" if store == "auto" and out.suffix.lower() in HLOC_SUFFIXES else "npz" if store == "auto" else store
    if kind not in ("npz", "hloc"):
        raise ColonMapperError(f"store='{store}': expected auto, npz or hloc")
    suffix = ".h5" if kind == "hloc" else ".npz"
    single = len(seqs) == 1 and out.suffix.lower() in (HLOC_SUFFIXES if kind == "hloc" else (".npz",))
    stores = [out if single else out / f"{Path(s).name}{suffix}" for s in seqs]
    for path in stores:  # before any work: extracting everything to fail at the write costs the whole run
        prepare_output_file(path, overwrite=None if kind == "npz" else bool(overwrite))
    model = open_describer(checkpoint, device)  # a checkpoint or an ONNX export
    written = []
    for s, path in zip(seqs, stores):
        seq = open_sequence(s, format=format, frames=frames)
        if kind == "hloc":  # hloc's global-descriptor layout, images named as the COLMAP stage names them
            ids, desc = extract_all(model, seq, int(batch_size), num_workers and int(num_workers))
            write_global_descriptors(path, [image_name(seq, f) for f in ids], desc, bool(overwrite))
        else:
            workers = None if num_workers is None else int(num_workers)
            ids, desc = sequence_descriptors(model, seq, path, int(batch_size), workers, replace=bool(overwrite))
        written.append({"sequence": str(s), "store": str(path), "kind": kind, "frames": len(ids), "dim": desc.shape[1]})
    return written


def export(
    checkpoint: str,
    out: str | Path,
    *,
    format: str = _EXPORT["format"],
    frame_size: tuple[int, int] | None = _EXPORT["frame_size"],
    views: int | None = _EXPORT["views"],
    overwrite: bool = False,
) -> dict:
    """The checkpoint's extractor as ONNX or TorchScript (``auto``: by ``out``'s suffix), or as a checkpoint;
    ``views`` (1, 2, 4; None: the checkpoint's) describes at that many rolls. Returns what was written.

    Thresholds calibrated at other views do not fit the new scores: they are left out (``colonmapper calibrate``
    fits them again)."""
    from .checkpoint import export_onnx, export_torchscript, load_descriptor, model_fingerprint, save_checkpoint
    from .networks import check_views, set_views  # torch: only this step needs it

    fmt = ("onnx" if Path(out).suffix.lower() == ".onnx" else "torchscript") if format == "auto" else format
    if fmt not in EXPORT_FORMATS:
        raise ColonMapperError(f"export: format must be auto, {', '.join(EXPORT_FORMATS)}, got {format!r}")
    if fmt == "checkpoint" and frame_size is not None:
        raise ColonMapperError("export: frame_size is for onnx and torchscript; a checkpoint resizes any frame itself")
    check_output(out, bool(overwrite))
    model = load_descriptor(checkpoint, device="cpu")
    if views is not None and check_views(views, model.input_size) != model.views:
        source = {"checkpoint": str(checkpoint), "fingerprint": model.fingerprint, "views": model.views}
        set_views(model, views)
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
    size = None if frame_size is None else tuple(int(v) for v in frame_size)
    if fmt == "checkpoint":
        path = save_checkpoint(
            model, out, provenance=model.provenance, thresholds=model.thresholds, overwrite=bool(overwrite)
        )
    else:
        writer = export_onnx if fmt == "onnx" else export_torchscript
        path = writer(model, out, frame_size=size, overwrite=bool(overwrite))
    return {
        "out": str(path),
        "format": fmt,
        "frame_size": list(size or model.input_size),
        "dim": int(model.dim),
        "views": model.views,
        "fingerprint": model.fingerprint,
    }
