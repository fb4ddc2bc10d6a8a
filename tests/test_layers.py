"""The package's layers (docs/design.md, "Layers"): a module imports only modules of its own
layer or of layers below it, at module top or inside a function alike, and the imports at
module top form no cycle. The layers, lowest first:

- base: the errors, the interrupt mechanism, the validation base, and the kernels
  (``lightfall.kernels``, Warp only);
- physics: bodies, the motion table and chains, the phase diagram, the trajectory database;
- assets: the user's files read (bounded), terrain and colliders, wind, USD sources;
- scene: the scene's schema and the population of bodies drawn from it;
- simulation: the simulator (model, state, step);
- output: the USD writer, clips, detach layers, frame sinks, farm chunks, the run pipeline;
- analysis: written files read back, stats, plots, preview and the live view;
- cli: the command line.

A module no layer names fails the test: a new module says where it belongs here.
"""

from __future__ import annotations

import ast
import graphlib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

#: Each layer's modules, lowest first (a trailing ``.*``: the package and every module in it).
LAYERS = {
    "base": ["lightfall", "lightfall.errors", "lightfall.signals", "lightfall.threads", "lightfall.validation", "lightfall.kernels.*",
             "lightfall.usd"],  # lightfall.usd's __init__ only names its modules (loaded on first use)
    "physics": ["lightfall.physics.bodies", "lightfall.physics.primitives", "lightfall.physics.markov", "lightfall.physics.orientation",
                "lightfall.physics.phase", "lightfall.physics.database", "lightfall.simulation.types", "lightfall.physics.regimes"],
    "assets": ["lightfall.shot.assets", "lightfall.shot.usd_source", "lightfall.shot.axes", "lightfall.shot.extent",
               "lightfall.shot.colliders", "lightfall.shot.wind", "lightfall.shot.sources"],
    "scene": ["lightfall.scene.launch", "lightfall.scene.pile", "lightfall.scene.schema", "lightfall.scene.population"],
    "simulation": ["lightfall.simulation.simulator"],
    "output": ["lightfall.output.files", "lightfall.scene.prototypes", "lightfall.output.stage", "lightfall.output.samples",
               "lightfall.output.clips", "lightfall.output.writer", "lightfall.output.detach", "lightfall.output.device",
               "lightfall.output.flatten", "lightfall.output.blender_import", "lightfall.output.sinks", "lightfall.output.farm",
               "lightfall.output.run"],
    "analysis": ["lightfall.analysis.stats", "lightfall.analysis.reader", "lightfall.analysis.plotting", "lightfall.analysis.preview",
                 "lightfall.analysis.view"],
    "cli": ["lightfall.cli", "lightfall.__main__", "lightfall.cli.*"],
}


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
