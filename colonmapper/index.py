"""A database index for top-k retrieval over unit-norm descriptors: exact (a matmul) or faiss (flat, IVF, HNSW).

Descriptors are compared by dot product (docs/DESIGN.md), so every index is an inner-product one. ``kind=auto``
is exact below ``crossover`` database rows and IVF above: the size from which IVF answered faster than exact search
(faiss's flat index, itself faster than the matmul) with top-1 and recall@1 >= 0.95 of exact search's
(``benchmarks/retrieval_scale.py``; the value is in conf/index.yaml).
GPU faiss is used when it is installed and a GPU is there (``gpu: auto``).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .conf import load_conf
from .errors import ColonMapperError

logger = logging.getLogger(__name__)

INDEX_KINDS = ("auto", "exact", "flat", "ivf", "hnsw")
QUERY_CHUNK = 1024  # queries per matmul: (chunk x database) similarities at once, 4 GB at 10^6 rows


def index_conf(conf: dict | None = None) -> dict:
    """``conf`` over conf/index.yaml, checked: the kind, the sizes and the search parameters."""
    base = load_conf("index")
    merged = {**base, **(conf or {})}
    for key in ("ivf", "hnsw"):
        merged[key] = {**base[key], **((conf or {}).get(key) or {})}
    if merged["kind"] not in INDEX_KINDS:
        raise ColonMapperError(f"index.kind={merged['kind']!r}: expected one of {', '.join(INDEX_KINDS)}")
    for key, value in (("crossover", merged["crossover"]), *((f"ivf.{k}", v) for k, v in merged["ivf"].items())):
        if value is not None and value != "auto" and (not isinstance(value, int) or value < 1):
            raise ColonMapperError(f"index.{key}={value!r}: expected a positive integer")
    if not isinstance(merged["k"], int) or merged["k"] < 1:
        raise ColonMapperError(f"index.k={merged['k']!r}: expected a positive integer")
    for k, v in merged["hnsw"].items():
        if not isinstance(v, int) or v < 1:
            raise ColonMapperError(f"index.hnsw.{k}={v!r}: expected a positive integer")
    if merged["gpu"] not in ("auto", True, False):
        raise ColonMapperError(f"index.gpu={merged['gpu']!r}: expected auto, true or false")
    if merged["gpu"] is True:
        _to_gpu(None, True)  # required and absent: refused here, before any frame is described
    return merged


def resolve_kind(size: int, conf: dict) -> str:
    """The index ``kind=auto`` means for a database of ``size`` rows."""
    if conf["kind"] != "auto":
        return str(conf["kind"])
    return "exact" if size < int(conf["crossover"]) else "ivf"


@dataclass
class Index:
    """A built index: ``search(queries, k)`` gives the k best database rows of each query, best first."""

    kind: str
    size: int
    dim: int
    _database: np.ndarray | None = None  # exact: the rows themselves
    _faiss: Any = None

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(scores (Q, k) float32, ids (Q, k) int64), best first; ids are -1 (score -inf) past the database."""
        q = np.ascontiguousarray(np.asarray(queries, np.float32).reshape(-1, self.dim))
        k = int(k)
        if k < 1:
            raise ColonMapperError(f"search: k={k}: expected at least 1")
        if self._faiss is not None:
            scores, ids = self._faiss.search(q, k)
            scores = np.where(ids < 0, -np.inf, scores).astype(np.float32)
            return scores, ids.astype(np.int64)
        return _exact_topk(q, self._database, k)

    def memory_bytes(self) -> int:
        """What the index holds in memory (the database rows for exact search; faiss's serialized size)."""
        if self._faiss is None:
            return int(self._database.nbytes)
        import faiss

        index = self._faiss
        if hasattr(faiss, "index_gpu_to_cpu") and "Gpu" in type(index).__name__:
            index = faiss.index_gpu_to_cpu(index)
        return int(faiss.serialize_index(index).nbytes)


def _exact_topk(q: np.ndarray, db: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    n = len(db)
    kk = min(k, n)
    scores = np.full((len(q), k), -np.inf, np.float32)
    ids = np.full((len(q), k), -1, np.int64)
    for i in range(0, len(q), QUERY_CHUNK):
        sim = q[i : i + QUERY_CHUNK] @ db.T
        top = np.argpartition(-sim, kk - 1, axis=1)[:, :kk] if kk < n else np.tile(np.arange(n), (len(sim), 1))
        part = np.take_along_axis(sim, top, 1)
        order = np.argsort(-part, axis=1, kind="stable")
        scores[i : i + len(sim), :kk] = np.take_along_axis(part, order, 1)
        ids[i : i + len(sim), :kk] = np.take_along_axis(top, order, 1)
    return scores, ids


def build_index(database: np.ndarray, conf: dict | None = None, seed: int = load_conf("common", "seed")) -> Index:
    """An index over ``database`` (N, D) rows, of ``conf['kind']`` (conf/index.yaml, merged and checked).

    Args:
        database: unit-norm descriptor rows.
        conf: overrides of conf/index.yaml (``kind``, ``crossover``, ``ivf.nlist`` / ``nprobe`` / ``train_size``,
            ``hnsw.m`` / ``ef_construction`` / ``ef_search``, ``gpu``).
        seed: IVF's k-means and its training sample.

    Returns:
        The :class:`Index`; ``kind`` says what ``auto`` chose.
    """
    conf = index_conf(conf)
    db = np.ascontiguousarray(np.asarray(database, np.float32))
    if db.ndim != 2 or len(db) == 0:
        raise ColonMapperError(f"build_index: expected (N, D) database rows with N >= 1, got shape {db.shape}")
    n, dim = db.shape
    kind = resolve_kind(n, conf)
    if kind == "exact":
        return Index(kind, n, dim, _database=db)
    import faiss  # a dependency already (NetVLAD's k-means, the handcrafted baseline)

    if kind == "flat":
        index = faiss.IndexFlatIP(dim)
    elif kind == "hnsw":
        hc = conf["hnsw"]
        index = faiss.IndexHNSWFlat(dim, int(hc["m"]), faiss.METRIC_INNER_PRODUCT)
        index.hnsw.efConstruction = int(hc["ef_construction"])
        index.hnsw.efSearch = int(hc["ef_search"])
    else:  # ivf
        ic = conf["ivf"]
        nlist = ivf_lists(n, ic["nlist"])
        quantizer = faiss.IndexFlatIP(dim)
        index = faiss.IndexIVFFlat(quantizer, dim, nlist, faiss.METRIC_INNER_PRODUCT)
        train = db
        limit = int(ic["train_size"]) * nlist
        if n > limit:  # k-means on a sample: enough points per list, and minutes less at 10^6 rows
            train = db[np.random.default_rng(seed).choice(n, limit, replace=False)]
        index.cp.seed = int(seed)
        index.train(train)
        index.nprobe = min(int(ic["nprobe"]), nlist)
    index = _to_gpu(index, conf["gpu"])
    index.add(db)
    logger.debug("index %s over %d x %d rows", kind, n, dim)
    return Index(kind, n, dim, _faiss=index)


def ivf_lists(size: int, nlist: int | str) -> int:
    """IVF's list count: ``nlist``, or for ``auto`` the power of two nearest sqrt(size) (at least 1, and at most
    one list per 39 rows, faiss's minimum for training)."""
    if nlist != "auto":
        return max(1, min(int(nlist), size))
    return max(1, min(2 ** round(math.log2(max(1.0, math.sqrt(size)))), size // 39 or 1))


def _to_gpu(index: Any, gpu: bool | str) -> Any:
    import faiss

    available = hasattr(faiss, "StandardGpuResources") and faiss.get_num_gpus() > 0
    if gpu is True and not available:
        raise ColonMapperError("index.gpu=true: faiss has no GPU here (install faiss-gpu on a machine with CUDA)")
    if available and gpu in (True, "auto") and index is not None:
        return faiss.index_cpu_to_gpu(faiss.StandardGpuResources(), 0, index)
    return index
