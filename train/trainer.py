"""Triplet training with COLMAP-mined positives and same-sequence negatives; best checkpoint by val mAP.

Exact resume: every epoch draws its randomness from ``(seed, epoch)``, and ``last.pt`` carries the
optimizer, epoch and early-stopping state, so a run killed at any point and resumed ends with the same
weights as an uninterrupted one.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.tensorboard import SummaryWriter

from colonmapper.conf import load_conf, merge_conf
from colonmapper.data import FrameCache
from colonmapper.errors import ColonMapperError
from colonmapper.evaluation import evaluate_benchmark, load_benchmark, model_describer
from colonmapper.mining import MinedTriplets, build_index, mine, restrict_positives, sample_queries
from colonmapper.models import (
    DescriptorNet,
    describe_images,
    effective_freeze,
    init_netvlad,
    model_settings,
    read_checkpoint,
    save_checkpoint,
)
from colonmapper.outputs import prepare_output_dir, write_json_atomic
from colonmapper.runtime import cpu_has_bf16, progress, resolve_device

from .augment import augment, augment_conf
from .calibrate import calibrate as fit_thresholds

logger = logging.getLogger(__name__)

# the CLI's defaults (conf/train.yaml and the groups it chooses), for callers that pass a partial conf
default_conf = {
    "mining": load_conf("mining/hard"),
    "optim": load_conf("optim/adam"),
    "augment": load_conf("augment/none"),
    "train": load_conf("train", "train"),
}


class ImageBank:
    """Training images by index row, at the model's input size, as uint8 (N, 3, H, W) tensors.

    The frames come from one bounded :class:`~colonmapper.data.FrameCache` (past ``max_bytes`` the least
    recently used are decoded again when needed: the same pixels, so training does not change; a 10^5-frame
    video at 256x320 would need 24 GiB).
    """

    def __init__(self, index, size: tuple[int, int], max_bytes: float = 8 * 2**30):
        self.index, self.size = index, size
        self.frames = FrameCache(size, max_bytes)

    def get(self, idx: np.ndarray) -> torch.Tensor:
        seqs, frames = self.index.sequences, self.index.frame
        imgs = [self.frames.frame(seqs[self.index.seq[i]], int(frames[i])) for i in np.asarray(idx).ravel()]
        return torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2).contiguous()


def describe_bank(
    model: torch.nn.Module, bank: ImageBank, indices: np.ndarray, batch_size: int = 64, amp: bool = False
) -> np.ndarray:
    """Descriptors of bank images in large batches: the mining refresh pass (one row per index), in the describe
    mode of the model's device (:func:`colonmapper.models.describe_images`: AMP on CUDA with ``amp``, bfloat16 on a
    CPU as ``precision=`` says)."""
    model.eval()
    outs = [describe_images(model, bank.get(indices[i : i + batch_size]), batch_size, amp=amp)
            for i in range(0, len(indices), batch_size)]  # fmt: skip
    return np.concatenate(outs) if outs else np.zeros((0, model.dim), np.float32)


LOSSES = ("triplet", "multisimilarity")


def tuple_loss(tc: dict) -> torch.nn.Module | None:
    """``train.loss``: ``triplet`` (the paper's margin on L2 distances, computed in the step: None here) or
    ``multisimilarity`` (Wang et al., CVPR 2019, from pytorch-metric-learning) over each query's mined positive and
    negatives. The miner already chose the pairs, so the loss gets them as index pairs, not class labels:
    covisibility is not a partition into classes (A covisible with B and B with C does not make A and C a pair)."""
    if tc["loss"] not in LOSSES:
        raise ColonMapperError(f"train.loss={tc['loss']}: expected one of {', '.join(LOSSES)}")
    if tc["loss"] == "triplet":
        return None
    try:  # an optional extra: only this loss needs it
        from pytorch_metric_learning.losses import MultiSimilarityLoss
    except ImportError:
        raise ColonMapperError(
            "train.loss=multisimilarity needs pytorch-metric-learning: pip install 'colonmapper[metric]'"
        ) from None
    return MultiSimilarityLoss(alpha=float(tc["ms_alpha"]), beta=float(tc["ms_beta"]), base=float(tc["ms_base"]))


def tuple_pairs(batch: int, k: int, device: torch.device | str = "cpu") -> tuple[torch.Tensor, ...]:
    """(anchor, positive, anchor, negative) indices of ``batch`` tuples laid out as (query, positive, k negatives)
    rows of ``2 + k`` descriptors each: the pair form of pytorch-metric-learning's ``indices_tuple``."""
    base = torch.arange(batch, device=device) * (2 + k)
    a2 = base.repeat_interleave(k)
    neg = a2 + 2 + torch.arange(k, device=device).repeat(batch)
    return base, base + 1, a2, neg


def _dist_info() -> tuple[int, int, int]:
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)), int(os.environ.get("LOCAL_RANK", 0))


def lr_factor(
    step: int,
    total_steps: int,
    schedule: str = default_conf["optim"]["schedule"],
    warmup_steps: int = default_conf["optim"]["warmup_steps"],
    min_lr_ratio: float = default_conf["optim"]["min_lr_ratio"],
) -> float:
    """Learning-rate multiplier at optimiser step ``step`` (0-based): linear warm-up, then constant or cosine decay."""
    if warmup_steps > 0 and step < warmup_steps:
        return (step + 1) / warmup_steps
    if schedule == "constant":
        return 1.0
    if schedule == "cosine":
        progress_ = min(1.0, (step - warmup_steps) / max(1, total_steps - warmup_steps))
        return min_lr_ratio + (1 - min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress_))
    raise ColonMapperError(f"optim.schedule='{schedule}': expected constant or cosine")


def shared_frames(bench: dict, index) -> int:
    """How many (sequence, frame) entries of a benchmark are training images of ``index``."""
    train = {(str(Path(index.sequences[s]).resolve()), int(f)) for s, f in zip(index.seq, index.frame)}
    seqs = [str(Path(p).resolve()) for p in bench["sequences"]]
    return sum((seqs[s], int(f)) in train for s, f in list(bench["database"]) + list(bench["queries"]))


# keys a resumed run may change: how long it runs and how it logs, not what it learns
RESUME_FREE = (
    "train.epochs",
    "train.patience",
    "train.describe_batch",
    "train.log_every",
    "train.tb_triplets",
    "train.checkpoint_every",
    "train.bank_max_gib",
)


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        out.update(_flat(v, key + ".") if isinstance(v, dict) else {key: v})
    return out


def run_differences(saved: dict, current: dict) -> list[str]:
    """Dotted keys whose values differ between a stored run description and this one (free keys excluded).

    A training option the stored run does not have (added to the framework after the run started) is no difference
    while this run sets it to its default, the behaviour that run trained with."""
    a, b = _flat(saved), _flat(current)
    defaults = _flat(default_conf)

    def differs(k: str) -> bool:
        if k not in a and k in defaults and b.get(k) == defaults[k]:
            return False
        return a.get(k) != b.get(k) and not k.endswith(RESUME_FREE)

    return sorted(k for k in set(a) | set(b) if differs(k))


def _adam(params, oc: dict) -> torch.optim.Optimizer:
    return torch.optim.Adam(params, lr=float(oc["lr"]), weight_decay=float(oc["weight_decay"]))


def _sgd(params, oc: dict) -> torch.optim.Optimizer:
    return torch.optim.SGD(
        params, lr=float(oc["lr"]), momentum=float(oc["momentum"]), weight_decay=float(oc["weight_decay"])
    )


#: ``optim.name`` -> ``build(trainable parameters, optim conf)``; a new optimiser is one entry here and one
#: ``conf/optim/<name>.yaml``.
OPTIMIZERS = {"adam": _adam, "sgd": _sgd}


def build_optimizer(params, oc: dict) -> torch.optim.Optimizer:
    """The optimiser ``oc["name"]`` of :data:`OPTIMIZERS` over ``params``."""
    if oc["name"] not in OPTIMIZERS:
        raise ColonMapperError(f"optim.name='{oc['name']}': expected {' or '.join(OPTIMIZERS)}")
    return OPTIMIZERS[oc["name"]](params, oc)


def dist_backend() -> str:
    """NCCL between GPUs, gloo between CPUs."""
    return "nccl" if torch.cuda.is_available() else "gloo"


def _device(device: str) -> tuple[int, int, torch.device]:
    """(rank, world size, device): torchrun's process group when launched by it, else one process."""
    rank, world, local_rank = _dist_info()
    if world <= 1:
        return rank, world, resolve_device(device)
    import torch.distributed as dist  # only under torchrun

    backend = dist_backend()
    if not dist.is_initialized():
        dist.init_process_group(backend)
    dev = torch.device(f"cuda:{local_rank}") if backend == "nccl" else torch.device("cpu")
    if backend == "nccl":
        torch.cuda.set_device(dev)
    return rank, world, dev


def _resumable(last: Path, out: Path, resume: bool | str, run_desc: dict) -> dict | None:
    """The payload of ``last.pt`` to continue, or None for a new run; a changed run is refused (one line),
    before any work."""
    if last.is_file() and not resume:
        raise ColonMapperError(f"{last}: a run exists here; resume=true continues it, or choose another out=")
    if not (resume and last.is_file()):
        return None
    payload = read_checkpoint(last)
    saved = payload.get("extra", {}).get("training", {}).get("run")
    diff = run_differences(saved, run_desc) if saved is not None else []
    if diff and resume != "force":
        raise ColonMapperError(
            f"{last}: this run was started with other settings ({', '.join(diff[:6])}"
            f"{' ...' if len(diff) > 6 else ''}); use another out=, or resume=force"
        )
    if diff:
        logger.warning("resuming %s with changed settings: %s", out, ", ".join(diff))
    return payload


def _log_freezing(model_conf: dict) -> None:
    frozen = effective_freeze(model_conf)
    if frozen != "none":
        logger.info("frozen up to %s: it holds pretrained weights (%s)", frozen, model_conf.get("pretrained"))
    elif model_settings(model_conf)["freeze"] not in ("none", None):
        logger.info(
            "nothing frozen: freeze=%s applies to pretrained weights and pretrained=none", model_conf.get("freeze")
        )


@dataclass
class _Progress:
    """What ``last.pt`` carries between epochs (and, in ``partial``, inside one)."""

    epoch: int = 0  # the next epoch to run
    best_map: float = -math.inf
    bad_epochs: int = 0
    history: list = field(default_factory=list)
    optimizer: dict | None = None
    partial: dict | None = None

    @classmethod
    def from_payload(cls, payload: dict | None, out: Path) -> _Progress:
        if payload is None:
            return cls()
        st = payload["extra"]["training"]
        prog = cls(st["epoch"] + 1, st["best_map"], st["bad_epochs"], st["history"], st["optimizer"], st.get("partial"))
        if prog.partial is not None:
            prog.epoch = int(prog.partial["epoch"])
            logger.info(
                "resuming %s in epoch %d after %d of its mining rounds (best val mAP %.4f)",
                out, prog.epoch, prog.partial["next_chunk"], prog.best_map,
            )  # fmt: skip
        else:
            logger.info("resuming %s at epoch %d (best val mAP %.4f)", out, prog.epoch, prog.best_map)
        return prog

    def extra(self, optimizer: torch.optim.Optimizer, run_desc: dict, epoch: int, partial: dict | None) -> dict:
        training = {
            "epoch": epoch,
            "best_map": self.best_map,
            "bad_epochs": self.bad_epochs,
            "history": self.history,
            "optimizer": optimizer.state_dict(),
            "run": run_desc,
        }
        return {"training": training if partial is None else {**training, "partial": partial}}


@dataclass
class _EpochStats:
    """One epoch's running record (saved in a mid-epoch checkpoint, so a resumed epoch continues it)."""

    losses: list = field(default_factory=list)
    nonzero: list = field(default_factory=list)
    pos_sims: list = field(default_factory=list)
    neg_sims: list = field(default_factory=list)
    t_mine: float = 0.0
    t_train: float = 0.0
    n_steps: int = 0


class _Training:
    """One training run's set-up, epochs, validation and checkpoints (:func:`train` calls them in order)."""

    def __init__(
        self, model_conf, covis_files, out, conf, val_benchmark, device, resume, monitor, cross_covis, validators
    ):
        conf = merge_conf(default_conf, conf)
        self.validators = dict(validators or {})
        self.conf, self.model_conf = conf, model_conf
        self.mc, self.oc, self.tc = conf["mining"], conf["optim"], conf["train"]
        self.aug = augment_conf(conf["augment"])
        self.covis_files, self.val_benchmark = covis_files, val_benchmark
        self.rank, self.world, self.dev = _device(device)
        self.distributed, self.cuda = self.world > 1, self.dev.type == "cuda"
        self.amp = self.cuda and bool(self.tc["amp"])
        self.cpu_dtype = cpu_train_dtype(str(self.tc["cpu_autocast"]), model_conf, self.dev)
        if self.distributed and self.rank == 0:
            logger.info("DDP: world size %d, %s backend, rank 0 on %s", self.world, dist_backend(), self.dev)
        self.out = prepare_output_dir(out)
        if self.rank == 0:
            self.out.mkdir(parents=True, exist_ok=True)
        self.last = self.out / "last.pt"
        self.run_desc = _plain_run(
            {
                "model": dict(model_conf),
                "covis": [str(c) for c in covis_files],
                "cross_covis": [str(c) for c in cross_covis or []],
                **conf,
                "val_benchmark": str(val_benchmark) if val_benchmark else None,
            }
        )
        payload = _resumable(self.last, self.out, resume, self.run_desc)
        mc, tc = self.mc, self.tc
        self.index = restrict_positives(
            build_index(covis_files, int(mc["min_shared_points"]), int(mc["gt_min_overlap"]), list(cross_covis or [])),
            str(mc["positive_source"]),
        )
        share = mc.get("labelled_share")  # absent from runs saved before the option
        self.labelled_share = None if share is None else float(share)
        if self.labelled_share is not None:  # its errors (no labelled positive) before any work
            sample_queries(self.index, 1, np.random.default_rng(0), self.labelled_share)
        self.seed = int(tc["seed"])
        torch.manual_seed(self.seed)
        self.model = DescriptorNet(dict(model_conf)).to(self.dev)
        # channels-last steps are faster on a CPU for every shipped backbone (benchmarks/precision.py)
        self.channels_last = self.dev.type == "cpu" and str(tc["cpu_layout"]) == "channels_last"
        if self.channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)
        _log_freezing(model_conf)
        if self.cpu_dtype is not None and self.rank == 0:
            logger.info(
                "training steps autocast to bfloat16 on this CPU (train.cpu_autocast=%s)", self.tc["cpu_autocast"]
            )
        self.bank = ImageBank(self.index, self.model.input_size, float(tc["bank_max_gib"]) * 2**30)
        self.progress = _Progress.from_payload(payload, self.out)
        if payload is not None:
            self.model.load_state_dict(payload["state_dict"])
        elif model_conf.get("aggregation") == "netvlad":
            self._init_netvlad()
        self._optimisation(payload is not None)
        self._validation(monitor)
        self.fp16 = mc["fp16_bank"] is True or (
            mc["fp16_bank"] == "auto" and self.model.dim * len(self.index) * 4 > 2 * 1024**3
        )
        self.margin, self.bs, self.k = float(tc["margin"]), int(tc["batch_size"]), int(mc["num_negatives"])
        self.loss_fn = tuple_loss(tc)
        self.checkpoint_every = int(tc["checkpoint_every"] or 0)
        q_epoch, chunk = int(mc["queries_per_epoch"]), int(mc["remine_every"])
        steps_per_epoch = sum(math.ceil(min(chunk, q_epoch - c0) / self.bs) for c0 in range(0, q_epoch, chunk))
        self.total_steps = steps_per_epoch * int(tc["epochs"])

    def _init_netvlad(self) -> None:
        rng0 = np.random.default_rng([self.seed, 99])
        reg = self.index.registered
        pick = rng0.choice(np.flatnonzero(reg), min(int(self.tc["netvlad_init_images"]), int(reg.sum())), replace=False)
        init_netvlad(self.model, self.bank.get(pick).float() / 255.0, seed=self.seed)

    def _optimisation(self, resumed: bool) -> None:
        """Optimiser, step count, the DDP wrapper, the AMP scaler and the TensorBoard writer."""
        prog = self.progress
        self.optimizer = build_optimizer([p for p in self.model.parameters() if p.requires_grad], self.oc)
        if prog.optimizer is not None:
            self.optimizer.load_state_dict(prog.optimizer)
        partial = prog.partial
        self.step = sum(h.get("steps", 0) for h in prog.history) + (int(partial["n_steps"]) if partial else 0)
        self.net = self.model
        if self.distributed:
            ids = [self.dev.index] if self.cuda else None
            self.net = torch.nn.parallel.DistributedDataParallel(self.model, device_ids=ids)
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp)
        if partial is not None and partial.get("scaler"):
            self.scaler.load_state_dict(partial["scaler"])
        self.writer = None
        if self.rank == 0:
            # purge_step: the steps a killed run logged after its last checkpoint are dropped, not shown twice
            self.writer = SummaryWriter(str(self.out / "tb"), purge_step=self.step + 1 if resumed else None)

    def _validation(self, monitor: dict[str, str] | None) -> None:
        self.val = load_benchmark(self.val_benchmark) if self.val_benchmark else None
        shared = shared_frames(self.val, self.index) if self.val is not None else 0
        if shared:
            logger.warning(
                "validation benchmark %s shares %d images with the training data: best.pt will be chosen "
                "by how well the model remembers them; validate on held-out sequences",
                self.val_benchmark,
                shared,
            )
        if self.val is None:
            logger.warning(
                "no validation benchmark (data.val_benchmark=...): best.pt is the epoch of lowest training loss and "
                "nothing stops early on mAP; validate on frames the model never trains on (another exploration)"
            )
        self.monitors = {name: load_benchmark(path) for name, path in (monitor or {}).items()}
        self.val_cache = FrameCache(None)

    def describe(self, indices: np.ndarray) -> np.ndarray:
        return describe_bank(self.model, self.bank, indices, int(self.tc["describe_batch"]), self.amp)

    def run(self) -> None:
        validated = self.val is not None or bool(self.validators)
        if validated and bool(self.tc["validate_start"]) and not self.progress.history:
            self.validate_start()
        for epoch in range(self.progress.epoch, int(self.tc["epochs"])):
            if self.progress.bad_epochs >= int(self.tc["patience"]):
                break
            self.epoch(epoch)
            if self.distributed:
                torch.distributed.barrier()
        if self.writer is not None:
            self.writer.close()

    def epoch(self, epoch: int) -> None:
        """Mine and train over the epoch's queries, one mining round at a time, then validate and save."""
        mc = self.mc
        rng = np.random.default_rng([self.seed, epoch])
        torch.manual_seed(self.seed * 100_003 + epoch)
        t_epoch = time.time()
        queries = sample_queries(self.index, int(mc["queries_per_epoch"]), rng, self.labelled_share)
        stats, first_chunk = _EpochStats(), 0
        partial = self.progress.partial
        if partial is not None and int(partial["epoch"]) == epoch:  # continue inside the epoch, exactly
            first_chunk = int(partial["next_chunk"])
            stats = _EpochStats(
                list(partial["losses"]),
                list(partial["nonzero"]),
                [np.asarray(v, np.float32) for v in partial["pos_sims"]],
                [np.asarray(v, np.float32) for v in partial["neg_sims"]],
                float(partial["t_mine"]),
                float(partial["t_train"]),
                int(partial["n_steps"]),
            )
            rng.bit_generator.state = json.loads(partial["rng"])
            torch.set_rng_state(partial["torch_rng"])
            self.progress.partial = None
        bar = progress(total=len(queries), desc=f"epoch {epoch}", disable=None if self.rank == 0 else True)
        starts = list(range(0, len(queries), int(mc["remine_every"])))
        bar.update(min(len(queries), first_chunk * int(mc["remine_every"])))
        mined = None
        for ci in range(first_chunk, len(starts)):
            mined = self.mining_round(queries[starts[ci] : starts[ci] + int(mc["remine_every"])], rng, stats, bar)
            every = self.checkpoint_every
            if every and (ci + 1) % every == 0 and ci + 1 < len(starts) and self.rank == 0:
                self.save_partial(epoch, ci + 1, stats, rng)
        bar.close()
        rec = self.validate(epoch, stats, t_epoch)
        if self.rank == 0:
            self.save_epoch(epoch, rec, mined)

    def mining_round(self, queries: np.ndarray, rng: np.random.Generator, stats: _EpochStats, bar) -> MinedTriplets:
        """Re-mine positives and hard negatives for these queries with the current weights, then train on them."""
        mc, oc, tc = self.mc, self.oc, self.tc
        bs, k, dev = self.bs, self.k, self.dev
        t0 = time.time()
        mined = mine(
            self.index,
            queries,
            self.describe,
            rng,
            mc["positive"],
            int(mc["pos_pool"]),
            int(mc["neg_pool"]),
            k,
            mc["negatives"]["source"],
            self.fp16,
        )
        stats.t_mine += time.time() - t0
        stats.pos_sims.append(mined.pos_sim)
        stats.neg_sims.append(mined.hardest_neg_sim)
        order = rng.permutation(len(mined.queries))
        t0 = time.time()
        self.net.train()
        for b0 in range(0, len(order), bs):
            sel = order[b0 : b0 + bs]
            sel = sel[self.rank :: self.world] if self.distributed else sel
            if len(sel) == 0:
                continue
            ids = np.concatenate([mined.queries[sel, None], mined.positives[sel, None], mined.negatives[sel]], 1)
            x = self.bank.get(ids).to(dev, non_blocking=True).float().div_(255)
            x = augment(x, self.aug)
            for g in self.optimizer.param_groups:
                g["lr"] = float(oc["lr"]) * lr_factor(
                    self.step, self.total_steps, oc["schedule"], int(oc["warmup_steps"]), float(oc["min_lr_ratio"])
                )
            if self.channels_last:
                x = x.contiguous(memory_format=torch.channels_last)
            with torch.autocast(self.dev.type, dtype=self.cpu_dtype, enabled=self.amp or self.cpu_dtype is not None):
                d = self.net(x).float().view(len(sel), 2 + k, -1)  # the loss in float32
            q, p, n = d[:, :1], d[:, 1:2], d[:, 2:]
            per = F.relu(self.margin + (q - p).norm(dim=-1) - (q - n).norm(dim=-1))  # (B, k)
            loss = (
                per.mean()
                if self.loss_fn is None
                else self.loss_fn(d.flatten(0, 1), None, tuple_pairs(len(sel), k, dev))
            )
            self.optimizer.zero_grad(set_to_none=True)
            self.scaler.scale(loss).backward()
            self.scaler.step(self.optimizer)
            self.scaler.update()
            stats.losses.append(float(loss.detach()))
            stats.nonzero.append(float((per > 0).float().mean()))
            stats.n_steps += 1
            self.step += 1
            if self.writer is not None and self.step % int(tc["log_every"]) == 0:
                self.writer.add_scalar("train/loss", stats.losses[-1], self.step)
                self.writer.add_scalar("train/lr", self.optimizer.param_groups[0]["lr"], self.step)
            bar.update(len(order[b0 : b0 + bs]))
        bar.update(len(queries) - len(mined.queries))  # queries mining left out (too few admissible negatives)
        stats.t_train += time.time() - t0
        return mined

    def save_partial(self, epoch: int, next_chunk: int, stats: _EpochStats, rng: np.random.Generator) -> None:
        """A resumable point inside the epoch: a kill costs at most ``checkpoint_every`` mining rounds."""
        state = {
            "epoch": epoch,
            "next_chunk": next_chunk,
            "n_steps": stats.n_steps,
            "losses": stats.losses,
            "nonzero": stats.nonzero,
            "pos_sims": [v.tolist() for v in stats.pos_sims],
            "neg_sims": [v.tolist() for v in stats.neg_sims],
            "t_mine": stats.t_mine,
            "t_train": stats.t_train,
            "rng": json.dumps(rng.bit_generator.state),
            "torch_rng": torch.get_rng_state(),
            "scaler": self.scaler.state_dict() if self.scaler.is_enabled() else None,
        }
        extra = self.progress.extra(self.optimizer, self.run_desc, epoch - 1, state)
        save_checkpoint(self.model, self.last, provenance={"epoch": epoch, "mid_epoch": True}, extra=extra)
        write_json_atomic(self.out / "state.json", {"epoch": epoch, "next_chunk": next_chunk, "step": self.step})

    def validate(self, epoch: int, stats: _EpochStats, t_epoch: float) -> dict:
        """Validation mAP (the loss where there is no benchmark), the monitors, early stopping; the epoch record."""
        prog = self.progress
        val_res, monitored, scores = self.evaluate_held_out()
        # what chooses best.pt: validation (mAP and the validators' scores), or without any the training loss
        val_map = val_res["mAP"] if val_res else None
        selection, chosen_by = self.selection(val_res, scores)
        score = selection if selection is not None else -float(np.mean(stats.losses))
        self.improved = score > prog.best_map
        if self.improved:
            prog.best_map, prog.bad_epochs = score, 0
        else:
            prog.bad_epochs += 1
        rec = {
            "epoch": epoch,
            "loss": float(np.mean(stats.losses)),
            "nonzero_triplets": float(np.mean(stats.nonzero)),
            "pos_sim": float(np.mean(np.concatenate(stats.pos_sims))),
            "hardest_neg_sim": float(np.mean(np.concatenate(stats.neg_sims))),
            "val": val_res,
            "val_map": val_map,
            "validation_scores": scores,
            "selection_score": selection,
            "chosen_by": chosen_by,
            "seconds": time.time() - t_epoch,
            "mining_seconds": stats.t_mine,
            "train_seconds": stats.t_train,
            "steps": stats.n_steps,
            "lr": self.optimizer.param_groups[0]["lr"],
            "step_precision": "bfloat16" if self.cpu_dtype is not None else ("float16" if self.amp else "float32"),
            "step_layout": "channels_last" if self.channels_last else "contiguous",
            "monitor": {name: {m: r[m] for m in ("mAP", "R@1")} for name, r in monitored.items()},
        }
        prog.history.append(rec)
        logger.info(
            "epoch %d: loss %.4f, val mAP %s%s, %.0f s (mining %.0f s)",
            epoch,
            rec["loss"],
            f"{val_map:.4f}" if val_res else "n/a",
            "".join(f", {name} {v:.4f}" for name, v in scores.items()),
            rec["seconds"],
            stats.t_mine,
        )
        return rec

    def selection(self, val_res: dict | None, scores: dict[str, float]) -> tuple[float | None, str]:
        """The number that chooses ``best.pt`` and what it is: the validation mAP, averaged with each validator's
        score (``train(data={"validators": ...})``, e.g. a localization PR area on a validation map) where there are any."""
        parts = ([val_res["mAP"]] if val_res else []) + list(scores.values())
        names = (["validation mAP"] if val_res else []) + [f"validation {name}" for name in scores]
        if not parts:
            return None, "training loss"
        return float(np.mean(parts)), (" and ".join(names) if len(names) < 3 else ", ".join(names))

    def validate_start(self) -> None:
        """The start's validation mAP as epoch -1, and the start as ``best.pt``: an epoch replaces it only by beating
        it, so training never returns a model worse than its start on its own validation."""
        t0 = time.time()
        val_res, monitored, scores = self.evaluate_held_out()
        selection, chosen_by = self.selection(val_res, scores)
        self.progress.best_map = selection
        rec = {
            "epoch": -1,
            "loss": None,
            "val": val_res,
            "val_map": val_res["mAP"] if val_res else None,
            "validation_scores": scores,
            "selection_score": selection,
            "chosen_by": chosen_by,
            "seconds": time.time() - t0,
            "mining_seconds": 0.0,
            "train_seconds": 0.0,
            "steps": 0,
            "monitor": {name: {m: r[m] for m in ("mAP", "R@1")} for name, r in monitored.items()},
        }
        self.progress.history.append(rec)
        logger.info("start (epoch -1): %s %.4f, %.0f s", chosen_by, selection, rec["seconds"])
        if self.rank == 0:
            save_checkpoint(self.model, self.out / "best.pt", provenance={**self.provenance(-1, rec), "start": True})
            write_json_atomic(self.out / "history.json", self.progress.history)
            if self.writer is not None and val_res:
                self.writer.add_scalar("val/mAP", val_res["mAP"], -1)

    def evaluate_held_out(self) -> tuple[dict | None, dict, dict[str, float]]:
        """The validation benchmark's result (None without one), each monitor's and each validator's score, of the
        model as it is now."""
        self.model.eval()
        describe = model_describer(self.model, self.val_cache)
        val_res = evaluate_benchmark(self.val, describe, "cpu") if self.val is not None else None
        monitored = {name: evaluate_benchmark(b, describe, "cpu") for name, b in self.monitors.items()}
        scores = {name: float(validate(describe)) for name, validate in self.validators.items()}
        return val_res, monitored, scores

    def provenance(self, epoch: int, rec: dict) -> dict:
        """What a checkpoint of this run records about where its weights come from."""
        return {
            "covis": [str(c) for c in self.covis_files],
            "epoch": epoch,
            "val_map": rec["val_map"],
            "chosen_by": rec["chosen_by"],
            "val_benchmark": str(self.val_benchmark) if self.val_benchmark else None,
            "mining": self.mc,
            "loss": self.tc["loss"],
        }

    def save_epoch(self, epoch: int, rec: dict, mined: MinedTriplets) -> None:
        """best.pt when validation improved, last.pt, history.json, state.json and the epoch's TensorBoard."""
        prov = self.provenance(epoch, rec)
        if self.improved:
            save_checkpoint(self.model, self.out / "best.pt", provenance=prov)
        extra = self.progress.extra(self.optimizer, self.run_desc, epoch, None)
        save_checkpoint(self.model, self.last, provenance=prov, extra=extra)
        write_json_atomic(self.out / "history.json", self.progress.history)
        write_json_atomic(self.out / "state.json", {"epoch": epoch + 1, "next_chunk": 0, "step": self.step})
        _log_epoch(self.writer, rec, epoch, self.bank, mined, self.tc)

    def calibrate(self) -> None:
        if self.rank != 0 or not (self.out / "best.pt").is_file():
            return
        try:
            fit_thresholds(
                self.out / "best.pt",
                self.covis_files,
                conf=None,
                out_dir=self.out,
                device=str(self.dev),
                overwrite=True,
            )
        except ColonMapperError as e:  # the training itself succeeded: keep best.pt, say what it lacks
            logger.warning(
                "%s not calibrated (%s): map and localize will use the paper's thresholds", self.out / "best.pt", e
            )


def train(
    model_conf: dict,
    covis_files: list[str],
    out: str | Path,
    *,
    conf: dict | None = None,
    data: dict | None = None,
    device: str = "auto",
    resume: bool | str = True,
    calibrate: bool = True,
) -> dict:
    """Train a descriptor; writes ``out/best.pt``, ``out/last.pt``, ``out/history.json`` and TensorBoard events.

    ``data``: the training data besides ``covis_files``, conf/train.yaml's ``data`` keys. ``val_benchmark``
    chooses ``best.pt`` and stops early; it should hold frames the model never trains on (a warning says when it
    shares frames with the training data). ``monitor``: name -> benchmark file, evaluated after every epoch into
    the history (learning curves on held-out data), never used to choose. ``cross_covis``: pairs across two
    training sequences (e.g. two explorations of one patient).
    ``resume``: continue ``out/last.pt`` when it exists, refusing a run whose model, data or settings differ
    (the keys are named); ``"force"`` continues anyway with a warning; ``False`` refuses an existing run.
    ``calibrate``: fit the mapping and localization thresholds of ``best.pt`` on the training data at the end
    (:func:`colonmapper.train.calibrate.calibrate`; ``calibration.json``, ``calibration.png``).
    ``data["validators"]``: name -> a function of ``describe(sequence, frames) -> descriptors`` (the model as it is now)
    returning a score in [0, 1], higher better: a stage above training (the demo's localization of a validation
    map) measures what retrieval mAP does not, and ``best.pt`` is chosen by the mean of the validation mAP and
    these scores, the start included.
    """
    data = dict(data or {})
    unknown = sorted(set(data) - {"covis", "val_benchmark", "monitor", "cross_covis", "validators"})
    if unknown:
        raise ColonMapperError(
            f"data.{unknown[0]}: unknown key (expected val_benchmark, monitor, cross_covis or validators)"
        )
    validators: Mapping[str, Callable] = data.get("validators") or {}
    run = _Training(model_conf, covis_files, out, conf, data.get("val_benchmark"), device, resume, data.get("monitor"),
                    data.get("cross_covis"), validators)  # fmt: skip
    run.run()
    if calibrate:
        run.calibrate()
    prog = run.progress
    best_epoch = best_epoch_of(prog.history)
    best_rec = next((h for h in prog.history if h["epoch"] == best_epoch), None) if best_epoch is not None else None
    chosen_by = best_rec["chosen_by"] if best_rec else "training loss"
    best = best_rec["val_map"] if best_rec else None  # without validation there is no mAP to report
    if best_epoch == -1:
        logger.warning("no epoch beat the start on validation (%s %.4f): best.pt is the start", chosen_by,
                       best_rec["selection_score"] if best_rec.get("selection_score") is not None else best)  # fmt: skip
    return {"best_val_map": best, "chosen_by": chosen_by, "epochs": trained_epochs(prog.history),
            "best_epoch": best_epoch, "start_kept": best_epoch == -1, "history": prog.history,
            "best_validation_scores": (best_rec or {}).get("validation_scores") or {}}  # fmt: skip


def trained_epochs(history: list[dict]) -> int:
    """The epochs a history holds, not counting the start's validation (epoch -1)."""
    return sum(h["epoch"] >= 0 for h in history)


def best_epoch_of(history: list[dict]) -> int | None:
    """The epoch ``best.pt`` holds (-1: the start, validated before training), or None without validation: the first
    epoch of highest selection score (validation mAP, with the validators' scores where there were any), as training
    keeps it (a later epoch replaces it only by beating it)."""

    def score(h: dict) -> float | None:
        return h.get("selection_score", h.get("val_map"))  # histories from before the validators: mAP chose

    scored = [h for h in history if score(h) is not None]
    if not scored:
        return None
    return max(scored, key=lambda h: (score(h), -h["epoch"]))["epoch"]


#: backbones whose training steps autocast to bfloat16 under train.cpu_autocast=auto: the ResNets train 1.7x faster
#: for it on a CPU with bfloat16 instructions, EfficientNet-Lite2 slower than channels-last alone (training_speed.py)
BF16_TRAIN_ARCHS = ("resnet18", "resnet34", "resnet50", "resnet101")


def cpu_train_dtype(setting: str, model_conf: dict, device: torch.device):
    """The dtype CPU training steps autocast to (None: float32): ``train.cpu_autocast`` = auto (bfloat16 for the
    backbones measured faster with it, where the processor has it), float32 or bfloat16."""
    if device.type != "cpu" or setting == "float32":
        return None
    if setting == "bfloat16":
        return torch.bfloat16
    if setting != "auto":
        raise ColonMapperError(f"train.cpu_autocast={setting!r}: expected auto, float32 or bfloat16")
    arch = str(model_conf.get("arch", ""))
    return torch.bfloat16 if arch in BF16_TRAIN_ARCHS and cpu_has_bf16() else None


def _plain_run(d: dict) -> dict:
    """The run description as JSON-like plain values (what a checkpoint stores and compares)."""
    return json.loads(json.dumps(d, default=str))


def _log_epoch(writer, rec: dict, epoch: int, bank: ImageBank, mined, tc: dict) -> None:
    writer.add_scalar("train/epoch_loss", rec["loss"], epoch)
    writer.add_scalar("mining/positive_similarity", rec["pos_sim"], epoch)
    writer.add_scalar("mining/hardest_negative_similarity", rec["hardest_neg_sim"], epoch)
    writer.add_scalar("mining/nonzero_triplet_fraction", rec["nonzero_triplets"], epoch)
    if rec["val"]:
        for key in ("mAP", "R@1", "R@5", "R@10"):
            writer.add_scalar(f"val/{key}", rec["val"][key], epoch)
    for name, res in rec.get("monitor", {}).items():
        writer.add_scalar(f"monitor/{name}/mAP", res["mAP"], epoch)
    n = min(int(tc["tb_triplets"]), len(mined.queries))
    if n:
        ids = np.stack([mined.queries[:n], mined.positives[:n], mined.negatives[:n, 0]], 1)
        writer.add_images("triplets/query_positive_hardest_negative", bank.get(ids).float() / 255.0, epoch)
    writer.flush()
