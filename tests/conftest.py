"""Shared fixtures: small phantoms rendered once per test session (short colon, small images)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

os.environ.setdefault("COLONMAPPER_NO_PROGRESS", "1")
if os.environ.get("PYTEST_XDIST_WORKER"):
    # `make test` runs two workers on the two cores: one thread each, and in the CLI processes they start (inherited),
    # instead of two workers with two threads each contending for both cores
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, "1")


#: the slowest test files, slowest first (`make test` prints the slowest tests): `make test` hands whole files to its
#: two workers in collection order, so these go first and the quick ones fill in at the end, instead of one worker
#: finishing a long file alone while the other idles
SLOWEST_FILES = ["test_demo.py", "test_live.py", "test_train.py", "test_suite.py", "test_own_video.py",
                 "test_label.py", "test_colmap_covis.py", "test_link.py", "test_phantom.py", "test_launchers.py"]  # fmt: skip


def pytest_collection_modifyitems(items: list) -> None:
    rank = {name: k for k, name in enumerate(SLOWEST_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: a file's own order is kept


def render(out: Path, **conf) -> Path:
    from colonmapper.phantom import generate

    base = {
        "patient": {"seed": 7, "length_mm": 380.0},
        "explorations": 2,
        "image_size": 128,
        "frames_per_phase": 150,
        "reject": {"count": 6, "seed_offset": 1000},
        "workers": 2,
    }
    base.update(conf)
    generate(base, out, overwrite=True)
    return out


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*/children"):
        out += [int(c) for c in task.read_text().split()]
    return out


def still_alive(pids: list[int]) -> list[int]:
    return [p for p in pids if _alive(p)]


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def ctrl_c_default() -> None:
    """``preexec_fn`` of a child the test stops with SIGINT: a shell starts background jobs with SIGINT ignored, and
    Python then never raises KeyboardInterrupt; the child gets the default disposition back, as a terminal's Ctrl-C
    finds it."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)


def kill_when(cmd: list[str], ready, timeout: float = 120.0) -> list[int]:
    """Start ``cmd``, ``kill -9`` it once ``ready()`` holds; returns the children it had then."""
    import signal
    import subprocess
    import time

    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.time()
    while not ready():
        assert proc.poll() is None, "finished before it could be killed"
        assert time.time() - t0 < timeout
        time.sleep(0.05)
    kids = _children(proc.pid)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    return kids


def _source_digest(*folders: str) -> str:
    """A digest of the Python sources of these repository folders: a cached fixture is rebuilt when its code changes."""
    import hashlib

    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for folder in folders:
        for f in sorted((root / folder).rglob("*.py")) + sorted((root / folder).rglob("*.yaml")):
            h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes())
    return h.hexdigest()[:16]


def shared_fixture(tmp_path_factory, name: str, key: dict, build, sources: tuple[str, ...] = ()) -> Path:
    """A read-only fixture folder built once per test run and shared by every xdist worker: keyed by its settings
    and the digest of the code that makes it, built by ``build(folder)`` under a file lock by the first worker that
    asks, reused by the others (pytest-xdist's documented pattern: the workers' base temp folders share a parent)."""
    import hashlib
    import json
    import shutil

    from filelock import FileLock

    base = tmp_path_factory.getbasetemp()
    root = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    digest = hashlib.sha256(json.dumps([key, _source_digest(*sources)], sort_keys=True).encode()).hexdigest()[:12]
    folder = root / "shared" / f"{name}-{digest}"
    folder.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(folder) + ".lock"):
        if not (folder / ".built").is_file():
            shutil.rmtree(folder, ignore_errors=True)  # a build a killed worker left half made
            build(folder)
            from colonmapper.outputs import release_output_dirs

            release_output_dirs()  # the build's output locks: a later command's failure must not mark them
            (folder / ".built").write_text(json.dumps(_manifest(folder)))
    return folder


def _manifest(folder: Path) -> dict[str, list[int]]:
    return {
        str(f.relative_to(folder)): [f.stat().st_size, f.stat().st_mtime_ns]
        for f in sorted(folder.rglob("*"))
        if f.is_file() and f.name != ".built"
    }


def pytest_sessionfinish(session, exitstatus) -> None:
    """Shared fixtures are read-only: a test that wrote into one (a file added, changed or removed) would make the
    tests that share it depend on their order, so the run fails naming the files."""
    import json

    if os.environ.get("PYTEST_XDIST_WORKER"):
        return  # the controller checks once, after every worker
    factory = getattr(session.config, "_tmp_path_factory", None)
    if factory is None:
        return
    changed = []
    # the workers build under their base's parent, which is this (the controller's) base; one process builds under its own
    for built in (factory.getbasetemp() / "shared").glob("*/.built"):
        folder = built.parent
        before, after = json.loads(built.read_text()), _manifest(folder)
        changed += [f"{folder.name}/{k}" for k in sorted(set(before) | set(after)) if before.get(k) != after.get(k)]
    if changed:
        session.config.get_terminal_writer().line(
            "shared test fixtures were written to (tests must copy them first): " + ", ".join(changed[:10]), red=True
        )
        session.exitstatus = 1


#: what the phantom fixtures depend on besides their settings
PHANTOM_SOURCES = ("phantom", "data", "conf")


@pytest.fixture(scope="session")
def tiny_phantom(tmp_path_factory) -> Path:
    """A 380 mm colon, two explorations of 2 x 150 frames at 128 px, and 6 reject images."""
    folder = shared_fixture(tmp_path_factory, "tiny_phantom", {}, lambda f: render(f / "p"), PHANTOM_SOURCES)
    return folder / "p"


SNIPPET256 = {
    "patient": {"seed": 7, "length_mm": None},
    "explorations": 1,
    "image_size": 256,
    "frames_per_phase": 600,
    "frames": "800:840",
    "reject": {"count": 0, "seed_offset": 1000},
}


@pytest.fixture(scope="session")
def snippet256(tmp_path_factory) -> Path:
    """40 withdrawal frames of a full-size patient at 256 px (600 frames per phase): COLMAP and SIFT checks."""
    folder = shared_fixture(
        tmp_path_factory, "snippet256", SNIPPET256, lambda f: render(f / "s", **SNIPPET256), PHANTOM_SOURCES
    )
    return folder / "s"


def make_chunked_covis(tiny_phantom: Path, folder: Path) -> Path:
    """exploration_00 (2 x 150 frames) cut into clusters of 20 consecutive frames, as COLMAP breaks a video."""
    import numpy as np

    from colonmapper.colmap_covis import save_covis

    seq = tiny_phantom / "exploration_00"
    ids = np.arange(300)
    cluster = ids // 20
    path = folder / "covis" / "exploration_00" / "covis.npz"
    pairs = np.array([[i, i + 1] for i in range(299) if cluster[i] == cluster[i + 1]])
    save_covis(path, {"frame_ids": ids, "cluster": cluster, "pairs": pairs, "shared": np.ones(len(pairs))}, seq, "t")
    return path


@pytest.fixture()
def chunked_covis(tiny_phantom, tmp_path):
    """:func:`make_chunked_covis` in the test's own folder (a test may write beside it)."""
    return make_chunked_covis(tiny_phantom, tmp_path)


@pytest.fixture(scope="session")
def python_exe() -> str:
    return sys.executable


class CliResult:
    """What a finished ``colonmapper`` command gave: its exit code and its captured stdout / stderr (the fields of
    ``subprocess.CompletedProcess`` the tests read)."""

    def __init__(self, returncode: int, stdout: str, stderr: str):
        self.returncode, self.stdout, self.stderr = returncode, stdout, stderr


@pytest.fixture()
def run_cli(capfd, monkeypatch):
    """``run_cli(*args, cwd=None)``: the ``colonmapper`` command run by its own entry point (``colonmapper.cli.main``)
    in the test's process: the same composition, checks, exit codes and output as the console command, without a new
    interpreter importing torch for each call (3-4 s of CPU each). Tests of signals, kills and fresh imports keep
    their subprocesses."""
    from colonmapper.cli import main

    def run(*args: str, cwd: Path | None = None) -> CliResult:
        if cwd is not None:
            monkeypatch.chdir(cwd)
        capfd.readouterr()
        code = main(list(args))
        out, err = capfd.readouterr()
        return CliResult(code, out, err)

    return run
