"""Batched descriptor extraction over sequences into a reusable per-sequence store."""

from __future__ import annotations

import copy
import logging
import weakref

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from colonmapper.conf import load_conf
from colonmapper.errors import ColonMapperError
from colonmapper.runtime import cpu_autocast_dtype, progress

from .inputs import resize_to_input
from .store import load_store, sequence_identity, store_fingerprint  # noqa: F401  (re-exported)

_BATCH_SIZE = load_conf("extract", "batch_size")

logger = logging.getLogger(__name__)


class FrameDataset(Dataset):
    """(frame_id, uint8 CHW tensor) for each selected frame; decoding and resizing run in loader workers."""

    def __init__(self, sequence, size: tuple[int, int] | None = None):
        self.sequence, self.size = sequence, size  # size = (H, W) to resize to while decoding

    def __len__(self) -> int:
        return len(self.sequence)

    def __getitem__(self, i: int):
        fid = int(self.sequence.frame_ids[i])
        img = resize_to_input(self.sequence.read(fid), self.size)
        return fid, torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)


def _finite(desc: np.ndarray, what: str) -> np.ndarray:
    if not np.isfinite(desc).all():
        bad = int((~np.isfinite(desc).all(1)).sum())
        raise ColonMapperError(
            f"{what}: the model gave {bad} of {len(desc)} descriptors with NaN or infinite values "
            f"(are the checkpoint's weights finite?)"
        )
    return desc


def describe_mode(model: torch.nn.Module, amp: bool = True) -> tuple[bool, torch.dtype | None]:
    """(channels_last, autocast dtype) describing runs at on the model's device: channels-last everywhere (faster on
    CUDA and on these CPUs for every shipped backbone, benchmarks/extraction_speed.py); float16 AMP on CUDA (``amp``),
    bfloat16 on a CPU as ``precision=`` says (:func:`colonmapper.runtime.cpu_autocast_dtype`)."""
    dev = next(model.parameters()).device
    if dev.type == "cuda":
        return True, torch.float16 if amp else None
    if dev.type == "cpu":
        return True, cpu_autocast_dtype()
    return False, None


def describe_precision(model: torch.nn.Module) -> str:
    """The precision a descriptor store records (descriptors of another precision are not reused)."""
    dtype = describe_mode(model)[1]
    return {None: "float32", torch.float16: "float16", torch.bfloat16: "bfloat16"}[dtype]


#: the folded copy of each model describing uses, with the versions of the weights it was folded from
_FOLDED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _fold_into(conv: torch.nn.Conv2d, bn: torch.nn.BatchNorm2d) -> None:
    """``bn`` (eval mode: its running statistics) folded into the weights and bias of ``conv``, which feeds it."""
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    bias = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
    conv.weight = torch.nn.Parameter((conv.weight * scale.view(-1, 1, 1, 1)).detach(), requires_grad=False)
    conv.bias = torch.nn.Parameter(((bias - bn.running_mean) * scale + bn.bias).detach(), requires_grad=False)


def _fold_children(module: torch.nn.Module) -> int:
    """Every plain BatchNorm2d registered right after the Conv2d it normalises, folded into it and replaced by an
    identity (subclasses such as timm's BatchNormAct2d carry an activation: they stay)."""
    folded = 0
    names = list(module._modules)
    for i, name in enumerate(names):
        child = module._modules[name]
        prev = module._modules[names[i - 1]] if i else None
        if type(child) is torch.nn.BatchNorm2d and isinstance(prev, torch.nn.Conv2d) and child.track_running_stats:
            _fold_into(prev, child)
            module._modules[name] = torch.nn.Identity()
            folded += 1
        elif child is not None:
            folded += _fold_children(child)
    return folded


def inference_model(model: torch.nn.Module) -> torch.nn.Module:
    """The model as describing runs it: each BatchNorm folded into the convolution before it (one pass over the
    activations fewer a layer; a few per cent on ResNet-18 here: benchmarks/precision.py, "describe path"),
    kept only when it gives the model's own descriptors on a probe batch (to 1e-4); the model itself when it is
    training (its BatchNorm uses batch statistics) or nothing folds. Cached until the weights change."""
    if model.training:
        return model
    key = tuple(t._version for t in (*model.parameters(), *model.buffers()))
    hit = _FOLDED.get(model)
    if hit is not None and hit[0] == key:
        return hit[1]
    folded = copy.deepcopy(model)
    result = model
    if _fold_children(folded):
        size = getattr(model, "input_size", None) or (64, 64)
        dev = next(model.parameters()).device
        probe = torch.rand(2, 3, *size, generator=torch.Generator().manual_seed(0)).to(dev)
        with torch.inference_mode():
            same = torch.allclose(model(probe).float(), folded(probe).float(), atol=1e-4, rtol=1e-4)
        result = folded if same else model
        if not same:
            logger.debug("BatchNorm folding changed the descriptors: describing with the model as it is")
    _FOLDED[model] = (key, result)
    return result


def _forward(model: torch.nn.Module, x: torch.Tensor, mode: tuple[bool, torch.dtype | None]) -> np.ndarray:
    """float32, L2-normalised descriptors of a float batch in the describe mode (the head's normalisation is redone in
    float32: a bfloat16 norm is off by up to 1e-2)."""
    channels_last, dtype = mode
    if channels_last and x.dim() == 4:
        x = x.contiguous(memory_format=torch.channels_last)
    with torch.autocast(x.device.type, dtype=dtype or torch.float32, enabled=dtype is not None):
        d = model(x)
    return (
        torch.nn.functional.normalize(d.float(), dim=-1).cpu().numpy() if dtype is not None else d.float().cpu().numpy()
    )


def describe_images(
    model: torch.nn.Module, images: torch.Tensor | np.ndarray, batch_size: int = _BATCH_SIZE, amp: bool = True
) -> np.ndarray:
    """Descriptors of uint8 (N, H, W, 3) arrays or uint8 / float (N, 3, H, W) tensors (float in [0, 1]), in
    :func:`describe_mode` (training's mining pass describes through it, as every other describer does)."""
    if isinstance(images, np.ndarray):
        images = torch.from_numpy(images).permute(0, 3, 1, 2)
    dev = next(model.parameters()).device
    mode = describe_mode(model, amp)
    model = inference_model(model)
    if mode[0]:
        model = model.to(memory_format=torch.channels_last)
    out = []
    with torch.inference_mode():
        for i in range(0, len(images), batch_size):
            b = images[i : i + batch_size].to(dev)
            b = b.float() / 255.0 if b.dtype == torch.uint8 else b.float()
            out.append(_forward(model, b, mode))
    return (
        _finite(np.concatenate(out), "describe_images") if out else np.zeros((0, getattr(model, "dim", 0)), np.float32)
    )


def extract_sequence(
    model: torch.nn.Module, sequence, batch_size: int = _BATCH_SIZE, num_workers: int | None = None, amp: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """(frame_ids, descriptors) of every selected frame, in :func:`describe_mode` (channels-last; AMP on CUDA,
    bfloat16 on a CPU that has it).

    ``num_workers=None`` decodes in 2 loader processes beside a GPU and in-process on CPU, where the forward
    pass already occupies every core and worker processes only add contention (benchmarks/extraction_speed.py).
    """
    dev = next(model.parameters()).device
    cuda = dev.type == "cuda"
    mode = describe_mode(model, amp)
    model = inference_model(model)
    if mode[0]:
        model = model.to(memory_format=torch.channels_last)
    if num_workers is None:
        num_workers = 2 if cuda else 0
    workers = num_workers if sequence.video_path is None else 0  # a video decodes sequentially in one process
    loader = DataLoader(
        FrameDataset(sequence, getattr(model, "input_size", None)),
        batch_size=batch_size,
        num_workers=workers,
        pin_memory=cuda,
        persistent_workers=False,
    )
    # filled in place: a list of per-batch arrays fragments the heap over a long video (peak RSS grew 10 KB a frame)
    ids = np.zeros(len(sequence), np.int64)
    desc = np.zeros((len(sequence), int(getattr(model, "dim", 0)) or 1), np.float32)
    k = 0
    with torch.inference_mode():
        for fid, img in progress(loader, desc=f"extract {sequence.name}", total=len(loader)):
            d = _forward(model, img.to(dev, non_blocking=True).float().div_(255.0), mode)
            if k == 0 and d.shape[1] != desc.shape[1]:  # a model without a declared dim
                desc = np.zeros((len(sequence), d.shape[1]), np.float32)
            desc[k : k + len(d)] = d
            ids[k : k + len(d)] = fid.numpy()
            k += len(d)
    return ids, _finite(desc, str(sequence.root))
