"""Extraction pipeline (decode PNG, resize, normalise, forward, write the store) against the bare backbone
forward at the same batch and input size, side by side in one run.

    python benchmarks/extraction_speed.py [--frames 256] [--size 128] [--batch 32]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=256)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--arch", default="resnet18")
    args = ap.parse_args()
    from colonmapper.data import open_sequence
    from colonmapper.models import DescriptorNet, cached_descriptors, save_checkpoint, load_descriptor

    tmp = Path(tempfile.mkdtemp())
    rng = np.random.default_rng(0)
    for i in range(args.frames):  # 256 px frames on disk, as the phantom writes them
        cv2.imwrite(str(tmp / f"{i:05d}.png"), rng.integers(0, 255, (256, 256, 3), np.uint8))
    torch.manual_seed(0)
    model = DescriptorNet({"arch": args.arch, "aggregation": "gem", "input_size": [args.size, args.size]})
    save_checkpoint(model, tmp / "m.pt")
    model = load_descriptor(tmp / "m.pt")
    x = torch.rand(args.batch, 3, args.size, args.size)
    with torch.inference_mode():
        model.backbone(x)
        n_batches = args.frames // args.batch
        t0 = time.perf_counter()
        for _ in range(n_batches):
            model.aggregation(model.backbone((x - model.mean) / model.std))
        bare = n_batches * args.batch / (time.perf_counter() - t0)
    seq = open_sequence(tmp)
    t0 = time.perf_counter()
    cached_descriptors(model, seq, tmp / "store.npz", batch_size=args.batch, num_workers=2)
    pipe = args.frames / (time.perf_counter() - t0)
    rows = [{"arch": args.arch, "size": args.size, "batch": args.batch, "bare_forward_img_s": bare,
             "pipeline_img_s": pipe, "ratio": pipe / bare, "meets_0.85": pipe / bare >= 0.85}]
    report("extraction_speed", rows)


if __name__ == "__main__":
    main()
