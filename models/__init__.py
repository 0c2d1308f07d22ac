"""Descriptor models: ResNet backbones, GeM / NetVLAD, checkpoints, export and batched extraction.

Names load on first use (PEP 562): ``colonmapper.models.describer`` and ``.store`` import without torch, so that
``map`` and ``localize`` run from an ONNX file where torch is not installed.
"""

from __future__ import annotations

import importlib

_WHERE = {
    "convert_legacy": "checkpoint",
    "export_onnx": "checkpoint",
    "export_torchscript": "checkpoint",
    "fingerprint": "checkpoint",
    "load_descriptor": "checkpoint",
    "model_fingerprint": "checkpoint",
    "read_checkpoint": "checkpoint",
    "save_checkpoint": "checkpoint",
    "load_store": "store",
    "store_fingerprint": "store",
    "DescriptorNet": "networks",
    "GeM": "networks",
    "NetVLAD": "networks",
    "build_backbone": "networks",
    "freeze_backbone": "networks",
    "init_netvlad": "networks",
    "check_views": "networks",
    "set_views": "networks",
    "open_describer": "describer",
    "global_descriptors": "describer",
    "describe_images": "extract",
    "describe_mode": "extract",
    "aspect_differs": "inputs",
    "resize_to_input": "inputs",
    "describer_device": "describer",
    "is_onnx": "describer",
    "SHIPPED_WEIGHTS": "store",
    "resolve_checkpoint": "store",
    "shipped_file": "store",
    "convert_checkpoint": "checkpoint",
    "set_thresholds": "checkpoint",
    "effective_freeze": "networks",
    "model_settings": "networks",
    "phantom_weights": "networks",
}

__all__ = [*_WHERE, "build_model"]


def __getattr__(name: str):
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)


def build_model(model_conf: dict):
    """A DescriptorNet from a ``conf/model/*.yaml`` dict."""
    return __getattr__("DescriptorNet")(dict(model_conf))
