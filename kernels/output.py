"""The USD writer's per-frame arrays, prepared on the device before the copy to the host
(docs/design.md §12): positions, velocities and accelerations in the stage's axes and units,
unit orientations in the stage's frame at full and half precision, angular velocities in
degrees/s, and each emitter's extent (the union of every instance's prototype box under its
transform, what ``UsdGeomPointInstancer.ComputeExtentAtTime`` gives with all instances drawn).
"""

import warp as wp

#: sin(45 degrees): the components of the -90 degree turn about x from z-up to Y-up.
S45 = wp.constant(0.70710678118654752)

vec4h = wp.types.vector(length=4, dtype=wp.float16)


@wp.func
def to_stage(v: wp.vec3, up_y: int, scale: float) -> wp.vec3:
    """A z-up vector in the stage's axes ((x, y, z) -> (x, z, -y) for Y-up) times ``scale``."""
    if up_y != 0:
        return wp.vec3(v[0], v[2], 0.0 - v[1]) * scale
    return v * scale


@wp.func
def usd_rotation(x: float, y: float, z: float, w: float):
    """The rotation (column-vector form) that USD builds from the quaternion xyzw as it is, not
    normalised (``GfMatrix4d::SetRotate``): what ``ComputeExtentAtTime`` turns a prototype's
    box by."""
    return wp.mat33(1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y),
                    2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x),
                    2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y))


@wp.kernel
def stage_frame(
    # Model: the stage's axes (up_y != 0: Y-up) and 1 / metres per unit; the given index of
    # each slot; per body (given order) its emitter and its prototype box's centre and half
    # size under its scale (stage units, body frame):
    up_y: int,
    inv_mpu: float,
    body_index: wp.array(dtype=wp.int32),
    body_group: wp.array(dtype=wp.int32),
    box_centre: wp.array(dtype=wp.vec3),
    box_half: wp.array(dtype=wp.vec3),
    # Data in (the simulator's slots; z up, SI):
    position: wp.array(dtype=wp.vec3),
    orientation: wp.array(dtype=wp.quat),
    velocity: wp.array(dtype=wp.vec3),
    angular_velocity: wp.array(dtype=wp.vec3),
    flags: wp.array(dtype=wp.int32),
    # Data out (the given order; the extents per emitter, reset by the caller):
    position_out: wp.array(dtype=wp.vec3),
    orientation_out: wp.array(dtype=wp.quat),
    orientation_h_out: wp.array(dtype=vec4h),
    velocity_out: wp.array(dtype=wp.vec3),
    angular_velocity_out: wp.array(dtype=wp.vec3),
    flags_out: wp.array(dtype=wp.int32),
    extent_lo: wp.array(dtype=wp.vec3),
    extent_hi: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    j = body_index[i]
    q = wp.normalize(orientation[i])
    if up_y != 0:  # c * q, c = -90 degrees about x
        q = wp.quat(S45 * (q[0] - q[3]), S45 * (q[1] + q[2]), S45 * (q[2] - q[1]), S45 * (q[3] + q[0]))
    p = to_stage(position[i], up_y, inv_mpu)
    position_out[j] = p
    orientation_out[j] = q
    qh = vec4h(wp.float16(q[0]), wp.float16(q[1]), wp.float16(q[2]), wp.float16(q[3]))
    orientation_h_out[j] = qh
    velocity_out[j] = to_stage(velocity[i], up_y, inv_mpu)
    angular_velocity_out[j] = to_stage(angular_velocity[i], up_y, 57.295779513082323)
    flags_out[j] = flags[i]
    # the rotation readers build from the orientation written (half precision, USD's formula)
    r = usd_rotation(wp.float32(qh[0]), wp.float32(qh[1]), wp.float32(qh[2]), wp.float32(qh[3]))
    c = p + r * box_centre[j]
    h = box_half[j]
    half = wp.vec3(wp.abs(r[0, 0]) * h[0] + wp.abs(r[0, 1]) * h[1] + wp.abs(r[0, 2]) * h[2],
                   wp.abs(r[1, 0]) * h[0] + wp.abs(r[1, 1]) * h[1] + wp.abs(r[1, 2]) * h[2],
                   wp.abs(r[2, 0]) * h[0] + wp.abs(r[2, 1]) * h[1] + wp.abs(r[2, 2]) * h[2])
    g = body_group[j]
    wp.atomic_min(extent_lo, g, c - half)
    wp.atomic_max(extent_hi, g, c + half)
