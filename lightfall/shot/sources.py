"""Bodies from the user's USD assets (``region = { kind = "usd", ... }``; the prims are read by
lightfall.shot.usd_source): each body's release position, orientation and, for an instancer, its
scale and prototype, as pure functions of (seed, body id) like every other per-body value
(lightfall.scene.population).

- a ``Mesh``: a point uniform by area on its (chosen) triangles, the body's normal (body z)
  along the face's normal, its heading about it uniform;
- ``Points``: body k (the emitter's k-th body) at point k, its orientation the release's own;
- a ``PointInstancer``: body k is instance k (position, orientation, scale, prototype).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lightfall.shot.usd_source import SourceInstances, SourceMesh


@dataclass(frozen=True)
class SourceBodies:
    """Per-body release values from a source (rows of the emitter's bodies)."""

    #: Release positions (N, 3) m, z up.
    position: np.ndarray
    #: Release orientations (N, 4) xyzw, or None: the motion's own.
    orientation: np.ndarray | None = None
    #: Per-instance scales (N, 3) along the prototype's axes, or None: the body's sizes.
    scale: np.ndarray | None = None
    #: Prototype index (N,) of each body, or None.
    proto_index: np.ndarray | None = None
    #: Release velocities (N, 3) m/s of a moving source (its points' or instances'), or None: at rest.
    velocity: np.ndarray | None = None


def _axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    h = 0.5 * angle
    return np.column_stack([axis * np.sin(h)[:, None], np.cos(h)])


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    av, aw = a[:, :3], a[:, 3:]
    bv, bw = b[:, :3], b[:, 3:]
    return np.column_stack([aw * bv + bw * av + np.cross(av, bv), aw * bw - np.sum(av * bv, 1, keepdims=True)])


def onto_normal(n: np.ndarray) -> np.ndarray:
    """The smallest rotations (N, 4) xyzw taking +z to the unit normals ``n`` (N, 3)."""
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, n)
    s = np.linalg.norm(axis, axis=1)
    c = n[:, 2]
    safe = np.where(s > 1e-12, s, 1.0)
    axis = np.where((s > 1e-12)[:, None], axis / safe[:, None], np.array([1.0, 0.0, 0.0]))
    return _axis_angle(axis, np.arctan2(s, c))


def mesh_points(vertices: np.ndarray, triangles: np.ndarray, u: list[np.ndarray], values=None):
    """Points uniform by area on the triangles, from uniform draws ``u`` = [u0, u1, u2] (each
    (N,) in [0, 1)): u0 picks a triangle by its area, (u1, u2) the point in it (the square-root
    map); and the unit normals (N, 3) of their triangles (by their winding); with per-vertex
    ``values`` (V, 3) also those interpolated at the points."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    cross = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(cross, axis=1)
    if not area.sum() > 0:
        raise ValueError("the triangles have no area")
    cdf = np.cumsum(area) / area.sum()
    t = np.minimum(np.searchsorted(cdf, u[0], side="right"), len(cdf) - 1)
    r = np.sqrt(u[1])[:, None]
    w = u[2][:, None]
    p = (1 - r) * a[t] + r * (1 - w) * b[t] + r * w * c[t]
    n = cross[t] / np.maximum(2 * area[t], 1e-300)[:, None]
    if values is not None:
        v = values
        return p, n, (1 - r) * v[triangles[t, 0]] + r * (1 - w) * v[triangles[t, 1]] + r * w * v[triangles[t, 2]]
    return p, n


def source_bodies(source, u: list[np.ndarray], local: np.ndarray) -> SourceBodies:
    """The release values of an emitter's bodies of ``local`` index (N,) (0 .. count-1) from a
    lightfall.shot.usd_source prim: ``u`` four uniform draws per body (N,) (position, heading)."""

    if isinstance(source, SourceMesh):
        if source.velocity is not None:
            p, n, v = mesh_points(source.vertices, source.triangles, u[:3], source.velocity)
        else:
            (p, n), v = mesh_points(source.vertices, source.triangles, u[:3]), None
        q = _quat_mul(onto_normal(n), _axis_angle(np.tile([0.0, 0.0, 1.0], (len(p), 1)), 2 * np.pi * u[3]))
        return SourceBodies(p, q, velocity=v)
    k = np.asarray(local, dtype=np.int64)
    v = None if source.velocity is None else source.velocity[k]
    if isinstance(source, SourceInstances):
        return SourceBodies(source.position[k], source.orientation[k], source.scale[k], source.proto_index[k], v)
    return SourceBodies(source.points[k], velocity=v)
