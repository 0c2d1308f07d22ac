"""Describing frames on CPU: the torch checkpoint against its ONNX export run by onnxruntime, in the same run.

For each architecture: frames/s of both describers on the same uint8 frames (already at the model's input size,
so only the network is timed), the ratio, and the largest descriptor difference.

    python benchmarks/onnx_speed.py [--frames 64] [--size 256] [--batch 16]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import numpy as np  # noqa: E402
import torch  # noqa: E402
from _common import best_of, report  # noqa: E402

from colonmapper.models import (  # noqa: E402
    DescriptorNet,
    export_onnx,
    global_descriptors,
    load_descriptor,
    open_describer,
    save_checkpoint,
)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=64)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--batch", type=int, default=16)
    args = ap.parse_args()
    frames = np.random.default_rng(0).integers(0, 255, (args.frames, args.size, args.size, 3), dtype=np.uint8)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for arch, agg in (("resnet18", "gem"), ("resnet50", "gem"), ("resnet50", "netvlad")):
            torch.manual_seed(0)
            conf = {"arch": arch, "aggregation": agg, "input_size": [args.size, args.size], "pretrained": "none"}
            ck = save_checkpoint(DescriptorNet(conf), Path(tmp) / f"{arch}_{agg}.pt")
            model = load_descriptor(ck)
            onnx = export_onnx(model, Path(tmp) / f"{arch}_{agg}.onnx")
            describer = open_describer(onnx, "cpu")
            a, b = (
                global_descriptors(model, frames, batch_size=args.batch),
                global_descriptors(describer, frames, batch_size=args.batch),
            )
            t_torch = best_of(lambda: global_descriptors(model, frames, batch_size=args.batch), repeat=3)
            t_onnx = best_of(lambda: global_descriptors(describer, frames, batch_size=args.batch), repeat=3)
            rows.append(
                {
                    "model": f"{arch} {agg}",
                    "torch_fps": round(args.frames / t_torch, 1),
                    "onnxruntime_fps": round(args.frames / t_onnx, 1),
                    "onnx_vs_torch": round(t_torch / t_onnx, 2),
                    "max_abs_diff": float(np.abs(a - b).max()),
                }
            )
            print(rows[-1], flush=True)
    report(
        "onnx_speed",
        rows,
        {"frames": args.frames, "size": args.size, "batch": args.batch, "threads": torch.get_num_threads()},
    )


if __name__ == "__main__":
    main()
