"""The console script: commands, Hydra help, bad usage, packaging."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "colonmapper.cli", *args], capture_output=True, text=True, **kw)


def test_help_lists_every_command():
    r = cli("--help")
    assert r.returncode == 0
    for cmd in (
        "phantom",
        "covis",
        "covis suggest",
        "extract",
        "convert",
        "export",
        "train",
        "eval",
        "map",
        "localize",
        "demo",
    ):
        assert cmd in r.stdout


def test_version():
    from colonmapper import __version__

    r = cli("--version")
    assert r.returncode == 0 and __version__ in r.stdout


def test_unknown_command_is_one_line_exit_2():
    r = cli("frobnicate")
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "unknown command" in r.stderr


def test_missing_required_key_exit_2():
    r = cli("phantom")
    assert r.returncode == 2
    assert "missing required key 'out'" in r.stderr and "Traceback" not in r.stderr


def test_bad_path_exit_2_without_traceback(tmp_path):
    r = cli("extract", f"checkpoint={tmp_path}/nope.pt", f"sequence={tmp_path}", f"out={tmp_path}/o.npz")
    assert r.returncode == 2
    assert "nope.pt: checkpoint not found" in r.stderr and "Traceback" not in r.stderr
    r = cli(
        "extract", f"checkpoint={tmp_path}/nope.pt", f"sequence={tmp_path}", f"out={tmp_path}/o.npz", "verbose=true"
    )
    assert r.returncode != 0 and "Traceback" in r.stderr


def test_unknown_override_exit_2():
    r = cli("phantom", "out=x", "bogus_key=1")
    assert r.returncode == 2


def test_hydra_help_and_cfg_job():
    r = cli("train", "--help")
    assert (
        r.returncode == 0
        and "model: effl0_boq, effl0_gem, effl0_mixvpr, effl0_netvlad, effl2_boq, effl2_gem, effl2_mixvpr, effl2_netvlad, r18_boq, r18_gem"
        in r.stdout
    )
    assert "keys every model shares (conf/model_defaults.yaml)" in r.stdout and "views: 1" in r.stdout
    r = cli("train", "--cfg", "job", "model=r18_gem", "mining=easy")
    assert r.returncode == 0
    assert "aggregation: gem" in r.stdout and "positive: easy" in r.stdout


EVERY_COMMAND = r"""
import contextlib, io, sys
from colonmapper.cli import COMMANDS, main
bad = []
for cmd in COMMANDS:
    for flag in (["--help"], ["--cfg", "job"]):
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main([*cmd.split("_"), *flag])
            except SystemExit as e:
                code = e.code
        if code not in (0, None) or "Traceback" in err.getvalue() or not out.getvalue().strip():
            bad.append(f"{cmd} {' '.join(flag)}: exit {code} {err.getvalue().strip()[-200:]}")
print("\n".join(bad) or "ok")
"""


def test_every_commands_help_and_cfg_job_exit_0():
    r = subprocess.run([sys.executable, "-c", EVERY_COMMAND], capture_output=True, text=True, cwd=ROOT)
    assert r.stdout.strip() == "ok", r.stdout + r.stderr[-2000:]


def test_a_group_with_a_package_is_listed_under_the_key_it_sets():
    r = cli("link", "--help")
    assert r.returncode == 0 and "link.matcher: disk_lightglue, loftr, sift  (default: sift)" in r.stdout
    r = cli("pretrain", "--help")
    assert r.returncode == 0 and "training.augment: colonoscopy, none" in r.stdout


def test_a_commands_help_lists_its_own_groups_and_keys_with_their_comments():
    r = cli("live", "--help")
    assert r.returncode == 0
    assert "every: 5              # localize 1 frame of `every` (the paper's 1 of 5)" in r.stdout
    assert "matcher: disk_lightglue, loftr, sift  (default: sift)" in r.stdout
    assert "keys of filter=default (conf/filter/default.yaml)" in r.stdout and "alpha: 0.05" in r.stdout
    r = cli("covis", "--help")
    assert r.returncode == 0 and "augment:" not in r.stdout and "optim:" not in r.stdout  # not covis's groups


def test_wheel_maps_folders_into_one_namespace(tmp_path):
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            str(ROOT),
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    wheel = next(tmp_path.glob("colonmapper-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert tops <= {"colonmapper", next(n.split("/")[0] for n in names if ".dist-info" in n)}
    for sub in (
        "models",
        "train",
        "mining",
        "colmap_covis",
        "mapping",
        "localization",
        "evaluation",
        "data",
        "phantom",
    ):
        assert f"colonmapper/{sub}/__init__.py" in names
    assert "colonmapper/conf/train.yaml" in names and "colonmapper/conf/model/r50_netvlad.yaml" in names


def test_editable_import_namespace(tmp_path):
    import colonmapper.localization
    import colonmapper.models

    assert colonmapper.models.__name__ == "colonmapper.models"
    # outside the source tree, no generic top-level name is importable from the installed package
    r = subprocess.run([sys.executable, "-c", "import models"], cwd=tmp_path, capture_output=True, text=True)
    assert r.returncode != 0 and "No module named 'models'" in r.stderr
    r = subprocess.run(
        [sys.executable, "-c", "import colonmapper.train, colonmapper.conf; print('ok')"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    assert r.stdout.strip() == "ok"


def test_outputs_follow_the_umask(tmp_path):
    import os

    from colonmapper.outputs import atomic_dir, write_text_atomic

    old = os.umask(0o022)
    try:
        f = write_text_atomic(tmp_path / "a.txt", "x")
        with atomic_dir(tmp_path / "d") as d:
            (d / "inside.txt").write_text("y")
        assert (f.stat().st_mode & 0o777) == 0o644  # others can read datasets, checkpoints and maps
        assert ((tmp_path / "d").stat().st_mode & 0o777) == 0o755
        os.umask(0o077)
        assert (write_text_atomic(tmp_path / "b.txt", "x").stat().st_mode & 0o777) == 0o600
    finally:
        os.umask(old)
