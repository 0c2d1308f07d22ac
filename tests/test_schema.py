"""Every option typed and range-checked before work: the schema's rules, each one tried with hostile values."""

from __future__ import annotations

import math

import pytest
from hydra import compose, initialize_config_module
from omegaconf import OmegaConf

from colonmapper.cli import COMMANDS, main
from colonmapper.errors import ColonMapperError
from colonmapper.schema import ONLY_FOR, RULES, check_options


def nested(key: str, value) -> dict:
    out: dict = {}
    node = out
    *parents, leaf = key.split(".")
    for p in parents:
        node = node.setdefault(p, {})
    node[leaf] = value
    return out


def bad_values(rule) -> list:
    if rule.kind == "bool":
        return ["no", "yes", 1, None]
    if rule.kind == "choice":
        return ["nonsense", 3] + ([] if rule.null else [None])
    out = ["abc", math.nan, math.inf, True]
    if rule.lo is not None:
        out.append(rule.lo if rule.lo_open else rule.lo - 1)
    if rule.hi is not None:
        out.append(rule.hi if rule.hi_open else rule.hi + 1)
    if rule.kind == "int":
        out.append((rule.lo or 0) + 1.5)
    if not rule.null:
        out.append(None)
    return out


def command_for(key: str) -> str:
    return ONLY_FOR.get(key, ("localize",))[0]


@pytest.mark.parametrize("key", sorted(RULES))
def test_every_rule_refuses_hostile_values_in_one_line_naming_the_key(key):
    rule = RULES[key]
    for bad in bad_values(rule):
        with pytest.raises(ColonMapperError) as e:
            check_options(nested(key, bad), command_for(key))
        msg = str(e.value)
        assert msg.startswith(f"{key}=") and "expected" in msg and "\n" not in msg, msg


@pytest.mark.parametrize("command", [c for c in COMMANDS if c != "covis_suggest"] + ["covis_suggest"])
def test_every_commands_defaults_pass_the_schema(command):
    config = COMMANDS[command][2]
    with initialize_config_module(version_base=None, config_module="colonmapper.conf"):
        cfg = OmegaConf.to_container(compose(config), resolve=False)
    check_options(cfg, config)  # no default is refused


@pytest.mark.parametrize(
    "args, message",
    [
        (["localize", "checkpoint=phantom", "map=m.npz", "sequence=s", "out=o", "overwrite=no"], "overwrite='no'"),
        (["localize", "checkpoint=phantom", "map=m.npz", "sequence=s", "out=o", "filter.w=-1"], "filter.w=-1"),
        (["localize", "checkpoint=phantom", "map=m.npz", "sequence=s", "out=o", "filter.top_k=0"], "filter.top_k=0"),
        (["train", "data.covis=[c.npz]", "out=o", "train.margin=-1"], "train.margin=-1"),
        (["train", "data.covis=[c.npz]", "out=o", "optim.lr=nan"], "optim.lr=nan"),
        (["map", "checkpoint=phantom", "sequence=s", "out=o", "mapping.max_images=0"], "mapping.max_images=0"),
        (["phantom", "out=o", "explorations=0"], "explorations=0"),
        (["benchmark", "query=q", "database=d", "out=b.json", "overlap=2"], "overlap=2"),
        (["calibrate", "checkpoint=phantom", "covis=[c.npz]", "calibration.bins=0"], "calibration.bins=0"),
        # values the schema once let through to the clock, the allocator or cv2
        (["eval", "benchmark=[b.json]", "checkpoints=[phantom]", "out=o", "bootstrap.seed=-1"], "bootstrap.seed=-1"),
        (
            ["eval", "benchmark=[b.json]", "checkpoints=[phantom]", "out=o", "bootstrap.samples=1e12"],
            "bootstrap.samples=1000000000000.0",
        ),
        (["localize", "checkpoint=phantom", "map=m.npz", "sequence=s", "out=o", "index.k=true"], "index.k=True"),
        (
            ["localize", "checkpoint=phantom", "map=m.npz", "sequence=s", "out=o", "index.crossover=true"],
            "index.crossover=True",
        ),
        (["train", "data.covis=[c.npz]", "out=o", "precision=half"], "precision='half'"),
        (["live", "checkpoint=phantom", "source=s", "source_fps=1e-12"], "source_fps=1e-12"),
        (["live", "checkpoint=phantom", "source=s", "stall_timeout=1e300"], "stall_timeout=1e+300"),
        (["live", "checkpoint=phantom", "source=s", "linger=1e300"], "linger=1e+300"),
        (["export", "checkpoint=phantom", "out=o.onnx", "frame_size=big"], "frame_size='big'"),
        (["train", "data.covis=[c.npz]", "out=o", "model.input_size=[0,0]"], "model.input_size=[0, 0]"),
        (["train", "data.covis=[c.npz]", "out=o", "model.input_size=[-64,64]"], "model.input_size=[-64, 64]"),
        (["train", "data.covis=[c.npz]", "out=o", "model.input_size=[64]"], "model.input_size=[64]"),
        # booleans typed, weights non-negative, rules between options, frame selections parsed
        (
            ["map", "checkpoint=phantom", "sequence=s", "out=o", "mapping.keep_last_node=maybe"],
            "keep_last_node='maybe'",
        ),
        (["link", "covis=[c.npz]", "out=o", "link.verify=maybe"], "link.verify='maybe'"),
        (["link", "covis=[c.npz]", "out=o", "link.weights.descriptor=-1"], "link.weights.descriptor=-1"),
        (["link", "covis=[c.npz]", "out=o", "link.matcher.root=yes"], "link.matcher.root='yes'"),
        (["map", "checkpoint=phantom", "sequence=s", "out=o", "matcher.ratio=0"], "matcher.ratio=0"),
        (
            ["map", "checkpoint=phantom", "sequence=s", "out=o", "mapping.min_images=5", "mapping.max_images=2"],
            "mapping.min_images=5 > mapping.max_images=2",
        ),
        (
            ["live", "checkpoint=phantom", "source=s", "mapping.min_images=5", "mapping.max_images=2"],
            "mapping.min_images=5 > mapping.max_images=2",
        ),
        (
            ["localize", "checkpoint=phantom", "map=m.npz", "sequence=s", "out=o", "+filter.alhpa=0.1"],
            "filter.alhpa: unknown key (expected one of alpha,",
        ),
        (
            ["localize", "checkpoint=phantom", "map=m.npz", "sequence=s", "out=o", "labels_frames=x:y"],
            "labels_frames: frames='x:y'",
        ),
    ],
)
def test_bad_options_on_the_command_line_are_one_line_exit_2(tmp_path, capsys, monkeypatch, args, message):
    monkeypatch.chdir(tmp_path)
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert list(tmp_path.iterdir()) == []  # nothing written
