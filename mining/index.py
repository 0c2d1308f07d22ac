"""The training image index over several sequences: clusters, covisibility and manual links as sparse masks."""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from colonmapper.colmap_covis import (
    linked_clusters,
    load_covis,
    load_cross_covis,
    read_cluster_links,
    read_positive_pairs,
)
from colonmapper.conf import load_conf
from colonmapper.errors import ColonMapperError
from colonmapper.schema import POSITIVE_SOURCES

_MINING = load_conf("mining/hard")  # conf/mining/hard.yaml: the thresholds of a positive

logger = logging.getLogger(__name__)


@dataclass
class TrainIndex:
    """Every image of the training sequences, indexed 0..N-1.

    ``covisible`` (N x N, sparse, symmetric): positives (same cluster, >= min_shared points, or manual pairs).
    ``cluster``: global cluster id (-1 unregistered); ``linked[c]``: clusters linked to c (incl. c).
    """

    sequences: list[str]
    seq: np.ndarray
    frame: np.ndarray
    cluster: np.ndarray
    covisible: sp.csr_matrix
    not_negative: sp.csr_matrix  # every stored pair: never a negative, even if too weak to be a positive
    manual: dict[int, int]  # query image -> its single labelled positive
    linked: dict[int, set[int]]

    @property
    def registered(self) -> np.ndarray:
        return self.cluster >= 0

    def __len__(self) -> int:
        return len(self.frame)


def labelled_beside(path: str | Path, pos: dict[int, int], n_clusters: int) -> tuple[list, dict[int, int]]:
    """What a person labelled beside a covisibility file: its ``cluster_links.csv`` (clusters of one place) and
    ``positives.csv`` (frame pairs, as index rows through ``pos``), checked against the file."""
    folder = Path(path).parent
    links = read_cluster_links(folder / "cluster_links.csv", missing_ok=True)
    if links:  # said, so that a user knows the links were (or were not) used
        logger.info("%s: %d cluster links read (their clusters are never each other's negatives)",
                    folder / "cluster_links.csv", len(links))  # fmt: skip
    bad = [(a, b) for a, b in links if not (0 <= a < n_clusters and 0 <= b < n_clusters)]
    if bad:
        raise ColonMapperError(
            f"{folder / 'cluster_links.csv'}: link {bad[0][0]},{bad[0][1]} names a cluster that {path} does not "
            f"have (its clusters are 0..{n_clusters - 1})"
        )
    manual = {}
    for q, pp in read_positive_pairs(folder / "positives.csv", missing_ok=True):
        if q not in pos or pp not in pos:
            raise ColonMapperError(f"{folder / 'positives.csv'}: frame {q if q not in pos else pp} not in {path}")
        manual[pos[q]] = pos[pp]
    return links, manual


def cross_rows(path, cx: dict, where: dict[str, int], starts: np.ndarray, frames: list) -> tuple[np.ndarray, ...]:
    """The index rows of a cross-sequence file's pairs (its two sequences must be training sequences)."""
    idx = []
    for root in cx["sequences"]:
        s = where.get(str(Path(root).resolve()))
        if s is None:
            raise ColonMapperError(f"{path}: sequence {root} is not among the training sequences")
        idx.append({int(f): int(starts[s]) + i for i, f in enumerate(frames[s])})
    try:
        ia = np.array([idx[0][int(a)] for a in cx["pairs"][:, 0]], np.int64)
        ib = np.array([idx[1][int(b)] for b in cx["pairs"][:, 1]], np.int64)
    except KeyError as e:
        raise ColonMapperError(f"{path}: frame {e.args[0]} is not in its sequence's covisibility file") from None
    return ia, ib


def build_index(
    covis_files: list[str | Path],
    min_shared_points: int = _MINING["min_shared_points"],
    gt_min_overlap: int = _MINING["gt_min_overlap"],
    cross_files: list[str | Path] = (),
) -> TrainIndex:
    """``min_shared_points`` for COLMAP files; ground-truth files store overlap percent, positives from ``gt_min_overlap``.

    ``cross_files``: pairs across two of the training sequences (``cross_covis.npz``): positives where strong
    enough, never negatives.
    """
    seqs, seq_ids, frames, clusters, rows, cols = [], [], [], [], [], []
    all_rows, all_cols = [], []
    manual: dict[int, int] = {}
    all_links: list[tuple[int, int]] = []
    offset, c_offset = 0, 0
    for s, path in enumerate(covis_files):
        cv = load_covis(path)
        ids = cv["frame_ids"]
        pos = {int(f): offset + i for i, f in enumerate(ids)}
        cl = cv["cluster"].astype(np.int64)
        n_cl = int(cl.max()) + 1 if (cl >= 0).any() else 0
        clusters.append(np.where(cl >= 0, cl + c_offset, -1))
        thr = gt_min_overlap if cv["source"] == "groundtruth" else min_shared_points
        ia = np.array([pos[int(a)] for a in cv["pairs"][:, 0]], np.int64)
        ib = np.array([pos[int(b)] for b in cv["pairs"][:, 1]], np.int64)
        keep = cv["shared"] >= thr
        rows.append(ia[keep])
        cols.append(ib[keep])
        all_rows.append(ia)
        all_cols.append(ib)
        links, pairs = labelled_beside(path, pos, n_cl)
        all_links += [(a + c_offset, b + c_offset) for a, b in links]
        manual.update(pairs)
        seqs.append(cv["sequence"])
        seq_ids.append(np.full(len(ids), s))
        frames.append(ids)
        offset += len(ids)
        c_offset += n_cl
    n = offset
    where = {str(Path(q).resolve()): i for i, q in enumerate(seqs)}
    starts = np.r_[0, np.cumsum([len(f) for f in frames])]
    for path in cross_files:
        cx = load_cross_covis(path)
        ia, ib = cross_rows(path, cx, where, starts, frames)
        thr = gt_min_overlap if cx["source"] == "groundtruth" else min_shared_points
        keep = cx["shared"] >= thr
        rows.append(ia[keep])
        cols.append(ib[keep])
        all_rows.append(ia)
        all_cols.append(ib)
    r = np.concatenate(rows) if rows else np.zeros(0, np.int64)
    c = np.concatenate(cols) if cols else np.zeros(0, np.int64)
    mr = np.array(list(manual.keys()), np.int64)
    mc = np.array(list(manual.values()), np.int64)
    r, c = np.r_[r, mr], np.r_[c, mc]
    cov = _sym(r, c, n)
    ar, ac = np.concatenate(all_rows), np.concatenate(all_cols)
    notneg = _sym(np.r_[ar, mr], np.r_[ac, mc], n)
    return TrainIndex(
        seqs,
        np.concatenate(seq_ids),
        np.concatenate(frames),
        np.concatenate(clusters),
        cov,
        notneg,
        manual,
        linked_clusters(all_links),
    )


def restrict_positives(index: TrainIndex, source: str) -> TrainIndex:
    """The index with positives only from ``source``: ``any`` sequence, or only an ``other`` sequence than the query's.

    ``other`` trains for what cross-sequence retrieval asks (a place seen again in another exploration): within one
    exploration the most similar covisible image is the next frame, nearly the same picture, so an easy positive
    teaches little about the change between explorations. Pairs it drops stay non-negatives; a frame without a
    positive in another sequence is no longer a query.
    """
    if source not in POSITIVE_SOURCES:
        raise ColonMapperError(f"mining.positive_source='{source}': expected one of {', '.join(POSITIVE_SOURCES)}")
    if source == "any":
        return index
    cov = index.covisible.tocoo()
    keep = index.seq[cov.row] != index.seq[cov.col]
    if not keep.any():
        raise ColonMapperError(
            "mining.positive_source=other: no training image has a covisible image in another sequence; pass "
            "cross-sequence covisibility (data.cross_covis) or use positive_source=any"
        )
    other = sp.csr_matrix((cov.data[keep], (cov.row[keep], cov.col[keep])), shape=cov.shape)
    manual = {q: p for q, p in index.manual.items() if index.seq[q] != index.seq[p]}
    has = np.diff(other.indptr) > 0
    logger.info(
        "positives from other sequences only: %d of %d images have one (%d of %d pairs kept)",
        int(has.sum()), len(index), int(keep.sum()) // 2, cov.nnz // 2,
    )  # fmt: skip
    return dataclasses.replace(index, covisible=other, manual=manual)


def _sym(r: np.ndarray, c: np.ndarray, n: int) -> sp.csr_matrix:
    m = sp.csr_matrix((np.ones(2 * len(r), bool), (np.r_[r, c], np.r_[c, r])), shape=(n, n))
    m.setdiag(False)
    m.eliminate_zeros()
    return m
