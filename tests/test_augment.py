"""Training augmentation and the learning-rate schedule: shapes, ranges, per-image draws, refusals."""

from __future__ import annotations

import math

import pytest
import torch

from colonmapper.errors import ColonMapperError
from colonmapper.train.augment import augment, augment_conf
from colonmapper.train.trainer import lr_factor


def test_disabled_augmentation_is_the_identity():
    x = torch.rand(3, 3, 32, 32)
    assert augment(x, augment_conf({})) is x


def test_each_part_changes_images_within_range():
    torch.manual_seed(0)
    x = torch.rand(4, 3, 48, 48) * 0.8 + 0.1
    for part in (
        {"brightness": 0.3},
        {"tint": 0.1},
        {"contrast": 0.3},
        {"gamma": 0.3},
        {"specular_p": 1.0},
        {"blur_p": 1.0, "blur_sigma": 2.0},
        {"roll_deg": 90.0},
        {"scale": 0.3},
    ):
        y = augment(x, augment_conf({"enabled": True, **part}))
        assert y.shape == x.shape and y.min() >= 0 and y.max() <= 1, part
        assert (y - x).abs().mean() > 1e-3, part


def test_draws_differ_per_image_and_follow_the_seed():
    conf = augment_conf({"enabled": True, "brightness": 0.5, "roll_deg": 180.0})
    x = torch.rand(1, 3, 32, 32).expand(2, -1, -1, -1).contiguous()
    torch.manual_seed(1)
    a = augment(x, conf)
    torch.manual_seed(1)
    b = augment(x, conf)
    assert torch.equal(a, b)  # exact resume needs reproducible draws
    assert not torch.allclose(a[0], a[1])  # the two copies of one image get different draws


def test_tint_casts_a_colour_and_brightness_does_not():
    torch.manual_seed(0)
    x = torch.full((64, 3, 8, 8), 0.5)
    ratio = lambda y: y[:, 0].mean((1, 2)) / y[:, 1].mean((1, 2))  # noqa: E731
    tinted = augment(x, augment_conf({"enabled": True, "tint": 0.1}))
    brighter = augment(x, augment_conf({"enabled": True, "brightness": 0.3}))
    assert torch.allclose(ratio(brighter), torch.ones(64))  # one gain for all channels
    r = ratio(tinted)
    assert r.std() > 0.03 and r.min() >= 0.9 / 1.1 - 1e-6 and r.max() <= 1.1 / 0.9 + 1e-6  # each channel its own


def test_roll_keeps_the_centre_and_blur_keeps_the_mean():
    x = torch.zeros(1, 3, 33, 33)
    x[..., 16, 16] = 1.0
    y = augment(x, augment_conf({"enabled": True, "roll_deg": 180.0}))
    assert y[0, 0, 16, 16] > 0.5  # rotation is about the optical axis (the image centre)
    img = torch.rand(2, 3, 40, 40)
    y = augment(img, augment_conf({"enabled": True, "blur_p": 1.0, "blur_sigma": 2.0}))
    assert torch.allclose(y.mean(), img.mean(), atol=0.02) and y.std() < img.std()


def test_unknown_key_is_refused():
    with pytest.raises(ColonMapperError, match=r"unknown key\(s\) \['rol_deg'\]"):
        augment_conf({"rol_deg": 10})


def test_lr_warmup_then_cosine_decay():
    assert lr_factor(0, 100, "constant", 10) == pytest.approx(0.1)
    assert lr_factor(9, 100, "constant", 10) == pytest.approx(1.0)
    assert lr_factor(50, 100, "constant", 10) == 1.0
    assert lr_factor(10, 100, "cosine", 10, 0.0) == pytest.approx(1.0)
    assert lr_factor(55, 100, "cosine", 10, 0.0) == pytest.approx(0.5)
    assert lr_factor(100, 100, "cosine", 10, 0.1) == pytest.approx(0.1)
    assert math.isclose(lr_factor(200, 100, "cosine", 0, 0.1), 0.1)
    with pytest.raises(ColonMapperError, match="optim.schedule='step'"):
        lr_factor(0, 10, "step")
