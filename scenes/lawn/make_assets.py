"""Build the asset of ``scenes/lawn/lawn.toml`` beside this file (generated, not kept in git):
``python scenes/lawn/make_assets.py [folder]``.

- ``ball.usda`` (Z up, metres): a ball of 0.25 m radius (/Yard/Ball, a latitude-longitude mesh)
  that rolls along +x across the lawn, from x = -3 m to x = 3 m between t = 4 s and t = 6.4 s
  (2.5 m/s), its translate and its turn about y time-sampled at every frame (24 fps, time
  code 1 + 24 t: the scene's start_frame and fps), as an animator's rolling ball would be.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

RADIUS = 0.25  # m
X0, X1 = -3.0, 3.0  # m
T0, T1 = 4.0, 6.4  # s
FPS, START_FRAME = 24.0, 1


def sphere(radius: float, rings: int = 12, segments: int = 20):
    """Vertices and triangles of a latitude-longitude sphere about the origin."""
    theta = np.linspace(0.0, np.pi, rings + 1)[1:-1]
    phi = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    v = np.column_stack([np.sin(t).ravel() * np.cos(p).ravel(), np.sin(t).ravel() * np.sin(p).ravel(),
                         np.cos(t).ravel()])
    v = np.vstack([[0.0, 0.0, 1.0], v, [0.0, 0.0, -1.0]]) * radius
    tris = []
    for j in range(segments):
        k = (j + 1) % segments
        tris.append([0, 1 + j, 1 + k])
        base = 1 + (rings - 2) * segments
        tris.append([len(v) - 1, base + k, base + j])
    for i in range(rings - 2):
        for j in range(segments):
            k = (j + 1) % segments
            a, b = 1 + i * segments + j, 1 + i * segments + k
            c, d = a + segments, b + segments
            tris += [[a, c, b], [b, c, d]]
    return v, np.asarray(tris)


def make_ball(path: Path) -> None:
    from pxr import Gf, Usd, UsdGeom, Vt

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/Yard").GetPrim())
    v, t = sphere(RADIUS)
    m = UsdGeom.Mesh.Define(stage, "/Yard/Ball")
    m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(v.astype(np.float32)))
    m.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(t)))
    m.CreateFaceVertexIndicesAttr(Vt.IntArray(t.reshape(-1).tolist()))
    m.CreateDisplayColorAttr([Gf.Vec3f(0.8, 0.15, 0.1)])
    move, turn = m.AddTranslateOp(), m.AddRotateYOp()
    for frame in range(int(T0 * FPS) - 1, int(T1 * FPS) + 2):
        s = np.clip((frame / FPS - T0) / (T1 - T0), 0.0, 1.0)
        x = X0 + s * (X1 - X0)
        move.Set(Gf.Vec3d(x, 0.0, RADIUS), START_FRAME + frame)
        turn.Set(float(np.degrees((x - X0) / RADIUS)), START_FRAME + frame)
    stage.GetRootLayer().Save()


def make_assets(folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    make_ball(folder / "ball.usda")
    print(f"wrote {folder / 'ball.usda'}")


if __name__ == "__main__":
    make_assets(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parent)
