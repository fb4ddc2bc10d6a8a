"""Hostile scenes through `lightfall run` (not only the parser): generated scene files, each
legal (it must run to a finite output) or with one piece of nonsense in the file or on the
command line (it must be refused with one line per problem, exit 2). Counted: tracebacks, crashes (a worker process killed by a
signal), hangs (a run past its time limit), silent acceptances (nonsense that ran), false
refusals (a legal scene refused) and stray files (temporaries or an output left by a refused
run). Every figure must be 0.

    .venv/bin/python -m benchmarks.fuzz_run [--scenes 1200] [--seed 0] [--workers 2]

Each worker process runs its share of the scenes in-process through ``lightfall.cli.main`` (the
command line's own code path, argument parsing included); the driver restarts a worker that
died after the scene it was on, which counts as a crash. Results: benchmarks/results/cpu-fuzz.json.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

from lightfall.output.farm import chunk_dir

ROOT = Path(__file__).resolve().parents[1]
#: Seconds a single run may take before it counts as a hang.
TIME_LIMIT = 120


def toml_text(doc: dict) -> str:
    """A scene document as TOML (tables, [[emitter]] arrays, inline values)."""

    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, float):
            return "nan" if math.isnan(v) else ("inf" if v == math.inf else "-inf" if v == -math.inf else repr(v))
        if isinstance(v, int):
            return str(v)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return "{ " + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + " }"

    top = [f"{k} = {value(v)}" for k, v in doc.items() if not isinstance(v, (dict, list)) or
           (isinstance(v, list) and not all(isinstance(x, dict) for x in v))]
    out = top[:]
    for k, v in doc.items():
        if isinstance(v, dict):
            out += [f"[{k}]"] + [f"{a} = {value(b)}" for a, b in v.items()]
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for x in v:
                out += [f"[[{k}]]"] + [f"{a} = {value(b)}" for a, b in x.items()]
    return "\n".join(out) + "\n"


# ----------------------------------------------------------------------------------------------
# The generator: a legal tiny scene, then maybe one piece of nonsense. The oracle of what is
# nonsense is written here, independently of the schema: a key's kind says which values no
# scene can mean.

#: key path (emitter keys relative to [[emitter]] 0) -> kind: "pos" (> 0; 0, negatives and
#: denormal-small values are nonsense), "nonneg" (>= 0), "signed" (any finite size), "int+"
#: (an integer >= 1), "int0" (an integer >= 0), "unit" (in [0, 1]).
KEYS = {
    "scene.fps": "pos", "scene.frames": "int+", "scene.substeps": "int+", "scene.seed": "int0",
    "scene.start_frame": "signedint", "scene.meters_per_unit": "pos", "scene.ground_height": "signed",
    "fluid.density": "pos", "fluid.viscosity": "pos",
    "emitter.count": "int+", "emitter.length": "pos", "emitter.width": "pos", "emitter.thickness": "pos",
    "emitter.density": "pos", "emitter.re": "pos", "emitter.i_star": "pos",
    "emitter.region.center.0": "signed", "emitter.region.center.2": "signed", "emitter.region.size.1": "nonneg",
    "emitter.release.at": "nonneg", "emitter.release.rate": "pos",
    "wind.speed": "nonneg", "wind.z0": "pos", "wind.reference_height": "pos", "wind.direction": "signed",
    "wind.cell_size": "pos", "wind.orientation_noise": "nonneg", "wind.evolution_period": "pos",
    "wind.time_slices": "int+", "wind.origin.0": "signed", "wind.seed_offset": "int0",
    "output.writers": "int+", "output.frames_per_clip": "int+", "emitter.color.0": "unit",
}

#: Nonsense for every kind: beyond float64's or float32's range, not a number, not a scalar.
NONSENSE_ALL = [math.nan, math.inf, -math.inf, 1e300, -1e300, 1e39, -3.5e38, 1e200, "x", True, [1, "a"], {"a": 1}]
NONSENSE = {
    "pos": NONSENSE_ALL + [0.0, -1.0, 1e-300, 1e-40, -1e-300],
    "nonneg": NONSENSE_ALL + [-1.0, -1e-3],
    "signed": NONSENSE_ALL,
    "unit": NONSENSE_ALL + [-0.5, 1.5, 255.0],
    "int+": NONSENSE_ALL + [0, -1, 2**64, 2**63, -2**63, 10**30, 1.5],
    "int0": NONSENSE_ALL + [-1, 2**64, 2**63, -2**63, 10**30, 1.5, 3.0],
    "signedint": NONSENSE_ALL + [2**64, -2**63, 10**17, 1e17, 1.5],
}


def legal_scene(rng: random.Random) -> dict:
    shape = rng.choice(["leaf", "rectangle", "ellipse", "disk"])
    e = {"name": "e", "shape": shape, "count": rng.randint(1, 6), "thickness": rng.choice([1e-4, 3e-4, 1e-3]),
         "density": rng.choice([300.0, 600.0, 2700.0]),
         "region": {"kind": "box", "center": [rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(0.5, 5)],
                    "size": [1.0, rng.uniform(0, 2), 0.5]},
         "release": {"at": rng.choice([0.0, 0.05])}, "color": [0.5, 0.4, 0.2]}
    if shape == "disk":
        e["diameter"] = rng.choice([0.01, 0.02, 0.05])
    else:
        e["length"] = rng.choice([0.03, 0.07])
        e["width"] = rng.choice([0.01, 0.02])
    doc = {"scene": {"fps": rng.choice([12, 24, 30]), "frames": rng.randint(2, 4), "seed": rng.randrange(2**63),
                     "start_frame": rng.randint(-100, 100)},
           "fluid": {"density": 1.2, "viscosity": 1.5e-5}, "emitter": [e]}
    if rng.random() < 0.3:
        doc["wind"] = {"speed": rng.choice([0.0, 2.0, 8.0]), "cells": 8, "time_slices": 8}
    if rng.random() < 0.15:
        doc["output"] = {"writers": 2, "frames_per_clip": 2}
    return doc


def _set(doc: dict, path: str, value) -> None:
    parts = path.split(".")
    node = doc["emitter"][0] if parts[0] == "emitter" else doc.setdefault(parts[0], {})
    if parts[0] == "wind" and "speed" not in node:
        node.update({"speed": 2.0, "cells": 8, "time_slices": 8})
    parts = parts[1:]
    for p in parts[:-1]:
        node = node.setdefault(p, {})
    last = parts[-1]
    if last.isdigit():
        node[int(last)] = value
    else:
        node[last] = value


#: Command-line flags with values no run can mean.
BAD_FLAGS = [("--frames", ["0", "-1", "1e3", "x", "10000001", "99999999999999999999"]),
             ("--seed", ["-1", "1.5", "18446744073709551616", "9223372036854775808"]),
             ("--count-scale", ["0", "-1", "nan", "inf", "1e300", "x"]),
             ("--writers", ["0", "65", "1.5", "-3"]),
             ("--frames-per-clip", ["0", "-2", "100001"]),
             ("--format", ["usdz", "obj", ""]),
             ("--device", ["cuda:7", "tpu", ""])]


def generate(rng: random.Random) -> tuple[str, str, bool, list[str]]:
    """(what, the scene file's text, whether it is legal, extra command-line arguments)."""
    what, text, legal = _generate(rng)
    if legal and rng.random() < 0.15:
        flag, values = rng.choice(BAD_FLAGS)
        value = rng.choice(values)
        if flag == "--frames-per-clip":
            return f"{flag} {value!r}", text, False, ["--writers", "2", flag, value]
        return f"{flag} {value!r}", text, False, [flag, value]
    return what, text, legal, []


def _generate(rng: random.Random) -> tuple[str, str, bool]:
    doc = legal_scene(rng)
    r = rng.random()
    if r < 0.35:
        return "legal", toml_text(doc), True
    if r < 0.85:
        key = rng.choice(list(KEYS))
        value = rng.choice(NONSENSE[KEYS[key]])
        if key in ("emitter.release.rate",):
            doc["emitter"][0]["release"] = {}
        _set(doc, key, value)
        return f"{key} = {value!r}", toml_text(doc), False
    kind = rng.choice(["unknown key", "missing shape", "no emitter", "deep nesting", "garbage", "not utf-8",
                       "scene not a table", "emitter a table", "huge count", "33 emitters"])
    if kind == "unknown key":
        doc["emitter"][0][rng.choice(["thicknes", "colour", "densty", "regin"])] = 1
    elif kind == "missing shape":
        doc["emitter"][0].pop("shape")
    elif kind == "no emitter":
        doc["emitter"] = []
        return kind, toml_text(doc) + "emitter = []\n", False
    elif kind == "deep nesting":
        return kind, "x = " + "[" * 3000 + "]" * 3000 + "\n", False
    elif kind == "garbage":
        return kind, "".join(chr(rng.randrange(32, 127)) for _ in range(200)), False
    elif kind == "not utf-8":
        return kind, "\udcff", False
    elif kind == "scene not a table":
        text = toml_text({k: v for k, v in doc.items() if k != "scene"})
        return kind, "scene = 5\n" + text, False
    elif kind == "emitter a table":
        doc["emitter"] = doc["emitter"][0]
    elif kind == "huge count":
        doc["emitter"][0]["count"] = rng.choice([50_000_001, 10**12])
    else:
        doc["emitter"] = [dict(doc["emitter"][0], name=f"e{i}") for i in range(33)]
    return kind, toml_text(doc), False


# ----------------------------------------------------------------------------------------------
# The user's assets: a legal tiny scene with one asset (a height field, a wind volume, an OBJ
# body, a USD source or prototype), then maybe one fault in the asset's bytes, its kind of file
# or what its USD composition pulls in, or an output naming it. The oracle (refused or legal)
# is written beside each fault.

ASSET_KINDS = ("ground", "volume", "obj", "usd_mesh", "usd_points", "usd_instancer", "prototype")
#: The asset file each kind's scene names.
ASSET_FILE = {"ground": "g.npz", "volume": "w.npz", "obj": "m.obj", "usd_mesh": "src.usda", "usd_points": "src.usda",
              "usd_instancer": "src.usda", "prototype": "p.usda"}
TETRA = "v 0 0 0\nv 0.05 0 0\nv 0 0.03 0\nv 0 0 0.01\nf 1 3 2\nf 1 2 4\nf 2 3 4\nf 3 1 4\n"


def _npy(array=None, *, dtype="<f8", shape=None, data: bytes | None = None) -> bytes:
    """The bytes of one .npy member: ``array``'s, or a header saying ``dtype`` and ``shape``
    followed by ``data`` (a lying header when they disagree)."""
    import numpy as np

    buf = io.BytesIO()
    if array is not None:
        np.lib.format.write_array(buf, np.asarray(array), allow_pickle=True)
        return buf.getvalue()
    np.lib.format.write_array_header_1_0(buf, {"descr": dtype, "fortran_order": False, "shape": tuple(shape)})
    return buf.getvalue() + (data or b"")


def write_npz(path: Path, members: dict) -> None:
    """An .npz of ``members`` (name -> array or raw .npy bytes), compressed."""
    import zipfile

    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for name, m in members.items():
            z.writestr(name + ".npy", m if isinstance(m, bytes) else _npy(m))


def _usd(path: Path, kind: str, *, points=None, scales=None, positions=None, orient=None, sublayers=(),
         references=(), payloads=()) -> None:
    """A small USD asset (z up, metres): a Mesh /S/M (a 2 m quad at 3 m), a Points /S/P, a
    PointInstancer /S/I of one prototype (4 instances), or a prototype Mesh /L; sublayers,
    references and payloads (on /S/Ref) as given."""
    lines = ["#usda 1.0", "(", '    upAxis = "Z"', "    metersPerUnit = 1",
             f'    defaultPrim = "{"L" if kind == "prototype" else "S"}"']
    if sublayers:
        lines.append("    subLayers = [" + ", ".join(f"@{s}@" for s in sublayers) + "]")
    lines.append(")")
    fmt = lambda ps: "[" + ", ".join("(" + ", ".join(repr(float(x)) for x in p) + ")" for p in ps) + "]"  # noqa: E731
    if kind == "prototype":
        pts = points or [(-0.5, -0.5, 0), (0.5, -0.5, 0), (0, 0.5, 0)]
        lines += ['def Mesh "L" {', f"    point3f[] points = {fmt(pts)}", "    int[] faceVertexCounts = [3]",
                  "    int[] faceVertexIndices = [0, 1, 2]"]
        lines += _composed(references, payloads) + ["}"]
    else:
        lines.append('def Xform "S" {')
        if kind == "usd_mesh":
            pts = points or [(-1, -1, 3), (1, -1, 3), (1, 1, 3), (-1, 1, 3)]
            lines += ['    def Mesh "M" {', f"        point3f[] points = {fmt(pts)}", "        int[] faceVertexCounts = [4]",
                      "        int[] faceVertexIndices = [0, 1, 2, 3]", "    }"]
        elif kind == "usd_points":
            pts = points or [(0, 0, 3), (0.5, 0, 3), (0, 0.5, 3), (0.5, 0.5, 3.5), (1, 1, 3)]
            lines += ['    def Points "P" {', f"        point3f[] points = {fmt(pts)}", "    }"]
        else:
            pos = positions or [(0.1 * k, 0.2, 3) for k in range(4)]
            sc = scales or [(1, 1, 1)] * 4
            lines += ['    def PointInstancer "I" {', "        rel prototypes = [</S/I/Protos/L>]",
                      "        int[] protoIndices = [0, 0, 0, 0]", f"        point3f[] positions = {fmt(pos)}",
                      f"        float3[] scales = {fmt(sc)}"]
            if orient is not None:
                lines.append("        quath[] orientations = [" + ", ".join([orient] * 4) + "]")
            lines += ['        def Scope "Protos" {', '            def Mesh "L" {',
                      "                point3f[] points = [(0, 0, 0), (0.05, 0, 0), (0, 0.03, 0)]",
                      "                int[] faceVertexCounts = [3]", "                int[] faceVertexIndices = [0, 1, 2]",
                      "            }", "        }", "    }"]
        lines += _composed(references, payloads) + ["}"]
    path.write_text("\n".join(lines) + "\n")


def _composed(references, payloads) -> list[str]:
    """Child prims that reference or load (payload) the given files."""
    out = []
    for tag, items in (("references", references), ("payload", payloads)):
        for k, r in enumerate(items):
            out += [f'    def Xform "Ref{tag}{k}" (', f"        {'prepend ' if tag == 'references' else ''}{tag} = @{r}@",
                    "    ) {", "    }"]
    return out


def base_asset(kind: str, case: Path, rng: random.Random) -> None:
    """The legal asset file of ``kind`` in ``case``."""
    import numpy as np

    r = np.random.default_rng(rng.randrange(2**32))
    if kind == "ground":
        n = rng.randint(2, 12)
        write_npz(case / "g.npz", {"height": 0.2 * r.random((n, rng.randint(2, 12))),
                                   "cell_size": np.float64(rng.choice([0.25, 0.5, 1.0])), "origin": np.array([-2.0, -2.0])})
    elif kind == "volume":
        n = rng.randint(2, 6)
        vel = r.uniform(-3, 3, (n, n, n, 3))
        if rng.random() < 0.3:
            vel = np.stack([vel, vel * 0.5])
        write_npz(case / "w.npz", {"velocity": vel, "voxel_size": np.float64(2.0), "origin": np.array([-4.0, -4.0, 0.0])})
    elif kind == "obj":
        (case / "m.obj").write_text(TETRA)
    else:
        _usd(case / ASSET_FILE[kind], kind)


def _replace_with(kind_of_file: str):
    """A fault that swaps the asset file for something that is not a regular file."""

    def fault(case: Path, name: str) -> None:
        p = case / name
        p.unlink()
        if kind_of_file == "fifo":
            os.mkfifo(p)
        elif kind_of_file == "dir":
            p.mkdir()
        elif kind_of_file == "loop":
            p.symlink_to(case / ("loop2" + p.suffix))
            (case / ("loop2" + p.suffix)).symlink_to(p)
        elif kind_of_file == "device":
            p.symlink_to("/dev/zero")
        elif kind_of_file == "missing":
            pass
    return fault


def _bytes_fault(how: str):
    def fault(case: Path, name: str) -> None:
        p = case / name
        data = p.read_bytes()
        p.write_bytes(b"" if how == "empty" else data[: len(data) // 2] if how == "truncated"
                      else b"\x00garbage\xff" * 20)
    return fault


#: Faults any asset file can have: (name, fault(case, file name)); each must be refused.
FILE_FAULTS = [("a FIFO", _replace_with("fifo")), ("a folder", _replace_with("dir")),
               ("a symlink loop", _replace_with("loop")), ("a device (/dev/zero)", _replace_with("device")),
               ("missing", _replace_with("missing")), ("empty", _bytes_fault("empty")),
               ("truncated", _bytes_fault("truncated")), ("garbage bytes", _bytes_fault("garbage"))]


def _grid(**members):
    def fault(case: Path, name: str) -> None:
        import numpy as np

        base = {"height": np.zeros((4, 4)), "cell_size": np.float64(0.5)} if name == "g.npz" else \
            {"velocity": np.zeros((3, 3, 3, 3)), "voxel_size": np.float64(1.0)}
        base.update({k: v for k, v in members.items() if v is not None})
        for k in [k for k, v in members.items() if v is None]:
            base.pop(k)
        write_npz(case / name, base)
    return fault


def _obj(text: str):
    def fault(case: Path, name: str) -> None:
        (case / name).write_text(text)
    return fault


def _usd_fault(kind: str, **kw):
    def fault(case: Path, name: str) -> None:
        for extra in kw.get("_fifos", []):
            os.mkfifo(case / extra)
        for a, b in kw.get("_loops", []):
            (case / a).symlink_to(case / b)
            (case / b).symlink_to(case / a)
        for sub, body in kw.get("_files", {}).items():
            (case / sub).write_text(body)
        _usd(case / name, kind, **{k: v for k, v in kw.items() if not k.startswith("_")})
    return fault


def _faults_of(kind: str) -> list[tuple[str, object, bool]]:
    """(fault, how, legal) of an asset kind: its own faults (and legal variants)."""
    import numpy as np

    nan, inf = float("nan"), float("inf")
    if kind == "ground":
        return [("height of strings", _grid(height=np.array([["a", "b"], ["c", "d"]])), False),
                ("height structured dtype", _grid(height=np.zeros((3, 3), dtype=[("a", "<f4"), ("b", "<i4")])), False),
                ("height object dtype", _grid(height=np.array([[None, 1], [2, 3]], dtype=object)), False),
                ("height NaN", _grid(height=np.array([[0, nan], [0, 0]])), False),
                ("height inf", _grid(height=np.array([[0, inf], [0, 0]])), False),
                ("height 1e300", _grid(height=np.full((2, 2), 1e300)), False),
                ("height one row", _grid(height=np.zeros((1, 5))), False),
                ("height 3-D", _grid(height=np.zeros((3, 3, 3))), False),
                ("empty cell_size", _grid(cell_size=np.zeros(0)), False),
                ("cell_size inf", _grid(cell_size=np.float64(inf)), False),
                ("cell_size 0", _grid(cell_size=np.float64(0.0)), False),
                ("cell_size -1", _grid(cell_size=np.float64(-1.0)), False),
                ("no cell_size", _grid(cell_size=None), False),
                ("1-element origin", _grid(origin=np.zeros(1)), False),
                ("NaN origin", _grid(origin=np.array([nan, 0.0])), False),
                ("lying header 74.5 GiB", _grid(height=_npy(shape=(100_000, 100_000), data=b"\0" * 128)), False),
                ("int16 heights", _grid(height=np.arange(16, dtype=np.int16).reshape(4, 4)), True),
                ("float32 heights", _grid(height=np.ones((5, 3), dtype=np.float32)), True)]
    if kind == "volume":
        return [("zero-frame time sequence", _grid(velocity=np.zeros((0, 3, 3, 3, 3))), False),
                ("1e30 m/s", _grid(velocity=np.full((3, 3, 3, 3), 1e30)), False),
                ("200 m/s", _grid(velocity=np.full((3, 3, 3, 3), 200.0)), False),
                ("velocity of strings", _grid(velocity=np.full((2, 2, 2, 3), "x")), False),
                ("voxel_size inf", _grid(voxel_size=np.float64(inf)), False),
                ("voxel_size 0", _grid(voxel_size=np.float64(0.0)), False),
                ("NaN origin", _grid(origin=np.array([nan, 0.0, 0.0])), False),
                ("1e300 float64", _grid(velocity=np.full((3, 3, 3, 3), 1e300)), False),
                ("NaN velocity", _grid(velocity=np.full((3, 3, 3, 3), nan)), False),
                ("2 components", _grid(velocity=np.zeros((3, 3, 3, 2))), False),
                ("one node a side", _grid(velocity=np.zeros((1, 3, 3, 3))), False),
                ("lying header", _grid(velocity=_npy(shape=(3000, 3000, 3000, 3), data=b"\0" * 64)), False),
                ("99 m/s", _grid(velocity=np.full((3, 3, 3, 3), 99.0)), True),
                ("float32, 3 voxel sizes", _grid(velocity=np.ones((3, 3, 3, 3), dtype=np.float32),
                                                 voxel_size=np.array([1.0, 2.0, 0.5])), True)]
    if kind == "obj":
        return [("face index out of range", _obj("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 99\n"), False),
                ("face index 0", _obj("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n"), False),
                ("face index overflowing", _obj("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 99999999999999999999999\n"), False),
                ("NaN vertex", _obj(TETRA.replace("v 0.05 0 0", "v nan 0 0")), False),
                ("inf vertex", _obj(TETRA.replace("v 0.05 0 0", "v inf 0 0")), False),
                ("2-coordinate vertex", _obj(TETRA.replace("v 0.05 0 0", "v 0.05 0")), False),
                ("no faces", _obj("v 0 0 0\nv 1 0 0\nv 0 1 0\n"), False),
                ("1e30 m across", _obj(TETRA.replace("v 0.05 0 0", "v 1e30 0 0")), False),
                ("negative indices", _obj(TETRA.replace("f 1 3 2", "f -4 -2 -3")), True)]
    comp = [("a sublayer that is a FIFO", _usd_fault(kind, sublayers=["fifo.usda"], _fifos=["fifo.usda"]), False),
            ("a reference that is a FIFO", _usd_fault(kind, references=["fifo.usda"], _fifos=["fifo.usda"]), False),
            ("a payload that is a FIFO", _usd_fault(kind, payloads=["fifo.usda"], _fifos=["fifo.usda"]), False),
            ("a sublayer that is a symlink loop", _usd_fault(kind, sublayers=["l1.usda"], _loops=[("l1.usda", "l2.usda")]),
             False),
            ("a missing sublayer", _usd_fault(kind, sublayers=["nope.usda"]), False),
            ("a sublayer referencing a FIFO", _usd_fault(kind, sublayers=["mid.usda"], _fifos=["fifo.usda"], _files={
                "mid.usda": '#usda 1.0\ndef "X" (\n    references = @fifo.usda@\n) {\n}\n'}), False),
            ("a legal sublayer", _usd_fault(kind, sublayers=["mid.usda"], _files={"mid.usda": "#usda 1.0\n"}), True)]
    if kind == "usd_mesh":
        return comp + [("NaN mesh point", _usd_fault(kind, points=[(-1, -1, 3), (nan, -1, 3), (1, 1, 3), (-1, 1, 3)]), False),
                       ("inf mesh point", _usd_fault(kind, points=[(-1, -1, 3), (inf, -1, 3), (1, 1, 3), (-1, 1, 3)]), False),
                       ("zero-area mesh", _usd_fault(kind, points=[(0, 0, 3)] * 4), False),
                       ("mesh 1e30 away", _usd_fault(kind, points=[(-1, -1, 3), (1e30, -1, 3), (1, 1, 3), (-1, 1, 3)]), False)]
    if kind == "usd_points":
        return comp + [("NaN point", _usd_fault(kind, points=[(0, 0, 3), (nan, 0, 3), (0, 1, 3), (1, 1, 3), (1, 0, 3)]), False),
                       ("inf point", _usd_fault(kind, points=[(0, 0, 3), (0, inf, 3), (0, 1, 3), (1, 1, 3), (1, 0, 3)]), False)]
    if kind == "usd_instancer":
        return comp + [("NaN instance position", _usd_fault(kind, positions=[(0, 0, 3), (nan, 0, 3), (0, 1, 3), (1, 1, 3)]),
                        False),
                       ("NaN instance orientation", _usd_fault(kind, orient="(nan, 0, 0, 0)"), False),
                       ("negative-scale instances", _usd_fault(kind, scales=[(-1, 1, 1), (1, 1, 1), (-1, -1, -1), (1, -2, 1)]),
                        True),
                       ("zero-scale instance", _usd_fault(kind, scales=[(0, 1, 1), (1, 1, 1), (1, 1, 1), (1, 1, 1)]), False)]
    return comp


def asset_scene(kind: str, rng: random.Random) -> dict:
    """A legal tiny scene whose ``kind`` asset is read."""
    e = {"name": "e", "shape": "leaf", "length": 0.06, "width": 0.035, "thickness": 3e-4, "density": 600,
         "count": rng.randint(1, 4), "region": {"kind": "box", "center": [0, 0, 3], "size": [1, 1, 1]}}
    doc = {"scene": {"fps": 24, "frames": rng.randint(2, 3), "seed": rng.randrange(2**31), "up_axis": "Z"},
           "fluid": "air", "emitter": [e]}
    if kind == "ground":
        doc["scene"]["ground"] = {"asset": "g.npz"}
    elif kind == "volume":
        doc["wind"] = {"volume": {"file": "w.npz", "interval": 0.05}}
    elif kind == "obj":
        doc["emitter"][0] = {"name": "e", "shape": "mesh", "mesh": "m.obj", "density": 500, "count": e["count"],
                             "region": {"kind": "point", "center": [0, 0, 2]}}
    elif kind == "prototype":
        e["prototype"] = {"asset": "p.usda"}
    else:
        e["region"] = {"kind": "usd", "asset": "src.usda",
                       "prim": {"usd_mesh": "/S/M", "usd_points": "/S/P", "usd_instancer": "/S/I"}[kind]}
    return doc


def generate_asset_case(rng: random.Random, case: Path) -> tuple[str, bool, list[str], str | None]:
    """Write an asset case into ``case``: (what, legal, extra arguments, the output's name or
    None for out.usdc)."""
    kind = rng.choice(ASSET_KINDS)
    name = ASSET_FILE[kind]
    base_asset(kind, case, rng)
    doc = asset_scene(kind, rng)
    (case / "s.toml").write_text(toml_text(doc))
    r = rng.random()
    if r < 0.2:
        return f"{kind}: legal", True, [], None
    if r < 0.3 and name.endswith(".usda"):
        return f"{kind}: -o names the asset", False, [], name
    if r < 0.5:
        what, fault = rng.choice(FILE_FAULTS)
        fault(case, name)
        return f"{kind}: {what}", False, [], None
    what, fault, legal = rng.choice(_faults_of(kind))
    fault(case, name)
    return f"{kind}: {what}", legal, [], None


# ----------------------------------------------------------------------------------------------
# The farm: a two-task job (chunks of a tiny scene with a wind volume), then one fault between
# the tasks, after them or after the assembly; the job must refuse a stale or altered chunk,
# never change an assembled output in place, and survive being moved.

FARM_FAULTS = ["none", "asset edited between tasks", "asset edited after the tasks", "chunk byte flipped",
               "chunk truncated", "stamp deleted", "chunks swapped", "job folder moved",
               "task rerun with another seed after assemble", "resume after a chunk was altered",
               "-o names the wind file", "--summary-json a folder"]
#: Faults after which assemble must refuse (exit 2).
FARM_REFUSED = {"asset edited between tasks", "asset edited after the tasks", "chunk byte flipped",
                "chunk truncated", "stamp deleted", "chunks swapped", "-o names the wind file",
                "--summary-json a folder"}


def _cli(args: list[str]) -> tuple[int, str]:
    from lightfall.cli import main

    err = io.StringIO()
    with redirect_stderr(err), redirect_stdout(io.StringIO()):
        rc = main(args)
    return rc, "\n".join(line for line in err.getvalue().splitlines() if "CUDA" not in line)


def _digest_tree(folder: Path) -> dict:
    import hashlib

    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and not p.is_symlink()}


def run_farm_case(rng: random.Random, case: Path) -> dict:
    """One farm case through the real commands; the figures' fields of its result."""
    import numpy as np

    fault = rng.choice(FARM_FAULTS)
    job = case / "job"
    job.mkdir()
    write_npz(job / "w.npz", {"velocity": np.random.default_rng(rng.randrange(2**32)).uniform(-2, 2, (3, 3, 3, 3)),
                              "voxel_size": np.float64(2.0), "origin": np.array([-3.0, -3.0, 0.0])})
    doc = asset_scene("volume", rng)
    doc["scene"]["frames"] = 4
    (job / "s.toml").write_text(toml_text(doc))
    out = job / "out.usdc"
    run = ["run", str(job / "s.toml"), "-o", str(out), "--device", "cpu", "--no-progress"]
    res, errs, rcs = {"what": f"farm: {fault}", "legal": fault not in FARM_REFUSED}, [], []

    def cli(args):
        rc, err = _cli(args)
        rcs.append(rc)
        errs.append(err)
        return rc

    inputs = {"w.npz": (job / "w.npz").read_bytes(), "s.toml": (job / "s.toml").read_bytes()}
    cli(run + ["--frame-range", "1-2"])
    if fault == "asset edited between tasks":
        write_npz(job / "w.npz", {"velocity": np.full((3, 3, 3, 3), 5.0), "voxel_size": np.float64(2.0),
                                  "origin": np.array([-3.0, -3.0, 0.0])})
    cli(run + ["--frame-range", "3-4"])
    chunks = chunk_dir(job / "out.usdc")  # the chunk files' folder (lightfall.output.farm)
    first, second = chunks / "out.0001_0002.usdc", chunks / "out.0003_0004.usdc"
    if fault == "asset edited after the tasks":
        write_npz(job / "w.npz", {"velocity": np.zeros((3, 3, 3, 3)), "voxel_size": np.float64(2.0)})
    elif fault == "chunk byte flipped":
        data = bytearray(first.read_bytes())
        data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
        first.write_bytes(bytes(data))
    elif fault == "chunk truncated":
        first.write_bytes(first.read_bytes()[: rng.randrange(first.stat().st_size)])
    elif fault == "stamp deleted":
        (chunks / (first.name + ".stamp")).unlink()
    elif fault == "chunks swapped":
        a, b = first.read_bytes(), second.read_bytes()
        first.write_bytes(b)
        second.write_bytes(a)
    elif fault == "job folder moved":
        job.rename(case / "moved")
        job = case / "moved"
        out = job / "out.usdc"
    elif fault == "resume after a chunk was altered":
        first.write_bytes(first.read_bytes()[:-7] + b"\0" * 7)
        cli(["run", str(job / "s.toml"), "-o", str(out), "--device", "cpu", "--no-progress", "--frame-range", "1-2",
             "--resume"])
    assemble = ["assemble", str(job / "s.toml"), "-o", str(out)]
    if fault == "-o names the wind file":
        assemble = ["assemble", str(job / "s.toml"), "-o", str(job / "w.npz")]
    elif fault == "--summary-json a folder":
        assemble += ["--summary-json", str(job)]
    rc = cli(assemble)
    res["rc"] = rc
    if fault == "task rerun with another seed after assemble" and rc == 0:
        before = (out.read_bytes(), _values(out))
        cli(["run", str(job / "s.toml"), "-o", str(out), "--device", "cpu", "--no-progress", "--frame-range", "3-4",
             "--seed", "99"])
        now = (out.read_bytes(), _values(out))
        res["data_loss"] = now[0] != before[0] or len(now[1]) != len(before[1]) or not all(
            np.array_equal(a, b) for a, b in zip(now[1], before[1]))
        if cli(assemble) != 2:  # the rerun chunk is of another scene now
            res["silent"] = True
    if fault in ("asset edited between tasks", "asset edited after the tasks"):
        inputs["w.npz"] = (job / "w.npz").read_bytes()
    res["data_loss"] = res.get("data_loss", False) or any((job / k).read_bytes() != v for k, v in inputs.items())
    if rc == 0:
        values = _values(out)
        res["finite"] = values is not None and all(np.all(np.isfinite(v)) for v in values)
    res["stderr"] = "\n".join(errs)[-500:]
    res["traceback"] = "Traceback" in res["stderr"] or any(c not in (0, 2) for c in rcs)
    lines = [x for x in errs[-1].strip().splitlines()]
    res["one_line"] = rc != 2 or (len(lines) == 1 and lines[0].startswith("lightfall: error: ") and len(lines[0]) < 400)
    res["stray"] = [str(p.relative_to(case)) for p in case.rglob(".*")]
    return res


def _values(out: Path):
    import numpy as np
    from pxr import Usd, UsdGeom

    try:
        stage = Usd.Stage.Open(str(out))
        return [np.asarray(UsdGeom.PointInstancer(p).GetPositionsAttr().Get(t), dtype=float)
                for p in stage.Traverse() if p.IsA(UsdGeom.PointInstancer)
                for t in range(int(stage.GetStartTimeCode()), int(stage.GetEndTimeCode()) + 1)]
    except Exception:  # noqa: BLE001 - unreadable: counted as not finite
        return None


def run_asset_case(i: int, seed: int, folder: Path) -> dict:
    """One asset case through ``lightfall run`` (or, for a USD file, ``lightfall flatten``; or a
    farm job, :func:`run_farm_case`): legal ones run to a finite output, faults are refused in
    one line; the inputs are never changed and no temporary is left."""
    import hashlib

    import numpy as np

    rng = random.Random(seed * 1_000_003 + i)
    case = folder / f"c{i}"
    case.mkdir()
    if rng.random() < FARM_SHARE:
        res = _timed(lambda: run_farm_case(rng, case))
        res["i"] = i
        return res
    what, legal, extra, out_name = generate_asset_case(rng, case)
    out = case / (out_name or "out.usdc")
    usd = next((case / n for n in ("src.usda", "p.usda") if (case / n).exists() or (case / n).is_symlink()), None)
    if usd is not None and rng.random() < FLATTEN_SHARE:  # the same file through lightfall flatten
        what, legal = f"flatten {what}", legal or what.split(": ", 1)[1] in CONTENT_FAULTS
        command = ["flatten", str(usd), str(out)]
    else:
        command = ["run", str(case / "s.toml"), "-o", str(out), "--device", "cpu", "--no-progress", *extra]

    def snapshot():
        return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in case.iterdir()
                if p.is_file() and not p.is_symlink() and p.name != out.name}

    inputs = snapshot() if out_name is None else {**snapshot(), out.name: hashlib.sha256(out.read_bytes()).hexdigest()}
    res = {"i": i, "what": what, "legal": legal}

    def one():
        rc, err = _cli(command)
        return {"rc": rc, "stderr": err[:500]}

    res.update(_timed(one))
    err = res.get("stderr", "")
    res["traceback"] = "Traceback" in err or "escaped" in res or res.get("rc") not in (0, 2, None)
    after = snapshot() if out_name is None else {**snapshot(), out.name: hashlib.sha256(out.read_bytes()).hexdigest()}
    res["data_loss"] = any(after.get(k) != v for k, v in inputs.items() if k != "out.usdc")
    res["stray"] = [p.name for p in case.iterdir() if p.name.startswith(".")]
    if res.get("rc") == 0 and command[0] == "flatten":  # a copy of what the file holds, NaN or not
        res["finite"] = _values(out) is not None
    elif res.get("rc") == 0:
        values = _values(out)
        res["finite"] = values is not None and all(np.all(np.isfinite(v)) for v in values)
    else:
        lines = err.strip().splitlines()
        res["one_line"] = res.get("rc") != 2 or (len(lines) == 1 and lines[0].startswith("lightfall: error: ")
                                                 and len(lines[0]) < 400)
    return res


#: Share of the asset family's cases that are farm jobs.
FARM_SHARE = 0.35
#: Share of the USD asset cases that go through ``lightfall flatten`` instead of ``run``.
FLATTEN_SHARE = 0.25
#: Faults in what a USD file holds, not in the file or its composition: a scene cannot use it,
#: but flatten copies it (legal there).
CONTENT_FAULTS = {"NaN mesh point", "inf mesh point", "zero-area mesh", "mesh 1e30 away", "NaN point", "inf point",
                  "NaN instance position", "NaN instance orientation", "negative-scale instances",
                  "zero-scale instance"}


def _timed(fn) -> dict:
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(TIME_LIMIT)
    t0 = time.perf_counter()
    try:
        res = fn()
    except TimeoutError:
        res = {"hang": True}
    except BaseException as e:  # noqa: BLE001 - what escaped the command line is what we count
        res = {"escaped": f"{type(e).__name__}: {e}"[:300], "traceback": True}
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    res["seconds"] = time.perf_counter() - t0
    return res


# ----------------------------------------------------------------------------------------------
# A worker: its scenes in-process through lightfall.cli.main


def _alarm(signum, frame):
    raise TimeoutError


def run_case(i: int, seed: int, folder: Path) -> dict:
    import numpy as np
    from pxr import Usd, UsdGeom

    from lightfall.cli import main

    rng = random.Random(seed * 1_000_003 + i)
    what, text, legal, extra = generate(rng)
    case = folder / f"c{i}"
    case.mkdir()
    scene = case / "s.toml"
    if text == "\udcff":
        scene.write_bytes(b"\xff\xfe[scene]\n")
    else:
        scene.write_text(text)
    out = case / "out.usdc"
    err, res = io.StringIO(), {"i": i, "what": what, "legal": legal}
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(TIME_LIMIT)
    t0 = time.perf_counter()
    try:
        with redirect_stderr(err), redirect_stdout(io.StringIO()):
            res["rc"] = main(["run", str(scene), "-o", str(out), "--device", "cpu", "--no-progress", *extra])
    except TimeoutError:
        res["hang"] = True
    except BaseException as e:  # noqa: BLE001 - what escaped the command line is what we count
        res["escaped"] = f"{type(e).__name__}: {e}"[:300]
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    res["seconds"] = time.perf_counter() - t0
    text_err = "\n".join(line for line in err.getvalue().splitlines() if "CUDA" not in line)
    res["stderr"] = text_err[:500]
    res["traceback"] = "Traceback" in text_err or "escaped" in res or res.get("rc") not in (0, 2, None)
    stray = [p.name for p in case.iterdir() if p.name.startswith(".")]
    if res.get("rc") == 0:
        try:
            stage = Usd.Stage.Open(str(out))
            values = [np.asarray(UsdGeom.PointInstancer(p).GetPositionsAttr().Get(t), dtype=float)
                      for p in stage.Traverse() if p.IsA(UsdGeom.PointInstancer)
                      for t in (stage.GetStartTimeCode(), stage.GetEndTimeCode())]
            res["finite"] = bool(values) and all(np.all(np.isfinite(v)) for v in values)
        except Exception as e:  # noqa: BLE001
            res["finite"] = False
            res["read_error"] = str(e)[:200]
    elif out.exists() or list(case.glob("*.clips.*")):
        stray.append(out.name)
    else:
        lines = text_err.strip().splitlines()
        res["one_line"] = bool(lines) and lines[0].startswith("lightfall: error: ") and all(len(x) < 400 for x in lines)
    res["stray"] = stray
    return res


def worker(start: int, stop: int, seed: int, family: str = "scenes") -> None:
    import shutil

    case = run_asset_case if family == "assets" else run_case
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(start, stop):
            print(json.dumps({"start": i}), flush=True)
            res = case(i, seed, Path(tmp))
            shutil.rmtree(Path(tmp) / f"c{i}", ignore_errors=True)
            print(json.dumps(res), flush=True)


# ----------------------------------------------------------------------------------------------
# The driver


def drive(n: int, seed: int, workers: int, family: str = "scenes") -> dict:
    results: dict[int, dict] = {}
    crashes = []
    shares = [(k * n // workers, (k + 1) * n // workers) for k in range(workers)]
    pending = list(shares)
    procs = {}
    t0 = time.perf_counter()

    def launch(a, b):
        p = subprocess.Popen([sys.executable, "-m", "benchmarks.fuzz_run", "--worker", str(a), str(b), str(seed),
                              "--family", family],
                             cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        procs[p] = (a, b)

    for a, b in pending:
        launch(a, b)
    while procs:
        for p in list(procs):
            line = p.stdout.readline()
            if line:
                msg = json.loads(line)
                if "start" in msg:
                    procs[p] = (msg["start"], procs[p][1])
                else:
                    results[msg["i"]] = msg
                continue
            p.wait()
            a, b = procs.pop(p)
            if p.returncode != 0 and a < b and a not in results:  # died on scene a
                crashes.append({"i": a, "returncode": p.returncode})
                results[a] = {"i": a, "crash": True}
                if a + 1 < b:
                    launch(a + 1, b)
    rows = [results[i] for i in sorted(results)]
    legal = [r for r in rows if r.get("legal")]
    bad = [r for r in rows if r.get("legal") is False]
    figures = {
        "scenes": len(rows), "legal": len(legal), "nonsense": len(bad),
        "tracebacks": sum(bool(r.get("traceback")) for r in rows),
        "crashes": len(crashes), "hangs": sum(bool(r.get("hang")) for r in rows),
        "silent_acceptances": sum(r.get("rc") == 0 or bool(r.get("silent")) for r in bad),
        "false_refusals": sum(r.get("rc") != 0 for r in legal),
        "non_finite_outputs": sum(r.get("rc") == 0 and not r.get("finite") for r in rows),
        "refusals_not_one_line": sum(r.get("rc") == 2 and not r.get("one_line") for r in rows),
        "stray_files": sum(bool(r.get("stray")) for r in rows),
        "data_losses": sum(bool(r.get("data_loss")) for r in rows),
        "farm_cases": sum(str(r.get("what", "")).startswith("farm:") for r in rows),
        "seconds": time.perf_counter() - t0,
        "slowest_run_s": max((r.get("seconds", 0) for r in rows), default=0),
    }
    failures = [r for r in rows if r.get("traceback") or r.get("crash") or r.get("hang") or r.get("stray")
                or r.get("data_loss") or r.get("silent")
                or (r.get("legal") is False and r.get("rc") == 0) or (r.get("legal") and r.get("rc") != 0)
                or (r.get("rc") == 0 and not r.get("finite")) or (r.get("rc") == 2 and not r.get("one_line"))]
    return {"figures": figures, "failures": failures[:50], "seed": seed, "family": family}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=1200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--family", choices=("scenes", "assets"), default="scenes",
                    help="scenes: nonsense in the scene file; assets: the user's asset files and farm jobs")
    ap.add_argument("--worker", nargs=3, type=int, help=argparse.SUPPRESS)
    ap.add_argument("--out", help="results (default: benchmarks/results/cpu-fuzz[-assets].json)")
    args = ap.parse_args(argv)
    if args.worker:
        worker(*args.worker, family=args.family)
        return 0
    report = drive(args.scenes, args.seed, args.workers, args.family)
    args.out = args.out or str(ROOT / "benchmarks" / "results" /
                               ("cpu-fuzz.json" if args.family == "scenes" else "cpu-fuzz-assets.json"))
    Path(args.out).write_text(json.dumps(report, indent=1))
    print(json.dumps(report["figures"], indent=1))
    return 0 if not report["failures"] else 1


if __name__ == "__main__":
    sys.exit(main())
