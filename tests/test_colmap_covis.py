"""COLMAP mining end to end on a phantom snippet, covisibility maths, import, resume, manual links."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from colonmapper.colmap_covis import (
    covisible_pairs,
    default_conf,
    from_reconstructions,
    groundtruth_covis,
    import_models,
    linked_clusters,
    load_covis,
    read_cluster_links,
    read_positive_pairs,
    reconstruct_all,
    save_covis,
    write_pairs_csv,
)
from colonmapper.errors import ColonMapperError


def test_covisible_pairs_by_sparse_product():
    frames = np.array([10, 11, 12])
    points = [np.array([1, 2, 3]), np.array([3, 4]), np.array([5])]
    pairs, shared = covisible_pairs(frames, points)
    assert pairs.tolist() == [[10, 11]] and shared.tolist() == [1]
    pairs, _ = covisible_pairs(frames, points, min_shared_points=2)
    assert len(pairs) == 0


class _Point2D:
    def __init__(self, pid):
        self.point3D_id = pid

    def has_point3D(self):
        return self.point3D_id >= 0


class _Rec:
    """The part of pycolmap.Reconstruction that covisibility reads: image name -> observed 3D point ids."""

    def __init__(self, images):
        self.images = {i: (name, pts) for i, (name, pts) in enumerate(images.items())}

    def num_reg_images(self):
        return len(self.images)

    def reg_image_ids(self):
        return list(self.images)

    def image(self, i):
        name, pts = self.images[i]
        im = type("Image", (), {})()
        im.name, im.points2D = name, [_Point2D(p) for p in pts]
        return im


def test_image_registered_twice_belongs_to_biggest_model():
    # COLMAP sometimes keeps an early 2-image model whose images the big model registers again
    small = _Rec({"a.png": [1, 2], "b.png": [1, 2]})
    big = _Rec({"a.png": [10, 11], "b.png": [10, 11, 12], "c.png": [12], "d.png": [-1, 13]})
    frames = np.array([0, 1, 2, 3, 4])
    cv = from_reconstructions({0: small, 1: big}, {"a.png": 0, "b.png": 1, "c.png": 2, "d.png": 3}, frames)
    assert cv["cluster"].tolist() == [1, 1, 1, 1, -1]
    assert cv["pairs"].tolist() == [[0, 1], [1, 2]]  # (0, 1) once, with the larger shared count
    assert cv["shared"].tolist() == [2, 1]


@pytest.fixture(scope="module")
def reconstructed(snippet256, tmp_path_factory):
    out = tmp_path_factory.mktemp("covis")
    seq = str(snippet256 / "exploration_00")
    short = tmp_path_factory.mktemp("short")
    import shutil

    for f in ("0800_color.png", "0801_color.png"):
        shutil.copy(snippet256 / "exploration_00" / f, short / f.replace("_color", ""))
    rows = reconstruct_all([seq, str(short)], out, dict(default_conf), workers=1)
    return out, rows, seq


def _abort_in_colmap(args):
    """A per-sequence runner whose first sequence dies the way a native COLMAP crash does."""
    import os

    from colonmapper.colmap_covis.reconstruct import _worker

    if args[0].endswith("crashes"):
        os.abort()
    return _worker(args)


def test_worker_runs_from_the_repository_root_with_a_wheel_install(tmp_path):
    """A regular install run from the checkout: the checkout's own colonmapper/ folder (no colmap_covis, no utils in
    it) must not be what the COLMAP worker imports. The wheel goes into a fresh venv that sees the test venv's
    dependencies but not its editable install (whose import hook would hide the problem)."""
    import site
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            str(root),
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path / "wheel"),
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    wheel = next((tmp_path / "wheel").glob("colonmapper-*.whl"))
    target = tmp_path / "installed"
    r = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    py = venv / "bin" / "python"
    # a .pth line adds a folder without running the .pth hooks inside it: the editable install stays invisible
    (
        Path(
            subprocess.check_output(
                [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], text=True
            ).strip()
        )
        / "deps.pth"
    ).write_text(f"{target}\n{site.getsitepackages()[0]}\n")
    (tmp_path / "runner_mod.py").write_text(
        "import colonmapper.colmap_covis\n"
        "def run(args):\n"
        "    return {'sequence': args[0], 'name': 'x', 'registered': 0, 'frames': 0, 'clusters': 0, 'seconds': 0.0,\n"
        "            'package': colonmapper.colmap_covis.__file__}\n"
    )
    (root / "seq_for_worker_test").mkdir(exist_ok=True)
    # a script outside the checkout, as the console script is: its own folder, not the cwd, leads sys.path
    code = (
        "import sys; sys.path.append(%r); import runner_mod\n"
        "from colonmapper.colmap_covis import default_conf, reconstruct_all\n"
        "rows = reconstruct_all(['seq_for_worker_test'], %r, dict(default_conf), runner=runner_mod.run)\n"
        "print(rows[0].get('error') or rows[0]['package'])\n"
    ) % (str(tmp_path), str(tmp_path / "out"))
    try:
        (tmp_path / "bin").mkdir()
        (tmp_path / "bin" / "driver.py").write_text(code)
        r = subprocess.run([str(py), str(tmp_path / "bin" / "driver.py")], cwd=root, capture_output=True, text=True)
    finally:
        (root / "seq_for_worker_test").rmdir()
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().startswith(str(target)), r.stdout + r.stderr[-2000:]


def test_a_crashing_sequence_costs_only_itself(tmp_path, snippet256):
    import shutil

    for name in ("crashes", "short"):
        (tmp_path / name).mkdir()
        for f in ("0800_color.png", "0801_color.png"):
            shutil.copy(snippet256 / "exploration_00" / f, tmp_path / name / f.replace("_color", ""))
    rows = reconstruct_all(
        [str(tmp_path / "crashes"), str(tmp_path / "short")],
        tmp_path / "out",
        dict(default_conf),
        workers=2,
        runner=_abort_in_colmap,
    )
    assert "crashes: COLMAP's process died" in rows[0]["error"]
    assert "too short to reconstruct" in rows[1]["error"]  # the other sequence still ran to its own end
    assert not (tmp_path / "out" / "crashes" / "done.json").exists()  # a rerun tries it again


def test_caller_that_imported_pycolmap_first(tmp_path, snippet256, python_exe):
    # in-process, `import pycolmap` before OpenCV aborts COLMAP's feature extraction (pycolmap 4.2.1)
    script = (
        "import pycolmap, json, sys\n"
        "from colonmapper.colmap_covis import default_conf, reconstruct_all\n"
        "rows = reconstruct_all([sys.argv[1]], sys.argv[2], dict(default_conf), frames='0:12')\n"
        "print(json.dumps(rows[0]))\n"
    )
    import subprocess

    r = subprocess.run(
        [python_exe, "-c", script, str(snippet256 / "exploration_00"), str(tmp_path / "out")],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    row = json.loads(r.stdout.strip().splitlines()[-1])
    assert "error" not in row and row["registered"] >= 10


def test_reconstruction_precision_and_layout(reconstructed):
    out, rows, _ = reconstructed
    row = rows[0]
    assert "error" not in row, row
    assert row["registered"] >= 36 and row["clusters"] >= 1
    assert row["pair_precision"] >= 0.98
    d = out / "exploration_00"
    assert (d / "database.db").is_file() and (d / "sparse" / "0" / "images.bin").is_file()
    cv = load_covis(d / "covis.npz")
    assert (cv["pairs"][:, 0] < cv["pairs"][:, 1]).all() and (cv["shared"] >= 1).all()


def test_progress_names_the_step_and_the_images_registered(reconstructed, tmp_path):
    from colonmapper.colmap_covis.reconstruct import report_step, running_steps

    out, _, _ = reconstructed
    d = out / "exploration_00"
    assert not (d / "progress.json").exists()  # a finished sequence has none: only running ones are shown
    assert (d / "log.txt").is_file()  # COLMAP's own log, kept
    a, b = tmp_path / "entry", tmp_path / "withdrawal"
    a.mkdir(), b.mkdir()
    report_step(a, "mapping", 120, 400)
    report_step(b, "features and matching", 0, 400)
    assert running_steps([a, b, tmp_path / "missing"]) == (
        "entry: mapping 120/400 registered; withdrawal: features and matching"
    )


def test_hloc_pairs_files_beside_the_model(reconstructed):
    import sqlite3

    from colonmapper.colmap_covis import load_covis

    out, _, seq = reconstructed
    d = out / "exploration_00"
    seq_pairs = [line.split() for line in (d / "pairs-sequential.txt").read_text().splitlines()]
    with sqlite3.connect(d / "database.db") as con:
        assert len(seq_pairs) == con.execute("SELECT COUNT(*) FROM matches").fetchone()[0]
    assert ["0800_color.png", "0801_color.png"] in seq_pairs  # consecutive frames were matched
    assert all((Path(seq) / name).is_file() for pair in seq_pairs for name in pair)
    cov = [line.split() for line in (d / "pairs-covisible.txt").read_text().splitlines()]
    covis = load_covis(d / "covis.npz")
    assert cov == [[f"{int(a):04d}_color.png", f"{int(b):04d}_color.png"] for a, b in covis["pairs"]]


def test_bad_sequence_reported_others_finish(reconstructed):
    _, rows, _ = reconstructed
    assert "error" not in rows[0]
    assert "too short to reconstruct" in rows[1]["error"]


def test_resume_skips_finished(reconstructed):
    out, _, seq = reconstructed
    rows = reconstruct_all([seq], out, dict(default_conf), workers=1)
    assert rows[0].get("resumed") is True


def test_deterministic_reruns_give_the_same_models(snippet256, tmp_path):
    # multi-threaded runs of the 600-frame demo exploration registered 403-406 frames from run to run; with
    # deterministic=true (seeded, one thread) reruns are identical
    seq = str(snippet256 / "exploration_00")
    conf = {**default_conf, "deterministic": True, "seed": 3}
    runs = [reconstruct_all([seq], tmp_path / f"run{i}", conf, workers=1, resume=False)[0] for i in range(2)]
    assert all("error" not in r for r in runs), runs
    a, b = (load_covis(tmp_path / f"run{i}" / "exploration_00" / "covis.npz") for i in range(2))
    for key in ("pairs", "shared", "cluster"):
        np.testing.assert_array_equal(a[key], b[key])


@pytest.mark.parametrize("kind", ["binary", "text"])
def test_import_colmap_model(reconstructed, tmp_path, kind):
    import pycolmap

    out, _, seq = reconstructed
    a = load_covis(out / "exploration_00" / "covis.npz")
    reg = a["cluster"][a["cluster"] >= 0]
    biggest = int(np.bincount(reg).argmax())
    assert sorted(p.name for p in (out / "exploration_00" / "sparse").iterdir()) == [str(c) for c in np.unique(reg)]
    rec = pycolmap.Reconstruction(str(out / "exploration_00" / "sparse" / str(biggest)))
    target = tmp_path / "sparse" / "0"
    target.mkdir(parents=True)
    rec.write_binary(str(target)) if kind == "binary" else rec.write_text(str(target))
    row = import_models(seq, tmp_path / "imported", model=tmp_path / "sparse")
    b = load_covis(tmp_path / "imported" / "covis.npz")
    reg_a = a["cluster"] == biggest
    assert row["registered"] == int(reg_a.sum())
    sel = np.isin(a["pairs"], a["frame_ids"][reg_a]).all(1)
    assert np.array_equal(a["pairs"][sel], b["pairs"])
    empty = tmp_path / "none"
    empty.mkdir()
    with pytest.raises(ColonMapperError, match="no COLMAP model"):
        import_models(seq, tmp_path / "x", model=empty)


def test_groundtruth_covis_same_format(tiny_phantom, tmp_path):
    cv = groundtruth_covis(tiny_phantom / "exploration_00")
    save_covis(tmp_path / "covis.npz", cv, str(tiny_phantom / "exploration_00"), "groundtruth")
    back = load_covis(tmp_path / "covis.npz")
    assert back["source"] == "groundtruth" and len(back["pairs"]) == len(cv["pairs"]) > 0


def test_manual_link_csvs(tmp_path):
    write_pairs_csv(tmp_path / "positives.csv", [(3, 40), (5, 41)], ("query_frame", "positive_frame"))
    write_pairs_csv(tmp_path / "cluster_links.csv", [(0, 2), (2, 5)], ("cluster_a", "cluster_b"))
    assert read_positive_pairs(tmp_path / "positives.csv") == [(3, 40), (5, 41)]
    links = read_cluster_links(tmp_path / "cluster_links.csv")
    assert linked_clusters(links)[0] == {0, 2, 5}
    (tmp_path / "bad.csv").write_text("a,b\n1,2\n")
    with pytest.raises(ColonMapperError, match="expected a CSV with header 'cluster_a,cluster_b'"):
        read_cluster_links(tmp_path / "bad.csv")


def test_covis_cli_summary(reconstructed, python_exe):
    import subprocess

    out, _, seq = reconstructed
    r = subprocess.run(
        [python_exe, "-m", "colonmapper.cli", "covis", f"sequences=[{seq}]", f"out={out}"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["sequences"][0]["registered"] >= 36
    row = summary["sequences"][0]
    assert row["pair_recall_all_frames"] <= row["pair_recall"] + 1e-9  # unregistered frames count as missed
    # one sequence of two failing is exit 2, not 0, after the other's summary
    short = next(Path(r["sequence"]) for r in _rows(reconstructed) if "error" in r)
    r = subprocess.run(
        [python_exe, "-m", "colonmapper.cli", "covis", f"sequences=[{seq},{short}]", f"out={out}"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "1 of 2 sequences failed" in r.stderr.splitlines()[-1], r.stderr[-2000:]
    # a rerun with other frames does not reuse the finished reconstruction
    r = subprocess.run(
        [python_exe, "-m", "colonmapper.cli", "covis", f"sequences=[{seq}]", f"out={out}", "frames=0:20"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "reconstructed with other settings (frames=None)" in r.stderr, r.stderr[-2000:]


def _rows(reconstructed):
    return reconstructed[1]


def test_killed_covis_takes_its_colmap_worker_along_and_reruns(snippet256, tmp_path, python_exe):
    import subprocess
    import time

    from conftest import kill_when, still_alive

    seq, out = snippet256 / "exploration_00", tmp_path / "covis"
    cmd = [python_exe, "-m", "colonmapper.cli", "covis", f"sequences=[{seq}]", f"out={out}"]
    kids = kill_when(cmd, lambda: (out / "exploration_00" / "database.db").is_file())
    time.sleep(2)
    assert kids and not still_alive(kids)  # the worker died with its parent, not reparented to init
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    assert (out / "exploration_00" / "done.json").is_file()


def test_suggest_links_ranks_cluster_pairs_and_never_overwrites(tiny_phantom, tmp_path):
    from colonmapper.linking.suggest import suggest_links

    seq = tiny_phantom / "exploration_00"
    frames = np.arange(0, 300, 3)
    covis = {
        "frame_ids": frames,
        "cluster": frames // 100,
        "pairs": np.zeros((0, 2), np.int64),
        "shared": np.zeros(0, np.int32),
    }
    save_covis(tmp_path / "covis.npz", covis, str(seq), "colmap")
    r = suggest_links(str(tmp_path / "covis.npz"), tmp_path / "s", top=2)
    lines = (tmp_path / "s" / "suggestions.csv").read_text().splitlines()
    assert lines[0] == "rank,cluster_a,cluster_b,similarity,frame_a,frame_b" and len(lines) == 3
    sims = [float(x.split(",")[3]) for x in lines[1:]]
    assert sims == sorted(sims, reverse=True) and r["images"] == 2
    assert len(list((tmp_path / "s").glob("pair_*.png"))) == 2
    with pytest.raises(ColonMapperError, match="output exists"):
        suggest_links(str(tmp_path / "covis.npz"), tmp_path / "s")
