"""Files hloc reads as they are: global descriptors in HDF5 and ``name0 name1`` pairs lists.

hloc's ``pairs_from_retrieval`` lists an HDF5 file's images as the parents of its datasets and reads
``fd[name]["global_descriptor"]``; its ``parse_retrieval`` splits each pairs line on whitespace. Image names are
paths relative to the sequence root, as the COLMAP stage gives them to COLMAP, so the same names join the
descriptors, the pairs and a COLMAP model. h5py is the ``colonmapper[hloc]`` extra, imported where a file is read or written: the package works without it.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable

import numpy as np

from colonmapper.errors import ColonMapperError
from colonmapper.outputs import atomic_path, write_text_atomic

DESCRIPTOR_KEY = "global_descriptor"


def image_name(sequence, frame_id: int) -> str:
    """An image's name: its path relative to the sequence root (what COLMAP is given), or, for a video frame,
    ``<video stem>/<frame number, 6 digits>``."""
    path = sequence.image_path(int(frame_id))
    if path is None:
        return f"{Path(sequence.video_path).stem}/{int(frame_id):06d}"
    return Path(os.path.relpath(path, sequence.root)).as_posix()


def _h5py():
    try:
        import h5py  # the optional `hloc` extra
    except ImportError:
        raise ColonMapperError("hloc files need h5py: pip install 'colonmapper[hloc]'") from None
    return h5py


def write_global_descriptors(
    path: str | Path, names: list[str], descriptors: np.ndarray, overwrite: bool = False
) -> Path:
    """One group per image (its name; '/' nests groups as hloc's own files do), dataset ``global_descriptor``
    (float32, shape (D,)), written through a temporary file."""
    if len(names) != len(descriptors):
        raise ColonMapperError(f"{path}: {len(names)} names for {len(descriptors)} descriptors")
    if len(set(names)) != len(names):
        raise ColonMapperError(f"{path}: image names repeat; hloc keys descriptors by name")
    h5py = _h5py()
    with atomic_path(path, overwrite=overwrite) as tmp:
        with h5py.File(str(tmp), "w", libver="latest") as fd:
            for name, d in zip(names, np.asarray(descriptors, np.float32)):
                fd.create_group(name).create_dataset(DESCRIPTOR_KEY, data=d)
    return Path(path)


def read_global_descriptors(path: str | Path) -> tuple[list[str], np.ndarray]:
    """(names, descriptors) of an hloc global-descriptor file, names sorted as found."""
    h5py = _h5py()
    names: list[str] = []
    if not Path(path).is_file():
        raise ColonMapperError(f"{path}: file not found")
    if not h5py.is_hdf5(str(path)):
        raise ColonMapperError(f"{path}: not an HDF5 file (hloc's global descriptors are .h5)")
    with h5py.File(str(path), "r") as fd:

        def visit(_, obj):
            if isinstance(obj, h5py.Dataset) and obj.name.endswith("/" + DESCRIPTOR_KEY):
                names.append(obj.parent.name.strip("/"))

        fd.visititems(visit)
        desc = np.stack([fd[n][DESCRIPTOR_KEY][()] for n in names]) if names else np.zeros((0, 0), np.float32)
    return names, desc


def write_pairs(path: str | Path, pairs: Iterable[tuple[str, str]], overwrite: bool = True) -> Path:
    """hloc's pairs file: ``name0 name1`` per line (names must not hold whitespace: hloc splits on it)."""
    lines = []
    for a, b in pairs:
        if any(c.isspace() for c in a + b):
            raise ColonMapperError(
                f"{path}: image name with whitespace ({a!r} / {b!r}) cannot go in an hloc pairs file"
            )
        lines.append(f"{a} {b}")
    return write_text_atomic(path, "\n".join(lines) + ("\n" if lines else ""), overwrite)


def read_pairs(path: str | Path) -> list[tuple[str, str]]:
    out = []
    for line in Path(path).read_text().splitlines():
        if line.strip():
            a, b = line.split()
            out.append((a, b))
    return out
