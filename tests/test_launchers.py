"""Sweeps of sequences through Hydra's launchers: ``colonmapper covis -m 'sequences=[a],[b]' hydra/launcher=joblib``
writes what a sequential run writes, reports a failed job with its sequence, and a rerun after a kill redoes only
the sequence that was not finished."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from colonmapper.colmap_covis import load_covis

pytest.importorskip("hydra_plugins.hydra_joblib_launcher", reason="make test installs hydra-joblib-launcher")

COLMAP = ["colmap.deterministic=true", "colmap.seed=3"]  # one thread, seeded: reruns give the same models


@pytest.fixture(scope="module")
def two_sequences(snippet256, tmp_path_factory) -> tuple[Path, Path]:
    """Two image folders of 20 frames each, cut from the 40-frame snippet."""
    root = tmp_path_factory.mktemp("sweep_sequences")
    frames = sorted((snippet256 / "exploration_00").glob("*_color.png"))
    for name, part in (("seq_a", frames[:20]), ("seq_b", frames[20:40])):
        (root / name).mkdir()
        for f in part:
            shutil.copy(f, root / name / f.name.replace("_color", ""))
    return root / "seq_a", root / "seq_b"


def _covis(python_exe: str, cwd: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [python_exe, "-m", "colonmapper.cli", "covis", *args, *COLMAP], cwd=cwd, capture_output=True, text=True
    )


def _assert_same_covis(a: Path, b: Path, names: list[str]) -> None:
    for name in names:
        x, y = load_covis(a / name / "covis.npz"), load_covis(b / name / "covis.npz")
        for key in ("pairs", "shared", "cluster"):
            np.testing.assert_array_equal(x[key], y[key], err_msg=f"{name}: {key}")


@pytest.fixture(scope="module")
def sequential(two_sequences, python_exe, tmp_path_factory) -> Path:
    a, b = two_sequences
    cwd = tmp_path_factory.mktemp("sequential")
    r = _covis(python_exe, cwd, f"sequences=[{a},{b}]", f"out={cwd / 'out'}", "workers=1")
    assert r.returncode == 0, r.stderr[-2000:]
    return cwd / "out"


def _summary_names(out: Path) -> list[str]:
    return sorted(r["name"] for r in json.loads((out / "summary.json").read_text())["sequences"])


def test_joblib_sweep_writes_what_a_sequential_run_writes(two_sequences, sequential, python_exe, tmp_path):
    a, b = two_sequences
    out = tmp_path / "out"
    r = _covis(python_exe, tmp_path, "-m", f"sequences=[{a}],[{b}]", f"out={out}", "hydra/launcher=joblib")
    assert r.returncode == 0, r.stderr[-2000:]
    _assert_same_covis(sequential, out, ["seq_a", "seq_b"])
    assert _summary_names(out) == ["seq_a", "seq_b"]  # both jobs' rows: neither overwrote the other's
    assert not list(tmp_path.glob(".colonmapper-sweep-*"))  # the failure records went with the sweep
    assert not list(out.glob("*/.colonmapper.lock"))  # every sequence's folder was released


def test_a_failed_job_is_named_with_its_sequence_and_the_others_finish(two_sequences, python_exe, tmp_path):
    a, _ = two_sequences
    missing = tmp_path / "no_such_sequence"
    out = tmp_path / "out"
    r = _covis(python_exe, tmp_path, "-m", f"sequences=[{a}],[{missing}]", f"out={out}", "hydra/launcher=joblib")
    assert r.returncode == 2, r.stderr[-2000:]
    lines = r.stderr.strip().splitlines()
    assert lines[-1] == "colonmapper covis: error: 1 sweep job(s) failed (listed above)"
    assert any(f"sweep job 1 (sequences=[{missing}]" in line for line in lines), r.stderr[-2000:]
    assert any(f"{missing}: sequence not found" in line for line in lines), r.stderr[-2000:]
    assert (out / "seq_a" / "done.json").is_file()


def test_a_killed_sweep_is_finished_by_its_rerun(two_sequences, sequential, python_exe, tmp_path):
    a, b = two_sequences
    out = tmp_path / "out"
    # one job at a time, so that the kill lands in the second one with the first finished
    cmd = [python_exe, "-m", "colonmapper.cli", "covis", "-m", f"sequences=[{a}],[{b}]", f"out={out}"]
    cmd += ["hydra/launcher=joblib", "hydra.launcher.n_jobs=1", *COLMAP]
    proc = subprocess.Popen(
        cmd, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    t0 = time.time()
    while not (out / "seq_b" / "database.db").is_file():
        assert proc.poll() is None, "the sweep ended before it could be killed"
        assert time.time() - t0 < 120
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)  # the whole job, launcher workers and COLMAP with it, as Slurm does
    proc.wait()
    assert (out / "seq_a" / "done.json").is_file() and not (out / "seq_b" / "done.json").exists()
    finished = (out / "seq_a" / "done.json").stat().st_mtime_ns

    r = _covis(python_exe, tmp_path, "-m", f"sequences=[{a}],[{b}]", f"out={out}", "hydra/launcher=joblib")
    assert r.returncode == 0, r.stderr[-2000:]
    assert (out / "seq_a" / "done.json").stat().st_mtime_ns == finished  # not redone
    rows = {r["name"]: r for r in json.loads((out / "summary.json").read_text())["sequences"]}
    assert rows["seq_a"].get("resumed") is True and not rows["seq_b"].get("resumed")
    _assert_same_covis(sequential, out, ["seq_a", "seq_b"])


def test_a_missing_launcher_plugin_is_one_line(python_exe, tmp_path):
    if __import__("importlib").util.find_spec("hydra_plugins.hydra_ray_launcher") is not None:
        pytest.skip("the Ray launcher is installed here")
    r = _covis(python_exe, tmp_path, "-m", "sequences=[x]", f"out={tmp_path}", "hydra/launcher=ray")
    assert r.returncode == 2
    assert r.stderr.strip() == (
        "colonmapper covis: error: hydra/launcher=ray: its Hydra plugin is not installed (pip install 'colonmapper[ray]')"
    )


@pytest.mark.parametrize(
    "override, message",
    [
        ("hydra/launcher=jooblib", "hydra/launcher=jooblib: unknown launcher (expected basic, joblib,"),
        (
            "hydra.launcher.n_jobs=0",
            "hydra.launcher.n_jobs=0: expected a positive number of jobs (or -1: one per core)",
        ),
    ],
)
def test_a_misspelt_launcher_or_no_jobs_is_one_line_before_any_work(tmp_path, capfd, override, message):
    from colonmapper.cli import main

    capfd.readouterr()
    assert main(["covis", "-m", "sequences=[x]", f"out={tmp_path / 'o'}", "hydra/launcher=joblib", override]) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and not (tmp_path / "o").exists()


def test_two_sweeps_on_one_sequence_do_not_share_its_folder(two_sequences, tmp_path):
    from colonmapper.colmap_covis import default_conf, reconstruct_all
    from colonmapper.errors import ColonMapperError

    a, _ = two_sequences
    out = tmp_path / "out"
    (out / "seq_a").mkdir(parents=True)
    holder = subprocess.Popen(["sleep", "30"])
    try:
        (out / "seq_a" / ".colonmapper.lock").write_text(str(holder.pid))  # another live job holds it
        with pytest.raises(ColonMapperError, match=f"pid {holder.pid}"):
            reconstruct_all([str(a)], out, dict(default_conf), workers=1)
    finally:
        holder.kill()
        holder.wait()
    rows = reconstruct_all([str(a)], out, {**default_conf, "deterministic": True}, workers=1, frames="0:8")
    assert "error" not in rows[0], rows  # the lock of a process that is gone is taken over


def test_a_broken_summary_is_refused_before_work(python_exe, tmp_path, two_sequences):
    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.json").write_text("[1, 2]")
    r = _covis(python_exe, tmp_path, f"sequences=[{two_sequences[0]}]", f"out={out}")
    assert r.returncode == 2
    assert "summary.json: not a covis summary" in r.stderr.strip().splitlines()[-1]
    assert not (out / "seq_a").exists()


def test_sweep_jobs_name_their_outputs_after_their_sequence(tiny_phantom, python_exe, tmp_path, capfd):
    a, b = tiny_phantom / "exploration_00", tiny_phantom / "exploration_01"
    r = subprocess.run(
        [python_exe, "-m", "colonmapper.cli", "benchmark", "-m", "protocol=groundtruth", f"query={a},{b}",
         f"database={a}", "query_frames=150:300:30", "database_frames=0:150:10", "min_frame_gap=20",
         "out=bench/${name:query}.json", "hydra/launcher=joblib"],
        cwd=tmp_path, capture_output=True, text=True,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    assert sorted(p.name for p in (tmp_path / "bench").iterdir()) == ["exploration_00.json", "exploration_01.json"]
    sequences = json.loads((tmp_path / "bench" / "exploration_01.json").read_text())["sequences"]
    assert [Path(s).name for s in sequences] == ["exploration_00", "exploration_01"]  # database, query
    r = subprocess.run(
        [python_exe, "-m", "colonmapper.cli", "benchmark", f"query={a}", f"database={a}", "out=${name:sequence}.json"],
        cwd=tmp_path, capture_output=True, text=True,
    )  # fmt: skip
    assert (
        r.returncode == 2
        and r.stderr.strip() == "colonmapper benchmark: error: ${name:sequence}: no key 'sequence' holding a path"
    )
    # a path ending in `..` names no folder: refused, never an output one level up
    from colonmapper.cli import main

    capfd.readouterr()
    assert main(["map", "checkpoint=phantom", f"sequence={a}/..", f"out={tmp_path}/maps/${{name:sequence}}"]) == 2
    assert "ends in no folder name" in capfd.readouterr().err and not (tmp_path / "maps").exists()
