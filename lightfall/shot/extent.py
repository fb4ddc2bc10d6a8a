"""The extent of a PointInstancer's instances at one frame (numpy only, no pxr).

``UsdGeomPointInstancer.ComputeExtentAtTime`` gives the union over the visible instances of each
prototype's box under the instance transform; :func:`instance_extent` computes the same box from
the arrays being written, in float32 arithmetic (equal to it within float32 rounding), in
chunks so that its scratch stays small whatever the count.
"""

from __future__ import annotations

import numpy as np


def instance_extent(positions: np.ndarray, orientations: np.ndarray, scales: np.ndarray,
                    proto_indices: np.ndarray, proto_lo: np.ndarray, proto_hi: np.ndarray,
                    visible: np.ndarray | None = None, chunk: int = 1 << 16) -> np.ndarray | None:
    """The axis-aligned box [[min], [max]] (float64 (2, 3)) of every instance's prototype box
    (``proto_lo``/``proto_hi`` (P, 3)) under scale, rotation (xyzw unit quaternions) and
    translation, as ``UsdGeomPointInstancer.ComputeExtentAtTime`` computes it (here in float32
    arithmetic: equal to it within float32 rounding); only the instances where ``visible``
    (bool (N,), all if None) is true count, and None if there are none."""
    n = len(positions)
    if n == 0 or (visible is not None and not visible.any()):
        return None
    lo_all = np.full(3, np.inf)
    hi_all = np.full(3, -np.inf)
    pc = (0.5 * (proto_lo + proto_hi)).astype(np.float32)
    ph = (0.5 * (proto_hi - proto_lo)).astype(np.float32)
    centred = not np.any(pc)
    single = len(pc) == 1
    for a in range(0, n, chunk):
        b = min(n, a + chunk)
        m = None if visible is None else visible[a:b]
        if m is not None and not m.any():
            continue
        # hidden instances get a box of half-size -inf: it widens neither min nor max
        pad = None if m is None or m.all() else np.where(m, np.float32(0), np.float32(-np.inf))
        x, y, z, w = np.ascontiguousarray(orientations[a:b].T)  # contiguous rows: faster arithmetic
        s = scales[a:b]
        h = np.ascontiguousarray((np.abs(s) * (ph[0] if single else ph[proto_indices[a:b]])).T)
        c = None if centred else np.ascontiguousarray((s * (pc[0] if single else pc[proto_indices[a:b]])).T)
        thick = bool(np.any(h[2])) or c is not None  # the third column is needed
        xx, yy, zz = x * x, y * y, z * z
        xy, xz, yz = x * y, x * z, y * z
        wx, wy, wz = w * x, w * y, w * z
        rows = (
            (1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy) if thick else None),
            (2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx) if thick else None),
            (2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy) if thick else None),
        )
        p = np.ascontiguousarray(positions[a:b].T)
        for i, r in enumerate(rows):
            half = np.abs(r[0])
            half *= h[0]
            t = np.abs(r[1])
            t *= h[1]
            half += t
            if thick and np.any(h[2]):
                t = np.abs(r[2])
                t *= h[2]
                half += t
            centre = p[i]
            if c is not None:
                centre = centre + r[0] * c[0] + r[1] * c[1] + r[2] * c[2]
            if pad is not None:
                half += pad
            lo_all[i] = min(lo_all[i], float(np.min(centre - half)))
            hi_all[i] = max(hi_all[i], float(np.max(centre + half)))
    return np.stack([lo_all, hi_all])
