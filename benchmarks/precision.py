"""Describing and training on a CPU at each precision and memory layout, against float32 in the default layout
measured in the same run: every shipped backbone at its shipped input size and views, images per second and the
ratio; and, on a finished demo's patient, retrieval mAP and localization PR area of the fast path against float32
with paired intervals (equal within noise, or it is not a default).

    python benchmarks/precision.py                       # speed of every backbone
    python benchmarks/precision.py --demo demo_out       # + quality on the demo's benchmarks and map
    python benchmarks/precision.py --suite-val           # + quality on the suite's validation patients
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import best_of, report  # noqa: E402

#: (name, checkpoint or model config) of the backbones the project ships or names in its model table
BACKBONES = {
    "ResNet-18 layer3 (phantom)": "phantom",
    "EfficientNet-Lite2 blocks5 (phantom_effl2)": "phantom_effl2",
    "ResNet-50 layer3 (the paper's)": {"arch": "resnet50", "crop": "layer3", "aggregation": "gem",
                                       "input_size": [160, 160], "views": 2},
    "EfficientNet-Lite0 blocks5": {"arch": "efficientnet_lite0", "crop": "blocks5", "aggregation": "gem",
                                   "input_size": [160, 160], "views": 2},
}  # fmt: skip
MODES = {"float32": (False, False), "channels-last": (True, False), "bfloat16": (False, True), "both": (True, True)}


def _model(spec):
    from colonmapper.models import DescriptorNet, load_descriptor

    if isinstance(spec, str):
        return load_descriptor(spec, "cpu")
    torch.manual_seed(0)
    return DescriptorNet({"pretrained": "none", **spec})


def speed_rows(describe_n: int, train_n: int, rounds: int = 5) -> list[dict]:
    """Each backbone's describe and train step in every mode, the modes interleaved round by round (the best of
    ``rounds`` each), so that a slow spell of the machine falls on every mode alike; plus the describe path itself
    (``describe_images`` at ``precision=auto``: channels-last, bfloat16, BatchNorm folded), from uint8 frames."""
    from colonmapper import runtime
    from colonmapper.models import describe_images

    rows = []
    for name, spec in BACKBONES.items():
        model = _model(spec)
        h, w = model.input_size
        x = torch.rand(describe_n, 3, h, w)
        xt = torch.rand(train_n, 3, h, w)
        frames = (x.permute(0, 2, 3, 1).numpy() * 255).astype(np.uint8)

        def describe(cl: bool, bf: bool) -> None:
            fmt = torch.channels_last if cl else torch.contiguous_format
            m = model.to(memory_format=fmt).eval()
            with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf):
                m(x.contiguous(memory_format=fmt)).float()

        def step(cl: bool, bf: bool) -> None:
            fmt = torch.channels_last if cl else torch.contiguous_format
            m = model.to(memory_format=fmt).train()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf):
                d = m(xt.contiguous(memory_format=fmt)).float()
            d.square().sum().backward()  # the loss in float32
            m.zero_grad(set_to_none=True)

        def describe_path() -> None:
            runtime.set_precision("auto")
            describe_images(model.eval(), frames)

        timed = {mode: [] for mode in (*MODES, "describe path")}
        stepped = {mode: [] for mode in MODES}
        for r in range(rounds + 1):  # round 0 warms every mode up
            for mode, (cl, bf) in MODES.items():
                t_d = best_of(lambda: describe(cl, bf), repeat=1)
                t_s = best_of(lambda: step(cl, bf), repeat=1)
                if r:
                    timed[mode].append(t_d), stepped[mode].append(t_s)
            t_p = best_of(describe_path, repeat=1)
            if r:
                timed["describe path"].append(t_p)
        views = int(model.config.get("views", 1)) if hasattr(model, "config") else 1
        base_d, base_s = min(timed["float32"]), min(stepped["float32"])
        for mode in timed:
            t_d = min(timed[mode])
            row = {"part": "speed", "backbone": name, "input": f"{h}x{w}", "views": views, "mode": mode,
                   "describe_img_s": describe_n / t_d, "describe_speedup": base_d / t_d}  # fmt: skip
            if mode in stepped:
                t_s = min(stepped[mode])
                row |= {"train_step_img_s": train_n / t_s, "train_speedup": base_s / t_s}
            rows.append(row)
            print(rows[-1], flush=True)
    return rows


def quality_rows(demo: Path) -> list[dict]:
    """mAP of the demo's trained model on its intra / cross benchmarks and its localizations' PR areas, float32
    against bfloat16 (the same frames, the same map), each difference with its paired interval."""
    from colonmapper import runtime
    from colonmapper.data import FrameCache
    from colonmapper.evaluation import evaluate_benchmark, load_benchmark, model_describer, paired_difference
    from colonmapper.localization import localize
    from colonmapper.models import load_descriptor

    model = load_descriptor(demo / "train" / "best.pt", "cpu")
    ap: dict[str, dict[str, list]] = {}
    frames: dict[str, dict] = {}
    tmp = Path(tempfile.mkdtemp())
    for precision in ("float32", "bfloat16"):
        runtime.set_precision(precision)
        for bench in ("intra", "cross"):
            r = evaluate_benchmark(load_benchmark(demo / "benchmarks" / f"{bench}.json"),
                                   model_describer(model, FrameCache(None)))  # fmt: skip
            ap.setdefault(bench, {})[precision] = [np.nan if v is None else v for v in r["ap_per_query"]]
        for query, (seq, sel) in {
            "intra": ("exploration_01", "0:300:5"),
            "cross": ("exploration_00", "300:600:5"),
        }.items():
            out = tmp / f"{precision}_{query}"
            localize(demo / "map" / "map.npz", str(demo / "phantom" / seq), out,
                     {"checkpoint": str(demo / "train" / "best.pt"), "frames": sel, "reject": str(demo / "phantom" / "reject"),
                      "labels": str(demo / "phantom" / seq / "labels.csv"), "device": "cpu", "overwrite": True})  # fmt: skip
            frames.setdefault(query, {})[precision] = json.loads((out / "summary.json").read_text())
    runtime.set_precision("auto")
    rows = []
    for bench, per in ap.items():

        def mean(key):
            return lambda sel: float(np.nanmean([per[key][i] for _, _, idx in sel for i in idx]))

        d = paired_difference(mean("bfloat16"), mean("float32"), [{bench: len(per["float32"])}])
        rows.append({"part": "quality", "metric": f"mAP {bench}", "float32": float(np.nanmean(per["float32"])),
                     "bfloat16": float(np.nanmean(per["bfloat16"])), "difference": d["difference"],
                     "interval": d["interval"], "verdict": d["verdict"]})  # fmt: skip
    for query, per in frames.items():
        for method in ("SI+R", "Bayes+R"):
            a, b = per["bfloat16"][method]["pr_auc"], per["float32"][method]["pr_auc"]
            rows.append({"part": "quality", "metric": f"{method} PR area {query}", "float32": b, "bfloat16": a,
                         "difference": a - b})  # fmt: skip
    return rows


def suite_rows(split: str = "val") -> list[dict]:
    """The shipped backbone on the suite's ``split`` patients described in float32 and in bfloat16 (two suite runs,
    the same frames and maps): every retrieval mAP and localization PR area, bfloat16 minus float32 with the
    suite's paired interval (patients and blocks of frames resampled)."""
    from colonmapper import runtime
    from colonmapper.suite import compare_records, default_conf, load_records, records_file, run_suite

    tmp = Path(tempfile.mkdtemp())
    records = {}
    for precision in ("float32", "bfloat16"):
        runtime.set_precision(precision)
        out = tmp / precision
        s = run_suite({"checkpoints": ["phantom"], "baselines": [], "split": split}, out, device="cpu", overwrite=True)
        records[precision] = load_records(records_file(out, next(iter(s["models"]))))
    runtime.set_precision("auto")
    diffs = compare_records(records["bfloat16"], records["float32"], default_conf["bootstrap"])
    rows = []
    for metric, d in diffs.items():
        if metric.startswith("retrieval") or metric.endswith(("SI+R.pr_auc", "Bayes+R.pr_auc")):
            rows.append({"part": f"quality, suite {split} patients", "metric": metric, "difference": d["difference"],
                         "interval": d["interval"], "verdict": d["verdict"]})  # fmt: skip
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--describe", type=int, default=32, help="images per describe call")
    ap.add_argument("--train", type=int, default=16, help="images per training step")
    ap.add_argument("--demo", type=Path, help="a finished demo's folder: quality of bfloat16 against float32")
    ap.add_argument(
        "--suite-val", action="store_true", help="quality on the suite's validation patients (renders them once)"
    )
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from colonmapper.runtime import cpu_has_bf16

    rows = speed_rows(args.describe, args.train)
    if args.demo:
        rows += quality_rows(args.demo)
    if args.suite_val:
        rows += suite_rows("val")
    command = "python benchmarks/precision.py" + (f" --demo {args.demo}" if args.demo else "")
    command += " --suite-val" if args.suite_val else ""
    report("precision", rows, {"command": command, "cpu_has_bf16": cpu_has_bf16()})


if __name__ == "__main__":
    main()
