"""Descriptor models: ResNet backbones, GeM / NetVLAD, checkpoints, export and batched extraction."""

from .checkpoint import (
    convert_legacy,
    export_onnx,
    export_torchscript,
    fingerprint,
    load_descriptor,
    model_fingerprint,
    read_checkpoint,
    save_checkpoint,
)
from .extract import cached_descriptors, describe_images, extract_sequence, load_store
from .networks import DescriptorNet, GeM, NetVLAD, build_backbone, freeze_backbone, init_netvlad

__all__ = [
    "DescriptorNet",
    "GeM",
    "NetVLAD",
    "build_backbone",
    "freeze_backbone",
    "init_netvlad",
    "save_checkpoint",
    "load_descriptor",
    "read_checkpoint",
    "convert_legacy",
    "export_torchscript",
    "export_onnx",
    "fingerprint",
    "model_fingerprint",
    "extract_sequence",
    "cached_descriptors",
    "describe_images",
    "load_store",
    "build_model",
]


def build_model(model_conf: dict) -> DescriptorNet:
    """A DescriptorNet from a ``conf/model/*.yaml`` dict."""
    return DescriptorNet(dict(model_conf))
