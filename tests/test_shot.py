"""Inside the shot: bodies land on a terrain and on collider meshes (wp.Mesh), blow with a
user's velocity volume (wp.Volume) and start on / from the user's USD assets."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from lightfall.colliders import ColliderSet, heightfield_triangles
from lightfall.errors import LightfallError
from lightfall.kernels.flags import BodyFlags
from lightfall.kernels.landing import Outline, Response
from lightfall.simulator import Simulator, build_model
from tests.test_landing import outline_points, quat_rotate

LANDED = int(BodyFlags.LANDED)
RELEASED = int(BodyFlags.RELEASED)


# ----------------------------------------------------------------------------------------------
# helpers


def bumps(nx=61, ny=61, cell=0.1, origin=(-3.0, -3.0)):
    """A bumpy height field (m): a gentle slope and two bumps, slopes under 25 degrees."""
    x = origin[0] + np.arange(nx) * cell
    y = origin[1] + np.arange(ny) * cell
    X, Y = np.meshgrid(x, y, indexing="ij")
    return 0.4 + 0.1 * X + 0.25 * np.sin(1.3 * X) * np.cos(1.1 * Y), origin, cell


def heightfield_at(h, origin, cell, x, y):
    """The piecewise-linear surface of heightfield_triangles at (x, y)."""
    fx = (np.asarray(x) - origin[0]) / cell
    fy = (np.asarray(y) - origin[1]) / cell
    i = np.clip(np.floor(fx).astype(int), 0, h.shape[0] - 2)
    j = np.clip(np.floor(fy).astype(int), 0, h.shape[1] - 2)
    u, v = fx - i, fy - j
    ha, hb, hc, hd = h[i, j], h[i + 1, j], h[i + 1, j + 1], h[i, j + 1]
    return np.where(u >= v, ha + u * (hb - ha) + v * (hc - hb), ha + v * (hd - ha) + u * (hc - hd))


def box(lo, hi):
    """A closed box's vertices and outward triangles."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = np.array([[lo[0] if i & 1 == 0 else hi[0], lo[1] if i & 2 == 0 else hi[1], lo[2] if i & 4 == 0 else hi[2]]
                  for i in range(8)])
    t = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4], [2, 6, 3], [3, 6, 7],
                  [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])
    return v, t


def prism(section, width):
    """A closed prism: the polygon ``section`` (K, 2) of (x, z) points, counter-clockwise,
    extruded over y in [-width / 2, width / 2]."""
    sec = np.asarray(section, float)
    k = len(sec)
    v = np.concatenate([np.column_stack([sec[:, 0], np.full(k, -width / 2), sec[:, 1]]),
                        np.column_stack([sec[:, 0], np.full(k, width / 2), sec[:, 1]])])
    t = [[0, i, i + 1] for i in range(1, k - 1)] + [[k, k + i + 1, k + i] for i in range(1, k - 1)]
    for i in range(k):
        j = (i + 1) % k
        t += [[i, k + i, j], [j, k + i, k + j]]
    return v, np.array(t)


def wedge(angle_deg, run=1.0, width=2.0, sunk=0.05):
    """A closed ramp rising along +x from z = 0 at x = 0 to run tan(angle) at x = run, y in
    [-width / 2, width / 2], its base ``sunk`` m below the ground (as an asset standing on it)."""
    top = run * np.tan(np.radians(angle_deg))
    return prism([(0.0, -sunk), (run, -sunk), (run, top), (0.0, 0.0)], width)


def drop(database, device, colliders=None, *, n=120, xy=((-1.5, 1.5), (-1.5, 1.5)), height=3.0, seconds=6.0,
         regime=5, half=(0.04, 0.025), outline=Outline.ELLIPSE, speed=1.0, ids=None, wind_volume=None, seed=3):
    """Bodies dropped over ``xy`` from ``height`` m; their last frame, the simulator and the
    release points. ``ids`` (default 0..n-1) picks and orders the bodies."""
    ids = np.arange(n) if ids is None else np.asarray(ids)
    rng = np.random.default_rng(7)
    all_xy = np.column_stack([rng.uniform(*xy[0], n), rng.uniform(*xy[1], n)])
    regimes = np.where(np.arange(n) % 3 == 0, 2, regime)  # tumbling cards among the leaves
    m = build_model(speed=np.full(len(ids), speed), chord=np.full(len(ids), 2 * half[1]), regime=regimes[ids],
                    release_position=np.column_stack([all_xy[ids], np.full(len(ids), height)]),
                    release_time=np.zeros(len(ids)), half_size=np.tile(half, (len(ids), 1)),
                    outline=np.full(len(ids), int(outline)), body_id=ids, database=database, seed=seed, device=device)
    sim = Simulator(m, fps=24.0, substeps=2, colliders=colliders, wind_volume=wind_volume)
    sim.run(int(seconds * 24))
    return sim.frame_arrays(), sim


def outline_world(frame, half, outline):
    """Each body's outline points in the world (N, M, 3)."""
    pts = outline_points(np.tile(half, (len(frame.position), 1)), outline)
    q = np.repeat(frame.orientation[:, None, :].astype(np.float64), pts.shape[1], axis=1)
    return frame.position[:, None, :].astype(np.float64) + quat_rotate(q, pts)


def body_normal(frame):
    return quat_rotate(frame.orientation.astype(np.float64), np.array([0.0, 0.0, 1.0]))


# ----------------------------------------------------------------------------------------------
# terrain and colliders


def test_terrain_bodies_land_on_it_never_below(database, device):
    """Every body ends at rest on the bumpy terrain: no outline point below it (1 mm), the
    lowest one on it (3 mm), the body laid against the surface's normal (within 8 degrees)."""
    h, origin, cell = bumps()
    cs = ColliderSet()
    cs.add(*heightfield_triangles(h, origin, cell), device=device, terrain=True)
    half = np.array([0.04, 0.025])
    frame, _ = drop(database, device, cs, half=half)
    assert frame.landed.all()
    on = np.all(np.abs(frame.position[:, :2]) < 2.9, axis=1)  # the rest landed on the floor beyond its edges
    assert on.mean() > 0.95
    frame.position, frame.orientation = frame.position[on], frame.orientation[on]
    pts = outline_world(frame, half, Outline.ELLIPSE)
    ground = heightfield_at(h, origin, cell, pts[..., 0], pts[..., 1])
    gap = pts[..., 2] - ground
    assert gap.min() > -1e-3
    assert np.abs(gap.min(axis=1)).max() < 3e-3
    # the surface normal under each body, from the height field's slopes there
    x, y = frame.position[:, 0], frame.position[:, 1]
    e = 1e-3
    gx = (heightfield_at(h, origin, cell, x + e, y) - heightfield_at(h, origin, cell, x - e, y)) / (2 * e)
    gy = (heightfield_at(h, origin, cell, x, y + e) - heightfield_at(h, origin, cell, x, y - e)) / (2 * e)
    n = np.column_stack([-gx, -gy, np.ones_like(gx)])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    tilt = np.degrees(np.arccos(np.clip(np.abs(np.sum(body_normal(frame) * n, axis=1)), 0, 1)))
    assert np.percentile(tilt, 90) < 8.0 and tilt.max() < 20.0


def test_flat_terrain_mesh_lands_like_the_flat_ground(database, device):
    """A terrain mesh that is the plane z = 0 gives the flat ground's rest poses (the landing
    generalised, not changed): the same rest positions within 1 mm."""
    cs = ColliderSet()
    cs.add(*heightfield_triangles(np.zeros((5, 5)), (-3.0, -3.0), 1.5), device=device, terrain=True)
    flat, _ = drop(database, device, None, n=60)
    mesh, _ = drop(database, device, cs, n=60)
    assert flat.landed.all() and mesh.landed.all()
    assert np.abs(mesh.position - flat.position).max() < 1e-3


def test_bench_never_inside_and_thin_seat_holds(database, device):
    """A bench (a 2 cm thin seat on two legs) on the flat ground: no body ends inside it (its
    outline, 1 mm), the ones over the seat rest on top of it (none falls through the thin seat)."""
    cs = ColliderSet()
    seat = box((-0.8, -0.3, 0.43), (0.8, 0.3, 0.45))
    legs = [box((-0.75, -0.25, -0.05), (-0.65, 0.25, 0.43)), box((0.65, -0.25, -0.05), (0.75, 0.25, 0.43))]
    for v, t in [seat, *legs]:
        cs.add(v, t, device=device)
    half = np.array([0.04, 0.025])
    frame, _ = drop(database, device, cs, n=150, xy=((-1.2, 1.2), (-0.6, 0.6)), speed=1.5)
    assert frame.landed.all()
    pts = outline_world(frame, half, Outline.ELLIPSE)
    for v, _ in [seat, *legs]:
        lo, hi = v.min(axis=0) + 1e-3, v.max(axis=0) - 1e-3
        inside = np.all((pts > lo) & (pts < hi), axis=-1)
        assert not inside.any()
    # bodies whose outline lies wholly over the seat's top rest on it
    over = np.all((np.abs(pts[..., 0]) < 0.8) & (np.abs(pts[..., 1]) < 0.3), axis=1)
    assert over.sum() > 5
    assert np.all(frame.position[over, 2] > 0.449) and np.all(frame.position[over, 2] < 0.45 + 0.05)


@pytest.mark.parametrize("angle, slides", [(60.0, True), (20.0, False)])
def test_slope_steeper_than_friction_angle_slides_off(database, device, angle, slides):
    """On a ramp steeper than its friction angle (40 degrees) no body stays: they slide down
    onto the ground; on a gentle one they rest on it, against its normal."""
    cs = ColliderSet()
    cs.add(*wedge(angle), device=device, friction_angle=40.0)
    half = np.array([0.04, 0.025])
    frame, _ = drop(database, device, cs, n=60, xy=((0.25, 0.85), (-0.6, 0.6)), height=3.0, seconds=8.0)
    assert frame.landed.all()
    pts = outline_world(frame, half, Outline.ELLIPSE)
    ramp = np.clip(pts[..., 0], 0, 1) * np.tan(np.radians(angle))
    over = (pts[..., 0] > 0) & (pts[..., 0] < 1) & (np.abs(pts[..., 1]) < 1)
    assert np.all(pts[..., 2][over] > ramp[over] - 1e-3 * (1 + np.tan(np.radians(angle))))  # never inside the ramp
    lowest = frame.position[:, 2] - half.max()
    if slides:
        assert np.all(lowest < 0.06)  # all on the ground at its foot
    else:
        n = np.array([-np.sin(np.radians(angle)), 0.0, np.cos(np.radians(angle))])
        on_ramp = (frame.position[:, 0] > 0.1) & (frame.position[:, 0] < 0.95) & (np.abs(frame.position[:, 1]) < 0.95)
        assert on_ramp.sum() > 0.5 * len(on_ramp)  # the tumbling cards glide off it
        tilt = np.degrees(np.arccos(np.clip(np.abs(body_normal(frame)[on_ramp] @ n), 0, 1)))
        assert tilt.max() < 3.0


@pytest.mark.parametrize("response", [Response.STICK, Response.REMOVE])
def test_stick_and_remove(database, device, response):
    """A stick collider holds a body where it touches, at rest, outline outside; a remove
    collider hides it (no longer released); bodies that miss it land on the ground."""
    cs = ColliderSet()
    v, t = box((-0.5, -0.5, -0.05), (0.5, 0.5, 1.0))
    cs.add(v, t, device=device, response=response)
    half = np.array([0.04, 0.025])
    frame, sim = drop(database, device, cs, n=80, xy=((-1.5, 1.5), (-0.4, 0.4)), seconds=6.5)
    assert (sim.body_values("flags") & LANDED).all()
    hit = frame.position[:, 2] > 0.5
    assert hit.sum() > 5 and (~hit).sum() > 5
    if response == Response.STICK:
        assert frame.released.all()
        pts = outline_world(frame, half, Outline.ELLIPSE)
        inside = np.all((pts > v.min(axis=0) + 1e-3) & (pts < v.max(axis=0) - 1e-3), axis=-1)
        assert not inside.any()
        # stuck in the pose it arrived in: not laid flat (tumbling cards keep their tilt)
        assert np.any(np.abs(body_normal(frame)[hit, 2]) < 0.95)
        assert np.abs(frame.velocity[hit]).max() == 0.0
    else:
        assert not frame.released[hit].any() and frame.released[~hit].all()


def test_colliders_batch_invariant(database, device):
    """Same body, same path on a terrain, whatever the batch and order."""
    h, origin, cell = bumps()
    cs = ColliderSet()
    cs.add(*heightfield_triangles(h, origin, cell), device=device, terrain=True)
    whole, _ = drop(database, device, cs, n=40, seconds=3.0)
    ids = np.arange(40)[::-3]
    part, _ = drop(database, device, cs, n=40, ids=ids, seconds=3.0)
    np.testing.assert_array_equal(part.position, whole.position[ids])
    np.testing.assert_array_equal(part.orientation, whole.orientation[ids])
