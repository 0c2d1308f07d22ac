"""Per-sequence COLMAP reconstruction with pycolmap (SIFT, sequential matching, incremental mapping).

The output folder of a sequence keeps COLMAP's standard layout, so it opens in COLMAP:
``database.db``, ``sparse/0``, ``sparse/1``, ... plus ``covis.npz`` and ``done.json``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import shutil
import signal
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

import colonmapper
from colonmapper.conf import load_conf
from colonmapper.data import natural_key, open_sequence, resolve_mask
from colonmapper.errors import ColonMapperError
from colonmapper.hloc import write_pairs
from colonmapper.outputs import claim_output_dir, release_output_dir, write_json_atomic
from colonmapper.phantom import covisibility, load_coverage
from colonmapper.pr import pair_precision_recall
from colonmapper.runtime import progress

from .covisibility import from_reconstructions, save_covis

logger = logging.getLogger(__name__)

# conf/covis.yaml's colmap block and the per-sequence settings beside it (what reconstruct_sequence reads)
default_conf = {
    **load_conf("covis", "colmap"),
    **{k: load_conf("covis", k) for k in ("calibration", "pose_order")},
    **{k: load_conf("common", k) for k in ("device",)},
}


LOW_REGISTRATION = 0.5  # below this fraction of frames registered, a reconstruction is warned about

# settings that change a reconstruction (threads, device and logging do not): a finished sequence is reused only
# for the same ones
_TASK_KEYS = ("overlap", "loop_detection", "vocab_tree", "max_num_features", "camera_model", "calibration",
              "pose_order", "min_shared_points", "min_model_size", "seed", "deterministic", "mask")  # fmt: skip


def task_key(frames: str | None, conf: dict) -> dict:
    """What a finished sequence was reconstructed with (stored in its ``done.json``)."""
    return {"frames": None if frames is None else str(frames), **{k: conf.get(k) for k in _TASK_KEYS}}


def _camera(seq, conf: dict) -> tuple[str, str]:
    """(COLMAP model, params string) from the sequence's calibration, or a model COLMAP estimates."""
    model = conf["camera_model"]
    intr = seq.intrinsics
    if intr and intr.get("colmap_model") and model in ("auto", intr["colmap_model"]):
        if intr.get("colmap_fit_error_px") is not None:
            logger.info(
                "%s: %s camera fitted to %s's %s model (worst error %.2f px)",
                seq.root,
                intr["colmap_model"],
                intr.get("source", "the calibration"),
                intr["model"],
                intr["colmap_fit_error_px"],
            )
        return intr["colmap_model"], ",".join(_param(v) for v in intr["colmap_params"])
    guessed = "SIMPLE_RADIAL" if model == "auto" else model
    if model == "auto" or not intr:
        logger.warning(
            "%s: no camera calibration found (calibration=FILE): COLMAP will estimate a %s camera from the images",
            seq.root,
            guessed,
        )
    return guessed, ""


def _warn_camera(seq_path: str, conf: dict) -> None:
    """On this process's console: the camera COLMAP will use when the sequence has no calibration (a 140-degree
    fisheye estimated as SIMPLE_RADIAL changes every pose, quietly)."""
    try:
        seq = open_sequence(seq_path, calibration=conf["calibration"], pose_order=conf["pose_order"])
    except ColonMapperError:
        return  # the child reports it
    _camera(seq, conf)


def _param(v: float) -> str:
    """A camera parameter for COLMAP: 6 decimals as always for focal lengths and centres, 9 digits for the
    small distortion terms a fitted fisheye has."""
    return f"{v:.6f}" if v == 0 or abs(v) >= 1 else f"{v:.9g}"


def _frames_for_colmap(seq_path: str, frames: str | None, conf: dict):
    """(sequence, image names relative to its root, name -> frame id): COLMAP reads image files by name."""
    seq = open_sequence(seq_path, frames=frames, calibration=conf["calibration"], pose_order=conf["pose_order"])
    if len(seq) < 3:
        raise ColonMapperError(f"{seq_path}: {len(seq)} frames, too short to reconstruct (need >= 3)")
    if seq.paths is None:
        raise ColonMapperError(f"{seq_path}: COLMAP needs image files; extract the video's frames to a folder first")
    image_root = Path(seq.root)
    names = [str(Path(seq.paths[int(f)]).relative_to(image_root)) for f in seq.frame_ids]
    return seq, names, {n: int(f) for n, f in zip(names, seq.frame_ids)}


def _reader_options(pycolmap, seq, seq_path: str, conf: dict, out: Path):
    """COLMAP's image reader: the camera model (and parameters) and the endoscope mask (written beside the model)."""
    reader = pycolmap.ImageReaderOptions()
    model, params = _camera(seq, conf)
    reader.camera_model = model
    if params:
        reader.camera_params = params
    mask = resolve_mask(conf["mask"], seq)
    if mask is not None:
        h, w = seq.image_shape
        if mask.shape != (h, w):
            raise ColonMapperError(f"{seq_path}: mask is {mask.shape[1]}x{mask.shape[0]} but frames are {w}x{h}")
        cv2.imwrite(str(out / "mask.png"), mask)
        reader.camera_mask_path = str(out / "mask.png")
    return reader


def _extract_and_match(pycolmap, db: Path, image_root: Path, names: list[str], reader, conf: dict) -> None:
    """SIFT features of every image, then sequential matching (``overlap`` neighbours, optional loop detection)."""
    ext = pycolmap.FeatureExtractionOptions()
    ext.sift.max_num_features = int(conf["max_num_features"])
    threads = _threads(conf)
    ext.num_threads = threads
    dev = {"auto": pycolmap.Device.auto, "cpu": pycolmap.Device.cpu, "cuda": pycolmap.Device.cuda}.get(
        str(conf["device"]).split(":")[0], pycolmap.Device.auto
    )
    ext.use_gpu = dev != pycolmap.Device.cpu
    pycolmap.extract_features(
        db,
        image_root,
        image_names=names,
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=ext,
        device=dev,
    )
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = int(conf["overlap"])
    if conf["loop_detection"]:
        if not conf["vocab_tree"]:
            raise ColonMapperError("loop_detection=true needs vocab_tree=PATH (a COLMAP vocabulary tree)")
        pairing.loop_detection = True
        pairing.vocab_tree_path = str(conf["vocab_tree"])
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = threads
    matching.use_gpu = ext.use_gpu
    pycolmap.match_sequential(db, matching_options=matching, pairing_options=pairing, device=dev)


def _threads(conf: dict) -> int:
    # threads interleave draws from COLMAP's generator: only one thread repeats a run exactly (measured)
    return 1 if conf["deterministic"] else int(conf["num_threads"])


PROGRESS_FILE = "progress.json"  # a running sequence's step (features, matching, mapping) and images registered


def report_step(out: Path, step: str, done: int = 0, total: int = 0) -> None:
    """Where a sequence's reconstruction is, for the parent's progress bar (written atomically, read by polling)."""
    write_json_atomic(out / PROGRESS_FILE, {"step": step, "done": int(done), "total": int(total)})


def _incremental_mapping(
    pycolmap, db: Path, image_root: Path, sparse: Path, conf: dict, seq_path: str, total: int = 0
) -> dict:
    """COLMAP's incremental mapper with several models allowed (a colonoscopy breaks into clusters); the models
    that registered images, by id. Each registered image is counted into ``progress.json`` (at most twice a second)."""
    opts = pycolmap.IncrementalPipelineOptions()
    opts.min_model_size = int(conf["min_model_size"])
    opts.num_threads = _threads(conf)
    opts.multiple_models = True
    sparse.mkdir(exist_ok=True)
    count, last = [0], [0.0]

    def registered() -> None:
        count[0] += 1
        if time.time() - last[0] > 0.5:
            last[0] = time.time()
            report_step(sparse.parent, "mapping", count[0], total)

    recs = pycolmap.incremental_mapping(db, image_root, sparse, opts, next_image_callback=registered)
    recs = {k: r for k, r in recs.items() if r.num_reg_images() > 0}
    if not recs:
        raise ColonMapperError(f"{seq_path}: COLMAP registered no model (too dark, too short or textureless?)")
    return recs


def reconstruct_sequence(seq_path: str, out_dir: str, conf: dict, frames: str | None = None) -> dict:
    """Run the pipeline on one sequence; returns its summary row (errors are reported, not raised)."""
    import pycolmap  # imported in the worker process only (see _run_isolated: import order matters to pycolmap)

    t0 = time.time()
    conf = {**default_conf, **conf}
    if not conf.get("verbose"):
        pycolmap.logging.minloglevel = 2  # COLMAP's per-image INFO lines would drown the progress
    out = Path(out_dir)
    row: dict = {"sequence": str(seq_path), "name": out.name}
    try:
        seq, names, name_to_frame = _frames_for_colmap(seq_path, frames, conf)
        out.mkdir(parents=True, exist_ok=True)
        db = out / "database.db"
        for p in (db, out / "sparse"):
            if p.exists():
                shutil.rmtree(p) if p.is_dir() else p.unlink()
        if conf["seed"] is not None:
            pycolmap.set_random_seed(int(conf["seed"]))
        reader = _reader_options(pycolmap, seq, seq_path, conf, out)
        report_step(out, "features and matching", 0, len(names))
        _extract_and_match(pycolmap, db, Path(seq.root), names, reader, conf)
        report_step(out, "mapping", 0, len(names))
        recs = _incremental_mapping(pycolmap, db, Path(seq.root), out / "sparse", conf, seq_path, len(names))
        covis = from_reconstructions(recs, name_to_frame, seq.frame_ids, int(conf["min_shared_points"]))
        _renumber_models(out / "sparse", covis)
        save_covis(out / "covis.npz", covis, str(seq.root), "colmap")
        write_hloc_pairs(out, db, covis, {f: n for n, f in name_to_frame.items()})
        row.update(covis_stats(covis, seq))
        if row["registered_fraction"] < LOW_REGISTRATION:
            logger.warning(
                "%s: COLMAP registered only %d of %d frames (%.0f%%): most of the sequence gives no training pairs",
                seq_path, row["registered"], row["frames"], 100 * row["registered_fraction"],
            )  # fmt: skip
        row["task"] = task_key(frames, conf)
    except ColonMapperError as e:
        row["error"] = str(e)
        logger.error("%s", e)
    except Exception as e:  # pycolmap failures must not stop the other sequences
        row["error"] = f"{seq_path}: {type(e).__name__}: {e}"
        logger.error("%s", row["error"])
    row["seconds"] = time.time() - t0
    (out / PROGRESS_FILE).unlink(missing_ok=True)
    if "error" not in row:
        write_json_atomic(out / "done.json", row)
    return row


def running_steps(folders: list[Path]) -> str:
    """``name: mapping 120/400`` for each sequence whose ``progress.json`` says it is running (the bar's postfix)."""
    parts = []
    for folder in folders:
        try:
            p = json.loads((folder / PROGRESS_FILE).read_text())
        except (OSError, ValueError):
            continue
        count = f" {p['done']}/{p['total']} registered" if p.get("step") == "mapping" and p.get("total") else ""
        parts.append(f"{folder.name}: {p.get('step')}{count}")
    return "; ".join(parts)


PAIR_ID_BASE = 2147483647  # COLMAP's pair_id = image_id1 * 2^31-1 + image_id2 (image_id1 < image_id2)


def matched_pairs(database: Path) -> list[tuple[str, str]]:
    """The image pairs COLMAP's matcher tried (its ``matches`` table), by image name, in pair order."""
    with contextlib.closing(sqlite3.connect(f"file:{database}?mode=ro", uri=True)) as con:
        names = dict(con.execute("SELECT image_id, name FROM images"))
        ids = sorted(int(r[0]) for r in con.execute("SELECT pair_id FROM matches"))
    pairs = [(names[(p - p % PAIR_ID_BASE) // PAIR_ID_BASE], names[p % PAIR_ID_BASE]) for p in ids]
    # image ids follow COLMAP's reading order, not the sequence's: each pair in frame order
    return sorted((tuple(sorted(p, key=natural_key)) for p in pairs), key=lambda p: [natural_key(n) for n in p])


def write_hloc_pairs(out: Path, database: Path, covis: dict, frame_to_name: dict[int, str]) -> tuple[Path, Path]:
    """hloc's pairs files beside the model: ``pairs-sequential.txt`` (what COLMAP matched) and
    ``pairs-covisible.txt`` (the covisible pairs training takes positives from)."""
    seq_pairs = write_pairs(out / "pairs-sequential.txt", matched_pairs(database))
    cov = [(frame_to_name[int(a)], frame_to_name[int(b)]) for a, b in covis["pairs"]]
    return seq_pairs, write_pairs(out / "pairs-covisible.txt", cov)


def _renumber_models(sparse: Path, covis: dict) -> None:
    """Keep the models that own images as sparse/0..K-1 (the cluster ids); COLMAP's discarded or fully
    re-registered models must not look like clusters."""
    owners = np.unique(covis["cluster"][covis["cluster"] >= 0]).tolist()
    for d in sparse.iterdir():
        if d.is_dir() and d.name.isdigit() and int(d.name) not in owners:
            shutil.rmtree(d)
    new_id = {old: new for new, old in enumerate(owners)}
    for old, new in new_id.items():  # ascending, so a target name is always free
        if old != new:
            (sparse / str(old)).rename(sparse / str(new))
    reg = covis["cluster"] >= 0
    covis["cluster"][reg] = [new_id[int(c)] for c in covis["cluster"][reg]]


def covis_stats(covis: dict, seq) -> dict:
    """The summary row of a sequence's covisibility (and pair precision/recall where ground truth exists)."""
    reg = covis["cluster"] >= 0
    row = {
        "frames": int(len(covis["frame_ids"])),
        "registered": int(reg.sum()),
        "registered_fraction": float(reg.mean()),
        "clusters": int(len(np.unique(covis["cluster"][reg]))),
        "pairs": int(len(covis["pairs"])),
    }
    if (Path(seq.root) / "coverage.npz").is_file():
        # a bin counts as seen from 0.1% of a frame's pixels: COLMAP pairs may share only a small patch
        ids, occ = load_coverage(seq.root, min_fraction=0.001)
        ov = covisibility(occ, occ)
        p, r = pair_precision_recall(covis["pairs"], ov, ids, covis["frame_ids"][reg], any_overlap=0.01)
        # recall over the registered frames says how well COLMAP mines what it registered; over all frames,
        # how much of the sequence's covisibility training gets (3 of 80 registered can be "recall 1.000")
        _, r_all = pair_precision_recall(covis["pairs"], ov, ids, covis["frame_ids"], any_overlap=0.01)
        row.update(pair_precision=p, pair_recall=r, pair_recall_all_frames=r_all)
    return row


def _worker(args):
    seq_path, out_dir, conf, frames = args
    return reconstruct_sequence(seq_path, out_dir, conf, frames)


def worker_pythonpath() -> str:
    """The caller's import path for a child process (so a caller's own runner module imports there too), less the
    folders whose ``colonmapper/`` is not the package this process imported: they would shadow it."""

    ours = Path(colonmapper.__file__).resolve().parent
    keep = []
    for p in sys.path:
        if not p:
            continue
        candidate = Path(p) / "colonmapper"
        if candidate.is_dir() and candidate.resolve() != ours:
            continue
        keep.append(p)
    return os.pathsep.join(keep)


def _run_isolated(task: tuple, runner: Callable = _worker) -> dict:
    """One sequence in a fresh interpreter (``colmap_covis/worker.py``): a native crash inside COLMAP costs that
    sequence only, and the child's imports are in an order pycolmap survives, whatever the caller imported."""

    t0 = time.time()
    seq_path, out_dir, conf, frames = task
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="colonmapper-covis-") as tmp:
        task_file, row_file = Path(tmp) / "task.json", Path(tmp) / "row.json"
        task_file.write_text(
            json.dumps(
                {
                    "sequence": os.path.abspath(seq_path),
                    "out_dir": os.path.abspath(out),
                    "conf": conf,
                    "frames": frames,
                    "runner": f"{runner.__module__}:{runner.__qualname__}",
                    "parent_pid": os.getpid(),
                }
            )
        )
        env = {**os.environ, "PYTHONPATH": worker_pythonpath()}
        # started in the temporary folder: a `colonmapper/` folder in the caller's working directory (the
        # repository root, with a regular install) must not hide the installed package from the child
        with open(out / "log.txt", "w") as log:
            proc = subprocess.run(
                [sys.executable, "-m", "colonmapper.colmap_covis.worker", str(task_file), str(row_file)],
                env=env,
                stdout=log,
                stderr=subprocess.STDOUT,
                cwd=tmp,
            )
        if proc.returncode == 0 and row_file.is_file():
            row = {**json.loads(row_file.read_text()), "sequence": seq_path}  # as the caller named it
            if "error" in row:  # the child logged it into log.txt only
                logger.error("%s", row["error"])
            return row
    how = f"signal {signal.Signals(-proc.returncode).name}" if proc.returncode < 0 else f"exit {proc.returncode}"
    error = f"{seq_path}: COLMAP's process died ({how}); its log is {out / 'log.txt'}"
    logger.error("%s", error)
    return {"sequence": seq_path, "name": out.name, "error": error, "seconds": time.time() - t0}


def reconstruct_all(
    sequences: list[str],
    out: str | Path,
    conf: dict,
    frames: str | None = None,
    workers: int = 1,
    resume: bool = True,
    isolate: bool = True,
    runner: Callable = _worker,
) -> list[dict]:
    """Reconstruct sequences, ``workers`` at a time, each in its own process (``isolate``); finished ones
    (``done.json``) are skipped. ``runner`` is the per-sequence function, importable by module and name (the
    child process imports it)."""

    out = Path(out)
    names = _unique_names(sequences)
    rows, todo = [None] * len(sequences), []
    for i, (s, n) in enumerate(zip(sequences, names)):
        done = out / n / "done.json"
        if resume and done.is_file():
            row = json.loads(done.read_text())
            want, had = task_key(frames, conf), row.get("task")
            if had is not None and had != want:
                changed = sorted(k for k in want if had.get(k) != want[k])
                raise ColonMapperError(
                    f"{done.parent}: reconstructed with other settings ({', '.join(f'{k}={had.get(k)}' for k in changed)}"
                    f"); pass overwrite=true to redo it or choose another out="
                )
            rows[i] = {**row, "resumed": True}
            logger.info("%s: already reconstructed, skipping", s)
        else:
            if isolate:  # the child's warnings go to its log.txt: say here what changes the result
                _warn_camera(str(s), conf)
            todo.append((i, (str(s), str(out / n), conf, frames)))
    parallel = max(1, min(workers, len(todo)))
    if parallel > 1:  # the cores are shared between the sequences
        per = {**conf, "num_threads": max(1, (os.cpu_count() or 2) // parallel)}
        todo = [(i, (a[0], a[1], per, a[3])) for i, a in todo]
    folders = [Path(a[1]) for _, a in todo]
    # one writer per sequence folder: the jobs of a sweep share out=, and two of them given one sequence would
    # write one COLMAP database; a folder whose writer was killed is taken over
    claimed: list[Path] = []
    try:
        for folder in folders:
            claimed.append(claim_output_dir(folder))
        if not isolate:
            for i, a in todo:
                rows[i] = runner(a)
            return rows
        return _reconstruct_isolated(todo, rows, parallel, runner)
    finally:
        for folder in claimed:
            release_output_dir(folder, failed=not (folder / "done.json").is_file())


def _reconstruct_isolated(todo: list, rows: list, parallel: int, runner: Callable) -> list[dict]:
    folders = [Path(a[1]) for _, a in todo]
    todo_dirs = {i: a[1] for i, a in todo}
    stop = threading.Event()

    def poll(bar) -> None:  # the step of each running sequence: a bar at 0/2 for hours tells nothing
        while not stop.wait(2.0):
            steps = running_steps(folders)
            if steps:
                bar.set_postfix_str(steps, refresh=True)
                logger.debug("COLMAP: %s", steps)

    with ThreadPoolExecutor(parallel) as threads, progress(total=len(todo), desc="COLMAP sequences") as bar:
        watcher = threading.Thread(target=poll, args=(bar,), daemon=True)
        watcher.start()
        try:
            for (i, _), row in zip(todo, threads.map(lambda t: _run_isolated(t[1], runner), todo)):
                rows[i] = row
                bar.update()
                if "error" not in row:
                    logger.info(
                        "%s: %d/%d frames registered in %d cluster(s), %.0f s; COLMAP's log: %s",
                        row["name"], row["registered"], row["frames"], row["clusters"], row["seconds"],
                        Path(todo_dirs[i]) / "log.txt",
                    )  # fmt: skip
        finally:
            stop.set()
            watcher.join(timeout=5)
    return rows


def _unique_names(sequences: list[str]) -> list[str]:
    names, seen = [], {}
    for s in sequences:
        p = Path(s)
        n = p.name if p.name else p.parent.name
        if n in seen:
            seen[n] += 1
            n = f"{n}_{seen[n]}"
        else:
            seen[n] = 0
        names.append(re.sub(r"[^\w.-]", "_", n))
    return names
