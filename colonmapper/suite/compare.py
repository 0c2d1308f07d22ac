"""The suite's statistics: pooled metrics over patients from the records, and paired differences between models
and between localization methods, with bootstrap intervals (patients and blocks of frames resampled)."""

from __future__ import annotations

import numpy as np

from colonmapper.errors import ColonMapperError
from colonmapper.evaluation import (
    best_lag,
    full_selection,
    paired_difference,
    pr_curve,
    precision_recall_at,
    shift_agreement,
)
from colonmapper.localization import METHODS

from .cohort import BENCHMARKS, EXPERIMENTS
from .measure import Describer


def _rows(records: list[dict], sel, kind: str, name: str):
    """The records' rows a selection picks for one benchmark or experiment: a list of (record, indices)."""
    return [(records[p], idx) for p, seq, idx in sel if seq == f"{kind}:{name}"]


def retrieval_stat(records: list[dict], bench: str, metric: str = "ap"):
    def stat(sel) -> float:
        vals = np.concatenate(
            [r["retrieval"][bench][metric][idx] for r, idx in _rows(records, sel, "retrieval", bench)]
        )
        vals = vals[np.isfinite(vals)]
        return float(vals.mean()) if len(vals) else float("nan")

    return stat


def _loc_arrays(records, sel, experiments, method):
    parts = [(r["localization"][x], idx) for x in experiments for r, idx in _rows(records, sel, "localization", x)]
    cat = lambda f: np.concatenate([f(lx)[idx] for lx, idx in parts])  # noqa: E731
    m = lambda key: cat(lambda lx: lx["methods"][method][key])  # noqa: E731
    return m("label"), m("score"), cat(lambda lx: lx["labels"]), m("rejected"), m("accepted")


def pr_stat(records: list[dict], experiments: tuple[str, ...], method: str):
    def stat(sel) -> float:
        pred, score, true, rej, _ = _loc_arrays(records, sel, experiments, method)
        return pr_curve(pred, score, true, rej)["area"]

    return stat


def accuracy_stat(records: list[dict], experiments: tuple[str, ...], method: str):
    """Top-1 region accuracy over labelled frames, whatever was accepted."""

    def stat(sel) -> float:
        pred, _, true, _, _ = _loc_arrays(records, sel, experiments, method)
        keep = true != "none"
        return float(np.mean(pred[keep] == true[keep])) if keep.any() else float("nan")

    return stat


def lengths_of(records: list[dict]) -> list[dict[str, int]]:
    """Rows per sequence of every patient: the bootstrap's units."""
    out = []
    for r in records:
        seqs = {f"retrieval:{b}": len(r["retrieval"][b]["ap"]) for b in BENCHMARKS}
        seqs.update({f"localization:{x}": len(r["localization"][x]["labels"]) for x in EXPERIMENTS})
        out.append(seqs)
    return out


def lag_of(records: list[dict], experiments: tuple[str, ...], method: str, max_shift: int = 6) -> dict:
    """How many query steps the reported node trails the truth: the shift k that maximises how often the node
    reported at step t is the true node of step t - k, over the frames with a true node (ties: the smallest |k|)."""
    hits = np.zeros(2 * max_shift + 1)
    total = np.zeros(2 * max_shift + 1)
    for r in records:
        for x in experiments:
            lx = r["localization"][x]
            true = np.asarray(lx["true_node"])
            h, n = shift_agreement(lx["methods"][method]["node"], true, true >= 0, max_shift)
            hits, total = hits + h, total + n
    return best_lag(hits, total)


LOC_GROUPS: dict[str, tuple[str, ...]] = {"all": tuple(EXPERIMENTS), **{x: (x,) for x in EXPERIMENTS}}


def summarize(records: list[dict]) -> dict:
    """mAP / R@k per benchmark, and per experiment group and method PR area, top-1 accuracy and the operating
    point's precision / recall; plus the descriptor's node-score diagnostics."""
    sel = full_selection(lengths_of(records))
    out: dict = {"retrieval": {}, "localization": {}, "diagnostics": {}}
    for b in BENCHMARKS:
        out["retrieval"][b] = {
            "mAP": retrieval_stat(records, b)(sel),
            **{k: retrieval_stat(records, b, k)(sel) for k in ("R@1", "R@5", "R@10")},
            "queries": int(sum(np.isfinite(r["retrieval"][b]["ap"]).sum() for r in records)),
        }
    for g, xs in LOC_GROUPS.items():
        out["localization"][g] = {}
        for m in METHODS:
            pred, score, true, rej, acc = _loc_arrays(records, sel, xs, m)
            p, rc = precision_recall_at(pred, acc, true)
            out["localization"][g][m] = {
                "pr_auc": pr_curve(pred, score, true, rej)["area"],
                "top1_accuracy": accuracy_stat(records, xs, m)(sel),
                "precision": p,
                "recall": rc,
                **lag_of(records, xs, m),
            }
            steps = [int(r["localization"][x]["methods"][m]["recovery_steps"]) for r in records for x in xs
                     if "recovery_steps" in r["localization"][x]["methods"][m]]  # fmt: skip
            if steps:  # after a spliced jump (records of older runs have none)
                out["localization"][g][m]["recovery_steps_median"] = float(np.median(steps))
        lx = [r["localization"][x] for r in records for x in xs]
        true_node = np.concatenate([v["true_node"] for v in lx])
        known = true_node >= 0
        out["diagnostics"][g] = {
            "frames": int(len(true_node)),
            "frames_with_true_node": int(known.sum()),
            "true_node_scores_best": float(
                np.mean(np.concatenate([v["best_node"] for v in lx])[known] == true_node[known])
            ),
            "true_node_in_top7": float(np.mean(np.concatenate([v["in_top7"] for v in lx])[known])),
            "median_gap_top1_top7": float(np.median(np.concatenate([v["gap_top1_top7"] for v in lx]))),
        }
    return out


def compare_records(a: list[dict], b: list[dict], boot: dict) -> dict:
    """Every metric of model ``a`` minus model ``b`` on the same patients, with its paired interval."""
    lengths = lengths_of(a)
    if lengths != lengths_of(b) or [r["seed"] for r in a] != [r["seed"] for r in b]:
        raise ColonMapperError("the two models were not measured on the same patients and frames")
    kw = {k: boot[k] for k in ("samples", "block", "level", "seed")}
    out = {}
    for bn in BENCHMARKS:
        out[f"retrieval.{bn}.mAP"] = paired_difference(retrieval_stat(a, bn), retrieval_stat(b, bn), lengths, **kw)
    for g, xs in LOC_GROUPS.items():
        for m in METHODS:
            out[f"localization.{g}.{m}.pr_auc"] = paired_difference(pr_stat(a, xs, m), pr_stat(b, xs, m), lengths, **kw)
    return out


def compare_methods(records: list[dict], boot: dict, pairs=(("Bayes+R", "SI+R"), ("Bayes", "SI"))) -> dict:
    """Within one model: Bayes+R against SI+R (the paper's central claim) and Bayes against SI, per experiment group."""
    lengths = lengths_of(records)
    kw = {k: boot[k] for k in ("samples", "block", "level", "seed")}
    out = {}
    for a, b in pairs:
        for g, xs in LOC_GROUPS.items():
            out[f"{a} - {b}.{g}.pr_auc"] = paired_difference(
                pr_stat(records, xs, a), pr_stat(records, xs, b), lengths, **kw
            )
            out[f"{a} - {b}.{g}.top1_accuracy"] = paired_difference(
                accuracy_stat(records, xs, a), accuracy_stat(records, xs, b), lengths, **kw
            )
    return out


def resolve_pairs(conf: dict, describers: list[Describer]) -> list[tuple[str, str]]:
    names = [d.name for d in describers]
    pairs = conf.get("compare")
    if pairs is None:
        return [(n, names[0]) for n in names[1:]]
    out = []
    for pair in pairs:
        if not isinstance(pair, (list, tuple)) or len(pair) != 2:
            raise ColonMapperError(f"compare: {pair!r} is not a pair [A, B]")
        for n in pair:
            if n not in names:
                raise ColonMapperError(f"compare: no model named '{n}' (models: {', '.join(names)})")
        out.append((str(pair[0]), str(pair[1])))
    return out


def check_same_input(a: Describer, b: Describer) -> None:
    if a.input_size and b.input_size and a.input_size != b.input_size:
        raise ColonMapperError(
            f"compare {a.name} ({a.input_size[0]}x{a.input_size[1]}) with {b.name} "
            f"({b.input_size[0]}x{b.input_size[1]}): not the same input; pass input_size=N"
        )
