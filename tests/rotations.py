"""Quaternion helpers of the tests (x, y, z, w order, as Warp and USD store them)."""

import numpy as np


def quat_mul(a, b):
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def rotation_between(q0, q1):
    """The rotation vector (rad, world frame) that turns orientation q0 into q1, the shorter way."""
    dq = quat_mul(q1, q0 * [-1.0, -1.0, -1.0, 1.0])
    dq = np.where(dq[..., 3:] < 0, -dq, dq)
    s = np.linalg.norm(dq[..., :3], axis=-1)
    return dq[..., :3] * np.where(s > 1e-12, 2.0 * np.arctan2(s, dq[..., 3]) / np.maximum(s, 1e-30), 0.0)[..., None]


def rate_against_orientation(sim, fps: float, seconds: float):
    """Run ``sim`` (at ``fps`` frames/s) for ``seconds`` and compare each frame's angular
    velocity with the central difference of the orientations of the frames either side.
    Returns reported - central and central (rad/s, frames 1 .. n-2, bodies in the given order),
    the mask of the frames whose neighbours lie in one segment and on one side of a blend
    window's end (the rate is continuous only there, and a difference across it first order),
    and the mask of the frames inside a blend window."""
    from lightfall.kernels.flags import BodyFlags

    q, w, count, blend = [], [], [], []
    for _ in range(int(seconds * fps)):
        sim.step()
        f = sim.frame_arrays()
        q.append(f.orientation.astype(np.float64))
        w.append(f.angular_velocity.astype(np.float64))
        count.append(sim.body_values("segment_count"))
        blend.append((sim.body_values("flags") & BodyFlags.SLERP) != 0)
    q, w, count, blend = map(np.array, (q, w, count, blend))
    central = rotation_between(q[:-2], q[2:]) * fps / 2
    smooth = (count[2:] == count[:-2]) & (blend[2:] == blend[:-2])
    return w[1:-1] - central, central, smooth, blend[1:-1]
