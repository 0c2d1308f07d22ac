"""conf/: the YAML the CLI composes is the one source of the library's defaults."""

from __future__ import annotations

import dataclasses
import inspect
from pathlib import Path

import pytest
from hydra import compose, initialize_config_module

from colonmapper.colmap_covis import default_conf as covis_default
from colonmapper.conf import load_conf
from colonmapper.localization import BayesFilter
from colonmapper.mapping import MapperConfig
from colonmapper.mapping.matchers import MATCHERS
from colonmapper.models.networks import MODEL_DEFAULTS
from colonmapper.phantom import default_conf as phantom_default
from colonmapper.phantom.trajectory import TrajectoryConfig
from colonmapper.train import default_conf as train_default
from colonmapper.train.augment import default_conf as augment_default
from colonmapper.train.calibrate import default_conf as calibrate_default
from colonmapper.train.pretrain import default_conf as pretrain_default


def _compose(name: str, overrides: list[str]) -> dict:
    from omegaconf import OmegaConf

    with initialize_config_module(version_base=None, config_module="colonmapper.conf"):
        return OmegaConf.to_container(compose(name, overrides=overrides))


def test_a_library_call_gets_the_defaults_of_the_cli():
    cli = _compose("train", ["data.covis=[c.npz]", "out=o"])
    for group in ("mining", "optim", "augment", "train"):
        assert train_default[group] == cli[group], group
    assert augment_default == cli["augment"]
    assert calibrate_default == _compose("calibrate", ["checkpoint=c", "covis=[c]"])["calibration"]
    phantom = _compose("phantom", ["out=o"])
    assert phantom_default == {k: v for k, v in phantom.items() if k in phantom_default}
    assert set(phantom) - set(phantom_default) == {"out", "device", "precision", "overwrite", "verbose", "seed"}
    covis = _compose("covis", ["sequences=[s]", "out=o"])
    assert {k: covis_default[k] for k in covis["colmap"]} == covis["colmap"]
    assert covis_default["calibration"] == covis["calibration"] and covis_default["pose_order"] == covis["pose_order"]
    pre = _compose("pretrain", ["out=o"])
    assert pretrain_default == {k: v for k, v in pre.items() if k in pretrain_default}
    # every model option reaches pretraining from the command line (model.bn_statistics=fixed, model.freeze=...)
    assert set(MODEL_DEFAULTS) <= set(_compose("pretrain", ["out=o", "model.bn_statistics=fixed"])["model"])


@pytest.mark.parametrize("name", ["r18_gem", "r18_netvlad", "r50_gem", "r50_netvlad", "r18_mixvpr", "r18_boq"])
def test_every_model_option_composes_the_shared_model_defaults(name):
    model = _compose("train", ["data.covis=[c.npz]", "out=o", f"model={name}"])["model"]
    assert {k: model[k] for k in MODEL_DEFAULTS if k not in ("pretrained", "input_size")} == {
        k: v for k, v in MODEL_DEFAULTS.items() if k not in ("pretrained", "input_size")
    }
    assert model["name"] == name and model["aggregation"] in ("gem", "netvlad", "mixvpr", "boq")


def test_constructor_defaults_are_the_yaml_settings():
    mapping = _compose("map", ["checkpoint=c", "out=o"])["mapping"]
    fields = {f.name: f.default for f in dataclasses.fields(MapperConfig)}
    assert set(fields) == set(mapping)
    assert {k: v for k, v in mapping.items() if v is not None} == {
        k: fields[k] for k in mapping if mapping[k] is not None
    }
    filt = _compose("localize", ["map=m", "sequence=s", "out=o"])["filter"]
    params = inspect.signature(BayesFilter.__init__).parameters
    assert {k: v for k, v in filt.items() if v is not None} == {
        k: params[k].default for k in filt if filt[k] is not None
    }
    traj = _compose("phantom", ["out=o"])["trajectory"]
    assert traj == {f.name: f.default for f in dataclasses.fields(TrajectoryConfig) if f.name in traj}
    for name, cls in MATCHERS.items():
        yaml = _compose("map", ["checkpoint=c", "out=o", f"matcher={name}"])["matcher"]
        ctor = {k: p.default for k, p in inspect.signature(cls.__init__).parameters.items()}
        options = {k for k in ctor if k not in ("self", "mask", "device")}
        assert options <= set(yaml), (name, options - set(yaml))  # every option reachable from the CLI
        assert {k: yaml[k] for k in options} == {k: ctor[k] for k in options}, name


def test_load_conf_composes_within_a_group_and_returns_copies():
    easy, hard = load_conf("mining/easy"), load_conf("mining/hard")
    assert easy == {**hard, "positive": "easy"} and hard["positive"] == "hard"
    assert load_conf("augment/colonoscopy")["specular_max"] == load_conf("augment/none")["specular_max"]
    a = load_conf("train", "train")
    a["epochs"] = -1
    assert load_conf("train", "train")["epochs"] != -1  # a caller's change never leaks into the defaults


def test_step_functions_take_their_options_by_keyword_with_the_yaml_defaults():
    from colonmapper.linking.link import link
    from colonmapper.suite import run_suite
    from colonmapper.train.calibrate import calibrate
    from colonmapper.train.pretrain import pretrain
    from colonmapper.train.trainer import train

    for fn, conf_name, positional, renamed in (
        (link, "link", 2, {}),
        (run_suite, "suite", 2, {}),
        (train, "train", 3, {}),
        (calibrate, "calibrate", 2, {}),
        (pretrain, "pretrain", 2, {}),
    ):
        conf = load_conf(conf_name)
        params = list(inspect.signature(fn).parameters.values())
        assert all(p.kind is p.POSITIONAL_OR_KEYWORD for p in params[:positional]), fn.__name__
        assert all(p.kind is p.KEYWORD_ONLY for p in params[positional:]), fn.__name__
        for p in params[positional:]:
            key = renamed.get(p.name, p.name)
            if key in conf and key not in ("device", "overwrite", "data"):  # data: the inputs, not a setting
                assert p.default == conf[key], (fn.__name__, p.name)  # one source: the YAML


PACKAGE_FOLDERS = ("colonmapper", "data", "phantom", "colmap_covis", "mining", "models", "train", "evaluation",
                   "mapping", "linking", "localization")  # fmt: skip


def shadowed_defaults() -> set[str]:
    """Literals that copy a conf/ YAML value of a key of the same name: parameter defaults (``file function(arg=v)``)
    and ``conf.get("key", v)`` fallbacks (``file:line .get(key, v)``)."""
    import ast

    import yaml

    root = Path(__file__).resolve().parents[1]
    values: dict[str, set[str]] = {}

    def leaves(node, key=""):
        if isinstance(node, dict):
            for k, v in node.items():
                if k != "defaults":
                    leaves(v, str(k))
        elif key:
            values.setdefault(key, set()).add(repr(node))

    for f in (root / "conf").rglob("*.yaml"):
        leaves(yaml.safe_load(f.read_text()) or {})
    found = set()
    for folder in PACKAGE_FOLDERS:
        for f in sorted((root / folder).rglob("*.py")):
            for node in ast.walk(ast.parse(f.read_text())):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    a = node.args
                    pos = a.posonlyargs + a.args
                    pairs = list(zip(pos[len(pos) - len(a.defaults) :], a.defaults)) + list(
                        zip(a.kwonlyargs, a.kw_defaults)
                    )
                    for arg, d in pairs:
                        if isinstance(d, ast.Constant) and d.value is not None and not isinstance(d.value, bool):
                            if arg.arg in values and repr(d.value) in values[arg.arg] and arg.arg != "device":
                                found.add(f"{f.relative_to(root)} {node.name}({arg.arg}={d.value!r})")
                elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "get":
                    # conf.get("key", literal): the same copy, in a body
                    if len(node.args) == 2 and all(isinstance(a, ast.Constant) for a in node.args):
                        key, d = (a.value for a in node.args)
                        if d is not None and not isinstance(d, bool) and repr(d) in values.get(key, ()):
                            found.add(f"{f.relative_to(root)}:{node.lineno} .get({key!r}, {d!r})")
    return found


def test_no_literal_default_copies_a_yaml_value():
    """A default written in conf/ and again as a literal drifts: read it from conf/ (load_conf) instead."""
    found = shadowed_defaults()
    assert not found, f"literal defaults copying conf/ values: {sorted(found)}"


@pytest.mark.parametrize("name", ["localize", "map", "link", "eval", "live", "demo", "suite", "label", "covis"])
def test_compose_conf_is_what_the_cli_composes(name):
    """A library call composes a command's config as Hydra does: the same keys and values, group defaults included."""
    from omegaconf import OmegaConf

    from colonmapper.schema import compose_conf

    with initialize_config_module(version_base=None, config_module="colonmapper.conf"):
        cli = OmegaConf.to_container(compose(name), resolve=False)
    cli.pop("hydra", None)
    required = sorted(OmegaConf.missing_keys(OmegaConf.create(cli)))
    given = {k: "x" for k in required}  # values for the ??? keys, as a caller gives them
    for k in required:
        cli[k] = "x"
    assert compose_conf(name, given) == cli


def test_a_library_step_refuses_what_the_command_refuses(tmp_path):
    from colonmapper.errors import ColonMapperError
    from colonmapper.localization.step import localize

    with pytest.raises(ColonMapperError, match=r"filter.alpha=1.5: expected a finite number in \[0, 1\)"):
        localize(tmp_path / "map.npz", tmp_path, tmp_path / "out", {"filter": {"alpha": 1.5}})
    assert not (tmp_path / "out").exists()  # refused before any work


def test_export_and_convert_take_their_config_and_refuse_what_the_command_refuses(tmp_path):
    from colonmapper.errors import ColonMapperError
    from colonmapper.mapping.convert import convert
    from colonmapper.models.export import export

    with pytest.raises(ColonMapperError, match="views=9"):
        export(tmp_path / "model.pt", tmp_path / "out.pt", {"views": 9})
    with pytest.raises(ColonMapperError, match="format must be auto"):
        export(tmp_path / "model.pt", tmp_path / "out.pt", {"format": "jpeg"})
    with pytest.raises(ColonMapperError, match="missing.pkl: file not found"):
        convert(tmp_path / "missing.pkl", tmp_path / "map.npz")
    assert not (tmp_path / "out.pt").exists() and not (tmp_path / "map.npz").exists()
