"""``colonmapper <command> [key=value ...]``: one console script, every command a Hydra app."""

from __future__ import annotations

import csv
import errno
import importlib
import json
import os
import shutil
import sys
import tempfile
import traceback
from pathlib import Path

from . import __version__
from .errors import ColonMapperError

# command -> (module, function, config name, one-line help)
COMMANDS: dict[str, tuple[str, str, str, str]] = {
    "phantom": ("colonmapper.phantom.cli", "run", "phantom", "render a procedural colon patient with ground truth"),
    "frames": ("colonmapper.data.cli", "run_frames", "frames", "write a video's frames to a folder of images"),
    "covis": (
        "colonmapper.colmap_covis.cli",
        "run",
        "covis",
        "reconstruct sequences with COLMAP and mine covisibility",
    ),
    "covis_suggest": (
        "colonmapper.linking.cli",
        "suggest",
        "covis_suggest",
        "rank candidate cluster links for manual labelling (colonmapper covis suggest)",
    ),
    "link": (
        "colonmapper.linking.cli",
        "run_link",
        "link",
        "link the COLMAP clusters that image the same place (training's cluster_links.csv)",
    ),
    "extract": ("colonmapper.models.cli", "extract", "extract", "extract global descriptors into a store"),
    "convert": ("colonmapper.mapping.convert", "run", "convert", "import a published ColonMapper checkpoint"),
    "export": (
        "colonmapper.models.export",
        "run",
        "export",
        "export a descriptor to ONNX, TorchScript or a checkpoint at other views",
    ),
    "train": ("colonmapper.train.cli", "run", "train", "train a descriptor with triplet loss and mining"),
    "pretrain": (
        "colonmapper.train.cli",
        "run_pretrain",
        "pretrain",
        "train a phantom-pretrained backbone on synthetic patients (no download)",
    ),
    "calibrate": (
        "colonmapper.train.cli",
        "run_calibrate",
        "calibrate",
        "fit a checkpoint's mapping and localization thresholds to its training data",
    ),
    "eval": ("colonmapper.evaluation.cli", "run", "eval", "retrieval mAP / recall@k of checkpoints on benchmarks"),
    "benchmark": ("colonmapper.evaluation.cli", "build", "benchmark", "build a retrieval benchmark file"),
    "label": (
        "colonmapper.linking.cli",
        "run_label",
        "label",
        "label the paper's benchmark by hand on a local page (positives.csv, cluster_links.csv)",
    ),
    "map": ("colonmapper.mapping.cli", "run", "map", "build a topological map from a sequence"),
    "localize": ("colonmapper.localization.cli", "run", "localize", "localize a sequence in a map, with P/R curves"),
    "live": (
        "colonmapper.localization.cli",
        "live",
        "live",
        "localize a video stream as it plays (and grow the map while localizing), with a live page",
    ),
    "view": (
        "colonmapper.localization.cli",
        "view",
        "view",
        "a self-contained HTML page replaying a localization (or showing a map)",
    ),
    "suite": (
        "colonmapper.suite",
        "run",
        "suite",
        "evaluate models on a held-out phantom cohort, with paired bootstrap intervals",
    ),
    "demo": ("colonmapper.demo", "run", "demo", "the whole pipeline on a phantom, with a report"),
}


def _usage() -> str:
    lines = [
        f"colonmapper {__version__}",
        "usage: colonmapper <command> [key=value ...] [--help] [--cfg job] [-m]",
        "",
        "commands:",
    ]
    for name, (_, _, _, doc) in COMMANDS.items():
        if name == "covis_suggest":
            name = "covis suggest"
        lines.append(f"  {name:<14} {doc}")
    lines += [
        "",
        "common keys: device=auto|cpu|cuda|cuda:N|mps  overwrite=false  verbose=false",
        "'colonmapper <command> --help' lists a command's config groups and keys, with what each means;",
        "'colonmapper <command> --hydra-help' is Hydra's own help.",
    ]
    return "\n".join(lines)


MAX_MESSAGE = 400  # characters of an error line: a message quoting a huge input is cut, not printed whole

#: OS errors that are the input's or the machine's, not a bug: one line, exit 2
USER_OS_ERRORS = {errno.ENAMETOOLONG, errno.EACCES, errno.EPERM, errno.ENOSPC, errno.EROFS, errno.ENOTDIR,
                  errno.EISDIR, errno.ELOOP, errno.EDQUOT, errno.ENOENT}  # fmt: skip


def _defaults_list(text: str) -> list:
    """The ``defaults:`` entries of a command's YAML (strings and one-key mappings), read without Hydra."""
    import yaml  # PyYAML comes with Hydra; only --help reads YAML here

    return (yaml.safe_load(text) or {}).get("defaults", []) or []


def _group_key(entry: str) -> tuple[str, str]:
    """A defaults entry ``group@package`` as (its folder in conf/, the key it sets): ``matcher@link.matcher`` is
    conf/matcher/ set as ``link.matcher``."""
    folder, _, package = entry.partition("@")
    return folder.lstrip("/"), package or folder.lstrip("/")


def command_help(cmd: str) -> str:
    """A command's own help: what it does, its config groups with their options, then its keys and every group
    default's keys with the YAML comments that explain them (Hydra's --help lists every group of the package)."""
    from importlib.resources import files

    _, _, config_name, doc = COMMANDS[cmd]
    name = cmd.replace("_", " ")
    conf = files("colonmapper.conf")
    text = (conf / f"{config_name}.yaml").read_text()
    lines = [f"colonmapper {name}: {doc}", "", f"usage: colonmapper {name} key=value ... [--cfg job] [-m]", ""]
    groups = [e for e in _defaults_list(text) if isinstance(e, dict)]
    if groups:
        lines.append("config groups (group=option; a group's keys as group.key=value):")
        for entry in groups:
            ((group, default),) = entry.items()
            folder, key = _group_key(group)
            options = sorted(f.name[:-5] for f in (conf / folder).iterdir() if f.name.endswith(".yaml"))
            lines.append(f"  {key}: {', '.join(options)}  (default: {default or 'none, optional'})")
        lines.append("")
    body = text.split("\n")
    start = next((i for i, line in enumerate(body) if line.startswith("defaults:")), None)
    if start is not None:  # the defaults list was shown as groups above
        end = start + 1
        while end < len(body) and body[end].startswith(("  -", "  #")):
            end += 1
        body = body[:start] + body[end:]
    lines += [f"keys (conf/{config_name}.yaml):", *[f"  {line}" for line in body if line.strip()], ""]
    for entry in groups:
        ((group, default),) = entry.items()
        folder, key = _group_key(group)
        if default and (conf / folder / f"{default}.yaml").is_file() and folder not in ("preset",):
            sub_text = (conf / folder / f"{default}.yaml").read_text()
            sub = sub_text.split("\n")
            lines += [f"keys of {key}={default} (conf/{folder}/{default}.yaml), as {key}.key=value:"]
            lines += [f"  {line}" for line in sub if line.strip() and not line.startswith("# @package")] + [""]
            for inherited in _defaults_list(sub_text):  # e.g. /model_defaults@_here_: the keys every model shares
                if isinstance(inherited, str) and inherited.endswith("@_here_"):
                    base = inherited.lstrip("/").split("@")[0]
                    lines += [f"keys every {key} shares (conf/{base}.yaml), as {key}.key=value:"]
                    shared = (conf / f"{base}.yaml").read_text().split("\n")
                    lines += [f"  {line}" for line in shared if line.strip()] + [""]
    for entry in _defaults_list(text):  # a shared file under a key: /index@index is conf/index.yaml as index.*
        if isinstance(entry, str) and entry.startswith("/") and "@" in entry and not entry.endswith("@_here_"):
            base, key = entry[1:].split("@", 1)
            lines += [f"keys of {key} (conf/{base}.yaml), as {key}.key=value:"]
            lines += [f"  {line}" for line in (conf / f"{base}.yaml").read_text().split("\n") if line.strip()] + [""]
    lines.append("common keys: device=auto|cpu|cuda|cuda:N|mps  overwrite=false  verbose=false  seed=0")
    return "\n".join(lines)


def _one_line(e: BaseException) -> str:
    msg = str(e).strip().splitlines()
    line = msg[0] if msg else type(e).__name__
    return line if len(line) <= MAX_MESSAGE else line[: MAX_MESSAGE - 20] + f"... ({len(line)} characters)"


def _user_error(e: BaseException) -> bool:
    if isinstance(e, (ColonMapperError, FileNotFoundError, csv.Error)):
        return True
    return isinstance(e, OSError) and e.errno in USER_OS_ERRORS


def _override_problem(config_name: str, rest: list[str]) -> str | None:
    """Compose the config with the overrides once before Hydra runs, and say what is wrong with them in one line
    naming the key and what it allows (Hydra's own report is several lines and a hint about HYDRA_FULL_ERROR)."""
    if any(a in ("-m", "--multirun") for a in rest):
        return None  # a sweep's values are lists of choices: Hydra's launcher parses them
    overrides, flags, i = [], [], 0
    while i < len(rest):
        a = rest[i]
        if a in ("--cfg", "-c", "--package", "-p"):  # a flag with a value
            flags.append(a)
            i += 2
            continue
        if a.startswith("-"):
            flags.append(a)
        elif not a.lstrip("+~").startswith("hydra"):
            overrides.append(a)
        i += 1
    if any(f not in ("--cfg", "-c", "--package", "-p", "--resolve") for f in flags):
        return None  # --info, --shell-completion, ...: Hydra's own
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException

    if GlobalHydra.instance().is_initialized():
        GlobalHydra.instance().clear()
    try:
        with initialize_config_module(version_base=None, config_module="colonmapper.conf"):
            compose(config_name, overrides=overrides)
    except HydraException as e:
        problem = _hydra_problem(str(e), overrides)
        if problem.endswith("unknown key"):  # name the keys that are there
            key = problem.split(":")[0]
            parent, _, _ = key.rpartition(".")
            with initialize_config_module(version_base=None, config_module="colonmapper.conf"):
                node = compose(config_name)
            for part in parent.split(".") if parent else []:
                node = node.get(part) if hasattr(node, "get") else None
            if hasattr(node, "keys"):
                problem += f" (expected one of {', '.join(sorted(map(str, node.keys())))}; +{key}=... adds a new one)"
        return problem
    except Exception as e:  # an OmegaConf error while merging (a value of the wrong type): its first line
        return _one_line(e)
    finally:
        GlobalHydra.instance().clear()
    return None


def _hydra_problem(text: str, overrides: list[str]) -> str:
    """Hydra's multi-line error as one line: the override it is about and what would be accepted."""
    import re

    missing = re.search(r"Could not find '([^']+)/([^']+)'", text)
    if missing:
        group, value = missing.groups()
        options = re.findall(r"^\t(\S+)$", text, re.M)
        return (
            f"{group}={value}: expected one of {', '.join(options)}" if options else f"{group}={value}: no such option"
        )
    key = re.search(r"Could not override '([^']+)'", text) or re.search(
        r"Could not append to config\. An item is already at '([^']+)'", text
    )
    if key:
        return f"{key.group(1)}: unknown key"
    bad = next((o for o in overrides if o.split("=", 1)[0] in text or o in text), None)
    if "LexerNoViableAltException" in text or "mismatched input" in text or "token recognition error" in text:
        shown = bad or text.splitlines()[0].split(": ", 1)[-1]
        shown = "".join(c if c.isprintable() else repr(c)[1:-1] for c in shown)  # a newline or RTL mark, as text
        return f"{shown}: cannot be parsed as an override (quote a value with special characters: key='value')"
    return _one_line(Exception(text))


#: hydra/launcher=NAME -> (the Hydra plugin that provides it, the extra that installs it)
LAUNCHERS = {
    "joblib": ("hydra_joblib_launcher", "joblib"),
    "submitit_local": ("hydra_submitit_launcher", "slurm"),
    "submitit_slurm": ("hydra_submitit_launcher", "slurm"),
    "ray": ("hydra_ray_launcher", "ray"),
    "ray_aws": ("hydra_ray_launcher", "ray"),
}


def _launcher_problem(rest: list[str]) -> str | None:
    """One line when ``hydra/launcher=NAME`` names a launcher whose plugin is not installed."""
    from importlib.util import find_spec

    for a in rest:
        if a.startswith("hydra/launcher="):
            launcher = a.split("=", 1)[1]
            if launcher not in LAUNCHERS and launcher != "basic":  # Hydra's own answer is a page of search paths
                return f"{a}: unknown launcher (expected basic, {', '.join(LAUNCHERS)})"
            plugin, extra = LAUNCHERS.get(launcher, (None, None))
            if plugin and find_spec(f"hydra_plugins.{plugin}") is None:  # another plugin's launcher: Hydra's check
                return f"{a}: its Hydra plugin is not installed (pip install 'colonmapper[{extra}]')"
        if a.startswith("hydra.launcher.n_jobs="):
            value = a.split("=", 1)[1]
            # joblib: a positive count, or -1 (every core) and below; 0 makes joblib raise deep in the sweep
            if not (value.lstrip("-").isdigit() and int(value) != 0):
                return f"{a}: expected a positive number of jobs (or -1: one per core)"
    return None


def register_resolvers() -> None:
    """``${name:KEY}``, the last part of the path in key KEY: a sweep's jobs name their outputs after their
    sequence (``out=maps/${name:sequence}``). Registered in the command's process and in each job's (a launcher
    may run a job in another process)."""
    from omegaconf import OmegaConf

    def last_part(key: str, *, _root_) -> str:
        value = OmegaConf.select(_root_, str(key), default=None)
        if value is None or OmegaConf.is_config(value):
            raise ColonMapperError(f"${{name:{key}}}: no key '{key}' holding a path")
        name = Path(str(value).rstrip("/")).name
        if name in ("", ".", ".."):  # `seqA/..` would name the folder above the sweep's outputs
            raise ColonMapperError(f"${{name:{key}}}: {key}={value!r} ends in no folder name; name the sequence itself")
        return name

    if not OmegaConf.has_resolver("name"):
        OmegaConf.register_new_resolver("name", last_part)


SWEEP_RECORDS = "COLONMAPPER_SWEEP_RECORDS"  # the folder where a sweep's failed jobs leave their records


def open_sweep_records() -> Path:
    """A folder for the records of a sweep's failed jobs, named to the jobs by the environment (a launcher's
    processes and Slurm jobs inherit it). In the working directory, which a cluster's jobs share, when it is
    writable; else in the temporary folder (enough for one machine's launchers)."""
    try:
        folder = tempfile.mkdtemp(prefix=".colonmapper-sweep-", dir=os.getcwd())
    except OSError:
        folder = tempfile.mkdtemp(prefix="colonmapper-sweep-")
    os.environ[SWEEP_RECORDS] = folder
    return Path(folder)


def record_failed_job(num: int, overrides: str, code: int) -> None:
    """Called in the job's process: one small JSON file per failed job."""
    folder = os.environ.get(SWEEP_RECORDS)
    if folder:
        (Path(folder) / f"{num}.json").write_text(json.dumps({"num": num, "overrides": overrides, "code": code}))


def read_sweep_records(folder: Path | None) -> list[tuple[int, str, int]]:
    """(job number, its overrides, exit code) of every failed job of the sweep, in job order."""
    if folder is None:
        return []
    rows = [json.loads(f.read_text()) for f in folder.glob("*.json")]
    return sorted((int(r["num"]), str(r["overrides"]), int(r["code"])) for r in rows)


def close_sweep_records(folder: Path | None) -> None:
    if folder is not None:
        shutil.rmtree(folder, ignore_errors=True)
        os.environ.pop(SWEEP_RECORDS, None)


def _command_task(cmd: str, module: str, fn: str, config_name: str, verbose: bool, internal_error: list[bool]):
    """The function Hydra runs for ``cmd``: the composed config checked, then the stage's CLI function called; a
    user's error is one line and exit 2, a bug its traceback and exit 1 (a sweep's job records it instead)."""
    # Hydra and a stage's module load only now: --help, --version and a mistyped command answer at once
    from omegaconf import DictConfig, OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    from .outputs import release_output_dirs
    from .runtime import set_precision, setup_logging
    from .schema import check_options

    name = cmd.replace("_", " ")

    def task(cfg: DictConfig) -> None:
        from hydra.core.hydra_config import HydraConfig  # as above
        from hydra.types import RunMode

        register_resolvers()
        hc = HydraConfig.get()
        sweeping = hc.mode == RunMode.MULTIRUN

        def fail(code: int) -> None:
            # in a sweep, one failing job is reported and the next one runs; alone, it is the exit code. A
            # launcher may run the job in another process or on another machine: its record is a file
            if sweeping:
                record_failed_job(int(hc.job.num), ",".join(hc.overrides.task), code)
                return
            sys.exit(code)

        done: list[bool] = []
        setup_logging(bool(cfg.get("verbose", False)))
        try:
            missing = sorted(OmegaConf.missing_keys(cfg))  # resolves every interpolation, ${name:KEY} too
        except OmegaConfBaseException as e:  # the resolver's own line when it raised one
            line = _one_line(e).replace("ColonMapperError raised while resolving interpolation: ", "")
            print(f"colonmapper {name}: error: {line}", file=sys.stderr)
            return fail(2)
        if missing:
            print(
                f"colonmapper {name}: error: missing required key '{missing[0]}' (pass {missing[0]}=...)",
                file=sys.stderr,
            )
            return fail(2)
        try:
            # every option typed and range-checked before any work (colonmapper/schema.py)
            check_options(OmegaConf.to_container(cfg, resolve=True), config_name)
            if "precision" in cfg:
                set_precision(str(cfg.precision))  # every describer of this command runs at it
            func = getattr(importlib.import_module(module), fn)
            func(cfg)
            done.append(True)
        except KeyboardInterrupt:
            print(f"colonmapper {cmd}: interrupted", file=sys.stderr)
            sys.exit(130)
        except Exception as e:
            if isinstance(e, OmegaConfBaseException) or _user_error(e):
                if verbose:
                    raise
                print(f"colonmapper {name}: error: {_one_line(e)}", file=sys.stderr)
                return fail(2)
            # not the input's fault: the traceback is the report, and exit 1 tells it from bad input (2)
            traceback.print_exc()
            print(
                f"colonmapper {name}: internal error: this is a bug in colonmapper "
                f"{__version__}, not a problem with your input; please report it with the traceback above",
                file=sys.stderr,
            )
            if not sweeping:
                internal_error.append(True)
            return fail(1)
        finally:
            # the next command (or a sweep's next job) may write there; after a failure, replace what this one left
            release_output_dirs(failed=not done)

    task.__name__ = cmd
    return task


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if argv[0] in ("--version", "-V"):
        print(f"colonmapper {__version__}")
        return 0
    cmd, rest = argv[0], argv[1:]
    if cmd == "covis" and rest[:1] == ["suggest"]:
        cmd, rest = "covis_suggest", rest[1:]
    if cmd not in COMMANDS:
        print(f"colonmapper: unknown command '{cmd}' (see 'colonmapper --help')", file=sys.stderr)
        return 2
    if rest[:1] in (["--help"], ["-h"]):
        print(command_help(cmd))
        return 0
    module, fn, config_name, _ = COMMANDS[cmd]
    verbose = any(a in ("verbose=true", "verbose=True", "+verbose=true") for a in rest)

    internal_error: list[bool] = []  # the task's verdict: a bug (exit 1), not bad input (2)
    task = _command_task(cmd, module, fn, config_name, verbose, internal_error)
    import hydra  # only now: --help, --version and a mistyped command answer at once

    name = cmd.replace("_", " ")
    register_resolvers()
    problem = _launcher_problem(rest) or _override_problem(config_name, rest)
    if problem:
        print(f"colonmapper {name}: error: {problem}", file=sys.stderr)
        return 2
    app = hydra.main(version_base=None, config_path="pkg://colonmapper.conf", config_name=config_name)(task)
    saved = sys.argv
    sys.argv = [f"colonmapper {cmd}"] + rest
    records = open_sweep_records() if any(a in ("-m", "--multirun") for a in rest) else None
    try:
        app()
        failed_jobs = read_sweep_records(records)
        if failed_jobs:
            for num, overrides, _ in failed_jobs:
                print(f"colonmapper {name}: sweep job {num} ({overrides}) failed", file=sys.stderr)
            print(f"colonmapper {name}: error: {len(failed_jobs)} sweep job(s) failed (listed above)", file=sys.stderr)
            return 1 if any(code == 1 for *_, code in failed_jobs) else 2
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
        if internal_error:
            return 1
        return 2 if code == 1 else code  # Hydra reports bad overrides with 1: that is bad usage
    finally:
        sys.argv = saved
        close_sweep_records(records)

    return 0


if __name__ == "__main__":
    sys.exit(main())
