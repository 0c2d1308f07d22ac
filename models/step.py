"""Step function of ``colonmapper extract``: sequences and the composed config in, the stores it wrote out (torch
only for a checkpoint: an ONNX file describes without it). ``export`` is models/export.py."""

from __future__ import annotations

import logging
from pathlib import Path

from colonmapper.data import open_sequence
from colonmapper.errors import ColonMapperError
from colonmapper.hloc import image_name, write_global_descriptors
from colonmapper.outputs import prepare_output_file
from colonmapper.schema import compose_conf

from .describer import global_descriptors, open_describer

HLOC_SUFFIXES = (".h5", ".hdf5")
logger = logging.getLogger(__name__)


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
            ids, desc = global_descriptors(
                model, seq, batch_size=int(batch_size), num_workers=num_workers and int(num_workers)
            )
            write_global_descriptors(path, [image_name(seq, f) for f in ids], desc, bool(overwrite))
        else:
            workers = None if num_workers is None else int(num_workers)
            ids, desc = global_descriptors(
                model, seq, store=path, batch_size=int(batch_size), num_workers=workers, replace=bool(overwrite)
            )
        written.append({"sequence": str(s), "store": str(path), "kind": kind, "frames": len(ids), "dim": desc.shape[1]})
    return written
