"""Child-process entry of one sequence's reconstruction: ``python -m colonmapper.colmap_covis.worker TASK ROW``.

``TASK`` is a JSON file (sequence, output folder, COLMAP conf, frames, runner as ``module:function``); the
summary row is written to the JSON file ``ROW``. A fresh interpreter, not a fork or a spawn of the caller's
``__main__``, so the imports happen in an order that works whatever the caller imported.
"""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

import cv2  # noqa: F401  before pycolmap: pycolmap 4.2.1 then OpenCV aborts in feature extraction (measured)

from colonmapper.utils import setup_logging, write_json_atomic


def main(task_file: str, row_file: str) -> None:
    task = json.loads(Path(task_file).read_text())
    module, function = task["runner"].split(":")
    runner = getattr(importlib.import_module(module), function)
    row = runner((task["sequence"], task["out_dir"], task["conf"], task["frames"]))
    write_json_atomic(row_file, row)


if __name__ == "__main__":
    setup_logging(False)
    main(*sys.argv[1:3])
