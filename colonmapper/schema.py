"""Typed, range-checked options: every command's config is checked against these rules before any work.

A rule names a dotted key; a command whose config has the key gets it checked, one without it is not concerned.
A violation is one line naming the key, the value and what is allowed (exit 2), never a traceback or a run on a
value that means nothing (``overwrite=no`` is not yes, ``filter.alpha=1.5`` is not a probability).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from importlib.resources import files
from typing import Any

from omegaconf import OmegaConf

from .conf import load_conf, merge_conf
from .errors import ColonMapperError
from .runtime import PRECISIONS

#: mining choices (colonmapper.mining uses them; here so that checking options does not import mining's stack)
POSITIVE_MODES = ("easy", "semihard", "hard", "random")
POSITIVE_SOURCES = ("any", "other")
NEGATIVE_SOURCES = ("same", "other", "both")
#: the Bayes filter's choices (colonmapper.localization imports them from here, the one list of each)
DECISIONS = ("p_sum", "posterior", "window_mode")
LIKELIHOODS = ("paper", "calibrated", "tempered", "rank")
REJECT_RULES = ("max", "top3")
TRANSITIONS = ("fixed", "fitted")


@dataclass(frozen=True)
class Rule:
    """``kind``: bool | int | float | choice; ``lo``/``hi`` bounds (``lo_open``/``hi_open`` exclude them);
    ``null``: None allowed; ``choices`` for ``choice``."""

    kind: str
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    null: bool = False
    choices: tuple[str, ...] = ()

    def allowed(self) -> str:
        if self.kind == "bool":
            what = "true or false"
        elif self.kind == "choice":
            what = "one of " + ", ".join(self.choices)
        else:
            what = "an integer" if self.kind == "int" else "a finite number"
            if self.lo is not None and self.hi is not None:
                what += f" in {'(' if self.lo_open else '['}{self.lo}, {self.hi}{')' if self.hi_open else ']'}"
            elif self.lo is not None:
                what += f" {'>' if self.lo_open else '>='} {self.lo}"
            elif self.hi is not None:
                what += f" {'<' if self.hi_open else '<='} {self.hi}"
        return what + (", or null" if self.null else "")

    def ok(self, v: Any) -> bool:
        if v is None:
            return self.null
        if self.kind == "bool":
            return isinstance(v, bool)
        if self.kind == "choice":
            return isinstance(v, str) and v in self.choices
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return False
        if self.kind == "int" and not float(v).is_integer():
            return False
        if not math.isfinite(float(v)):
            return False
        if self.lo is not None and (v <= self.lo if self.lo_open else v < self.lo):
            return False
        if self.hi is not None and (v >= self.hi if self.hi_open else v > self.hi):
            return False
        return True


def B(**kw) -> Rule:
    return Rule("bool", **kw)


def I(lo=None, hi=None, **kw) -> Rule:  # noqa: E743 (short names keep the table below readable)
    return Rule("int", lo, hi, **kw)


def F(lo=None, hi=None, **kw) -> Rule:
    return Rule("float", lo, hi, **kw)


#: dotted key -> rule, for every command whose config has the key
RULES: dict[str, Rule] = {
    # every command
    "overwrite": B(),
    "verbose": B(),
    "seed": I(0),
    # the Bayes filter (localize, suite)
    "filter.alpha": F(0, 1, hi_open=True),
    "filter.m": I(0),
    "filter.top_k": I(1),
    "filter.rest": F(0, 1, lo_open=True),
    "filter.score_threshold": F(null=True),
    "filter.low_score": F(0, 1, lo_open=True, null=True),
    "filter.likelihood": Rule("choice", choices=(*LIKELIHOODS, "auto")),
    "filter.tau": F(0, lo_open=True, null=True),
    "filter.likelihood_floor": F(0, 1, lo_open=True),
    "filter.reject_k": I(1),
    "filter.w": I(0),
    "filter.p_sum_threshold": F(0, 1),
    "filter.decision": Rule("choice", choices=DECISIONS),
    "filter.transition": Rule("choice", choices=TRANSITIONS),
    "si_threshold": F(null=True),
    "si_reject": Rule("choice", choices=REJECT_RULES),
    "thresholds": Rule("choice", choices=("checkpoint", "paper")),
    "hloc_pairs": I(0),
    # mapping
    "mapping.n_skip": I(0),
    "mapping.max_images": I(1),
    "mapping.min_images": I(1),
    "mapping.min_matches": I(0, null=True),
    "mapping.s_skip": F(-1, 1, null=True),
    "mapping.min_frame_gap": I(0),
    "mapping.keep_last_node": B(),
    # training
    "model.bn_statistics": Rule("choice", choices=("train", "fixed")),
    "model.freeze_bn": B(),
    "model.views": I(1, 4),  # 1, 2 or 4: the network refuses 3
    "views": I(1, 4, null=True),  # export
    "train.views": I(1, 4),  # demo
    "train.epochs": I(1),
    "train.batch_size": I(1),
    "train.margin": F(0, lo_open=True),
    "train.loss": Rule("choice", choices=("triplet", "multisimilarity")),
    "train.ms_alpha": F(0, lo_open=True),
    "train.ms_beta": F(0, lo_open=True),
    "train.ms_base": F(-1, 1),
    "train.patience": I(1),
    "train.validate_start": B(),
    "train.cpu_autocast": Rule("choice", choices=("auto", "float32", "bfloat16")),
    "train.cpu_layout": Rule("choice", choices=("channels_last", "contiguous")),
    "precision": Rule("choice", choices=PRECISIONS),
    # paired intervals (eval, suite, demo: conf/bootstrap.yaml), checked before any frame is described
    "bootstrap.samples": I(1, 100_000),
    "bootstrap.block": I(1),
    "bootstrap.level": F(0, 1, lo_open=True, hi_open=True),
    "bootstrap.seed": I(0),
    # faiss search (localize: conf/index.yaml); true / false are not numbers
    "index.kind": Rule("choice", choices=("auto", "exact", "flat", "ivf", "hnsw")),
    "index.k": I(1),
    "index.crossover": I(1),
    "index.ivf.nprobe": I(1),
    "index.ivf.train_size": I(1),
    "index.hnsw.m": I(2),
    "index.hnsw.ef_construction": I(1),
    "index.hnsw.ef_search": I(1),
    "optim.lr": F(0, lo_open=True),
    "mining.queries_per_epoch": I(1),
    "mining.remine_every": I(1),
    "mining.neg_pool": I(1),
    "mining.num_negatives": I(1),
    "mining.pos_pool": I(1),
    "mining.positive": Rule("choice", choices=POSITIVE_MODES),
    "mining.positive_source": Rule("choice", choices=POSITIVE_SOURCES),
    "mining.labelled_share": F(0, 1, null=True),
    "mining.negatives.source": Rule("choice", choices=NEGATIVE_SOURCES),
    "mining.gt_min_overlap": I(0, 100),
    "mining.min_shared_points": I(1),
    # extraction, evaluation, benchmarks
    "batch_size": I(1),
    "overlap": F(0, 1, lo_open=True),
    "min_frame_gap": I(0),
    "queries_per_cluster": I(1),
    "input_size": I(32, null=True),
    # calibration, linking
    "calibration.floor": F(0, 0.5, lo_open=True, hi_open=True),
    "calibration.bins": I(2),
    "calibration.node_size": I(1),
    "calibration.max_frames": I(2),
    "calibration.max_total_frames": I(2),
    "calibration.max_scores": I(20),
    "calibration.max_tau_queries": I(5),
    "calibration.s_skip_quantile": F(0, 1),
    "calibration.min_pairs": I(1),
    "calibration.node_frames": I(1),
    "calibration.query_step": I(1),
    "calibration.min_gap": I(0),
    "link.threshold": F(0, 1),
    "link.verify": B(),
    "link.temporal_prior": B(),
    "link.mirror_prior": B(),
    "link.weights.descriptor": F(0),
    "link.weights.verification": F(0),
    "link.weights.temporal": F(0),
    "link.weights.mirror": F(0),
    "link.weights.alignment": F(0),
    "link.alignment": B(),
    "link.temporal_gap": I(1),
    "link.temporal_full": I(0),
    "link.run_gap": I(1),
    "link.anchor_threshold": F(0, 1),
    "link.alignment_sigma": F(0, 1, lo_open=True),
    "into_covis": B(),
    "link.positive_inliers": I(0),
    "link.positive_radius": I(0),
    # live
    "every": I(1),
    "realtime": B(),
    # bounds the clock can take (a timestamp past year 9999 overflows; 1e-12 fps is one frame per 30000 years)
    "source_fps": F(1e-3, 1e4, null=True),
    "stall_timeout": F(0, 86400, lo_open=True),
    "max_frames": I(1, null=True),
    "allow_stretch": B(),
    "pipeline": B(),
    "loop.min_gap": I(1),
    "loop.min_matches": I(0, null=True),
    "loop.match_factor": F(0, lo_open=True),
    "loop.candidates": I(0),
    "loop.frames": I(1),
    "loop.track_nodes": I(0),
    "loop.track_radius": I(0),
    "loop.track_factor": F(0, lo_open=True),
    "loop.track_frames": I(1),
    "loop.track_slope": F(-1.5, 1.5),  # within the track's bound, localization.online.MAX_TRACK_SLOPE
    "loop.fill": I(0),
    "folder_fps": F(0, lo_open=True),
    "serve": I(1, 65535, null=True),
    "linger": F(0, 86400),
    "warn_drop_rate": F(0, 1),
    "threads": I(1, 256, null=True),
    # label
    "shortlist": I(1),
    "candidates": I(1),
    "port": I(0, 65535),
    "page": B(),
    # view: thumbnail width in pixels (localization/viewer.py checks library calls by this rule too)
    "thumb": I(16, 1024),
    # the phantom
    "explorations": I(1),
    "version": I(1, 2),
    "phantom_version": I(1, 2),
    "validate_localization": B(),
    "phantom.version": I(1, 2),
    "cohort.phantom_version": I(1, 2),
    "frames_per_phase": I(10),
    "fps": F(0, lo_open=True),
    "patients": I(1),
}
#: keys some commands use with another meaning: checked only for these commands
ONLY_FOR: dict[str, tuple[str, ...]] = {
    "explorations": ("phantom", "pretrain"),
    "version": ("phantom",),
    "frames_per_phase": ("phantom", "demo"),
    "fps": ("phantom",),
    "patients": ("pretrain",),
    "batch_size": ("extract",),
    "overlap": ("benchmark",),
    "min_frame_gap": ("benchmark",),
    "input_size": ("eval", "suite"),
    "image_size": ("phantom",),
    "thumb": ("view",),
    "threads": ("live",),
    "shortlist": ("label",),
    "candidates": ("label",),
    "port": ("label",),
    "page": ("label",),
}
RULES["image_size"] = I(32)
#: a matcher's options (conf/matcher/), wherever a command composes its matcher
MATCHER_RULES = {
    "ratio": F(0, 1, lo_open=True),
    "ransac_px": F(0, lo_open=True),
    "max_features": I(8),
    "root": B(),
    "image_size": I(32, null=True),
    "max_keypoints": I(8),
    "filter_threshold": F(0, 1),
    "confidence": F(0, 1),
    "min_matches": I(0, null=True),
}
for _prefix in ("matcher", "link.matcher"):
    for _key, _rule in MATCHER_RULES.items():
        RULES[f"{_prefix}.{_key}"] = _rule
#: the training augmentation (conf/augment/): under ``augment`` for train, ``training.augment`` for pretrain
AUGMENT_RULES: dict[str, Rule] = {
    "enabled": B(),
    "brightness": F(0, 1, hi_open=True),
    "tint": F(0, 1, hi_open=True),
    "contrast": F(0, 1, hi_open=True),
    "gamma": F(0, 1, hi_open=True),
    "specular_p": F(0, 1),
    "specular_max": I(0),
    "blur_p": F(0, 1),
    "blur_sigma": F(0, lo_open=True),
    "roll_deg": F(0, 180),
    "scale": F(0, 1),
}
for _prefix, _command in (("augment", "train"), ("training.augment", "pretrain")):
    for _key, _rule in AUGMENT_RULES.items():
        RULES[f"{_prefix}.{_key}"] = _rule
        ONLY_FOR[f"{_prefix}.{_key}"] = (_command,)  # demo.yaml's train.augment is a switch, not this group
#: pretrain holds train's training options under ``training`` (conf/pretrain.yaml)
for _key in [k for k in RULES if k.split(".")[0] in ("train", "optim", "mining")]:
    RULES[f"training.{_key}"] = RULES[_key]
    ONLY_FOR[f"training.{_key}"] = ("pretrain",)


def _get(conf: Mapping, dotted: str) -> tuple[bool, Any]:
    node: Any = conf
    for part in dotted.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return False, None
        node = node[part]
    return True, node


#: keys holding an image size [height, width] (positive integers): key -> the smallest side allowed
SIZE_KEYS = {"model.input_size": 32, "training.model.input_size": 32, "frame_size": 1}
#: groups whose keys are exactly those of their YAML: a misspelt ``+filter.alhpa=0.1`` is refused by name
CLOSED_GROUPS = {"filter": "filter/default", "mapping": "mapping/default"}
#: start:stop:step with each part optional, start >= 0, step >= 1 (data.labels.subsample_frames reads it)
FRAME_SELECTION = re.compile(r"\d*(:\d*(:(0*[1-9]\d*)?)?)?")
#: keys holding a start:stop:step frame selection
FRAME_SELECTIONS = ("labels_frames",)


def _shown(value: Any) -> str:
    return repr(value) if not isinstance(value, str) else f"'{value}'"


def _check_size(key: str, value: Any, smallest: int) -> None:
    if value is None and key == "frame_size":
        return
    ok = (
        isinstance(value, (list, tuple))
        and len(value) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) and v >= smallest for v in value)
    )
    if not ok:
        raise ColonMapperError(f"{key}={_shown(value)}: expected [height, width], two integers >= {smallest}")


def check_options(conf: Mapping, command: str) -> None:
    """Every rule whose key the command's config holds, then the rules between options; the first violation is
    the error."""
    for key, rule in RULES.items():
        if key in ONLY_FOR and command not in ONLY_FOR[key]:
            continue
        present, value = _get(conf, key)
        if present and not rule.ok(value):
            raise ColonMapperError(f"{key}={_shown(value)}: expected {rule.allowed()}")
    for key, smallest in SIZE_KEYS.items():
        present, value = _get(conf, key)
        if present:
            _check_size(key, list(value) if isinstance(value, (list, tuple)) else value, smallest)
    for key in FRAME_SELECTIONS:
        present, value = _get(conf, key)
        if present and value is not None and not FRAME_SELECTION.fullmatch(str(value).strip()):
            raise ColonMapperError(
                f"{key}: frames='{value}': expected start:stop:step integers (start >= 0, step >= 1)"
            )
    for group, source in CLOSED_GROUPS.items():
        present, value = _get(conf, group)
        if present and isinstance(value, Mapping):
            known = set(load_conf(source))
            unknown = sorted(set(value) - known)
            if unknown:
                raise ColonMapperError(
                    f"{group}.{unknown[0]}: unknown key (expected one of {', '.join(sorted(known))})"
                )
    lo_present, lo = _get(conf, "mapping.min_images")
    hi_present, hi = _get(conf, "mapping.max_images")
    if lo_present and hi_present and lo > hi:
        raise ColonMapperError(
            f"mapping.min_images={lo} > mapping.max_images={hi}: no node could be kept (min_images <= max_images)"
        )


def compose_conf(name: str, overrides: dict | None = None) -> dict:
    """A command's whole config as the CLI composes it, for a library call: ``conf/<name>.yaml`` with its defaults
    list (``common``, each config group's default option under its key, shared files such as ``/index@index``),
    then ``overrides`` merged over it, then checked (colonmapper/schema.py), so that a step called from Python
    takes and refuses what the command does. Hydra's own keys are left out; a ``preset`` is the CLI's."""
    raw = OmegaConf.to_container(OmegaConf.load(files("colonmapper.conf") / f"{name}.yaml"), resolve=False)
    out: dict = {}
    own = {k: v for k, v in raw.items() if k != "defaults"}
    for entry in raw.get("defaults", []) or []:
        if entry == "_self_":
            out = merge_conf(out, own)
            continue
        if isinstance(entry, str):  # a file: `common`, `/bootstrap@_here_`, `/index@index`
            path, _, package = entry.lstrip("/").partition("@")
            part = load_conf(path)
            if path == "common":
                part = {k: v for k, v in part.items() if k != "hydra"}
            out = merge_conf(out, part if package in ("", "_here_") else _nest(package, part))
            continue
        ((group, option),) = entry.items()  # a group's default: `filter: default`, `matcher@link.matcher: sift`
        folder, _, package = group.lstrip("/").partition("@")
        if option is None or folder in ("preset", "hydra") or folder.startswith("override "):
            continue
        out = merge_conf(out, _nest(package or folder, load_conf(f"{folder}/{option}")))
    if "_self_" not in (raw.get("defaults") or []):
        out = merge_conf(out, own)
    conf = merge_conf(out, overrides)
    missing = [k for k, v in conf.items() if v == "???"]
    if missing:
        raise ColonMapperError(f"{name}: missing required key '{missing[0]}' (pass {missing[0]}=...)")
    check_options(conf, name)
    return conf


def _nest(dotted: str, value: dict) -> dict:
    for part in reversed(dotted.split(".")):
        value = {part: value}
    return value
