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
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from colonmapper.errors import ColonMapperError
from colonmapper.utils import merge_conf, prepare_output_dir, progress, resolve_device, write_json_atomic

from .augment import augment, augment_conf
from .augment import default_conf as augment_default
from .calibrate import calibrate as fit_thresholds

logger = logging.getLogger(__name__)

default_conf = {
    "mining": {
        "positive": "hard",
        "pos_pool": 10,
        "neg_pool": 5000,
        "num_negatives": 10,
        "negatives": {"source": "same"},
        "queries_per_epoch": 5000,
        "remine_every": 1000,
        "fp16_bank": "auto",
        "min_shared_points": 1,
        "gt_min_overlap": 30,
    },
    "optim": {
        "name": "adam",
        "lr": 1e-5,
        "weight_decay": 0.0,
        "momentum": 0.9,
        "schedule": "constant",
        "warmup_steps": 0,
        "min_lr_ratio": 0.01,
    },
    "augment": dict(augment_default),
    "train": {
        "batch_size": 4,
        "margin": 0.1,
        "epochs": 30,
        "patience": 5,
        "amp": True,
        "seed": 0,
        "describe_batch": 64,
        "tb_triplets": 4,
        "checkpoint_every": 1,
        "bank_max_gib": 8.0,
        "netvlad_init_images": 200,
        "log_every": 10,
    },
}


class ImageBank:
    """Training images decoded on first use at the model's input size, kept as uint8 CHW tensors.

    Bounded: past ``max_bytes`` the least recently used images are dropped and decoded again when needed (the
    same pixels, so training does not change; a 10^5-frame video at 256x320 would need 24 GiB).
    """

    def __init__(self, index, size: tuple[int, int], max_bytes: float = 8 * 2**30):
        from colonmapper.data import open_sequence

        self.index, self.size, self.max_bytes = index, size, float(max_bytes)
        self.sequences = [open_sequence(s) for s in index.sequences]
        self.cache: OrderedDict[int, torch.Tensor] = OrderedDict()
        self.bytes = 0

    def get(self, idx: np.ndarray) -> torch.Tensor:
        import cv2

        out = []
        for i in np.asarray(idx).ravel():
            i = int(i)
            t = self.cache.get(i)
            if t is None:
                img = self.sequences[self.index.seq[i]].read(int(self.index.frame[i]))
                if img.shape[:2] != tuple(self.size):
                    img = cv2.resize(img, (self.size[1], self.size[0]), interpolation=cv2.INTER_AREA)
                t = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)
                self.cache[i] = t
                self.bytes += t.numel()
                while self.bytes > self.max_bytes and len(self.cache) > 1:
                    _, old = self.cache.popitem(last=False)
                    self.bytes -= old.numel()
            else:
                self.cache.move_to_end(i)
            out.append(t)
        return torch.stack(out)


def describe_bank(
    model: torch.nn.Module,
    bank: ImageBank,
    indices: np.ndarray,
    batch_size: int = 64,
    device: torch.device | str = "cpu",
    amp: bool = False,
) -> np.ndarray:
    """Descriptors of bank images in large batches: the mining refresh pass (one row per index)."""
    model.eval()
    outs = []
    with torch.inference_mode(), torch.autocast("cuda", enabled=amp):
        for i in range(0, len(indices), batch_size):
            x = bank.get(indices[i : i + batch_size]).to(device, non_blocking=True).float().div_(255)
            outs.append(model(x).float().cpu().numpy())
    return np.concatenate(outs) if outs else np.zeros((0, model.dim), np.float32)


def _dist_info() -> tuple[int, int, int]:
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)), int(os.environ.get("LOCAL_RANK", 0))


def lr_factor(
    step: int, total_steps: int, schedule: str = "constant", warmup_steps: int = 0, min_lr_ratio: float = 0.01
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
    """Dotted keys whose values differ between a stored run description and this one (free keys excluded)."""
    a, b = _flat(saved), _flat(current)
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k) and not k.endswith(RESUME_FREE))


def train(
    model_conf: dict,
    covis_files: list[str],
    out: str | Path,
    conf: dict | None = None,
    val_benchmark: str | None = None,
    device: str = "auto",
    resume: bool | str = True,
    monitor: dict[str, str] | None = None,
    cross_covis: list[str] | None = None,
    calibrate: bool = True,
) -> dict:
    """Train a descriptor; writes ``out/best.pt``, ``out/last.pt``, ``out/history.json`` and TensorBoard events.

    ``val_benchmark`` chooses ``best.pt`` and stops early; it should hold frames the model never trains on
    (a warning says when it shares frames with the training data). ``monitor``: name -> benchmark file,
    evaluated after every epoch into the history (learning curves on held-out data), never used to choose.
    ``cross_covis``: pairs across two training sequences (e.g. two explorations of one patient).
    ``resume``: continue ``out/last.pt`` when it exists, refusing a run whose model, data or settings differ
    (the keys are named); ``"force"`` continues anyway with a warning; ``False`` refuses an existing run.
    ``calibrate``: fit the mapping and localization thresholds of ``best.pt`` on the training data at the end
    (:func:`colonmapper.train.calibrate.calibrate`; ``calibration.json``, ``calibration.png``).
    """
    from colonmapper.evaluation.benchmark import load_benchmark
    from colonmapper.evaluation.retrieval import evaluate_benchmark
    from colonmapper.evaluation.run import ImageCache, model_describer
    from colonmapper.mining import build_index, mine, sample_queries
    from colonmapper.models import DescriptorNet, init_netvlad, read_checkpoint, save_checkpoint
    from colonmapper.models.networks import effective_freeze

    conf = merge_conf(default_conf, conf)
    mc, oc, tc = conf["mining"], conf["optim"], conf["train"]
    aug = augment_conf(conf["augment"])
    rank, world, local_rank = _dist_info()
    distributed = world > 1
    if distributed:
        import torch.distributed as dist

        backend = "nccl" if torch.cuda.is_available() else "gloo"
        if not dist.is_initialized():
            dist.init_process_group(backend)
        dev = torch.device(f"cuda:{local_rank}") if backend == "nccl" else torch.device("cpu")
        if backend == "nccl":
            torch.cuda.set_device(dev)
    else:
        dev = resolve_device(device)
    cuda = dev.type == "cuda"
    out = prepare_output_dir(out)
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)

    last = out / "last.pt"
    run_desc = _plain_run(
        {
            "model": dict(model_conf),
            "covis": [str(c) for c in covis_files],
            "cross_covis": [str(c) for c in cross_covis or []],
            **conf,
            "val_benchmark": str(val_benchmark) if val_benchmark else None,
        }
    )
    if last.is_file() and not resume:
        raise ColonMapperError(f"{last}: a run exists here; resume=true continues it, or choose another out=")
    payload = None
    if resume and last.is_file():  # checked before any work: a refused rerun prints one line and changes nothing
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
    index = build_index(
        covis_files, int(mc.get("min_shared_points", 1)), int(mc.get("gt_min_overlap", 30)), list(cross_covis or [])
    )
    seed = int(tc["seed"])
    torch.manual_seed(seed)
    model = DescriptorNet(dict(model_conf)).to(dev)
    frozen = effective_freeze(model_conf)
    if frozen != "none":
        logger.info("frozen up to %s: it holds pretrained weights (%s)", frozen, model_conf.get("pretrained"))
    elif model_conf.get("freeze", "none") not in ("none", None):
        logger.info(
            "nothing frozen: freeze=%s applies to pretrained weights and pretrained=none", model_conf.get("freeze")
        )
    bank = ImageBank(index, model.input_size, float(tc.get("bank_max_gib", 8.0)) * 2**30)
    start_epoch, best_map, bad_epochs, history = 0, -math.inf, 0, []
    opt_state = partial = None
    if payload is not None:
        model.load_state_dict(payload["state_dict"])
        st = payload["extra"]["training"]
        start_epoch, best_map, bad_epochs = st["epoch"] + 1, st["best_map"], st["bad_epochs"]
        history, opt_state, partial = st["history"], st["optimizer"], st.get("partial")
        if partial is not None:
            start_epoch = int(partial["epoch"])
            logger.info(
                "resuming %s in epoch %d after %d of its mining rounds (best val mAP %.4f)",
                out, start_epoch, partial["next_chunk"], best_map,
            )  # fmt: skip
        else:
            logger.info("resuming %s at epoch %d (best val mAP %.4f)", out, start_epoch, best_map)
    elif model_conf.get("aggregation") == "netvlad":
        rng0 = np.random.default_rng([seed, 99])
        pick = rng0.choice(
            np.flatnonzero(index.registered),
            min(int(tc["netvlad_init_images"]), int(index.registered.sum())),
            replace=False,
        )
        init_netvlad(model, bank.get(pick).float() / 255.0, seed=seed)

    params = [p for p in model.parameters() if p.requires_grad]
    if oc["name"] == "adam":
        optimizer = torch.optim.Adam(params, lr=float(oc["lr"]), weight_decay=float(oc["weight_decay"]))
    elif oc["name"] == "sgd":
        optimizer = torch.optim.SGD(
            params, lr=float(oc["lr"]), momentum=float(oc["momentum"]), weight_decay=float(oc["weight_decay"])
        )
    else:
        raise ColonMapperError(f"optim.name='{oc['name']}': expected adam or sgd")
    if opt_state is not None:
        optimizer.load_state_dict(opt_state)
    step = sum(h.get("steps", 0) for h in history) + (int(partial["n_steps"]) if partial else 0)
    net = model
    if distributed:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[dev.index] if cuda else None)
    scaler = torch.amp.GradScaler("cuda", enabled=cuda and bool(tc["amp"]))
    if partial is not None and partial.get("scaler"):
        scaler.load_state_dict(partial["scaler"])
    writer = None
    if rank == 0:
        from torch.utils.tensorboard import SummaryWriter

        # purge_step: the steps a killed run logged after its last checkpoint are dropped, not shown twice
        writer = SummaryWriter(str(out / "tb"), purge_step=step + 1 if payload is not None else None)
    val = load_benchmark(val_benchmark) if val_benchmark else None
    shared = shared_frames(val, index) if val is not None else 0
    if shared:
        logger.warning(
            "validation benchmark %s shares %d images with the training data: best.pt will be chosen "
            "by how well the model remembers them; validate on held-out sequences",
            val_benchmark,
            shared,
        )
    monitors = {name: load_benchmark(path) for name, path in (monitor or {}).items()}
    val_cache = ImageCache(None)
    fp16 = mc["fp16_bank"] is True or (mc["fp16_bank"] == "auto" and model.dim * len(index) * 4 > 2 * 1024**3)

    def describe(indices: np.ndarray) -> np.ndarray:
        return describe_bank(model, bank, indices, int(tc["describe_batch"]), dev, cuda and bool(tc["amp"]))

    margin, bs, k = float(tc["margin"]), int(tc["batch_size"]), int(mc["num_negatives"])
    every = int(tc.get("checkpoint_every", 0) or 0)
    q_epoch, chunk = int(mc["queries_per_epoch"]), int(mc["remine_every"])
    steps_per_epoch = sum(math.ceil(min(chunk, q_epoch - c0) / bs) for c0 in range(0, q_epoch, chunk))
    total_steps = steps_per_epoch * int(tc["epochs"])
    base_lr = float(oc["lr"])
    for epoch in range(start_epoch, int(tc["epochs"])):
        if bad_epochs >= int(tc["patience"]):
            break
        rng = np.random.default_rng([seed, epoch])
        torch.manual_seed(seed * 100_003 + epoch)
        t_epoch = time.time()
        queries = sample_queries(index, int(mc["queries_per_epoch"]), rng)
        losses, nonzero, pos_sims, neg_sims = [], [], [], []
        t_mine = t_train = 0.0
        n_steps = first_chunk = 0
        if partial is not None and int(partial["epoch"]) == epoch:  # continue inside the epoch, exactly
            first_chunk, n_steps = int(partial["next_chunk"]), int(partial["n_steps"])
            losses, nonzero = list(partial["losses"]), list(partial["nonzero"])
            pos_sims = [np.asarray(v, np.float32) for v in partial["pos_sims"]]
            neg_sims = [np.asarray(v, np.float32) for v in partial["neg_sims"]]
            t_mine, t_train = float(partial["t_mine"]), float(partial["t_train"])
            rng.bit_generator.state = json.loads(partial["rng"])
            torch.set_rng_state(partial["torch_rng"])
            partial = None
        bar = progress(total=len(queries), desc=f"epoch {epoch}", disable=None if rank == 0 else True)
        starts = list(range(0, len(queries), int(mc["remine_every"])))
        bar.update(min(len(queries), first_chunk * int(mc["remine_every"])))
        for ci in range(first_chunk, len(starts)):
            c0 = starts[ci]
            t0 = time.time()
            mined = mine(
                index,
                queries[c0 : c0 + int(mc["remine_every"])],
                describe,
                rng,
                mc["positive"],
                int(mc["pos_pool"]),
                int(mc["neg_pool"]),
                k,
                mc["negatives"]["source"],
                fp16,
            )
            t_mine += time.time() - t0
            pos_sims.append(mined.pos_sim)
            neg_sims.append(mined.hardest_neg_sim)
            order = rng.permutation(len(mined.queries))
            t0 = time.time()
            net.train()
            for b0 in range(0, len(order), bs):
                sel = order[b0 : b0 + bs]
                sel = sel[rank::world] if distributed else sel
                if len(sel) == 0:
                    continue
                ids = np.concatenate([mined.queries[sel, None], mined.positives[sel, None], mined.negatives[sel]], 1)
                x = bank.get(ids).to(dev, non_blocking=True).float().div_(255)
                x = augment(x, aug)
                for g in optimizer.param_groups:
                    g["lr"] = base_lr * lr_factor(
                        step, total_steps, oc["schedule"], int(oc["warmup_steps"]), float(oc["min_lr_ratio"])
                    )
                with torch.autocast("cuda", enabled=cuda and bool(tc["amp"])):
                    d = net(x).float().view(len(sel), 2 + k, -1)
                q, p, n = d[:, :1], d[:, 1:2], d[:, 2:]
                per = F.relu(margin + (q - p).norm(dim=-1) - (q - n).norm(dim=-1))  # (B, k)
                loss = per.mean()
                optimizer.zero_grad(set_to_none=True)
                scaler.scale(loss).backward()
                scaler.step(optimizer)
                scaler.update()
                losses.append(float(loss.detach()))
                nonzero.append(float((per > 0).float().mean()))
                n_steps += 1
                step += 1
                if writer is not None and step % int(tc["log_every"]) == 0:
                    writer.add_scalar("train/loss", losses[-1], step)
                    writer.add_scalar("train/lr", optimizer.param_groups[0]["lr"], step)
                bar.update(len(order[b0 : b0 + bs]))
            t_train += time.time() - t0
            if every and (ci + 1) % every == 0 and ci + 1 < len(starts) and rank == 0:
                # a resumable point inside the epoch: a kill costs at most `checkpoint_every` mining rounds
                state = {
                    "epoch": epoch,
                    "next_chunk": ci + 1,
                    "n_steps": n_steps,
                    "losses": losses,
                    "nonzero": nonzero,
                    "pos_sims": [v.tolist() for v in pos_sims],
                    "neg_sims": [v.tolist() for v in neg_sims],
                    "t_mine": t_mine,
                    "t_train": t_train,
                    "rng": json.dumps(rng.bit_generator.state),
                    "torch_rng": torch.get_rng_state(),
                    "scaler": scaler.state_dict() if scaler.is_enabled() else None,
                }
                extra = {
                    "training": {
                        "epoch": epoch - 1,
                        "best_map": best_map,
                        "bad_epochs": bad_epochs,
                        "history": history,
                        "optimizer": optimizer.state_dict(),
                        "run": run_desc,
                        "partial": state,
                    }
                }
                save_checkpoint(model, last, provenance={"epoch": epoch, "mid_epoch": True}, extra=extra)
                write_json_atomic(out / "state.json", {"epoch": epoch, "next_chunk": ci + 1, "step": step})
        bar.close()
        model.eval()
        val_res = evaluate_benchmark(val, model_describer(model, val_cache), "cpu") if val else None
        val_map = val_res["mAP"] if val_res else -float(np.mean(losses))
        monitored = {
            name: evaluate_benchmark(b, model_describer(model, val_cache), "cpu") for name, b in monitors.items()
        }
        improved = val_map > best_map
        if improved:
            best_map, bad_epochs = val_map, 0
        else:
            bad_epochs += 1
        rec = {
            "epoch": epoch,
            "loss": float(np.mean(losses)),
            "nonzero_triplets": float(np.mean(nonzero)),
            "pos_sim": float(np.mean(np.concatenate(pos_sims))),
            "hardest_neg_sim": float(np.mean(np.concatenate(neg_sims))),
            "val": val_res,
            "val_map": val_map,
            "seconds": time.time() - t_epoch,
            "mining_seconds": t_mine,
            "train_seconds": t_train,
            "steps": n_steps,
            "lr": optimizer.param_groups[0]["lr"],
            "monitor": {name: {m: r[m] for m in ("mAP", "R@1")} for name, r in monitored.items()},
        }
        history.append(rec)
        logger.info(
            "epoch %d: loss %.4f, val mAP %s, %.0f s (mining %.0f s)",
            epoch,
            rec["loss"],
            f"{val_map:.4f}" if val_res else "n/a",
            rec["seconds"],
            t_mine,
        )
        if rank == 0:
            prov = {
                "covis": [str(c) for c in covis_files],
                "epoch": epoch,
                "val_map": val_map,
                "val_benchmark": str(val_benchmark) if val_benchmark else None,
                "mining": mc,
            }
            extra = {
                "training": {
                    "epoch": epoch,
                    "best_map": best_map,
                    "bad_epochs": bad_epochs,
                    "history": history,
                    "optimizer": optimizer.state_dict(),
                    "run": run_desc,
                }
            }
            if improved:
                save_checkpoint(model, out / "best.pt", provenance=prov)
            save_checkpoint(model, last, provenance=prov, extra=extra)
            write_json_atomic(out / "history.json", history)
            write_json_atomic(out / "state.json", {"epoch": epoch + 1, "next_chunk": 0, "step": step})
            _log_epoch(writer, rec, epoch, bank, mined, tc)
        if distributed:
            torch.distributed.barrier()
    if writer is not None:
        writer.close()
    if calibrate and rank == 0 and (out / "best.pt").is_file():
        try:
            fit_thresholds(out / "best.pt", covis_files, None, out, str(dev), overwrite=True)
        except ColonMapperError as e:  # the training itself succeeded: keep best.pt, say what it lacks
            logger.warning(
                "%s not calibrated (%s): map and localize will use the paper's thresholds", out / "best.pt", e
            )
    return {"best_val_map": best_map, "epochs": len(history), "history": history}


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
