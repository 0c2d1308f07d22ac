"""Self-describing, versioned checkpoints (never pickled code) and import of published ColonMapper weights."""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path
from typing import Any

import torch

from colonmapper import __version__
from colonmapper.conf import load_conf
from colonmapper.errors import ColonMapperError
from colonmapper.outputs import atomic_path
from colonmapper.runtime import resolve_device
from colonmapper.thresholds import paper_thresholds

from .networks import ARCHS, CHECKPOINT_FORMAT, MODEL_DEFAULTS, DescriptorNet, load_weights_file, model_settings
from .store import ONNX_FORMAT, ONNX_META, resolve_checkpoint

logger = logging.getLogger(__name__)

FORMAT = CHECKPOINT_FORMAT
VERSION = 1


def fingerprint(state_dict: dict[str, torch.Tensor], views: int = load_conf("model_defaults", "views")) -> str:
    """Hash of the weights (names, shapes, values) and of the number of rolls they describe at (``views``, other
    than 1): maps and stores record it to refuse another model."""
    h = hashlib.sha256()
    for k in sorted(state_dict):
        t = state_dict[k].detach().cpu().contiguous()
        h.update(k.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.numpy().tobytes() if t.dtype != torch.bfloat16 else t.float().numpy().tobytes())
    if int(views) != 1:  # the same weights describe differently; one view keeps the fingerprints made before
        h.update(f"views={int(views)}".encode())
    return h.hexdigest()[:16]


def model_fingerprint(model: torch.nn.Module) -> str:
    return fingerprint(model.state_dict(), getattr(model, "views", 1))


def _plain(obj: Any) -> Any:
    """Only plain containers and scalars go into a checkpoint (weights_only loading accepts them)."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    if hasattr(obj, "item"):
        return obj.item() if getattr(obj, "ndim", 0) == 0 else _plain(obj.tolist())
    return str(obj)


def save_checkpoint(
    model: DescriptorNet,
    path: str | Path,
    provenance: dict | None = None,
    extra: dict | None = None,
    overwrite: bool = True,
    thresholds: dict | None = None,
) -> Path:
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    config = {k: v for k, v in model.config.items() if k != "mask"}
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "config": _plain(config),
        "preprocessing": {
            "input_size": list(model.input_size),
            "mean": _plain(model_settings(config)["mean"]),
            "std": _plain(model_settings(config)["std"]),
            "range": "rgb [0, 1]",
            "mask": model.mask is not None,
        },
        "mask": None if model.mask is None else model.mask[0, 0].cpu(),
        "descriptor_dim": int(model.dim),
        "fingerprint": fingerprint(state, model.views),
        "provenance": _plain({"code_version": __version__, **(provenance or {})}),
        "state_dict": state,
    }
    if thresholds:
        payload["thresholds"] = _plain(thresholds)
    if extra:
        payload["extra"] = extra
    with atomic_path(path, overwrite=overwrite) as tmp:
        try:
            torch.save(payload, tmp)
        except RuntimeError as e:  # torch's C++ writer on a full disk: "basic_ios::clear", "file write failed"
            raise ColonMapperError(
                f"{path}: checkpoint could not be written (is the disk full? {str(e)[:120]})"
            ) from None
    return Path(path)


def set_thresholds(path: str | Path, thresholds: dict) -> Path:
    """Store thresholds (``colonmapper.thresholds``) in an existing checkpoint, atomically; weights untouched."""
    payload = read_checkpoint(path)
    payload["thresholds"] = _plain(thresholds)
    with atomic_path(path, overwrite=True) as tmp:
        torch.save(payload, tmp)
    return Path(path)


def read_checkpoint(path: str | Path) -> dict:
    path = resolve_checkpoint(path)  # `phantom`: the shipped weights
    payload = load_weights_file(path)
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        if isinstance(payload, dict) and "model_state_dict" in payload:
            raise ColonMapperError(
                f"{path}: a published ColonMapper checkpoint; import it first with "
                f"'colonmapper convert src={path} out=model.pt'"
            )
        raise ColonMapperError(f"{path}: not a colonmapper descriptor checkpoint")
    if int(payload.get("version", 0)) > VERSION:
        raise ColonMapperError(f"{path}: checkpoint version {payload['version']} is newer than this code ({VERSION})")
    return payload


def load_descriptor(path: str | Path, device: str | torch.device = "cpu") -> DescriptorNet:
    """A ready extractor: RGB [0, 1] (B, 3, H, W) -> (B, D) L2-normalised, in eval mode on ``device``."""

    payload = read_checkpoint(path)
    config = dict(payload["config"])
    config["pretrained"] = "none"  # weights come from the checkpoint
    if payload.get("mask") is not None:
        config["mask"] = payload["mask"].numpy()
    model = DescriptorNet(config)
    missing, unexpected = model.load_state_dict(payload["state_dict"], strict=False)
    if missing or unexpected:
        raise ColonMapperError(
            f"{path}: weights do not fit the architecture (missing {missing[:3]}, unexpected {unexpected[:3]})"
        )
    if isinstance(model.aggregation, torch.nn.Module) and hasattr(model.aggregation, "alpha"):
        model.aggregation.alpha = float(payload["config"].get("netvlad_alpha", model.aggregation.alpha))
    model.fingerprint = payload["fingerprint"]
    model.provenance = payload.get("provenance", {})
    model.thresholds = payload.get("thresholds")
    dev = resolve_device(str(device)) if not isinstance(device, torch.device) else device
    return model.to(dev).eval()


def convert_legacy(
    src: str | Path,
    out: str | Path,
    arch: str = load_conf("convert", "arch"),
    input_size=(480, 640),
    overwrite: bool = False,
    payload: dict | None = None,
) -> Path:
    """Import a deep-visual-geo-localization-benchmark checkpoint (``model_state_dict`` with
    ``backbone.<i>.*`` and ``aggregation.*``), as published with ColonMapper, for GeM or NetVLAD."""
    src = Path(src)
    payload = _load_weights(src) if payload is None else payload
    sd = payload.get("model_state_dict", payload)
    if not isinstance(sd, dict):
        raise ColonMapperError(f"{src}: no 'model_state_dict' in the checkpoint")
    sd = {k[7:] if k.startswith("module.") else k: v for k, v in sd.items()}
    if not any(k.startswith("backbone.") for k in sd):
        raise ColonMapperError(f"{src}: no 'backbone.*' keys; not the published ColonMapper layout")
    agg = {k[len("aggregation.") :]: v for k, v in sd.items() if k.startswith("aggregation.")}
    top, crop = _backbone_crop(sd, "backbone.", src)
    # layer3 of resnet18 has 256 channels, resnet50 1024: infer from the last conv
    last_bn = [v for k, v in sd.items() if k.startswith(f"backbone.{top}.") and k.endswith("bn2.weight")]
    if last_bn and last_bn[-1].numel() in (256, 512) and arch == "resnet50" and not any(".conv3." in k for k in sd):
        arch = "resnet18"
    config = {"arch": arch, "crop": crop, "pretrained": "none", "freeze": "layer1", "input_size": list(input_size)}
    state = {k: v for k, v in sd.items() if k.startswith("backbone.")}
    if "centroids" in agg:
        k_, d_ = agg["centroids"].shape
        config.update(aggregation="netvlad", num_clusters=int(k_))
        state["aggregation.centroids"] = agg["centroids"]
        state["aggregation.conv.weight"] = agg["conv.weight"]
    else:
        p = agg.get("p", agg.get("1.p"))
        if p is None:
            raise ColonMapperError(f"{src}: aggregation is neither NetVLAD (centroids) nor GeM (p)")
        config.update(aggregation="gem")
        state["aggregation.p"] = p.reshape(1)
    model = DescriptorNet(config)
    model.load_state_dict(state, strict=True)
    return save_checkpoint(
        model,
        out,
        provenance={"imported_from": str(src), "layout": "dvgl-benchmark"},
        overwrite=overwrite,
        thresholds=paper_thresholds(model.config["aggregation"]),
    )


def convert_cirtorch(
    src: str | Path, out: str | Path, input_size=(480, 640), overwrite: bool = False, payload: dict | None = None
) -> Path:
    """Import a cirtorch checkpoint (Radenović et al.'s layout; the Morlana et al. 2021 baselines: ResNet-101
    conv5 + GeM, L2 after pooling): ``state_dict`` with ``features.<i>.*`` and ``pool.p``, ``meta`` with the
    architecture, pooling, mean and std."""
    src = Path(src)
    payload = _load_weights(src) if payload is None else payload
    meta, sd = payload.get("meta", {}), payload.get("state_dict")
    if not isinstance(sd, dict) or not any(k.startswith("features.") for k in sd):
        raise ColonMapperError(f"{src}: no 'state_dict' with 'features.*' keys; not the cirtorch layout")
    arch = str(meta.get("architecture", ""))
    if arch not in ARCHS:
        raise ColonMapperError(f"{src}: architecture '{arch}' is not supported (expected {', '.join(ARCHS)})")
    if meta.get("pooling", "gem") != "gem" or "pool.p" not in sd:
        raise ColonMapperError(f"{src}: pooling '{meta.get('pooling')}' is not supported (expected gem with pool.p)")
    if (
        meta.get("whitening")
        or meta.get("local_whitening")
        or meta.get("regional")
        or any(k.startswith(("whiten.", "lwhiten.", "rpool.")) for k in sd)
    ):
        raise ColonMapperError(f"{src}: whitening / regional pooling layers are not supported")
    _, crop = _backbone_crop(sd, "features.", src)
    config = {
        "arch": arch,
        "crop": crop,
        "pretrained": "none",
        "freeze": "layer1",
        "input_size": list(input_size),
        "aggregation": "gem",
        "gem_prenorm": False,
        "mean": [float(v) for v in meta.get("mean", MODEL_DEFAULTS["mean"])],  # cirtorch's default: ImageNet's
        "std": [float(v) for v in meta.get("std", MODEL_DEFAULTS["std"])],
    }
    state = {"backbone." + k[len("features.") :]: v for k, v in sd.items() if k.startswith("features.")}
    state["aggregation.p"] = sd["pool.p"].reshape(1)
    model = DescriptorNet(config)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise ColonMapperError(
            f"{src}: weights do not fit {arch} up to {crop} ({str(e).splitlines()[0][:160]})"
        ) from None
    return save_checkpoint(
        model,
        out,
        provenance={"imported_from": str(src), "layout": "cirtorch"},
        overwrite=overwrite,
        thresholds=paper_thresholds(model.config["aggregation"]),
    )


def _backbone_crop(sd: dict, prefix: str, src: Path) -> tuple[int, str]:
    """The last ResNet child a state dict's ``<prefix><i>.*`` keys reach, and the crop it means."""
    top = max(int(k[len(prefix) :].split(".")[0]) for k in sd if k.startswith(prefix))
    crop = {6: "layer3", 7: "layer4"}.get(top)
    if crop is None:
        raise ColonMapperError(f"{src}: '{prefix}*' ends at child {top}; expected layer3 (6) or layer4 (7)")
    return top, crop


def _load_weights(src: Path) -> dict:
    payload = load_weights_file(src)
    if not isinstance(payload, dict):
        raise ColonMapperError(f"{src}: not a checkpoint dictionary")
    return payload


def checkpoint_layout(payload: dict) -> str:
    """Which published layout loaded weights have: ``dvgl`` (ColonMapper's release), ``cirtorch`` or ``colonmapper``."""
    if payload.get("format") == FORMAT:
        return "colonmapper"
    if isinstance(payload.get("state_dict"), dict) and any(k.startswith("features.") for k in payload["state_dict"]):
        return "cirtorch"
    return "dvgl"


def convert_checkpoint(
    src: str | Path,
    out: str | Path,
    arch: str = load_conf("convert", "arch"),
    input_size=(480, 640),
    overwrite: bool = False,
) -> tuple[Path, str]:
    """Import a published checkpoint, its layout chosen by content (the file is read once); returns the written
    path and the layout."""
    src = Path(src)
    payload = _load_weights(src)
    layout = checkpoint_layout(payload)
    if layout == "colonmapper":
        raise ColonMapperError(f"{src}: already a colonmapper checkpoint; nothing to convert")
    if layout == "cirtorch":
        return convert_cirtorch(src, out, input_size, overwrite, payload), layout
    return convert_legacy(src, out, arch, input_size, overwrite, payload), layout


class _FrameSizeGuard(torch.nn.Module):
    """Scripted shell around a traced extractor: a trace bakes in the resize branch of one frame size, so a
    frame of another size must fail loudly instead of giving silently different descriptors."""

    def __init__(self, traced: torch.nn.Module, frame_size: tuple[int, int]):
        super().__init__()
        self.traced = traced
        self.height, self.width = int(frame_size[0]), int(frame_size[1])

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if images.dim() != 4 or images.shape[1] != 3 or images.shape[2] != self.height or images.shape[3] != self.width:
            raise RuntimeError(
                "exported for images of shape (B, 3, {}, {}), got {}".format(self.height, self.width, images.shape)
            )
        return self.traced(images)


def _export_example(model: DescriptorNet, frame_size: tuple[int, int] | None) -> torch.Tensor:
    size = tuple(int(v) for v in (frame_size or model.input_size))
    if len(size) != 2 or min(size) < 1:
        raise ColonMapperError(f"export: frame_size must be (height, width), got {frame_size}")
    return torch.rand(1, 3, *size)


def export_torchscript(
    model: DescriptorNet, path: str | Path, frame_size: tuple[int, int] | None = None, overwrite: bool = False
) -> Path:
    """Trace the extractor (resize to the checkpoint's input size and normalisation included) for deployment.

    The file maps RGB float images in [0, 1] of shape (B, 3, H, W), (H, W) = ``frame_size`` (default: the
    checkpoint's input size), to (B, D) L2-normalised descriptors; any batch size.
    """
    model = model.eval()
    example = _export_example(model, frame_size)
    with torch.no_grad():
        traced = torch.jit.trace(model, example, check_trace=False)
    scripted = torch.jit.script(_FrameSizeGuard(traced, tuple(example.shape[-2:])))
    with atomic_path(path, overwrite=overwrite) as tmp:
        scripted.save(str(tmp))
    return Path(path)


def export_onnx(
    model: DescriptorNet,
    path: str | Path,
    frame_size: tuple[int, int] | None = None,
    overwrite: bool = False,
    opset: int = 18,
) -> Path:
    """Export the extractor to ONNX (input ``images``, output ``descriptors``, dynamic batch).

    Same contract as :func:`export_torchscript`. Uses the torch.export-based exporter, the one that
    translates the antialiased resize; opset 18 is the first with ``Resize(antialias=1)``.
    """
    try:
        import onnx  # noqa: F401  (the exporter needs onnx and onnxscript)
        import onnxscript  # noqa: F401
    except ImportError as e:
        raise ColonMapperError(
            f"ONNX export needs the onnx and onnxscript packages ({e.name} is missing): pip install 'colonmapper[onnx]'"
        ) from e
    model = model.eval()
    example = _export_example(model, frame_size)
    for name in ("onnx_ir", "onnxscript", "torch.onnx"):  # their graph passes log every rewrite at INFO
        logging.getLogger(name).setLevel(logging.WARNING)
    with atomic_path(path, overwrite=overwrite) as tmp:
        with torch.no_grad():
            program = torch.onnx.export(
                model,
                (example.expand(2, -1, -1, -1),),
                input_names=["images"],
                output_names=["descriptors"],
                dynamic_shapes={"images": {0: torch.export.Dim("batch", min=1)}},
                dynamo=True,
                opset_version=opset,
                verbose=False,
            )
        program.save(str(tmp))
        _write_onnx_metadata(tmp, model, tuple(int(v) for v in example.shape[-2:]))
    return Path(path)


def _write_onnx_metadata(path: Path, model: DescriptorNet, frame_size: tuple[int, int]) -> None:
    """What map and localize need from a checkpoint, in the ONNX file's metadata: the fingerprint (the same as
    the checkpoint's: maps built with either are interchangeable), the config, the thresholds, the frame size."""
    import onnx  # the optional `onnx` extra

    graph = onnx.load(str(path))
    config = {k: v for k, v in model.config.items() if k != "mask"}
    props = {
        ONNX_META["format"]: ONNX_FORMAT,
        ONNX_META["fingerprint"]: getattr(model, "fingerprint", None) or model_fingerprint(model),
        ONNX_META["config"]: json.dumps(_plain(config)),
        ONNX_META["thresholds"]: json.dumps(_plain(getattr(model, "thresholds", None))),
        ONNX_META["frame_size"]: json.dumps(list(frame_size)),
        ONNX_META["dim"]: str(int(model.dim)),
    }
    onnx.helper.set_model_props(graph, props)
    onnx.save(graph, str(path))
