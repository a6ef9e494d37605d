"""The package structure: imports point one way and never in a circle, and every package
lists its public names.

The import graph is read from the sources (every ``import`` and ``from ... import``, at
module level or inside a function), so a cycle hidden in a function body counts too.
"""

import ast
import importlib
import inspect
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: source folder -> installed package (pyproject.toml's package-dir)
PACKAGES = {"heapseg": "heapseg", "imaging": "heapseg.imaging", "model": "heapseg.model", "ptv": "heapseg.ptv",
            "kinematics": "heapseg.kinematics", "species": "heapseg.species",
            "segregation": "heapseg.segregation", "synthetic": "heapseg.synthetic"}
#: heapseg itself imports nothing at run time (its names load lazily, heapseg/__init__.pyi)
LEAF = {"heapseg", "heapseg.errors", "heapseg.io", "heapseg.geometry", "heapseg.frames", "heapseg._jitnotice",
        "heapseg.progress", "heapseg.inputs", "heapseg.outputs", "heapseg.sanity"}
#: what each package may import besides the leaf utilities and itself
ALLOWED = {
    "heapseg.model": set(),
    "heapseg.imaging": set(),
    "heapseg.species": set(),
    "heapseg.kinematics": set(),
    "heapseg.ptv": {"heapseg.species", "heapseg.kinematics", "heapseg.segregation"},
    "heapseg.segregation": {"heapseg.species", "heapseg.kinematics"},
    # synthetic experiments are written in, and checked against, the experiment file's schema
    "heapseg.synthetic": {"heapseg.model", "heapseg.experiment"},
}


def _modules():
    out = {}
    for folder, pkg in PACKAGES.items():
        for p in sorted((ROOT / folder).rglob("*.py")):
            rel = p.relative_to(ROOT / folder).with_suffix("")
            parts = [x for x in rel.parts if x != "__init__"]
            out[".".join([pkg, *parts])] = p
    return out


MODULES = _modules()


def _package_of(mod: str) -> str:
    for pkg in sorted(set(PACKAGES.values()) - {"heapseg"}, key=len, reverse=True):
        if mod == pkg or mod.startswith(pkg + "."):
            return pkg
    return mod  # heapseg's own modules: each its own unit


def _imports(mod: str, path: Path) -> set:
    is_pkg = path.name == "__init__.py"
    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                stem = base[:len(base) - node.level + 1]
                target = ".".join(stem + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            subs = [f"{target}.{a.name}" for a in node.names]
            # the package itself only where a name is not one of its submodules
            names = subs + ([target] if any(n not in MODULES for n in subs) else [])
        else:
            continue
        for n in names:
            if n in MODULES and n != mod:
                out.add(n)
    return out


GRAPH = {m: _imports(m, p) for m, p in MODULES.items()}


def test_there_are_modules_to_check():
    assert len(MODULES) > 60 and any(GRAPH.values())


def test_no_import_cycle_between_modules():
    state, stack, cycles = {}, [], []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for n in GRAPH[m]:
            if state.get(n) == 1:
                cycles.append(stack[stack.index(n):] + [n])
            elif n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in GRAPH:
        if m not in state:
            visit(m)
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


#: a package's command line (cli, __main__) is the application layer, like heapseg.cli: it
#: may call the chain's heapseg.inspect for its ``preview`` command
COMMAND_LINE = (".cli", ".__main__")


@pytest.mark.parametrize("pkg", sorted(ALLOWED))
def test_package_imports_point_one_way(pkg):
    bad = []
    for m, deps in GRAPH.items():
        if _package_of(m) != pkg:
            continue
        if m.endswith(COMMAND_LINE):
            deps = deps - {"heapseg.inspect"}
        for d in deps:
            dp = _package_of(d)
            if dp != pkg and d not in LEAF and dp not in ALLOWED[pkg]:
                bad.append(f"{m} imports {d}")
    assert not bad, bad


def test_leaf_utilities_import_no_package():
    bad = [f"{m} imports {d}" for m in LEAF for d in GRAPH.get(m, ()) if d not in LEAF]
    assert not bad, bad


def test_no_package_imports_the_chain():
    chain = {"heapseg.chain", "heapseg.batch", "heapseg.report", "heapseg.cli"}
    bad = [f"{m} imports {d}" for m, deps in GRAPH.items() if _package_of(m) in ALLOWED
           for d in deps if d in chain]
    assert not bad, bad


@pytest.mark.parametrize("pkg", ["heapseg", "heapseg.ptv", "heapseg.kinematics", "heapseg.species",
                                 "heapseg.segregation"])
def test_dir_lists_every_public_name_and_each_resolves(pkg):
    m = importlib.import_module(pkg)
    names = dir(m)
    assert names and not any(n.startswith("__") for n in names), names
    for n in names:
        getattr(m, n)
    stub = Path(m.__file__).with_suffix(".pyi")
    listed = {a.name for node in ast.parse(stub.read_text()).body if isinstance(node, ast.ImportFrom)
              for a in node.names}
    assert listed <= set(names)


def test_ptv_lists_its_tracking_names():
    import heapseg

    names = set(dir(heapseg.ptv))
    assert {"track_frames", "track", "Tracker", "locate_frame", "load_tracks", "surface_from_positions",
            "train_from_references"} <= names
    assert {"kinematics", "ptv", "species", "segregation", "run_experiment"} <= set(dir(heapseg))


def test_one_kinematics_class_and_distinct_surface_detectors():
    import heapseg

    assert inspect.isclass(heapseg.kinematics.Kinematics)
    assert not hasattr(heapseg.model, "Kinematics")
    assert not hasattr(heapseg.ptv, "detect_surface")
