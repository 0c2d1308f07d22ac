"""Retrieval evaluation as a step: checkpoints and baselines on benchmark files -> ``table.md``, ``table.csv``,
``results.json``; the describers and the bounded image cache that training's validation shares."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

from colonmapper.conf import load_conf
from colonmapper.data import FrameCache
from colonmapper.errors import ColonMapperError
from colonmapper.models import DescriptorNet, global_descriptors, is_onnx, open_describer, read_checkpoint
from colonmapper.outputs import prepare_output_dir, write_json_atomic
from colonmapper.runtime import resolve_device
from colonmapper.schema import compose_conf

from .benchmark import check_benchmark_frames, load_benchmark
from .bootstrap import paired_difference
from .handcrafted import BagOfSiftWords
from .metrics import AP_MODES
from .retrieval import check_center, evaluate_benchmark, write_table

logger = logging.getLogger(__name__)


def model_describer(model, cache: FrameCache, batch_size: int = load_conf("extract", "batch_size"), chunk: int = 256):
    """Descriptors per (sequence, frames), memoised; frames are decoded ``chunk`` at a time, so a database of a
    long video is never held decoded at once."""
    memo: dict = {}

    def describe(seq: str, frames: list[int]) -> np.ndarray:
        todo = [f for f in frames if (seq, f) not in memo]
        for i in range(0, len(todo), chunk):
            part = todo[i : i + chunk]
            d = global_descriptors(model, cache.get(seq, part), batch_size=batch_size)
            memo.update({(seq, f): d[j] for j, f in enumerate(part)})
        return np.stack([memo[(seq, f)] for f in frames])

    return describe


def handcrafted_describer(benches: list[dict], cache: FrameCache):

    fit_imgs = []
    for b in benches:
        ents = b["database"][:: max(1, len(b["database"]) // 150)]
        for s, f in ents:
            fit_imgs.append(cache.get(b["sequences"][s], [f])[0])
    bow = BagOfSiftWords().fit(fit_imgs)
    return lambda seq, frames: bow.describe(list(cache.get(seq, frames)))


def untrained_model(checkpoint: str, device, random: bool = False):
    """The same architecture as ``checkpoint`` before training: ImageNet weights where the checkpoint started from
    them and they are present, else random (a start from a file, e.g. phantom weights, is a model of its own:
    evaluate that file as a checkpoint). ``random``: random weights even where it started from ImageNet."""

    cfg = dict(
        open_describer(checkpoint, "cpu").config if is_onnx(checkpoint) else read_checkpoint(checkpoint)["config"]
    )
    cfg["pretrained"] = "imagenet" if cfg.get("pretrained") == "imagenet" and not random else "none"
    torch.manual_seed(0)  # the same random weights on every call, whatever the caller's RNG state
    name = "untrained"
    try:
        model = DescriptorNet(cfg)
    except ColonMapperError as e:
        # said, and named in the table: a random start is a much weaker baseline than ImageNet's
        logger.warning("untrained baseline: %s; it is random weights instead (row 'untrained-random')", e)
        cfg["pretrained"] = "none"
        torch.manual_seed(0)
        model, name = DescriptorNet(cfg), "untrained-random"
    return model.to(device).eval(), name


def at_input_size(model, input_size: int | None, what: str):
    """``model`` resizing every frame to ``input_size`` squared (None: its own input)."""
    if input_size is None or tuple(model.input_size) == (input_size, input_size):
        return model
    if is_onnx(what):
        raise ColonMapperError(
            f"{what}: an ONNX export takes {tuple(model.input_size)}; input_size={input_size} needs the checkpoint"
        )
    model.input_size = (int(input_size), int(input_size))  # DescriptorNet.preprocess resizes to it
    return model


def unique_names(names: list[str], fallback: list[str], paths: list[str], what: str) -> list[str]:
    """``names``, or where two coincide their ``fallback``; the same file given twice is refused."""
    if len(set(names)) == len(names):
        return names
    if len(set(fallback)) == len(fallback):
        return fallback
    seen: dict[str, str] = {}
    for n, p in zip(fallback, paths):
        if n in seen:
            raise ColonMapperError(f"{p}: {what} given twice (also as {seen[n]}); a table row each needs its own")
        seen[n] = str(p)
    return fallback


def evaluate(benchmarks: list[str], out: str | Path, conf: dict | None = None) -> list[dict]:
    """Every checkpoint and baseline on every benchmark. ``conf``: conf/eval.yaml's keys (``checkpoints``,
    ``baselines``, ``names``, ``ap``, ``center``, ``input_size``, ``compare``, ``bootstrap``, ...), merged over it
    and checked as the command checks them. ``input_size`` runs every network at one square input, so that compared
    rows see the same frames (an ONNX export of another frame size is refused); ``center="sequence"`` centres every
    descriptor on its sequence's mean first (:func:`center_by_sequence`). With two or more models, each is compared
    with ``compare`` (default: the first checkpoint) by :func:`compare_rows`."""
    c = compose_conf("eval", {**(conf or {}), "benchmark": [str(b) for b in benchmarks], "out": str(out)})
    checkpoints, baselines, names = list(c["checkpoints"] or []), list(c["baselines"] or []), c["names"]
    ap, center, compare, input_size = str(c["ap"]), c["center"], c["compare"], c["input_size"]
    image_size, device, overwrite, boot = c["image_size"], c["device"], bool(c["overwrite"]), c["bootstrap"]

    if ap not in AP_MODES:
        raise ColonMapperError(f"ap='{ap}': expected one of {', '.join(AP_MODES)}")
    if not checkpoints and not baselines:
        raise ColonMapperError(
            f"{', '.join(map(str, benchmarks)) or 'eval'}: nothing to evaluate on it (give checkpoints=[...] "
            "and/or baselines=[untrained,handcrafted])"
        )
    check_center(center)
    out = prepare_output_dir(out, ["table.md", "table.csv", "results.json"], overwrite)
    dev = resolve_device(device)
    benches = [load_benchmark(b) for b in benchmarks]
    for bench, path in zip(benches, benchmarks):
        check_benchmark_frames(bench, path)
    bnames = unique_names(
        [b.get("name") or Path(p).stem for b, p in zip(benches, benchmarks)],
        [Path(p).stem for p in benchmarks],
        benchmarks,
        "benchmark",
    )
    cache = FrameCache(image_size)
    describers = []
    # a run's best.pt is named by its run folder: runs/a/best.pt and runs/b/best.pt are a and b
    stems = [Path(ck).parent.name if Path(ck).stem in ("best", "last") else Path(ck).stem for ck in checkpoints]
    cnames = unique_names(
        [names[i] if names and i < len(names) else stems[i] for i in range(len(checkpoints))],
        [str(Path(ck).with_suffix("")) for ck in checkpoints],
        checkpoints,
        "checkpoint",
    )
    for name, ck in zip(cnames, checkpoints):
        describers.append((name, model_describer(at_input_size(open_describer(ck, str(dev)), input_size, ck), cache)))
    if "untrained" in baselines:
        if not checkpoints:
            raise ColonMapperError("baseline 'untrained' needs a checkpoint whose architecture it copies")
        model, name = untrained_model(checkpoints[0], dev)
        describers.append((name, model_describer(at_input_size(model, input_size, name), cache)))
    if "handcrafted" in baselines:
        describers.append(("handcrafted", handcrafted_describer(benches, cache)))
    unknown = set(baselines) - {"untrained", "handcrafted"}
    if unknown:
        raise ColonMapperError(f"unknown baseline(s) {sorted(unknown)}: expected untrained, handcrafted")
    if compare is not None and compare not in [n for n, _ in describers]:  # before any frame is described
        raise ColonMapperError(
            f"compare='{compare}': not a row of this evaluation (rows: {', '.join(n for n, _ in describers)})"
        )
    if len(describers) < 2:  # decoded frames are shared between describers only: one keeps none (memory flat)
        cache.max_bytes = 0
    rows = []
    for name, describe in describers:
        for bname, bench in zip(bnames, benches):
            res = evaluate_benchmark(bench, describe, "cpu", ap, center)
            rows.append({"model": name, "benchmark": bname, **res})
            logger.info("%s on %s: mAP %.3f R@1 %.3f", name, bname, res["mAP"], res["R@1"])
    models = list(dict.fromkeys(r["model"] for r in rows))
    comparisons = compare_rows(rows, compare or models[0], boot) if len(models) > 1 else []
    write_table(rows, out, overwrite=True, ap=ap, comparisons=comparisons)
    write_json_atomic(
        out / "results.json",
        {"format": RESULTS_FORMAT, "version": 2, "rows": rows, "comparisons": comparisons, "bootstrap": boot},
    )
    return rows


RESULTS_FORMAT = "colonmapper-eval"


def compare_rows(rows: list[dict], reference: str, boot: dict) -> list[dict]:
    """Each model's mAP minus ``reference``'s on every benchmark, with the suite's paired bootstrap interval
    (:func:`colonmapper.evaluation.bootstrap.paired_difference`): contiguous blocks of queries resampled, both models
    scored on the same resample. Queries without a positive (no AP) are left out of both."""
    by = {(r["model"], r["benchmark"]): r for r in rows}
    models = list(dict.fromkeys(r["model"] for r in rows))
    if reference not in models:
        raise ColonMapperError(f"compare='{reference}': not a row of this evaluation (rows: {', '.join(models)})")
    out = []
    for bench in dict.fromkeys(r["benchmark"] for r in rows):
        ref = np.array([np.nan if v is None else v for v in by[(reference, bench)]["ap_per_query"]], np.float64)
        for model in models:
            if model == reference:
                continue
            ap = np.array([np.nan if v is None else v for v in by[(model, bench)]["ap_per_query"]], np.float64)
            keep = ~(np.isnan(ap) | np.isnan(ref))
            a, b = ap[keep], ref[keep]
            d = paired_difference(
                _mean_of(a), _mean_of(b), [{bench: len(a)}], int(boot["samples"]), int(boot["block"]),
                float(boot["level"]), int(boot["seed"]),
            )  # fmt: skip
            out.append({"model": model, "reference": reference, "benchmark": bench, "metric": "mAP", **d})
    return out


def _mean_of(values: np.ndarray):
    """The statistic of a resample: the mean AP of the rows it drew (one patient, one sequence: the benchmark)."""
    return lambda selection: float(np.mean(values[np.concatenate([rows for _, _, rows in selection])]))
