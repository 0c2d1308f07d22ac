"""The map file: versioned, no pickle (npz arrays + a JSON header), bound to its descriptor model.

Arrays: ``node_ptr`` (n+1) offsets into the per-image arrays ``image_frames`` and ``image_desc`` (M, D);
``node_labels`` (n,) region labels; ``edges`` (E, 2); ``header`` a JSON string with format, version,
the sequence root, image paths relative to it, the model fingerprint and the mapping parameters.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from colonmapper.data import REGIONS
from colonmapper.errors import ColonMapperError
from colonmapper.outputs import load_npz, save_npz_atomic

FORMAT, VERSION = "colonmapper-map", 1


@dataclass
class TopoMap:
    node_ptr: np.ndarray
    image_frames: np.ndarray
    image_desc: np.ndarray
    node_labels: np.ndarray
    edges: np.ndarray
    fingerprint: str
    sequence_root: str = ""
    image_paths: list[str] = field(default_factory=list)
    params: dict = field(default_factory=dict)

    @property
    def num_nodes(self) -> int:
        return len(self.node_ptr) - 1

    def node_frames(self, i: int) -> np.ndarray:
        return self.image_frames[self.node_ptr[i] : self.node_ptr[i + 1]]

    def node_descriptors(self) -> list[np.ndarray]:
        return [self.image_desc[self.node_ptr[i] : self.node_ptr[i + 1]] for i in range(self.num_nodes)]

    def save(self, path: str | Path, overwrite: bool = False) -> Path:
        header = {
            "format": FORMAT,
            "version": VERSION,
            "fingerprint": self.fingerprint,
            "sequence_root": self.sequence_root,
            "image_paths": self.image_paths,
            "params": self.params,
        }
        return save_npz_atomic(
            path,
            overwrite=overwrite,
            node_ptr=self.node_ptr.astype(np.int64),
            image_frames=self.image_frames.astype(np.int64),
            image_desc=self.image_desc.astype(np.float32),
            node_labels=np.asarray(self.node_labels, dtype="U16"),
            edges=np.asarray(self.edges, np.int64).reshape(-1, 2),
            header=np.array(json.dumps(header)),
        )


def load_map(path: str | Path, fingerprint: str | None = None) -> TopoMap:
    """Load a map; with ``fingerprint`` (the model that will query it), a different model is an error."""
    z = load_npz(path)
    if "header" not in z:
        raise ColonMapperError(f"{path}: not a colonmapper map")
    header = check_map_header(z["header"], path)
    if fingerprint is not None and header["fingerprint"] != fingerprint:
        raise ColonMapperError(
            f"{path}: map was built with descriptor model {header['fingerprint']}, not {fingerprint};"
            f" re-extract it with 'colonmapper map canonical=...' for this model"
        )
    check_map_arrays(z, path)
    return TopoMap(
        z["node_ptr"],
        z["image_frames"],
        z["image_desc"],
        z["node_labels"],
        z["edges"],
        header["fingerprint"],
        header.get("sequence_root", ""),
        header.get("image_paths", []),
        header.get("params", {}),
    )


def check_map_header(raw: np.ndarray, path: str | Path) -> dict:
    """The header as a dict with a format, an integer version this code reads and a fingerprint, or one line."""
    try:
        header = json.loads(str(raw))
    except ValueError:
        raise ColonMapperError(f"{path}: map header is not JSON") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise ColonMapperError(f"{path}: not a colonmapper map")
    version = header.get("version", 0)
    if isinstance(version, bool) or not isinstance(version, int):
        raise ColonMapperError(f"{path}: map version {version!r} is not an integer")
    if version > VERSION:
        raise ColonMapperError(f"{path}: map version {version} is newer than this code")
    if not isinstance(header.get("fingerprint"), str) or not header["fingerprint"]:
        raise ColonMapperError(f"{path}: map header names no descriptor model (fingerprint)")
    for key, kind in (("sequence_root", str), ("image_paths", list), ("params", dict)):
        if key in header and not isinstance(header[key], kind):
            raise ColonMapperError(f"{path}: map header's {key} is not a {kind.__name__}")
    return header


MAP_ARRAYS = ("node_ptr", "image_frames", "image_desc", "node_labels", "edges")


def check_map_arrays(z: dict[str, np.ndarray], path: str | Path) -> None:
    """Refuse a map whose arrays do not describe a map: a localization on them would be silently wrong."""
    missing = [k for k in MAP_ARRAYS if k not in z]
    if missing:
        raise ColonMapperError(f"{path}: map has no {', '.join(missing)} array")
    ptr, desc = np.asarray(z["node_ptr"]), np.asarray(z["image_desc"])
    if desc.ndim != 2 or len(desc) == 0:
        raise ColonMapperError(f"{path}: image_desc must be (images, dim), got shape {desc.shape}")
    n_img = len(desc)
    if (
        ptr.ndim != 1
        or len(ptr) < 2
        or not np.issubdtype(ptr.dtype, np.integer)
        or ptr[0] != 0
        or ptr[-1] != n_img
        or np.any(np.diff(ptr) <= 0)
    ):
        raise ColonMapperError(
            f"{path}: node_ptr {ptr.tolist()[:8]} is not increasing offsets from 0 to the {n_img} images"
        )
    if len(z["image_frames"]) != n_img or len(z["node_labels"]) != len(ptr) - 1:
        raise ColonMapperError(
            f"{path}: {len(z['image_frames'])} image frames and {len(z['node_labels'])} node labels "
            f"for {n_img} descriptors and {len(ptr) - 1} nodes"
        )
    if not np.all(np.isfinite(desc)):
        raise ColonMapperError(f"{path}: {int((~np.isfinite(desc)).any(1).sum())} image descriptors hold NaN or inf")
    norms = np.linalg.norm(desc.astype(np.float64), axis=1)  # float64: a float32 square overflows at 1e20
    if np.any(norms < 1e-6):
        raise ColonMapperError(f"{path}: {int((norms < 1e-6).sum())} image descriptors are all zero")
    off = np.abs(norms - 1) > 1e-2  # the contract: L2-normalised rows compared by dot product
    if np.any(off):
        raise ColonMapperError(
            f"{path}: {int(off.sum())} image descriptors are not L2-normalised (norm {float(norms[off][0]):.3g})"
        )
    unknown = sorted(set(np.asarray(z["node_labels"]).astype(str).tolist()) - set(REGIONS))
    if unknown:
        raise ColonMapperError(
            f"{path}: node label '{unknown[0][:40]}' is not a region ({', '.join(REGIONS)}); map annotator text "
            f"with label_map="
        )
    edges = np.asarray(z["edges"]).reshape(-1, 2)
    if len(edges) and (edges.min() < 0 or edges.max() >= len(ptr) - 1):
        raise ColonMapperError(f"{path}: edges name nodes outside 0..{len(ptr) - 2}")


def relative_image_paths(sequence, frames: np.ndarray) -> list[str]:
    """Each frame's image path relative to the sequence root, as the map header stores it ("" for a video)."""
    root = Path(sequence.root)
    out = []
    for f in frames:
        path = sequence.image_path(int(f))
        out.append(os.path.relpath(path, root) if path else "")
    return out


def node_labels_by_majority(node_frames: list[np.ndarray], frame_labels: dict[int, str]) -> list[str]:
    """Region of each node by majority of its frames' ground-truth labels (ignoring none where possible)."""
    out = []
    for frames in node_frames:
        labs = [frame_labels.get(int(f), "none") for f in frames]
        real = [l for l in labs if l != "none"] or labs
        vals, counts = np.unique(real, return_counts=True)
        out.append(str(vals[np.argmax(counts)]))
    return out
