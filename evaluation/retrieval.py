"""Evaluate descriptors on retrieval benchmarks and write the paper-style table."""

from __future__ import annotations

import csv
import io
import logging
from pathlib import Path
from typing import Callable

import numpy as np

from colonmapper.conf import load_conf
from colonmapper.errors import ColonMapperError
from colonmapper.outputs import write_text_atomic

from .metrics import mean_average_precision, recall_at_k, similarity_matrix

_EVAL = load_conf("eval")  # conf/eval.yaml: ap and center

logger = logging.getLogger(__name__)

DescribeFn = Callable[[str, list[int]], np.ndarray]  # (sequence root, frame ids) -> (N, D) descriptors


CENTERING = ("none", "sequence")


def check_center(center: object) -> str:
    """``center`` if it is one of :data:`CENTERING`; else the one-line error every command that takes it gives."""
    if center not in CENTERING:
        raise ColonMapperError(f"center={center!r}: expected one of {', '.join(CENTERING)}")
    return str(center)


def center_by_sequence(descriptors: np.ndarray, sequence: np.ndarray, counted: np.ndarray | None = None) -> np.ndarray:
    """Each row minus the mean of its sequence's rows, L2-normalised again: what every frame of one exploration
    shares (its light, tint, gain) is taken out before places are compared.

    Args:
        descriptors: (N, D) rows.
        sequence: (N,) the sequence each row belongs to.
        counted: (N,) bool, the rows each mean is taken over (default: all; e.g. a frame listed twice counted once).

    Returns:
        (N, D) float32 rows of unit norm.
    """
    x = np.asarray(descriptors, np.float64)
    seq = np.asarray(sequence)
    if x.ndim != 2 or seq.shape != (len(x),):
        raise ColonMapperError(f"center_by_sequence: descriptors {x.shape} and sequence {seq.shape} do not match")
    counted = np.ones(len(x), bool) if counted is None else np.asarray(counted, bool)
    y = x.copy()
    for s in np.unique(seq):
        rows = seq == s
        ref = rows & counted
        y[rows] -= x[ref if ref.any() else rows].mean(0)
    return (y / np.maximum(np.linalg.norm(y, axis=1, keepdims=True), 1e-12)).astype(np.float32)


def benchmark_similarity(
    bench: dict, describe: DescribeFn, device: str = "cpu", center: str = _EVAL["center"]
) -> np.ndarray:
    """(queries, database) similarities of one descriptor on a benchmark, ignored entries set to -inf.

    ``center="sequence"``: descriptors are centred per sequence first (:func:`center_by_sequence`, the mean over that
    sequence's distinct benchmark frames, queries and database together).
    """
    check_center(center)
    seqs = bench["sequences"]

    def gather(entries):
        by_seq: dict[int, list[int]] = {}
        for i, (s, f) in enumerate(entries):
            by_seq.setdefault(int(s), []).append(i)
        parts = {}
        for s, idx in by_seq.items():
            parts[s] = (idx, describe(seqs[s], [int(entries[i][1]) for i in idx]))
        dim = next(iter(parts.values()))[1].shape[1]
        out = np.zeros((len(entries), dim), np.float32)
        for idx, d in parts.values():
            out[idx] = d
        return out

    db = gather(bench["database"])
    q = gather(bench["queries"])
    if center == "sequence":
        db, q = _centered(bench, db, q)
    sim = similarity_matrix(q, db, device=device).astype(np.float64)
    for i, ign in enumerate(bench.get("ignore") or []):
        keep = set(bench["positives"][i])
        drop = [j for j in ign if j not in keep]
        sim[i, drop] = -np.inf
    return sim


def _centered(bench: dict, db: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Database and query rows centred per sequence; a frame that is both a query and in the database counts once."""
    entries = np.asarray(list(bench["database"]) + list(bench["queries"]), np.int64).reshape(-1, 2)
    counted = np.zeros(len(entries), bool)
    counted[np.unique(entries, axis=0, return_index=True)[1]] = True  # first listing of each (sequence, frame)
    y = center_by_sequence(np.concatenate([db, q]), entries[:, 0], counted)
    return y[: len(db)], y[len(db) :]


def retrieval_metrics(sim: np.ndarray, bench: dict, ap: str = _EVAL["ap"]) -> dict:
    """mAP (``ap``: see ``metrics.AP_MODES``) and R@1/5/10 of a (queries, database) similarity matrix."""
    mAP, ap = mean_average_precision(sim, bench["positives"], ap)
    rec = recall_at_k(sim, bench["positives"], (1, 5, 10))
    return {
        "mAP": mAP,
        "R@1": rec[1],
        "R@5": rec[5],
        "R@10": rec[10],
        "queries": int((~np.isnan(ap)).sum()),
        "queries_without_positives": int(np.isnan(ap).sum()),
        "database": len(bench["database"]),
        # per query, for paired intervals between models (evaluation.bootstrap); null where a query has no positive
        "ap_per_query": [None if np.isnan(v) else float(v) for v in ap],
    }


def evaluate_benchmark(
    bench: dict, describe: DescribeFn, device: str = "cpu", ap: str = _EVAL["ap"], center: str = _EVAL["center"]
) -> dict:
    """mAP and R@1/5/10 of one descriptor on one benchmark (ignored database entries are removed per query;
    ``center``: as :func:`benchmark_similarity`)."""
    return retrieval_metrics(benchmark_similarity(bench, describe, device, center), bench, ap)


def write_table(
    rows: list[dict],
    out_dir: str | Path,
    overwrite: bool = True,
    ap: str = _EVAL["ap"],
    comparisons: list[dict] | None = None,
) -> tuple[Path, Path]:
    """CSV (``model, benchmark, mAP, R@1, R@5, R@10``) and a markdown table with mAP per benchmark and their sum;
    then each paired comparison (``comparisons``: :func:`colonmapper.evaluation.run.compare_rows`), with its verdict."""
    out_dir = Path(out_dir)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["model", "benchmark", "mAP", "R@1", "R@5", "R@10"])
    for r in rows:
        w.writerow([r["model"], r["benchmark"]] + [f"{r[k]:.4f}" for k in ("mAP", "R@1", "R@5", "R@10")])
    csv_path = write_text_atomic(out_dir / "table.csv", buf.getvalue(), overwrite)
    models = list(dict.fromkeys(r["model"] for r in rows))
    benches = list(dict.fromkeys(r["benchmark"] for r in rows))
    head = (
        "| model | "
        + " | ".join(f"mAP {b}" for b in benches)
        + " | mAP sum | "
        + " | ".join(f"R@1 {b}" for b in benches)
        + " |"
    )
    note = {
        "trapezoidal": "mAP: trapezoidal AP as cirtorch computes it (Radenović et al.; the paper's)",
        "non_interpolated": "mAP: non-interpolated AP (mean precision at each positive)",
    }[ap]
    lines = [f"{note}.", "", head, "|" + "---|" * (2 * len(benches) + 2)]
    for m in models:
        vals = {r["benchmark"]: r for r in rows if r["model"] == m}
        maps = [vals[b]["mAP"] if b in vals else float("nan") for b in benches]
        r1 = [vals[b]["R@1"] if b in vals else float("nan") for b in benches]
        lines.append(
            f"| {m} | "
            + " | ".join(f"{v:.3f}" for v in maps)
            + f" | {np.nansum(maps):.3f} | "
            + " | ".join(f"{v:.3f}" for v in r1)
            + " |"
        )
    if comparisons:
        level = comparisons[0]["level"]
        lines += ["", f"Paired differences of mAP ({level:.0%} block-bootstrap intervals over queries):", "",
                  "| model | against | benchmark | difference | interval | verdict |", "|---|---|---|---|---|---|"]  # fmt: skip
        for c in comparisons:
            lo, hi = c["interval"]
            lines.append(f"| {c['model']} | {c['reference']} | {c['benchmark']} | {c['difference']:+.3f} | "
                         f"[{lo:+.3f}, {hi:+.3f}] | {c['verdict']} |")  # fmt: skip
    md_path = write_text_atomic(out_dir / "table.md", "\n".join(lines) + "\n", overwrite)
    return csv_path, md_path
