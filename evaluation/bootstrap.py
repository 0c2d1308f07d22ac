"""Paired bootstrap intervals for differences between two methods measured on the same patients and frames.

Frames of one video are not independent (neighbours see the same tissue, a filter carries its belief from one
frame to the next), and patients differ as much as methods do. So a resample draws patients with replacement,
and inside each drawn patient contiguous blocks of frames (queries) of each of its sequences: the moving-block
bootstrap. Both methods are scored on the very same resample, and the interval is that of their difference.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from colonmapper.conf import load_conf
from colonmapper.errors import ColonMapperError

_BOOTSTRAP = load_conf("bootstrap", "bootstrap")  # conf/bootstrap.yaml, shared by `suite` and `eval`

#: A resample: for each drawn patient, for each of its sequences, the row indices drawn (patient, sequence, rows).
Selection = list[tuple[int, str, np.ndarray]]


def block_indices(rng: np.random.Generator, n: int, block: int) -> np.ndarray:
    """``n`` row indices made of contiguous blocks of ``block`` rows with random starts (the last one cut)."""
    if n <= 0:
        return np.zeros(0, np.int64)
    block = max(1, min(int(block), n))
    starts = rng.integers(0, n - block + 1, size=-(-n // block))
    return (starts[:, None] + np.arange(block)[None, :]).ravel()[:n]


def full_selection(lengths: Sequence[dict[str, int]]) -> Selection:
    """Every row of every sequence of every patient once: the point estimate."""
    return [(p, name, np.arange(n)) for p, seqs in enumerate(lengths) for name, n in seqs.items()]


def resample(rng: np.random.Generator, lengths: Sequence[dict[str, int]], block: int) -> Selection:
    """Patients with replacement, then blocks of rows inside each drawn patient's sequences."""
    drawn = rng.integers(0, len(lengths), size=len(lengths))
    return [(int(p), name, block_indices(rng, n, block)) for p in drawn for name, n in lengths[p].items()]


def paired_difference(
    stat_a: Callable[[Selection], float],
    stat_b: Callable[[Selection], float],
    lengths: Sequence[dict[str, int]],
    samples: int = _BOOTSTRAP["samples"],
    block: int = _BOOTSTRAP["block"],
    level: float = _BOOTSTRAP["level"],
    seed: int = _BOOTSTRAP["seed"],
) -> dict:
    """``stat_a - stat_b`` on all rows, with its ``level`` interval over ``samples`` paired resamples.

    ``lengths[p]`` maps each sequence of patient ``p`` to its number of rows; a statistic takes a :data:`Selection`
    and returns one number (e.g. the pooled mAP or PR area of those rows). The verdict is ``beats`` when the
    interval lies above 0, ``worse`` below it, and ``within noise`` when it contains 0.
    """
    if not lengths:
        raise ColonMapperError("a paired bootstrap needs at least one patient")
    if not 0.0 < level < 1.0:
        raise ColonMapperError(f"bootstrap level {level}: expected a number in (0, 1)")
    if samples < 1 or block < 1:
        raise ColonMapperError(f"bootstrap samples={samples}, block={block}: both must be >= 1")
    full = full_selection(lengths)
    a, b = stat_a(full), stat_b(full)
    rng = np.random.default_rng(seed)
    diffs = np.empty(samples)
    for i in range(samples):
        sel = resample(rng, lengths, block)
        diffs[i] = stat_a(sel) - stat_b(sel)
    diffs = diffs[np.isfinite(diffs)]
    lo, hi = np.quantile(diffs, [(1 - level) / 2, (1 + level) / 2]) if len(diffs) else (np.nan, np.nan)
    rows = sum(int(n) for patient in lengths for n in patient.values())
    return {
        "a": float(a),
        "b": float(b),
        "difference": float(a - b),
        "interval": [float(lo), float(hi)],
        "level": level,
        "samples": int(len(diffs)),
        # one block holds every row: each resample is the whole set again and the interval has no width
        "verdict": TOO_FEW if rows < block else verdict(float(lo), float(hi)),
    }


#: the verdict of an interval that rests on fewer rows (queries, frames) than one bootstrap block
TOO_FEW = "too few queries"


def verdict(lo: float, hi: float) -> str:
    """``beats`` / ``worse`` when the interval excludes 0 on that side, else ``within noise``."""
    if lo > 0:
        return "beats"
    if hi < 0:
        return "worse"
    return "within noise"


def describe_difference(d: dict, digits: int = 3) -> str:
    """``+0.015 [−0.043, +0.070] (90 %), within noise``: a difference as a sentence fragment."""
    lo, hi = d["interval"]
    return f"{d['difference']:+.{digits}f} [{lo:+.{digits}f}, {hi:+.{digits}f}] ({d['level']:.0%}), {d['verdict']}"
