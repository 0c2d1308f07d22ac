"""Test-time variants of one trained descriptor: does describing a frame at another input size, at several sizes
(descriptors averaged), or pooling the centre and the rim of its feature map apart, tell places apart better?

The weights stay the checkpoint's; each row is compared with the checkpoint as it describes (its input size and
views), paired over the same patients and queries (the suite's measurement and intervals). Chosen on the
validation patients (``--split val``); the test patients measure a choice once.

- ``size=N``: every frame resized to N x N (the network is fully convolutional; GeM pools any map);
- ``sizes=A+B``: the descriptors at each size summed and normalised again (multi-scale);
- ``ring=F``: GeM over the feature map's centre (radius F of its half-size: the far wall, about the lumen) and over
  the rest (the near wall) apart, each normalised, concatenated: a roll of the scope moves neither.

    python experiments/describe_time/test_time.py --split val
    python experiments/describe_time/test_time.py --split test --variants size=224 --name test_time_test
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import logging
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import SUITE_KEYS, print_comparisons, report, suite_metrics  # noqa: E402

from colonmapper.conf import merge_conf  # noqa: E402
from colonmapper.models import global_descriptors  # noqa: E402
from colonmapper.runtime import resolve_device  # noqa: E402
from colonmapper.suite import compare_records, evaluate_patient, open_network, prepare_cohort, summarize  # noqa: E402
from colonmapper.suite import default_conf as suite_default  # noqa: E402

logger = logging.getLogger("test_time")
DEFAULT_VARIANTS = "size=192,size=224,sizes=160+224,ring=0.5,ring=0.6"


def at_size(net, size: int):
    net = copy.deepcopy(net)
    net.input_size = (size, size)
    return net


def multi_scale(nets):
    def describe(images: np.ndarray) -> np.ndarray:
        d = sum(global_descriptors(n, images) for n in nets)
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    return describe


class CentreRimGeM(torch.nn.Module):
    """GeM over the feature map's centre (within ``radius`` of its half-size) and over the rest apart, each
    normalised, concatenated; on L2-normalised local features as the shipped head, at the config's p (3; the
    shipped head has learned 3.002)."""

    def __init__(self, radius: float, p: float, eps: float = 1e-6):
        super().__init__()
        self.radius, self.p, self.eps = radius, p, eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f = F.normalize(x, dim=1).clamp(min=self.eps).pow(self.p)
        h, w = f.shape[-2:]
        rows = (torch.arange(h, device=f.device) + 0.5) / h * 2 - 1
        cols = (torch.arange(w, device=f.device) + 0.5) / w * 2 - 1
        yy, xx = torch.meshgrid(rows, cols, indexing="ij")
        centre = ((xx.square() + yy.square()) < self.radius**2).to(f.dtype)
        parts = [(f * m).sum((-2, -1)) / m.sum() for m in (centre, 1 - centre)]
        return torch.cat([F.normalize(g.pow(1 / self.p), dim=1) for g in parts], 1)


def ring_pooled(net, radius: float):
    """``net`` with its GeM head replaced by :class:`CentreRimGeM`; its forward keeps the preprocessing, the views
    and the normalisation."""
    if net.projection is not None:
        raise ValueError("ring pooling replaces the head of a model without a projection")
    net = copy.deepcopy(net)
    net.aggregation = CentreRimGeM(radius, float(net.config.get("gem_p", 3.0)))
    net.dim = 2 * net.channels
    return lambda images: global_descriptors(net, images)


def variant(base, spec: str):
    """The suite's describer of ``base``'s weights under one variant (no descriptor cache: ``network`` None)."""
    kind, _, value = spec.partition("=")
    try:
        if kind == "size":
            net = at_size(base.network, int(value))
            describe = lambda images: global_descriptors(net, images)  # noqa: E731
        elif kind == "sizes":
            describe = multi_scale([at_size(base.network, int(v)) for v in value.split("+")])
        elif kind == "ring":
            if not 0 < float(value) < 1.5:
                raise ValueError(value)
            describe = ring_pooled(base.network, float(value))
        else:
            raise ValueError(kind)
    except ValueError as e:
        raise SystemExit(f"--variants {spec}: expected size=N, sizes=A+B or ring=F (0 < F < 1.5) ({e})") from e
    return dataclasses.replace(
        base, name=spec, describe=describe, network=None, fingerprint=f"{base.fingerprint}_{spec}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--split", choices=("val", "test"), default="val")
    ap.add_argument("--checkpoint", default="phantom", help="the model (default: the shipped backbone)")
    ap.add_argument("--variants", default=DEFAULT_VARIANTS, help=f"comma-separated (default {DEFAULT_VARIANTS})")
    ap.add_argument("--name", default=None, help="results/<name>.json (default test_time_<split>)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    conf = merge_conf(suite_default, {"split": args.split})
    patients = prepare_cohort(conf)
    base = open_network(args.checkpoint, None, str(resolve_device("auto")), "as shipped")
    describers = [variant(base, s) for s in args.variants.split(",")]  # every spec checked before work
    cache_root = Path(conf["cohort"]["dir"]) / "descriptors"
    reference = [evaluate_patient(base, p, conf, cache_root) for p in patients]
    rows = [
        {
            "variant": f"as shipped ({base.input_size[0]} px, {base.network.views} views)",
            **suite_metrics(summarize(reference)),
        }
    ]
    comparisons = {}
    for d in describers:
        records = [evaluate_patient(d, p, conf, cache_root) for p in patients]
        rows.append({"variant": d.name, **suite_metrics(summarize(records))})
        logger.info("%s: %s", d.name, rows[-1])
        c = compare_records(records, reference, conf["bootstrap"])
        comparisons[f"{d.name} - as shipped"] = {k: c[k] for k in SUITE_KEYS}
    print_comparisons(comparisons)
    report(
        args.name or f"test_time_{args.split}",
        rows,
        {
            "split": args.split,
            "seeds": [p.seed for p in patients],
            "checkpoint": {"entry": args.checkpoint, "fingerprint": base.fingerprint, "input_size": base.input_size},
            "comparisons": comparisons,
            "bootstrap": conf["bootstrap"],
            "command": " ".join(["python experiments/describe_time/test_time.py", *sys.argv[1:]]),
        },
    )


if __name__ == "__main__":
    main()
