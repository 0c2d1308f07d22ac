"""Import the authors' canonical maps (pickled dicts) into this project's map file, without running them.

Their maps are ``pickle.dump`` of ``{'node_ids': [int], 'n_frames': [str], 'images': [[path]], 'descriptors':
[tensor (D, k)]}`` (``topological_map_mapping.py``; a saved run may add ``mapped_frames`` and ``reject``).
``pickle.load`` on such a file would run whatever callables it names, so it is read by an unpickler that
resolves only the few globals these files hold and refuses any other with one clear line. A torch tensor
pickles its storage as bytes written by ``torch.save``; those bytes are read with ``weights_only=True``.
"""

from __future__ import annotations

import io
import logging
import os
import pickle
import re
from collections import OrderedDict
from pathlib import Path

import numpy as np

from colonmapper.errors import ColonMapperError

from .mapfile import TopoMap

logger = logging.getLogger(__name__)


class NotACanonicalMap(ColonMapperError):
    """The file unpickles, but to something other than a canonical map (e.g. an old torch checkpoint)."""


def _storage_from_bytes(b: bytes):
    import torch  # lazily: reading a map needs torch only when its descriptors are tensors

    return torch.load(io.BytesIO(b), map_location="cpu", weights_only=True)


def _allowed() -> dict[tuple[str, str], object]:
    import torch  # see _storage_from_bytes

    try:
        from numpy._core import multiarray  # the module the pickles name moved in numpy 2
    except ImportError:  # numpy < 2
        from numpy.core import multiarray

    allowed: dict[tuple[str, str], object] = {
        ("collections", "OrderedDict"): OrderedDict,
        ("torch._utils", "_rebuild_tensor_v2"): torch._utils._rebuild_tensor_v2,
        ("torch._utils", "_rebuild_tensor"): torch._utils._rebuild_tensor,
        ("torch.storage", "_load_from_bytes"): _storage_from_bytes,  # never the original: it unpickles freely
        ("numpy", "ndarray"): np.ndarray,
        ("numpy", "dtype"): np.dtype,
    }
    for mod in ("numpy.core.multiarray", "numpy._core.multiarray"):
        allowed[(mod, "_reconstruct")] = multiarray._reconstruct
        allowed[(mod, "scalar")] = multiarray.scalar
    for name in ("FloatStorage", "DoubleStorage", "HalfStorage", "LongStorage", "IntStorage"):
        allowed[("torch", name)] = getattr(torch, name)
    return allowed


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file, source: Path):
        super().__init__(file)
        self.source = source
        self.table = _allowed()

    def find_class(self, module: str, name: str):
        found = self.table.get((module, name))
        if found is None:
            raise ColonMapperError(
                f"{self.source}: refusing to load '{module}.{name}': a canonical map holds "
                f"only node ids, frame names, image paths and descriptor tensors"
            )
        return found

    def persistent_load(self, pid):
        raise ColonMapperError(f"{self.source}: persistent ids are not part of a canonical map")


def read_public_map(path: str | Path) -> dict:
    """The authors' canonical map as a plain dict, read by the restricted unpickler."""
    path = Path(path)
    if not path.is_file():
        raise ColonMapperError(f"{path}: map file not found")
    try:
        with open(path, "rb") as f:
            data = _RestrictedUnpickler(f, path).load()
    except ColonMapperError:
        raise
    except Exception as e:  # truncated or not a pickle at all
        raise ColonMapperError(f"{path}: not a readable canonical map ({type(e).__name__}: {str(e)[:120]})") from None
    if not isinstance(data, dict) or not {"node_ids", "images", "descriptors"} <= set(data):
        raise NotACanonicalMap(f"{path}: not a canonical map (expected a dict with node_ids, images, descriptors)")
    return data


def is_public_map(path: str | Path) -> bool:
    """A pickle (protocol 2+) rather than a torch zip archive: what ``convert`` takes for a canonical map."""
    with open(path, "rb") as f:
        head = f.read(2)
    return len(head) == 2 and head[0] == 0x80 and head[1] >= 2


def _frame_id(image_path: str) -> int:
    m = re.search(r"(\d+)(?:_color)?\.\w+$", os.path.basename(str(image_path)))
    if not m:
        raise ValueError(image_path)
    return int(m.group(1))


def convert_public_map(
    src: str | Path,
    out: str | Path,
    fingerprint: str = "imported",
    sequence_root: str | None = None,
    overwrite: bool = False,
) -> Path:
    """Convert a canonical map once into this project's map file (``node_labels`` all ``none``: give the
    authors' node-range labels to ``map canonical=... node_labels=``). ``fingerprint``: the converted
    checkpoint whose descriptors these are (``colonmapper convert`` of their model), so that ``localize``
    accepts the map with it."""
    src = Path(src)
    data = read_public_map(src)
    ids = [int(i) for i in data["node_ids"]]
    if ids != list(range(len(ids))):
        raise ColonMapperError(f"{src}: node_ids are not 0..{len(ids) - 1} in order")
    descs, frames, paths = [], [], []
    for i, (imgs, d) in enumerate(zip(data["images"], data["descriptors"])):
        d = np.asarray(d.numpy() if hasattr(d, "numpy") else d, np.float32)
        if d.ndim != 2 or d.shape[1] != len(imgs):
            raise ColonMapperError(
                f"{src}: node {i} has {len(imgs)} images but descriptors of shape {d.shape} (expected (D, {len(imgs)}))"
            )
        descs.append(d.T)
        try:
            frames += [_frame_id(p) for p in imgs]
        except ValueError as e:
            raise ColonMapperError(f"{src}: node {i}: no frame number in image name '{e}'") from None
        paths += [str(p) for p in imgs]
    if len(descs) != len(ids):
        raise ColonMapperError(f"{src}: {len(ids)} node ids but {len(descs)} descriptor entries")
    desc = np.concatenate(descs)
    if not np.isfinite(desc).all():
        raise ColonMapperError(f"{src}: descriptors hold NaN or infinite values")
    norms = np.linalg.norm(desc, axis=1, keepdims=True)
    if (norms == 0).any():
        raise ColonMapperError(f"{src}: a descriptor is all zeros")
    if np.abs(norms - 1).max() > 1e-3:
        logger.warning("%s: descriptors are not unit length (%.3f..%.3f); normalised", src, norms.min(), norms.max())
    desc = desc / norms
    sizes = np.array([len(d) for d in descs])
    root = sequence_root or (os.path.commonpath(paths) if paths else "")
    rel = [os.path.relpath(p, root) if root else p for p in paths]
    n = len(ids)
    m = TopoMap(
        node_ptr=np.r_[0, np.cumsum(sizes)],
        image_frames=np.asarray(frames, np.int64),
        image_desc=desc,
        node_labels=np.array(["none"] * n),
        edges=np.stack([np.arange(n - 1), np.arange(1, n)], 1),
        fingerprint=fingerprint,
        sequence_root=str(root),
        image_paths=rel,
        params={"imported_from": str(src), "layout": "public-code pickle"},
    )
    return m.save(out, overwrite=overwrite)
