"""Triplet mining: positive pools with easy / semi-hard / hard choice, negatives from a pool by one matmul.

Per refresh: sample queries, a pool of up to 10 random covisible images per query, a negative pool;
describe the unique images once (large batches), compute query x pool similarities by one matmul, mask
what may not be a negative (covisible, same or linked cluster, unregistered, other-source), take top-k.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from colonmapper.conf import load_conf
from colonmapper.errors import ColonMapperError
from colonmapper.schema import NEGATIVE_SOURCES, POSITIVE_MODES

from .index import TrainIndex

_MINING = load_conf("mining/hard")  # conf/mining/hard.yaml: the default mining

logger = logging.getLogger(__name__)


@dataclass
class MinedTriplets:
    queries: np.ndarray  # (Q,) image indices
    positives: np.ndarray  # (Q,)
    negatives: np.ndarray  # (Q, k)
    pos_sim: np.ndarray  # (Q,)
    hardest_neg_sim: np.ndarray  # (Q,)


def sample_queries(
    index: TrainIndex, n: int, rng: np.random.Generator, labelled_share: float | None = None
) -> np.ndarray:
    """Queries from reconstructed frames that have at least one positive. ``labelled_share``: that share of the
    ``n`` drawn from the frames with a labelled positive (``positives.csv``, by hand or matcher-verified across
    entry and withdrawal), the rest from the others; None: every candidate equally likely (labelled frames are
    then a small share: a hundred of several hundred frames of one exploration)."""
    has_pos = np.diff(index.covisible.indptr) > 0
    cand = np.flatnonzero(index.registered & has_pos)
    if len(cand) == 0:
        raise ColonMapperError("no reconstructed frame has a covisible positive: check the covisibility files")
    if labelled_share is None:
        return rng.choice(cand, size=n, replace=len(cand) < n)
    if not 0.0 <= labelled_share <= 1.0:
        raise ColonMapperError(f"mining.labelled_share={labelled_share}: expected a share in [0, 1] or null")
    labelled = np.intersect1d(np.array(sorted(index.manual), np.int64), cand)
    if len(labelled) == 0:
        raise ColonMapperError(
            f"mining.labelled_share={labelled_share}: no frame has a labelled positive (positives.csv beside the "
            "covis files; colonmapper link link.positive_inliers=N writes matcher-verified ones)"
        )
    rest = np.setdiff1d(cand, labelled)
    k = int(round(labelled_share * n)) if len(rest) else n
    picked = [rng.choice(labelled, size=k, replace=len(labelled) < k)]
    if n - k:
        picked.append(rng.choice(rest, size=n - k, replace=len(rest) < n - k))
    return rng.permutation(np.concatenate(picked))


def positive_pools(
    index: TrainIndex, queries: np.ndarray, pool_size: int, rng: np.random.Generator
) -> list[np.ndarray]:
    """Up to ``pool_size`` random covisible images per query; a manual pair is its single labelled positive."""
    pools = []
    ind = index.covisible
    for q in queries:
        if int(q) in index.manual:
            pools.append(np.array([index.manual[int(q)]]))
            continue
        row = ind.indices[ind.indptr[q] : ind.indptr[q + 1]]
        pools.append(rng.choice(row, size=min(pool_size, len(row)), replace=False))
    return pools


def negative_pool(index: TrainIndex, size: int, rng: np.random.Generator) -> np.ndarray:
    cand = np.flatnonzero(index.registered)  # unreconstructed frames are never negatives
    return rng.choice(cand, size=min(size, len(cand)), replace=False)


def negative_mask(index: TrainIndex, queries: np.ndarray, pool: np.ndarray, source: str) -> np.ndarray:
    """(Q, P) True where pool image may be a negative of the query."""
    if source not in NEGATIVE_SOURCES:
        raise ColonMapperError(f"negatives.source='{source}': expected same, other or both")
    qs, ps = index.seq[queries][:, None], index.seq[pool][None, :]
    qc, pc = index.cluster[queries][:, None], index.cluster[pool][None, :]
    ok = np.ones((len(queries), len(pool)), bool)
    if source == "same":
        ok &= qs == ps
    elif source == "other":
        ok &= qs != ps
    ok &= ~((qs == ps) & (qc == pc))  # same cluster: not a negative
    # clusters linked to the query's (manual links) are never negatives
    for i, q in enumerate(queries):
        linked = index.linked.get(int(index.cluster[q]))
        if linked:
            ok[i] &= ~np.isin(index.cluster[pool], list(linked))
    cov = index.not_negative[queries][:, pool].toarray()  # sparse rows sliced: (Q, P)
    ok &= ~cov
    ok &= index.registered[pool][None, :]
    return ok


def top_up_pool(
    index: TrainIndex,
    queries: np.ndarray,
    pool: np.ndarray,
    ok: np.ndarray,
    k: int,
    extra: int,
    source: str,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``pool`` and its mask grown by up to ``extra`` candidates for each query with fewer than ``k`` admissible ones,
    and which queries have ``k`` (False: fewer in the whole index, e.g. a frame that sees most of its colon).

    A random pool over many sequences can hold too few frames of a query's own sequence for ``source=same`` (48
    patients, 96 sequences, a pool of 1500: about 16 a sequence, fewer once covisible frames are masked). Such a
    query draws more from the frames it admits; the new columns are admissible for it alone, so every other query's
    negatives are those of the pool as drawn, and a run that needed no top-up mines exactly as before.
    """
    keep = np.ones(len(queries), bool)
    short = np.flatnonzero(ok.sum(1) < k)
    if len(short) == 0:
        return pool, ok, keep
    registered = np.flatnonzero(index.registered)
    added: list[np.ndarray] = []
    served: list[int] = []
    for i in short:
        cand = np.setdiff1d(registered, np.concatenate([pool, *added]))
        cand = cand[negative_mask(index, queries[i : i + 1], cand, source)[0]]
        if int(ok[i].sum()) + len(cand) < k:
            keep[i] = False
            continue
        added.append(rng.choice(cand, size=min(extra, len(cand)), replace=False))
        served.append(int(i))
    grown = np.zeros((len(queries), sum(len(a) for a in added)), bool)
    start = 0
    for i, a in zip(served, added):
        grown[i, start : start + len(a)] = True
        start += len(a)
    return np.concatenate([pool, *added]), np.concatenate([ok, grown], axis=1), keep


def choose_positive(sims: np.ndarray, mode: str) -> int:
    """Index in the pool: easy = most similar, semihard = the median, hard = least similar."""
    if mode == "easy":
        return int(np.argmax(sims))
    if mode == "hard":
        return int(np.argmin(sims))
    if mode == "semihard":
        order = np.argsort(sims)
        return int(order[len(order) // 2])
    if mode == "random":
        return 0
    raise ColonMapperError(f"mining.positive='{mode}': expected one of {', '.join(POSITIVE_MODES)}")


def mine(
    index: TrainIndex,
    queries: np.ndarray,
    describe,
    rng: np.random.Generator,
    positive: str = _MINING["positive"],
    pos_pool: int = _MINING["pos_pool"],
    neg_pool: int = _MINING["neg_pool"],
    num_negatives: int = _MINING["num_negatives"],
    source: str = _MINING["negatives"]["source"],
    fp16: bool = False,
) -> MinedTriplets:
    """One refresh. ``describe(image_indices) -> (n, D)`` descriptors (one pass over the unique images)."""
    pools = positive_pools(index, queries, pos_pool, rng)
    npool = negative_pool(index, neg_pool, rng)
    k = num_negatives
    ok = negative_mask(index, queries, npool, source)
    npool, ok, keep = top_up_pool(index, queries, npool, ok, k, max(neg_pool, k), source, rng)
    if not keep.all():
        first = int(queries[np.flatnonzero(~keep)[0]])
        if not keep.any():
            raise ColonMapperError(
                f"query image {first}: fewer than {k} admissible negatives in the whole index, and so has every "
                f"other query; use negatives.source=both or more sequences/clusters"
            )
        logger.warning(
            "%d of %d queries (first: image %d) have fewer than %d admissible negatives (source=%s) in the whole "
            "index: left out of this refresh", int((~keep).sum()), len(queries), first, k, source
        )  # fmt: skip
        queries, ok = queries[keep], ok[keep]
        pools = [p for p, kept in zip(pools, keep) if kept]
    uniq = np.unique(np.concatenate([queries, npool, *pools]))
    bank = describe(uniq)
    if fp16:
        bank = bank.astype(np.float16)
    where = {int(u): i for i, u in enumerate(uniq)}
    qd = bank[[where[int(q)] for q in queries]].astype(np.float32)
    nd = bank[[where[int(p)] for p in npool]].astype(np.float32)
    sim = qd @ nd.T  # one matmul: queries x negative pool
    sim_masked = np.where(ok, sim, -np.inf)
    top = np.argpartition(-sim_masked, k - 1, axis=1)[:, :k]
    top_sims = np.take_along_axis(sim_masked, top, 1)
    order = np.argsort(-top_sims, axis=1)
    negatives = npool[np.take_along_axis(top, order, 1)]
    positives = np.zeros(len(queries), np.int64)
    pos_sim = np.zeros(len(queries), np.float32)
    for i, pool in enumerate(pools):
        s = bank[[where[int(p)] for p in pool]].astype(np.float32) @ qd[i]
        j = choose_positive(s, positive)
        positives[i], pos_sim[i] = pool[j], s[j]
    return MinedTriplets(queries, positives, negatives, pos_sim, np.take_along_axis(top_sims, order, 1)[:, 0])
