"""The package's layers (docs/design.md §21): each layer is a sub-package of ``lightfall``
(``kernels/`` stays a top-level folder, installed as ``lightfall.kernels``), and a module imports
only modules of its own layer or of layers below it, at module top or inside a function alike;
the imports at module top form no cycle, and imports stand at module top unless they load an
optional library. The layers, lowest first:

- base: the package itself, errors, the interrupt mechanism, host threads, the validation base,
  the per-body random streams, and the kernels (``lightfall.kernels``, Warp only);
- physics (``lightfall/physics/``): bodies, the motion table and chains, the phase diagram, the
  trajectory database, the regimes;
- shot (``lightfall/shot/``): the user's files read (bounded), terrain and colliders, wind, USD sources;
- scene (``lightfall/scene/``): the scene's schema, launches, the pile's settings, prototypes, the population;
- simulation (``lightfall/simulation/``): Model / State, the scene's simulator and its step;
- output (``lightfall/output/``): the USD writer, clips, detach layers, frame sinks, farm chunks, the run pipeline;
- analysis (``lightfall/analysis/``): written files read back, stats, plots, preview and the live view;
- cli (``lightfall/cli/``): the command line.

A module no layer names fails the test: a new top-level module says where it belongs here.
"""

from __future__ import annotations

import ast
import graphlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

#: These read the checkout's source tree: a run against a wheel installed elsewhere (the GPU
#: machine's, benchmarks/gpu_run.sh, which copies only tests/ and benchmarks/) skips them.
pytestmark = pytest.mark.skipif(not (ROOT / "lightfall" / "__init__.py").is_file(),
                                reason="no lightfall source tree beside the tests")

#: Each layer's modules, lowest first (a trailing ``.*``: the package and every module in it).
LAYERS = {
    "base": ["lightfall", "lightfall.errors", "lightfall.signals", "lightfall.threads", "lightfall.validation",
             "lightfall.streams", "lightfall.kernels.*"],
    "physics": ["lightfall.physics.*"],
    "shot": ["lightfall.shot.*"],
    "scene": ["lightfall.scene.*"],
    "simulation": ["lightfall.simulation.*"],
    "output": ["lightfall.output.*"],
    "analysis": ["lightfall.analysis.*"],
    "cli": ["lightfall.cli.*", "lightfall.__main__"],
}

#: The only imports inside functions: optional libraries (plots: matplotlib; the live view:
#: viser, through lightfall.analysis.view) and the Blender importer, which runs under
#: Blender's own Python.
DEFERRED_ALLOWED = {"matplotlib", "lightfall.analysis.view", "pxr"}
DEFERRED_FILES = {"lightfall/output/blender_import.py"}


def modules() -> dict[str, Path]:
    """Every module of the package by its dotted name (``kernels/`` is ``lightfall.kernels``)."""
    out = {}
    for base, prefix in ((ROOT / "lightfall", "lightfall"), (ROOT / "kernels", "lightfall.kernels")):
        for p in base.rglob("*.py"):
            parts = p.relative_to(base).with_suffix("").parts
            name = ".".join((prefix, *parts))
            out[name.removesuffix(".__init__")] = p
    return out


def layer_of(name: str) -> int | None:
    for i, mods in enumerate(LAYERS.values()):
        for m in mods:
            if name == m or (m.endswith(".*") and (name == m[:-2] or name.startswith(m[:-1]))):
                return i
    return None


def imports(path: Path, known: dict) -> tuple[set[str], set[str]]:
    """The package's modules ``path`` imports: (at module top, anywhere)."""
    tree = ast.parse(path.read_text())
    top, every = set(), set()
    in_function = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            in_function.update(id(n) for n in ast.walk(node) if n is not node)
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in known else node.module
                     for a in node.names]
        found = {n for n in names if n in known}
        every |= found
        if id(node) not in in_function:
            top |= found
    return top, every


def test_every_module_has_a_layer():
    missing = sorted(n for n in modules() if layer_of(n) is None)
    assert not missing, f"modules without a layer (add them to LAYERS): {missing}"


def test_lower_layers_never_import_upper_ones():
    known = modules()
    names = list(LAYERS)
    wrong = []
    for name, path in known.items():
        own = layer_of(name)
        for dep in sorted(imports(path, known)[1]):
            theirs = layer_of(dep)
            if own is not None and theirs is not None and theirs > own:
                wrong.append(f"{name} ({names[own]}) imports {dep} ({names[theirs]})")
    assert not wrong, "\n".join(wrong)


def test_no_import_cycle_at_module_top():
    known = modules()
    graph = {name: {d for d in imports(path, known)[0] if d != name} for name, path in known.items()}
    # a package's __init__ is imported before its modules: an edge from a module to its own
    # package is not a cycle
    for name in graph:
        graph[name] = {d for d in graph[name] if not name.startswith(d + ".")}
    graphlib.TopologicalSorter(graph).prepare()  # raises CycleError naming the cycle


def test_every_layer_is_a_folder():
    """The file list shows the layers: every module of a layer above base lives in its folder."""
    for layer, mods in list(LAYERS.items())[1:]:
        for m in (m for m in mods if m.endswith(".*")):
            folder = ROOT / Path(*m.removesuffix(".*").split("."))
            assert (folder / "__init__.py").is_file(), f"layer {layer}: no package folder {folder}"
    stray = sorted(p.name for p in (ROOT / "lightfall").glob("*.py")
                   if layer_of("lightfall." + p.stem) not in (0, None) and p.stem != "__main__")
    assert not stray, f"modules of an upper layer outside its folder: {stray}"


def test_imports_stand_at_module_top():
    """No import is deferred into a function to dodge a cycle: the only deferred imports load an
    optional library (DEFERRED_ALLOWED)."""
    wrong = []
    for base in ("lightfall", "kernels"):
        for p in sorted((ROOT / base).rglob("*.py")):
            rel = p.relative_to(ROOT).as_posix()
            if rel in DEFERRED_FILES:
                continue
            for fn in ast.walk(ast.parse(p.read_text())):
                if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    continue
                for n in ast.walk(fn):
                    if isinstance(n, (ast.Import, ast.ImportFrom)):
                        mods = ([f"{n.module}.{a.name}" for a in n.names] if isinstance(n, ast.ImportFrom)
                                else [a.name for a in n.names])
                        for mod in mods:
                            if not any(mod == a or mod.startswith(a + ".") for a in DEFERRED_ALLOWED):
                                wrong.append(f"{rel}:{n.lineno} imports {mod} inside {fn.name}()")
    assert not wrong, "\n".join(sorted(set(wrong)))


def test_warp_kernels_live_in_kernels():
    """Host code allocates and launches: every ``@wp.kernel``, ``@wp.func`` and ``@wp.struct`` is
    in ``kernels/`` (``lightfall.kernels``)."""
    wrong = []
    for p in sorted((ROOT / "lightfall").rglob("*.py")):
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
                for d in node.decorator_list:
                    f = d.func if isinstance(d, ast.Call) else d
                    if isinstance(f, ast.Attribute) and f.attr in ("kernel", "func", "struct"):
                        wrong.append(f"{p.relative_to(ROOT)}:{node.lineno} {node.name}")
    assert not wrong, "Warp code outside kernels/: " + ", ".join(wrong)
