"""Phantom: texture good enough for SIFT/COLMAP, exact geometry, labels, ground-truth covisibility."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
from conftest import kill_when, render, still_alive

from colonmapper.data import open_sequence
from colonmapper.data.labels import REGIONS
from colonmapper.phantom import covisibility, load_coverage, paired_covisibility
from colonmapper.phantom.camera import project


def _unproject(intr, pts, depth):
    x = (pts[:, 0] - intr["cx"]) / intr["fx"]
    y = (pts[:, 1] - intr["cy"]) / intr["fy"]
    r = np.hypot(x, y)
    s = np.where(r > 1e-12, np.sin(r) / np.maximum(r, 1e-12), 1.0)
    d = np.stack([x * s, y * s, np.cos(r)], 1)
    return d / d[:, 2:] * depth[:, None]  # z-depth


def test_sift_keypoints_inliers_and_reprojection(snippet256):
    seq = open_sequence(snippet256 / "exploration_00")
    sift = cv2.SIFT_create()
    feats = [sift.detectAndCompute(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), None) for _, img in seq]
    assert np.median([len(k) for k, _ in feats]) >= 100
    intr = seq.intrinsics
    inliers, errors = [], []
    ids = seq.frame_ids
    for a in range(0, len(ids) - 1, 3):
        (ka, da), (kb, db) = feats[a], feats[a + 1]
        knn = cv2.BFMatcher().knnMatch(da, db, k=2)
        good = [m for m, n in knn if m.distance < 0.8 * n.distance]
        pa = np.float32([ka[m.queryIdx].pt for m in good])
        pb = np.float32([kb[m.trainIdx].pt for m in good])
        # RANSAC on undistorted (equidistant -> pinhole) coordinates
        ua, ub = (_unproject(intr, p, np.ones(len(p)))[:, :2] * intr["fx"] for p in (pa, pb))
        _, mask = cv2.findFundamentalMat(ua, ub, cv2.FM_RANSAC, 1.5, 0.999)
        inl = mask.ravel().astype(bool)
        inliers.append(inl.sum())
        depth = seq.depth(int(ids[a]))
        z = depth[np.round(pa[inl, 1]).astype(int), np.round(pa[inl, 0]).astype(int)]
        ok = z > 0
        pts_a = _unproject(intr, pa[inl][ok], z[ok])
        Ta, Tb = seq.poses[int(ids[a])], seq.poses[int(ids[a + 1])]
        world = pts_a @ Ta[:3, :3].T + Ta[:3, 3]
        cam_b = (world - Tb[:3, 3]) @ Tb[:3, :3]
        errors.append(np.median(np.linalg.norm(project(intr, cam_b) - pb[inl][ok], axis=1)))
    assert np.median(inliers) >= 50
    assert np.median(errors) < 3.0


def test_labels_follow_anatomical_order(tiny_phantom):
    seq = open_sequence(tiny_phantom / "exploration_00")
    labels = seq.labels()
    order = {r: i for i, r in enumerate(REGIONS)}
    entry = [order[labels[f]] for f in range(0, 150) if labels[f] not in ("none", "retroflexure")]
    withdrawal = [order[labels[f]] for f in range(150, 300) if labels[f] not in ("none", "retroflexure")]
    from scipy.ndimage import median_filter

    # rectum ... cecum: the REGIONS index decreases on the way in and increases on the way out; brief
    # back-and-forth moves at a boundary are smoothed out (5 frames)
    assert all(np.diff(median_filter(np.array(entry), 5, mode="nearest")) <= 0)
    assert all(np.diff(median_filter(np.array(withdrawal), 5, mode="nearest")) >= 0)
    assert {"cecum", "ascending", "transverse", "descending", "sigmoid", "rectum"} <= set(labels.values())
    assert "retroflexure" in [labels[f] for f in range(270, 300)]


def test_groundtruth_covisibility(tiny_phantom):
    ids0, occ0 = load_coverage(tiny_phantom / "exploration_00")
    ids1, occ1 = load_coverage(tiny_phantom / "exploration_01")
    ov = covisibility(occ0, occ0)
    assert np.allclose(ov, ov.T)
    consecutive = [ov[i, i + 1] for i in range(160, 260) if occ0[i].any() and occ0[i + 1].any()]
    assert np.median(consecutive) > 0.7
    labels = open_sequence(tiny_phantom / "exploration_00").labels()
    rectum = [f for f in range(300) if labels[f] == "rectum"]
    cecum = [f for f in range(300) if labels[f] == "cecum"]
    assert rectum and cecum
    assert ov[np.ix_(rectum, cecum)].max() == 0  # the two ends of the colon never see each other
    # the same place seen in the other exploration (withdrawal frames at the same arc length)
    s0 = np.loadtxt(tiny_phantom / "exploration_00" / "nuisances.csv", delimiter=",", skiprows=1, usecols=2)
    s1 = np.loadtxt(tiny_phantom / "exploration_01" / "nuisances.csv", delimiter=",", skiprows=1, usecols=2)
    cross = covisibility(occ0, occ1)
    pairs = [(i, int(np.argmin(np.abs(s1[150:270] - s0[i]))) + 150) for i in range(160, 260, 10)]
    assert np.median([cross[i, j] for i, j in pairs]) > 0.3


def test_outputs_and_determinism(tmp_path, tiny_phantom):
    summary = json.loads((tiny_phantom / "summary.json").read_text())
    assert [s["frames"] for s in summary["sequences"]] == [300, 300]
    assert summary["sequences"][0]["phases"] == {"entry": "0:150", "withdrawal": "150:300"}
    e = tiny_phantom / "exploration_00"
    for name in ("pose.txt", "intrinsics.json", "labels.csv", "nuisances.csv", "coverage.npz", "mask.png"):
        assert (e / name).is_file()
    assert len(list((tiny_phantom / "reject").glob("*.png"))) == 6
    assert (tiny_phantom / "contact_sheet.png").is_file()
    again = render(tmp_path / "again", explorations=1, frames="140:146", reject={"count": 0, "seed_offset": 1000})
    for f in range(140, 146):
        a = cv2.imread(str(e / f"{f:04d}_color.png"))
        b = cv2.imread(str(again / "exploration_00" / f"{f:04d}_color.png"))
        assert np.array_equal(a, b)


def test_nuisances_are_flagged(tiny_phantom):
    rows = np.loadtxt(
        tiny_phantom / "exploration_00" / "nuisances.csv", delimiter=",", skiprows=1, usecols=range(3, 10)
    )
    assert rows.shape == (300, 7)
    assert rows.sum(0)[[0, 3]].min() > 0  # wall close-ups and motion blur occur in a 300-frame exploration


def test_killed_phantom_resumes_to_the_same_files(tmp_path, python_exe, run_cli):
    import hashlib
    import time

    args = ["patient.length_mm=380", "image_size=64", "frames_per_phase=100", "explorations=2", "reject.count=3"]
    cli = [python_exe, "-m", "colonmapper.cli", "phantom"]  # the killed run is a process of its own
    assert run_cli("phantom", f"out={tmp_path / 'whole'}", *args).returncode == 0
    out = tmp_path / "killed"
    partial = out / ".exploration_01.partial"
    kids = kill_when([*cli, f"out={out}", *args], lambda: len(list(partial.glob("*_state.npz"))) >= 20)
    deadline = time.monotonic() + 3
    while still_alive(kids) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert kids and not still_alive(kids)  # the render workers did not outlive it
    assert (out / "exploration_00" / "phantom.json").is_file() and not (out / "summary.json").exists()
    r = run_cli("phantom", f"out={out}", *args)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "already rendered" in r.stderr and "resuming" in r.stderr

    def digest(root: Path) -> dict:
        skip = ("summary.json", "phantom.json")  # timings
        return {
            str(p.relative_to(root)): hashlib.sha1(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*"))
            if p.is_file() and p.name not in skip
        }

    assert digest(out) == digest(tmp_path / "whole")  # every frame, label and pose as an uninterrupted run's
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no hidden leftovers


def test_paired_covisibility_is_the_diagonal_of_covisibility():
    rng = np.random.default_rng(0)
    a, b = rng.random((30, 64)) < 0.3, rng.random((30, 64)) < 0.3
    a[3] = False  # a frame that sees nothing overlaps nothing
    assert np.allclose(paired_covisibility(a, b), np.diag(covisibility(a, b)))
    assert paired_covisibility(a, b)[3] == 0.0 and paired_covisibility(a, a)[0] == 1.0
