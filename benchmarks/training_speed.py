"""Training throughput: a full training step (image bank, triplet assembly, loss, optimiser) against the
bare forward+backward of the same model and batch, and the mining refresh against bare inference.

    python benchmarks/training_speed.py
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import best_of, report  # noqa: E402


def main(size: int = 128, queries: int = 4, steps: int = 6) -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from conftest import render

    from colonmapper.colmap_covis import groundtruth_covis, save_covis
    from colonmapper.mining import build_index, mine, sample_queries
    from colonmapper.models import DescriptorNet
    from colonmapper.train import ImageBank, describe_bank

    tmp = Path(tempfile.mkdtemp())
    ph = render(tmp / "p", explorations=1, reject={"count": 0, "seed_offset": 1000})
    e0 = ph / "exploration_00"
    save_covis(tmp / "c" / "covis.npz", groundtruth_covis(e0), str(e0), "groundtruth")
    index = build_index([tmp / "c" / "covis.npz"])
    torch.manual_seed(0)
    model = DescriptorNet({"arch": "resnet18", "aggregation": "gem", "input_size": [size, size]})
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-5)
    bank = ImageBank(index, model.input_size)
    bank.get(np.arange(len(index)))  # decode once, as the trainer's bank does after the first epoch
    n_img = queries * 12

    def bare_step():
        x = torch.rand(n_img, 3, size, size)
        d = model(x)
        d.sum().backward()
        opt.zero_grad()

    rng = np.random.default_rng(0)

    def describe(ids):
        return describe_bank(model, bank, ids, 64)

    q = sample_queries(index, queries * steps, rng)
    mined = mine(index, q, describe, rng, "hard", 10, 120, 10, "same")

    def full_step(i):
        sel = np.arange(i * queries, (i + 1) * queries)
        ids = np.concatenate([mined.queries[sel, None], mined.positives[sel, None], mined.negatives[sel]], 1)
        x = bank.get(ids).float().div_(255)
        d = model(x).view(queries, 12, -1)
        qq, p, n = d[:, :1], d[:, 1:2], d[:, 2:]
        loss = F.relu(0.1 + (qq - p).norm(dim=-1) - (qq - n).norm(dim=-1)).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    model.train()
    bare_step()
    t0 = time.perf_counter()
    for _ in range(steps):
        bare_step()
    bare = (time.perf_counter() - t0) / steps
    model.train()
    t0 = time.perf_counter()
    for i in range(steps):
        full_step(i)
    full = (time.perf_counter() - t0) / steps
    # the trainer's own mining refresh pass against bare inference on the same number of images, batch 64
    ids = np.arange(min(len(index), 512))
    bank.get(ids)
    n = (len(ids) // 64) * 64
    model.eval()
    xb = torch.rand(64, 3, size, size)
    with torch.inference_mode():
        model(xb)

    def bare_inference():
        with torch.inference_mode():
            for _ in range(n // 64):
                model(xb)

    bare_inf = n / best_of(bare_inference, repeat=3)
    refresh = n / best_of(lambda: describe_bank(model, bank, ids[:n], 64), repeat=3)
    rows = [
        {
            "what": "training step",
            "queries": queries,
            "images": n_img,
            "bare_fwd_bwd_s": bare,
            "full_step_s": full,
            "overhead": full / bare - 1,
            "meets_<=20%": full / bare - 1 <= 0.2,
        },
        {
            "what": "mining refresh",
            "images": int(n),
            "bare_inference_img_s": bare_inf,
            "refresh_img_s": refresh,
            "ratio": refresh / bare_inf,
            "meets_0.85": refresh / bare_inf >= 0.85,
        },
    ]
    report("training_speed", rows)


if __name__ == "__main__":
    main()
