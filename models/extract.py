"""Batched descriptor extraction over sequences into a reusable per-sequence store."""

from __future__ import annotations

import logging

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
