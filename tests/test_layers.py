"""The layering of docs/architecture.md as a check: a module imports only from its own layer and the layers below
(lazy imports inside functions included). Import tools cannot read these folders (they are mapped into the
``colonmapper`` package by ``package-dir``), so the imports are read from the source files."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

#: bottom to top; the shared core (colonmapper's own modules but the three at the top, and conf) under every stage
LAYERS: list[tuple[str, ...]] = [
    ("core", "conf"),
    ("data",),
    ("phantom",),
    ("colmap_covis",),
    ("mining",),
    ("models",),
    ("evaluation",),
    ("train",),
    ("mapping",),
    ("linking",),
    ("localization",),
    ("suite", "demo", "cli"),
]
TOP = {"suite", "demo", "cli"}  # modules of colonmapper/ that sit above the stages
STAGES = [s for layer in LAYERS for s in layer if s not in ("core",) and s not in TOP]


def layer_of(unit: str) -> int:
    return next(i for i, layer in enumerate(LAYERS) if unit in layer)


def unit_of_file(path: Path) -> str:
    rel = path.relative_to(ROOT)
    if rel.parts[0] == "colonmapper":
        if len(rel.parts) > 2 and rel.parts[1] in TOP:  # a package on top (colonmapper/suite/)
            return rel.parts[1]
        return path.stem if path.stem in TOP else "core"
    return rel.parts[0]


def unit_of_module(name: str) -> str | None:
    parts = name.split(".")
    if parts[0] != "colonmapper":
        return None
    if len(parts) == 1:
        return "core"
    if parts[1] in STAGES:
        return parts[1]
    return parts[1] if parts[1] in TOP else "core"


def imports(modules: bool = False) -> list[tuple]:
    """(importer unit, imported unit, file, line) of every absolute colonmapper import (``modules``: and the
    imported module's full name)."""
    out = []
    for folder in ["colonmapper", *STAGES]:
        for f in sorted((ROOT / folder).rglob("*.py")):
            for node in ast.walk(ast.parse(f.read_text())):
                names = []
                if isinstance(node, ast.ImportFrom) and node.module and not node.level:
                    names = [node.module]
                elif isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                for n in names:
                    unit = unit_of_module(n)
                    if unit is not None:
                        row = (unit_of_file(f), unit, str(f.relative_to(ROOT)), node.lineno)
                        out.append(row + (n,) if modules else row)
    return out


def upward(found) -> list[str]:
    return [f"{file}:{line}: {a} imports {b}" for a, b, file, line in found if layer_of(b) > layer_of(a)]


def test_no_module_imports_from_a_layer_above_its_own():
    found = imports()
    assert len(found) > 100  # the reader sees the imports
    bad = upward(found)
    assert not bad, "imports against the layers (docs/architecture.md):\n" + "\n".join(bad)


def test_no_two_stages_import_each_other():
    pairs = {(a, b) for a, b, _, _ in imports() if a != b}
    assert not {(a, b) for a, b in pairs if (b, a) in pairs}


def test_the_check_catches_an_upward_import():
    # models/cli.py once imported mapping/public_maps.py, and colmap_covis/link.py mapping and evaluation
    assert upward([("models", unit_of_module("colonmapper.mapping.public_maps"), "models/cli.py", 12)])
    assert upward([("colmap_covis", unit_of_module("colonmapper.evaluation.metrics"), "colmap_covis/link.py", 32)])
    assert not upward([("localization", unit_of_module("colonmapper.models.describer"), "localization/live.py", 1)])
    assert unit_of_module("colonmapper.outputs") == "core" and unit_of_module("colonmapper.demo") == "demo"
    assert layer_of("core") < layer_of("data") < layer_of("mapping") < layer_of("cli")


def test_another_stage_is_used_through_its_package():
    """What a stage offers others is what its ``__init__.py`` exports: no reaching into another's modules."""
    inside = [
        f"{file}:{line}: {mod}"
        for a, b, file, line, mod in imports(modules=True)
        if a != b and b in STAGES and mod != f"colonmapper.{b}"
    ]
    assert not inside, "imports of another stage's modules:\n" + "\n".join(inside)


#: function-level imports of the package's own modules, each for a measured reason (docs/architecture.md, "Lazy
#: imports"): torch stays out of the ONNX path and of ``--help``; a new one needs its reason there and here
LAZY_OWN_IMPORTS = {
    ("colonmapper/cli.py", "_command_task"): 3,  # --help, --version and a mistyped command answer before numpy loads
    ("colonmapper/suite/measure.py", "open_untrained"): 2,  # torch only when the untrained row is asked for
    ("models/describer.py", "open_describer"): 1,  # torch only for a checkpoint (an ONNX file describes without it)
    ("models/describer.py", "_describe_batch"): 1,  # as above
    ("models/describer.py", "_describe_sequence"): 1,  # as above
    ("models/describer.py", "_fingerprint"): 1,  # as above
    ("models/describer.py", "_precision"): 1,  # as above
    ("mapping/build.py", "reextract"): 1,  # torch only for a bare network (ONNX maps need none)
    ("linking/suggest.py", "suggest_links"): 1,  # torch only when a model is asked for
}


def lazy_own_imports() -> dict[tuple[str, str], int]:
    """(file, function) -> how many imports of the package's own modules it makes inside its body."""
    found: dict[tuple[str, str], set[int]] = {}
    for folder in ["colonmapper", *STAGES]:
        for f in sorted((ROOT / folder).rglob("*.py")):
            for fn in ast.walk(ast.parse(f.read_text())):
                if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    continue
                for node in ast.walk(fn):
                    own = (isinstance(node, ast.ImportFrom) and (node.level or (node.module or "").startswith(
                        "colonmapper"))) or (isinstance(node, ast.Import) and any(
                        a.name.startswith("colonmapper") for a in node.names))  # fmt: skip
                    if own:
                        found.setdefault((str(f.relative_to(ROOT)), fn.name), set()).add(node.lineno)
    return {k: len(v) for k, v in found.items()}


def test_function_level_imports_of_own_modules_are_the_listed_ones():
    found = lazy_own_imports()
    assert sum(found.values()) <= 12
    assert found == LAZY_OWN_IMPORTS, "function-level imports of colonmapper modules changed: " + ", ".join(
        f"{f}:{fn} {n}" for (f, fn), n in sorted(set(found.items()) ^ set(LAZY_OWN_IMPORTS.items()))
    )


def test_no_library_function_is_longer_than_80_lines():
    """A function a person must read whole to change is split where its parts have names."""
    long = []
    for folder in ["colonmapper", *STAGES]:
        for f in sorted((ROOT / folder).rglob("*.py")):
            for fn in ast.walk(ast.parse(f.read_text())):
                if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)) and fn.end_lineno - fn.lineno + 1 > 80:
                    long.append(f"{f.relative_to(ROOT)}:{fn.lineno} {fn.name} ({fn.end_lineno - fn.lineno + 1} lines)")
    assert not long, "functions over 80 lines: " + ", ".join(long)


def test_no_step_function_takes_more_than_8_parameters():
    import inspect

    from colonmapper.colmap_covis import reconstruct_all
    from colonmapper.demo import run_demo
    from colonmapper.evaluation import evaluate
    from colonmapper.linking.labelling import label
    from colonmapper.linking.link import link
    from colonmapper.linking.suggest import suggest_links
    from colonmapper.localization import localize
    from colonmapper.localization.live import live
    from colonmapper.mapping import map_canonical, map_sequence
    from colonmapper.mapping.convert import convert
    from colonmapper.models.export import export
    from colonmapper.models.step import extract
    from colonmapper.phantom import generate
    from colonmapper.suite import run_suite
    from colonmapper.train import train
    from colonmapper.train.calibrate import calibrate
    from colonmapper.train.pretrain import pretrain

    steps = [reconstruct_all, run_demo, evaluate, localize, live, map_canonical, map_sequence, convert, label, link,
             suggest_links, export, extract, generate, run_suite, train, calibrate, pretrain]  # fmt: skip
    wide = {f.__name__: n for f in steps if (n := len(inspect.signature(f).parameters)) > 8}
    assert not wide, f"step functions with more than 8 parameters: {wide}"


def test_benchmarks_and_experiments_use_the_stages_packages_only():
    """A benchmark reads a stage through what its package exports (``from colonmapper.mapping import link``), as
    the stages read each other: a reach into a module is a contract the stage never offered."""
    bad = []
    for f in sorted((ROOT / "benchmarks").glob("*.py")) + sorted((ROOT / "experiments").glob("*/*.py")):
        for node in ast.walk(ast.parse(f.read_text())):
            names = [node.module] if isinstance(node, ast.ImportFrom) and node.module else []
            names += [a.name for a in node.names] if isinstance(node, ast.Import) else []
            for n in names:
                parts = n.split(".")
                if parts[0] == "colonmapper" and len(parts) > 2 and parts[1] in STAGES:
                    bad.append(f"{f.relative_to(ROOT)}:{node.lineno}: {n}")
    assert not bad, "benchmarks reaching into a stage's modules:\n" + "\n".join(bad)


def test_every_benchmark_and_experiment_imports():
    """Every name a benchmark imports exists (a renamed export breaks the benchmark, not only its next run), and
    none it takes from a colonmapper package is a module: a step function missing from its package's exports would
    import as its module of the same name (``pretrain``, ``calibrate``) and fail only when called."""
    import importlib.util
    import sys
    import types

    scripts = sorted((ROOT / "benchmarks").glob("*.py")) + sorted((ROOT / "experiments").glob("*/*.py"))
    assert len(scripts) > 30
    saved, modules = list(sys.path), []
    try:
        for f in scripts:
            sys.path[:] = [str(ROOT / "benchmarks"), str(f.parent), *saved]  # _common, and a study's siblings
            spec = importlib.util.spec_from_file_location(f"benchmark_{f.stem}", f)
            module = sys.modules[spec.name] = importlib.util.module_from_spec(spec)  # a dataclass looks itself up
            spec.loader.exec_module(module)
            del sys.modules[spec.name]
            for node in ast.parse(f.read_text()).body:  # the module-level imports: they are its attributes
                if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("colonmapper"):
                    for a in node.names:
                        if isinstance(getattr(module, a.asname or a.name), types.ModuleType):
                            modules.append(f"{f.relative_to(ROOT)}:{node.lineno}: {node.module}.{a.name}")
    finally:
        sys.path[:] = saved
    assert not modules, "names that import a module where a function was meant:\n" + "\n".join(modules)
