"""From the simulator's frame to the stage's, and back (numpy only, no pxr).

The simulator is z-up in metres with angular velocities in rad/s (docs/design.md §1). A stage
with ``upAxis = Y`` gets every point and vector (x, y, z) as (x, z, -y), a rotation of -90
degrees about x, and every orientation q as c * q with c that rotation, so that instances look
the same as in the z-up frame; positions and velocities are divided by ``metersPerUnit``;
angular velocities are written in degrees/s, as UsdGeom.PointInstancer expects
(docs/design.md §9).
"""

from __future__ import annotations

import math

import numpy as np

#: sin(45 degrees) = cos(45 degrees): the components of a 90-degree rotation quaternion.
_S = math.sqrt(0.5)


def z_to_y(v: np.ndarray) -> np.ndarray:
    """Points/vectors (N, 3) from z-up to Y-up: (x, y, z) -> (x, z, -y)."""
    out = np.empty_like(v)
    out[:, 0] = v[:, 0]
    out[:, 1] = v[:, 2]
    np.subtract(0, v[:, 1], out=out[:, 2])  # 0 - y: no negative zeros in the file
    return out


def quat_z_to_y(q: np.ndarray) -> np.ndarray:
    """Orientations (N, 4) xyzw from z-up to Y-up: c * q, c = -90 degrees about x."""
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    out = np.empty_like(q)
    np.subtract(x, w, out=out[:, 0])
    np.add(y, z, out=out[:, 1])
    np.subtract(z, y, out=out[:, 2])
    np.add(w, x, out=out[:, 3])
    out *= q.dtype.type(_S)
    return out


def unit_quats(q: np.ndarray) -> np.ndarray:
    """Normalised xyzw quaternions (same float dtype); zero ones become the identity. Rows
    already unit to float32 rounding (the simulator's) are returned as they are."""
    n2 = np.einsum("ij,ij->i", q, q)
    if len(n2) and float(np.max(np.abs(n2 - 1.0))) < 4e-7:
        return q
    bad = ~(n2 > 1e-24)
    if np.any(bad):
        q = q.copy()
        q[bad] = (0.0, 0.0, 0.0, 1.0)
        n2[bad] = 1.0
    return q * (1.0 / np.sqrt(n2))[:, None].astype(q.dtype)


def vector_to_stage(v: np.ndarray, up_axis: str, meters_per_unit: float) -> np.ndarray:
    """Points or vectors (N, 3) float32 (z-up, metres or metres per s, s^2) in the stage's axes
    and units, contiguous float32."""
    if up_axis == "Y":
        v = z_to_y(v)
    return np.ascontiguousarray(v * np.float32(1.0 / meters_per_unit) if meters_per_unit != 1.0 else v)


def frame_to_stage(positions: np.ndarray, orientations: np.ndarray, velocities: np.ndarray,
                   angular_velocities: np.ndarray, up_axis: str, meters_per_unit: float):
    """One frame's float32 simulator arrays (z-up; positions (N, 3) m, xyzw orientations (N, 4),
    velocities (N, 3) m/s, angular velocities (N, 3) rad/s) in the stage's frame: contiguous
    float32 (positions in units, unit orientations, velocities in units/s, angular velocities in
    degrees/s), in that order."""
    q = unit_quats(orientations)
    ang = angular_velocities
    if up_axis == "Y":
        ang, q = z_to_y(ang), quat_z_to_y(q)
    ang32 = np.ascontiguousarray(ang * np.float32(180.0 / math.pi))
    return (vector_to_stage(positions, up_axis, meters_per_unit), np.ascontiguousarray(q),
            vector_to_stage(velocities, up_axis, meters_per_unit), ang32)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products a * b of xyzw quaternions (..., 4)."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def y_to_z(p: np.ndarray) -> np.ndarray:
    """Points (N, 3) from Y-up back to z-up: (x, y, z) -> (x, -z, y)."""
    return np.column_stack([p[:, 0], -p[:, 2], p[:, 1]])


def quat_y_to_z(q: np.ndarray) -> np.ndarray:
    """Orientations (N, 4) xyzw (float64) from Y-up back to z-up: c * q, c = +90 degrees about x."""
    c = np.array([np.sin(np.pi / 4), 0.0, 0.0, np.cos(np.pi / 4)])
    return quat_mul(np.broadcast_to(c, q.shape), q)
