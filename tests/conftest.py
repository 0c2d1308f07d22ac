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


@pytest.fixture(scope="session")
def tiny_phantom(tmp_path_factory) -> Path:
    """A 380 mm colon, two explorations of 2 x 150 frames at 128 px, and 6 reject images."""
    return render(tmp_path_factory.mktemp("phantom") / "p")


@pytest.fixture(scope="session")
def snippet256(tmp_path_factory) -> Path:
    """40 withdrawal frames of a full-size patient at 256 px (600 frames per phase): COLMAP and SIFT checks."""
    return render(
        tmp_path_factory.mktemp("snippet") / "s",
        patient={"seed": 7, "length_mm": None},
        explorations=1,
        image_size=256,
        frames_per_phase=600,
        frames="800:840",
        reject={"count": 0, "seed_offset": 1000},
    )


@pytest.fixture()
def chunked_covis(tiny_phantom, tmp_path):
    """exploration_00 (2 x 150 frames) cut into clusters of 20 consecutive frames, as COLMAP breaks a video."""
    import numpy as np

    from colonmapper.colmap_covis import save_covis

    seq = tiny_phantom / "exploration_00"
    ids = np.arange(300)
    cluster = ids // 20
    path = tmp_path / "covis" / "exploration_00" / "covis.npz"
    pairs = np.array([[i, i + 1] for i in range(299) if cluster[i] == cluster[i + 1]])
    save_covis(path, {"frame_ids": ids, "cluster": cluster, "pairs": pairs, "shared": np.ones(len(pairs))}, seq, "t")
    return path


@pytest.fixture(scope="session")
def python_exe() -> str:
    return sys.executable
