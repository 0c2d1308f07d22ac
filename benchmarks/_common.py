"""Helpers shared by the benchmarks: timing, table printing, results files."""

from __future__ import annotations

import json
import platform
import sys
import time
from collections.abc import Callable, Sequence
from datetime import date
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
UNTUNED_DIR = Path(__file__).resolve().parents[1] / ".cache" / "imagenet_untuned"
# the suite's pooled metrics a paired comparison of two models reports
SUITE_KEYS = (
    "retrieval.intra.mAP",
    "retrieval.cross.mAP",
    "localization.all.SI+R.pr_auc",
    "localization.all.Bayes+R.pr_auc",
)


def best_of(fn, repeat: int = 5, number: int = 1) -> float:
    """Best wall time of ``number`` calls, over ``repeat`` rounds, in seconds per call."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - t0) / number)
    return best


def machine() -> str:
    import os

    return f"{platform.machine()}, {os.cpu_count()} cores, {platform.python_version()}"


def suite_metrics(pooled: dict) -> dict[str, float]:
    """The numbers a benchmark row shows of one model's pooled suite summary (``summary["models"][name]["pooled"]``)."""
    return {
        "mAP intra": pooled["retrieval"]["intra"]["mAP"],
        "mAP cross": pooled["retrieval"]["cross"]["mAP"],
        "SI+R": pooled["localization"]["all"]["SI+R"]["pr_auc"],
        "Bayes+R": pooled["localization"]["all"]["Bayes+R"]["pr_auc"],
        "true node best": pooled["diagnostics"]["all"]["true_node_scores_best"],
        "top1-top7 gap": pooled["diagnostics"]["all"]["median_gap_top1_top7"],
    }


def print_comparisons(comparisons: dict[str, dict[str, dict]]) -> None:
    """One line per paired comparison and metric: difference [interval] verdict."""
    for pair, metrics in comparisons.items():
        for k, v in metrics.items():
            lo, hi = v["interval"]
            print(f"{pair} {k}: {v['difference']:+.3f} [{lo:+.3f}, {hi:+.3f}] {v['verdict']}")


def patient_resamples(ids: Sequence, stat: Callable, samples: int = 1000) -> np.ndarray:
    """``stat`` of ``samples`` resamples of the patients ``ids`` (with replacement, seed 0): the unit of a benchmark's
    intervals over patients (a patient's frames or pairs move together)."""
    rng = np.random.default_rng(0)
    return np.array([stat(rng.choice(ids, len(ids))) for _ in range(samples)])


def patient_difference(ids: Sequence, diff: Callable, samples: int = 1000) -> dict:
    """``diff`` (rule a minus rule b, both scored on the patients it is given) over ``ids``, with its 95 % interval
    over patient resamples and its verdict, rounded to 3 decimals."""
    from colonmapper.evaluation import verdict

    lo, hi = np.percentile(patient_resamples(ids, diff, samples), [2.5, 97.5])
    return {"difference": round(diff(ids), 3), "interval": [round(float(lo), 3), round(float(hi), 3)],
            "verdict": verdict(float(lo), float(hi))}  # fmt: skip


def report(name: str, rows: list[dict], extra: dict | None = None) -> None:
    keys = list(dict.fromkeys(k for r in rows for k in r))
    widths = [max(len(k), *(len(_fmt(r.get(k))) for r in rows)) for k in keys]
    print(" | ".join(k.ljust(w) for k, w in zip(keys, widths)))
    print("-+-".join("-" * w for w in widths))
    for r in rows:
        print(" | ".join(_fmt(r.get(k)).ljust(w) for k, w in zip(keys, widths)))
    results = results_dir()
    results.mkdir(parents=True, exist_ok=True)
    out = {"benchmark": name, "date": date.today().isoformat(), "machine": machine(), "rows": rows, **(extra or {})}
    (results / f"{name}.json").write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {results / (name + '.json')}")


def results_dir() -> Path:
    """Where the running script's results go: ``benchmarks/results``, or an archived experiment's own ``results/``
    (``experiments/<topic>/results``)."""
    main = Path(getattr(sys.modules.get("__main__"), "__file__", "") or ".").resolve()
    if main.parent.parent.name == "experiments":
        return main.parent / "results"
    return RESULTS


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "" if v is None else str(v)


def untuned_checkpoint(spec: str, size: int, views: int) -> Path:
    """``effl2:blocks5`` -> the untuned ImageNet network of conf/model/effl2_gem.yaml cut there, as a checkpoint
    (written once under ``.cache/imagenet_untuned``)."""
    from colonmapper.conf import load_conf
    from colonmapper.models import DescriptorNet, save_checkpoint

    model_name, _, crop = spec.partition(":")
    conf = load_conf(f"model/{model_name}_gem")
    conf.update(input_size=[size, size], views=views, **({"crop": crop} if crop else {}))
    path = UNTUNED_DIR / f"{model_name}_{conf['crop']}_{size}px_{views}v.pt"
    if not path.is_file():
        model = DescriptorNet(conf).eval()
        save_checkpoint(
            model, path, provenance={"start": "imagenet", "trained": False, "made_by": "benchmarks/imagenet.py"}
        )
    return path
