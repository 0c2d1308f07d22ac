"""The suite's table: pooled numbers per model, then every comparison with its interval."""

from __future__ import annotations

import math

from colonmapper.evaluation import (
    describe_difference,
)
from colonmapper.localization import METHODS


def _fmt(v: float) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.3f}"


def render_table(s: dict) -> str:
    """The pooled numbers per model, then every comparison with its interval."""
    lines = [
        f"Suite on the {s['split']} patients {', '.join(map(str, s['seeds']['measured']))} (pooled; PR area over the"
        " three localization experiments; Bayes+R - SI+R with its paired interval)",
        "",
        "| model | input | mAP intra | mAP cross | SI | SI+R | Bayes | Bayes+R | Bayes+R - SI+R | true node best | median top1-top7 |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, m in s["models"].items():
        p = m["pooled"]
        loc = p["localization"]["all"]
        size = "x".join(map(str, m["input_size"])) if m["input_size"] else "-"
        dg = p["diagnostics"]["all"]
        lines.append(
            f"| {name} | {size} | {_fmt(p['retrieval']['intra']['mAP'])} | {_fmt(p['retrieval']['cross']['mAP'])} | "
            + " | ".join(_fmt(loc[k]["pr_auc"]) for k in METHODS)
            + f" | {describe_difference(m['methods_compared']['Bayes+R - SI+R.all.pr_auc'])} | "
            f"{_fmt(dg['true_node_scores_best'])} | {_fmt(dg['median_gap_top1_top7'])} |"
        )
    if s["comparisons"]:
        lines += ["", "| comparison | metric | difference [interval] |", "|---|---|---|"]
        for pair, metrics in s["comparisons"].items():
            for key in ("retrieval.intra.mAP", "retrieval.cross.mAP", "localization.all.SI+R.pr_auc",
                        "localization.all.Bayes+R.pr_auc"):  # fmt: skip
                lines.append(f"| {pair} | {key} | {describe_difference(metrics[key])} |")
    return "\n".join(lines) + "\n"
