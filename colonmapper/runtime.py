"""What a run needs from its process: the device, seeds, logging, progress bars, the plotting backend."""

from __future__ import annotations

import functools
import logging
import os
import random
from typing import Any, Iterable

import numpy as np
from tqdm.auto import tqdm

from colonmapper.conf import load_conf

from .errors import ColonMapperError

logger = logging.getLogger("colonmapper")


def resolve_device(device: str = "auto") -> "torch.device":  # noqa: F821
    """Turn ``auto|cpu|cuda|cuda:N|mps`` into a torch device, failing clearly if it is absent."""
    import torch  # this module serves the torch-free paths too (map/localize from ONNX): torch only when asked

    device = str(device)
    if device == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda")
        if getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
            return torch.device("mps")
        return torch.device("cpu")
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ColonMapperError(f"device={device} asked for but CUDA is not available (use device=auto or cpu)")
        index = int(device.split(":")[1]) if ":" in device else 0
        if index >= torch.cuda.device_count():
            raise ColonMapperError(f"device={device}: only {torch.cuda.device_count()} CUDA device(s) present")
        return torch.device(device)
    if device == "mps":
        if not (getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available()):
            raise ColonMapperError("device=mps asked for but MPS is not available")
        return torch.device("mps")
    if device == "cpu":
        return torch.device("cpu")
    raise ColonMapperError(f"unknown device '{device}' (expected auto, cpu, cuda, cuda:N or mps)")


#: the precisions describing (and CPU training) may run at: ``auto`` is bfloat16 where the processor has bfloat16
#: instructions (AVX512-BF16 or AMX), float32 elsewhere
PRECISIONS = ("auto", "float32", "bfloat16")
_precision: list[str] = []  # set_precision's value for this process (empty: conf/common.yaml's)


def set_precision(value: str) -> None:
    """The precision every describer of this process runs at (the CLI sets ``precision=`` once per command)."""
    if value not in PRECISIONS:
        raise ColonMapperError(f"precision={value!r}: expected one of {', '.join(PRECISIONS)}")
    _precision[:] = [value]


def precision_setting() -> str:
    if not _precision:
        _precision.append(str(load_conf("common", "precision")))
    return _precision[0]


@functools.lru_cache(maxsize=1)
def cpu_has_bf16() -> bool:
    """Whether this processor computes bfloat16 natively (oneDNN's check: AVX512-BF16 or AMX); without, torch emulates
    it, slower than float32."""
    import torch

    try:
        return (
            bool(torch.ops.mkldnn._is_mkldnn_bf16_supported()) and "AVX512" in torch.backends.cpu.get_cpu_capability()
        )
    except (AttributeError, RuntimeError):
        return False


def cpu_autocast_dtype(precision: str | None = None):
    """``torch.bfloat16`` when describing on the CPU should autocast (``precision``, default the process's
    setting), else None (float32)."""
    import torch

    value = precision or precision_setting()
    if value == "bfloat16" or (value == "auto" and cpu_has_bf16()):
        return torch.bfloat16
    return None


def seed_everything(seed: int, deterministic: bool = False) -> None:
    """Seed python, numpy and torch; optionally ask torch for deterministic kernels."""
    import torch  # as in resolve_device: the torch-free paths import this module

    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)
    if deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)


def setup_logging(verbose: bool = False) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname).1s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
        force=True,
    )
    for noisy in ("matplotlib", "PIL", "fsspec", "urllib3", "faiss", "faiss.loader"):
        logging.getLogger(noisy).setLevel(logging.WARNING)


def progress(iterable: Iterable | None = None, **kwargs: Any):
    """A tqdm bar on stderr, disabled when COLONMAPPER_NO_PROGRESS is set (tests, CI logs)."""
    kwargs.setdefault("disable", bool(os.environ.get("COLONMAPPER_NO_PROGRESS")))
    kwargs.setdefault("dynamic_ncols", True)
    kwargs.setdefault("leave", False)
    return tqdm(iterable, **kwargs)


def pyplot():
    """matplotlib's pyplot on the Agg backend (files only, no display), imported when a figure is first drawn:
    matplotlib with pyplot costs 0.4 s of import (measured), which no command that draws nothing should pay."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
