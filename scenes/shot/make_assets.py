"""Build the assets of ``scenes/shot/shot.toml`` beside this file (they are generated, not kept
in git): ``python scenes/shot/make_assets.py [folder]``.

- ``tree.usda`` (Y up, centimetres, as a DCC would write it): a trunk and a canopy of 1500
  leaves instanced by a ``PointInstancer`` (/Tree/Leaves, two prototypes, a green and a yellow
  leaf modelled flat in their x-y plane), laid on the canopy's ellipsoid;
- ``terrain.usda`` (Z up, metres): a 30 m x 30 m rolling terrain (/Ground/Terrain, 80 x 80
  nodes) and a bench (/Ground/Bench: a seat on two legs sunk into the ground);
- ``wind.nvdb``: a NanoVDB velocity grid written by Warp (``wp.Volume.save_to_nvdb``), a
  1.5 m/s breeze along +x that eddies around the trunk.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np


def terrain_height(x, y):
    """The terrain (m) at (x, y) m: gentle rolls, under 20 degrees."""
    return 0.35 * np.sin(0.35 * x + 0.4) * np.cos(0.3 * y) + 0.15 * np.sin(0.9 * y + 0.2 * x)


def box(lo, hi):
    v = np.array([[lo[0] if i & 1 == 0 else hi[0], lo[1] if i & 2 == 0 else hi[1], lo[2] if i & 4 == 0 else hi[2]]
                  for i in range(8)], float)
    t = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4], [2, 6, 3], [3, 6, 7],
                  [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])
    return v, t


def define_mesh(stage, path, vertices, triangles, color):
    from pxr import Gf, UsdGeom, Vt

    m = UsdGeom.Mesh.Define(stage, path)
    m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(vertices, dtype=np.float32)))
    m.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(triangles)))
    m.CreateFaceVertexIndicesAttr(Vt.IntArray(np.asarray(triangles).reshape(-1).tolist()))
    m.CreateDisplayColorAttr([Gf.Vec3f(*color)])
    lo, hi = np.min(vertices, axis=0), np.max(vertices, axis=0)
    m.CreateExtentAttr([Gf.Vec3f(*lo.tolist()), Gf.Vec3f(*hi.tolist())])
    return m


def make_terrain(path: Path) -> None:
    from pxr import Usd, UsdGeom

    from lightfall.shot.colliders import heightfield_triangles

    n = 80
    x = np.linspace(-15, 15, n)
    X, Y = np.meshgrid(x, x, indexing="ij")
    v, t = heightfield_triangles(terrain_height(X, Y), (-15.0, -15.0), 30.0 / (n - 1))
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/Ground").GetPrim())
    define_mesh(stage, "/Ground/Terrain", v, t, (0.32, 0.4, 0.18))
    # the bench, 2.5 m from the trunk, its legs sunk 10 cm into the terrain
    cx, cy = 2.5, -1.0
    z0 = float(terrain_height(cx, cy))
    parts = [box((cx - 0.8, cy - 0.22, z0 + 0.43), (cx + 0.8, cy + 0.22, z0 + 0.47)),
             box((cx - 0.75, cy - 0.2, z0 - 0.3), (cx - 0.65, cy + 0.2, z0 + 0.43)),
             box((cx + 0.65, cy - 0.2, z0 - 0.3), (cx + 0.75, cy + 0.2, z0 + 0.43))]
    verts = np.concatenate([p[0] for p in parts])
    tris = np.concatenate([p[1] + 8 * k for k, p in enumerate(parts)])
    define_mesh(stage, "/Ground/Bench", verts, tris, (0.45, 0.3, 0.18))
    stage.GetRootLayer().Save()


def leaf_outline(m=12):
    """A leaf outline (unit length along x, half as wide) as a fan of triangles."""
    s = np.linspace(0, np.pi, m)
    top = np.column_stack([0.5 * np.cos(s)[::-1], 0.25 * np.sin(s)[::-1]])
    pts = np.concatenate([[[0.0, 0.0]], top, top[1:-1][::-1] * [1, -1]])
    v = np.column_stack([pts, np.zeros(len(pts))])
    k = len(pts) - 1
    t = np.array([[0, 1 + i, 1 + (i + 1) % k] for i in range(k)])
    return v, t


def make_tree(path: Path, leaves: int = 1500, seed: int = 5) -> None:
    from pxr import Gf, Usd, UsdGeom, Vt

    from lightfall.shot.axes import quat_z_to_y, z_to_y
    from lightfall.shot.sources import onto_normal

    cm = 0.01
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, cm)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/Tree").GetPrim())
    ground = float(terrain_height(0.0, 0.0))
    # the trunk: an octagonal prism 0.3 m wide up to 3.2 m (internal frame, then to the file's)
    a = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    ring = np.column_stack([0.15 * np.cos(a), 0.15 * np.sin(a)])
    v = np.concatenate([np.column_stack([ring, np.full(8, ground - 0.3)]), np.column_stack([ring, np.full(8, 3.2)])])
    t = [[i, (i + 1) % 8, 8 + (i + 1) % 8] for i in range(8)] + [[i, 8 + (i + 1) % 8, 8 + i] for i in range(8)]
    define_mesh(stage, "/Tree/Trunk", z_to_y(v) / cm, np.array(t), (0.35, 0.24, 0.15))
    # the canopy's leaves on an ellipsoid around (0, 0, 4.2) m, radii (2.2, 2.2, 1.4), facing out
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(leaves, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    radii = np.array([2.2, 2.2, 1.4])
    pos = np.array([0.0, 0.0, 4.2]) + d * radii * rng.uniform(0.8, 1.0, (leaves, 1))
    normal = d / radii**2
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    q = onto_normal(normal)
    inst = UsdGeom.PointInstancer.Define(stage, "/Tree/Leaves")
    lv, lt = leaf_outline()
    for name, color in (("LeafGreen", (0.3, 0.5, 0.1)), ("LeafYellow", (0.75, 0.6, 0.12))):
        UsdGeom.Xform.Define(stage, f"/Tree/Leaves/Prototypes/{name}")
        define_mesh(stage, f"/Tree/Leaves/Prototypes/{name}/Geom", lv, lt, color)
    inst.CreatePrototypesRel().SetTargets(["/Tree/Leaves/Prototypes/LeafGreen", "/Tree/Leaves/Prototypes/LeafYellow"])
    qf = quat_z_to_y(q)
    inst.CreatePositionsAttr(Vt.Vec3fArray.FromNumpy((z_to_y(pos) / cm).astype(np.float32)))
    inst.CreateOrientationsAttr(Vt.QuathArray([Gf.Quath(float(w), float(x), float(y), float(z)) for x, y, z, w in qf]))
    size = rng.uniform(0.06, 0.08, leaves)  # m: the leaf's length
    inst.CreateScalesAttr(Vt.Vec3fArray.FromNumpy((np.column_stack([size, size, size]) / cm).astype(np.float32)))
    inst.CreateProtoIndicesAttr(Vt.IntArray((rng.uniform(size=leaves) < 0.35).astype(int).tolist()))
    inst.CreateIdsAttr(Vt.Int64Array(np.arange(leaves).tolist()))
    stage.GetRootLayer().Save()


def make_wind(path: Path) -> None:
    import warp as wp

    from lightfall.shot.wind import volume_from_grid

    wp.config.quiet = True
    ax = [np.arange(-15.0, 15.5, 1.0), np.arange(-15.0, 15.5, 1.0), np.arange(-1.0, 9.0, 1.0)]
    X = np.stack(np.meshgrid(*ax, indexing="ij"), axis=-1)
    r2 = X[..., 0] ** 2 + X[..., 1] ** 2
    eddy = 1.2 * np.exp(-r2 / 8.0)  # m/s: a swirl around the trunk
    u = np.zeros(X.shape)
    u[..., 0] = 1.5 * np.clip(X[..., 2] / 3.0, 0.0, 1.0) - eddy * X[..., 1] / 3.0
    u[..., 1] = eddy * X[..., 0] / 3.0
    u[..., 2] = 0.1 * np.sin(0.5 * X[..., 0])
    volume_from_grid(u, (ax[0][0], ax[1][0], ax[2][0]), 1.0, "cpu").save_to_nvdb(str(path))


def make_assets(folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    make_terrain(folder / "terrain.usda")
    make_tree(folder / "tree.usda")
    make_wind(folder / "wind.nvdb")


if __name__ == "__main__":
    make_assets(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parent)
