"""The streamed PointInstancer writer (lightfall.usd), read back with pxr."""

from __future__ import annotations

import gc
import math
import os
from pathlib import Path

import numpy as np
import pytest

pxr = pytest.importorskip("pxr")
from pxr import Sdf, Usd, UsdGeom  # noqa: E402

from lightfall.analysis.reader import validation_errors  # noqa: E402
from lightfall.errors import LightfallError  # noqa: E402
from lightfall.output.stage import EmitterSpec  # noqa: E402
from lightfall.output.writer import InstancerWriter  # noqa: E402
from lightfall.scene.population import sample_population  # noqa: E402
from lightfall.scene.prototypes import AssetPrototype, builtin_prototype  # noqa: E402
from lightfall.scene.schema import load_scene, scaled  # noqa: E402
from lightfall.shot.extent import instance_extent  # noqa: E402

SCENES = Path(__file__).resolve().parent.parent / "scenes"

#: z-up -> Y-up: (x, y, z) -> (x, z, -y)
C = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])

PEBBLE = """#usda 1.0
(
    defaultPrim = "Pebble"
)
def Xform "Pebble" (
    kind = "component"
)
{
    def Mesh "geo"
    {
        float3[] extent = [(-0.5, -0.25, -0.1), (0.5, 0.75, 0.1)]
        int[] faceVertexCounts = [4, 4]
        int[] faceVertexIndices = [0, 1, 2, 3, 4, 5, 6, 7]
        point3f[] points = [(-0.5, -0.25, -0.1), (0.5, -0.25, -0.1), (0.5, 0.75, -0.1), (-0.5, 0.75, -0.1),
                            (-0.5, -0.25, 0.1), (0.5, -0.25, 0.1), (0.5, 0.75, 0.1), (-0.5, 0.75, 0.1)]
    }
}
"""


def rotation(q: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices of xyzw unit quaternions."""
    x, y, z, w = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def quats(obj) -> np.ndarray:
    """xyzw rows of a Vt quaternion array."""
    return np.array([[*q.GetImaginary(), q.GetReal()] for q in obj], dtype=np.float64)


def make_specs(tmp_path: Path, n_leaves: int = 5, n_pebbles: int = 4):
    (tmp_path / "assets").mkdir(exist_ok=True)
    (tmp_path / "assets" / "pebble.usda").write_text(PEBBLE)
    (tmp_path / "assets" / "stone.usda").write_text(PEBBLE.replace('"Pebble"', '"Stone"'))
    rng = np.random.default_rng(3)
    leaves = EmitterSpec("leaves", [builtin_prototype("leaf")], n_leaves,
                         colors=rng.random((n_leaves, 3), dtype=np.float32),
                         scales=np.column_stack([np.full(n_leaves, 0.07), np.full(n_leaves, 0.04), np.full(n_leaves, 3e-4)]))
    pebbles = EmitterSpec(
        "pebbles",
        [AssetPrototype("pebble", tmp_path / "assets" / "pebble.usda", None, (1.0, 1.0, 2.0)),
         AssetPrototype("stone", tmp_path / "assets" / "stone.usda", "/Stone")],
        n_pebbles, colors=rng.random((n_pebbles, 3), dtype=np.float32),
        proto_indices=np.arange(n_pebbles) % 2, scales=rng.uniform(0.01, 0.03, (n_pebbles, 3)),
        ids=np.arange(100, 100 + n_pebbles), primvars={"regime": np.arange(n_pebbles, dtype=np.int32)},
        before_release="hidden")
    return [leaves, pebbles]


def synthetic_frames(n: int, frames: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    out = []
    release_frame = np.arange(n) % 3
    for k in range(frames):
        q = rng.normal(size=(n, 4)).astype(np.float32)
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        out.append(dict(positions=rng.uniform(-3, 3, (n, 3)).astype(np.float32) + [0, 0, 5],
                        orientations=q, velocities=rng.normal(size=(n, 3)).astype(np.float32),
                        angular_velocities=rng.normal(size=(n, 3)).astype(np.float32),
                        released=release_frame <= k))
    return out


@pytest.mark.parametrize("fmt,up,mpu", [("usdc", "Y", 0.01), ("usda", "Y", 1.0), ("usdc", "Z", 1.0)])
def test_written_stage(tmp_path, fmt, up, mpu):
    specs = make_specs(tmp_path)
    n = sum(s.count for s in specs)
    frames = synthetic_frames(n, 4)
    out = tmp_path / f"out.{fmt}"
    with InstancerWriter(out, emitters=specs, fps=30, start_frame=10, end_frame=13, up_axis=up,
                         meters_per_unit=mpu, format=fmt, metadata={"lightfall:scene": "test"}) as w:
        for k, f in enumerate(frames):
            w.write_frame(10 + k, **f)
    assert out.is_file() and not list(tmp_path.glob(".*tmp*"))
    assert out.read_bytes()[:8] == (b"#usda 1." if fmt == "usda" else b"PXR-USDC")
    assert validation_errors(out, include_warnings=True) == []

    stage = Usd.Stage.Open(str(out))
    assert UsdGeom.GetStageUpAxis(stage) == up and UsdGeom.GetStageMetersPerUnit(stage) == mpu
    assert stage.GetTimeCodesPerSecond() == 30 and stage.GetFramesPerSecond() == 30
    assert stage.GetStartTimeCode() == 10 and stage.GetEndTimeCode() == 13
    assert stage.GetDefaultPrim().GetPath() == Sdf.Path("/World")
    assert stage.GetRootLayer().customLayerData["lightfall:scene"] == "test"

    conv = C if up == "Y" else np.eye(3)
    start = 0
    for spec in specs:
        prim = stage.GetPrimAtPath(f"/World/{spec.name}")
        pi = UsdGeom.PointInstancer(prim)
        assert pi and prim.GetTypeName() == "PointInstancer"
        targets = pi.GetPrototypesRel().GetTargets()
        assert [str(t) for t in targets] == [f"/World/{spec.name}/Prototypes/{p.name}" for p in spec.prototypes]
        rows = slice(start, start + spec.count)
        ids = np.arange(start, start + spec.count) if spec.ids is None else spec.ids
        # constants: authored once, as defaults
        for name in ("ids", "protoIndices", "scales", "primvars:displayColor"):
            assert prim.GetAttribute(name).GetTimeSamples() == [], name
        assert prim.GetAttribute("ids").GetTypeName() == Sdf.ValueTypeNames.Int64Array
        assert np.array_equal(np.array(pi.GetIdsAttr().Get()), ids)
        pidx = np.zeros(spec.count) if spec.proto_indices is None else spec.proto_indices
        assert np.array_equal(np.array(pi.GetProtoIndicesAttr().Get()), pidx)
        assert np.allclose(np.array(pi.GetScalesAttr().Get()), np.asarray(spec.scales) / mpu, rtol=1e-6)
        color = UsdGeom.PrimvarsAPI(prim).GetPrimvar("displayColor")
        assert color.GetInterpolation() == UsdGeom.Tokens.vertex
        assert np.allclose(np.array(color.Get()), spec.colors)
        # time samples at every frame, positions and velocities at the same times
        for name in ("positions", "orientations", "velocities", "angularVelocities", "invisibleIds", "extent"):
            assert prim.GetAttribute(name).GetTimeSamples() == [10, 11, 12, 13], name
        assert prim.GetAttribute("positions").GetTypeName() == Sdf.ValueTypeNames.Point3fArray
        # one orientation attribute, the one every client reads (docs/design.md §9)
        assert prim.GetAttribute("orientations").GetTypeName() == Sdf.ValueTypeNames.QuathArray
        assert not prim.GetAttribute("orientationsf").HasAuthoredValue()
        assert prim.GetAttribute("velocities").GetTypeName() == Sdf.ValueTypeNames.Vector3fArray
        for k, f in enumerate(frames):
            t = 10 + k
            p = np.array(pi.GetPositionsAttr().Get(t))
            assert np.allclose(p, f["positions"][rows] @ conv.T / mpu, rtol=1e-6, atol=1e-6)
            v = np.array(pi.GetVelocitiesAttr().Get(t))
            assert np.allclose(v, f["velocities"][rows] @ conv.T / mpu, rtol=1e-6, atol=1e-6)
            av = np.array(pi.GetAngularVelocitiesAttr().Get(t))
            assert np.allclose(av, np.degrees(f["angular_velocities"][rows] @ conv.T), rtol=1e-6, atol=1e-4)
            qh = quats(pi.GetOrientationsAttr().Get(t))
            assert np.allclose(np.linalg.norm(qh, axis=1), 1, atol=2e-3)
            qh /= np.linalg.norm(qh, axis=1)[:, None]
            # to half precision (2^-11 a component): within 2e-3 of the simulated rotation
            assert np.allclose(rotation(qh), conv @ rotation(f["orientations"][rows].astype(np.float64)), atol=2e-3)
            # leaves wait drawn at their release pose, pebbles are hidden until released
            hidden = ids[~f["released"][rows]] if spec.before_release == "hidden" else ids[:0]
            assert np.array_equal(np.array(pi.GetInvisibleIdsAttr().Get(t)), hidden)
            ext = np.array(pi.GetExtentAttr().Get(t))
            ref = np.array(pi.ComputeExtentAtTime(t, t))  # with none visible: the empty box, as USD's
            assert np.allclose(ext, ref, rtol=1e-6, atol=1e-6), (ext, ref)
        start += spec.count
    # built-in prototypes are double-sided unit plates; assets are references
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/leaves/Prototypes/leaf"))
    assert mesh and mesh.GetDoubleSidedAttr().Get() is True
    assert np.allclose(np.array(mesh.GetExtentAttr().Get()), [[-0.5, -0.5, 0], [0.5, 0.5, 0]], atol=1e-6)
    peb = stage.GetPrimAtPath("/World/pebbles/Prototypes/pebble")
    assert peb.HasAuthoredReferences() and stage.GetPrimAtPath("/World/pebbles/Prototypes/pebble/geo")
    assert UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/World/pebbles")).GetPrimvar("regime").Get()[3] == 3


def test_instance_extent_counts_only_visible_instances():
    """The box of the visible instances equals the min/max over their transformed prototype
    corners (float64 reference), across chunks that are all visible, partly or all hidden."""
    rng = np.random.default_rng(7)
    n = 1000
    pos = rng.normal(0, 3, (n, 3)).astype(np.float32)
    q = rng.normal(size=(n, 4))
    q = (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)
    scales = rng.uniform(0.05, 0.5, (n, 3)).astype(np.float32)
    pidx = rng.integers(0, 2, n).astype(np.int32)
    lo = np.array([[-0.5, -0.5, 0.0], [-0.2, 0.1, -0.3]])  # the second one off-centre
    hi = np.array([[0.5, 0.5, 0.0], [0.6, 0.4, 0.2]])
    visible = rng.random(n) < 0.5
    visible[:100] = True  # a chunk all visible
    visible[100:200] = False  # a chunk all hidden
    ext = instance_extent(pos, q, scales, pidx, lo, hi, visible, chunk=100)

    x, y, z, w = q[visible].astype(np.float64).T
    rot = np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                    np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
                    np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], 1)
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=float)
    box = lo[pidx[visible]][:, None] + corners[None] * (hi - lo)[pidx[visible]][:, None]  # (m, 8, 3)
    world = np.einsum("mij,mcj->mci", rot, box * scales[visible][:, None]) + pos[visible][:, None]
    ref = np.stack([world.min(axis=(0, 1)), world.max(axis=(0, 1))])
    assert np.allclose(ext, ref, atol=1e-5), (ext, ref)
    assert not np.allclose(ext, instance_extent(pos, q, scales, pidx, lo, hi), atol=1e-3)  # hidden ones count not
    assert instance_extent(pos, q, scales, pidx, lo, hi, np.zeros(n, bool)) is None


def test_y_up_conversion_of_a_flat_body(tmp_path):
    """A body lying flat in the simulator (normal +z, identity orientation) at (1, 2, 3) m lies
    flat in a Y-up stage: its normal is +Y, its position (1, 3, -2)."""
    spec = EmitterSpec("plate", [builtin_prototype("rectangle")], 1, scales=np.array([[0.2, 0.1, 0.001]]))
    out = tmp_path / "flat.usda"
    with InstancerWriter(out, emitters=[spec], fps=24, start_frame=1, end_frame=1) as w:
        w.write_frame(1, [[1.0, 2.0, 3.0]], [[0.0, 0.0, 0.0, 1.0]], [[0.0, 0.0, -1.0]], [[0.0, 0.0, 1.0]], [True])
    stage = Usd.Stage.Open(str(out))
    pi = UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/plate"))
    (m,) = pi.ComputeInstanceTransformsAtTime(1, 1)
    m = np.array(m)  # row-vector convention: p' = p m; the turn to half precision (2^-11 relative)
    assert np.allclose(np.array([0, 0, 1, 0]) @ m, [0, 0.001, 0, 0], atol=1e-6)  # normal -> +Y
    assert np.allclose(np.array([1, 0, 0, 0]) @ m, [0.2, 0, 0, 0], atol=2e-4)  # span stays +x
    assert np.allclose(m[3, :3], [1, 3, -2])
    assert np.allclose(np.array(pi.GetVelocitiesAttr().Get(1)), [[0, -1, 0]])  # falling is -Y
    assert np.allclose(np.array(pi.GetAngularVelocitiesAttr().Get(1)), [[0, math.degrees(1), 0]])
    ext = np.array(pi.GetExtentAttr().Get(1))
    assert np.allclose(ext, [[0.9, 3.0, -2.05], [1.1, 3.0, -1.95]], atol=2e-4)
    assert np.allclose(ext, np.array(pi.ComputeExtentAtTime(1, 1)), atol=1e-6)


def test_axes_round_trip():
    """What the writer turns Y-up, the reader (preview) turns back: points exactly, orientations
    to float32 rounding, and the rotation the conversion applies is the matrix C."""
    from lightfall.shot.axes import quat_y_to_z, quat_z_to_y, y_to_z, z_to_y

    rng = np.random.default_rng(5)
    p = rng.normal(size=(50, 3)).astype(np.float32)
    q = rng.normal(size=(50, 4)).astype(np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    assert np.array_equal(z_to_y(p), p @ C.T.astype(np.float32))
    assert np.array_equal(y_to_z(z_to_y(p)), p)
    qy = quat_z_to_y(q)
    assert np.allclose(rotation(qy.astype(np.float64)), C @ rotation(q.astype(np.float64)), atol=1e-6)
    assert np.allclose(quat_y_to_z(qy.astype(np.float64)), q, atol=1e-6)


def test_from_scene(tmp_path):
    s = scaled(load_scene(SCENES / "confetti_burst.toml"), 0.0005)
    pop = sample_population(s)
    out = tmp_path / "sub" / "confetti.usdc"
    n = pop.count
    with InstancerWriter.from_scene(out, s, pop, end_frame=s.start_frame + 2) as w:
        for k in range(3):
            w.write_frame(s.start_frame + k, pop.position, np.tile([0, 0, 0, 1.0], (n, 1)), np.zeros((n, 3)),
                          np.zeros((n, 3)), pop.release_time <= k / s.fps)
    assert validation_errors(out) == []
    stage = Usd.Stage.Open(str(out))
    names = [p.GetName() for p in stage.GetPrimAtPath("/World").GetChildren() if p.IsA(UsdGeom.PointInstancer)]
    assert names == [e.name for e in s.emitters]
    assert stage.GetRootLayer().customLayerData["lightfall:seed"] == s.seed
    pi = UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/dots"))
    a, b = s.emitter_offsets[1], s.emitter_offsets[2]
    assert np.array_equal(np.array(pi.GetIdsAttr().Get()), s.emitter_ids(1))
    assert np.allclose(np.array(pi.GetScalesAttr().Get()), pop.scales[a:b])
    assert np.allclose(np.array(pi.GetPositionsAttr().Get(s.start_frame)), pop.position[a:b] @ C.T, atol=1e-6)
    assert np.allclose(np.array(UsdGeom.PrimvarsAPI(pi.GetPrim()).GetPrimvar("displayColor").Get()), pop.color[a:b])


def test_time_sample_constants_option(tmp_path):
    specs = make_specs(tmp_path, 3, 2)
    out = tmp_path / "c.usda"
    with InstancerWriter(out, emitters=specs, fps=24, start_frame=1, end_frame=2, time_sample_constants=True) as w:
        for k, f in enumerate(synthetic_frames(5, 2)):
            w.write_frame(1 + k, **f)
    stage = Usd.Stage.Open(str(out))
    prim = stage.GetPrimAtPath("/World/leaves")
    for name in ("ids", "protoIndices", "scales", "primvars:displayColor"):
        assert prim.GetAttribute(name).GetTimeSamples() == [1, 2], name


# ----------------------------------------------------------------------------------------------
# failures never leave a partial file


def temp_files(d: Path) -> list[Path]:
    return [p for p in d.rglob(".*") if ".tmp" in p.name]


@pytest.mark.parametrize("fmt", ["usdc", "usda"])
def test_exception_mid_write_leaves_nothing(tmp_path, fmt):
    specs = make_specs(tmp_path)
    frames = synthetic_frames(9, 3)
    out = tmp_path / f"fault.{fmt}"
    with pytest.raises(RuntimeError, match="injected"):
        with InstancerWriter(out, emitters=specs, fps=24, start_frame=1, end_frame=3, save_every_bytes=1) as w:
            w.write_frame(1, **frames[0])
            w.write_frame(2, **frames[1])
            assert w.temp_path.is_file() and not out.exists()
            raise RuntimeError("injected fault")
    assert not out.exists() and temp_files(tmp_path) == []


def test_existing_output_survives_failures(tmp_path, monkeypatch):
    specs = make_specs(tmp_path)
    frames = synthetic_frames(9, 2)
    out = tmp_path / "keep.usdc"
    out.write_bytes(b"previous result")
    # a fault inside write_frame (bad data from the simulator)
    with pytest.raises(ValueError, match="non-finite"):
        with InstancerWriter(out, emitters=specs, fps=24, start_frame=1, end_frame=2) as w:
            w.write_frame(1, **frames[0])
            bad = dict(frames[1], positions=np.full((9, 3), np.nan, dtype=np.float32))
            w.write_frame(2, **bad)
    assert out.read_bytes() == b"previous result" and temp_files(tmp_path) == []
    # a fault while moving the finished file into place
    def fail(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        with InstancerWriter(out, emitters=specs, fps=24, start_frame=1, end_frame=2) as w:
            w.write_frame(1, **frames[0])
    assert out.read_bytes() == b"previous result" and temp_files(tmp_path) == []
    monkeypatch.undo()
    # abort() and an unclosed writer that is garbage-collected
    w = InstancerWriter(out, emitters=specs, fps=24, start_frame=1, end_frame=2)
    w.write_frame(1, **frames[0])
    w.abort()
    assert out.read_bytes() == b"previous result" and temp_files(tmp_path) == []
    w = InstancerWriter(out, emitters=specs, fps=24, start_frame=1, end_frame=2)
    w.write_frame(1, **frames[0])
    tmp = w.temp_path
    assert tmp.exists()
    del w
    gc.collect()
    assert not tmp.exists() and out.read_bytes() == b"previous result"
    # finally a good run replaces it
    with InstancerWriter(out, emitters=specs, fps=24, start_frame=1, end_frame=2) as w:
        for k, f in enumerate(frames):
            w.write_frame(1 + k, **f)
    assert out.read_bytes()[:8] == b"PXR-USDC" and temp_files(tmp_path) == []


def test_programming_errors(tmp_path):
    specs = make_specs(tmp_path)
    f = synthetic_frames(9, 1)[0]
    with pytest.raises(LightfallError, match="does not match the output file"):
        InstancerWriter(tmp_path / "a.usda", emitters=specs, fps=24, start_frame=1, end_frame=2, format="usdc")
    with pytest.raises(LightfallError, match="does not end in"):
        InstancerWriter(tmp_path / "a.abc", emitters=specs, fps=24, start_frame=1, end_frame=2)
    (tmp_path / "d.usdc").mkdir()
    with pytest.raises(LightfallError, match="is a directory"):
        InstancerWriter(tmp_path / "d.usdc", emitters=specs, fps=24, start_frame=1, end_frame=2)
    with InstancerWriter(tmp_path / "a.usd", emitters=specs, fps=24, start_frame=1, end_frame=3, format="usda") as w:
        with pytest.raises(ValueError, match="shape"):
            w.write_frame(1, **dict(f, velocities=np.zeros((8, 3))))
        w.write_frame(2, **f)
        with pytest.raises(ValueError, match="not after"):
            w.write_frame(2, **f)
        with pytest.raises(ValueError, match="outside"):
            w.write_frame(9, **f)
    assert (tmp_path / "a.usd").read_bytes()[:5] == b"#usda"
    assert temp_files(tmp_path) == []


# ----------------------------------------------------------------------------------------------
# streaming


def _rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS"):
                return int(line.split()[1]) / 1024
    return float("nan")


def test_streaming_saves_as_it_goes(tmp_path):
    """Crate layers are saved while frames are written (incrementally: the temporary file grows
    frame by frame), and every sample is in the final file."""
    n = 20_000
    spec = EmitterSpec("b", [builtin_prototype("disk")], n, scales=np.full((n, 3), 0.02))
    out = tmp_path / "stream.usdc"
    rng = np.random.default_rng(0)
    sizes = []
    with InstancerWriter(out, emitters=[spec], fps=24, start_frame=1, end_frame=12,
                         save_every_bytes=2 * n * 44) as w:  # a frame: 44 B a body (3 x 12 + 8)
        for k in range(12):
            q = np.tile(np.float32([0, 0, 0, 1]), (n, 1))
            w.write_frame(1 + k, rng.random((n, 3), dtype=np.float32), q, rng.random((n, 3), dtype=np.float32),
                          np.zeros((n, 3), np.float32), np.ones(n, bool))
            sizes.append(w.temp_path.stat().st_size)
            assert not out.exists()
    assert w.saves == 1 + 6 + 1  # the structure, every second frame, and close
    assert all(b > a for a, b in zip(sizes[1::2], sizes[3::2]))  # grows after each save
    stage = Usd.Stage.Open(str(out))
    pos = stage.GetPrimAtPath("/World/b").GetAttribute("positions")
    assert pos.GetTimeSamples() == list(range(1, 13)) and len(pos.Get(7)) == n


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs /proc for the resident set size")
def test_memory_is_flat_in_frames(tmp_path):
    """300 MB of samples (100 000 bodies x 50 frames) go through a bounded amount of memory."""
    n = 100_000
    spec = EmitterSpec("b", [builtin_prototype("leaf")], n, scales=np.full((n, 3), 0.05))
    rng = np.random.default_rng(1)
    base = [rng.random((n, 3), dtype=np.float32) for _ in range(3)]
    q = rng.normal(size=(n, 4)).astype(np.float32)
    rel = np.ones(n, bool)
    rss = []
    with InstancerWriter(tmp_path / "m.usdc", emitters=[spec], fps=24, start_frame=1, end_frame=50,
                         save_every_bytes=16 << 20) as w:
        for k in range(50):
            d = np.float32(k * 1e-3)  # new values every frame (crate would share repeated ones)
            w.write_frame(1 + k, base[0] + d, q + d, base[1] + d, base[2] + d, rel)
            rss.append(_rss_mb())
    written = 50 * n * 60 / 2**20
    growth = max(rss[10:]) - rss[10]
    assert written > 250 and growth < 80, (written, rss[10], max(rss[10:]))


# ----------------------------------------------------------------------------------------------
# parallel writers: value clips


def _all_values(stage, times):
    """{attribute path: [value at each time]} of every attribute under /World."""
    out = {}
    for prim in stage.Traverse():
        for a in prim.GetAttributes():
            out[str(a.GetPath())] = (a.GetTimeSamples(), [a.Get(t) for t in times])
    return out


@pytest.mark.parametrize("constants", [False, True])
def test_clips_compose_to_the_single_file(tmp_path, constants):
    """Written by 3 processes as value clips of 2 frames, the stage gives every attribute the
    same value as the one-file stage at every frame and half-frame (interpolation across clip
    boundaries included), with the same sample times; nothing else is left beside the output."""
    specs = make_specs(tmp_path)
    frames = synthetic_frames(9, 7)
    outs = {}
    for writers in (1, 3):
        out = tmp_path / f"w{writers}.usdc"
        with InstancerWriter(out, emitters=specs, fps=24, start_frame=10, end_frame=16, writers=writers,
                             frames_per_clip=2, time_sample_constants=constants) as w:
            for k, f in enumerate(frames):
                w.write_frame(10 + k, **f)
        outs[writers] = out
        if writers > 1:
            assert w.stats()["writers"] == 3 and w.stats()["clips"] == 3
    (folder,) = tmp_path.glob("w3.clips.*")
    assert folder == w.clip_dir
    clips = sorted(p.name for p in folder.iterdir())
    assert clips == ["manifest.usda", "w3.0000.usdc", "w3.0001.usdc", "w3.0002.usdc"]
    assert temp_files(tmp_path) == []
    assert validation_errors(outs[3], include_warnings=True) == []
    times = [Usd.TimeCode.Default()] + [t / 2 for t in range(18, 35)]
    one = _all_values(Usd.Stage.Open(str(outs[1])), times)
    many = _all_values(Usd.Stage.Open(str(outs[3])), times)
    assert one.keys() == many.keys()
    for name in one:
        prim_path, attr = name.rsplit(".", 1)
        if constants and prim_path.count("/") == 2 and attr in ("ids", "protoIndices", "scales",
                                                                 "primvars:displayColor"):
            # only time-sampled with clips: the same samples, no default
            assert one[name][0] == many[name][0] == list(range(10, 17)), name
            assert one[name][1][1:] == many[name][1][1:] and many[name][1][0] is None, name
            continue
        assert one[name] == many[name], name
    assert one["/World/leaves.positions"][0] == list(range(10, 17))
    # moved elsewhere together, the output still finds its clips (relative paths)
    moved = tmp_path / "moved"
    moved.mkdir()
    os.replace(outs[3], moved / "w3.usdc")
    os.replace(folder, moved / folder.name)
    stage = Usd.Stage.Open(str(moved / "w3.usdc"))
    assert stage.GetPrimAtPath("/World/leaves").GetAttribute("positions").Get(13.5) == \
        one["/World/leaves.positions"][1][times.index(13.5)]


def test_clip_writers_failures_leave_the_previous_output(tmp_path):
    """A bad frame, an exception in the caller, or a writer process that dies: the output file
    and the clip folder of an earlier run stay as they were, no temporary file or process is left."""
    specs = make_specs(tmp_path)
    frames = synthetic_frames(9, 4)
    out = tmp_path / "keep.usdc"
    with InstancerWriter(out, emitters=specs, fps=24, start_frame=1, end_frame=4, writers=2,
                         frames_per_clip=2) as w:
        for k, f in enumerate(frames):
            w.write_frame(1 + k, **f)
    (folder,) = tmp_path.glob("keep.clips.*")
    before = {p.name: p.read_bytes() for p in [out, *folder.iterdir()]}

    def unchanged():
        now = {p.name: p.read_bytes() for p in [out, *folder.iterdir()]}
        return now == before and temp_files(tmp_path) == [] and list(tmp_path.glob("keep.clips.*")) == [folder]

    with pytest.raises(ValueError, match="non-finite"):
        with InstancerWriter(out, emitters=specs, fps=24, start_frame=1, end_frame=4, writers=2,
                             frames_per_clip=2) as w:
            w.write_frame(1, **frames[0])
            w.write_frame(2, **dict(frames[1], velocities=np.full((9, 3), np.inf, np.float32)))
    assert unchanged()
    with pytest.raises(RuntimeError, match="injected"):
        with InstancerWriter(out, emitters=specs, fps=24, start_frame=1, end_frame=4, writers=2,
                             frames_per_clip=2) as w:
            w.write_frame(1, **frames[0])
            raise RuntimeError("injected")
    assert unchanged()
    from lightfall.output.clips import WriterProcessError

    with pytest.raises(WriterProcessError, match="writer process"):
        with InstancerWriter(out, emitters=specs, fps=24, start_frame=1, end_frame=4, writers=2,
                             frames_per_clip=2) as w:
            w.write_frame(1, **frames[0])
            procs = list(w._clips._procs)
            for p in procs:
                p.kill()
                p.wait()
            for k, f in enumerate(frames[1:]):
                w.write_frame(2 + k, **f)
    assert unchanged() and all(p.poll() is not None for p in procs)


@pytest.mark.parametrize("times", [[0, 1, 6, 7], [0, 1, 2, 3.5, 4.5, 5], [5, 6, 7], [0, 1, 2, 3, 4, 5], [8]])
def test_clips_match_one_file_for_any_frame_times(tmp_path, times):
    """Frames at any increasing times (gaps, fractions, not starting at start_frame or not
    reaching end_frame) read back as from one file: the same samples, the same values at
    every quarter frame."""
    specs = make_specs(tmp_path)
    frames = synthetic_frames(9, len(times))
    stages = []
    for writers in (1, 3):
        out = tmp_path / f"t{writers}.usdc"
        with InstancerWriter(out, emitters=specs, fps=24, start_frame=0, end_frame=8, writers=writers,
                             frames_per_clip=2) as w:
            for t, f in zip(times, frames):
                w.write_frame(t, **f)
        stages.append(Usd.Stage.Open(str(out)))
    quarter = [q / 4 for q in range(-2, 36)]
    one, many = (_all_values(st, quarter) for st in stages)
    for name in one:
        assert one[name] == many[name], name
    assert one["/World/leaves.positions"][0] == times


def _our_fds() -> list[str]:
    return [os.readlink(f"/proc/self/fd/{fd}") for fd in os.listdir("/proc/self/fd")
            if os.path.exists(f"/proc/self/fd/{fd}")]


@pytest.mark.skipif(not Path("/proc/self/fd").exists(), reason="needs /proc")
def test_clip_folders_are_replaced_with_the_file_and_nothing_leaks(tmp_path):
    """A clip folder is named by what the output holds: the same output written again gets the
    same name, a different one another. The output changes with one rename of the file, and the
    folder of the output it replaced goes (also when a one-file write replaces it) unless a copy
    of that output beside it still reads it. An unclosed writer that is garbage-collected stops
    its processes, closes its shared memory and leaves nothing behind."""
    specs = make_specs(tmp_path)
    frames, other = synthetic_frames(9, 3), synthetic_frames(9, 3, seed=1)
    out = tmp_path / "o.usdc"
    folders = []

    def positions(path):
        stage = Usd.Stage.Open(str(path))
        a = stage.GetPrimAtPath("/World/leaves").GetAttribute("positions")
        return a.GetTimeSamples(), np.array(a.Get(2))

    for writers, data in ((2, frames), (2, frames), (2, other), (1, frames)):
        with InstancerWriter(out, emitters=specs, fps=24, start_frame=1, end_frame=3, writers=writers,
                             frames_per_clip=1) as w:
            for k, f in enumerate(data):
                w.write_frame(1 + k, **f)
        folders.append(w.clip_dir)
        left = sorted(p.name for p in tmp_path.iterdir() if p.name not in ("assets", "copy.usdc"))
        kept = {folders[0].name} if (tmp_path / "copy.usdc").exists() else set()  # the copy reads it
        assert left == sorted({"o.usdc"} | kept | ({w.clip_dir.name} if writers > 1 else set())), left
        times, p2 = positions(out)
        assert times == [1, 2, 3] and np.allclose(p2, data[1]["positions"][:5] @ C.T, atol=1e-5)
        if len(folders) == 2:  # a copy of this output keeps reading its folder
            (tmp_path / "copy.usdc").write_bytes(out.read_bytes())
    assert folders[0] == folders[1] != folders[2]
    # the copy still reads the first output's clips; the folder it reads was kept
    assert folders[0].is_dir() and np.allclose(positions(tmp_path / "copy.usdc")[1], frames[1]["positions"][:5] @ C.T,
                                                atol=1e-5)
    (tmp_path / "copy.usdc").unlink()
    import shutil

    shutil.rmtree(folders[0])
    fds_before = _our_fds()
    w = InstancerWriter(out, emitters=specs, fps=24, start_frame=1, end_frame=3, writers=2, frames_per_clip=1)
    w.write_frame(1, **frames[0])
    w.write_frame(2, **frames[1])
    procs = list(w._clips._procs)
    assert any("lightfall-frames" in f for f in _our_fds())
    del w
    gc.collect()
    assert all(p.poll() is not None for p in procs)
    assert not any("lightfall-frames" in f for f in _our_fds()) and len(_our_fds()) <= len(fds_before)
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != "assets") == ["o.usdc"]


def test_clip_writer_processes_start_at_the_first_frame(tmp_path):
    """The clip writers' processes start at the first frame written, not with the writer (their
    imports would run beside the run's set-up: docs/performance.md, "Set-up"): none before it,
    all W after it, the frames written as ever; a writer aborted before any frame started none
    and leaves nothing behind."""
    specs = make_specs(tmp_path)
    frames = synthetic_frames(9, 3)
    out = tmp_path / "o.usdc"
    w = InstancerWriter(out, emitters=specs, fps=24, start_frame=1, end_frame=3, writers=3, frames_per_clip=1)
    assert w._clips._procs == []
    w.write_frame(1, **frames[0])
    procs = list(w._clips._procs)
    assert len(procs) == 3 and all(p.poll() is None for p in procs)
    for k, f in enumerate(frames[1:]):
        w.write_frame(2 + k, **f)
    w.close()
    assert all(p.poll() is not None for p in procs)
    stage = Usd.Stage.Open(str(out))
    a = stage.GetPrimAtPath("/World/leaves").GetAttribute("positions")
    assert a.GetTimeSamples() == [1, 2, 3]
    assert np.allclose(np.array(a.Get(2)), frames[1]["positions"][:5] @ C.T, atol=1e-5)
    kept = sorted(p.name for p in tmp_path.iterdir())
    w = InstancerWriter(tmp_path / "aborted.usdc", emitters=specs, fps=24, start_frame=1, end_frame=3, writers=2,
                        frames_per_clip=1)
    w.abort()
    assert w._clips._procs == [] and sorted(p.name for p in tmp_path.iterdir()) == kept


def test_every_body_at_every_time_code_is_the_run_and_the_file_is_sized_to_it(tmp_path, device, database):
    """The tree (its leaves hidden until released here, so visibility changes too), every frame:
    read back with pxr at every time code, each body (found by its id, in a shuffled emitter
    order of the ids the file lists) has the simulated position, velocity and angular velocity
    (float32, exactly as converted to the Y-up stage here), its orientation to the half precision
    of the one orientation attribute (pxr's instance transform within 2e-3 of the simulated
    rotation), and is drawn exactly when released. The file: one array entry per body, only the
    motion and the visibility sampled per frame, at most 46 B a body-frame (the
    PointInstancer's per-frame content: 3 x 12 B of float3 and 8 B of quath, the repeated
    frames of waiting and landed leaves stored once by crate)."""
    from lightfall.output.run import run_scene
    from lightfall.simulation.build import scene_simulator

    scene = load_scene(SCENES / "tree.toml")
    scene = scaled(scene, 80 / scene.total_count)
    scene.emitters[0].before_release = "hidden"
    out = tmp_path / "tree.usdc"
    run_scene(scene, out, device=device, progress=False, database=database)
    sim = scene_simulator(scene, device=device, database=database)
    frames = [sim.frame_arrays()]
    for _ in range(scene.frames - 1):
        sim.step()
        frames.append(sim.frame_arrays())
    stage = Usd.Stage.Open(str(out))
    pi = UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/leaves"))
    codes = pi.GetPositionsAttr().GetTimeSamples()
    assert codes == list(range(scene.start_frame, scene.end_frame + 1))
    mpu = scene.meters_per_unit
    body_ids = scene.body_ids
    for k, t in enumerate(codes):
        f = frames[k]
        ids = np.asarray(pi.GetIdsAttr().Get(t))
        row = np.searchsorted(body_ids, ids)  # the simulator's row of each instance, by id
        assert len(ids) == scene.total_count and np.array_equal(body_ids[row], ids)
        for name, want in (("positions", f.position @ C.T / mpu), ("velocities", f.velocity @ C.T / mpu),
                           ("angularVelocities", np.degrees(f.angular_velocity.astype(np.float64)) @ C.T)):
            got = np.asarray(pi.GetPrim().GetAttribute(name).Get(t), dtype=np.float64)
            np.testing.assert_allclose(got, want[row], rtol=1e-6, atol=1e-6 if name != "angularVelocities" else 1e-4,
                                       err_msg=f"{name} at {t}")
        xf = np.array(pi.ComputeInstanceTransformsAtTime(t, t, UsdGeom.PointInstancer.IncludeProtoXform,
                                                         UsdGeom.PointInstancer.IgnoreMask))
        lin = np.transpose(xf[:, :3, :3], (0, 2, 1)) / np.asarray(pi.GetScalesAttr().Get(t))[:, None, :]
        want = C @ rotation(f.orientation[row].astype(np.float64))
        assert np.abs(lin - want).max() < 2e-3, t
        mask = np.asarray(pi.ComputeMaskAtTime(t) or [True] * len(ids), dtype=bool)
        np.testing.assert_array_equal(mask, f.released[row], err_msg=f"visibility at {t}")
    layer = Sdf.Layer.FindOrOpen(str(out))
    prim = layer.GetPrimAtPath("/World/leaves")
    sampled = {a.name for a in prim.attributes if layer.GetNumTimeSamplesForPath(a.path)}
    # nothing static per frame: what does not change is a default, one orientation attribute
    assert sampled == {"positions", "velocities", "orientations", "angularVelocities", "invisibleIds", "extent"}
    per_body_frame = out.stat().st_size / (scene.total_count * scene.frames)
    assert per_body_frame <= 46, per_body_frame


def test_vt_arrays_in_one_copy_are_from_numpy_bit_for_bit():
    """The writer's Vt arrays (one memory copy into a new array) hold exactly the bytes
    FromNumpy makes, for every element layout it writes, contiguous or strided, empty or not;
    a layout of other dtype goes through FromNumpy's own conversion."""
    from pxr import Vt

    from lightfall.output.stage import vt_array

    rng = np.random.default_rng(7)
    xyz = rng.normal(size=(1001, 3)).astype(np.float32)
    cases = [(Vt.Vec3fArray, xyz), (Vt.Vec3fArray, xyz[::3]), (Vt.Vec3fArray, xyz[:0]),
             (Vt.QuathArray, rng.normal(size=(517, 4)).astype(np.float16)),
             (Vt.Int64Array, rng.integers(0, 1 << 40, 300)), (Vt.IntArray, rng.integers(-9, 9, 300).astype(np.int32)),
             (Vt.FloatArray, rng.normal(size=300).astype(np.float32)), (Vt.Vec3fArray, xyz.astype(np.float64))]
    for cls, a in cases:
        made = vt_array(cls, a)
        assert type(made) is cls
        assert np.asarray(made).tobytes() == np.asarray(cls.FromNumpy(a)).tobytes(), (cls, a.shape, a.dtype)
        assert len(made) == len(a)
