"""Write a phantom patient: explorations in the C3VD layout plus ground truth, a reject set, a contact sheet."""

from __future__ import annotations

import csv
import hashlib
import io
import json
import logging
import multiprocessing as mp
import os
import re
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import tifffile

from colonmapper.conf import load_conf, merge_conf
from colonmapper.data import parse_frames, read_labels, write_labels
from colonmapper.errors import ColonMapperError
from colonmapper.outputs import (
    _umask,
    atomic_dir,
    check_output,
    load_npz,
    prepare_output_dir,
    save_npz_atomic,
    write_json_atomic,
    write_text_atomic,
)
from colonmapper.runtime import progress

from .anatomy import anatomy_record, make_anatomical_patient
from .appearance import bake_atlas, make_appearance
from .camera import make_intrinsics
from .examination import examine
from .geometry import SEGMENTS, make_deformation, make_patient
from .mucosa import bake_mucosa, draw_preparation, make_exam_appearance
from .render import COVER_DS_MM, COVER_THETA_BINS, Renderer, camera_pose
from .trajectory import NUISANCES, TrajectoryConfig, make_trajectory

logger = logging.getLogger(__name__)

default_conf = {k: v for k, v in load_conf("phantom").items() if k != "out"}  # conf/phantom.yaml


@dataclass
class ExplorationSpec:
    patient_seed: int
    index: int
    image_size: int
    frames_per_phase: int
    camera: dict
    trajectory: dict
    nuisances: dict
    nuisance_rate: float
    deformation: dict
    appearance: dict
    fluid_pools: int
    fps: float
    length_mm: float | None = None
    frames: str | None = None
    extra: dict = field(default_factory=dict)
    version: int = 1  # 1: the texture phantom; 2: the anatomical phantom (phantom/anatomy.py, docs/phantom.md)


#: The mesh's ring spacing (mm) and columns at 256 px, per phantom version: version 2's folds are thin shelves.
MESH = {1: (1.5, 128), 2: (1.0, 160)}


def examination_of(seed: int, exploration: int, version: int = 2):
    """The scene exploration ``exploration`` of patient ``seed`` renders, with the default deformation and
    appearance settings: (colon, deformation, atlas, appearance, gravity, record)."""
    rng = np.random.default_rng([seed, 2, exploration])
    return _scene(seed, version, rng, default_conf["deformation"], default_conf["appearance"])


def _scene(
    seed: int,
    version: int,
    rng: np.random.Generator,
    deformation: dict,
    appearance: dict,
    length_mm: float | None = None,
):
    """A patient as one exploration sees it: (colon, deformation, atlas, appearance, gravity, record).

    Version 1 is the texture phantom, drawn exactly as it always was; version 2 draws the anatomical patient
    (fixed by ``seed``) and one examination of it from ``rng``."""
    if version == 1:
        patient = make_patient(seed, length_mm)
        atlas = bake_atlas(np.random.default_rng([seed, 1]), patient.length)
        deform = make_deformation(rng, **deformation)
        app = make_appearance(rng, **appearance)
        return patient, deform, atlas, app, None, {}
    patient = make_anatomical_patient(seed, length_mm)
    atlas = bake_mucosa(np.random.default_rng([seed, 21]), patient)
    base = make_deformation(rng, **deformation)
    colon, deform, exam, prep = examine(
        patient,
        rng,
        base,
        atlas.shape,
        atlas.ds,
        lambda scores: draw_preparation(rng, patient, atlas.shape, atlas.ds, scores),
    )
    app = make_exam_appearance(rng, prep)
    if not appearance.get("vary", True):
        app.tint[:] = 1.0
    record = {"anatomy": anatomy_record(patient), "examination": exam.record(), "_pools": exam.fluid_pools}
    return colon, deform, atlas, app, exam.gravity, record


def _build(spec: ExplorationSpec):
    """Everything a worker needs, rebuilt deterministically from the spec (cheap: ~1 s)."""
    rng = np.random.default_rng([spec.patient_seed, 2, spec.index])
    patient, deform, atlas, app, gravity, record = _scene(
        spec.patient_seed, spec.version, rng, spec.deformation, spec.appearance, spec.length_mm
    )
    intr = make_intrinsics(spec.camera["model"], spec.image_size, spec.image_size, spec.camera["fov_deg"])
    exam_pools = record.pop("_pools", None)  # version 2: where this examination's gravity puts the fluid
    pools = np.zeros((0, 2))
    if spec.nuisances["fluid"] and spec.fluid_pools > 0:
        pools = (
            exam_pools
            if spec.version == 2
            else np.stack(
                [rng.uniform(200, patient.length - 120, spec.fluid_pools), rng.uniform(15, 30, spec.fluid_pools)], 1
            )
        )
    tcfg = TrajectoryConfig(**{**spec.trajectory, "nuisances": spec.nuisances, "nuisance_rate": spec.nuisance_rate})
    cecum_len = patient.length - patient.boundaries[5]
    traj = make_trajectory(
        rng, patient.length, spec.frames_per_phase, tcfg, fps=spec.fps, end_margin_mm=min(45.0, 0.6 * cecum_len)
    )  # the deepest point reaches the cecum
    # mesh resolution follows the image: a pixel never spans many triangles nor a triangle many pixels
    scale = min(1.0, spec.image_size / 256)
    renderer = _renderer(patient, deform, atlas, app, intr, pools, gravity, spec.version, scale)
    if spec.version == 2:
        rate = record["examination"]["lens_events_per_100_frames"] * spec.nuisance_rate
        renderer.lens_spots = lens_events(np.random.default_rng([spec.patient_seed, 5, spec.index]), len(traj.s), rate)
    return patient, deform, intr, traj, renderer, pools, record


#: A file the phantom wrote before it recorded its version came from the texture phantom.
UNVERSIONED = 1


def recorded_version(meta: dict | None) -> int | None:
    """The phantom version a summary.json / phantom.json / reject.json records (None: no such file)."""
    return None if meta is None else int(meta.get("phantom_version", UNVERSIONED))


def generator_fingerprint(version: int) -> str:
    """A digest of the source files that generate ``version`` (recorded in every file the phantom writes): two
    renders with one fingerprint came from the same generator."""
    names = {
        1: ("geometry", "appearance", "camera", "trajectory", "render", "generate"),
        2: ("geometry", "appearance", "camera", "trajectory", "render", "generate", "anatomy", "mucosa", "examination"),
    }[version]
    h = hashlib.sha1()
    for name in names:
        h.update((Path(__file__).parent / f"{name}.py").read_bytes())
    return f"v{version}-{h.hexdigest()[:12]}"


def _renderer(patient, deform, atlas, app, intr: dict, pools: np.ndarray, gravity, version: int, scale: float):
    """The version's mesh at ``scale`` of its 256 px resolution (never below half)."""
    ring_step, n_theta = MESH[version]
    return Renderer(
        patient,
        deform,
        atlas,
        app,
        intr,
        fluid_pools=pools,
        ring_step=ring_step / max(scale, 0.5),
        n_theta=int(n_theta * max(scale, 0.5)),
        gravity=gravity,
        version=version,
    )


_WORKER: dict = {}


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _init_worker(spec: ExplorationSpec, out_dir: str, built: tuple | None = None) -> None:
    """A render process's scene; ``built``: the one this process already built for ``spec`` (no second build)."""
    cv2.setNumThreads(1)
    _WORKER["built"] = built if built is not None else _build(spec)
    _WORKER["spec"], _WORKER["out"] = spec, Path(out_dir)


def lens_events(rng: np.random.Generator, n: int, rate_per_100: float) -> dict[int, tuple]:
    """Frames whose lens carries mucus or debris (version 2): frame -> (x, y, radius, dark), 5-25 frames each."""
    spots: dict[int, tuple] = {}
    for _ in range(int(rng.poisson(rate_per_100 * n / 100))):
        a, length = int(rng.integers(0, max(1, n - 1))), int(rng.integers(5, 26))
        spot = (
            float(rng.uniform(0.2, 0.8)),
            float(rng.uniform(0.2, 0.8)),
            float(rng.uniform(0.06, 0.2)),
            bool(rng.random() < 0.4),
        )
        for k in range(a, min(n, a + length)):
            spots[k] = spot
    return spots


def _render_frame(k: int):
    patient, deform, intr, traj, renderer, pools, _ = _WORKER["built"]
    spec, out = _WORKER["spec"], _WORKER["out"]
    rng = np.random.default_rng([spec.patient_seed, 3, spec.index, k])
    flags = {n: bool(v[k]) for n, v in traj.flags.items()}
    near_pool = bool(len(pools)) and bool(np.any(np.abs(traj.s[k] - pools[:, 0]) < pools[:, 1] + 20))
    flags["bubbles"] = near_pool and rng.random() < 0.5
    spot = renderer.lens_spots.get(k)
    if spot:
        flags["lens_spot"] = spot
    pose = camera_pose(
        patient, deform, traj.s[k], traj.offset[k], traj.yaw[k], traj.pitch[k], traj.roll[k], traj.retro[k]
    )
    fr = renderer.render(pose, traj.s[k], traj.time[k], flags, rng)
    cv2.imwrite(str(out / f"{k:04d}_color.png"), cv2.cvtColor(fr.rgb, cv2.COLOR_RGB2BGR))
    depth16 = np.clip(fr.depth_mm / 100.0 * 65535.0, 0, 65535).astype(np.uint16)
    tifffile.imwrite(str(out / f"{k:04d}_depth.tiff"), depth16, compression="zlib")  # no extra codecs needed
    fluid = flags["bubbles"] or fr.fluid_fraction > 0.05
    result = (k, pose, fr.coverage, fluid, fr.fluid_fraction)
    _save_state(out, result)  # after the images: a frame with a state file is complete (resume)
    return result


def _state_path(folder: Path, k: int) -> Path:
    return folder / f"{k:04d}_state.npz"


def _save_state(folder: Path, result: tuple) -> None:
    k, pose, coverage, fluid, fluid_fraction = result
    save_npz_atomic(
        _state_path(folder, k), pose=pose, coverage=coverage, fluid=np.bool_(fluid), fluid_fraction=fluid_fraction
    )


def _load_state(folder: Path, k: int) -> tuple | None:
    """A frame rendered by an interrupted run (its images and its state file), or None."""
    try:
        z = load_npz(_state_path(folder, k))
    except ColonMapperError:
        return None
    return k, z["pose"], z["coverage"], bool(z["fluid"]), float(z["fluid_fraction"])


def _spec_record(spec: "ExplorationSpec") -> dict:
    return json.loads(json.dumps(asdict(spec)))


def finished_exploration(spec: "ExplorationSpec", out: Path) -> dict | None:
    """The summary of ``out`` if it is this spec's complete rendering (a rerun after a kill keeps it)."""
    try:
        meta = json.loads((out / "phantom.json").read_text())
    except (OSError, ValueError):
        return None
    if meta.get("spec") != _spec_record(spec):
        return None
    return {"path": str(out), "frames": meta["frames"], "phases": meta["phases"], "seconds": 0.0, "resumed": True}


def clean_leftovers(folder: Path) -> list[Path]:
    """Remove the hidden temporary files and folders a killed run left (``.name.XXXX``, not ``.partial``)."""
    removed = []
    if not folder.is_dir():
        return removed
    for p in folder.iterdir():
        if p.name.startswith(".") and not p.name.endswith(".partial") and re.match(r"^\.[^.].*\.\w{8}", p.name):
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
            removed.append(p)
    if removed:
        logger.info("%s: removed %d leftover temporary file(s) of an interrupted run", folder, len(removed))
    return removed


def frame_label(region: str, flags: dict, retro: float, fluid_fraction: float) -> str:
    if flags.get("redout") or flags.get("wall_closeup") or fluid_fraction > 0.5:
        return "none"
    if retro > np.pi / 2:
        return "retroflexure"
    return region


def _render_frames(
    spec: ExplorationSpec, tmp: Path, todo: list[int], results: list, workers: int, name: str, built: tuple
):
    """Render the frames ``todo`` into ``results`` (by frame), on ``workers`` processes; each leaves its state file
    in ``tmp``, so that a killed run resumes."""
    if workers > 1 and todo:
        ctx = mp.get_context("spawn")  # fork deadlocks on threads the parent holds (cv2, Embree)
        with ctx.Pool(workers, initializer=_init_worker, initargs=(spec, str(tmp))) as pool:
            for r in progress(
                pool.imap_unordered(_render_frame, todo, chunksize=8), total=len(todo), desc=f"render {name}"
            ):
                results[r[0]] = r
    elif todo:
        _init_worker(spec, str(tmp), built)  # in this process: the scene write_exploration built
        for k in progress(todo, desc=f"render {name}"):
            results[k] = _render_frame(k)


def _write_frame_tables(tmp: Path, patient, traj, ids: np.ndarray, results: list) -> None:
    """``nuisances.csv`` (each frame's phase, position and nuisances) and ``labels.csv`` (its region label)."""
    regions = patient.region_of(traj.s)
    labels, rows = {}, io.StringIO()
    w = csv.writer(rows, lineterminator="\n")
    w.writerow(["frame", "phase", "s_mm", *NUISANCES, "bubbles_or_fluid"])
    for j, k in enumerate(ids):
        flags = {name: bool(traj.flags[name][k]) for name in NUISANCES}
        flags["fluid"] = bool(results[j][3])
        labels[int(k)] = frame_label(SEGMENTS[regions[k]], flags, traj.retro[k], results[j][4])
        phase = "entry" if traj.phase[k] == 0 else "withdrawal"
        w.writerow([int(k), phase, f"{traj.s[k]:.2f}", *[int(flags[name]) for name in NUISANCES], int(results[j][3])])
    write_text_atomic(tmp / "nuisances.csv", rows.getvalue())
    write_labels(tmp / "labels.csv", labels)


def write_exploration(
    spec: ExplorationSpec, out: Path, workers: int = default_conf["workers"], overwrite: bool = False
) -> dict:
    t0 = time.time()
    built = _build(spec)
    patient, deform, intr, traj, renderer, pools, record = built
    n_total = len(traj.s)

    ids = parse_frames(spec.frames, n_total)
    n = len(ids)
    if out.exists() and not overwrite:
        check_output(out, overwrite)
    # frames go to a fixed hidden folder with a state file each, so that a killed run resumes where it stopped
    tmp = out.parent / f".{out.name}.partial"
    if tmp.is_dir() and _read_json(tmp / "spec.json") != _spec_record(spec):
        shutil.rmtree(tmp)  # another spec's frames: nothing to resume
    tmp.mkdir(parents=True, exist_ok=True)
    write_json_atomic(tmp / "spec.json", _spec_record(spec))
    results: list = [None] * n_total
    for k in ids.tolist():
        results[k] = _load_state(tmp, k)
    todo = [k for k in ids.tolist() if results[k] is None]
    if len(todo) < n:
        logger.info("%s: resuming, %d of %d frames already rendered", out, n - len(todo), n)
    _render_frames(spec, tmp, todo, results, workers, out.name, built)
    # the metadata of the complete rendering, then one rename into place
    results = [results[k] for k in ids]
    poses = np.stack([r[1] for r in results])
    coverage = np.stack([r[2] for r in results])
    # pose.txt: 16 comma-separated values per frame, column-major camera-to-world (C3VD v1)
    write_text_atomic(tmp / "pose.txt", "".join(",".join(f"{v:.6f}" for v in p.T.ravel()) + "\n" for p in poses))
    write_json_atomic(tmp / "intrinsics.json", {**intr, "depth_scale_mm": 100.0 / 65535.0})
    _write_frame_tables(tmp, patient, traj, ids, results)
    save_npz_atomic(
        tmp / "coverage.npz",
        frame_ids=ids,
        counts=coverage,
        s_bin_mm=np.float32(COVER_DS_MM),
        theta_bins=np.int32(COVER_THETA_BINS),
    )
    mask = renderer.fov.astype(np.uint8) * 255
    cv2.imwrite(str(tmp / "mask.png"), mask)
    nf = spec.frames_per_phase
    # phases as start:stop slices of this sequence's (rendered) frames, by frame id
    phases = {"entry": f"0:{int(np.searchsorted(ids, nf))}", "withdrawal": f"{int(np.searchsorted(ids, nf))}:{n}"}
    meta = {
        "patient_seed": spec.patient_seed,
        "exploration": spec.index,
        "frames": n,
        "phases": phases,
        "length_mm": patient.length,
        "segment_boundaries_mm": patient.boundaries.tolist(),
        "segments": list(SEGMENTS),
        "fluid_pools_mm": pools.tolist(),
        "spec": asdict(spec),
        "phantom_version": spec.version,
        "generator": generator_fingerprint(spec.version),
        **record,
    }
    write_json_atomic(tmp / "phantom.json", meta)
    for k in ids.tolist():
        _state_path(tmp, k).unlink(missing_ok=True)
    (tmp / "spec.json").unlink()
    os.chmod(tmp, 0o777 & ~_umask())
    if out.exists():
        shutil.rmtree(out)
    os.replace(tmp, out)
    secs = time.time() - t0
    logger.info("%s: %d frames in %.1f s (%.1f frames/s)", out, n, secs, n / secs)
    return {"path": str(out), "frames": n, "phases": phases, "seconds": secs}


def write_reject_set(
    seed: int, count: int, image_size: int, out: Path, camera: dict, overwrite: bool = False, *, version: int
) -> dict:
    """Wall close-ups, red-outs and fluid of another patient, for the localization reject node."""
    rng = np.random.default_rng([seed, 4])
    patient, deform, atlas, app, gravity, _ = _scene(
        seed, version, rng, default_conf["deformation"] if version == 2 else {}, {}
    )
    camera = merge_conf(default_conf["camera"], camera)
    intr = make_intrinsics(camera["model"], image_size, image_size, camera["fov_deg"])
    pools = np.stack([np.linspace(200, patient.length - 150, 8), np.full(8, 30.0)], 1)
    renderer = _renderer(patient, deform, atlas, app, intr, pools, gravity, version, 1.0)
    with atomic_dir(out, overwrite=overwrite) as tmp:
        kinds = []
        for k in range(count):
            kind = ("wall", "redout", "fluid")[k % 3]
            if kind == "fluid":
                s = float(pools[rng.integers(len(pools)), 0]) - rng.uniform(5, 25)
                ang = rng.uniform(-0.3, 0.3)
                pose = camera_pose(patient, deform, s, np.array([0.0, 0.0]), ang, -1.0, 0.0, 0.0)
                flags = {"bubbles": True}
            else:
                s = float(rng.uniform(80, patient.length - 80))
                d = rng.uniform(0, 2 * np.pi)
                pose = camera_pose(
                    patient,
                    deform,
                    s,
                    0.7 * np.array([np.sin(d), -np.cos(d)]),
                    1.45 * np.cos(d),
                    1.45 * np.sin(d),
                    rng.uniform(0, 6.28),
                    0.0,
                )
                flags = {"redout": kind == "redout", "motion_blur": bool(rng.random() < 0.3)}
            fr = renderer.render(pose, s, 0.0, flags, rng)
            cv2.imwrite(str(tmp / f"reject_{k:03d}.png"), cv2.cvtColor(fr.rgb, cv2.COLOR_RGB2BGR))
            kinds.append(kind)
        write_json_atomic(
            tmp / "reject.json",
            {
                "patient_seed": seed,
                "kinds": kinds,
                "phantom_version": version,
                "generator": generator_fingerprint(version),
            },
        )
    return {"path": str(out), "frames": count}


def contact_sheet(
    seq_dir: Path, out_png: Path, count: int = 24, cols: int = 6, thumb: int = load_conf("view", "thumb")
) -> Path:
    labels = read_labels(seq_dir / "labels.csv")
    ids = sorted(labels)
    pick = [ids[i] for i in np.linspace(0, len(ids) - 1, count).astype(int)]
    tiles = []
    for fid in pick:
        img = cv2.imread(str(seq_dir / f"{fid:04d}_color.png"))
        img = cv2.resize(img, (thumb, thumb), interpolation=cv2.INTER_AREA)
        cv2.rectangle(img, (0, thumb - 18), (thumb, thumb), (0, 0, 0), -1)
        cv2.putText(
            img, f"{fid} {labels[fid]}", (3, thumb - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA
        )
        tiles.append(img)
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    sheet = np.concatenate([np.concatenate(tiles[i : i + cols], 1) for i in range(0, len(tiles), cols)], 0)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out_png), sheet)
    return out_png


def generate(conf: dict, out: str | Path, overwrite: bool = False) -> dict:
    """Render a patient's explorations and a reject set under ``out``; returns (and writes) the summary."""
    # None at the top level keeps the default (a CLI null); nested settings merge key by key
    conf = merge_conf(default_conf, {k: v for k, v in conf.items() if v is not None})
    out = prepare_output_dir(out)
    t0 = time.time()
    if out.exists() and any(out.iterdir()) and not overwrite:
        check_output(out / "summary.json", overwrite)  # a complete patient; an interrupted one resumes
    out.mkdir(parents=True, exist_ok=True)
    clean_leftovers(out)
    seed = int(conf["patient"]["seed"])
    size = int(conf["image_size"])
    version = int(conf["version"])
    if version not in MESH:
        raise ColonMapperError(f"phantom version must be one of {sorted(MESH)} (got {version})")
    sequences = []
    for e in range(int(conf["explorations"])):
        spec = ExplorationSpec(
            patient_seed=seed,
            index=e,
            image_size=size,
            frames_per_phase=int(conf["frames_per_phase"]),
            camera=dict(conf["camera"]),
            trajectory=dict(conf["trajectory"]),
            nuisances=dict(conf["nuisances"]),
            nuisance_rate=float(conf["nuisance_rate"]),
            deformation=dict(conf["deformation"]),
            appearance=dict(conf["appearance"]),
            fluid_pools=int(conf["fluid_pools"]),
            fps=float(conf["fps"]),
            length_mm=conf["patient"]["length_mm"],
            frames=conf.get("frames"),
            version=version,
        )
        folder = out / f"exploration_{e:02d}"
        info = None if overwrite else finished_exploration(spec, folder)
        if info is not None:
            logger.info("%s: already rendered with these settings, kept", folder)
        else:
            info = write_exploration(spec, folder, int(conf["workers"]), overwrite)
        sequences.append({"name": f"exploration_{e:02d}", **info})
    rej = None
    rej_seed, rej_count = seed + int(conf["reject"]["seed_offset"]), int(conf["reject"]["count"])
    done = _read_json(out / "reject" / "reject.json") if not overwrite else None
    if (
        done
        and done.get("patient_seed") == rej_seed
        and len(done.get("kinds", [])) == rej_count
        and recorded_version(done) == version
    ):
        rej = {"path": str(out / "reject"), "frames": rej_count}  # rendered before an interruption
    elif rej_count > 0:
        rej = write_reject_set(
            seed + int(conf["reject"]["seed_offset"]),
            int(conf["reject"]["count"]),
            size,
            out / "reject",
            dict(conf["camera"]),
            overwrite,
            version=version,
        )
    if sequences:
        contact_sheet(out / sequences[0]["name"], out / "contact_sheet.png")
    total_frames = sum(s["frames"] for s in sequences)
    secs = time.time() - t0
    summary = {
        "patient_seed": seed,
        "phantom_version": version,
        "generator": generator_fingerprint(version),
        "image_size": size,
        "sequences": sequences,
        "reject": rej,
        "frames": total_frames,
        "seconds": secs,
        "frames_per_second": total_frames / max(secs, 1e-9),
    }
    write_json_atomic(out / "summary.json", summary)
    return summary


def generate_cohort(conf: dict, out: str | Path, seeds: list[int], explorations: int = 1) -> list[Path]:
    """Several patients, ``out/patient_<seed>/``, each rendered by :func:`generate` with ``conf`` (patient seed
    and exploration count set here; no reject set). A patient already complete is reused, so an interrupted
    cohort resumes. Returns the exploration folders, patient by patient."""
    out = Path(out)
    dirs = []
    for seed in seeds:
        pdir = out / f"patient_{int(seed):04d}"
        done = _read_json(pdir / "summary.json")
        if recorded_version(done) != int(conf.get("version", default_conf["version"])):
            generate(
                {
                    **conf,
                    "patient": {**conf.get("patient", {}), "seed": int(seed)},
                    "explorations": explorations,
                    "reject": {"count": 0, "seed_offset": 1000},
                },
                pdir,
                overwrite=True,
            )
        dirs += [pdir / f"exploration_{e:02d}" for e in range(explorations)]
    return dirs
