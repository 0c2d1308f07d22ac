"""The suite's measurement: the models to measure (checkpoints, ONNX files, the untrained and handcrafted
baselines), each patient measured by each (retrieval per query, localization per frame), and the records files
that keep every number."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from colonmapper.data import open_sequence
from colonmapper.errors import ColonMapperError
from colonmapper.evaluation import (
    BagOfSiftWords,
    benchmark_similarity,
    load_benchmark,
    mean_average_precision,
    recall_per_query,
)
from colonmapper.localization import METHODS, localize_descriptors, method_rejected
from colonmapper.mapping import TopoMap
from colonmapper.models import SHIPPED_WEIGHTS, global_descriptors, is_onnx, open_describer, resolve_checkpoint
from colonmapper.outputs import load_npz, save_npz_atomic
from colonmapper.phantom import seeds_in_provenance
from colonmapper.thresholds import filter_params, resolve_thresholds

from .cohort import BENCHMARKS, EXPERIMENTS, Patient

SPECIAL = ("phantom", "untrained", "handcrafted")


@dataclass
class Describer:
    """What the suite needs of a model: a name, how it describes frames, the thresholds it localizes with."""

    name: str
    entry: str
    describe: object  # images (N, H, W, 3) uint8 -> (N, D) float32
    thresholds: dict | None
    aggregation: str
    input_size: tuple[int, int] | None
    fingerprint: str | None
    network: object | None = None  # a DescriptorNet / OnnxDescriber (descriptor stores are cached for these)
    trained_on: tuple[int, ...] = ()


def _display_name(entry: str) -> str:
    if entry in SPECIAL or entry in SHIPPED_WEIGHTS:
        return "phantom-pretrained" if entry == "phantom" else entry
    p = Path(entry)
    return p.parent.name if p.stem in ("best", "last") and p.parent.name else p.stem


def open_network(entry: str, input_size: int | None, device: str, name: str) -> Describer:
    """A checkpoint or ONNX file (``phantom``: the shipped backbone), optionally at another square input."""
    path = str(resolve_checkpoint(entry))  # `phantom`, `phantom_v2`: the shipped weights
    if not Path(path).is_file():
        raise ColonMapperError(
            f"{path}: checkpoint not found (a .pt or .onnx file, or phantom / untrained / handcrafted)"
        )
    model = open_describer(path, device)
    if input_size is not None and tuple(model.input_size) != (input_size, input_size):
        if is_onnx(path):
            raise ColonMapperError(
                f"{path}: an ONNX export takes {model.input_size}; input_size={input_size} needs the checkpoint"
            )
        model.input_size = (input_size, input_size)  # the network resizes every frame to it (DescriptorNet.preprocess)
    return Describer(
        name, entry, lambda imgs: global_descriptors(model, imgs), getattr(model, "thresholds", None),
        model.config["aggregation"], tuple(model.input_size), model.fingerprint, model,
        tuple(sorted(seeds_in_provenance(getattr(model, "provenance", None)))),
    )  # fmt: skip


def open_untrained(reference: str, input_size: int | None, device: str) -> Describer:
    """The reference checkpoint's architecture before training (random weights, seeded)."""
    from colonmapper.evaluation import untrained_model  # torch: only when the untrained row is asked for
    from colonmapper.models import model_fingerprint  # as above

    model, name = untrained_model(str(resolve_checkpoint(reference)), device)
    if input_size is not None:
        model.input_size = (input_size, input_size)
    model.fingerprint = model_fingerprint(model)
    return Describer(name, "untrained", lambda imgs: global_descriptors(model, imgs), None,
                     model.config["aggregation"], tuple(model.input_size), model.fingerprint, model)  # fmt: skip


def open_handcrafted(fit_patients: list[Patient], frames_per_phase: int) -> Describer:
    """Bag of RootSIFT words, its vocabulary fitted on the validation patients' entries (never on test frames)."""
    images = []
    for p in fit_patients:
        seq = open_sequence(p.exploration(0), frames=f"0:{frames_per_phase}:{max(1, frames_per_phase // 75)}")
        images += [img for _, img in seq]
    mask = np.asarray(cv2.imread(str(fit_patients[0].exploration(0) / "mask.png"), 0))
    bow = BagOfSiftWords(mask=mask).fit(images)
    return Describer("handcrafted", "handcrafted", lambda imgs: bow.describe(list(imgs)), None, "netvlad", None, None)


def open_describers(conf: dict, device: str, fit_patients: list[Patient]) -> list[Describer]:
    """The checkpoints then the baselines, named; the same name twice is refused."""
    entries = [str(e) for e in (conf.get("checkpoints") or [])]
    names = list(conf.get("names") or [])
    if names and len(names) != len(entries):
        raise ColonMapperError(f"names: {len(names)} names for {len(entries)} checkpoints")
    size = conf.get("input_size")
    reference = next((e for e in entries if e not in ("untrained", "handcrafted")), "phantom")
    out: list[Describer] = []
    all_entries = [(e, names[i] if names else None) for i, e in enumerate(entries)]
    all_entries += [(str(b), None) for b in conf.get("baselines") or [] if str(b) not in entries]
    for entry, name in all_entries:
        if entry == "untrained":
            d = open_untrained(reference, size, device)
        elif entry == "handcrafted":
            d = open_handcrafted(fit_patients, conf["cohort"]["frames_per_phase"])
        else:
            d = open_network(entry, size, device, name or _display_name(entry))
        if name:
            d.name = name
        out.append(d)
    seen = [d.name for d in out]
    dup = sorted({n for n in seen if seen.count(n) > 1})
    if dup:
        raise ColonMapperError(f"two models are named '{dup[0]}': give names=[...]")
    if not out:
        raise ColonMapperError("nothing to evaluate: give checkpoints=[...] or baselines=[...]")
    return out


def check_held_out(describers: list[Describer], patients: list[Patient]) -> None:
    """A model whose provenance names a cohort patient trained on it: refused."""
    seeds = {p.seed for p in patients}
    for d in describers:
        clash = sorted(seeds & set(d.trained_on))
        if clash:
            raise ColonMapperError(f"{d.entry}: trained on phantom patient {clash[0]}, a patient of this cohort")


def cached_descriptors(d: Describer, p: Patient, e: int, cache_root: Path) -> tuple[np.ndarray, np.ndarray]:
    """(frame ids, descriptors) of every frame of an exploration; networks go through a cached store."""
    seq = open_sequence(p.exploration(e))
    if d.network is not None:
        h, w = d.input_size
        store = cache_root / f"{d.fingerprint}_{h}x{w}" / f"patient_{p.seed:04d}_exploration_{e:02d}.npz"
        return global_descriptors(d.network, seq, store=store)
    ids = np.asarray(seq.frame_ids, np.int64)
    chunks = [d.describe(np.stack([seq.read(int(f)) for f in ids[i : i + 128]])) for i in range(0, len(ids), 128)]
    return ids, np.concatenate(chunks)


def evaluate_patient(d: Describer, p: Patient, conf: dict, cache_root: Path) -> dict:
    """One model on one patient: per-query AP and R@k of both benchmarks, and per frame what each localization
    method answered (the records every pooled number and interval is computed from)."""
    desc = {e: dict(zip(*(lambda ids, x: (ids.tolist(), x))(*cached_descriptors(d, p, e, cache_root)))) for e in (0, 1)}
    seqs = {str(p.exploration(e)): e for e in (0, 1)}

    def describe(seq: str, frames: list[int]) -> np.ndarray:
        e = seqs[str(seq)]
        return np.stack([desc[e][int(f)] for f in frames])

    rec: dict = {"seed": p.seed, "retrieval": {}, "localization": {}}
    for b in BENCHMARKS:
        bench = load_benchmark(p.files / f"{b}.json")
        sim = benchmark_similarity(bench, describe, center=conf["center"])
        _, ap = mean_average_precision(sim, bench["positives"])
        r = recall_per_query(sim, bench["positives"])
        rec["retrieval"][b] = {"ap": ap, "R@1": r[1], "R@5": r[5], "R@10": r[10]}
    truth = load_npz(p.files / "truth.npz")
    map_frames = truth["image_frames"]
    topo = TopoMap(
        truth["node_ptr"], map_frames, describe(str(p.exploration(0)), map_frames.tolist()), truth["node_labels"],
        truth["edges"], d.fingerprint or d.name,
    )  # fmt: skip
    reject = None
    if p.reject.is_dir() and conf["cohort"]["reject_count"] > 0:
        reject = d.describe(np.stack([img for _, img in open_sequence(p.reject)]))
    th = resolve_thresholds(d.thresholds, d.aggregation, conf["thresholds"])
    params = filter_params(th, dict(conf["filter"]))
    for name, (e, _) in EXPERIMENTS.items():
        frames = truth[f"{name}_frames"]
        q = describe(str(p.exploration(e)), frames.tolist())
        result = localize_descriptors(topo, q, reject, params, th["si_threshold"], conf["si_reject"])
        node_labels = np.asarray(topo.node_labels)
        methods = {}
        for m in METHODS:
            r = result["methods"][m]
            rej = method_rejected(result, m) if reject is not None else None
            methods[m] = {
                "node": r["node"].astype(np.int64),
                "label": node_labels[r["node"]],
                "score": r["score"].astype(np.float64),
                "accepted": r["accepted"].astype(bool),
                "rejected": np.zeros(len(frames), bool) if rej is None else np.asarray(rej, bool),
            }
        # a spliced jump: the second half of the queries, then the first; how many steps until each method's node
        # is within RECOVERY_NODES of the truth again
        half = len(frames) // 2
        order = np.r_[half : len(frames), 0:half]
        spliced = localize_descriptors(topo, q[order], reject, params, th["si_threshold"], conf["si_reject"])
        true_sp = truth[f"{name}_true_node"][order]
        for m in METHODS:
            methods[m]["recovery_steps"] = np.asarray(
                recovery_steps(spliced["methods"][m]["node"], true_sp, len(frames) - half)
            )
        scores = result["scores"]
        rec["localization"][name] = {
            "labels": truth[f"{name}_labels"],
            "true_node": truth[f"{name}_true_node"],
            "best_node": scores.argmax(1).astype(np.int64),
            "in_top7": _in_top(scores, truth[f"{name}_true_node"], 7),
            "gap_top1_top7": result["top7"][:, 0] - result["top7"][:, -1],
            "methods": methods,
        }
    rec["nodes"] = int(topo.num_nodes)
    return rec


RECOVERY_NODES = 2  # "recovered": the reported node within this many nodes of the true one


def recovery_steps(node: np.ndarray, true_node: np.ndarray, at: int, within: int = RECOVERY_NODES) -> int:
    """Query steps from the jump at ``at`` until the reported node is within ``within`` nodes of a known true node
    (the steps left, if it never is)."""
    for t in range(at, len(node)):
        if true_node[t] >= 0 and abs(int(node[t]) - int(true_node[t])) <= within:
            return t - at
    return len(node) - at


def _in_top(scores: np.ndarray, true_node: np.ndarray, k: int) -> np.ndarray:
    top = np.argsort(-scores, axis=1)[:, :k]
    return np.array([t >= 0 and t in row for t, row in zip(true_node, top)], bool)


def records_file(out: str | Path, name: str) -> Path:
    """Where a suite run into ``out`` keeps a model's records (the name made safe as a file name)."""
    return Path(out) / "records" / ("".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in name) + ".npz")


def save_records(path: Path, records: list[dict]) -> Path:
    """Per-query and per-frame records as flat arrays (``<seed>/<part>/...``), so a person can recompute any number."""
    arrays = {}
    for r in records:
        s = r["seed"]
        for b, v in r["retrieval"].items():
            for k, a in v.items():
                arrays[f"{s}/retrieval/{b}/{k}"] = np.asarray(a)
        for x, v in r["localization"].items():
            for k, a in v.items():
                if k == "methods":
                    for m, mv in a.items():
                        for kk, aa in mv.items():
                            arrays[f"{s}/localization/{x}/{m}/{kk}"] = np.asarray(aa)
                else:
                    arrays[f"{s}/localization/{x}/{k}"] = np.asarray(a)
    return save_npz_atomic(path, **arrays)


def load_records(path: str | Path) -> list[dict]:
    """The records :func:`save_records` wrote, as :func:`compare_records` takes them (e.g. to compare two runs of
    the suite: another filter setting, a model measured later)."""
    z = load_npz(path)
    by_seed: dict[int, dict] = {}
    for key, a in z.items():
        seed, part, *rest = key.split("/")
        r = by_seed.setdefault(int(seed), {"seed": int(seed), "retrieval": {}, "localization": {}})
        if part == "retrieval":
            r["retrieval"].setdefault(rest[0], {})[rest[1]] = a
        elif len(rest) == 3:  # experiment / method / array
            lx = r["localization"].setdefault(rest[0], {})
            lx.setdefault("methods", {}).setdefault(rest[1], {})[rest[2]] = a
        else:
            r["localization"].setdefault(rest[0], {})[rest[1]] = a
    if not by_seed:
        raise ColonMapperError(f"{path}: no suite records in it")
    return [by_seed[k] for k in sorted(by_seed, key=list(by_seed).index)]
