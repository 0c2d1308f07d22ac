"""Batched descriptor extraction over sequences into a reusable per-sequence store."""

from __future__ import annotations

import logging

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from colonmapper.conf import load_conf
from colonmapper.errors import ColonMapperError
from colonmapper.runtime import progress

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


def describe_images(
    model: torch.nn.Module, images: torch.Tensor | np.ndarray, batch_size: int = _BATCH_SIZE
) -> np.ndarray:
    """Descriptors of uint8 (N, H, W, 3) arrays or float (N, 3, H, W) tensors in [0, 1]."""
    if isinstance(images, np.ndarray):
        images = torch.from_numpy(images).permute(0, 3, 1, 2)
    dev = next(model.parameters()).device
    out = []
    with torch.inference_mode():
        for i in range(0, len(images), batch_size):
            b = images[i : i + batch_size].to(dev)
            b = b.float() / 255.0 if b.dtype == torch.uint8 else b.float()
            out.append(model(b).float().cpu().numpy())
    return (
        _finite(np.concatenate(out), "describe_images") if out else np.zeros((0, getattr(model, "dim", 0)), np.float32)
    )


def extract_sequence(
    model: torch.nn.Module, sequence, batch_size: int = _BATCH_SIZE, num_workers: int | None = None, amp: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """(frame_ids, descriptors) of every selected frame; AMP and channels_last on CUDA.

    ``num_workers=None`` decodes in 2 loader processes beside a GPU and in-process on CPU, where the forward
    pass already occupies every core and worker processes only add contention (benchmarks/extraction_speed.py).
    """
    dev = next(model.parameters()).device
    cuda = dev.type == "cuda"
    if cuda:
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
    with torch.inference_mode(), torch.autocast("cuda", enabled=cuda and amp):
        for fid, img in progress(loader, desc=f"extract {sequence.name}", total=len(loader)):
            x = img.to(dev, non_blocking=True).float().div_(255.0)
            if cuda:
                x = x.contiguous(memory_format=torch.channels_last)
            d = model(x).float().cpu().numpy()
            if k == 0 and d.shape[1] != desc.shape[1]:  # a model without a declared dim
                desc = np.zeros((len(sequence), d.shape[1]), np.float32)
            desc[k : k + len(d)] = d
            ids[k : k + len(d)] = fid.numpy()
            k += len(d)
    return ids, _finite(desc, str(sequence.root))
