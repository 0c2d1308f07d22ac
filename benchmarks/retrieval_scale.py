"""Retrieval at scale: the exact matmul against faiss's flat, IVF and HNSW indexes, 2 x 10^3 .. 10^6 database rows.

The queries and the true places are a phantom patient's: exploration 1's frames against exploration 0's, described
by the shipped backbone, with ground-truth positives (``colonmapper benchmark protocol=groundtruth``). The rest of
each database is distractors: random walks (one per 800-frame "video") drawn from a Gaussian fitted to the
phantom's database descriptors, so that they lie where real descriptors do. Every index answers the same queries
in the same run; each row gives its query time against the matmul's (speedup), its memory, how often its top-1 is
exact search's, and the task's recall@1 / mAP@100 as ratios of exact search's.

    python benchmarks/retrieval_scale.py [--sizes 2000,5000,...,1000000] [--hnsw-max 1000000] [--kinds exact,flat,ivf,hnsw]

Writes benchmarks/results/retrieval_scale.json; the crossover it reports is conf/index.yaml's ``crossover``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402

from colonmapper.index import build_index  # noqa: E402
from colonmapper.models import load_store  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".cache" / "retrieval_scale"
K = 100  # the retrieved list mAP@K is computed over
VIDEO = 800  # distractor frames per random walk
MIN_RECALL_RATIO, MIN_SPEEDUP = 0.95, 10.0  # what an index must reach to replace the matmul


def _cli(*args: str) -> None:
    r = subprocess.run([sys.executable, "-m", "colonmapper.cli", *args], capture_output=True, text=True)
    if r.returncode:
        raise SystemExit(f"colonmapper {' '.join(args)} failed:\n{r.stderr[-2000:]}")


def phantom_data() -> tuple[np.ndarray, np.ndarray, list[list[int]]]:
    """(database rows, query rows, positives per query) of one phantom patient, built once under .cache/."""
    patient, stores, bench = DATA / "patient", DATA / "stores", DATA / "cross.json"
    if not (patient / "summary.json").is_file():
        _cli(
            "phantom", f"out={patient}", "patient.seed=500", "image_size=160", "frames_per_phase=400", "overwrite=true"
        )
    seqs = [patient / "exploration_00", patient / "exploration_01"]
    if not stores.is_dir():
        _cli("extract", "checkpoint=phantom", f"sequence=[{seqs[0]},{seqs[1]}]", f"out={stores}", "device=cpu")
    if not bench.is_file():
        _cli("benchmark", "protocol=groundtruth", f"query={seqs[1]}", f"database={seqs[0]}", f"out={bench}")
    b = json.loads(bench.read_text())
    rows = {}
    for i, s in enumerate(b["sequences"]):
        frames, desc = load_store(next(stores.glob(f"{Path(s).name}*.npz")))
        rows[i] = dict(zip(frames.tolist(), desc))
    db = np.stack([rows[int(s)][int(f)] for s, f in b["database"]]).astype(np.float32)
    q = np.stack([rows[int(s)][int(f)] for s, f in b["queries"]]).astype(np.float32)
    keep = [i for i, p in enumerate(b["positives"]) if p]
    return db, q[keep], [list(map(int, b["positives"][i])) for i in keep]


def distractors(db: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """``count`` unit rows as random walks in the phantom database's principal subspace (its mean and spread)."""
    rng = np.random.default_rng(seed)
    mean = db.mean(0)
    _, s, vt = np.linalg.svd(db - mean, full_matrices=False)
    basis = (s[:, None] / np.sqrt(len(db))) * vt  # (r, D): the database's covariance, factored
    out = np.empty((count, db.shape[1]), np.float32)
    rho = 0.97  # neighbouring frames of a video are alike
    for start in range(0, count, VIDEO):
        n = min(VIDEO, count - start)
        eps = rng.standard_normal((n, len(basis))).astype(np.float32)
        z = np.empty_like(eps)
        z[0] = eps[0]
        for t in range(1, n):
            z[t] = rho * z[t - 1] + np.sqrt(1 - rho**2) * eps[t]
        x = mean + z @ basis
        out[start : start + n] = x / np.linalg.norm(x, axis=1, keepdims=True)
    return out


def task_metrics(ids: np.ndarray, positives: list[list[int]]) -> tuple[float, float]:
    """(recall@1, mAP@K) of retrieved lists: a positive outside the list counts with precision 0."""
    r1, aps = [], []
    for row, pos in zip(ids, positives):
        hit = np.isin(row, pos)
        r1.append(bool(hit[0]))
        ranks = np.flatnonzero(hit)
        aps.append(float(((np.arange(len(ranks)) + 1) / (ranks + 1)).sum() / len(pos)))
    return float(np.mean(r1)), float(np.mean(aps))


def timed_search(index, queries: np.ndarray, repeat: int) -> tuple[float, np.ndarray]:
    best, ids = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        _, ids = index.search(queries, K)
        best = min(best, time.perf_counter() - t0)
    return best, ids


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="2000,5000,10000,30000,100000,300000,1000000")
    ap.add_argument("--hnsw-max", type=int, default=1000000, help="largest database HNSW is built for (build time)")
    ap.add_argument("--kinds", default="exact,flat,ivf,hnsw")
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    kinds = args.kinds.split(",")

    db_phantom, queries, positives = phantom_data()
    print(f"phantom: {len(db_phantom)} database rows, {len(queries)} queries with positives, {queries.shape[1]}-D")
    pool = distractors(db_phantom, max(sizes) - len(db_phantom))
    rows = []
    for n in sizes:
        db = np.concatenate([db_phantom, pool[: n - len(db_phantom)]])
        exact_s = exact_ids = None
        for kind in kinds:
            if kind == "hnsw" and n > args.hnsw_max:
                continue
            t0 = time.perf_counter()
            index = build_index(db, {"kind": kind})
            build = time.perf_counter() - t0
            secs, ids = timed_search(index, queries, repeat=3 if n <= 100000 else 2)
            if kind == "exact":
                exact_s, exact_ids = secs, ids
                exact_r1, exact_map = task_metrics(ids, positives)
            r1, map_k = task_metrics(ids, positives)
            rows.append(
                {
                    "database": n,
                    "index": kind,
                    "build_s": round(build, 2),
                    "query_ms": 1000 * secs / len(queries),
                    "speedup": exact_s / secs,
                    "memory_MB": index.memory_bytes() / 2**20,
                    "top1_agrees": float(np.mean(ids[:, 0] == exact_ids[:, 0])),
                    "R@1": r1,
                    "R@1 ratio": r1 / exact_r1 if exact_r1 else float("nan"),
                    f"mAP@{K}": map_k,
                    "mAP ratio": map_k / exact_map if exact_map else float("nan"),
                }
            )
            print(json.dumps(rows[-1]), flush=True)
            del index
    extra = {"queries": len(queries), "dim": int(queries.shape[1]), **verdicts(rows),
             "command": "python benchmarks/retrieval_scale.py"}  # fmt: skip
    report("retrieval_scale", rows, extra)
    print(
        f"IVF overtakes exact search from {extra['crossover']} rows; at the largest size, passing: {extra['passing']}"
    )


def verdicts(rows: list[dict]) -> dict:
    """The crossover (the smallest size from which IVF answers faster than the faster exact search, faiss's flat
    index, with its top-1 and recall@1 >= 0.95 of exact search's) and the indexes passing at the largest size."""

    def close(r: dict) -> bool:
        return r["R@1 ratio"] >= MIN_RECALL_RATIO and r["top1_agrees"] >= MIN_RECALL_RATIO

    by = {(r["database"], r["index"]): r for r in rows}
    sizes = sorted({r["database"] for r in rows})
    wins = [n for n in sizes if (n, "ivf") in by and (n, "flat") in by and close(by[n, "ivf"])
            and by[n, "ivf"]["query_ms"] < by[n, "flat"]["query_ms"]]  # fmt: skip
    # the first size of a run of wins up to the largest: IVF stays ahead from there
    crossover = next((n for n in wins if all(m in wins for m in sizes if m >= n)), None)
    largest = [r for r in rows if r["database"] == sizes[-1] and r["index"] != "exact"]
    return {
        "crossover": crossover,
        "passing": [r["index"] for r in largest if close(r) and r["speedup"] >= MIN_SPEEDUP],
        "criterion": f"top-1 and R@1 >= {MIN_RECALL_RATIO} of exact search's at >= {MIN_SPEEDUP:g}x less query time",
    }


if __name__ == "__main__":
    main()
