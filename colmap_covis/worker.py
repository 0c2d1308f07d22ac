"""Child-process entry of one sequence's reconstruction: ``python -m colonmapper.colmap_covis.worker TASK ROW``.

``TASK`` is a JSON file (sequence, output folder, COLMAP conf, frames, runner as ``module:function``); the
summary row is written to the JSON file ``ROW``. A fresh interpreter, not a fork or a spawn of the caller's
``__main__``, so the imports happen in an order that works whatever the caller imported.
"""

from __future__ import annotations

import ctypes
import importlib
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

import cv2  # noqa: F401  before pycolmap: pycolmap 4.2.1 then OpenCV aborts in feature extraction (measured)

from colonmapper.outputs import write_json_atomic
from colonmapper.runtime import setup_logging


def die_with_parent(parent_pid: int) -> None:
    """End this process when the ``colonmapper covis`` that started it dies, even by ``kill -9``: an orphaned
    COLMAP keeps its database and cores, and the rerun would fail on them."""
    if sys.platform.startswith("linux"):
        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    else:  # no parent-death signal elsewhere: watch the parent's id

        def watch() -> None:
            while os.getppid() == parent_pid:
                time.sleep(1.0)
            os._exit(1)

        threading.Thread(target=watch, daemon=True).start()
    if os.getppid() != parent_pid:  # the parent died before the signal was armed
        os._exit(1)


def main(task_file: str, row_file: str) -> None:
    task = json.loads(Path(task_file).read_text())
    if task.get("parent_pid"):
        die_with_parent(int(task["parent_pid"]))
    module, function = task["runner"].split(":")
    runner = getattr(importlib.import_module(module), function)
    row = runner((task["sequence"], task["out_dir"], task["conf"], task["frames"]))
    write_json_atomic(row_file, row)


if __name__ == "__main__":
    setup_logging(False)
    main(*sys.argv[1:3])
