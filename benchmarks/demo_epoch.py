"""One training epoch of the demo's recipe on a CPU: today's path (describing at `precision=auto`, channels-last
steps) and bfloat16 steps against the float32, default-layout path, each timed in the same run from the same
finished demo's covisibility (mining refreshes, steps and the epoch's validation included).

    python benchmarks/demo_epoch.py demo_out       # a folder `make demo` finished
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402

#: (name, precision for describing, train.cpu_layout, train.cpu_autocast)
PATHS = (
    ("float32, default layout (before)", "float32", "contiguous", "float32"),
    ("today's defaults (describe auto, channels-last steps)", "auto", "channels_last", "float32"),
    ("+ bfloat16 steps (train.cpu_autocast=bfloat16)", "auto", "channels_last", "bfloat16"),
)


def epoch_seconds(demo: Path, precision: str, layout: str, autocast: str) -> float:
    from colonmapper import runtime
    from colonmapper.conf import load_conf
    from colonmapper.demo import demo_train_conf
    from colonmapper.models import read_checkpoint, resolve_checkpoint
    from colonmapper.train import train

    tc = load_conf("demo")["train"]
    start = read_checkpoint(resolve_checkpoint(tc["pretrained"]))["config"]
    model_conf = {k: start[k] for k in ("arch", "crop", "aggregation", "freeze")} | {
        "input_size": [tc["input_size"]] * 2, "pretrained": tc["pretrained"], "views": int(tc["views"])}  # fmt: skip
    conf = demo_train_conf(tc)
    conf["train"] |= {"epochs": 1, "validate_start": False, "cpu_layout": layout, "cpu_autocast": autocast}
    runtime.set_precision(precision)
    out = Path(tempfile.mkdtemp()) / "train"
    t0 = time.perf_counter()
    train(model_conf, [str(demo / "covis" / "exploration_00" / "covis.npz")], out, conf=conf,
          data={"val_benchmark": str(demo / "benchmarks" / "val.json")}, device="cpu", resume=False)  # fmt: skip
    secs = time.perf_counter() - t0
    runtime.set_precision("auto")
    return secs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("demo", type=Path, help="a finished demo's folder (covis/, benchmarks/val.json)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    for name, precision, layout, autocast in PATHS:
        rows.append({"path": name, "precision": precision, "train.cpu_layout": layout,
                     "train.cpu_autocast": autocast, "epoch_s": epoch_seconds(args.demo, precision, layout, autocast)})  # fmt: skip
    base = rows[0]["epoch_s"]
    for r in rows:
        r["speed_up"] = base / r["epoch_s"]
    rows[1]["meets_1.4x"] = rows[1]["speed_up"] >= 1.4
    report("demo_epoch", rows, {"command": f"python benchmarks/demo_epoch.py {args.demo}"})


if __name__ == "__main__":
    main()
