"""Prototype geometry of the PointInstancer output (docs/design.md §9), without pxr.

Built-in prototypes are meshes in the body frame of :mod:`lightfall.physics.bodies` (broadside plane
x-y, span axis x, chord y, normal z) at **unit size**: 1 along x and 1 along y. Each instance's
``scales`` = (length, chord, thickness) in metres (over the stage's metres per unit) brings it
to its body's size, so one prototype serves every size of an emitter. Flat shapes (disk,
ellipse, rectangle, leaf) are one-sided polygons at z = 0 marked double-sided (USD
``doubleSided``): a thin plate seen from both sides, with +z vertex normals and ``st``
texture coordinates over the unit square. A ``mesh`` body's prototype is its own closed mesh,
normalised by its (length, chord, thickness).

Referenced user assets are described by :class:`AssetPrototype`; :mod:`lightfall.output.stage`
references them.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from lightfall.physics.bodies import Body, ellipse_outline, leaf_outline, polygon_area, rectangle_outline

#: Outline vertices of the round built-in prototypes (disk, ellipse, leaf).
PROTOTYPE_RESOLUTION = 48


@dataclass(frozen=True)
class ProtoMesh:
    """A prototype mesh (unit size, body frame; see the module docstring)."""

    #: Prim name under ``<instancer>/Prototypes``.
    name: str
    #: Vertices (float32 (P, 3)).
    points: np.ndarray = field(repr=False)
    #: Vertices per face (int32 (F,)).
    face_vertex_counts: np.ndarray = field(repr=False)
    #: Vertex indices of the faces, concatenated (int32).
    face_vertex_indices: np.ndarray = field(repr=False)
    #: Per-vertex normals (float32 (P, 3)), or None to let the renderer compute them.
    normals: np.ndarray | None = field(default=None, repr=False)
    #: Per-vertex texture coordinates (float32 (P, 2)) or None.
    st: np.ndarray | None = field(default=None, repr=False)
    #: Whether both sides are rendered (a thin plate).
    double_sided: bool = True

    @property
    def extent(self) -> np.ndarray:
        """Bounding box [[min x, y, z], [max x, y, z]] (float32 (2, 3))."""
        return np.stack([self.points.min(axis=0), self.points.max(axis=0)]).astype(np.float32)


@dataclass(frozen=True)
class AssetPrototype:
    """A referenced USD asset, modelled at unit size in the body frame (after ``scale``)."""

    #: Prim name under ``<instancer>/Prototypes``.
    name: str
    #: The asset file (absolute path).
    asset: Path
    #: Prim inside the asset, or None for its defaultPrim.
    prim: str | None = None
    #: Scale applied to the referenced asset (its prototype Xform's scale op).
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)


def _triangulate(poly: np.ndarray) -> np.ndarray:
    """Triangles (T, 3) of a simple counter-clockwise polygon: ear clipping (O(M^2))."""
    idx = list(range(len(poly)))
    tris = []

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    guard = 0
    while len(idx) > 3 and guard < 10 * len(poly) ** 2:
        guard += 1
        m = len(idx)
        for k in range(m):
            i0, i1, i2 = idx[(k - 1) % m], idx[k], idx[(k + 1) % m]
            a, b, c = poly[i0], poly[i1], poly[i2]
            if cross(a, b, c) <= 0:
                continue  # reflex or degenerate corner
            inside = False
            for j in idx:
                if j in (i0, i1, i2):
                    continue
                p = poly[j]
                if cross(a, b, p) >= 0 and cross(b, c, p) >= 0 and cross(c, a, p) >= 0:
                    inside = True
                    break
            if not inside:
                tris.append((i0, i1, i2))
                idx.pop(k)
                break
        else:
            break
    if len(idx) == 3:
        tris.append(tuple(idx))
    return np.asarray(tris, dtype=np.int32)


def plate_mesh(name: str, outline: np.ndarray) -> ProtoMesh:
    """A double-sided plate at z = 0 from a counter-clockwise outline (M, 2) (already at unit
    size). A fan from the centroid when the outline is star-shaped about it (even triangles
    for round shapes), ear clipping otherwise."""
    poly = np.asarray(outline, dtype=np.float64)
    if polygon_area(poly) < 0:
        poly = poly[::-1]
    m = len(poly)
    centre = poly.mean(axis=0)
    nxt = np.roll(poly, -1, axis=0)
    fan_ok = np.all((poly[:, 0] - centre[0]) * (nxt[:, 1] - centre[1])
                    - (poly[:, 1] - centre[1]) * (nxt[:, 0] - centre[0]) > 0)
    if fan_ok:
        pts2 = np.vstack([poly, centre])
        i = np.arange(m, dtype=np.int32)
        tris = np.stack([np.full(m, m, dtype=np.int32), i, (i + 1) % m], axis=1)
    else:
        pts2 = poly
        tris = _triangulate(poly)
    points = np.column_stack([pts2, np.zeros(len(pts2))]).astype(np.float32)
    lo, hi = pts2.min(axis=0), pts2.max(axis=0)
    st = ((pts2 - lo) / np.where(hi > lo, hi - lo, 1.0)).astype(np.float32)
    normals = np.tile(np.array([0.0, 0.0, 1.0], dtype=np.float32), (len(points), 1))
    return ProtoMesh(name, points, np.full(len(tris), 3, dtype=np.int32), tris.reshape(-1).astype(np.int32),
                     normals, st, True)


def builtin_prototype(shape: str, resolution: int = PROTOTYPE_RESOLUTION) -> ProtoMesh:
    """The unit-size built-in prototype of a flat shape (disk, ellipse, rectangle, leaf)."""
    if shape in ("disk", "ellipse"):
        return plate_mesh(shape, ellipse_outline(1.0, 1.0, resolution))
    if shape == "rectangle":
        return plate_mesh(shape, rectangle_outline(1.0, 1.0))
    if shape == "leaf":
        return plate_mesh(shape, leaf_outline(1.0, 1.0, resolution))
    raise ValueError(f"no built-in prototype for shape {shape!r}; use prototype_for_body for meshes")


def prototype_for_body(body: Body, resolution: int = PROTOTYPE_RESOLUTION, name: str | None = None) -> ProtoMesh:
    """The unit-size prototype of a body: the built-in plate of its shape, a plate of its own
    outline, or its closed mesh divided by (length, chord, thickness)."""
    name = name or body.shape
    size = np.array([body.length, body.chord, body.thickness])
    if body.mesh is not None:
        v, f = body.mesh
        pts = (v / size).astype(np.float32)
        return ProtoMesh(name, pts, np.full(len(f), 3, dtype=np.int32), f.reshape(-1).astype(np.int32),
                         None, None, False)
    if body.shape in ("disk", "ellipse", "rectangle", "leaf"):
        return replace(builtin_prototype(body.shape, resolution), name=name)
    outline = body.outline / size[:2]
    if len(outline) > 4 * resolution:  # keep instanced geometry light
        outline = outline[:: int(np.ceil(len(outline) / (4 * resolution)))]
    return plate_mesh(name, outline)


def emitter_prototypes(emitter) -> list[ProtoMesh | AssetPrototype]:
    """The prototypes of a :class:`~lightfall.scene.schema.Emitter`, in proto-index order; bodies
    detached from a source instancer (a ``usd`` region) draw its own prototypes, referenced."""
    cfg = emitter.prototype
    src = getattr(emitter.region, "source", None)
    if cfg.kind == "builtin" and src is not None and getattr(src, "prototypes", None):
        names = [p.rsplit("/", 1)[-1] for p in src.prototypes]
        return [AssetPrototype(n if names.count(n) == 1 else f"{n}_{k}", src.asset, p)
                for k, (n, p) in enumerate(zip(names, src.prototypes))]
    if cfg.kind == "asset":
        out, used = [], set()
        for k, path in enumerate(cfg.assets):
            stem = "".join(ch if ch.isalnum() or ch == "_" else "_" for ch in Path(path).stem) or "asset"
            if stem[0].isdigit():
                stem = f"_{stem}"
            name = stem if stem not in used else f"{stem}_{k}"
            used.add(name)
            out.append(AssetPrototype(name, Path(path), cfg.prim, tuple(cfg.scale)))
        return out
    return [prototype_for_body(emitter.body, name=emitter.shape)]
