"""CLI of ``colonmapper extract``, ``convert`` and ``export``."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from colonmapper.data import open_sequence
from colonmapper.errors import ColonMapperError
from colonmapper.hloc import image_name, write_global_descriptors
from colonmapper.utils import check_output, prepare_output_file

from .checkpoint import export_onnx, export_torchscript, load_descriptor
from .describer import extract_all, open_describer, sequence_descriptors

HLOC_SUFFIXES = (".h5", ".hdf5")


def extract(cfg: DictConfig) -> None:
    seqs = cfg.sequence if not isinstance(cfg.sequence, str) else [cfg.sequence]
    out = Path(cfg.out)
    kind = str(cfg.get("store", "auto"))
    if kind == "auto":
        kind = "hloc" if out.suffix.lower() in HLOC_SUFFIXES else "npz"
    if kind not in ("npz", "hloc"):
        raise ColonMapperError(f"store='{kind}': expected auto, npz or hloc")
    suffix = ".h5" if kind == "hloc" else ".npz"
    single = len(seqs) == 1 and out.suffix.lower() in (HLOC_SUFFIXES if kind == "hloc" else (".npz",))
    stores = [out if single else out / f"{Path(s).name}{suffix}" for s in seqs]
    for store in stores:  # before any work: extracting everything to fail at the write costs the whole run
        prepare_output_file(store, overwrite=None if kind == "npz" else bool(cfg.overwrite))
    model = open_describer(cfg.checkpoint, cfg.device)  # a checkpoint or an ONNX export
    for s, store in zip(seqs, stores):
        seq = open_sequence(s, format=cfg.format, frames=cfg.frames)
        if kind == "hloc":  # hloc's global-descriptor layout, images named as the COLMAP stage names them
            ids, desc = extract_all(model, seq, int(cfg.batch_size), cfg.num_workers and int(cfg.num_workers))
            write_global_descriptors(store, [image_name(seq, f) for f in ids], desc, bool(cfg.overwrite))
            print(f"{s}: {len(ids)} descriptors of dim {desc.shape[1]} -> {store} (hloc global descriptors)")
            continue
        ids, desc = sequence_descriptors(
            model,
            seq,
            store,
            int(cfg.batch_size),
            None if cfg.num_workers is None else int(cfg.num_workers),
            replace=bool(cfg.overwrite),
        )
        print(f"{s}: {len(ids)} descriptors of dim {desc.shape[1]} -> {store}")


def export(cfg: DictConfig) -> None:
    fmt = str(cfg.format)
    if fmt == "auto":
        fmt = "onnx" if Path(cfg.out).suffix.lower() == ".onnx" else "torchscript"
    if fmt not in ("onnx", "torchscript"):
        raise ColonMapperError(f"export: format must be auto, torchscript or onnx, got {cfg.format!r}")
    check_output(cfg.out, bool(cfg.overwrite))
    model = load_descriptor(cfg.checkpoint, device="cpu")
    frame_size = None if cfg.frame_size is None else tuple(int(v) for v in cfg.frame_size)
    writer = export_onnx if fmt == "onnx" else export_torchscript
    out = writer(model, cfg.out, frame_size=frame_size, overwrite=bool(cfg.overwrite))
    h, w = frame_size or model.input_size
    print(f"wrote {out} ({fmt}; images (B, 3, {h}, {w}) in [0, 1] -> descriptors (B, {model.dim}))")
