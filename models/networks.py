"""Backbones (torchvision ResNets cropped at conv4/conv5), GeM, NetVLAD, MixVPR and BoQ aggregation, the descriptor
net."""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path
from typing import Callable

import faiss
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from colonmapper.conf import load_conf
from colonmapper.errors import ColonMapperError

from .store import resolve_checkpoint
from .timm_backbones import (
    EFFICIENTNET_LITE,
    STEM_CHILDREN,
    build_timm_backbone,
    crop_index,
    freeze_timm,
    is_timm_arch,
)

logger = logging.getLogger(__name__)

ARCHS = {"resnet18": (256, 512), "resnet50": (1024, 2048), "resnet101": (1024, 2048)}  # channels after layer3, layer4
LAYER_INDEX = {"conv1": 0, "layer1": 4, "layer2": 5, "layer3": 6, "layer4": 7}  # index among ResNet children

#: what a model config leaves out (conf/model_defaults.yaml): the CLI's model options compose the same file
MODEL_DEFAULTS = load_conf("model_defaults")


def model_settings(config: dict) -> dict:
    """A model config with the keys it leaves out taken from :data:`MODEL_DEFAULTS` (older checkpoints)."""
    return {**MODEL_DEFAULTS, **config}


def phantom_weights() -> Path:
    """The phantom-pretrained ResNet-18 + GeM this package ships (``models/weights``, made by ``colonmapper pretrain``
    with conf/pretrain.yaml's settings, from the one before it, ``phantom_v2``)."""
    return resolve_checkpoint("phantom")


def torch_cache_dir() -> Path:
    return Path(torch.hub.get_dir()) / "checkpoints"


def _imagenet_state_dict(arch: str) -> dict:
    import torchvision  # 1.1 s after torch (measured): only to build a backbone (set_thresholds, convert need none)

    weights = {
        "resnet18": torchvision.models.ResNet18_Weights.IMAGENET1K_V1,
        "resnet50": torchvision.models.ResNet50_Weights.IMAGENET1K_V1,
        "resnet101": torchvision.models.ResNet101_Weights.IMAGENET1K_V1,
    }[arch]
    fname = os.path.basename(weights.url)
    path = torch_cache_dir() / fname
    if not path.is_file():
        try:
            return weights.get_state_dict(progress=False)
        except Exception:  # offline: name the file a user must place
            raise ColonMapperError(
                f"ImageNet weights for {arch} not found: put {fname} in {torch_cache_dir()}, or start from the shipped "
                f"phantom backbone (model=r18_gem model.pretrained=phantom) or from random weights "
                f"(model.pretrained=none)"
            ) from None
    return torch.load(path, map_location="cpu", weights_only=True)


CHECKPOINT_FORMAT = "colonmapper-descriptor"  # the ``format`` field of this project's checkpoints


def load_weights_file(path: str | Path, what: str = "checkpoint"):
    """``torch.load(weights_only=True)`` on CPU; a missing or unreadable file is one line naming it."""
    path = Path(path)
    if not path.is_file():
        raise ColonMapperError(f"{path}: {what} not found")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ColonMapperError(f"{path}: not a loadable {what}: {_load_problem(e)}") from None


def _load_problem(e: Exception) -> str:
    """What is wrong with a file ``torch.load`` refused, instead of torch's advice about ``weights_only``."""
    text = str(e)
    found = re.search(r"Unsupported global: GLOBAL ([\w.]+)", text)
    if found:
        return f"it pickles a Python object ({found.group(1)}), not only tensors; safe loading refuses it"
    if "Unsupported operand" in text or "invalid load key" in text:
        return "not a PyTorch file (neither a zip archive nor a tensor pickle)"
    if "zip archive" in text or "central directory" in text:
        return "truncated or corrupt (its zip archive cannot be read)"
    lines = [line for line in text.splitlines() if line.strip() and "weights_only" not in line]
    return (lines[0] if lines else type(e).__name__)[:200]


def _checkpoint_backbone(payload: dict, path: Path, arch: str, crop: str) -> dict[str, torch.Tensor]:
    """Backbone weights (keys ``<i>.*``) of one of this project's checkpoints, checked against arch and crop."""
    cfg = payload.get("config", {})
    if cfg.get("arch") != arch:
        raise ColonMapperError(f"{path}: a {cfg.get('arch')} checkpoint cannot start a {arch} backbone")
    have = model_settings(cfg)["crop"]
    if is_timm_arch(arch):  # its own crops: the backbone's keys are kept whole and checked when loaded
        if have != crop and not (arch in EFFICIENTNET_LITE and crop_index(arch, have) > crop_index(arch, crop)):
            raise ColonMapperError(f"{path}: its backbone ends at {have}; this model needs {crop}")
        last = STEM_CHILDREN + crop_index(arch, crop) if arch in EFFICIENTNET_LITE else None
        return {
            k[len("backbone.") :]: v
            for k, v in payload["state_dict"].items()
            if k.startswith("backbone.") and (last is None or int(k.split(".")[1]) <= last)
        }
    if LAYER_INDEX[have] < LAYER_INDEX[crop]:
        raise ColonMapperError(f"{path}: its backbone ends at {have}; this model needs up to {crop}")
    return {
        k[len("backbone.") :]: v
        for k, v in payload["state_dict"].items()
        if k.startswith("backbone.") and int(k.split(".")[1]) <= LAYER_INDEX[crop]
    }


def build_backbone(arch: str, crop: str, pretrained: str) -> tuple[nn.Sequential, int]:
    """ResNet children up to ``crop`` as ``nn.Sequential`` (keys ``<i>.*``, the legacy layout); returns channels.

    ``pretrained``: ``imagenet`` (torchvision weights in the torch cache), ``none``, ``phantom`` (the shipped
    phantom-pretrained ResNet-18, :func:`phantom_weights`), a torchvision state dict file, or one of this
    project's checkpoints (its backbone: e.g. one made by ``colonmapper pretrain``).
    """
    import torchvision  # 1.1 s after torch (measured): only to build a backbone (set_thresholds, convert need none)

    if is_timm_arch(arch):
        return _build_timm(arch, crop, pretrained)
    if arch not in ARCHS:
        raise ColonMapperError(
            f"arch '{arch}': expected one of {', '.join([*ARCHS, *EFFICIENTNET_LITE])} or timm:<name>"
        )
    if crop not in ("layer3", "layer4"):
        raise ColonMapperError(f"crop '{crop}': expected layer3 (conv4) or layer4 (conv5)")
    net = getattr(torchvision.models, arch)(weights=None)
    from_checkpoint = None
    if pretrained == "imagenet":
        net.load_state_dict(_imagenet_state_dict(arch))
    elif pretrained not in ("none", None):
        path = resolve_checkpoint(pretrained)  # `phantom` / `phantom_v2`: the shipped weights
        payload = load_weights_file(path, "weights file")
        if isinstance(payload, dict) and payload.get("format") == CHECKPOINT_FORMAT:
            from_checkpoint = _checkpoint_backbone(payload, path, arch, crop)
        elif not (isinstance(payload, dict) and all(isinstance(v, torch.Tensor) for v in payload.values())):
            raise ColonMapperError(f"{path}: not a state dict of {arch} weights (it holds a {type(payload).__name__})")
        else:
            try:
                net.load_state_dict(payload)
            except RuntimeError as e:
                first = str(e).splitlines()[0][:160]
                raise ColonMapperError(f"{path}: its weights do not fit torchvision's {arch} ({first})") from None
    backbone = nn.Sequential(*list(net.children())[: LAYER_INDEX[crop] + 1])
    if from_checkpoint is not None:
        try:
            backbone.load_state_dict(from_checkpoint, strict=True)
        except RuntimeError as e:
            raise ColonMapperError(
                f"{pretrained}: backbone weights do not fit {arch} up to {crop} ({str(e).splitlines()[0][:160]})"
            ) from None
    return backbone, ARCHS[arch][0 if crop == "layer3" else 1]


def _build_timm(arch: str, crop: str, pretrained: str | None) -> tuple[nn.Module, int]:
    """A timm backbone (models/timm_backbones.py) from ImageNet, nothing, a state dict file or a checkpoint."""
    if pretrained in ("imagenet", "none", None):
        return build_timm_backbone(arch, crop, pretrained)
    path = resolve_checkpoint(pretrained)
    payload = load_weights_file(path, "weights file")
    if not (isinstance(payload, dict) and payload.get("format") == CHECKPOINT_FORMAT):
        return build_timm_backbone(arch, crop, state=payload, where=str(path))
    backbone, channels = build_timm_backbone(arch, crop)
    try:
        backbone.load_state_dict(_checkpoint_backbone(payload, path, arch, crop), strict=True)
    except RuntimeError as e:
        raise ColonMapperError(
            f"{pretrained}: backbone weights do not fit {arch} up to {crop} ({str(e).splitlines()[0][:160]})"
        ) from None
    return backbone, channels


def freeze_backbone(backbone: nn.Sequential, up_to: str | None, freeze_bn: bool, arch: str) -> None:
    """Freeze children up to and including ``up_to`` (paper: layer1; ``blocksN`` / ``featN`` for timm backbones);
    optionally fix their BN statistics."""
    if not up_to or up_to == "none":
        return
    if is_timm_arch(arch):
        for frozen in freeze_timm(backbone, arch, up_to):
            if freeze_bn:
                fix_bn_statistics(frozen)
        return
    if up_to not in LAYER_INDEX:
        raise ColonMapperError(f"freeze '{up_to}': expected none or one of {', '.join(LAYER_INDEX)} for {arch}")
    last = LAYER_INDEX[up_to]
    for i, child in enumerate(backbone.children()):
        if i <= last:
            for p in child.parameters():
                p.requires_grad_(False)
            if freeze_bn:
                fix_bn_statistics(child)


def fix_bn_statistics(module: nn.Module) -> None:
    """Every BatchNorm inside ``module`` keeps its running statistics while training (``DescriptorNet.train`` keeps
    them in eval mode); their scale and shift still learn unless frozen."""
    for m in module.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.frozen_stats = True


def effective_freeze(config: dict) -> str:
    """What to freeze: ``config['freeze']`` only when the backbone starts from pretrained weights.

    The paper freezes layer1 because it holds ImageNet features; frozen at a random initialisation it would
    only keep noise, so a model without pretrained weights trains every layer.
    """
    config = model_settings(config)
    freeze = config["freeze"] or "none"
    return freeze if config["pretrained"] not in ("none", None) else "none"


class GeM(nn.Module):
    """Generalized-mean pooling with a learnable exponent p.

    ``prenorm``: L2-normalise each local feature first, as the visual geo-localization benchmark (and so
    ColonMapper's release) does; cirtorch (Radenović et al., Morlana et al. 2021) pools raw features.
    """

    def __init__(self, p: float = 3.0, eps: float = 1e-6, prenorm: bool = True):
        super().__init__()
        self.p = nn.Parameter(torch.ones(1) * p)
        self.eps, self.prenorm = eps, prenorm

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.prenorm:
            x = F.normalize(x, dim=1)
        # a mean over H, W (not avg_pool2d with a shape-derived kernel) keeps the graph exportable to ONNX
        return x.clamp(min=self.eps).pow(self.p).mean(dim=(-2, -1)).pow(1.0 / self.p)


class NetVLAD(nn.Module):
    """NetVLAD without a Python loop over clusters: soft-assignment, then one einsum for all residuals."""

    def __init__(self, num_clusters: int = MODEL_DEFAULTS["num_clusters"], dim: int = 1024, alpha: float = 100.0):
        super().__init__()
        self.num_clusters, self.dim, self.alpha = num_clusters, dim, alpha
        self.conv = nn.Conv2d(dim, num_clusters, kernel_size=1, bias=False)
        self.centroids = nn.Parameter(torch.rand(num_clusters, dim))

    def init_params(self, centroids: np.ndarray, descriptors: np.ndarray) -> None:
        """Set centroids and the soft-assignment scale alpha from the centroid similarities (the usual recipe)."""
        c = centroids / np.linalg.norm(centroids, axis=1, keepdims=True)
        d = descriptors / np.linalg.norm(descriptors, axis=1, keepdims=True)
        dots = np.sort(c @ d.T, axis=0)[::-1]
        self.alpha = float(-np.log(0.01) / np.mean(dots[0] - dots[1]))
        self.centroids.data.copy_(torch.from_numpy(centroids).float())
        self.conv.weight.data.copy_(torch.from_numpy(self.alpha * c).float()[:, :, None, None])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.normalize(x, dim=1)
        soft = F.softmax(self.conv(x).flatten(2), dim=1)  # (B, K, HW)
        feats = x.flatten(2)  # (B, D, HW)
        # sum_n a_kn (x_n - c_k) = sum_n a_kn x_n - c_k sum_n a_kn
        vlad = torch.einsum("bkn,bdn->bkd", soft, feats) - self.centroids[None] * soft.sum(-1)[..., None]
        vlad = F.normalize(vlad, dim=2)  # intra-normalisation
        return vlad.flatten(1)


class FeatureMixer(nn.Module):
    """One MixVPR block: an MLP across the spatial positions of each channel's flattened map, with a residual."""

    def __init__(self, positions: int, mlp_ratio: float = 1.0):
        super().__init__()
        hidden = max(1, int(round(positions * mlp_ratio)))
        self.mlp = nn.Sequential(
            nn.LayerNorm(positions), nn.Linear(positions, hidden), nn.ReLU(), nn.Linear(hidden, positions)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.mlp(x)


class MixVPR(nn.Module):
    """MixVPR (Ali-bey et al., WACV 2023): feature maps flattened per channel, mixed by stacked MLPs over all
    positions (a holistic, global receptive field), then projected along channels and along positions to
    ``out_channels x out_rows``. Its MLPs need a fixed map size: the model's input size fixes it."""

    def __init__(
        self, channels: int, positions: int, depth: int = 4, mlp_ratio: float = 1.0, out_channels: int = 256,
        out_rows: int = 4,
    ):  # fmt: skip
        super().__init__()
        self.mix = nn.Sequential(*[FeatureMixer(positions, mlp_ratio) for _ in range(depth)])
        self.channel_proj = nn.Linear(channels, out_channels)
        self.row_proj = nn.Linear(positions, out_rows)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.mix(x.flatten(2))  # (B, C, HW)
        x = self.channel_proj(x.transpose(1, 2)).transpose(1, 2)  # (B, out_channels, HW)
        return F.normalize(self.row_proj(x).flatten(1), dim=1)


class QueryBlock(nn.Module):
    """One BoQ block: a transformer encoder layer refines the local features, and learned queries (after their own
    self-attention) read them by cross-attention."""

    def __init__(self, dim: int, num_queries: int, heads: int):
        super().__init__()
        self.encoder = nn.TransformerEncoderLayer(dim, heads, 4 * dim, dropout=0.0, batch_first=True)
        self.queries = nn.Parameter(torch.randn(1, num_queries, dim) * 0.02)
        self.query_attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.query_norm = nn.LayerNorm(dim)
        self.cross_attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.out_norm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.encoder(x)
        q = self.queries.expand(x.shape[0], -1, -1)
        q = self.query_norm(q + self.query_attn(q, q, q, need_weights=False)[0])
        return x, self.out_norm(self.cross_attn(q, x, x, need_weights=False)[0])


class BoQ(nn.Module):
    """Bag of Queries (Ali-bey et al., CVPR 2024): local features projected to ``dim``, then ``layers`` query blocks;
    every block's query outputs are concatenated and projected to ``rows`` per feature dimension."""

    def __init__(self, channels: int, dim: int = 128, num_queries: int = 16, layers: int = 2, rows: int = 8):
        super().__init__()
        if dim % 32:
            raise ColonMapperError(f"boq_dim={dim}: expected a multiple of 32 (32 dimensions per attention head)")
        self.proj = nn.Conv2d(channels, dim, kernel_size=1)
        self.norm = nn.LayerNorm(dim)
        self.blocks = nn.ModuleList([QueryBlock(dim, num_queries, dim // 32) for _ in range(layers)])
        self.fc = nn.Linear(layers * num_queries, rows)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.norm(self.proj(x).flatten(2).transpose(1, 2))  # (B, HW, dim)
        outs = []
        for block in self.blocks:
            x, out = block(x)
            outs.append(out)
        out = self.fc(torch.cat(outs, dim=1).transpose(1, 2))  # (B, dim, rows)
        return F.normalize(out.flatten(1), dim=1)


def feature_map_size(input_size: tuple[int, int] | list[int], crop: str) -> tuple[int, int]:
    """(h, w) of a ResNet's features at ``crop`` for an input of ``input_size``: each stride-2 stage rounds up."""
    stride_stages = {"layer1": 2, "layer2": 3, "layer3": 4, "layer4": 5}[crop]
    h, w = int(input_size[0]), int(input_size[1])
    for _ in range(stride_stages):
        h, w = (h + 1) // 2, (w + 1) // 2
    return h, w


def _mixvpr(c: dict, channels: int) -> tuple[nn.Module, int]:
    if is_timm_arch(c["arch"]):  # strides of timm's cuts: from one forward of the backbone at the input size
        h, w = _timm_map_size(c)
    else:
        h, w = feature_map_size(c["input_size"], c["crop"])
    out_channels, rows = int(c["mix_out_channels"]), int(c["mix_out_rows"])
    head = MixVPR(channels, h * w, int(c["mix_depth"]), float(c["mix_mlp_ratio"]), out_channels, rows)
    return head, out_channels * rows


def _timm_map_size(c: dict) -> tuple[int, int]:
    backbone, _ = build_timm_backbone(c["arch"], c["crop"])
    with torch.no_grad():
        shape = backbone.eval()(torch.zeros(1, 3, int(c["input_size"][0]), int(c["input_size"][1]))).shape
    return int(shape[-2]), int(shape[-1])


def _boq(c: dict, channels: int) -> tuple[nn.Module, int]:
    dim, rows = int(c["boq_dim"]), int(c["boq_rows"])
    return BoQ(channels, dim, int(c["boq_queries"]), int(c["boq_layers"]), rows), dim * rows


def _gem(c: dict, channels: int) -> tuple[nn.Module, int]:
    return GeM(float(c["gem_p"]), prenorm=bool(c["gem_prenorm"])), channels


def _netvlad(c: dict, channels: int) -> tuple[nn.Module, int]:
    return NetVLAD(int(c["num_clusters"]), channels), channels * int(c["num_clusters"])


#: name -> ``build(model settings, backbone channels) -> (module, descriptor dim)``. A new aggregation is one
#: module (B, C, H, W) -> (B, D) and one entry here (docs/architecture.md).
AGGREGATIONS: dict[str, Callable[[dict, int], tuple[nn.Module, int]]] = {
    "gem": _gem,
    "netvlad": _netvlad,
    "mixvpr": _mixvpr,
    "boq": _boq,
}


PROJECTIONS = ("none", "linear")
#: rolls a descriptor is averaged over at describe time: 1 (none), 2 (0 / 180 degrees), 4 (quarter turns)
VIEWS = (1, 2, 4)


def check_views(views: int, input_size: tuple[int, int]) -> int:
    """``views`` as an int, or an error when it is not one of :data:`VIEWS` or quarter turns meet a non-square input."""
    if isinstance(views, bool) or not isinstance(views, (int, np.integer)) or int(views) not in VIEWS:
        raise ColonMapperError(f"views {views}: expected one of {', '.join(map(str, VIEWS))}")
    if int(views) == 4 and int(input_size[0]) != int(input_size[1]):
        raise ColonMapperError(f"views 4 (quarter turns) needs a square input_size, got {list(input_size)}")
    return int(views)


def set_views(model: "DescriptorNet", views: int) -> None:
    """Describe at ``views`` rolls from now on (the weights are unchanged; the fingerprint follows the views)."""
    model.views = check_views(views, model.input_size)
    model.config["views"] = model.views


class DescriptorNet(nn.Module):
    """RGB in [0, 1] (B, 3, H, W) -> (B, D) L2-normalised descriptors, with the checkpoint's own preprocessing."""

    def __init__(self, config: dict):
        super().__init__()
        self.config = dict(config)
        c = model_settings(self.config)
        self.backbone, channels = build_backbone(c["arch"], c["crop"], c["pretrained"])
        freeze_backbone(self.backbone, effective_freeze(c), bool(c["freeze_bn"]), c["arch"])
        if c["bn_statistics"] not in ("train", "fixed"):
            raise ColonMapperError(f"bn_statistics '{c['bn_statistics']}': expected train or fixed")
        if c["bn_statistics"] == "fixed":  # every BatchNorm keeps the start's running statistics while training
            fix_bn_statistics(self.backbone)
        if c["aggregation"] not in AGGREGATIONS:
            raise ColonMapperError(f"aggregation '{c['aggregation']}': expected one of {', '.join(AGGREGATIONS)}")
        self.aggregation, dim = AGGREGATIONS[c["aggregation"]](c, channels)
        self.projection = None
        if c["projection"] not in PROJECTIONS:
            raise ColonMapperError(f"projection '{c['projection']}': expected one of {', '.join(PROJECTIONS)}")
        if c["projection"] == "linear":
            self.projection = nn.Linear(dim, int(c["out_dim"]))
            dim = int(c["out_dim"])
        self.channels, self.dim = channels, dim
        size = c["input_size"]
        self.input_size = (int(size[0]), int(size[1]))
        self.views = check_views(c["views"], self.input_size)
        self.register_buffer("mean", torch.tensor(c["mean"]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(c["std"]).view(1, 3, 1, 1), persistent=False)
        mask = c.get("mask")
        self.register_buffer(
            "mask", None if mask is None else torch.tensor(np.asarray(mask, np.float32))[None, None], persistent=False
        )

    def train(self, mode: bool = True) -> "DescriptorNet":
        super().train(mode)
        for m in self.backbone.modules():
            if getattr(m, "frozen_stats", False):
                m.eval()
        return self

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        if images.ndim != 4 or images.shape[1] != 3:
            raise ColonMapperError(f"expected images of shape (B, 3, H, W), got {tuple(images.shape)}")
        x = images.float()
        if tuple(x.shape[-2:]) != self.input_size:
            x = F.interpolate(x, size=self.input_size, mode="bilinear", align_corners=False, antialias=True)
        if self.mask is not None:
            x = x * F.interpolate(self.mask, size=self.input_size, mode="nearest")
        return (x - self.mean) / self.std

    def features(self, images: torch.Tensor) -> torch.Tensor:
        return self.backbone(self.preprocess(images))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = self.preprocess(images)
        if self.views == 1 or self.training:  # training sees one roll per sample: its augmentation rolls them
            return self._describe(x)
        # the mean of the descriptors of the input turned by multiples of 360 / views degrees, one batched pass
        turns = [torch.rot90(x, k * 4 // self.views, dims=(2, 3)) for k in range(self.views)]
        d = self._describe(torch.cat(turns)).view(self.views, x.shape[0], -1)
        return F.normalize(d.sum(0), dim=1)

    def _describe(self, x: torch.Tensor) -> torch.Tensor:
        d = self.aggregation(self.backbone(x))
        if self.projection is not None:
            d = self.projection(d)
        return F.normalize(d, dim=1)


def init_netvlad(
    model: DescriptorNet,
    images: torch.Tensor | list,
    num_descriptors: int = 50000,
    seed: int = load_conf("common", "seed"),
    batch_size: int = 16,
) -> None:
    """k-means (faiss) on backbone features of training images, then NetVLAD.init_params."""
    if not isinstance(model.aggregation, NetVLAD):
        raise ColonMapperError("init_netvlad: model does not use NetVLAD")
    model.eval()
    feats = []
    with torch.no_grad():
        for i in range(0, len(images), batch_size):
            batch = images[i : i + batch_size]
            batch = torch.stack(list(batch)) if isinstance(batch, list) else batch
            f = F.normalize(model.features(batch.to(next(model.parameters()).device)), dim=1)
            feats.append(f.permute(0, 2, 3, 1).reshape(-1, f.shape[1]).cpu().numpy())
    x = np.concatenate(feats).astype(np.float32)
    rng = np.random.default_rng(seed)
    if len(x) > num_descriptors:
        x = x[rng.choice(len(x), num_descriptors, replace=False)]
    k = model.aggregation.num_clusters
    if len(x) < k:
        raise ColonMapperError(f"init_netvlad: {len(x)} local features for {k} clusters; give more images")
    km = faiss.Kmeans(x.shape[1], k, niter=50, verbose=False, seed=seed)
    km.train(x)
    model.aggregation.init_params(km.centroids, x)
