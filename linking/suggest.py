"""Candidate cluster links for a person to confirm: cluster pairs of one sequence ranked by descriptor similarity,
with the best image pair of each written beside the ranking."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from colonmapper.colmap_covis import load_covis
from colonmapper.conf import load_conf
from colonmapper.data import open_sequence
from colonmapper.errors import ColonMapperError
from colonmapper.outputs import atomic_path, check_output, write_text_atomic


def tiny_image_descriptors(imgs: np.ndarray) -> np.ndarray:
    """A baseline needing no model: normalised 16x16 grey images."""
    tiny = np.stack(
        [cv2.resize(cv2.cvtColor(i, cv2.COLOR_RGB2GRAY), (16, 16)).ravel().astype(np.float32) for i in imgs]
    )
    tiny -= tiny.mean(1, keepdims=True)
    return tiny / (np.linalg.norm(tiny, axis=1, keepdims=True) + 1e-6)


def suggest_links(
    covis_path: str,
    out: str | Path,
    checkpoint: str | None = None,
    top: int = load_conf("covis_suggest", "top"),
    device: str = "auto",
    overwrite: bool = False,
) -> dict:
    """Rank the cluster pairs of a ``covis.npz`` by their best image similarity (about 8 images per cluster);
    writes ``out/suggestions.csv`` and ``pair_RRR_cA_cB.png`` per candidate, atomically, and returns their paths."""
    out = Path(out)
    check_output(out / "suggestions.csv", overwrite)
    covis = load_covis(covis_path)
    seq = open_sequence(covis["sequence"])
    reg = covis["cluster"] >= 0
    frames, clusters = covis["frame_ids"][reg], covis["cluster"][reg]
    if len(np.unique(clusters)) < 2:
        raise ColonMapperError(f"{covis_path}: fewer than two clusters, nothing to link")
    sample = np.concatenate(
        [frames[clusters == c][:: max(1, int((clusters == c).sum()) // 8)] for c in np.unique(clusters)]
    )
    imgs = np.stack([seq.read(int(f)) for f in sample])
    if checkpoint:
        from colonmapper.models import global_descriptors, load_descriptor  # torch only when a model is asked for

        desc = global_descriptors(load_descriptor(checkpoint, device), imgs)
    else:
        desc = tiny_image_descriptors(imgs)
    sc = clusters[np.searchsorted(frames, sample)]
    sim = desc @ desc.T
    cands = []
    us = np.unique(sc)
    for i, a in enumerate(us):
        for b in us[i + 1 :]:
            block = sim[np.ix_(sc == a, sc == b)]
            k = np.unravel_index(np.argmax(block), block.shape)
            cands.append((float(block[k]), int(a), int(b), int(sample[sc == a][k[0]]), int(sample[sc == b][k[1]])))
    cands.sort(reverse=True)
    rows = ["rank,cluster_a,cluster_b,similarity,frame_a,frame_b"]
    images = []
    for r, (s, a, b, fa, fb) in enumerate(cands[:top]):
        rows.append(f"{r},{a},{b},{s:.4f},{fa},{fb}")
        grid = np.concatenate([seq.read(fa), seq.read(fb)], 1)
        path = out / f"pair_{r:03d}_c{a}_c{b}.png"
        with atomic_path(path, overwrite=True) as tmp:
            if not cv2.imwrite(str(tmp), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR)):
                raise ColonMapperError(f"{path}: could not be written")
        images.append(path)
    csv_path = write_text_atomic(out / "suggestions.csv", "\n".join(rows) + "\n", overwrite=overwrite)
    return {"csv": csv_path, "images": len(images), "candidates": cands[:top]}
