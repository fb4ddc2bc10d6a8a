"""Piles: landed bodies resting on each other, moving colliders pushing them, the wind lifting
them again (Warp functions; docs/design.md §20, host side lightfall.scene.pile).

A body in the pile has a *rest pose*: where its settle (lightfall.kernels.landing) ends. The
rest poses of the previous step are the pile's contact structure: ``rest_point`` /
``rest_quat`` / ``rest_rank`` (the step of the body's contact, -1 for a body not in the pile),
indexed by the model's slot, with a grouped ``wp.HashGrid`` over the rest points (the bodies
in the pile its group :data:`PILE_GROUP`), rebuilt on the device at a frame's start where a
rest pose changed (lightfall.scene.pile.PileState). A settling body reads only those arrays and
writes its own rest pose into the ``next_*`` arrays, copied over the read ones after each step
that wrote them (``changed``): every body reads the same data whatever the launch's split into
CPU ranges or the order its threads run, and the result depends on no write order.

A body rests on the bodies *below* it: those whose contact came first (lower rank), or in the
same step and of lower body id (a strict order, so two bodies never climb on each other). Its
rest plane (its mid-surface) is fitted to the support under five probes of its footprint (the
centre and the outline's extremes along body x and y): the base surface (the ground or the
collider face it touched) plus half its thickness, or a body below plus half their summed
thicknesses; the fit's slope is at most ``max_tilt_tan``. The plane is then raised until it
clears, by half the summed thicknesses, each body below whose outline overlaps its own, and the
base by half its thickness: the clearance from a plane is affine over the footprint, so its
least value over the overlap is at least its value at either outline's extreme point along
the clearance's descent (exact where that point lies in the other outline), which the raise
uses (never inside; at most a sliver above where the overlap's extreme is an edge crossing).
Every settle step repeats this from the previous step's rest poses (a Jacobi sweep over the
order "below": a stack of bodies that touched down in one step is exact after as many steps
as it is high), for ``settle_extra`` s after the settle's own time before the body is landed.
"""

from typing import Any

import warp as wp

from lightfall.kernels.landing import (
    OUTLINE_ELLIPSE,
    Colliders,
    MeshRecord,
    NoColliders,
    QueryColliders,
    SettlePose,
    outline_support,
    settle_pose_on,
)
from lightfall.kernels.transient import Jet, jets_velocity
from lightfall.kernels.wind import wind_bilinear, wind_cell

#: The hash grid's group of the bodies in the pile (the others: group 1, never visited).
PILE_GROUP = wp.constant(0)


@wp.struct
class Pile:
    """The pile's contact structure and options as the advance kernel reads them (N bodies,
    arrays in the model's slots, whole: a CPU range's launch reads every body's)."""

    enabled: int  # != 0: bodies stack, re-lift and are pushed by moving colliders
    grid: wp.uint64  # wp.HashGrid over rest_point, grouped: group 0 the bodies in the pile
    radius: float  # m: the grid's query radius (the largest two outline reaches, plus slack)
    first: int  # the launch's first slot (a CPU range's start)
    max_tilt_tan: float  # tan of the steepest rest plane on other bodies
    settle_extra: float  # s: rest-plane updates after the settle's own time
    ustar_per_speed: float  # kappa / ln(h0 / z0): the log law's u* per grid wind speed at h0
    hop: float  # relative hop height over the body's length at twice the threshold
    # Model (N,):
    body_id: wp.array(dtype=wp.int32)  # global id (tie-break of the order "below")
    thickness: wp.array(dtype=float)  # m
    half_size: wp.array(dtype=wp.vec2)  # m
    outline: wp.array(dtype=wp.uint8)
    threshold: wp.array(dtype=float)  # m/s: the friction velocity u* that re-lifts the body (<= 0: never)
    jet_ustar: float  # a jet's friction velocity on the ground per its air speed at the body (resting_step)
    # Data in (the previous step's rest poses):
    rest_point: wp.array(dtype=wp.vec3)  # m: rest position (mid-surface centre)
    rest_quat: wp.array(dtype=wp.quat)
    rest_rank: wp.array(dtype=wp.int32)  # step of the contact; -1: not in the pile
    support: wp.array(dtype=wp.int32)  # slot of the body a body's rest plane lies on most (-1: its base)
    # Data out (this step's):
    next_point: wp.array(dtype=wp.vec3)
    next_quat: wp.array(dtype=wp.quat)
    next_rank: wp.array(dtype=wp.int32)
    next_support: wp.array(dtype=wp.int32)  # each body's own support (support itself but in a probe)
    changed: wp.array(dtype=wp.int32)  # (1,) set to 1 by a step that writes the next arrays


@wp.struct
class PileInput:
    """The advance kernel's pile: one :class:`Pile` record, or none (no pile). A struct, not an
    array parameter: the CPU backend would copy a kernel's whole argument block for every
    body where a parameter is an array."""

    records: wp.array(dtype=Pile)


@wp.struct
class RestPlane:
    """A body's rest plane: a point of it under the footprint's centre (m) and its unit normal;
    ``support`` the slot of the body below that sets the highest of its probes' heights (-1:
    none, the base)."""

    point: wp.vec3
    normal: wp.vec3
    support: int


@wp.struct
class Relift:
    """A resting body set moving: go != 0, with the velocity (m/s) its flight starts with."""

    go: int
    velocity: wp.vec3


@wp.func
def is_below(rank_j: int, id_j: int, rank_i: int, id_i: int) -> bool:
    """Body j lies below body i: its contact came first, or in the same step with a lower id."""
    return rank_j < rank_i or (rank_j == rank_i and id_j < id_i)


@wp.func
def plane_height(p: wp.vec3, n: wp.vec3, x: float, y: float) -> float:
    """Height (m) at (x, y) of the plane through ``p`` with normal ``n`` (n_z > 0)."""
    return p[2] - (n[0] * (x - p[0]) + n[1] * (y - p[1])) / n[2]


@wp.func
def up_normal(q: wp.quat) -> wp.vec3:
    """The body normal of ``q`` turned to point up."""
    n = wp.quat_rotate(q, wp.vec3(0.0, 0.0, 1.0))
    if n[2] < 0.0:
        n = -n
    return n


@wp.func
def inside_outline(p: wp.vec3, q: wp.quat, half_size: wp.vec2, outline: int, n: wp.vec3, x: float,
                   y: float) -> bool:
    """Whether the vertical line through (x, y) meets the outline of the body at ``p``, ``q``
    (``n`` its upward normal)."""
    s = wp.vec3(x, y, plane_height(p, n, x, y))
    loc = wp.quat_rotate_inv(q, s - p)
    if outline == OUTLINE_ELLIPSE:
        u = loc[0] / wp.max(half_size[0], 1.0e-9)
        v = loc[1] / wp.max(half_size[1], 1.0e-9)
        return u * u + v * v <= 1.0
    return wp.abs(loc[0]) <= half_size[0] and wp.abs(loc[1]) <= half_size[1]


@wp.func
def extreme_point(p: wp.vec3, q: wp.quat, half_size: wp.vec2, outline: int, d: wp.vec2) -> wp.vec2:
    """The (x, y) of the outline point that reaches farthest along the horizontal direction ``d``."""
    ex = wp.quat_rotate(q, wp.vec3(1.0, 0.0, 0.0))
    ey = wp.quat_rotate(q, wp.vec3(0.0, 1.0, 0.0))
    cx = ex[0] * d[0] + ex[1] * d[1]
    cy = ey[0] * d[0] + ey[1] * d[1]
    a = half_size[0]
    b = half_size[1]
    off = wp.vec3(0.0)
    if outline == OUTLINE_ELLIPSE:
        r = wp.sqrt(a * a * cx * cx + b * b * cy * cy)
        if r > 1.0e-12:
            off = ex * (a * a * cx / r) + ey * (b * b * cy / r)
    else:
        off = ex * (a * wp.sign(cx)) + ey * (b * wp.sign(cy))
    return wp.vec2(p[0] + off[0], p[1] + off[1])


@wp.func
def clearance_raise(c0: wp.vec3, g: wp.vec2, p_i: wp.vec3, q_i: wp.quat, half_i: wp.vec2, outline_i: int,
                    p_j: wp.vec3, n_j: wp.vec3, q_j: wp.quat, half_j: wp.vec2, outline_j: int, gap: float) -> float:
    """How far (m, >= 0) the plane z = c0_z + g . (x - c0_xy) must rise to clear body j's plane by
    ``gap`` over the overlap of the two outlines (the module docstring's bound)."""
    g_j = wp.vec2(-n_j[0] / n_j[2], -n_j[1] / n_j[2])
    d = g_j - g  # the clearance falls fastest along -(g - g_j)
    dl = wp.length(d)
    if dl > 1.0e-9:
        d = d / dl
    else:
        d = wp.vec2(1.0, 0.0)
    sa = extreme_point(p_i, q_i, half_i, outline_i, d)
    sb = extreme_point(p_j, q_j, half_j, outline_j, d)
    ca = c0[2] + g[0] * (sa[0] - c0[0]) + g[1] * (sa[1] - c0[1]) - plane_height(p_j, n_j, sa[0], sa[1]) - gap
    cb = c0[2] + g[0] * (sb[0] - c0[0]) + g[1] * (sb[1] - c0[1]) - plane_height(p_j, n_j, sb[0], sb[1]) - gap
    return wp.max(0.0, -wp.max(ca, cb))


@wp.func
def overlaps(p_i: wp.vec3, q_i: wp.quat, half_i: wp.vec2, outline_i: int, n_i: wp.vec3, p_j: wp.vec3, q_j: wp.quat,
             half_j: wp.vec2, outline_j: int, n_j: wp.vec3) -> bool:
    """Whether the two outlines' footprints overlap: the centre or one of eight rim points of
    either inside the other's."""
    for side in range(2):
        pa = p_i
        qa = q_i
        ha = half_i
        oa = outline_i
        pb = p_j
        qb = q_j
        hb = half_j
        ob = outline_j
        nb = n_j
        if side == 1:
            pa = p_j
            qa = q_j
            ha = half_j
            oa = outline_j
            pb = p_i
            qb = q_i
            hb = half_i
            ob = outline_i
            nb = n_i
        if inside_outline(pb, qb, hb, ob, nb, pa[0], pa[1]):
            return True
        ex = wp.quat_rotate(qa, wp.vec3(ha[0], 0.0, 0.0))
        ey = wp.quat_rotate(qa, wp.vec3(0.0, ha[1], 0.0))
        for k in range(8):
            ang = float(k) * (0.25 * wp.pi)
            cx = wp.cos(ang)
            cy = wp.sin(ang)
            if oa != OUTLINE_ELLIPSE and k % 2 == 1:
                cx = wp.sign(cx)
                cy = wp.sign(cy)
            s = pa + ex * cx + ey * cy
            if inside_outline(pb, qb, hb, ob, nb, s[0], s[1]):
                return True
    return False


@wp.func
def footprint_probe(p: wp.vec3, ex: wp.vec3, ey: wp.vec3, k: int) -> wp.vec3:
    """Probe ``k`` of a body's footprint (m): 0 +x, 1 -x, 2 +y, 3 -y of its centre ``p`` by its
    half extents ``ex``, ``ey`` (world)."""
    if k == 0:
        return p + ex
    if k == 1:
        return p - ex
    if k == 2:
        return p + ey
    return p - ey


@wp.func
def lies_beneath(pile: Pile, j: int, gi: int, rank: int, id_i: int, p: wp.vec3, reach: float) -> bool:
    """Whether resting slot ``j`` is one body slot ``gi`` (contact rank ``rank``, id ``id_i``,
    its footprint's centre ``p`` and outline ``reach``, m) can rest on: another body, at rest,
    landed before it (:func:`is_below`), near enough horizontally for the outlines to overlap
    (their centres no farther apart than the two reaches: every other test would fail)."""
    if j == gi:
        return False
    r_j = pile.rest_rank[j]
    if r_j < 0 or not is_below(r_j, pile.body_id[j], rank, id_i):
        return False
    d = pile.rest_point[j] - p
    half_j = pile.half_size[j]
    r = reach + wp.max(half_j[0], half_j[1])
    return d[0] * d[0] + d[1] * d[1] <= r * r


@wp.func
def rest_plane(pile: Pile, gi: int, rank: int, p: wp.vec3, q: wp.quat, base_point: wp.vec3,
               base_normal: wp.vec3) -> RestPlane:
    """The rest plane of body slot ``gi`` (contact rank ``rank``) whose rest pose would be
    ``p``, ``q`` on the base plane (``base_point``, ``base_normal``; m): the module docstring's
    fit to the probes and raise over the bodies below it (read from the previous step)."""
    half = pile.half_size[gi]
    outline = int(pile.outline[gi])
    t_i = pile.thickness[gi]
    id_i = pile.body_id[gi]
    ex = wp.quat_rotate(q, wp.vec3(half[0], 0.0, 0.0))
    ey = wp.quat_rotate(q, wp.vec3(0.0, half[1], 0.0))
    lift_base = 0.5 * t_i / base_normal[2]
    h = wp.vec4(0.0)  # +x, -x, +y, -y probes
    hc = plane_height(base_point, base_normal, p[0], p[1]) + lift_base
    for k in range(4):
        s = footprint_probe(p, ex, ey, k)
        h[k] = plane_height(base_point, base_normal, s[0], s[1]) + lift_base
    n_i = up_normal(q)
    reach = wp.max(half[0], half[1])
    support = int(-1)
    top = float(-1.0e30)  # the highest probe height a body below gave
    query = wp.hash_grid_query(pile.grid, p, pile.radius, PILE_GROUP)
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        if not lies_beneath(pile, j, gi, rank, id_i, p, reach):
            continue
        p_j = pile.rest_point[j]
        q_j = pile.rest_quat[j]
        n_j = up_normal(q_j)
        half_j = pile.half_size[j]
        o_j = int(pile.outline[j])
        gap = 0.5 * (t_i + pile.thickness[j]) / n_j[2]
        best = float(-1.0e30)
        if inside_outline(p_j, q_j, half_j, o_j, n_j, p[0], p[1]):
            best = plane_height(p_j, n_j, p[0], p[1]) + gap
            hc = wp.max(hc, best)
        for k in range(4):
            s = footprint_probe(p, ex, ey, k)
            if inside_outline(p_j, q_j, half_j, o_j, n_j, s[0], s[1]):
                z = plane_height(p_j, n_j, s[0], s[1]) + gap
                h[k] = wp.max(h[k], z)
                best = wp.max(best, z)
        if best > top or (best == top and j < support):
            top = best
            support = j
    # the fit: slopes along the footprint's axes, the height their mean
    ux = wp.vec2(ex[0], ex[1])
    uy = wp.vec2(ey[0], ey[1])
    lx = wp.max(wp.length(ux), 1.0e-9)
    ly = wp.max(wp.length(uy), 1.0e-9)
    g = ux * ((h[0] - h[1]) / (2.0 * lx * lx)) + uy * ((h[2] - h[3]) / (2.0 * ly * ly))
    gl = wp.length(g)
    if gl > pile.max_tilt_tan:
        g = g * (pile.max_tilt_tan / gl)
    c0 = wp.vec3(p[0], p[1], (hc + h[0] + h[1] + h[2] + h[3]) * 0.2)
    n = wp.normalize(wp.vec3(-g[0], -g[1], 1.0))
    # raise over the base and over every overlapping body below
    g_b = wp.vec2(-base_normal[0] / base_normal[2], -base_normal[1] / base_normal[2])
    d = g_b - g
    dl = wp.length(d)
    up = float(0.0)
    if dl > 1.0e-9:
        sa = extreme_point(p, q, half, outline, d / dl)
        ca = c0[2] + g[0] * (sa[0] - c0[0]) + g[1] * (sa[1] - c0[1]) - plane_height(base_point, base_normal, sa[0],
                                                                                    sa[1]) - lift_base
        up = wp.max(up, -ca)
    else:
        up = wp.max(up, plane_height(base_point, base_normal, p[0], p[1]) + lift_base - c0[2])
    query = wp.hash_grid_query(pile.grid, p, pile.radius, PILE_GROUP)
    while wp.hash_grid_query_next(query, j):
        if not lies_beneath(pile, j, gi, rank, id_i, p, reach):
            continue
        p_j = pile.rest_point[j]
        q_j = pile.rest_quat[j]
        n_j = up_normal(q_j)
        half_j = pile.half_size[j]
        o_j = int(pile.outline[j])
        if not overlaps(p, q, half, outline, n_i, p_j, q_j, half_j, o_j, n_j):
            continue
        gap = 0.5 * (t_i + pile.thickness[j]) / wp.min(n_j[2], n[2])
        up = wp.max(up, clearance_raise(c0, g, p, q, half, outline, p_j, n_j, q_j, half_j, o_j, gap))
    out = RestPlane()
    out.point = wp.vec3(c0[0], c0[1], c0[2] + up)
    out.normal = n
    out.support = support
    return out


@wp.func
def pile_settle(pile: Pile, i: int, elapsed: float, settle_time: float, contact: wp.vec3, slide: wp.vec3,
                q_contact: wp.quat, half_size: wp.vec2, outline: int, base_normal: wp.vec3, step: int) -> SettlePose:
    """The settle of launch body ``i`` ``elapsed`` s after contact (lightfall.kernels.landing.
    settle_pose_on) on its rest plane over the base plane through ``contact`` with
    ``base_normal`` and the bodies below it (a body new to the pile ranks by ``step``, the
    simulation's step count); its rest pose written to the pile's next arrays; at rest once
    ``elapsed`` passes the settle time plus settle_extra."""
    gi = pile.first + i
    rank = pile.rest_rank[gi]
    if rank < 0:
        rank = step
    rest = settle_pose_on(settle_time, settle_time, contact, slide, q_contact, half_size, outline, base_normal)
    q_guess = rest.orientation
    if pile.rest_rank[gi] >= 0:
        q_guess = pile.rest_quat[gi]
    plane = rest_plane(pile, gi, rank, rest.position, q_guess, contact, base_normal)
    n = plane.normal
    on_plane = wp.vec3(contact[0], contact[1], plane_height(plane.point, n, contact[0], contact[1]))
    final = settle_pose_on(settle_time, settle_time, on_plane, slide, q_contact, half_size, outline, n)
    pose = settle_pose_on(elapsed, settle_time, on_plane, slide, q_contact, half_size, outline, n)
    pile.next_point[gi] = final.position
    pile.next_quat[gi] = final.orientation
    pile.next_rank[gi] = rank
    pile.next_support[gi] = plane.support
    pile.changed[0] = 1
    pose.at_rest = int(elapsed >= settle_time + pile.settle_extra)
    return pose


@wp.func
def leave_pile(pile: Pile, i: int):
    """Launch body ``i`` leaves the pile (it moves again)."""
    pile.next_rank[pile.first + i] = -1
    pile.changed[0] = 1


@wp.struct
class Hop:
    """How a resting body set moving again flies (the same as its ``restart_flight``, in
    lightfall.kernels.motion): ``transient`` != 0 its release transient (gravity and quadratic
    drag at its terminal speed ``speed`` U, m/s, with ``gravity`` g, m/s^2: the default), else
    its first segment from the start with the splice blend's mismatch, whose time constant is
    ``flight_time`` (s)."""

    transient: int
    speed: float  # m/s
    gravity: float  # m/s^2
    flight_time: float  # s


@wp.func
def hop_speed(height: float, hop: Hop, most: float) -> float:
    """The upward start (m/s) that lifts a body by ``height`` (m), at most ``most`` (m/s: the
    speed of what throws it). In its transient a body thrown up at v0 peaks at
    (U^2 / 2g) ln(1 + v0^2 / U^2) (lightfall.kernels.transient), so v0 = U sqrt(exp(2 g H / U^2) - 1)
    for the height H: a 3 mm disk of U = 3.9 m/s needs 0.8 m/s for a hop of 3 cm, where the
    blend's rate (H over its time constant, a few ms at its fast Omega) asked for the air's
    30 m/s and threw it 3.6 m up within a second. Without transients the blend reaches H in
    about its time constant."""
    if hop.transient == 0:
        return wp.min(height / hop.flight_time, most)
    x = 2.0 * hop.gravity * height / (hop.speed * hop.speed)
    if x >= 80.0:  # (exp overflows float32 near 88: far above any cap)
        return most
    return wp.min(hop.speed * wp.sqrt(wp.exp(x) - 1.0), most)


@wp.func
def wind_relift(pile: Pile, i: int, ustar: float, u_ref: wp.vec3, hop: Hop) -> Relift:
    """Whether the friction velocity ``ustar`` (m/s) lifts launch body ``i``: above its
    threshold u*_t it hops to a height L hop (u* / u*_t)^2 (L its length, at most 10 L): its
    upward start :func:`hop_speed`'s, drifting with ``u_ref`` (m/s, the air at the reference
    height that lifts it) scaled by u* / u*_t - 1. Its upward start is at most |u_ref|: the air
    throws nothing faster than it moves (a body of a fast Omega, whose blend is short, would
    otherwise start at hundreds of m/s: a needle in a current, Omega 365 rad/s, at 1.2 km/s)."""
    out = Relift()
    out.go = 0
    gi = pile.first + i
    th = pile.threshold[gi]
    if th <= 0.0 or ustar <= th:
        return out
    r = ustar / th
    height = wp.min(2.0 * pile.half_size[gi][0] * pile.hop * r * r, 20.0 * pile.half_size[gi][0])
    out.go = 1
    out.velocity = wp.vec3(u_ref[0], u_ref[1], 0.0) * wp.min(r - 1.0, 1.0) * 0.25 + wp.vec3(
        0.0, 0.0, hop_speed(height, hop, wp.length(u_ref)))
    return out


@wp.struct
class Disturb:
    """What a resting (landed or settling) body meets in a step: go != 0 it moves again with
    ``velocity`` (m/s); moved != 0 it is at ``point`` (m; pushed out of or carried by a moving
    collider)."""

    go: int
    velocity: wp.vec3
    moved: int
    point: wp.vec3


@wp.func
def pushed_velocity(collider_velocity: wp.vec3, length: float, lengths: float, hop: Hop) -> wp.vec3:
    """The velocity (m/s) a body pushed out by a moving collider flies on with: the collider's
    ``collider_velocity`` (m/s) plus a hop of ``lengths`` times its ``length`` (m) (:func:`hop_speed`),
    its upward start at most the collider's speed: nothing throws it faster than it moves (a
    body of a fast Omega, whose blend is short, would otherwise start at tens of m/s: a needle
    in water, Omega 365 rad/s, at 70 m/s)."""
    return collider_velocity + wp.vec3(0.0, 0.0, hop_speed(length * lengths, hop, wp.length(collider_velocity)))


@wp.func
def resting_step(pile: Pile, i: int, landed: int, p: wp.vec3, q: wp.quat, hop: Hop, colliders: Any,
                 wind_enabled: int, grid: wp.array2d(dtype=wp.vec3), origin: wp.vec2, cell_size: float,
                 jets: wp.array(dtype=Jet), t: float, dt: float) -> Disturb:
    """Launch body ``i`` resting at ``p``, ``q`` (``landed`` != 0: at rest, else settling) in
    one step of ``dt`` s from time ``t`` (s): a moving collider that reaches into it pushes it
    out and sets it moving at its velocity, plus a hop; one it lies on carries it; a landed
    body whose support left the pile falls again; a friction velocity above its threshold,
    the wind's and the jets' (:func:`wind_relift`), lifts it; ``hop``: how the flight that
    follows flies, which sets a hop's upward start."""
    gi = pile.first + i
    out = Disturb()
    out.go = 0
    out.moved = 0
    out.point = p
    out.velocity = wp.vec3(0.0)
    half = pile.half_size[gi]
    t_i = pile.thickness[gi]
    push = collider_push(colliders, p, q, half, int(pile.outline[gi]), t_i)
    if push.hit != 0:
        out.go = 1
        out.moved = 1
        out.point = push.point
        out.velocity = pushed_velocity(push.velocity, 2.0 * half[0], pile.hop, hop)
        return out
    if push.ride != 0:
        out.moved = 1
        out.point = p + push.velocity * dt
        pile.next_point[gi] = pile.rest_point[gi] + push.velocity * dt
        pile.changed[0] = 1
    if landed != 0:
        s = pile.support[gi]
        if s >= 0:  # nested, not `and`: a kernel evaluates both sides, and rest_rank[-1] is out of bounds
            if pile.rest_rank[s] < 0:  # what it lay on left: it falls (and lands again)
                out.go = 1
                return out
    if pile.threshold[gi] > 0.0:
        u = wp.vec3(0.0)
        ustar = float(0.0)
        if wind_enabled != 0:
            u = wind_bilinear(grid, wind_cell(grid, origin, cell_size, p))
            ustar = wp.length(wp.vec3(u[0], u[1], 0.0)) * pile.ustar_per_speed
        u_jet = jets_velocity(jets, p, t)
        ustar = ustar + wp.length(u_jet) * pile.jet_ustar
        r = wind_relift(pile, i, ustar, u + u_jet, hop)
        if r.go != 0:
            out.go = 1
            out.velocity = r.velocity
    return out


@wp.func
def near_moving(colliders: Colliders, p: wp.vec3, reach: float) -> bool:
    """Whether ``p`` (m) lies within ``reach`` of a moving mesh's bounding box."""
    for k in range(colliders.count):
        rec = colliders.meshes[k]
        if rec.moving == 0:
            continue
        if p[0] < rec.lower[0] - reach or p[1] < rec.lower[1] - reach or p[2] < rec.lower[2] - reach:
            continue
        if p[0] > rec.upper[0] + reach or p[1] > rec.upper[1] + reach or p[2] > rec.upper[2] + reach:
            continue
        return True
    return False


@wp.func
def near_moving(colliders: NoColliders, p: wp.vec3, reach: float) -> bool:
    return False


@wp.func
def near_moving(colliders: QueryColliders, p: wp.vec3, reach: float) -> bool:
    return near_moving(colliders.meshes, p, reach)


@wp.func
def flying_push(pile: Pile, i: int, p: wp.vec3, q: wp.quat, hop: Hop, colliders: Colliders) -> Disturb:
    """A moving mesh that has reached a flying body at the step's start (it moved into it):
    pushed out, flying on with the mesh's velocity plus a hop (:func:`resting_step`'s push)."""
    gi = pile.first + i
    out = Disturb()
    out.go = 0
    out.moved = 0
    out.point = p
    half = pile.half_size[gi]
    push = collider_push(colliders, p, q, half, int(pile.outline[gi]), pile.thickness[gi])
    if push.hit != 0:
        out.go = 1
        out.moved = 1
        out.point = push.point
        out.velocity = pushed_velocity(push.velocity, 2.0 * half[0], pile.hop, hop)
    return out


@wp.func
def flying_push(pile: Pile, i: int, p: wp.vec3, q: wp.quat, hop: Hop, colliders: NoColliders) -> Disturb:
    out = Disturb()
    out.go = 0
    out.moved = 0
    return out


@wp.struct
class Push:
    """A moving collider meeting a resting body: hit != 0 it reaches into the outline (the
    body pushed out to ``point``); ride != 0 the body lies on it; ``velocity`` (m/s) the
    collider's surface velocity there."""

    hit: int
    ride: int
    point: wp.vec3
    velocity: wp.vec3


@wp.func
def collider_push(colliders: Colliders, p: wp.vec3, q: wp.quat, half_size: wp.vec2, outline: int,
                  thickness: float) -> Push:
    """The moving meshes (MeshRecord.moving) against a resting body at ``p``, ``q``: its outline
    (plus half its thickness) pushed out along each nearest face it reaches into, or, lying on
    one within a millimetre, riding it."""
    out = Push()
    out.hit = 0
    out.ride = 0
    out.point = p
    out.velocity = wp.vec3(0.0)
    reach = half_size[0] + half_size[1] + 0.5 * thickness + 2.0e-3
    for k in range(colliders.count):
        rec = colliders.meshes[k]
        if rec.moving == 0:
            continue
        x = out.point
        if x[0] < rec.lower[0] - reach or x[1] < rec.lower[1] - reach or x[2] < rec.lower[2] - reach:
            continue
        if x[0] > rec.upper[0] + reach or x[1] > rec.upper[1] + reach or x[2] > rec.upper[2] + reach:
            continue
        # the whole mesh within reach: it may have moved farther than the outline's reach this step
        hit = wp.mesh_query_point_sign_normal(rec.mesh, x, wp.length(rec.upper - rec.lower) + reach)
        if not hit.result:
            continue
        cp = wp.mesh_eval_position(rec.mesh, hit.face, hit.u, hit.v)
        d = x - cp
        dist = wp.length(d)
        n = wp.mesh_eval_face_normal(rec.mesh, hit.face)
        signed = wp.dot(d, n)
        if dist > 1.0e-5:
            n = d / dist
            signed = dist
            if hit.sign < 0.0:
                n = -n
                signed = -dist
        v = wp.mesh_eval_velocity(rec.mesh, hit.face, hit.u, hit.v)
        margin = 0.5 * thickness + 1.0e-4
        c = signed - outline_support(q, n, half_size, outline) - margin
        speed = wp.length(v)
        if signed < 0.0 and n[2] < -0.5 and speed > 0.0:
            # inside, nearest to a face looking down (its bottom): out through the face ahead of it instead
            ahead = v / speed
            ray = wp.mesh_query_ray(rec.mesh, x, ahead, wp.length(rec.upper - rec.lower) + reach)
            if ray.result:
                out.point = x + ahead * (ray.t + outline_support(q, ahead, half_size, outline) + margin)
                out.hit = 1
                out.velocity = v
                continue
        if c < 0.0:
            out.point = x - n * c
            out.hit = 1
            out.velocity = v
        elif c < 1.0e-3 and n[2] > 0.5 and speed > 0.0:
            out.ride = 1
            out.velocity = v
    return out


@wp.func
def collider_push(colliders: NoColliders, p: wp.vec3, q: wp.quat, half_size: wp.vec2, outline: int,
                  thickness: float) -> Push:
    out = Push()
    out.hit = 0
    out.ride = 0
    return out


# Moving colliders (lightfall.scene.pile.MovingColliders): a mesh brought to a step's time code on the device.


@wp.kernel
def collider_at(times: wp.array(dtype=float), verts: wp.array(dtype=wp.vec3), count: int,
                 clock: wp.array(dtype=wp.int32), fraction: float, start_frame: float, fps: float,
                 points: wp.array(dtype=wp.vec3), velocities: wp.array(dtype=wp.vec3)):
    """Vertex v at the time code start_frame + clock + fraction (ColliderMotion.at on the device)."""
    v = wp.tid()
    tc = start_frame + float(clock[0]) + fraction
    k_last = times.shape[0] - 1
    if tc <= times[0]:
        points[v] = verts[v]
        velocities[v] = wp.vec3(0.0)
        return
    if tc >= times[k_last]:
        points[v] = verts[k_last * count + v]
        velocities[v] = wp.vec3(0.0)
        return
    k = int(0)
    while k + 1 < k_last and times[k + 1] <= tc:
        k += 1
    w = (tc - times[k]) / (times[k + 1] - times[k])
    a = verts[k * count + v]
    b = verts[(k + 1) * count + v]
    points[v] = a * (1.0 - w) + b * w
    velocities[v] = (b - a) * (fps / (times[k + 1] - times[k]))


@wp.kernel
def collider_box(points: wp.array(dtype=wp.vec3), k: int, records: wp.array(dtype=MeshRecord)):
    """The bounding box of ``points`` into record ``k`` (one thread: a collider's few vertices)."""
    lo = points[0]
    hi = points[0]
    for v in range(points.shape[0]):
        lo = wp.min(lo, points[v])
        hi = wp.max(hi, points[v])
    rec = records[k]
    rec.lower = lo
    rec.upper = hi
    records[k] = rec


# The pile's grid and commit flags (lightfall.scene.pile.PileState).


@wp.kernel
def pile_groups(rank: wp.array(dtype=wp.int32), n: int, group: wp.array(dtype=wp.int32),
                 stale: wp.array(dtype=wp.int32)):
    """Group 0 for the bodies in the pile, 1 for the others; the grid no longer stale."""
    i = wp.tid()
    if i == 0:
        stale[0] = 0
    if i < n:
        group[i] = wp.where(rank[i] >= 0, 0, 1)


@wp.kernel
def pile_committed(changed: wp.array(dtype=wp.int32), stale: wp.array(dtype=wp.int32)):
    """The pile's rest poses committed (lightfall.scene.pile.PileState.commit): none changed since,
    the grid stale."""
    changed[0] = 0
    stale[0] = 1
