"""Covisibility from COLMAP models someone else reconstructed (EndoMapper's), instead of reconstructing.

Layouts found by themselves beside a sequence: ``sparse/N/`` (COLMAP's own, binary or text), ``sparse/``
holding one model, and the CLiMB benchmark's ``results_txt/`` (``images.txt`` and ``points3D.txt``, often
without ``cameras.txt``; its ``scales.csv`` is metric scale, which covisibility does not need). Text models
are parsed here, so a model without cameras still reads; binary ones go through pycolmap.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from colonmapper.conf import load_conf
from colonmapper.data import open_sequence
from colonmapper.errors import ColonMapperError

from .covisibility import from_observations, observations, save_covis
from .reconstruct import covis_stats

logger = logging.getLogger(__name__)

#: Folders searched beside a sequence, in order, when no ``model=`` is given.
MODEL_FOLDERS = ("sparse", "results_txt")


def _is_model(folder: Path) -> bool:
    return (folder / "images.bin").is_file() or (folder / "images.txt").is_file()


def find_models(seq_dir: str | Path, model: str | Path | None = None) -> list[Path]:
    """Model folders of a sequence: ``model`` (one model, or a folder of numbered models), else found beside it."""
    candidates = [Path(model)] if model else [Path(seq_dir) / d for d in MODEL_FOLDERS]
    for folder in candidates:
        if not folder.is_dir():
            continue
        if _is_model(folder):
            return [folder]
        numbered = sorted(
            (p for p in folder.iterdir() if p.is_dir() and p.name.isdigit() and _is_model(p)), key=lambda p: int(p.name)
        )
        if numbered:
            return numbered
    where = model if model else f"{seq_dir} ({', '.join(MODEL_FOLDERS)})"
    raise ColonMapperError(f"{where}: no COLMAP model (a folder with images.bin or images.txt, or numbered ones)")


def read_text_observations(model_dir: Path) -> dict[str, np.ndarray]:
    """Image name -> observed 3D point ids from ``images.txt`` (or, where its 2D lines are empty,
    from the tracks of ``points3D.txt``).

    As COLMAP reads it: blank and ``#`` lines are skipped before an image line, and the line right after
    it holds that image's ``X Y POINT3D_ID`` triples (possibly none).
    """
    images_txt = model_dir / "images.txt"
    try:
        lines = images_txt.read_text().splitlines()
    except UnicodeDecodeError:
        raise ColonMapperError(f"{images_txt}: not a text file") from None
    names: dict[int, str] = {}
    obs: dict[str, np.ndarray] = {}
    k = 0
    while k < len(lines):
        line = lines[k].strip()
        k += 1
        if not line or line.startswith("#"):
            continue
        head = line.split()
        if len(head) < 10:
            raise ColonMapperError(
                f"{images_txt}:{k}: image line has {len(head)} fields, expected 10 "
                f"(IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME)"
            )
        points = lines[k].split() if k < len(lines) else []
        k += 1
        try:
            image_id = int(head[0])
            ids = np.array([int(v) for v in points[2::3]], np.int64)
        except ValueError:
            raise ColonMapperError(
                f"{images_txt}:{k - 1}: expected an integer image id and X Y POINT3D_ID triples"
            ) from None
        name = " ".join(head[9:])
        names[image_id] = name
        obs[name] = ids[ids >= 0]
    if obs and not any(len(v) for v in obs.values()) and (model_dir / "points3D.txt").is_file():
        obs = _tracks_from_points3d(model_dir / "points3D.txt", names)
    return obs


def _tracks_from_points3d(path: Path, names: dict[int, str]) -> dict[str, np.ndarray]:
    """Observations from ``POINT3D_ID X Y Z R G B ERROR TRACK[] (IMAGE_ID POINT2D_IDX)``."""
    per_image: dict[str, list[int]] = {n: [] for n in names.values()}
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) < 8 or (len(parts) - 8) % 2:
            raise ColonMapperError(
                f"{path}:{lineno}: expected POINT3D_ID X Y Z R G B ERROR then (IMAGE_ID POINT2D_IDX) pairs"
            )
        point = int(parts[0])
        for image_id in parts[8::2]:
            name = names.get(int(image_id))
            if name is None:
                raise ColonMapperError(f"{path}:{lineno}: image {image_id} is not in images.txt")
            per_image[name].append(point)
    return {n: np.unique(np.array(p, np.int64)) for n, p in per_image.items()}


def read_observations(model_dir: Path) -> dict[str, np.ndarray]:
    """Image name -> observed 3D point ids of one model folder (text parsed here, binary through pycolmap)."""
    if (model_dir / "images.txt").is_file():
        return read_text_observations(model_dir)
    import pycolmap  # only binary models need it; text ones read without COLMAP

    try:
        rec = pycolmap.Reconstruction(str(model_dir))
    except Exception as e:
        raise ColonMapperError(f"{model_dir}: unreadable COLMAP model ({e})") from None
    return observations(rec)


def names_to_frames(names: list[str], seq) -> dict[str, int]:
    """Model image names -> frame ids: by file name where the sequence has files, else by the last number in
    the name (a video's frame index). Every name must land on a frame of the sequence."""
    by_file = {Path(p).name: int(f) for f, p in seq.paths.items()} if seq.paths is not None else {}
    frames = set(seq.frame_ids.tolist())
    out, unmatched = {}, []
    for n in names:
        f = by_file.get(Path(n).name)
        if f is None and not by_file:
            nums = re.findall(r"\d+", Path(n).stem)
            f = int(nums[-1]) if nums else None
        if f is None or f not in frames:
            unmatched.append(n)
        else:
            out[n] = f
    if unmatched:
        how = "file names" if by_file else "frame numbers in the names"
        raise ColonMapperError(
            f"{seq.root}: {len(unmatched)} of {len(names)} model image names match no frame "
            f"by {how}: {', '.join(unmatched[:5])}{' ...' if len(unmatched) > 5 else ''}"
        )
    return out


def import_models(
    seq_path: str | Path,
    out_dir: str | Path,
    model: str | Path | None = None,
    min_shared_points: int = load_conf("covis", "colmap.min_shared_points"),
) -> dict:
    """Covisibility of a sequence from existing COLMAP models; writes ``out_dir/covis.npz``, returns its row."""
    models = find_models(seq_path, model)
    seq = open_sequence(seq_path)
    obs = {}
    for i, m in enumerate(models):
        obs[i] = read_observations(m)
        if not obs[i]:
            raise ColonMapperError(f"{m}: model has no registered images")
    name_to_frame = names_to_frames(sorted({n for o in obs.values() for n in o}), seq)
    covis = from_observations(obs, name_to_frame, seq.frame_ids, min_shared_points)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    save_covis(out_dir / "covis.npz", covis, str(seq.root), "colmap-import")
    logger.info(
        "%s: %d model(s) read from %s", seq_path, len(models), models[0].parent if len(models) > 1 else models[0]
    )
    return {"sequence": str(seq_path), "models": [str(m) for m in models], **covis_stats(covis, seq)}
