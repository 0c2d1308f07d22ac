"""Training augmentation for colonoscopy frames: what the light source and the scope do to the same place.

Photometric: brightness, contrast and gamma (the light source's automatic gain and tissue distance), a
per-channel gain (white balance and tissue tint, which differ between two explorations), specular highlights
(wet mucosa facing the light), blur (motion and defocus). Geometric: roll about the optical axis (the scope turns
freely in the colon) and a small zoom. Every image of a triplet gets its own
draw, so the network must match a place across them. All draws come from the torch generator the caller
seeds, which keeps resume exact. ``conf/augment/*.yaml`` choose the settings; ``none`` is the paper's.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from colonmapper.conf import load_conf
from colonmapper.errors import ColonMapperError

default_conf = load_conf("augment/none")  # every key, off: the paper's training


def augment_conf(conf: dict | None) -> dict:
    """``conf`` over the defaults, with unknown keys refused (a typo must not silently disable a part)."""
    conf = dict(conf or {})
    unknown = set(conf) - set(default_conf)
    if unknown:
        raise ColonMapperError(f"augment: unknown key(s) {sorted(unknown)}; expected {sorted(default_conf)}")
    return {**default_conf, **conf}


def _uniform(n: int, lo: float, hi: float, device) -> torch.Tensor:
    return torch.rand(n, device=device) * (hi - lo) + lo


def _gaussian_blur(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """Separable Gaussian blur with a per-image sigma (B,), kernel radius from the largest sigma."""
    radius = max(1, int(math.ceil(3 * float(sigma.max()))))
    t = torch.arange(-radius, radius + 1, device=x.device, dtype=x.dtype)
    k = torch.exp(-0.5 * (t[None] / sigma[:, None].clamp(min=1e-3)) ** 2)
    k = k / k.sum(1, keepdim=True)  # (B, K)
    b, c, h, w = x.shape
    # one grouped convolution per direction: each image (and channel) with its own kernel
    kh = k.repeat_interleave(c, 0)[:, None, None, :]
    kv = k.repeat_interleave(c, 0)[:, None, :, None]
    y = F.pad(x.reshape(1, b * c, h, w), (radius, radius, 0, 0), mode="replicate")
    y = F.conv2d(y, kh, groups=b * c)
    y = F.pad(y, (0, 0, radius, radius), mode="replicate")
    return F.conv2d(y, kv, groups=b * c).reshape(b, c, h, w)


def _specular(x: torch.Tensor, p: float, max_spots: int) -> torch.Tensor:
    """Add up to ``max_spots`` small saturated blobs to a fraction ``p`` of the images."""
    b, _, h, w = x.shape
    dev = x.device
    has = torch.rand(b, device=dev) < p
    if not bool(has.any()) or max_spots < 1:
        return x
    yy = torch.linspace(0, 1, h, device=dev)[None, None, :, None]
    xx = torch.linspace(0, 1, w, device=dev)[None, None, None, :]
    cy, cx = torch.rand(b, max_spots, 1, 1, device=dev), torch.rand(b, max_spots, 1, 1, device=dev)
    r = _uniform(b * max_spots, 0.01, 0.05, dev).view(b, max_spots, 1, 1)
    on = (torch.rand(b, max_spots, 1, 1, device=dev) < 0.6) & has[:, None, None, None]
    spot = torch.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * r**2)) * on
    light = spot.amax(1, keepdim=True)  # (B, 1, H, W)
    return x + (1 - x) * light


def augment(images: torch.Tensor, conf: dict) -> torch.Tensor:
    """Augment a batch of RGB images in [0, 1], (B, 3, H, W), each with its own draw; returns a new tensor."""
    if not conf.get("enabled", False):
        return images
    x = images.float()
    b, dev = x.shape[0], x.device
    if conf["roll_deg"] > 0 or conf["scale"] > 0:
        ang = torch.deg2rad(_uniform(b, -conf["roll_deg"], conf["roll_deg"], dev))
        zoom = _uniform(b, 1.0, 1.0 + conf["scale"], dev)
        cos, sin = torch.cos(ang) / zoom, torch.sin(ang) / zoom
        theta = torch.stack(
            [torch.stack([cos, -sin, torch.zeros_like(cos)], 1), torch.stack([sin, cos, torch.zeros_like(cos)], 1)], 1
        )  # (B, 2, 3)
        grid = F.affine_grid(theta, list(x.shape), align_corners=False)
        x = F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    if conf["blur_p"] > 0:
        sigma = _uniform(b, 0.3, conf["blur_sigma"], dev) * (torch.rand(b, device=dev) < conf["blur_p"])
        if bool((sigma > 0).any()):
            x = _gaussian_blur(x, sigma.clamp(min=1e-3))
    if conf["brightness"] > 0:
        x = x * _uniform(b, 1 - conf["brightness"], 1 + conf["brightness"], dev).view(b, 1, 1, 1)
    if conf["tint"] > 0:  # each channel its own gain: a colour cast the descriptor must not follow
        x = x * _uniform(b * 3, 1 - conf["tint"], 1 + conf["tint"], dev).view(b, 3, 1, 1)
    if conf["contrast"] > 0:
        mean = x.mean(dim=(1, 2, 3), keepdim=True)
        x = (x - mean) * _uniform(b, 1 - conf["contrast"], 1 + conf["contrast"], dev).view(b, 1, 1, 1) + mean
    x = x.clamp(0, 1)
    if conf["gamma"] > 0:
        x = x.clamp(min=1e-6) ** _uniform(b, 1 - conf["gamma"], 1 + conf["gamma"], dev).view(b, 1, 1, 1)
    if conf["specular_p"] > 0:
        x = _specular(x, conf["specular_p"], int(conf["specular_max"]))
    return x.clamp(0, 1)
