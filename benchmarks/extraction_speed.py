"""Extraction pipeline (decode PNG, resize, normalise, forward, write the store) against the bare backbone
forward at the same batch and input size, side by side in one run, on a phantom sequence's frames.

    python benchmarks/extraction_speed.py [--frames 256] [--size 128] [--batch 32]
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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=512)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--arch", default="resnet18")
    ap.add_argument("--workers", type=int, default=None, help="decoding processes (default: the library's choice)")
    args = ap.parse_args()
    from colonmapper.data import open_sequence
    from colonmapper.models import DescriptorNet, global_descriptors, load_descriptor, save_checkpoint
    from colonmapper.phantom import generate

    tmp = Path(tempfile.mkdtemp())
    # real-looking frames (phantom PNGs at 256 px, as the demo extracts them): decode cost like a real sequence's
    generate(
        {
            "explorations": 1,
            "image_size": 256,
            "frames_per_phase": args.frames // 2,
            "reject": {"count": 0, "seed_offset": 1000},
        },
        tmp / "p",
        overwrite=True,
    )
    torch.manual_seed(0)
    model = DescriptorNet({"arch": args.arch, "aggregation": "gem", "input_size": [args.size, args.size]})
    save_checkpoint(model, tmp / "m.pt")
    model = load_descriptor(tmp / "m.pt")
    x = torch.rand(args.batch, 3, args.size, args.size)
    seq = open_sequence(tmp / "p" / "exploration_00")
    n_batches = len(seq) // args.batch

    def bare_forward() -> float:
        with torch.inference_mode():
            t0 = time.perf_counter()
            for _ in range(n_batches):
                model.aggregation(model.backbone((x - model.mean) / model.std))
            return n_batches * args.batch / (time.perf_counter() - t0)

    bare_forward()  # warm-up
    rows = []
    for workers in [args.workers] if args.workers is not None else [None, 2]:
        bare = bare_forward()  # the baseline next to each pipeline run: the machine drifts
        store = tmp / f"store_{workers}.npz"
        t0 = time.perf_counter()
        global_descriptors(model, seq, store=store, batch_size=args.batch, num_workers=workers)
        pipe = len(seq) / (time.perf_counter() - t0)
        rows.append(
            {
                "arch": args.arch,
                "size": args.size,
                "batch": args.batch,
                "decoding": "default (in-process on CPU)" if workers is None else f"{workers} processes",
                "bare_forward_img_s": bare,
                "pipeline_img_s": pipe,
                "ratio": pipe / bare,
                "meets_0.85": pipe / bare >= 0.85,
            }
        )
    report("extraction_speed", rows)


if __name__ == "__main__":
    main()
