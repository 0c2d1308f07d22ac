"""CLI of ``colonmapper eval`` (retrieval table) and ``colonmapper benchmark`` (build a benchmark file)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from omegaconf import DictConfig

from colonmapper.data import open_sequence
from colonmapper.data.sequence import parse_frames
from colonmapper.errors import ColonMapperError
from colonmapper.utils import check_output, write_json_atomic

from .benchmark import build_groundtruth_benchmark, build_paper_benchmark, load_benchmark, save_benchmark
from .metrics import AP_MODES
from .retrieval import evaluate_benchmark, write_table

logger = logging.getLogger(__name__)


class ImageCache:
    """Decoded frames per (sequence, frame), shared by all models of one evaluation."""

    def __init__(self, size: int | None):
        self.size, self.data = size, {}

    def get(self, seq: str, frames: list[int]) -> np.ndarray:
        import cv2

        missing = [f for f in frames if (seq, f) not in self.data]
        if missing:
            s = open_sequence(seq)
            for f in missing:
                img = s.read(f)
                if self.size:
                    img = cv2.resize(img, (self.size, self.size), interpolation=cv2.INTER_AREA)
                self.data[(seq, f)] = img
        return np.stack([self.data[(seq, f)] for f in frames])


def model_describer(model, cache: ImageCache, batch_size: int = 32):
    from colonmapper.models import describe_images

    memo: dict = {}

    def describe(seq: str, frames: list[int]) -> np.ndarray:
        todo = [f for f in frames if (seq, f) not in memo]
        if todo:
            d = describe_images(model, cache.get(seq, todo), batch_size)
            memo.update({(seq, f): d[i] for i, f in enumerate(todo)})
        return np.stack([memo[(seq, f)] for f in frames])

    return describe


def handcrafted_describer(benches: list[dict], cache: ImageCache, num_words: int = 256):
    from .handcrafted import BagOfSiftWords

    fit_imgs = []
    for b in benches:
        ents = b["database"][:: max(1, len(b["database"]) // 150)]
        for s, f in ents:
            fit_imgs.append(cache.get(b["sequences"][s], [f])[0])
    bow = BagOfSiftWords(num_words).fit(fit_imgs)
    return lambda seq, frames: bow.describe(list(cache.get(seq, frames)))


def untrained_model(checkpoint: str, device):
    """The same architecture as ``checkpoint`` before training: ImageNet weights where the checkpoint started from
    them and they are present, else random (a start from a file, e.g. phantom weights, is a model of its own:
    evaluate that file as a checkpoint)."""
    import torch

    from colonmapper.models import DescriptorNet, read_checkpoint

    cfg = dict(read_checkpoint(checkpoint)["config"])
    cfg["pretrained"] = "imagenet" if cfg.get("pretrained") == "imagenet" else "none"
    torch.manual_seed(0)  # the same random weights on every call, whatever the caller's RNG state
    try:
        model = DescriptorNet(cfg)
    except ColonMapperError:
        cfg["pretrained"] = "none"
        torch.manual_seed(0)
        model = DescriptorNet(cfg)
    return model.to(device).eval()


def unique_names(names: list[str], fallback: list[str], paths: list[str], what: str) -> list[str]:
    """``names``, or where two coincide their ``fallback``; the same file given twice is refused."""
    if len(set(names)) == len(names):
        return names
    if len(set(fallback)) == len(fallback):
        return fallback
    seen: dict[str, str] = {}
    for n, p in zip(fallback, paths):
        if n in seen:
            raise ColonMapperError(f"{p}: {what} given twice (also as {seen[n]}); a table row each needs its own")
        seen[n] = str(p)
    return fallback


def evaluate(
    benchmarks: list[str],
    checkpoints: list[str],
    baselines: list[str],
    out: str | Path,
    device: str = "auto",
    image_size: int | None = None,
    names: list[str] | None = None,
    overwrite: bool = False,
    ap: str = "trapezoidal",
) -> list[dict]:
    from colonmapper.models import load_descriptor
    from colonmapper.utils import resolve_device

    if ap not in AP_MODES:
        raise ColonMapperError(f"ap='{ap}': expected one of {', '.join(AP_MODES)}")
    dev = resolve_device(device)
    benches = [load_benchmark(b) for b in benchmarks]
    bnames = unique_names(
        [b.get("name") or Path(p).stem for b, p in zip(benches, benchmarks)],
        [Path(p).stem for p in benchmarks],
        benchmarks,
        "benchmark",
    )
    cache = ImageCache(image_size)
    describers = []
    # a run's best.pt is named by its run folder: runs/a/best.pt and runs/b/best.pt are a and b
    stems = [Path(ck).parent.name if Path(ck).stem in ("best", "last") else Path(ck).stem for ck in checkpoints]
    cnames = unique_names(
        [names[i] if names and i < len(names) else stems[i] for i in range(len(checkpoints))],
        [str(Path(ck).with_suffix("")) for ck in checkpoints],
        checkpoints,
        "checkpoint",
    )
    for name, ck in zip(cnames, checkpoints):
        describers.append((name, model_describer(load_descriptor(ck, dev), cache)))
    if "untrained" in baselines:
        if not checkpoints:
            raise ColonMapperError("baseline 'untrained' needs a checkpoint whose architecture it copies")
        describers.append(("untrained", model_describer(untrained_model(checkpoints[0], dev), cache)))
    if "handcrafted" in baselines:
        describers.append(("handcrafted", handcrafted_describer(benches, cache)))
    unknown = set(baselines) - {"untrained", "handcrafted"}
    if unknown:
        raise ColonMapperError(f"unknown baseline(s) {sorted(unknown)}: expected untrained, handcrafted")
    rows = []
    for name, describe in describers:
        for bname, bench in zip(bnames, benches):
            res = evaluate_benchmark(bench, describe, "cpu", ap)
            rows.append({"model": name, "benchmark": bname, **res})
            logger.info("%s on %s: mAP %.3f R@1 %.3f", name, bname, res["mAP"], res["R@1"])
    out = Path(out)
    write_table(rows, out, overwrite=True, ap=ap)
    write_json_atomic(out / "results.json", rows)
    return rows


def run(cfg: DictConfig) -> None:
    benches = [cfg.benchmark] if isinstance(cfg.benchmark, str) else list(cfg.benchmark)
    cks = [cfg.checkpoints] if isinstance(cfg.checkpoints, str) else list(cfg.checkpoints or [])
    evaluate(
        benches,
        cks,
        list(cfg.baselines or []),
        cfg.out,
        cfg.device,
        cfg.image_size,
        list(cfg.names) if cfg.names else None,
        bool(cfg.overwrite),
        str(cfg.ap),
    )
    print((Path(cfg.out) / "table.md").read_text())
    print(f"wrote {cfg.out}/table.md, table.csv, results.json")


def build(cfg: DictConfig) -> None:
    check_output(cfg.out, bool(cfg.overwrite))
    name = cfg.name or Path(cfg.out).stem  # the table's column: intra.json -> intra
    if cfg.protocol == "groundtruth":
        q = open_sequence(cfg.query)
        d = open_sequence(cfg.database)
        qf = q.frame_ids[parse_frames(cfg.query_frames, len(q))]
        df = d.frame_ids[parse_frames(cfg.database_frames, len(d))]
        bench = build_groundtruth_benchmark(
            name, cfg.query, qf, cfg.database, df, float(cfg.overlap), int(cfg.min_frame_gap)
        )
    elif cfg.protocol == "paper":
        bench = build_paper_benchmark(
            name,
            cfg.database_covis,
            cfg.get("query_covis"),
            cfg.get("positives_csv"),
            int(cfg.queries_per_cluster),
            int(cfg.seed),
            bool(cfg.link_positives),
        )
    else:
        raise ColonMapperError(f"protocol '{cfg.protocol}': expected groundtruth or paper")
    save_benchmark(cfg.out, bench, overwrite=bool(cfg.overwrite))
    print(f"wrote {cfg.out}: {len(bench['queries'])} queries, {len(bench['database'])} database images")
