"""``colonmapper suite``: every model on a held-out cohort of phantom patients, with paired intervals.

The cohort (``conf/suite.yaml`` ``cohort``) is rendered once and reused: per patient two explorations (entry then
withdrawal), 25 reject images from a seed of their own, and, built from the phantom's ground truth and frames alone
(so every model sees the same ones):

- two retrieval benchmarks, ``intra`` (exploration 0's withdrawal against its entry) and ``cross`` (exploration 1's
  withdrawal against exploration 0's), 1 frame of ``retrieval_step``;
- a canonical map of exploration 0's withdrawal: nodes cut by the SIFT matcher with every frame matched
  (``n_skip=0``: no descriptor decides a node), described by each model in turn;
- the paper's three localization experiments against that map, 1 frame of ``query_step``, with region labels:
  ``intra`` (exploration 0's entry), ``cross_entry`` and ``cross_withdrawal`` (exploration 1's two phases).

Each model gets mAP / R@k and the four localization methods (SI, SI+R, Bayes, Bayes+R, with the ``filter`` options
given), per patient and pooled over patients; each comparison is a difference with a paired bootstrap interval
(patients resampled, contiguous blocks of frames inside each: :mod:`colonmapper.evaluation.bootstrap`). Test
patients are disjoint from every seed a model trained, was pretrained or validated on (:mod:`colonmapper.phantom.roles`);
``split=val`` runs on the validation patients, where settings are chosen.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from colonmapper.conf import load_conf, merge_conf
from colonmapper.data import open_sequence, read_labels
from colonmapper.errors import ColonMapperError
from colonmapper.evaluation import (
    BagOfSiftWords,
    benchmark_similarity,
    best_lag,
    build_groundtruth_benchmark,
    check_center,
    describe_difference,
    full_selection,
    load_benchmark,
    mean_average_precision,
    paired_difference,
    pr_curve,
    precision_recall_at,
    save_benchmark,
    shift_agreement,
)
from colonmapper.localization import METHODS, localize_descriptors, method_rejected
from colonmapper.mapping import MapperConfig, SiftMatcher, TopoMap, build_map
from colonmapper.models import (
    SHIPPED_WEIGHTS,
    describe_array,
    is_onnx,
    open_describer,
    resolve_checkpoint,
    sequence_descriptors,
)
from colonmapper.outputs import load_npz, prepare_output_dir, save_npz_atomic, write_json_atomic, write_text_atomic
from colonmapper.phantom import check_disjoint, covisibility, generate, load_coverage, seeds_in_provenance
from colonmapper.runtime import resolve_device
from colonmapper.thresholds import filter_params, resolve_thresholds

logger = logging.getLogger("colonmapper.suite")

default_conf = {**load_conf("suite"), "filter": load_conf("filter/default")}  # the CLI composes the same group
FORMAT, VERSION = "colonmapper-suite", 1
BENCHMARKS = ("intra", "cross")
#: experiment -> (exploration index, phase: 0 entry / 1 withdrawal) of its queries; the map is exploration 0's withdrawal
EXPERIMENTS = {"intra": (0, 0), "cross_entry": (1, 0), "cross_withdrawal": (1, 1)}
#: the cohort settings a patient's files depend on: a cohort folder made with others is refused, never reused
COHORT_KEYS = (
    "image_size", "frames_per_phase", "reject_offset", "reject_count", "retrieval_step", "query_step", "overlap",
    "min_matches", "length_mm",
)  # fmt: skip
SPECIAL = ("phantom", "untrained", "handcrafted")


# ----------------------------------------------------------------------------------------------- configuration
def _int(c: dict, key: str, lo: int, where: str = "cohort.") -> int:
    v = c[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not float(v).is_integer() or int(v) < lo:
        raise ColonMapperError(f"{where}{key}={v!r}: expected an integer >= {lo}")
    return int(v)


def check_conf(conf: dict) -> dict:
    """Types and ranges of every suite option, before any work; returns the normalised settings."""
    c = dict(conf["cohort"])
    for key, lo in (("image_size", 64), ("frames_per_phase", 50), ("reject_count", 0), ("retrieval_step", 1),
                    ("query_step", 1), ("min_matches", 1), ("reject_offset", 1)):  # fmt: skip
        c[key] = _int(c, key, lo)
    ov = c["overlap"]
    if isinstance(ov, bool) or not isinstance(ov, (int, float)) or not (0.0 < float(ov) <= 1.0):
        raise ColonMapperError(f"cohort.overlap={ov!r}: expected a number in (0, 1]")
    c["overlap"] = float(ov)
    length = c.get("length_mm")
    if length is not None and (isinstance(length, bool) or not isinstance(length, (int, float)) or not length >= 200):
        raise ColonMapperError(f"cohort.length_mm={length!r}: expected null (the patient's own) or a length >= 200 mm")
    for key in ("test_seeds", "val_seeds"):
        seeds = list(c[key] or [])
        if not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds):
            raise ColonMapperError(f"cohort.{key}={seeds!r}: expected a list of non-negative integer seeds")
        if len(set(seeds)) != len(seeds):
            raise ColonMapperError(f"cohort.{key}={seeds!r}: a seed is listed twice")
        c[key] = seeds
    split = conf.get("split", "test")
    if split not in ("test", "val"):
        raise ColonMapperError(f"split='{split}': expected test or val")
    if not c["test_seeds" if split == "test" else "val_seeds"]:
        raise ColonMapperError(
            f"cohort.{'test_seeds' if split == 'test' else 'val_seeds'} is empty: nothing to measure"
        )
    b = dict(conf["bootstrap"])
    b["samples"] = _int(b, "samples", 1, "bootstrap.")
    b["block"] = _int(b, "block", 1, "bootstrap.")
    b["seed"] = _int(b, "seed", 0, "bootstrap.")
    lvl = b["level"]
    if isinstance(lvl, bool) or not isinstance(lvl, (int, float)) or not 0.0 < float(lvl) < 1.0:
        raise ColonMapperError(f"bootstrap.level={lvl!r}: expected a number in (0, 1)")
    b["level"] = float(lvl)
    size = conf.get("input_size")
    if size is not None and (isinstance(size, bool) or not isinstance(size, int) or size < 32):
        raise ColonMapperError(f"input_size={size!r}: expected an integer >= 32, or null (each model its own)")
    check_center(conf.get("center", "none"))
    return {**conf, "cohort": c, "bootstrap": b, "split": split}


def cohort_roles(c: dict) -> dict[str, list[int]]:
    """The seeds of a cohort by role: test and validation patients and their reject images."""
    off = int(c["reject_offset"])
    return {
        "a suite test patient": list(c["test_seeds"]),
        "a suite validation patient": list(c["val_seeds"]),
        "suite reject images": [s + off for s in list(c["test_seeds"]) + list(c["val_seeds"])],
    }


# ------------------------------------------------------------------------------------------------------ cohort
@dataclass
class Patient:
    """One rendered patient of the cohort and the files the suite built for it."""

    seed: int
    root: Path

    def exploration(self, i: int) -> Path:
        return self.root / f"exploration_{i:02d}"

    @property
    def reject(self) -> Path:
        return self.root / "reject"

    @property
    def files(self) -> Path:
        return self.root / "suite"


def _phase_frames(n: int, phase: int, step: int) -> np.ndarray:
    return np.arange(phase * n, (phase + 1) * n, step)


def prepare_patient(seed: int, c: dict, root: Path) -> Patient:
    """Render the patient (resumed when interrupted) and build its benchmarks, canonical nodes and ground truth;
    every piece already there with these settings is kept."""
    p = Patient(int(seed), root / f"patient_{int(seed):04d}")
    settings = {k: c[k] for k in COHORT_KEYS}
    record = p.files / "settings.json"
    if record.is_file():
        old = json.loads(record.read_text())
        diff = sorted(k for k in COHORT_KEYS if old.get(k) != settings[k])
        if diff:
            raise ColonMapperError(
                f"{p.root}: built with other cohort settings ({', '.join(f'{k} {old.get(k)} != {settings[k]}' for k in diff)});"
                f" use another cohort.dir"
            )
    n = c["frames_per_phase"]
    if not (p.root / "summary.json").is_file():  # rendered, or resumed frame by frame after an interruption
        generate(
            {
                "patient": {"seed": p.seed, "length_mm": c["length_mm"]},
                "explorations": 2,
                "image_size": c["image_size"],
                "frames_per_phase": n,
                "reject": {"count": c["reject_count"], "seed_offset": c["reject_offset"]},
            },
            p.root,
        )
    e0, e1 = p.exploration(0), p.exploration(1)
    step = c["retrieval_step"]
    if not (p.files / "cross.json").is_file():
        intra = build_groundtruth_benchmark(
            f"intra_{p.seed}", e0, _phase_frames(n, 1, step), e0, _phase_frames(n, 0, step), c["overlap"], 20
        )
        cross = build_groundtruth_benchmark(
            f"cross_{p.seed}", e1, _phase_frames(n, 1, step), e0, _phase_frames(n, 1, step), c["overlap"]
        )
        save_benchmark(p.files / "intra.json", intra)
        save_benchmark(p.files / "cross.json", cross)
    if not (p.files / "truth.npz").is_file():
        build_canonical_nodes(p, c)
    write_json_atomic(record, settings)
    return p


def build_canonical_nodes(p: Patient, c: dict) -> None:
    """The map's nodes from exploration 0's withdrawal (SIFT, every frame matched), and per localization query its
    region label and true node (the node whose images overlap it most, if by ``overlap``; else -1)."""
    n = c["frames_per_phase"]
    e0 = p.exploration(0)
    seq = open_sequence(e0, frames=f"{n}:{2 * n}")
    mask = np.asarray(cv2.imread(str(e0 / "mask.png"), 0))
    labels0 = read_labels(e0 / "labels.csv")
    # the descriptors only decide skips, and n_skip=0 never skips: zeros keep any model out of the node cut
    zeros = np.zeros((len(seq), 1), np.float32)
    topo, stats = build_map(
        seq, zeros, SiftMatcher(mask), MapperConfig(s_skip=1.0, n_skip=0, min_matches=c["min_matches"]), "canonical",
        labels0,
    )  # fmt: skip
    ids_m, occ_m = load_coverage(e0)
    row_m = {int(f): i for i, f in enumerate(ids_m)}
    img_occ = occ_m[[row_m[int(f)] for f in topo.image_frames]]
    arrays = {
        "node_ptr": topo.node_ptr,
        "image_frames": topo.image_frames,
        "node_labels": np.asarray(topo.node_labels, "U16"),
        "edges": topo.edges,
    }
    for name, (e, phase) in EXPERIMENTS.items():
        seq_dir = p.exploration(e)
        frames = _phase_frames(n, phase, c["query_step"])
        labels = read_labels(seq_dir / "labels.csv")
        ids_q, occ_q = load_coverage(seq_dir)
        row_q = {int(f): i for i, f in enumerate(ids_q)}
        ov = covisibility(occ_q[[row_q[int(f)] for f in frames]], img_occ)  # (queries, map images)
        node_ov = np.maximum.reduceat(ov, topo.node_ptr[:-1], axis=1)
        true_node = np.where(node_ov.max(1) >= c["overlap"], node_ov.argmax(1), -1)
        arrays[f"{name}_frames"] = frames.astype(np.int64)
        arrays[f"{name}_labels"] = np.array([labels.get(int(f), "none") for f in frames], "U16")
        arrays[f"{name}_true_node"] = true_node.astype(np.int64)
    save_npz_atomic(p.files / "truth.npz", **arrays)
    write_json_atomic(p.files / "map_stats.json", stats)


def prepare_cohort(conf: dict, seeds: list[int] | None = None) -> list[Patient]:
    """The patients of ``conf``'s split (or ``seeds``), rendered and built where missing, after the role check."""
    c = conf["cohort"]
    check_disjoint(cohort_roles(c))
    root = Path(c["dir"])
    root.mkdir(parents=True, exist_ok=True)
    seeds = seeds if seeds is not None else c["test_seeds" if conf["split"] == "test" else "val_seeds"]
    patients = []
    for i, s in enumerate(seeds):
        t0 = time.time()
        patients.append(prepare_patient(s, c, root))
        logger.info("cohort: patient %d ready (%d of %d, %.0f s)", s, i + 1, len(seeds), time.time() - t0)
    return patients


# -------------------------------------------------------------------------------------------------- describers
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
        name, entry, lambda imgs: describe_array(model, imgs), getattr(model, "thresholds", None),
        model.config.get("aggregation", "gem"), tuple(model.input_size), model.fingerprint, model,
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
    return Describer(name, "untrained", lambda imgs: describe_array(model, imgs), None,
                     model.config.get("aggregation", "gem"), tuple(model.input_size), model.fingerprint, model)  # fmt: skip


def open_handcrafted(fit_patients: list[Patient], frames_per_phase: int) -> Describer:
    """Bag of RootSIFT words, its vocabulary fitted on the validation patients' entries (never on test frames)."""
    images = []
    for p in fit_patients:
        seq = open_sequence(p.exploration(0), frames=f"0:{frames_per_phase}:{max(1, frames_per_phase // 75)}")
        images += [img for _, img in seq]
    mask = np.asarray(cv2.imread(str(fit_patients[0].exploration(0) / "mask.png"), 0))
    bow = BagOfSiftWords(256, mask=mask).fit(images)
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


# -------------------------------------------------------------------------------------------------- evaluation
def _descriptors(d: Describer, p: Patient, e: int, cache_root: Path) -> tuple[np.ndarray, np.ndarray]:
    """(frame ids, descriptors) of every frame of an exploration; networks go through a cached store."""
    seq = open_sequence(p.exploration(e))
    if d.network is not None:
        h, w = d.input_size
        store = cache_root / f"{d.fingerprint}_{h}x{w}" / f"patient_{p.seed:04d}_exploration_{e:02d}.npz"
        return sequence_descriptors(d.network, seq, store)
    ids = np.asarray(seq.frame_ids, np.int64)
    chunks = [d.describe(np.stack([seq.read(int(f)) for f in ids[i : i + 128]])) for i in range(0, len(ids), 128)]
    return ids, np.concatenate(chunks)


def _per_query_recall(sim: np.ndarray, positives: list[list[int]], ks=(1, 5, 10)) -> dict[int, np.ndarray]:
    out = {k: np.full(len(positives), np.nan) for k in ks}
    for i, pos in enumerate(positives):
        if not pos:
            continue
        order = np.argsort(-sim[i], kind="stable")
        first = int(np.flatnonzero(np.isin(order, pos))[0])
        for k in ks:
            out[k][i] = float(first < k)
    return out


def evaluate_patient(d: Describer, p: Patient, conf: dict, cache_root: Path) -> dict:
    """One model on one patient: per-query AP and R@k of both benchmarks, and per frame what each localization
    method answered (the records every pooled number and interval is computed from)."""
    desc = {e: dict(zip(*(lambda ids, x: (ids.tolist(), x))(*_descriptors(d, p, e, cache_root)))) for e in (0, 1)}
    seqs = {str(p.exploration(e)): e for e in (0, 1)}

    def describe(seq: str, frames: list[int]) -> np.ndarray:
        e = seqs[str(seq)]
        return np.stack([desc[e][int(f)] for f in frames])

    rec: dict = {"seed": p.seed, "retrieval": {}, "localization": {}}
    for b in BENCHMARKS:
        bench = load_benchmark(p.files / f"{b}.json")
        sim = benchmark_similarity(bench, describe, center=conf.get("center", "none"))
        _, ap = mean_average_precision(sim, bench["positives"])
        r = _per_query_recall(sim, bench["positives"])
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
    th = resolve_thresholds(d.thresholds, d.aggregation, conf.get("thresholds", "checkpoint"))
    params = filter_params(th, dict(conf["filter"]))
    for name, (e, _) in EXPERIMENTS.items():
        frames = truth[f"{name}_frames"]
        q = describe(str(p.exploration(e)), frames.tolist())
        result = localize_descriptors(topo, q, reject, params, th["si_threshold"], conf.get("si_reject", "max"))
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
        spliced = localize_descriptors(topo, q[order], reject, params, th["si_threshold"], conf.get("si_reject", "max"))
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


# ---------------------------------------------------------------------------------------------------- statistics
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


def _check_same_input(a: Describer, b: Describer) -> None:
    if a.input_size and b.input_size and a.input_size != b.input_size:
        raise ColonMapperError(
            f"compare {a.name} ({a.input_size[0]}x{a.input_size[1]}) with {b.name} "
            f"({b.input_size[0]}x{b.input_size[1]}): not the same input; pass input_size=N"
        )


# ---------------------------------------------------------------------------------------------------------- step
def run_suite(
    conf: dict | None = None, out: str | Path | None = None, *, device: str = "auto", overwrite: bool = False
) -> dict:
    """Evaluate ``conf``'s models on the cohort's ``split``; writes ``suite.json``, ``table.md`` and one records file
    per model under ``out`` and returns the summary."""
    conf = check_conf(merge_conf(default_conf, conf))
    out = Path(out if out is not None else conf["out"])
    out = prepare_output_dir(out, ["suite.json", "table.md"], overwrite)
    t0 = time.time()
    patients = prepare_cohort(conf)
    val_patients = patients if conf["split"] == "val" else None
    baselines = [str(b) for b in conf.get("baselines") or []]
    if "handcrafted" in baselines or "handcrafted" in [str(e) for e in conf.get("checkpoints") or []]:
        if not conf["cohort"]["val_seeds"]:
            raise ColonMapperError(
                "the handcrafted baseline fits its vocabulary on validation patients: cohort.val_seeds is empty"
            )
        val_patients = val_patients or prepare_cohort(conf, conf["cohort"]["val_seeds"])
    cohort_secs = time.time() - t0
    describers = open_describers(conf, str(resolve_device(device)), val_patients or [])
    check_held_out(describers, patients)
    pairs = resolve_pairs(conf, describers)
    by_name = {d.name: d for d in describers}
    for a, b in pairs:
        _check_same_input(by_name[a], by_name[b])
    cache_root = Path(conf["cohort"]["dir"]) / "descriptors"
    records: dict[str, list[dict]] = {}
    models: dict[str, dict] = {}
    for d in describers:
        t1 = time.time()
        records[d.name] = [evaluate_patient(d, p, conf, cache_root) for p in patients]
        secs = time.time() - t1
        per_patient = {str(r["seed"]): summarize([r]) for r in records[d.name]}
        models[d.name] = {
            "entry": d.entry,
            "fingerprint": d.fingerprint,
            "input_size": list(d.input_size) if d.input_size else None,
            "trained_on_phantom_seeds": list(d.trained_on),
            "pooled": summarize(records[d.name]),
            "per_patient": per_patient,
            "methods_compared": compare_methods(records[d.name], conf["bootstrap"]),
            "seconds": secs,
        }
        save_records(records_file(out, d.name), records[d.name])
        logger.info("suite: %s done in %.0f s", d.name, secs)
    comparisons = {f"{a} - {b}": compare_records(records[a], records[b], conf["bootstrap"]) for a, b in pairs}
    c = conf["cohort"]
    summary = {
        "format": FORMAT,
        "version": VERSION,
        "split": conf["split"],
        "seeds": {
            "test": c["test_seeds"], "validation": c["val_seeds"],
            "reject": {str(s): s + c["reject_offset"] for s in c["test_seeds"] + c["val_seeds"]},
            "measured": [p.seed for p in patients],
        },
        "cohort": {k: c[k] for k in COHORT_KEYS} | {"dir": str(Path(c["dir"]).resolve())},
        "filter": dict(conf["filter"]),
        "thresholds": conf.get("thresholds"),
        "si_reject": conf.get("si_reject"),
        "center": conf.get("center", "none"),
        "bootstrap": conf["bootstrap"],
        "models": models,
        "comparisons": comparisons,
        "seconds": {"cohort": cohort_secs, "total": time.time() - t0},
    }  # fmt: skip
    write_text_atomic(out / "table.md", render_table(summary), True)
    write_json_atomic(out / "suite.json", summary, True)  # last: a rerun checks it
    return summary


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


def run(cfg) -> None:
    """CLI entry: ``colonmapper suite checkpoints=[...] out=DIR``."""
    from omegaconf import OmegaConf

    conf = OmegaConf.to_container(cfg, resolve=True)
    s = run_suite(
        conf, conf["out"], device=str(conf.get("device", "auto")), overwrite=bool(conf.get("overwrite", False))
    )
    print(render_table(s), end="")
    print(f"wrote {Path(conf['out']) / 'suite.json'}")
