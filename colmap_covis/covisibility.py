"""Covisibility files: frame -> cluster, and covisible pairs with their number of shared 3D points.

One ``covis.npz`` per sequence (what mining reads), arrays:

- ``frame_ids`` (N,) every frame considered, in sequence order;
- ``cluster`` (N,) the reconstruction ("cluster") each frame is registered in, -1 if none;
- ``pairs`` (P, 2) frame ids i < j of covisible frames (same cluster, >= ``min_shared_points`` shared points);
- ``shared`` (P,) shared 3D points (ground truth: the coverage overlap in percent);
- ``sequence`` the sequence root; ``source`` ``colmap`` or ``groundtruth``.

Manual links, CSV beside it: ``positives.csv`` (``query_frame,positive_frame``) and
``cluster_links.csv`` (``cluster_a,cluster_b``): linked clusters are never negatives of each other.

Pairs across two sequences (two explorations of one patient) go in a ``cross_covis.npz``: ``sequences`` (the
two roots), ``pairs`` (P, 2) frame ids (first sequence, second sequence), ``shared``, ``source``. The phantom's
ground truth gives them (:func:`groundtruth_cross_covis`); for real data they are a person's labelled pairs.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from colonmapper.conf import load_conf
from colonmapper.errors import ColonMapperError
from colonmapper.outputs import load_npz, save_npz_atomic, write_text_atomic
from colonmapper.phantom import covisibility, load_coverage, paired_covisibility

_MIN_SHARED_POINTS = load_conf("covis", "colmap.min_shared_points")  # the paper: one shared 3D point


def covisible_pairs(
    image_frames: np.ndarray, image_points: list[np.ndarray], min_shared_points: int = _MIN_SHARED_POINTS
) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of images sharing 3D points by one sparse product (images x points) @ (points x images)."""
    if len(image_frames) < 2:
        return np.zeros((0, 2), np.int64), np.zeros(0, np.int32)
    rows = np.repeat(np.arange(len(image_points)), [len(p) for p in image_points])
    cols = np.concatenate(image_points) if image_points else np.zeros(0, np.int64)
    _, cols = np.unique(cols, return_inverse=True)
    inc = sp.csr_matrix(
        (np.ones(len(rows), np.int32), (rows, cols)), shape=(len(image_points), cols.max() + 1 if len(cols) else 0)
    )
    inc.data[:] = 1  # an image observes a point at most once
    co = sp.triu(inc @ inc.T, k=1).tocoo()
    keep = co.data >= min_shared_points
    a, b = image_frames[co.row[keep]], image_frames[co.col[keep]]
    pairs = np.stack([np.minimum(a, b), np.maximum(a, b)], 1).astype(np.int64)
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    return pairs[order], co.data[keep][order].astype(np.int32)


def observations(rec) -> dict[str, np.ndarray]:
    """Image name -> ids of the 3D points it observes, for one pycolmap reconstruction (registered images)."""
    out = {}
    for image_id in rec.reg_image_ids():
        im = rec.image(image_id)
        out[im.name] = np.array([p.point3D_id for p in im.points2D if p.has_point3D()], np.int64)
    return out


def from_reconstructions(
    recs: dict, name_to_frame: dict[str, int], all_frames: np.ndarray, min_shared_points: int = _MIN_SHARED_POINTS
) -> dict:
    """Covisibility of pycolmap reconstructions (one cluster per reconstruction)."""
    return from_observations(
        {c: observations(rec) for c, rec in recs.items()}, name_to_frame, all_frames, min_shared_points
    )


def from_observations(
    models: dict[int, dict[str, np.ndarray]],
    name_to_frame: dict[str, int],
    all_frames: np.ndarray,
    min_shared_points: int = _MIN_SHARED_POINTS,
) -> dict:
    """Covisibility of COLMAP models given as {model index: {image name: observed 3D point ids}}."""
    cluster = np.full(len(all_frames), -1, np.int64)
    pos = {int(f): i for i, f in enumerate(all_frames)}
    pairs, shared = [], []
    # COLMAP may register an image in a small early model and again in a later big one: the biggest model
    # owns it (cluster id = that model's sparse/N index); pairs are kept from every model, deduplicated
    for c, images in sorted(models.items(), key=lambda kv: (-len(kv[1]), kv[0])):
        frames, points = [], []
        for name, pts in images.items():
            f = name_to_frame.get(name)
            if f is None:
                continue
            frames.append(f)
            points.append(pts)
            if cluster[pos[f]] < 0:
                cluster[pos[f]] = c
        p, s = covisible_pairs(np.array(frames, np.int64), points, min_shared_points)
        pairs.append(p)
        shared.append(s)
    pairs = np.concatenate(pairs) if pairs else np.zeros((0, 2), np.int64)
    shared = np.concatenate(shared) if shared else np.zeros(0, np.int32)
    if len(pairs):
        order = np.lexsort((-shared, pairs[:, 1], pairs[:, 0]))
        pairs, shared = pairs[order], shared[order]
        first = np.r_[True, np.any(pairs[1:] != pairs[:-1], axis=1)]
        pairs, shared = pairs[first], shared[first]
    return {"frame_ids": np.asarray(all_frames, np.int64), "cluster": cluster, "pairs": pairs, "shared": shared}


def groundtruth_covis(seq_dir: str | Path, overlap: float = 0.02) -> dict:
    """The same format from geometry (phantom coverage).

    Every pair that sees common tissue (overlap >= ``overlap``) is stored, with ``shared`` the overlap in
    percent: mining takes positives above its ``gt_min_overlap`` and never takes any stored pair as a
    negative. Each frame that sees tissue is its own cluster (geometry needs no clusters to rule out
    false negatives); frames that see nothing are unregistered (-1).
    """

    ids, occ = load_coverage(seq_dir, min_fraction=0.001)
    ov = covisibility(occ, occ)
    iu = np.triu_indices(len(ids), k=1)
    keep = ov[iu] >= overlap
    pairs = np.stack([ids[iu[0][keep]], ids[iu[1][keep]]], 1)
    cluster = np.where(occ.any(1), np.arange(len(ids)), -1)
    return {
        "frame_ids": ids,
        "cluster": cluster,
        "pairs": pairs,
        "shared": np.round(ov[iu][keep] * 100).astype(np.int32),
    }


def groundtruth_cross_covis(seq_a: str | Path, seq_b: str | Path, overlap: float = 0.02) -> dict:
    """Covisible pairs between two phantom sequences of one patient (material coordinates are shared)."""

    ids_a, occ_a = load_coverage(seq_a, min_fraction=0.001)
    ids_b, occ_b = load_coverage(seq_b, min_fraction=0.001)
    ov = covisibility(occ_a, occ_b)
    ia, ib = np.nonzero(ov >= overlap)
    return {
        "sequences": [str(seq_a), str(seq_b)],
        "pairs": np.stack([ids_a[ia], ids_b[ib]], 1).reshape(-1, 2),
        "shared": np.round(ov[ia, ib] * 100).astype(np.int32),
    }


def save_cross_covis(path: str | Path, cross: dict, source: str, overwrite: bool = True) -> Path:
    return save_npz_atomic(
        path,
        overwrite=overwrite,
        sequences=np.array([str(v) for v in cross["sequences"]]),
        pairs=np.asarray(cross["pairs"], np.int64).reshape(-1, 2),
        shared=np.asarray(cross["shared"]),
        source=np.array(source),
    )


def load_cross_covis(path: str | Path) -> dict:
    z = load_npz(path)
    for k in ("sequences", "pairs", "shared"):
        if k not in z:
            raise ColonMapperError(f"{path}: not a cross-sequence covisibility file (no '{k}')")
    if np.asarray(z["sequences"]).ndim != 1 or len(z["sequences"]) != 2:
        raise ColonMapperError(f"{path}: expected 2 sequences, got {np.asarray(z['sequences']).size}")
    pairs, shared = np.asarray(z["pairs"]), np.asarray(z["shared"])
    if pairs.ndim != 2 or pairs.shape[1] != 2 or (pairs.size and not np.issubdtype(pairs.dtype, np.integer)):
        raise ColonMapperError(
            f"{path}: pairs must be an (n, 2) integer array of frame ids, got {pairs.dtype} {pairs.shape}"
        )
    if shared.ndim != 1 or len(shared) != len(pairs):
        raise ColonMapperError(f"{path}: {shared.size} shared values for {len(pairs)} pairs")
    if not np.issubdtype(shared.dtype, np.number) or not np.all(np.isfinite(shared.astype(np.float64))):
        raise ColonMapperError(f"{path}: shared holds NaN, infinite or non-numeric values")
    return {
        "sequences": [str(v) for v in z["sequences"]],
        "pairs": pairs,
        "shared": shared,
        "source": str(z.get("source", "")),
    }


def save_covis(path: str | Path, covis: dict, sequence: str, source: str, overwrite: bool = True) -> Path:
    return save_npz_atomic(
        path,
        overwrite=overwrite,
        frame_ids=covis["frame_ids"],
        cluster=covis["cluster"],
        pairs=covis["pairs"].reshape(-1, 2),
        shared=covis["shared"],
        sequence=np.array(str(sequence)),
        source=np.array(source),
    )


def load_covis(path: str | Path) -> dict:
    z = load_npz(path)
    for k in ("frame_ids", "cluster", "pairs", "shared"):
        if k not in z:
            raise ColonMapperError(f"{path}: not a covisibility file (no '{k}')")
    if "sequence" not in z or not str(z["sequence"]):
        raise ColonMapperError(f"{path}: no 'sequence' entry: the folder of the images it covers is not recorded")
    out = dict(z)
    out["sequence"] = str(z.get("sequence", ""))
    out["source"] = str(z.get("source", ""))
    _check_covis(path, out)
    return out


def _check_covis(path: str | Path, cv: dict) -> None:
    """Every array agrees with the frames: one cluster per frame, unique frames, pairs of listed frames."""
    ids = np.asarray(cv["frame_ids"]).ravel()
    if len(np.unique(ids)) != len(ids):
        dup = int(ids[np.flatnonzero(np.bincount(np.unique(ids, return_inverse=True)[1]) > 1)[0]])
        raise ColonMapperError(f"{path}: frame {dup} is listed twice in frame_ids")
    if len(np.asarray(cv["cluster"]).ravel()) != len(ids):
        raise ColonMapperError(
            f"{path}: {len(np.asarray(cv['cluster']).ravel())} cluster entries for {len(ids)} frames"
        )
    pairs = np.asarray(cv["pairs"])
    if pairs.size % 2 or (pairs.ndim == 2 and pairs.shape[1] != 2):
        raise ColonMapperError(f"{path}: pairs must be an (n, 2) array of frame ids, got shape {pairs.shape}")
    pairs = pairs.reshape(-1, 2)
    if len(np.asarray(cv["shared"]).ravel()) != len(pairs):
        raise ColonMapperError(f"{path}: {len(np.asarray(cv['shared']).ravel())} shared counts for {len(pairs)} pairs")
    unknown = ~np.isin(pairs, ids)
    if unknown.any():
        row = int(np.flatnonzero(unknown.any(1))[0])
        raise ColonMapperError(f"{path}: pair {row} ({pairs[row, 0]}, {pairs[row, 1]}) names a frame not in frame_ids")
    cv["pairs"] = pairs


def read_positive_pairs(path: str | Path, missing_ok: bool = False) -> list[tuple[int, int]]:
    return _read_int_pairs(path, ("query_frame", "positive_frame"), missing_ok)


def read_cluster_links(path: str | Path, missing_ok: bool = False) -> list[tuple[int, int]]:
    return _read_int_pairs(path, ("cluster_a", "cluster_b"), missing_ok)


def _read_int_pairs(path, header: tuple[str, str], missing_ok: bool) -> list[tuple[int, int]]:
    path = Path(path)
    if not path.is_file():
        if missing_ok:
            return []
        raise ColonMapperError(f"{path}: file not found")
    out = []
    try:
        text = path.read_bytes().decode("utf-8-sig")  # a spreadsheet's UTF-8 export starts with a BOM
    except UnicodeDecodeError:
        raise ColonMapperError(f"{path}: not UTF-8 text (save the CSV as UTF-8)") from None
    r = csv.reader(text.splitlines())
    h = next(r, None)
    if h is None or tuple(x.strip() for x in h[:2]) != header:
        raise ColonMapperError(f"{path}: expected a CSV with header '{','.join(header)}'")
    for lineno, row in enumerate(r, start=2):
        if not row:
            continue
        try:
            out.append((int(row[0]), int(row[1])))
        except (ValueError, IndexError):
            raise ColonMapperError(f"{path}:{lineno}: expected two integers") from None
    return out


def write_pairs_csv(path: str | Path, pairs, header: tuple[str, str], overwrite: bool = True) -> Path:
    text = ",".join(header) + "\n" + "".join(f"{int(a)},{int(b)}\n" for a, b in pairs)
    return write_text_atomic(path, text, overwrite=overwrite)


def linked_clusters(links: list[tuple[int, int]]) -> dict[int, set[int]]:
    """Connected components of the cluster-link graph: a cluster is linked to every cluster in its component."""
    parent: dict[int, int] = {}

    def find(x):
        parent.setdefault(x, x)
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for a, b in links:
        parent[find(a)] = find(b)
    comps: dict[int, set[int]] = {}
    for x in list(parent):
        comps.setdefault(find(x), set()).add(x)
    return {x: comps[find(x)] for x in parent}


def cluster_overlap_from_groundtruth(covis: dict, seq_dir: str | Path) -> dict[tuple[int, int], float]:
    """Each cluster pair's ground-truth tissue overlap (phantom, C3VD): the most any frame of one shares with any
    frame of the other, in [0, 1], keyed (a, b) with a < b."""
    ids, occ = load_coverage(seq_dir)
    pos = {int(f): i for i, f in enumerate(ids)}
    reg = covis["cluster"] >= 0
    frames, cl = covis["frame_ids"][reg], covis["cluster"][reg]
    rows = np.array([pos[int(f)] for f in frames])
    ov = covisibility(occ[rows], occ[rows])
    us = np.unique(cl)
    return {(int(a), int(b)): float(ov[np.ix_(cl == a, cl == b)].max()) for i, a in enumerate(us) for b in us[i + 1 :]}


def cluster_links_from_groundtruth(covis: dict, seq_dir: str | Path, overlap: float = 0.3) -> list[tuple[int, int]]:
    """Cluster pairs that see the same tissue by ground truth (phantom, C3VD): what a person would link by hand.

    Used where ground truth exists to stand in for manual labelling, so that the same place reconstructed
    twice (entry and withdrawal) is never mined as a negative of itself.
    """
    return [pair for pair, v in cluster_overlap_from_groundtruth(covis, seq_dir).items() if v >= overlap]


def pair_overlap_from_groundtruth(seq_dir: str | Path, pairs: list[tuple[int, int]]) -> np.ndarray:
    """Ground-truth tissue overlap in [0, 1] of each frame pair of one sequence (phantom, C3VD): how a pair
    labelled without ground truth (matcher-verified ``positives.csv``) is checked."""
    ids, occ = load_coverage(seq_dir)
    pos = {int(f): i for i, f in enumerate(ids)}
    missing = [f for pair in pairs for f in pair if int(f) not in pos]
    if missing:
        raise ColonMapperError(f"{Path(seq_dir) / 'coverage.npz'}: no coverage of frame {missing[0]}")
    return paired_covisibility(occ[[pos[int(x)] for x, _ in pairs]], occ[[pos[int(y)] for _, y in pairs]])
