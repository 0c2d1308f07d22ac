"""Peak memory of ``extract``, ``map``, ``localize`` and ``eval`` against the sequence's length.

An EndoMapper video is 10^4-10^5 frames: a command whose memory grows with the frames it reads (an unbounded image
cache, every node's images kept) fails on one. Each command runs in its own process on folders of 1 000, 5 000
and 20 000 frames (hard links to a rendered phantom's 300 frames, cycled: the pixels are real, the files cost
nothing) and its peak RSS is read from the kernel (``wait4``). What may grow is the descriptor arrays themselves
(frames x dim x 4 bytes), reported beside the growth.

    python benchmarks/memory.py [--sizes 1000 5000 20000] [--image-size 128]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import numpy as np  # noqa: E402
import torch  # noqa: E402
from _common import RESULTS, report  # noqa: E402

from colonmapper.data import read_labels, write_labels  # noqa: E402
from colonmapper.evaluation import save_benchmark  # noqa: E402
from colonmapper.models import DescriptorNet, save_checkpoint  # noqa: E402
from colonmapper.phantom import generate  # noqa: E402


def linked_sequence(src: Path, out: Path, n: int) -> Path:
    """``n`` frames named 00000.png ... as hard links to the source's frames in a cycle, with their labels."""
    frames = sorted(src.glob("*_color.png"))
    labels = read_labels(src / "labels.csv")
    out.mkdir(parents=True)
    lab = {}
    for i in range(n):
        f = frames[i % len(frames)]
        os.link(f, out / f"{i:05d}.png")
        lab[i] = labels[int(f.name.split("_")[0])]
    write_labels(out / "labels.csv", lab)
    return out


def peak_rss(cmd: list[str]) -> tuple[float, float]:
    """(peak resident memory in MiB, seconds) of one command in its own process."""
    t0 = time.time()
    env = {**os.environ, "COLONMAPPER_NO_PROGRESS": "1"}
    with tempfile.TemporaryFile() as log:  # a file, not a pipe: a full pipe would block the child
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=log, env=env)
        _, status, usage = os.wait4(proc.pid, 0)
        if os.waitstatus_to_exitcode(status) != 0:
            log.seek(0)
            raise RuntimeError(f"{' '.join(cmd[:4])} failed: {log.read().decode()[-2000:]}")
    return usage.ru_maxrss / 1024.0, time.time() - t0  # ru_maxrss is KiB on Linux


COMMANDS = ["extract", "map", "localize", "eval"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 5000, 20000])
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--commands", nargs="+", default=COMMANDS, help="rerun some; the others' rows are kept")
    args = ap.parse_args()
    cli = [sys.executable, "-m", "colonmapper.cli"]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        generate(
            {"patient": {"seed": 7, "length_mm": 380.0}, "explorations": 1, "image_size": args.image_size,
             "frames_per_phase": 150, "reject": {"count": 0, "seed_offset": 1000}, "workers": 2},
            tmp / "ph",
        )  # fmt: skip
        torch.manual_seed(0)
        conf = {"arch": "resnet18", "aggregation": "gem", "input_size": [64, 64], "pretrained": "none"}
        ck = save_checkpoint(DescriptorNet(conf), tmp / "m.pt")
        dim = DescriptorNet(conf).dim
        kept = RESULTS / "memory.json"
        rows = []
        if set(args.commands) != set(COMMANDS) and kept.is_file():
            rows = [r for r in json.loads(kept.read_text())["rows"] if r["command"] not in args.commands]
        for n in args.sizes:
            seq = linked_sequence(tmp / "ph" / "exploration_00", tmp / f"seq{n}", n)
            # the whole sequence is the database; 50 queries, each its own positive (memory, not accuracy)
            queries = np.arange(0, n, max(1, n // 50))
            bench = {"name": "b", "kind": "intra", "protocol": "groundtruth", "sequences": [str(seq)],
                     "database": [[0, i] for i in range(n)], "queries": [[0, int(q)] for q in queries],
                     "positives": [[int(q)] for q in queries]}  # fmt: skip
            save_benchmark(tmp / f"b{n}.json", bench)
            runs = {
                "extract": [*cli, "extract", f"checkpoint={ck}", f"sequence={seq}", f"out={tmp}/s{n}.npz", "device=cpu"],
                "map": [*cli, "map", f"checkpoint={ck}", f"sequence={seq}", f"out={tmp}/map{n}", "device=cpu",
                        "mapping.n_skip=2", "mapping.s_skip=0.999", "mapping.min_matches=5"],
                "localize": [*cli, "localize", f"checkpoint={ck}", f"map={tmp}/map{n}/map.npz", f"sequence={seq}",
                             f"out={tmp}/loc{n}", "device=cpu"],
                "eval": [*cli, "eval", f"benchmark={tmp}/b{n}.json", f"checkpoints=[{ck}]", "baselines=[]",
                         f"out={tmp}/ev{n}", "device=cpu"],
            }  # fmt: skip
            for name, cmd in runs.items():
                if name not in args.commands:
                    if name == "map" and "localize" in args.commands:
                        peak_rss(cmd)  # localize needs the map; not measured
                    continue
                mib, secs = peak_rss(cmd)
                rows.append(
                    {"command": name, "frames": n, "peak_rss_mib": round(mib, 1), "seconds": round(secs, 1),
                     "descriptors_mib": round(n * dim * 4 / 2**20, 1)}
                )  # fmt: skip
                print(rows[-1], flush=True)
    lo, hi = min(args.sizes), max(args.sizes)
    growth = {}
    rows.sort(key=lambda r: (r["frames"], COMMANDS.index(r["command"])))
    for name in COMMANDS:
        a = next(r for r in rows if r["command"] == name and r["frames"] == lo)
        b = next(r for r in rows if r["command"] == name and r["frames"] == hi)
        growth[name] = {
            "peak_growth_mib": round(b["peak_rss_mib"] - a["peak_rss_mib"], 1),
            "descriptor_growth_mib": round(b["descriptors_mib"] - a["descriptors_mib"], 1),
        }
    for name, g in growth.items():
        print(
            f"{name}: +{g['peak_growth_mib']} MiB peak from {lo} to {hi} frames "
            f"(descriptor arrays +{g['descriptor_growth_mib']} MiB)"
        )
    report("memory", rows, {"growth": growth, "image_size": args.image_size, "descriptor_dim": dim})


if __name__ == "__main__":
    main()
