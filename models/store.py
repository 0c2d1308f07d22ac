"""Descriptor stores (``.npz``): which model made them from which frames, and their reuse. No torch here: a store
is read, checked and written the same whether a torch model or an ONNX file computed it."""

from __future__ import annotations

import hashlib
import logging
import os
from importlib.resources import files
from pathlib import Path
from typing import Callable

import numpy as np

from colonmapper.errors import ColonMapperError
from colonmapper.outputs import load_npz, save_npz_atomic

#: Names of the weights this package ships (``models/weights``): ``checkpoint=phantom`` anywhere a checkpoint is read.
#: ``phantom``: ResNet-18 + GeM at 160 px pretrained on 16 phantom patients' two explorations (conf/pretrain.yaml),
#: starting from ``phantom_v2``, the one before it (8 patients; README, "The phantom-pretrained backbone")
SHIPPED_WEIGHTS = {
    "phantom": "phantom_r18_gem.pt",
    "phantom_v2": "phantom_r18_gem_v2.pt",
    "phantom_effl2": "phantom_effl2_gem.pt",  # ImageNet Lite2 fine-tuned on phantom patients (docs/findings.md)
}


def shipped_file(name: str) -> Path:
    """The path of a file this package ships in ``models/weights`` (checkpoints, the loop verifier)."""
    return Path(str(files("colonmapper.models") / "weights" / name))


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint path, or the file of a shipped name (``phantom``, ``phantom_v2``: :data:`SHIPPED_WEIGHTS`)."""
    name = str(path)
    if name in SHIPPED_WEIGHTS:
        return shipped_file(SHIPPED_WEIGHTS[name])
    return Path(path)


logger = logging.getLogger(__name__)

# an ONNX export's metadata keys (written by ``colonmapper export``, read by the ONNX describer)
ONNX_FORMAT = "colonmapper-descriptor-onnx"
ONNX_META = {k: f"colonmapper.{k}" for k in ("format", "fingerprint", "config", "thresholds", "frame_size", "dim")}


def sequence_identity(sequence, input_size=None) -> str:
    """What a descriptor store is valid for: the sequence's resolved root, each selected frame's file (name,
    size, modification time) or the video's, and the network input size."""
    h = hashlib.sha1(str(Path(sequence.root).resolve()).encode())
    h.update(str(tuple(input_size) if input_size is not None else None).encode())
    video = getattr(sequence, "video_path", None)
    files = [video] if video else [sequence.image_path(int(f)) for f in sequence.frame_ids]
    for f in files:
        st = os.stat(f) if f else None
        h.update(f"{f}:{st.st_size if st else 0}:{st.st_mtime_ns if st else 0};".encode())
    h.update(np.asarray(sequence.frame_ids, np.int64).tobytes())
    return h.hexdigest()[:16]


def store_fingerprint(path: str | Path) -> str:
    """The descriptor model a store was made with."""
    z = load_npz(path)
    if "fingerprint" not in z:
        raise ColonMapperError(f"{path}: not a descriptor store (no model fingerprint)")
    return str(z["fingerprint"])


def load_store(path: str | Path, fingerprint: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    z = load_npz(path)
    for key in ("frame_ids", "descriptors", "fingerprint"):
        if key not in z:
            raise ColonMapperError(f"{path}: not a descriptor store (no '{key}')")
    if fingerprint is not None and str(z["fingerprint"]) != fingerprint:
        raise ColonMapperError(f"{path}: descriptors were made by model {z['fingerprint']}, not {fingerprint}")
    return z["frame_ids"], z["descriptors"].astype(np.float32)


def cached_store(
    store: str | Path,
    fingerprint: str,
    sequence,
    input_size,
    compute: Callable[[], tuple[np.ndarray, np.ndarray]],
    replace: bool = True,
    precision: str = "float32",
) -> tuple[np.ndarray, np.ndarray]:
    """Reuse ``store`` only when it was made by the model ``fingerprint`` from these very frames
    (:func:`sequence_identity`) at this ``precision`` (a store without the field was float32); otherwise
    ``compute()`` and write it. A store made by another model, from other frames or at another precision is
    replaced, or, with ``replace=False`` (a store the user named as an output), refused."""
    fp = fingerprint
    ident = sequence_identity(sequence, input_size)
    store = Path(store)
    if store.is_file():
        z = load_npz(store)
        same = str(z.get("fingerprint", "")) == fp and str(z.get("identity", "")) == ident
        if same and str(z.get("precision", "float32")) == precision:
            logger.info("reusing %s (%d descriptors)", store, len(z["frame_ids"]))
            return z["frame_ids"].astype(np.int64), z["descriptors"].astype(np.float32)
        if not replace:
            raise ColonMapperError(
                f"{store}: holds descriptors of another model, other frames or another precision "
                f"({z.get('sequence', '?')}); pass overwrite=true to replace it"
            )
        logger.info("%s: made by another model, from other frames or at another precision; extracting again", store)
    ids, desc = compute()
    save_npz_atomic(
        store,
        frame_ids=ids,
        descriptors=desc,
        fingerprint=np.array(fp),
        sequence=np.array(str(sequence.root)),
        identity=np.array(ident),
        precision=np.array(precision),
    )
    return ids, desc
