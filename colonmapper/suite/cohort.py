"""The suite's cohort: phantom patients rendered once (two explorations, reject images), their retrieval
benchmarks and the canonical map of exploration 0's withdrawal, all from ground truth and frames alone."""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from colonmapper.conf import load_conf
from colonmapper.data import open_sequence, read_labels
from colonmapper.errors import ColonMapperError
from colonmapper.evaluation import (
    build_groundtruth_benchmark,
    save_benchmark,
)
from colonmapper.mapping import canonical_nodes
from colonmapper.outputs import save_npz_atomic, write_json_atomic
from colonmapper.phantom import RESERVED, UNVERSIONED, check_disjoint, covisibility, generate, load_coverage

logger = logging.getLogger("colonmapper.suite")


BENCHMARKS = ("intra", "cross")


#: experiment -> (exploration index, phase: 0 entry / 1 withdrawal) of its queries; the map is exploration 0's withdrawal
EXPERIMENTS = {"intra": (0, 0), "cross_entry": (1, 0), "cross_withdrawal": (1, 1)}


#: the cohort settings a patient's files depend on: a cohort folder made with others is refused, never reused
COHORT_KEYS = (
    "image_size", "frames_per_phase", "reject_offset", "reject_count", "retrieval_step", "query_step", "overlap",
    "min_matches", "length_mm", "phantom_version",
)  # fmt: skip
#: a cohort recorded before a key existed was built with its value here
KEY_BEFORE_RECORDED = {"phantom_version": UNVERSIONED}


def cohort_roles(c: dict) -> dict[str, list[int]]:
    """The seeds of a cohort by role: test and validation patients and their reject images."""
    off = int(c["reject_offset"])
    return {
        "a suite test patient": list(c["test_seeds"]),
        "a suite validation patient": list(c["val_seeds"]),
        "suite reject images": [s + off for s in list(c["test_seeds"]) + list(c["val_seeds"])],
    }


def cohort_reserved(c: dict) -> dict[str, list[int]]:
    """Seeds a cohort's patients must not take: the project's training roles, and for the anatomical phantom
    every version-1 cohort too (a version-2 cohort is new patients, not old seeds re-rendered)."""
    reserved = {k: list(v) for k, v in RESERVED.items()}
    if int(c["phantom_version"]) == 2:
        v1 = load_conf("suite", "cohort")
        reserved["a version-1 suite test patient"] = list(v1["test_seeds"])
        reserved["a version-1 suite validation patient"] = list(v1["val_seeds"])
    return reserved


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
        built = {k: old.get(k, KEY_BEFORE_RECORDED.get(k)) for k in COHORT_KEYS}
        diff = sorted(k for k in COHORT_KEYS if built[k] != settings[k])
        if diff:
            raise ColonMapperError(
                f"{p.root}: built with other cohort settings ({', '.join(f'{k} {built[k]} != {settings[k]}' for k in diff)});"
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
                "version": c["phantom_version"],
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
    topo, stats = canonical_nodes(seq, mask, labels0, c["min_matches"])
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
    check_disjoint(cohort_roles(c), cohort_reserved(c))
    root = Path(c["dir"])
    root.mkdir(parents=True, exist_ok=True)
    seeds = seeds if seeds is not None else c["test_seeds" if conf["split"] == "test" else "val_seeds"]
    patients = []
    for i, s in enumerate(seeds):
        t0 = time.time()
        patients.append(prepare_patient(s, c, root))
        logger.info("cohort: patient %d ready (%d of %d, %.0f s)", s, i + 1, len(seeds), time.time() - t0)
    return patients
