"""One way to describe images, from a checkpoint (torch) or an exported ONNX file (onnxruntime, no torch).

``open_describer(path)`` gives either a :class:`DescriptorNet` or an :class:`OnnxDescriber`; both carry
``fingerprint``, ``config``, ``thresholds``, ``input_size`` and ``dim``. :func:`global_descriptors` describes a
frame, a batch or a sequence with both. torch is imported only for a checkpoint: with an ONNX file, ``map``
and ``localize`` run where torch is not installed.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from colonmapper.conf import load_conf
from colonmapper.errors import ColonMapperError
from colonmapper.runtime import progress

from .inputs import aspect_differs, resize_to_input, warn_aspect  # noqa: F401  (aspect_differs: re-exported)
from .store import ONNX_FORMAT, ONNX_META, cached_store, resolve_checkpoint

_BATCH_SIZE = load_conf("extract", "batch_size")

logger = logging.getLogger(__name__)


class OnnxDescriber:
    """An ONNX export of a descriptor (``colonmapper export out=model.onnx``) run by onnxruntime.

    Frames are resized to the export's frame size with the same interpolation as the torch loader
    (``INTER_AREA``), then scaled to [0, 1]: the descriptors equal the checkpoint's to float precision.
    """

    def __init__(self, path: str | Path, device: str = "auto"):
        try:
            import onnxruntime as ort  # the optional `onnx` extra
        except ImportError:
            raise ColonMapperError(
                f"{path}: an ONNX describer needs onnxruntime: pip install 'colonmapper[onnx]'"
            ) from None
        path = Path(path)
        if not path.is_file():
            raise ColonMapperError(f"{path}: ONNX file not found")
        providers = ["CPUExecutionProvider"]
        if str(device) not in ("cpu",) and "CUDAExecutionProvider" in ort.get_available_providers():
            providers.insert(0, "CUDAExecutionProvider")
        try:
            self.session = ort.InferenceSession(str(path), providers=providers)
        except Exception as e:  # onnxruntime raises its own classes for a corrupt or foreign file
            raise ColonMapperError(f"{path}: not a loadable ONNX model ({str(e).splitlines()[0][:160]})") from None
        meta = self.session.get_modelmeta().custom_metadata_map
        if meta.get(ONNX_META["format"]) != ONNX_FORMAT:
            raise ColonMapperError(
                f"{path}: an ONNX file without colonmapper's descriptor metadata; export it with "
                f"'colonmapper export checkpoint=... out={path.name}'"
            )
        self.path = path
        self.fingerprint = meta[ONNX_META["fingerprint"]]
        self.config = json.loads(meta[ONNX_META["config"]])
        self.thresholds = json.loads(meta[ONNX_META["thresholds"]])
        self.input_size = tuple(json.loads(meta[ONNX_META["frame_size"]]))  # (H, W) the graph takes
        self.dim = int(meta[ONNX_META["dim"]])
        self.provenance = {"onnx": str(path)}
        self.device = "cuda" if providers[0].startswith("CUDA") else "cpu"

    def describe(self, images: np.ndarray, batch_size: int = _BATCH_SIZE, resize: str = "model") -> np.ndarray:
        """(N, D) descriptors of uint8 RGB images (N, H, W, 3) of any size.

        ``resize="model"``: frames of another size are resized as the torch model resizes them itself
        (antialiased bilinear, :func:`resize_antialiased`); ``"area"``: as the torch loader does before it.
        """
        h, w = self.input_size
        out = []
        for i in range(0, len(images), batch_size):
            batch = []
            for img in images[i : i + batch_size]:
                if img.shape[:2] == (h, w):
                    batch.append(img.astype(np.float32) / 255.0)
                elif resize == "area":
                    batch.append(resize_to_input(img, (h, w)).astype(np.float32) / 255.0)
                else:
                    batch.append(resize_antialiased(img.astype(np.float32) / 255.0, (h, w)))
            x = np.ascontiguousarray(np.stack(batch).transpose(0, 3, 1, 2), np.float32)
            out.append(self.session.run(["descriptors"], {"images": x})[0])
        desc = np.concatenate(out).astype(np.float32) if out else np.zeros((0, self.dim), np.float32)
        if not np.isfinite(desc).all():
            raise ColonMapperError(f"{self.path}: the model gave NaN or infinite descriptors")
        return desc

    def extract(self, sequence, batch_size: int = _BATCH_SIZE) -> tuple[np.ndarray, np.ndarray]:
        """(frame_ids, descriptors) of every selected frame, decoded in order."""
        ids, descs, batch = [], [], []
        for fid, img in progress(sequence, total=len(sequence), desc=f"extract {sequence.name}"):
            ids.append(fid)
            batch.append(img)
            if len(batch) == batch_size:
                descs.append(self.describe(np.stack(batch), batch_size, "area"))
                batch = []
        if batch:
            descs.append(self.describe(np.stack(batch), batch_size, "area"))
        desc = np.concatenate(descs) if descs else np.zeros((0, self.dim), np.float32)
        return np.asarray(ids, np.int64), desc


def _antialias_weights(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) weights of torch's antialiased bilinear resize (``F.interpolate(..., antialias=True)``,
    align_corners=False): a triangle filter widened by the scale when shrinking, normalised per output."""
    scale = n_in / n_out
    support = scale if scale >= 1.0 else 1.0
    invscale = 1.0 / scale if scale >= 1.0 else 1.0
    weights = np.zeros((n_out, n_in), np.float64)
    for i in range(n_out):
        center = scale * (i + 0.5)
        lo = max(int(center - support + 0.5), 0)
        hi = min(int(center + support + 0.5), n_in)
        j = np.arange(lo, hi)
        wj = np.clip(1.0 - np.abs((j - center + 0.5) * invscale), 0.0, None)
        weights[i, lo:hi] = wj / wj.sum()
    return weights.astype(np.float32)


def resize_antialiased(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A float (H, W, C) image resized to ``size`` = (h, w) as torch resizes it inside the model, so an ONNX
    describer fed raw frames gives the checkpoint's descriptors."""
    wh = _antialias_weights(image.shape[0], size[0])
    ww = _antialias_weights(image.shape[1], size[1])
    return np.einsum("oh,hwc,pw->opc", wh, image.astype(np.float32), ww, optimize=True).astype(np.float32)


def is_onnx(path: str | Path | None) -> bool:
    return path is not None and Path(str(path)).suffix.lower() == ".onnx"


def open_describer(path: str | Path, device: str = "auto"):
    """A :class:`DescriptorNet` for a checkpoint, an :class:`OnnxDescriber` for an ``.onnx`` export."""
    path = resolve_checkpoint(path)  # `phantom`: the shipped weights
    if is_onnx(path):
        return OnnxDescriber(path, device)
    from .checkpoint import load_descriptor  # torch only for a checkpoint

    return load_descriptor(path, device=device)


def describer_device(describer) -> str:
    """Where a describer runs (matchers run beside it)."""
    if isinstance(describer, OnnxDescriber):
        return describer.device
    return str(describer.mean.device)


def global_descriptors(
    describer,
    frames,
    *,
    batch_size: int = _BATCH_SIZE,
    store: str | Path | None = None,
    num_workers: int | None = None,
    replace: bool = True,
):
    """Global descriptors with either kind of describer (a :class:`DescriptorNet` or an :class:`OnnxDescriber`):
    the one way to describe frames.

    - one uint8 RGB frame ``(H, W, 3)``: its ``(D,)`` descriptor, the frame resized to the model's input as the
      sequence loader resizes (``INTER_AREA``), so a frame described alone gets the descriptor its sequence gives;
    - a batch ``(N, H, W, 3)`` (uint8, or float in [0, 1]): ``(N, D)``;
    - a :class:`~colonmapper.data.Sequence`: ``(frame_ids, descriptors)`` of its selected frames. With ``store``
      (a ``.npz`` path) they go through it: reused only when it was made by this model from these very frames
      (:func:`cached_store`), else extracted and written; a store of another model or other frames is replaced,
      or, with ``replace=False`` (a store the user named), refused.
    """
    if isinstance(frames, np.ndarray):
        if store is not None:
            raise ColonMapperError("global_descriptors: store= is for a sequence, not for an array of images")
        if frames.ndim == 3:
            image = resize_to_input(frames, getattr(describer, "input_size", None))
            return _describe_batch(describer, np.ascontiguousarray(image)[None], 1)[0]
        if frames.ndim != 4:
            raise ColonMapperError(
                f"global_descriptors: expected one (H, W, 3) frame or an (N, H, W, 3) batch, got shape {frames.shape}"
            )
        return _describe_batch(describer, frames, batch_size)
    if store is None:
        return _describe_sequence(describer, frames, batch_size, num_workers)
    warn_aspect(frames, getattr(describer, "input_size", None))
    return cached_store(
        store,
        _fingerprint(describer),
        frames,
        getattr(describer, "input_size", None),
        lambda: _describe_sequence(describer, frames, batch_size, num_workers),
        replace,
        _precision(describer),
    )


def _describe_batch(describer, images: np.ndarray, batch_size: int) -> np.ndarray:
    if isinstance(describer, OnnxDescriber):
        return describer.describe(images, batch_size)
    from .extract import describe_images  # torch: this module stays torch-free for the ONNX path

    return describe_images(describer, images, batch_size)


def _describe_sequence(describer, sequence, batch_size: int, num_workers: int | None) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(describer, OnnxDescriber):
        return describer.extract(sequence, batch_size)
    from .extract import extract_sequence  # torch, as above

    return extract_sequence(describer, sequence, batch_size, num_workers)


def _precision(describer) -> str:
    if isinstance(describer, OnnxDescriber):
        return "float32"
    from .extract import describe_precision  # torch, as above

    return describe_precision(describer)


def _fingerprint(describer) -> str:
    fp = getattr(describer, "fingerprint", None)
    if fp is None:  # a bare network, not a loaded checkpoint
        from .checkpoint import model_fingerprint  # torch, as above

        fp = model_fingerprint(describer)
    return fp
