"""Descriptor networks, NetVLAD, freezing, checkpoints, legacy import, export, extraction store."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from colonmapper.errors import ColonMapperError
from colonmapper.models import (
    DescriptorNet,
    NetVLAD,
    convert_legacy,
    export_onnx,
    export_torchscript,
    global_descriptors,
    init_netvlad,
    load_descriptor,
    load_store,
    save_checkpoint,
)

R18 = {"arch": "resnet18", "input_size": [64, 64], "pretrained": "none"}


def net(**kw) -> DescriptorNet:
    torch.manual_seed(0)
    return DescriptorNet({**R18, "aggregation": "gem", **kw}).eval()


@pytest.mark.parametrize("agg,dim", [("gem", 256), ("netvlad", 256 * 8)])
def test_shapes_and_normalisation(agg, dim):
    m = net(aggregation=agg, num_clusters=8)
    d = m(torch.rand(3, 3, 50, 70))
    assert d.shape == (3, dim) and torch.allclose(d.norm(dim=1), torch.ones(3), atol=1e-5)
    p = net(aggregation=agg, num_clusters=8, projection="linear", out_dim=32)
    assert p(torch.rand(2, 3, 64, 64)).shape == (2, 32)


def test_netvlad_matches_loop_reference():
    torch.manual_seed(1)
    v = NetVLAD(num_clusters=5, dim=16)
    x = torch.randn(2, 16, 4, 6)
    xn = F.normalize(x, dim=1)
    soft = F.softmax(v.conv(xn).flatten(2), dim=1)
    ref = torch.zeros(2, 5, 16)
    for k in range(5):  # the looped formulation of the original implementation
        resid = xn.flatten(2) - v.centroids[k][None, :, None]
        ref[:, k] = (resid * soft[:, k : k + 1]).sum(-1)
    ref = F.normalize(F.normalize(ref, dim=2).flatten(1), dim=1)
    assert torch.allclose(F.normalize(v(x), dim=1), ref, atol=1e-5)


def test_netvlad_init_from_kmeans():
    m = net(aggregation="netvlad", num_clusters=4)
    before = m.aggregation.centroids.detach().clone()
    init_netvlad(m, torch.rand(6, 3, 64, 64), num_descriptors=500)
    c = m.aggregation.centroids.detach()
    assert not torch.allclose(before, c) and m.aggregation.alpha > 0
    w = m.aggregation.conv.weight.detach()[:, :, 0, 0]
    assert torch.allclose(w, m.aggregation.alpha * F.normalize(c, dim=1), atol=1e-4)


def test_freezing_up_to_layer1_and_frozen_bn(tmp_path):
    save_checkpoint(net(), tmp_path / "start.pt")
    m = DescriptorNet(
        {**R18, "aggregation": "gem", "freeze": "layer1", "freeze_bn": True, "pretrained": str(tmp_path / "start.pt")}
    )
    children = list(m.backbone.children())
    assert not any(p.requires_grad for c in children[:5] for p in c.parameters())
    assert all(p.requires_grad for p in children[5].parameters())
    m.train()
    assert not children[1].training and children[5].training  # bn1 frozen, layer2 trains


def test_random_init_freezes_nothing():
    # layer1 frozen at a random initialisation would keep noise: freezing applies to pretrained weights only
    m = DescriptorNet({**R18, "aggregation": "gem", "freeze": "layer1", "pretrained": "none"})
    assert all(p.requires_grad for p in m.parameters())


def test_pretrained_from_own_checkpoint_copies_the_backbone_only(tmp_path):
    torch.manual_seed(5)
    src = DescriptorNet({**R18, "aggregation": "netvlad", "num_clusters": 8})
    save_checkpoint(src, tmp_path / "start.pt")
    m = DescriptorNet({**R18, "aggregation": "gem", "pretrained": str(tmp_path / "start.pt")})
    for (k, a), b in zip(src.backbone.state_dict().items(), m.backbone.state_dict().values()):
        assert torch.equal(a, b), k
    with pytest.raises(ColonMapperError, match=r"start.pt: a resnet18 checkpoint cannot start a resnet50"):
        DescriptorNet({**R18, "arch": "resnet50", "aggregation": "gem", "pretrained": str(tmp_path / "start.pt")})
    with pytest.raises(ColonMapperError, match=r"start.pt: its backbone ends at layer3; this model needs up to layer4"):
        DescriptorNet({**R18, "crop": "layer4", "aggregation": "gem", "pretrained": str(tmp_path / "start.pt")})
    (tmp_path / "junk.pt").write_bytes(b"not torch")
    with pytest.raises(ColonMapperError, match=r"junk.pt: not a loadable weights file"):
        DescriptorNet({**R18, "aggregation": "gem", "pretrained": str(tmp_path / "junk.pt")})


def test_checkpoint_round_trip_and_fingerprint(tmp_path):
    m = net()
    save_checkpoint(m, tmp_path / "m.pt", provenance={"epoch": 3, "val_map": 0.5})
    loaded = load_descriptor(tmp_path / "m.pt")
    x = torch.rand(2, 3, 80, 80)
    assert torch.allclose(m(x), loaded(x), atol=1e-6)
    assert loaded.provenance["epoch"] == 3 and len(loaded.fingerprint) == 16
    other = net(gem_p=2.0)
    with torch.no_grad():
        other.aggregation.p.fill_(2.0)
    save_checkpoint(other, tmp_path / "o.pt")
    assert load_descriptor(tmp_path / "o.pt").fingerprint != loaded.fingerprint
    with pytest.raises(ColonMapperError, match="checkpoint not found"):
        load_descriptor(tmp_path / "missing.pt")
    torch.save({"model_state_dict": {}}, tmp_path / "legacy.pth")
    with pytest.raises(ColonMapperError, match="colonmapper convert"):
        load_descriptor(tmp_path / "legacy.pth")


@pytest.mark.parametrize("agg", ["gem", "netvlad"])
def test_legacy_import_gives_identical_descriptors(tmp_path, agg):
    m = net(aggregation=agg, num_clusters=8, input_size=[64, 64])
    sd = m.state_dict()
    legacy = {f"module.{k}": v for k, v in sd.items() if k.startswith("backbone.")}  # DataParallel prefix
    if agg == "gem":
        legacy["aggregation.1.p"] = sd["aggregation.p"]  # Sequential(L2Norm, GeM, Flatten, L2Norm)
    else:
        legacy["aggregation.centroids"] = sd["aggregation.centroids"]
        legacy["aggregation.conv.weight"] = sd["aggregation.conv.weight"]
    torch.save({"epoch": 10, "model_state_dict": legacy, "best_r5": 0.9}, tmp_path / "best_model.pth")
    convert_legacy(tmp_path / "best_model.pth", tmp_path / "model.pt", arch="resnet18", input_size=(64, 64))
    imported = load_descriptor(tmp_path / "model.pt")
    x = torch.rand(2, 3, 64, 64)
    assert torch.allclose(m(x), imported(x), atol=1e-6)


def test_torchscript_export_parity(tmp_path):
    m = net()
    export_torchscript(m, tmp_path / "m.ts")
    ts = torch.jit.load(str(tmp_path / "m.ts"))
    x = torch.rand(2, 3, 64, 64)
    assert torch.allclose(m(x), ts(x), atol=1e-5)


def test_torchscript_export_resizes_its_frame_size_and_refuses_others(tmp_path):
    m = net()
    export_torchscript(m, tmp_path / "m.ts", frame_size=(80, 96))
    ts = torch.jit.load(str(tmp_path / "m.ts"))
    x = torch.rand(3, 3, 80, 96)
    assert torch.allclose(m(x), ts(x), atol=1e-5)
    # a trace holds one resize branch: another frame size must fail, not give different descriptors
    with pytest.raises(torch.jit.Error, match=r"exported for images of shape \(B, 3, 80, 96\)"):
        ts(torch.rand(1, 3, 64, 64))
    with pytest.raises(ColonMapperError, match="output exists"):
        export_torchscript(m, tmp_path / "m.ts")


@pytest.mark.parametrize("agg", ["gem", "netvlad", "mixvpr", "boq"])
def test_onnx_export_parity_with_onnxruntime(tmp_path, agg):
    import onnxruntime as ort

    m = net(aggregation=agg)
    export_onnx(m, tmp_path / "m.onnx", frame_size=(80, 96))
    session = ort.InferenceSession(str(tmp_path / "m.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["images"]
    for batch in (1, 3):  # the batch axis is dynamic
        x = torch.rand(batch, 3, 80, 96)
        onnx_desc = session.run(["descriptors"], {"images": x.numpy()})[0]
        assert onnx_desc.shape == (batch, m.dim)
        np.testing.assert_allclose(onnx_desc, m(x).detach().numpy(), atol=1e-5)
        np.testing.assert_allclose(np.linalg.norm(onnx_desc, axis=1), 1.0, atol=1e-5)


def test_onnx_export_without_onnx_names_the_extra(tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "onnxscript", None)  # import of it raises ImportError
    with pytest.raises(ColonMapperError, match=r"onnxscript is missing.*colonmapper\[onnx\]"):
        export_onnx(net(), tmp_path / "m.onnx")
    assert not (tmp_path / "m.onnx").exists()


def test_missing_imagenet_weights_message(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    monkeypatch.setattr(
        torch.hub, "load_state_dict_from_url", lambda *a, **k: (_ for _ in ()).throw(OSError("offline"))
    )
    with pytest.raises(ColonMapperError, match=r"put resnet18-f37072fd.pth in .*checkpoints") as e:
        DescriptorNet({**R18, "aggregation": "gem", "pretrained": "imagenet"})
    # the suggestions are overrides the CLI takes (a bare pretrained=none is refused by Hydra)
    assert "model.pretrained=phantom" in str(e.value) and "(model.pretrained=none)" in str(e.value)


def test_imagenet_weights_load_from_the_cache(tmp_path, monkeypatch):
    import torchvision

    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    (tmp_path / "hub" / "checkpoints").mkdir(parents=True)
    torch.manual_seed(3)
    ref = torchvision.models.resnet18()
    torch.save(ref.state_dict(), tmp_path / "hub" / "checkpoints" / "resnet18-f37072fd.pth")
    m = DescriptorNet({**R18, "aggregation": "gem", "pretrained": "imagenet"})
    assert torch.equal(m.backbone[0].weight, ref.conv1.weight)


def test_extraction_store_is_reused_only_for_the_same_frames(tmp_path, tiny_phantom, monkeypatch):
    import colonmapper.models.extract as ex
    from colonmapper.data import open_sequence

    m = net()
    save_checkpoint(m, tmp_path / "m.pt")
    model = load_descriptor(tmp_path / "m.pt")
    seq = open_sequence(tiny_phantom / "exploration_00", frames="0:40:4")
    ids, d = global_descriptors(model, seq, store=tmp_path / "store.npz", num_workers=0)
    assert ids.tolist() == list(range(0, 40, 4)) and d.shape == (10, 256)
    real = ex.extract_sequence
    calls = []
    monkeypatch.setattr(ex, "extract_sequence", lambda *a, **k: calls.append(a[1].root) or real(*a, **k))
    ids2, d2 = global_descriptors(model, seq, store=tmp_path / "store.npz")
    assert not calls and np.allclose(d2, d)  # the same model and frames: reused
    # the same frame ids of another exploration must not reuse the first one's descriptors
    other = open_sequence(tiny_phantom / "exploration_01", frames="0:40:4")
    _, d3 = global_descriptors(model, other, store=tmp_path / "store.npz")
    assert calls == [other.root] and not np.allclose(d3, d)
    with pytest.raises(ColonMapperError, match="holds descriptors of another model, other frames or another precision"):
        global_descriptors(model, seq, store=tmp_path / "store.npz", replace=False)
    with pytest.raises(ColonMapperError, match="descriptors were made by model"):
        load_store(tmp_path / "store.npz", fingerprint="0" * 16)
    # descriptors of another precision are not reused: the store is described again
    from colonmapper import runtime

    other_precision = "float32" if ex.describe_precision(model) == "bfloat16" else "bfloat16"
    calls.clear()
    monkeypatch.setattr(runtime, "_precision", [other_precision])
    global_descriptors(model, other, store=tmp_path / "store.npz")
    assert calls == [other.root]


def test_bfloat16_describing_gives_float32_unit_descriptors_that_rank_as_float32_does(tiny_phantom, monkeypatch):
    """precision=bfloat16 (auto's choice where the processor has it): channels-last and autocast inside, float32
    L2-normalised rows out, the same neighbours as float32 for nearly every frame (benchmarks/extraction_speed.py
    measures mAP and localization on the validation patients)."""
    from colonmapper import runtime
    from colonmapper.data import open_sequence
    from colonmapper.models import describe_mode

    model = load_descriptor("phantom", "cpu")
    frames = np.stack([img for _, img in open_sequence(tiny_phantom / "exploration_00", frames="0:300:5")])
    described = {}
    for precision in ("float32", "bfloat16"):
        monkeypatch.setattr(runtime, "_precision", [precision])
        assert describe_mode(model) == (True, None if precision == "float32" else torch.bfloat16)
        described[precision] = global_descriptors(model, frames)
    a, b = described["float32"], described["bfloat16"]
    assert b.dtype == np.float32 and np.allclose(np.linalg.norm(b, axis=1), 1, atol=1e-5)
    assert (a * b).sum(1).min() > 0.99 and not np.array_equal(a, b)
    sa, sb = a @ a.T, b @ b.T
    np.fill_diagonal(sa, -1), np.fill_diagonal(sb, -1)
    assert (sa.argmax(1) == sb.argmax(1)).mean() >= 0.9  # the nearest neighbour of nearly every frame unchanged
    with pytest.raises(ColonMapperError, match="precision='half': expected one of auto, float32, bfloat16"):
        runtime.set_precision("half")


def test_global_descriptors_is_one_entry_for_a_frame_a_batch_and_a_sequence(tiny_phantom):
    """A frame described alone, in a batch or with its sequence gets the same descriptor; bad input is refused."""
    from colonmapper.data import open_sequence
    from colonmapper.models.inputs import resize_to_input

    model = net().eval()
    seq = open_sequence(tiny_phantom / "exploration_00", frames="0:12:4")
    ids, by_sequence = global_descriptors(model, seq)
    frames = [seq.read(int(f)) for f in ids]
    alone = np.stack([global_descriptors(model, f) for f in frames])
    batch = global_descriptors(model, np.stack([resize_to_input(f, model.input_size) for f in frames]), batch_size=2)
    assert ids.tolist() == [0, 4, 8] and alone.shape == (3, model.dim)
    assert np.allclose(alone, by_sequence, atol=1e-5) and np.allclose(batch, by_sequence, atol=1e-5)
    with pytest.raises(ColonMapperError, match="expected one .H, W, 3. frame or an .N, H, W, 3. batch"):
        global_descriptors(model, np.zeros((64, 64), np.uint8))
    with pytest.raises(ColonMapperError, match="store= is for a sequence"):
        global_descriptors(model, np.zeros((1, 64, 64, 3), np.uint8), store="x.npz")


def test_nan_weights_give_an_error_not_nan_descriptors():
    from colonmapper.models import global_descriptors

    m = net()
    with torch.no_grad():
        m.backbone[0].weight.fill_(float("nan"))
    with pytest.raises(ColonMapperError, match="NaN or infinite"):
        global_descriptors(m.eval(), np.zeros((2, 64, 64, 3), np.uint8))


def test_export_command_picks_the_format_by_suffix(tmp_path, run_cli):
    import onnxruntime as ort

    m = net()
    save_checkpoint(m, tmp_path / "model.pt")
    x = torch.rand(2, 3, 72, 90)
    for out in ("m.onnx", "m.ts"):
        r = run_cli("export", f"checkpoint={tmp_path / 'model.pt'}", f"out={tmp_path / out}", "frame_size=[72,90]")
        assert r.returncode == 0, r.stderr
        assert f"images (B, 3, 72, 90) in [0, 1] -> descriptors (B, {m.dim})" in r.stdout
    onnx_desc = ort.InferenceSession(str(tmp_path / "m.onnx")).run(None, {"images": x.numpy()})[0]
    np.testing.assert_allclose(onnx_desc, m(x).detach().numpy(), atol=1e-5)
    assert torch.allclose(torch.jit.load(str(tmp_path / "m.ts"))(x), m(x), atol=1e-5)
    before = (tmp_path / "m.ts").read_bytes()
    r = run_cli("export", f"checkpoint={tmp_path / 'model.pt'}", f"out={tmp_path / 'm.ts'}")
    assert r.returncode == 2 and "output exists" in r.stderr
    assert (tmp_path / "m.ts").read_bytes() == before


def test_checkpoint_phantom_names_the_shipped_weights():
    from colonmapper.models import load_descriptor
    from colonmapper.models.describer import open_describer
    from colonmapper.models.networks import phantom_weights

    assert open_describer("phantom", "cpu").fingerprint == load_descriptor(phantom_weights()).fingerprint
    assert load_descriptor("phantom").fingerprint == load_descriptor(phantom_weights()).fingerprint


def test_the_shipped_lite2_start_describes_and_is_calibrated(tiny_phantom):
    """``phantom_effl2``: ImageNet EfficientNet-Lite2 fine-tuned on phantom patients, shipped with its calibrated
    thresholds; it loads without the ImageNet package, describes at 2 views, and is a start for training."""
    from colonmapper.data import open_sequence

    model = load_descriptor("phantom_effl2")
    assert model.config["arch"] == "efficientnet_lite2" and model.config["views"] == 2
    assert model.thresholds["source"] == "calibrated" and model.thresholds["aggregation"] == "gem"
    assert 0.5 < model.thresholds["si_threshold"] < 1.0 and model.thresholds["rank_likelihood"]
    seq = open_sequence(tiny_phantom / "exploration_00", frames="0:6:3")
    _, d = global_descriptors(model, seq)
    assert d.shape == (2, model.dim) and np.allclose(np.linalg.norm(d, axis=1), 1, atol=1e-5)
    start = DescriptorNet({**model.config, "pretrained": "phantom_effl2"})
    shipped, started = model.backbone.state_dict(), start.backbone.state_dict()
    assert shipped.keys() == started.keys() and all(torch.equal(shipped[k], started[k]) for k in shipped)


@pytest.mark.parametrize("agg,dim", [("mixvpr", 256 * 4), ("boq", 128 * 8)])
def test_modern_heads_describe_save_and_train(tmp_path, agg, dim):
    m = net(aggregation=agg)
    x = torch.rand(3, 3, 80, 96)  # resized to the model's input: the heads' fixed map size holds
    d = m(x)
    assert d.shape == (3, dim) == (3, m.dim) and torch.allclose(d.norm(dim=1), torch.ones(3), atol=1e-5)
    save_checkpoint(m, tmp_path / "m.pt")
    assert torch.allclose(load_descriptor(tmp_path / "m.pt")(x), m.eval()(x), atol=1e-6)
    head = [p for p in m.aggregation.parameters()]
    loss = (m.train()(x)[0] @ m(x)[1]).sum()
    loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in head)  # every head weight learns


def test_feature_map_size_rounds_up_like_resnet_strides():
    from colonmapper.models.networks import build_backbone, feature_map_size

    backbone, _ = build_backbone("resnet18", "layer3", "none")
    for size in ((64, 64), (80, 96), (161, 127)):
        assert tuple(backbone(torch.rand(1, 3, *size)).shape[-2:]) == feature_map_size(size, "layer3")


def test_fixed_bn_statistics_keep_the_starts_running_stats_while_training():
    x = torch.rand(4, 3, 64, 64)
    for mode, changes in (("train", True), ("fixed", False)):
        m = net(bn_statistics=mode)
        bn = next(
            mod for mod in m.backbone.modules() if isinstance(mod, torch.nn.BatchNorm2d) and mod.weight.requires_grad
        )
        before = bn.running_mean.clone()
        m.train()(x)
        assert (not torch.equal(before, bn.running_mean)) == changes, mode
        assert bn.weight.requires_grad  # its scale and shift still learn
    with pytest.raises(ColonMapperError, match="bn_statistics 'sometimes'"):
        net(bn_statistics="sometimes")


def test_views_average_the_descriptors_of_turned_inputs_and_change_the_fingerprint(tmp_path):
    import onnxruntime as ort

    one = net()
    x = torch.rand(3, 3, 80, 80)
    with torch.no_grad():
        turned = [one(torch.rot90(one.preprocess(x), k, (2, 3)) * one.std + one.mean) for k in range(4)]
        quarter = net(views=4)
        half = net(views=2)
        np.testing.assert_allclose(half(x).numpy(), F.normalize(turned[0] + turned[2], dim=1).numpy(), atol=1e-5)
        np.testing.assert_allclose(quarter(x).numpy(), F.normalize(sum(turned), dim=1).numpy(), atol=1e-5)
        # a frame and its half turn have one descriptor: what a colonoscope's roll cannot change
        np.testing.assert_allclose(half(x).numpy(), half(torch.rot90(x, 2, (2, 3))).numpy(), atol=1e-5)
        assert not np.allclose(one(x).numpy(), one(torch.rot90(x, 2, (2, 3))).numpy(), atol=1e-3)
    half.train()  # training describes one roll per sample
    assert torch.allclose(half(x), one.train()(x), atol=1e-6)
    half.eval()
    save_checkpoint(half, tmp_path / "half.pt")
    loaded = load_descriptor(tmp_path / "half.pt")
    save_checkpoint(one.eval(), tmp_path / "one.pt")
    assert loaded.views == 2 and loaded.fingerprint != load_descriptor(tmp_path / "one.pt").fingerprint
    export_onnx(loaded, tmp_path / "half.onnx", frame_size=(80, 80))
    session = ort.InferenceSession(str(tmp_path / "half.onnx"), providers=["CPUExecutionProvider"])
    with torch.no_grad():
        np.testing.assert_allclose(session.run(["descriptors"], {"images": x.numpy()})[0], loaded(x).numpy(), atol=1e-5)
    with pytest.raises(ColonMapperError, match="views 3"):
        net(views=3)
    with pytest.raises(ColonMapperError, match="square input_size"):
        net(views=4, input_size=[64, 80])


def test_export_views_writes_a_checkpoint_that_describes_at_those_views_without_stale_thresholds(
    tmp_path, caplog, run_cli
):
    from colonmapper.models.export import export

    m = net()
    save_checkpoint(m, tmp_path / "one.pt", thresholds={"source": "calibrated", "s_skip": 0.9})
    with caplog.at_level("WARNING"):
        w = export(str(tmp_path / "one.pt"), tmp_path / "two.pt", {"format": "checkpoint", "views": 2})
    assert "calibrated at 1 view(s)" in caplog.text and "colonmapper calibrate" in caplog.text
    two = load_descriptor(tmp_path / "two.pt")
    assert (w["views"], two.views, two.thresholds) == (2, 2, None)
    assert w["fingerprint"] == two.fingerprint != load_descriptor(tmp_path / "one.pt").fingerprint
    assert two.provenance["views_from"]["views"] == 1
    x = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        np.testing.assert_allclose(two(x).numpy(), net(views=2)(x).numpy(), atol=1e-6)
    same = export(
        str(tmp_path / "two.pt"), tmp_path / "same.pt", {"format": "checkpoint"}
    )  # views kept, nothing dropped
    assert same["fingerprint"] == two.fingerprint
    cli = ["export", f"checkpoint={tmp_path / 'one.pt'}"]
    for args, message in (
        ([f"out={tmp_path / 'three.pt'}", "format=checkpoint", "views=3"], "views 3: expected one of 1, 2, 4"),
        ([f"out={tmp_path / 'three.pt'}", "format=checkpoint", "frame_size=[64,64]"], "a checkpoint resizes"),
        ([f"out={tmp_path / 'two.pt'}", "format=checkpoint", "views=2"], "output exists"),
    ):
        r = run_cli(*cli, *args)
        assert r.returncode == 2 and message in r.stderr, r.stderr
    assert not (tmp_path / "three.pt").exists()


def test_a_weights_file_of_another_network_or_a_bare_tensor_is_one_line(tmp_path):
    """`model.pretrained=FILE` for a ResNet-18 with a ResNet-50's state dict, or a file holding one tensor: refused
    naming the file, as the EfficientNet path refuses them (not a traceback from load_state_dict)."""
    import torchvision

    torch.save(torchvision.models.resnet50().state_dict(), tmp_path / "r50.pth")
    torch.save(torch.zeros(3), tmp_path / "tensor.pth")
    with pytest.raises(ColonMapperError, match=r"r50.pth: its weights do not fit torchvision's resnet18"):
        DescriptorNet({**R18, "aggregation": "gem", "pretrained": str(tmp_path / "r50.pth")})
    with pytest.raises(
        ColonMapperError, match=r"tensor.pth: not a state dict of resnet18 weights \(it holds a Tensor\)"
    ):
        DescriptorNet({**R18, "aggregation": "gem", "pretrained": str(tmp_path / "tensor.pth")})


def test_describing_folds_batchnorm_into_its_convolutions_without_changing_a_descriptor():
    """inference_model: every Conv2d -> BatchNorm2d pair of a ResNet folded (the model itself untouched), the same
    float32 descriptors, reused until the weights change, never for a model in training mode."""
    from colonmapper import runtime
    from colonmapper.models import describe_images
    from colonmapper.models.extract import inference_model

    torch.manual_seed(0)
    model = DescriptorNet({"arch": "resnet18", "aggregation": "gem", "input_size": [64, 64], "pretrained": "none"})
    model.eval()
    for m in model.modules():  # BatchNorm statistics that are not the identity, so folding has something to do
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.2, 0.2), m.running_var.uniform_(0.5, 2.0), m.weight.data.uniform_(0.5, 1.5)
    folded = inference_model(model)
    assert folded is not model and not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded.modules())
    assert sum(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules()) > 10  # the model keeps its own
    x = torch.rand(4, 3, 64, 64)
    with torch.inference_mode():
        assert torch.allclose(model(x), folded(x), atol=1e-5)
    assert inference_model(model) is folded  # cached
    with torch.no_grad():
        next(model.parameters()).mul_(1.01)  # an optimiser step: the copy is stale
    again = inference_model(model)
    assert again is not folded
    with torch.inference_mode():
        assert torch.allclose(model(x), again(x), atol=1e-5)
    model.train()
    assert inference_model(model) is model  # training BatchNorm uses batch statistics: nothing folds
    model.eval()
    runtime.set_precision("float32")
    try:
        imgs = (np.random.default_rng(0).random((3, 64, 64, 3)) * 255).astype(np.uint8)
        with torch.inference_mode():
            want = F.normalize(model(torch.from_numpy(imgs).permute(0, 3, 1, 2).float() / 255), dim=-1).numpy()
        assert np.allclose(describe_images(model, imgs), want, atol=1e-5)
    finally:
        runtime.set_precision("auto")
