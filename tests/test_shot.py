"""Inside the shot: bodies land on a terrain and on collider meshes (wp.Mesh), blow with a
user's velocity volume (wp.Volume) and start on / from the user's USD assets."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import warp as wp

from lightfall.errors import LightfallError
from lightfall.kernels.flags import BodyFlags
from lightfall.kernels.landing import (HEIGHT_CELLS_COMMON, HEIGHT_CELLS_MAX, Colliders, Outline, Response, clears_mesh,
                                      face_surface, grid_nearest, mesh_surface)
from lightfall.physics.primitives import MotionParams
from lightfall.shot.colliders import ColliderSet, height_grid, heightfield_triangles
from lightfall.simulation.simulator import Simulator, build_model
from lightfall.simulation.types import LaunchOptions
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
         regime=5, half=(0.04, 0.025), outline=Outline.ELLIPSE, speed=1.0, ids=None, wind_volume=None, seed=3,
         params=MotionParams(), options=None):
    """Bodies dropped over ``xy`` from ``height`` m; their last frame, the simulator and the
    release points. ``ids`` (default 0..n-1) picks and orders the bodies."""
    ids = np.arange(n) if ids is None else np.asarray(ids)
    rng = np.random.default_rng(7)
    all_xy = np.column_stack([rng.uniform(*xy[0], n), rng.uniform(*xy[1], n)])
    regimes = np.where(np.arange(n) % 3 == 0, 2, regime)  # tumbling cards among the leaves
    m = build_model(speed=np.full(len(ids), speed), chord=np.full(len(ids), 2 * half[1]), regime=regimes[ids],
                    release_position=np.column_stack([all_xy[ids], np.full(len(ids), height)]),
                    release_time=np.zeros(len(ids)), half_size=np.tile(half, (len(ids), 1)),
                    outline=np.full(len(ids), int(outline)), body_id=ids, database=database, seed=seed, device=device,
                    params=params)
    sim = Simulator(m, fps=24.0, substeps=2, colliders=colliders, wind_volume=wind_volume,
                    **({} if options is None else {"options": options}))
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
        # removed where they touched it (on top, or a few on its sides), the rest on the ground
        removed = ~frame.released
        near = np.all((frame.position > v.min(axis=0) - 0.05) & (frame.position < v.max(axis=0) + 0.05), axis=-1)
        assert not frame.released[hit].any() and near[removed].all()
        assert np.all(frame.position[~removed, 2] < 0.05)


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


def assert_same_runs(runs, device):
    """Every run's frames those of the first: bit for bit on the CPU; on a GPU (kernels compiled
    apart: other FMA contractions) the same landings and poses within float32 rounding."""
    exact = wp.get_device(device).is_cpu
    for a, *others in zip(*runs):
        for b in others:
            assert np.array_equal(a.landed, b.landed) and np.array_equal(a.released, b.released)
            for name, atol in (("position", 1e-4), ("orientation", 1e-4), ("velocity", 1e-3)):
                if exact:
                    assert np.array_equal(getattr(a, name), getattr(b, name)), name
                else:
                    np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=0, atol=atol, err_msg=name)


def test_queued_shot_step_gives_the_one_launch_results(database, device):
    """A shot's step split in two (LaunchOptions.split "queue": the common step of the bodies
    clear of every mesh by its bounding box and height bound, then the rest queued: near a
    surface, touching down, settling; "splice": the clear bodies' splices queued apart;
    "ahead": the splices committed at the step's start, the common step ending them) gives the one launch's bodies: bit for bit on the CPU,
    with the queue taken by many threads or by seven in turn, through flight, touchdowns on
    the terrain and the bench, settles and rest; on a GPU the kernels are compiled apart (other
    FMA contractions): within float32 rounding. While the bodies fly high most of them take
    the common step (the point of the split: their warps run no mesh query); the steps near a
    mesh and the settles are queued apart, to be shared out over the threads first."""
    h, origin, cell = bumps()
    cs = ColliderSet()
    cs.add(*heightfield_triangles(h, origin, cell), device=device, terrain=True)
    cs.add(*box((-0.5, -0.5, 0.4), (0.5, 0.5, 0.8)), device=device)
    runs, queued_high, near, near_written = [], [], [], []
    for split, threads in (("none", None), ("queue", None), ("queue", 7), ("splice", None), ("splice", 7),
                           ("ahead", None), ("ahead", 7)):
        _, sim = drop(database, device, cs, n=90, seconds=0.0, options=LaunchOptions(split=split))
        if threads is not None:
            sim._queue_threads = [(block, threads) for block, _ in sim._queue_threads]
            if sim._ahead is not None:
                kernel, (block, _), queues = sim._ahead
                sim._ahead = (kernel, (block, threads), queues)
        frames = []
        for k in range(100):  # 4.2 s: they fall 2-3 m, touch down, settle and rest
            sim.step()
            if k == 6 and split != "none":
                queued_high.append(int(sim._queues[0][1].numpy().sum()))
            if split != "none":  # the steps near a mesh and the settles, queued apart (taken first)
                queue, queued = sim._queues[sim._queue_takes[-1][0]]
                n_near = int(queued.numpy()[1])
                near.append(n_near)
                # the steps near a mesh the near launch wrote (-1 - i left in their places: the rest
                # skips them), the others (touchdowns, steep faces) left to the rest's kernel
                near_written.append(int((queue.numpy()[len(queue) - n_near:] < 0).sum()))
            frames.append(sim.frame_arrays())
        runs.append(frames)
    assert runs[0][-1].landed.mean() > 0.8 and not runs[0][24].landed.any()
    assert max(queued_high) < 0.5 * 90, queued_high  # high in the air most bodies took the common step
    assert max(near) > 10 and near[6] == 0, near  # none near a mesh high in the air
    # most steps near a mesh are settles and flights clear of it: the near launch's, not the rest's
    assert 0.8 * sum(near) < sum(near_written) < sum(near), (sum(near_written), sum(near))
    assert_same_runs(runs, device)


def test_near_launch_takes_its_own_register_cap(database, device):
    """LaunchOptions.near_max_registers: a shot's launch of the steps near a mesh is built with
    its own cap and sized to it (as many threads as a multiprocessor holds at that cap: a
    fourth block of 128 threads at 128 registers, NEAR_REGISTER_CAP, the default), the other
    launches as they were; 0: uncapped (the kernel's own registers); no near cap and
    rest_max_registers or max_registers given: the later launches'."""
    from lightfall.simulation.types import NEAR_REGISTER_CAP, QUEUED_REGISTERS, queued_launch

    h, origin, cell = bumps()
    cs = ColliderSet()
    cs.add(*heightfield_triangles(h, origin, cell), device=device, terrain=True)
    keys, threads = [], []
    sms = wp.get_device(device).sm_count if wp.get_device(device).is_cuda else 1
    for near_cap, rest_cap, first_cap, expect in ((0, None, None, 0), (None, None, None, NEAR_REGISTER_CAP),
                                                  (None, 144, None, 144), (None, None, 0, 0)):
        _, sim = drop(database, device, cs, n=20, seconds=0.0,
                      options=LaunchOptions(split="ahead", near_max_registers=near_cap, rest_max_registers=rest_cap,
                                            max_registers=first_cap))
        names = [k.key for k in sim._advance]
        n = next(k for k, name in enumerate(names) if "_near_" in name)
        keys.append(names)
        threads.append(sim._queue_threads[n - 1])
        assert threads[-1] == queued_launch(expect or QUEUED_REGISTERS["near_ahead"], sim.options.block_dim, sms)
        assert names[n].endswith(f"_r{expect}") if expect else "_r" not in names[n].split("_near_ahead")[1], names
    assert [k for j, k in enumerate(keys[0]) if j != n] == [k for j, k in enumerate(keys[1]) if j != n]
    assert threads[1][1] > threads[0][1], threads  # 512 threads a multiprocessor against 384


def test_shot_common_kernel_takes_the_ahead_cap_in_still_air(tmp_path, database, device):
    """Under "ahead" with no max_registers a shot's common kernel in still air is built at
    AHEAD_REGISTER_CAP, as the flat ground's (six blocks of 128 threads a multiprocessor on
    sm_90 instead of five); in a wind volume (its wind's code) it stays uncapped; the splices'
    and the later launches keep their own caps either way; max_registers given: that cap."""
    from lightfall.shot.wind import WindVolume
    from lightfall.simulation.types import AHEAD_REGISTER_CAP

    x = grid_points(n=(8, 8, 6), voxel=1.0, origin=(-4.0, -4.0, -1.0))
    wv = WindVolume.from_files([save_npz(tmp_path / "u.npz", 0.1 * x, 1.0, (-4.0, -4.0, -1.0))], "w", device)
    h, origin, cell = bumps()
    cs = ColliderSet()
    cs.add(*heightfield_triangles(h, origin, cell), device=device, terrain=True)
    common = {}
    for name, kw in (("still", {}), ("volume", {"wind_volume": wv}), ("capped", {"max_registers": 96})):
        cap = kw.pop("max_registers", None)
        _, sim = drop(database, device, cs, n=20, seconds=0.0, options=LaunchOptions(split="ahead", max_registers=cap),
                      **kw)
        common[name] = sim._advance[0].key
        assert sim._ahead[0].key.endswith("_r96"), sim._ahead[0].key  # (AHEAD_SPLICE_REGISTER_CAP)
    assert "_flying_ahead" in common["still"] and common["still"].endswith(f"_r{AHEAD_REGISTER_CAP}"), common
    assert "_flying_ahead" in common["volume"] and "_r" not in common["volume"].split("_flying_ahead")[1], common
    assert common["capped"].endswith("_r96"), common


def near_cells_numpy(position, origin, inv_cell, bits):
    """Each position's cell of the near steps' sort grid in Z order (NumPy, as documented in
    lightfall.kernels.motion.near_cell): floor((p - origin) * inv_cell) clamped to the grid, x's
    bit b at 2 b, y's at 2 b + 1."""
    c = np.clip(np.floor((position[:, :2].astype(np.float64) - origin) * inv_cell), 0, (1 << bits) - 1).astype(int)
    key = np.zeros(len(c), dtype=np.int64)
    for b in range(bits):
        key |= ((c[:, 0] >> b) & 1) << (2 * b) | ((c[:, 1] >> b) & 1) << (2 * b + 1)
    return key


@pytest.mark.parametrize("split", ["queue", "ahead"])
def test_sorted_near_steps_give_the_same_bodies(database, device, split, monkeypatch):
    """LaunchOptions.sort_near: the steps near a mesh sorted by where their bodies are before
    the near launch (a counting sort over a 64 x 64 grid in Z order) give the unsorted run's
    bodies (bit for bit on the CPU), with the sort's threads many or seven in turn, on the CPU
    in three ranges of bodies (each its own queue and counts); the near launch then takes the
    settles, then the flights, each cell by cell along the Z-order curve, each cell's whole."""
    from lightfall.kernels.motion import NEAR_SORT_BITS

    monkeypatch.setattr(Simulator, "MIN_BODIES_PER_THREAD", 50)  # (on the CPU: three threads' ranges)
    monkeypatch.setattr("lightfall.simulation.simulator.available_cores", lambda: 3)

    h, origin, cell = bumps()
    cs = ColliderSet()
    cs.add(*heightfield_triangles(h, origin, cell), device=device, terrain=True)
    cs.add(*box((-0.5, -0.5, 0.4), (0.5, 0.5, 0.8)), device=device)
    runs = []
    for sort, threads in ((False, None), (True, None), (True, 7)):
        _, sim = drop(database, device, cs, n=150, seconds=0.0, options=LaunchOptions(split=split, sort_near=sort))
        assert (sim._near_sort is not None) == sort
        assert len(sim._ranges) == (3 if wp.get_device(device).is_cpu else 1)
        if threads is not None:
            sim._near_sort.threads = threads
        frames = []
        for _ in range(66):  # 2.75 s: most touch down or settle
            sim.step()
            frames.append(sim.frame_arrays())
        runs.append(frames)
    assert 0.1 < runs[0][-1].landed.mean() < 0.9
    assert_same_runs(runs, device)
    # one more step's first launches by hand: the near part of each CPU range's queue in key
    # order, the settles' cells first, then the flights'
    origin_xy, inv_cell = sim._near_sort.origin, sim._near_sort.inv_cell
    position = sim.state.position.numpy()
    settling = (sim.state.flags.numpy() & int(BodyFlags.SETTLING)) != 0
    sim._launch_substep(0)
    queue, queued = (x.numpy() for x in sim._queues[sim._queue_takes[sim._near_sort.launch][0]])
    sorted_steps, kinds = 0, []
    for k, (a, b) in enumerate(sim._ranges):
        near = queued[2 * k + 1]
        local = queue[a:b][::-1][:near]  # near_place(j) = len - 1 - j
        i = a + np.where(local < 0, -1 - local, local)
        keys = near_cells_numpy(position[i], np.array([origin_xy[0], origin_xy[1]]), inv_cell, NEAR_SORT_BITS)
        keys = keys + np.where(settling[i], 0, 1 << (2 * NEAR_SORT_BITS))
        assert np.all(np.diff(keys) >= 0), keys
        sorted_steps += near
        kinds += [settling[i].sum(), (~settling[i]).sum()]
    assert sorted_steps > 30 and kinds[0::2] and sum(kinds[0::2]) > 5 and sum(kinds[1::2]) > 5, kinds


def test_queued_shot_step_in_the_grids_wind_gives_the_one_launch_results(database, device, monkeypatch):
    """In the grid's gusty wind (its noise, tilt and response lag) over a terrain, with a bench
    that shadows the wind, the split steps (the common step, the steps near a mesh in their own
    launch with the wind's code, the rest) give the one launch's bodies: bit for bit on the CPU
    over three CPU ranges and with the queues taken by seven threads in turn (under "ahead" also
    on one thread over LaunchOptions.overlap's three ranges, on a GPU the splices of each on a
    stream of their own), within float32 rounding on a GPU; released over half a second, some thrown, they fly, touch down, settle
    and rest, and the near launch takes steps of every split that queues."""
    from lightfall.shot.wind import Wind, WindSettings

    monkeypatch.setattr(Simulator, "MIN_BODIES_PER_THREAD", 20)
    h, origin, cell = bumps()
    n = 150
    rng = np.random.default_rng(7)
    xy = rng.uniform(-1.5, 1.5, (n, 2))
    runs, near_written = [], []
    for split, threads, overlap in (("none", 3, 1), ("queue", 3, 1), ("splice", 3, 1), ("ahead", 3, 1),
                                    ("ahead", 1, 3)):
        cs = ColliderSet()
        cs.add(*heightfield_triangles(h, origin, cell), device=device, terrain=True)
        cs.add(*box((-0.5, -0.5, 0.4), (0.5, 0.5, 0.8)), device=device, shadows_wind=True)
        m = build_model(speed=np.linspace(0.5, 1.3, n), chord=np.full(n, 0.05), regime=np.arange(n) % 6 + 1,
                        release_position=np.column_stack([xy, np.linspace(0.9, 2.5, n)]),
                        release_time=np.linspace(0.0, 0.5, n), half_size=np.tile((0.04, 0.025), (n, 1)),
                        outline=np.full(n, int(Outline.ELLIPSE)), database=database, seed=3, device=device,
                        release_velocity=np.random.default_rng(8).normal(0.0, 0.5, (n, 3)))
        sim = Simulator(m, fps=24.0, substeps=2, colliders=cs, cpu_threads=threads,
                        wind=Wind(WindSettings(speed=2.0, reference_height=2.0, cells=32, seed=4), device),
                        noise_amplitude=0.3, response_time=0.2, options=LaunchOptions(split=split, overlap=overlap))
        if sim._queue_threads:
            sim._queue_threads = [(block, 7) for block, _ in sim._queue_threads]
            if sim._ahead is not None:
                kernel, (block, _), queues = sim._ahead
                sim._ahead = (kernel, (block, 7), queues)
        frames, written = [], 0
        for _ in range(96):  # 4 s
            sim.step()
            if split != "none":
                queue, _ = sim._queues[sim._queue_takes[-1][0]]
                written += int((queue.numpy() < 0).sum())  # (-1 - i: a step near a mesh the near launch wrote)
            frames.append(sim.frame_arrays())
        runs.append(frames)
        near_written.append(written)
    assert runs[0][-1].landed.mean() > 0.5 and not runs[0][0].landed.any()
    assert min(near_written[1:]) > 100, near_written
    assert_same_runs(runs, device)


def test_queued_shot_step_in_a_volume_gives_the_one_launch_results(tmp_path, database, device):
    """In a wind volume over a terrain the split step gives the one launch's bodies (bit for
    bit on the CPU, within float32 rounding on a GPU), and high in the air most bodies take the
    common step, the volume's wind sampled there (lightfall.kernels.motion.flying_wind), not
    all of them queued for the whole step's kernel."""
    from lightfall.shot.wind import WindVolume

    x = grid_points(n=(20, 20, 12), voxel=1.0, origin=(-8.0, -8.0, -1.0))
    u = np.stack([0.4 + 0.05 * x[..., 1], 0.2 - 0.05 * x[..., 0], 0.02 * x[..., 2]], axis=-1)  # turning, varied
    wv = WindVolume.from_files([save_npz(tmp_path / "u.npz", u, 1.0, (-8.0, -8.0, -1.0))], "w", device)
    h, origin, cell = bumps()
    cs = ColliderSet()
    cs.add(*heightfield_triangles(h, origin, cell), device=device, terrain=True)
    runs, queued_high = [], []
    for split in ("none", "queue", "splice", "ahead"):
        _, sim = drop(database, device, cs, n=60, height=4.0, seconds=0.0, wind_volume=wv,
                      options=LaunchOptions(split=split))
        frames = []
        for k in range(120):  # 5 s: carried by the volume's wind, they fall 3-4 m and touch down
            sim.step()
            if k == 30 and split != "none":
                queued_high.append(int(sim._queues[0][1].numpy().sum()))
            frames.append(sim.frame_arrays())
        runs.append(frames)
    assert not runs[0][30].landed.any() and runs[0][-1].landed.mean() > 0.5
    assert max(queued_high) < 0.5 * 60, queued_high  # high in the volume most bodies took the common step
    assert_same_runs(runs, device)


# ----------------------------------------------------------------------------------------------
# the user's wind volume


def grid_points(n=(9, 8, 7), voxel=0.5, origin=(-2.0, -1.5, 0.0)):
    """Node positions (nx, ny, nz, 3) of a dense grid."""
    axes = [origin[k] + np.arange(n[k]) * voxel for k in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


def rotating(x, omega=0.8, centre=(0.0, 0.0)):
    """Solid-body rotation about the vertical through ``centre``: u = omega z x (x - c) (m/s)."""
    return np.stack([-omega * (x[..., 1] - centre[1]), omega * (x[..., 0] - centre[0]), np.zeros(x.shape[:-1])], -1)


def save_npz(path, velocity, voxel=0.5, origin=(-2.0, -1.5, 0.0)):
    np.savez(path, velocity=velocity.astype(np.float32), voxel_size=voxel, origin=np.asarray(origin))
    return path


@pytest.mark.parametrize("kind", ["npz", "nvdb"])
def test_volume_reproduces_analytic_fields(tmp_path, device, kind):
    """A uniform and a rotating field from an .npz grid and from a NanoVDB file (written by
    Warp itself) sampled back within float32 interpolation error: trilinear interpolation of a
    linear field is exact."""
    from lightfall.shot.wind import WindVolume, volume_from_grid

    x = grid_points()
    fields = {"uniform": np.broadcast_to([2.5, -1.0, 0.3], x.shape).copy(), "rotating": rotating(x)}
    rng = np.random.default_rng(1)
    probe = np.column_stack([rng.uniform(-1.9, 1.9, 200), rng.uniform(-1.4, 1.9, 200), rng.uniform(0.05, 2.9, 200)])
    for name, u in fields.items():
        path = save_npz(tmp_path / f"{name}.npz", u)
        if kind == "nvdb":
            vol = volume_from_grid(u, (-2.0, -1.5, 0.0), 0.5, "cpu")
            path = tmp_path / f"{name}.nvdb"
            vol.save_to_nvdb(str(path))
        wv = WindVolume.from_files([path], "wind.volume", device)
        want = fields[name][0, 0, 0] if name == "uniform" else rotating(probe)
        np.testing.assert_allclose(wv.sample(probe), np.broadcast_to(want, probe.shape), atol=2e-5)


def test_volume_axes_units_scale_offset_and_sequence(tmp_path, device):
    """A Y-up file in centimetres, scaled and offset, and a two-sample time sequence blended
    linearly in time (held after the last)."""
    from lightfall.shot.wind import WindVolume

    x = grid_points()
    up = np.broadcast_to([0.0, 100.0, 0.0], x.shape).copy()  # 1 m/s up, in cm/s, Y-up
    a = save_npz(tmp_path / "a.npz", up)
    wv = WindVolume.from_files([a], "w", device, up_axis="Y", meters_per_unit=0.01, scale=2.0, offset=(10.0, 0.0, 0.0))
    p = np.array([[10.0, -0.01, 0.005]])  # the file's (0, 0.5, 1) cm: inside the grid
    np.testing.assert_allclose(wv.sample(p), [[0.0, 0.0, 2.0]], atol=1e-5)
    np.testing.assert_allclose(wv.sample(np.array([[0.0, 0.0, 0.5]])), [[0.0, 0.0, 0.0]], atol=1e-7)  # outside: 0
    b = save_npz(tmp_path / "b.npz", np.broadcast_to([1.0, 0.0, 0.0], x.shape).copy())
    c = save_npz(tmp_path / "c.npz", np.broadcast_to([3.0, 0.0, 0.0], x.shape).copy())
    seq = WindVolume.from_files([b, c], "w", device, interval=2.0)
    pt = np.array([[0.0, 0.0, 1.0]])
    for t, want in [(0.0, 1.0), (0.5, 1.5), (2.0, 3.0), (9.0, 3.0)]:
        assert seq.sample(pt, t)[0, 0] == pytest.approx(want, abs=1e-5)


def test_volume_blows_bodies(tmp_path, database, device):
    """Bodies in a uniform volume wind drift with it: their landing points are the still-air
    ones moved by u t (the flight time), the same body in any batch. The synthesis from the
    release on (the paper's instant wind: the same still-air path underneath; with the release
    transient the wind changes when each body hands over, tests/test_transient.py)."""
    from lightfall.shot.wind import WindVolume

    synthesis = MotionParams(transient=False)

    x = grid_points(n=(20, 20, 12), voxel=1.0, origin=(-8.0, -8.0, -1.0))
    path = save_npz(tmp_path / "u.npz", np.broadcast_to([0.5, 0.25, 0.0], x.shape).copy(), 1.0, (-8.0, -8.0, -1.0))
    wv = WindVolume.from_files([path], "w", device)
    still, s0 = drop(database, device, None, n=30, xy=((-0.5, 0.5), (-0.5, 0.5)), seconds=5.0, params=synthesis)
    blown, s1 = drop(database, device, None, n=30, xy=((-0.5, 0.5), (-0.5, 0.5)), seconds=5.0, wind_volume=wv,
                     params=synthesis)
    assert still.landed.all() and blown.landed.all()
    shift = blown.position[:, :2] - still.position[:, :2]
    ratio = shift[:, 0] / 0.5
    np.testing.assert_allclose(shift[:, 1] / 0.25, ratio, atol=0.2)  # along the wind
    assert ratio.min() > 2.0 and ratio.max() < 4.5  # seconds of flight from 3 m at about 1 m/s
    part, _ = drop(database, device, None, n=30, ids=np.arange(30)[::-4], xy=((-0.5, 0.5), (-0.5, 0.5)), seconds=5.0,
                   wind_volume=wv, params=synthesis)
    np.testing.assert_array_equal(part.position, blown.position[::-4])


def test_volume_of_the_wrong_type(tmp_path, device):
    """A NanoVDB of scalars (a density) is refused with one line naming the grid."""
    from lightfall.shot.wind import load_volume

    vol = wp.Volume.load_from_numpy(np.ones((8, 8, 8), dtype=np.float32), voxel_size=1.0, bg_value=0.0)
    path = tmp_path / "density.nvdb"
    vol.save_to_nvdb(str(path))
    with pytest.raises(LightfallError) as e:
        load_volume(path, "wind.volume", "cpu")
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("wind.volume.file:") and "float32" in msg and "vec3" in msg


# ----------------------------------------------------------------------------------------------
# emitting from the user's USD assets

LEAF_SCENE = """
fluid = "air"
[scene]
fps = 24
frames = {frames}
seed = 4
up_axis = "{up}"
meters_per_unit = {mpu}
[[emitter]]
name = "leaves"
shape = "leaf"
length = 0.06
width = 0.035
thickness = 0.0003
density = 600
count = {count}
region = {{ kind = "usd", asset = "{asset}", prim = "{prim}"{extra} }}
release = {{ start = 0.0, end = {end} }}
"""


def tree_asset(path, *, up="Z", mpu=1.0, count=30, hide=None, hide_from_10=None):
    """A tree asset: a canopy Mesh (a big quad and a small triangle, a GeomSubset and a
    per-face primvar) and a PointInstancer of two leaf prototypes with known instance poses
    (z-up metres: position (0.1 k, 0.2, 3 + 0.01 k), a turn of 0.1 k rad about x, scale
    (1 + 0.01 k) ...), written in the given up axis and units; instance ``hide`` hidden by the
    source itself (invisibleIds), ``hide_from_10`` too from time code 10 on (time-sampled)."""
    from pxr import Gf, Sdf, Usd, UsdGeom, Vt

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y if up == "Y" else UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, mpu)
    tree = UsdGeom.Xform.Define(stage, "/Tree")
    stage.SetDefaultPrim(tree.GetPrim())

    def out(p):  # internal (z up, m) -> the file's frame
        p = np.asarray(p, float) / mpu
        return np.column_stack([p[:, 0], p[:, 2], -p[:, 1]]) if up == "Y" else p

    canopy = UsdGeom.Mesh.Define(stage, "/Tree/Canopy")
    pts = np.array([[0, 0, 2], [2, 0, 2], [2, 1, 2], [0, 1, 2], [3, 0, 2], [3.5, 0, 2.5]], float)  # quad 2 m2, triangle
    canopy.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(out(pts).astype(np.float32)))
    canopy.CreateFaceVertexCountsAttr([4, 3])
    canopy.CreateFaceVertexIndicesAttr([0, 1, 2, 3, 1, 4, 5])
    sub = UsdGeom.Subset.CreateGeomSubset(UsdGeom.Imageable(canopy), "tip", UsdGeom.Tokens.face, Vt.IntArray([1]))
    pv = UsdGeom.PrimvarsAPI(canopy).CreatePrimvar("leafy", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.uniform)
    pv.Set([0.0, 1.0])
    assert sub
    seeds = UsdGeom.Points.Define(stage, "/Tree/Seeds")
    seeds.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(out(np.column_stack([np.arange(5.0), np.ones(5), np.full(5, 2.5)]))
                                                   .astype(np.float32)))
    inst = UsdGeom.PointInstancer.Define(stage, "/Tree/Leaves")
    for name in ("LeafA", "LeafB"):  # prototype roots are Xforms holding the geometry
        UsdGeom.Xform.Define(stage, f"/Tree/Leaves/Prototypes/{name}")
        m = UsdGeom.Mesh.Define(stage, f"/Tree/Leaves/Prototypes/{name}/Geom")
        m.CreatePointsAttr([(-0.5, -0.5, 0), (0.5, -0.5, 0), (0.5, 0.5, 0), (-0.5, 0.5, 0)])
        m.CreateFaceVertexCountsAttr([4])
        m.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    inst.CreatePrototypesRel().SetTargets(["/Tree/Leaves/Prototypes/LeafA", "/Tree/Leaves/Prototypes/LeafB"])
    k = np.arange(count)
    pos = np.column_stack([0.1 * k, np.full(count, 0.2), 3.0 + 0.01 * k])
    ang = 0.1 * k
    q = np.column_stack([np.sin(ang / 2), np.zeros(count), np.zeros(count), np.cos(ang / 2)])  # about internal x
    if up == "Y":  # the file's orientation: c q, c = -90 degrees about x (lightfall.shot.axes.quat_z_to_y)
        c = np.array([-np.sin(np.pi / 4), 0, 0, np.cos(np.pi / 4)])
        qf = np.column_stack([c[3] * q[:, :3] + q[:, 3:4] * c[:3] + np.cross(np.broadcast_to(c[:3], (count, 3)), q[:, :3]),
                              c[3] * q[:, 3] - q[:, :3] @ c[:3]])
    else:
        qf = q
    scale = np.column_stack([0.05 + 0.001 * k, np.full(count, 0.03), np.full(count, 0.001)])
    inst.CreatePositionsAttr(Vt.Vec3fArray.FromNumpy(out(pos).astype(np.float32)))
    inst.CreateOrientationsAttr(Vt.QuathArray([Gf.Quath(float(w), float(x), float(y), float(z)) for x, y, z, w in qf]))
    inst.CreateScalesAttr(Vt.Vec3fArray.FromNumpy((scale / mpu).astype(np.float32)))
    inst.CreateProtoIndicesAttr(Vt.IntArray((k % 2).tolist()))
    inst.CreateIdsAttr(Vt.Int64Array((100 + k).tolist()))
    hidden = [100 + count + 5] + ([] if hide is None else [100 + hide])  # the artist's own hiding (one no instance)
    attr = inst.CreateInvisibleIdsAttr(Vt.Int64Array(hidden))
    if hide_from_10 is not None:
        attr.Set(Vt.Int64Array(hidden), 1)
        attr.Set(Vt.Int64Array(hidden + [100 + hide_from_10]), 10)
    stage.GetRootLayer().Save()
    return dict(position=pos, orientation=q, scale=scale, proto=k % 2, ids=100 + k)


def write_scene(tmp_path, asset, prim, *, count, frames=30, end=0.8, extra="", up="Z", mpu=1.0, before="wait"):
    from lightfall.scene.schema import load_scene

    p = tmp_path / "shot.toml"
    text = LEAF_SCENE.format(frames=frames, count=count, asset=asset.name, prim=prim, extra=extra, end=end, up=up,
                             mpu=mpu)
    text = text.replace("count = None\n", "").replace('shape = "leaf"', f'shape = "leaf"\nbefore_release = "{before}"')
    p.write_text(text)
    return load_scene(p)


def test_mesh_emission_on_surface_by_area(tmp_path, device):
    """Bodies emitted from a Mesh lie on it (<= 1 mm) with the density per area (the quad holds
    2 / (2 + area of the triangle) of them), their normals along the face's; a subset or a
    per-face primvar limits them to its faces."""
    from lightfall.scene.population import sample_population

    tree_asset(tmp_path / "tree.usda", up="Y", mpu=0.01)
    n = 4000
    scene = write_scene(tmp_path, tmp_path / "tree.usda", "/Tree/Canopy", count=n)
    pop = sample_population(scene)
    p = pop.position
    tri_area = 0.5 * np.linalg.norm(np.cross(np.array([1.0, 0, 0]), np.array([1.5, 0, 0.5])))
    on_quad = np.abs(p[:, 2] - 2.0) < 1e-3
    in_quad = on_quad & (p[:, 0] >= -1e-3) & (p[:, 0] <= 2 + 1e-3) & (p[:, 1] >= -1e-3) & (p[:, 1] <= 1 + 1e-3)
    # the triangle (2, 0, 2), (3, 0, 2), (3.5, 0, 2.5) lies in the plane y = 0
    on_tri = (np.abs(p[:, 1]) < 1e-3) & (p[:, 0] >= 2 - 1e-3) & ~in_quad
    assert np.all(in_quad | on_tri)
    share = 2.0 / (2.0 + tri_area)
    assert abs(in_quad.mean() - share) < 4 * np.sqrt(share * (1 - share) / n)
    # uniform within the quad: its two halves equally
    half = (p[in_quad, 0] < 1.0).mean()
    assert abs(half - 0.5) < 4 * np.sqrt(0.25 / in_quad.sum())
    normal = quat_rotate(pop.orientation, np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(np.abs(normal[in_quad, 2]), 1.0, atol=1e-6)
    np.testing.assert_allclose(np.abs(normal[on_tri, 1]), 1.0, atol=1e-6)
    seeds = sample_population(write_scene(tmp_path, tmp_path / "tree.usda", "/Tree/Seeds", count=5))
    np.testing.assert_allclose(seeds.position, np.column_stack([np.arange(5.0), np.ones(5), np.full(5, 2.5)]), atol=1e-6)
    for extra in (', subset = "tip"', ', primvar = "leafy"'):
        only = sample_population(write_scene(tmp_path, tmp_path / "tree.usda", "/Tree/Canopy", count=200, extra=extra))
        assert np.all(np.abs(only.position[:, 1]) < 1e-3) and np.all(only.position[:, 0] > 2 - 1e-3)


@pytest.mark.parametrize("up, mpu", [("Z", 1.0), ("Y", 0.01)])
def test_instancer_bodies_start_at_instance_poses(tmp_path, database, device, up, mpu):
    """Bodies detached from a PointInstancer start exactly at the instance poses (position,
    orientation, scale) with the instance's prototype, whatever the source's up axis and units."""
    from lightfall.scene.population import sample_population
    from lightfall.simulation.build import scene_simulator

    want = tree_asset(tmp_path / "tree.usda", up=up, mpu=mpu)
    scene = write_scene(tmp_path, tmp_path / "tree.usda", "/Tree/Leaves", count=30, up=up, mpu=mpu)
    pop = sample_population(scene)
    np.testing.assert_allclose(pop.position, want["position"], atol=1e-6)
    # orientations are stored as half-precision quaternions (quath): poses to that precision
    np.testing.assert_allclose(pop.scales, want["scale"], rtol=2e-3)
    np.testing.assert_array_equal(pop.proto_index, want["proto"])
    sim = scene_simulator(scene, pop, device=device, database=database)
    q0 = sim.body_values("orientation").astype(np.float64)
    dots = np.abs(np.sum(q0 * want["orientation"], axis=1))
    assert dots.min() > 1 - 1e-6  # within 3 mrad
    np.testing.assert_allclose(np.abs(np.sum(q0 * pop.orientation, axis=1)), 1.0, atol=1e-6)  # exactly as read
    np.testing.assert_allclose(sim.body_values("position"), want["position"], atol=1e-6)


def composed(tmp_path, layer, out) -> Path:
    """A shot file that sublayers the detach layer over the output (both by relative paths)."""
    from pxr import Usd

    shot = tmp_path / "composed.usda"
    root = Usd.Stage.CreateNew(str(shot))
    root.GetRootLayer().subLayerPaths = [f"./{Path(layer).name}", f"./{Path(out).name}"]
    root.GetRootLayer().Save()
    return shot


def drawn_once(shot, scene, n_bodies, own_hidden) -> int:
    """Check the composed ``shot`` at every time sample of the output and every frame: each
    instance of the source is drawn exactly once, on the tree or falling (instance k is body k
    for k < n_bodies); instances the source hides itself (``own_hidden(t)``: their indices) stay
    hidden. Returns how many sample times were checked."""
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(shot))
    src = UsdGeom.PointInstancer(stage.GetPrimAtPath("/Tree/Leaves"))
    bodies = UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/leaves"))
    assert src and bodies
    src_ids = np.asarray(src.GetIdsAttr().Get())
    body_ids = np.asarray(bodies.GetIdsAttr().Get(scene.start_frame))
    codes = sorted(set(bodies.GetPositionsAttr().GetTimeSamples())
                   | set(range(scene.start_frame, scene.end_frame + 1)))
    src_pos = np.asarray(src.GetPositionsAttr().Get(scene.start_frame))
    was_falling = np.zeros(len(body_ids), dtype=bool)
    seen = 0
    for t in codes:
        on_tree = np.asarray(src.ComputeMaskAtTime(t) or [True] * len(src_ids), dtype=bool)
        falling = np.asarray(bodies.ComputeMaskAtTime(t) or [True] * len(body_ids), dtype=bool)
        assert np.all(on_tree[:n_bodies] != falling), f"time {t}: a leaf drawn twice or missing"
        mine = np.zeros(len(src_ids), dtype=bool)
        mine[list(own_hidden(t))] = True
        assert np.array_equal(on_tree[n_bodies:], ~mine[n_bodies:]), f"time {t}"
        new = falling & ~was_falling  # appearing: within a frame's fall (~1 m/s / 24) of its instance, in cm
        pos = np.asarray(bodies.GetPositionsAttr().Get(t))
        assert np.all(np.linalg.norm(pos[new] - src_pos[:n_bodies][new], axis=1) < 10.0)
        was_falling = falling
        seen = max(seen, falling.sum())
    assert seen == n_bodies
    return len(codes)


@pytest.mark.parametrize("before, samples", [("hidden", 1), ("hidden", 3), ("wait", 3)])
def test_composed_shot_never_shows_a_leaf_twice_or_loses_one(tmp_path, database, device, before, samples):
    """Source + detach layer + output composed (a Y-up centimetre tree, the output in its units):
    at every time sample of the output (each motion sample) each instance is shown exactly once,
    on the tree or falling, a body where its instance was when it appears; the instances the
    source hides itself (one always, one from frame 10: a time-sampled invisibleIds) stay hidden
    and are no bodies; the output's prototypes are the source's. The shot folder moved elsewhere
    composes the same."""
    import shutil

    from pxr import Sdf, Usd, UsdGeom

    from lightfall.output.run import run_scene

    tree_asset(tmp_path / "tree.usda", count=30, up="Y", mpu=0.01, hide=27, hide_from_10=28)
    scene = write_scene(tmp_path, tmp_path / "tree.usda", "/Tree/Leaves", count=24, frames=30, end=0.9, up="Y",
                        mpu=0.01, extra="", before=before)
    out = tmp_path / "shot.usdc"
    summary = run_scene(scene, out, device=device, progress=False, database=database, motion_samples=samples)
    (layer,) = summary["detach_layers"]
    detach = Usd.Stage.Open(layer)
    assert detach.GetDefaultPrim().GetPath() == "/Tree"  # its own stage metadata: the source's
    assert (UsdGeom.GetStageUpAxis(detach), UsdGeom.GetStageMetersPerUnit(detach)) == ("Y", 0.01)
    assert Sdf.Layer.FindOrOpen(layer).subLayerPaths[0] == "./tree.usda"  # relative: the folder can move
    assert "/" not in Sdf.Layer.FindOrOpen(str(out)).customLayerData["lightfall:source"]
    shot = composed(tmp_path, layer, out)

    def own_hidden(t):
        return {27} | ({28} if t >= 10 else set())

    checked = drawn_once(shot, scene, 24, own_hidden)
    assert checked >= scene.frames * samples
    stage = Usd.Stage.Open(str(shot))
    bodies = UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/leaves"))
    protos = bodies.GetPrototypesRel().GetTargets()
    refs = [stage.GetPrimAtPath(p).GetPrimStack()[0].referenceList.prependedItems for p in protos]
    assert [str(r[0].primPath) for r in refs] == ["/Tree/Leaves/Prototypes/LeafA", "/Tree/Leaves/Prototypes/LeafB"]
    np.testing.assert_array_equal(np.asarray(bodies.GetProtoIndicesAttr().Get(scene.start_frame)), np.arange(24) % 2)
    # the whole folder handed to another machine: everything still composes
    moved = tmp_path.parent / f"{tmp_path.name}-moved"
    shutil.move(str(tmp_path), str(moved))
    try:
        assert drawn_once(moved / "composed.usda", scene, 24, own_hidden) == checked
    finally:
        shutil.move(str(moved), str(tmp_path))


def test_instancer_emitter_without_count_emits_every_shown_instance(tmp_path):
    """A usd region on a PointInstancer without ``count``: one body per instance the source shows
    (the hidden one is none)."""
    tree_asset(tmp_path / "tree.usda", count=30, hide=27)
    scene = write_scene(tmp_path, tmp_path / "tree.usda", "/Tree/Leaves", count=None)
    assert scene.emitters[0].count == 29


# ----------------------------------------------------------------------------------------------
# bad inputs: one line each


def scene_problem(tmp_path, text):
    from lightfall.scene.schema import SceneError, load_scene

    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(SceneError) as e:
        load_scene(p)
    (line,) = e.value.problems
    return line.split(": ", 1)[1]


BASE = LEAF_SCENE.format(frames=2, count=1, asset="tree.usda", prim="/Tree/Leaves", extra="", end=0.0, up="Z", mpu=1.0)


def test_bad_inputs_one_line_each(tmp_path):
    from pxr import Usd, UsdGeom

    tree_asset(tmp_path / "tree.usda")
    stage = Usd.Stage.Open(str(tmp_path / "tree.usda"))
    UsdGeom.Mesh.Define(stage, "/Tree/Empty")
    stage.GetRootLayer().Save()
    vol = wp.Volume.load_from_numpy(np.ones((8, 8, 8), dtype=np.float32), voxel_size=1.0, bg_value=0.0)
    vol.save_to_nvdb(str(tmp_path / "density.nvdb"))
    cases = {
        '[[collider]]\nasset = "tree.usda"\nprim = "/Tree"': "collider[0].prim: '/Tree' is a Xform, not a Mesh",
        '[[collider]]\nasset = "tree.usda"\nprim = "/Tree/Empty"': "collider[0].prim: '/Tree/Empty' has no faces",
        '[[collider]]\nasset = "tree.usda"\nprim = "/Tree/Leaves"\nresponse = "bounce"': "collider[0].response:",
        '[wind]\nvolume = { file = "missing.nvdb" }': "wind.volume.file: ",
    }
    for add, start in cases.items():
        line = scene_problem(tmp_path, BASE + "\n" + add + "\n")
        assert line.startswith(start), line
    line = scene_problem(tmp_path, BASE.replace("seed = 4", 'seed = 4\nground = { asset = "nowhere.usda" }'))
    assert line.startswith("scene.ground.asset: "), line
    line = scene_problem(tmp_path, BASE.replace('prim = "/Tree/Leaves"', 'prim = "/Tree/Nope"'))
    assert line.startswith("emitter[0].region.prim: '/Tree/Nope' is not a prim of tree.usda")
    line = scene_problem(tmp_path, BASE.replace('up_axis = "Z"', 'up_axis = "Y"'))
    assert line.startswith('emitter[0].region.asset: tree.usda is Z-up at 1 m a unit, the output Y-up at 1; set')
    line = scene_problem(tmp_path, BASE.replace("count = 1", "count = 31"))
    assert line.startswith("emitter[0].count: 31 must be <= 30, the instances of /Tree/Leaves")
    from lightfall.scene.schema import scaled

    with pytest.raises(LightfallError, match="count-scale: 2 makes emitter 'leaves' 60 bodies; its source has 30 inst"):
        scaled(write_scene(tmp_path, tmp_path / "tree.usda", "/Tree/Leaves", count=30), 2.0)
    # a volume of the wrong type: when the run loads it
    from lightfall.scene.schema import load_scene
    from lightfall.simulation.build import scene_wind_volume

    p = tmp_path / "vol.toml"
    p.write_text(BASE + '\n[wind]\nvolume = { file = "density.nvdb" }\n')
    with pytest.raises(LightfallError) as e:
        scene_wind_volume(load_scene(p), "cpu")
    assert "\n" not in str(e.value) and "not a velocity" in str(e.value)


def test_bundled_shot_example(tmp_path, database, device):
    """scenes/shot: its generator builds the assets, the scene (the tree's instanced leaves, the
    terrain, the bench, the NanoVDB wind) validates and runs; the leaves the wind blows leave
    the tree downwind and rest on the terrain or the bench, none below the terrain."""
    import importlib.util
    import shutil

    from lightfall.output.run import run_scene
    from lightfall.scene.schema import load_scene

    root = __import__("pathlib").Path(__file__).resolve().parent.parent / "scenes" / "shot"
    spec = importlib.util.spec_from_file_location("make_assets", root / "make_assets.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.make_assets(tmp_path)
    shutil.copy(root / "shot.toml", tmp_path / "shot.toml")
    scene = load_scene(tmp_path / "shot.toml", {"scene.frames": 150, "scene.duration": None})
    assert scene.emitters[0].region.source.count == 1500 and len(scene.colliders) == 1
    from lightfall.scene.schema import scaled

    scene = scaled(scene, 0.1)
    summary = run_scene(scene, tmp_path / "shot.usdc", device=device, progress=False, database=database)
    assert len(summary["detach_layers"]) == 1
    from lightfall.simulation.build import scene_simulator

    sim = scene_simulator(scene, device=device, database=database)
    sim.run(scene.frames - 1)
    f = sim.frame_arrays()
    landed = f.landed
    assert landed.sum() > 0.15 * len(landed)  # released over 9 s, about 4 s of fall: a quarter down by 6 s
    p = f.position[landed]
    assert np.all(p[:, 2] - mod.terrain_height(p[:, 0], p[:, 1]) > -0.005)  # the mesh is the terrain's triangulation
    assert np.median(p[:, 0]) > 0.5  # blown downwind (+x)


@pytest.mark.slow
def test_shot_kernel_compiles_for_sm90(tmp_path):
    """The advance kernel's shot variant (meshes, a wind volume) is a module of its own apart from
    the flat ground's, and compiles for CUDA (sm_90) through the wheel's NVRTC, without a GPU."""
    from lightfall.kernels.motion import advance_kernel

    wp.init()
    shot = advance_kernel(True, 0, True)
    assert shot is advance_kernel(True, 0, True) and shot.module is not advance_kernel(True, 0).module
    wp.compile_aot_module(shot.module, arch=90, module_dir=str(tmp_path))
    assert any(p.suffix == ".cubin" for p in tmp_path.iterdir())


def test_roof_shadows_the_wind(tmp_path, database, device):
    """Under a roof that shadows the wind the volume's wind does not blow: bodies released under
    it land where they would in still air; a roof that does not shadow leaves them blown."""
    from lightfall.shot.wind import WindVolume

    x = grid_points(n=(20, 20, 12), voxel=1.0, origin=(-8.0, -8.0, -1.0))
    path = save_npz(tmp_path / "u.npz", np.broadcast_to([0.8, 0.0, 0.0], x.shape).copy(), 1.0, (-8.0, -8.0, -1.0))
    wv = WindVolume.from_files([path], "w", device)
    roof = box((-6.0, -6.0, 3.5), (6.0, 6.0, 3.6))
    kw = dict(n=30, xy=((-0.5, 0.5), (-0.5, 0.5)), seconds=5.0)
    still, _ = drop(database, device, None, **kw)
    landed = {}
    for shadow in (True, False):
        cs = ColliderSet()
        cs.add(*roof, device=device, shadows_wind=shadow)
        landed[shadow], _ = drop(database, device, cs, wind_volume=wv, **kw)
    np.testing.assert_allclose(landed[True].position[:, :2], still.position[:, :2], atol=1e-4)
    assert np.all(landed[False].position[:, 0] - still.position[:, 0] > 1.5)


def test_source_instancer_problems_one_line_each(tmp_path):
    """A source instancer that hides every instance, or with a non-finite position or a zero
    scale, is refused in one line naming the prim and the instance."""
    from pxr import Gf, Usd, UsdGeom, Vt

    cases = {  # (the attribute spoilt, how, the message)
        "hides": ("invisibleIds", lambda inst: inst.CreateInvisibleIdsAttr(Vt.Int64Array(list(range(100, 130)))),
                  "hides all its 30 instances (invisibleIds); at least one shown is required"),
        "nan": ("positions", lambda inst: inst.GetPositionsAttr().Set(Vt.Vec3fArray(
            [Gf.Vec3f(float("nan"), 0, 0)] + list(inst.GetPositionsAttr().Get())[1:])),
            "positions of instance id 100 (and 0 more) is not finite"),
        "zero": ("scales", lambda inst: inst.GetScalesAttr().Set(Vt.Vec3fArray(
            list(inst.GetScalesAttr().Get())[:3] + [Gf.Vec3f(0, 0, 0)] + list(inst.GetScalesAttr().Get())[4:])),
            "instance id 103 has a zero scale"),
    }
    for name, (_, spoil, message) in cases.items():
        folder = tmp_path / name
        folder.mkdir()
        tree_asset(folder / "tree.usda")
        stage = Usd.Stage.Open(str(folder / "tree.usda"))
        spoil(UsdGeom.PointInstancer(stage.GetPrimAtPath("/Tree/Leaves")))
        stage.GetRootLayer().Save()
        line = scene_problem(folder, BASE)
        assert "\n" not in line and message in line, (name, line)
        assert "'/Tree/Leaves'" in line, line


def test_height_grid_bounds_every_point_of_the_mesh():
    """A mesh's coarse height grid (what lets a step high above it skip its queries) lies on or
    above every point of every triangle over each cell, for a rough height field and for a few
    large triangles spanning many cells, and it is not far above the surface where the
    triangles are small."""
    rng = np.random.default_rng(3)
    n = 121
    h = rng.normal(0.0, 0.3, (n, n)) + np.linspace(0.0, 2.0, n)[:, None]
    v, t = heightfield_triangles(h, (-6.0, 3.0), 0.1)
    big_v = np.array([[-6.0, 3.0, 5.0], [6.0, 3.0, 4.0], [-6.0, 15.0, 6.5]])
    v = np.vstack([v, big_v])
    t = np.vstack([t, [[len(v) - 3, len(v) - 2, len(v) - 1]]])
    lo, hi = v.min(axis=0), v.max(axis=0)
    cell, heights = height_grid(v, t, lo, hi)
    ny, nx = heights.shape
    assert heights.dtype == np.float32 and nx * cell >= hi[0] - lo[0] and ny * cell >= hi[1] - lo[1]
    k = rng.integers(0, len(t) - 1, 100_000)  # the height field's triangles
    k[:2000] = len(t) - 1  # the large triangle
    w = rng.dirichlet([1.0, 1.0, 1.0], len(k))
    p = np.einsum("kj,kjd->kd", w, v[t[k]])
    i = np.clip(np.floor((p[:, 0] - lo[0]) / cell), 0, nx - 1).astype(int)
    j = np.clip(np.floor((p[:, 1] - lo[1]) / cell), 0, ny - 1).astype(int)
    assert np.all(p[:, 2] <= heights[j, i])
    # without the large triangle the bound follows the field: within its roughness over a cell
    cell, heights = height_grid(v[:-3], t[:-1], v[:-3].min(axis=0), v[:-3].max(axis=0))
    small = np.arange(len(k)) >= 2000
    i = np.clip(np.floor((p[small, 0] - lo[0]) / cell), 0, heights.shape[1] - 1).astype(int)
    j = np.clip(np.floor((p[small, 1] - lo[1]) / cell), 0, heights.shape[0] - 1).astype(int)
    gap = heights[j, i] - p[small, 2]
    assert np.all(gap >= 0.0) and np.median(gap) < 4 * 0.3


def test_height_levels_bound_the_mesh_and_let_boxes_above_it_skip(device):
    """The height grid's coarser levels (lightfall.shot.colliders.height_levels) bound the
    levels below them, and lightfall.kernels.landing.clears_mesh, reading the finest level on
    which a box covers few cells (at most 4 for the common step, 16 before a query), never
    calls a box clear that holds a point of the mesh (boxes from 2 cm to 8 m wide, some
    reaching into the surface), while boxes of a falling leaf's size a few centimetres above a
    rough terrain are nearly all clear before a query, fewer of them by the common step's test."""
    from lightfall.shot.colliders import height_levels

    rng = np.random.default_rng(11)
    n = 201
    h = 0.2 * rng.normal(0.0, 1.0, (n, n)).cumsum(axis=0).cumsum(axis=1) / n + 0.05 * rng.normal(0.0, 1.0, (n, n))
    v, t = heightfield_triangles(h, (-10.0, -10.0), 0.1)
    cs = ColliderSet()
    cs.add(v, t, device=device, terrain=True)
    cell, grid = cs.height_grids[0]
    levels = height_levels(grid)
    assert levels[-1].shape == (1, 1) and np.isclose(levels[-1][0, 0], grid.max())
    for fine, coarse in zip(levels, levels[1:]):
        ny, nx = fine.shape
        up = np.repeat(np.repeat(coarse, 2, axis=0), 2, axis=1)[:ny, :nx]
        assert np.all(up >= fine)

    @wp.kernel
    def clear(colliders: Colliders, lo: wp.array(dtype=wp.vec3), hi: wp.array(dtype=wp.vec3), cells: int,
              out: wp.array(dtype=wp.int32)):
        k = wp.tid()
        out[k] = wp.where(clears_mesh(colliders, colliders.meshes[0], lo[k], hi[k], cells), 1, 0)

    m = 20000
    centre = np.column_stack([rng.uniform(-10.5, 10.5, m), rng.uniform(-10.5, 10.5, m), np.zeros(m)])
    half = np.exp(rng.uniform(np.log(0.01), np.log(4.0), m))
    # the surface under each centre (the node nearest it), and the box's bottom from 5 cm below to 20 cm above
    ix = np.clip(np.rint((centre[:, 0] + 10.0) / 0.1), 0, n - 1).astype(int)
    iy = np.clip(np.rint((centre[:, 1] + 10.0) / 0.1), 0, n - 1).astype(int)
    bottom = h[ix, iy] + rng.uniform(-0.05, 0.2, m)
    lo = np.column_stack([centre[:, 0] - half, centre[:, 1] - half, bottom])
    hi = np.column_stack([centre[:, 0] + half, centre[:, 1] + half, bottom + 0.3])
    out = wp.zeros(m, dtype=wp.int32, device=device)
    clear_at = {}
    for cells in (HEIGHT_CELLS_COMMON, HEIGHT_CELLS_MAX):  # the common step's test, the near launch's
        wp.launch(clear, dim=m, inputs=[cs.kernel_view(device), wp.array(lo, dtype=wp.vec3, device=device),
                                       wp.array(hi, dtype=wp.vec3, device=device), cells, out], device=device)
        clear_at[cells] = out.numpy() == 1
    # the finer test clears every box the coarser one does, and more
    assert np.all(clear_at[HEIGHT_CELLS_MAX] >= clear_at[HEIGHT_CELLS_COMMON])
    is_clear = clear_at[HEIGHT_CELLS_MAX]
    # no mesh point inside a box called clear: every vertex, and points inside the triangles
    w = rng.dirichlet([1.0, 1.0, 1.0], 200_000)
    k = rng.integers(0, len(t), len(w))
    pts = np.vstack([v, np.einsum("kj,kjd->kd", w, v[t[k]])])
    order = np.argsort(pts[:, 0])
    xs = pts[order, 0]
    for b in np.flatnonzero(is_clear):
        a0, a1 = np.searchsorted(xs, [lo[b, 0], hi[b, 0]])
        p = pts[order[a0:a1]]
        inside = (p[:, 1] >= lo[b, 1]) & (p[:, 1] <= hi[b, 1]) & (p[:, 2] >= lo[b, 2]) & (p[:, 2] <= hi[b, 2])
        assert not inside.any(), (lo[b], hi[b])
    # a leaf's box (10-30 cm wide) whose bottom lies 3 cm or more above the highest node under
    # it (and those around it: a triangle's corner): clear
    leafy = (half > 0.05) & (half < 0.15) & (np.abs(centre[:, :2]) < 9.5).all(axis=1)
    top = np.full(m, np.inf)
    for b in np.flatnonzero(leafy):
        a0, a1 = np.floor((lo[b, :2] + 10.0) / 0.1).astype(int), np.ceil((hi[b, :2] + 10.0) / 0.1).astype(int)
        top[b] = h[max(a0[0], 0):a1[0] + 1, max(a0[1], 0):a1[1] + 1].max()
    above = leafy & (bottom > top + 0.03)
    assert above.sum() > 200 and is_clear[above].mean() > 0.9, (above.sum(), is_clear[above].mean())
    assert clear_at[HEIGHT_CELLS_COMMON][above].mean() < is_clear[above].mean()


def test_rest_push_out_split_over_calls_ends_where_one_call_does(device):
    """A settle's rest push-out (lightfall.kernels.landing.push_out_from) made a few queries a
    call, each call going on from where the last left it, ends at the same point bit for bit
    as one call over all of it, over a creased terrain and a box standing on it, for ellipses and
    boxes of several sizes lying level on the terrain; and it moves the outlines out of the
    terrain (the lowest of 64 points of each ellipse within 1 mm of it or above it)."""
    from lightfall.kernels.landing import PUSH_DONE, PushProgress, push_out_from

    rng = np.random.default_rng(5)
    n = 81
    x = np.linspace(-4, 4, n)
    h = (0.1 * np.sin(1.3 * x)[:, None] * np.cos(1.1 * x)[None, :] + 0.004 * np.abs(np.sin(9.0 * x))[:, None]
         + 0.002 * rng.normal(0.0, 1.0, (n, n)))
    v, t = heightfield_triangles(h, (-4.0, -4.0), 0.1)
    cs = ColliderSet()
    cs.add(v, t, device=device, terrain=True)
    cs.add(*box((-0.5, -0.5, -0.2), (0.5, 0.5, 0.3)), device=device)

    @wp.kernel
    def push(colliders: Colliders, p: wp.array(dtype=wp.vec3),
             q: wp.array(dtype=wp.quat), half: wp.array(dtype=wp.vec2), outline: wp.array(dtype=wp.int32),
             budget: int, out: wp.array(dtype=wp.vec3), calls: wp.array(dtype=wp.int32)):
        k = wp.tid()
        r = PushProgress()
        r.point = p[k]
        r.next = 0
        c = int(0)
        while r.next != PUSH_DONE and c < 100:
            r = push_out_from(colliders, r.point, q[k], half[k], outline[k], 1, r.next, budget)
            c += 1
        out[k] = r.point
        calls[k] = c

    m = 3000
    xy = np.column_stack([rng.uniform(-3.5, 3.5, m), rng.uniform(-3.5, 3.5, m)])
    half = np.column_stack([rng.uniform(0.01, 0.08, m), rng.uniform(0.01, 0.05, m)])
    outline = np.where(np.arange(m) % 3 == 0, int(Outline.BOX), int(Outline.ELLIPSE)).astype(np.int32)
    # bodies lying level on the terrain at their centre (its slope and creases reach into their outlines)
    p = np.column_stack([xy, heightfield_at(h, (-4.0, -4.0), 0.1, xy[:, 0], xy[:, 1])])
    yaw = rng.uniform(0, 2 * np.pi, m)
    q = np.column_stack([np.zeros(m), np.zeros(m), np.sin(yaw / 2), np.cos(yaw / 2)])
    args = [wp.array(p, dtype=wp.vec3, device=device), wp.array(q, dtype=wp.quat, device=device),
            wp.array(half, dtype=wp.vec2, device=device), wp.array(outline, dtype=wp.int32, device=device)]
    results = {}
    for budget in (-1, 1, 2, 5):
        out = wp.zeros(m, dtype=wp.vec3, device=device)
        calls = wp.zeros(m, dtype=wp.int32, device=device)
        wp.launch(push, dim=m, inputs=[cs.kernel_view(device), *args, budget, out, calls], device=device)
        results[budget] = (out.numpy(), calls.numpy())
    whole, calls = results[-1]
    assert np.all(calls == 1)
    for budget in (1, 2, 5):
        split, calls = results[budget]
        assert np.array_equal(split, whole), budget
        assert calls.max() > 1
    assert np.abs(whole - p).max() > 1e-3  # the creases pushed some
    # off the box, the ellipses' outlines rest on or above the terrain
    ell = (outline == int(Outline.ELLIPSE)) & np.all(np.abs(xy) > 0.5 + 0.2, axis=1)
    pts = outline_points(half[ell], Outline.ELLIPSE)
    world = whole[ell][:, None, :] + quat_rotate(np.repeat(q[ell][:, None, :], pts.shape[1], axis=1), pts)
    gap = world[..., 2] - heightfield_at(h, (-4.0, -4.0), 0.1, world[..., 0], world[..., 1])
    assert gap.min() > -1e-3, gap.min()


@wp.kernel
def _mesh_surfaces(colliders: Colliders, p: wp.array(dtype=wp.vec3), reach: float, found: wp.array(dtype=wp.int32),
                   out: wp.array(dtype=wp.vec4), normal: wp.array(dtype=wp.vec3)):
    """lightfall.kernels.landing.mesh_surface of the first mesh at each point (on a terrain
    listed by cell, from grid_nearest): found, the point and signed distance, the normal."""
    k = wp.tid()
    rec = colliders.meshes[0]
    s = mesh_surface(colliders, rec, p[k], reach)
    if rec.grid_cells_x > 0:  # listed by cell: the grid's query, whichever the kernels are built with
        s = face_surface(rec, grid_nearest(colliders, rec, p[k], reach), p[k])
    found[k] = s.found
    out[k] = wp.vec4(s.point[0], s.point[1], s.point[2], s.distance)
    normal[k] = s.normal


def mesh_surfaces(cs: ColliderSet, p, reach: float, device):
    """(found, point and signed distance, normal) of :func:`_mesh_surfaces` on the host."""
    m = len(p)
    found = wp.zeros(m, dtype=wp.int32, device=device)
    out = wp.zeros(m, dtype=wp.vec4, device=device)
    normal = wp.zeros(m, dtype=wp.vec3, device=device)
    wp.launch(_mesh_surfaces, dim=m, inputs=[cs.kernel_view(device), wp.array(p, dtype=wp.vec3, device=device), reach],
              outputs=[found, out, normal], device=device)
    return found.numpy(), out.numpy(), normal.numpy()


def test_terrain_triangles_by_cell_find_the_bvhs_nearest_surface(device):
    """A static terrain's nearest surface, found from its triangles by cell
    (lightfall.kernels.landing.grid_nearest) instead of its BVH, is the BVH's: the same point,
    normal and signed distance to the bit for nearly every point from 0.5 m below to 1 m above
    the surface, within float32 rounding (1 um) for the rest (a point as near to two faces), and
    a surface found exactly where the BVH finds one, at the reaches the kernels use and beyond,
    on a height field on the grid's own spacing and on the same one turned by 30 degrees (its
    triangles across cells)."""
    rng = np.random.default_rng(5)
    n = 121
    h = 0.3 * rng.normal(0.0, 1.0, (n, n)).cumsum(axis=0).cumsum(axis=1) / n + 0.03 * rng.normal(0.0, 1.0, (n, n))
    v0, t = heightfield_triangles(h, (-6.0, -6.0), 0.1)
    turn = np.radians(30.0)
    rot = np.array([[np.cos(turn), -np.sin(turn), 0.0], [np.sin(turn), np.cos(turn), 0.0], [0.0, 0.0, 1.0]])
    m = 6000
    for v in (v0, v0 @ rot.T):
        x = rng.uniform(-5.5, 5.5, (m, 2)) @ rot[:2, :2].T if v is not v0 else rng.uniform(-5.5, 5.5, (m, 2))
        # the surface under each point (its nearest node), then from 0.5 m below to 1 m above it
        local = x @ rot[:2, :2] if v is not v0 else x
        ix = np.clip(np.rint((local[:, 0] + 6.0) / 0.1), 0, n - 1).astype(int)
        iy = np.clip(np.rint((local[:, 1] + 6.0) / 0.1), 0, n - 1).astype(int)
        p = np.column_stack([x, h[ix, iy] + rng.uniform(-0.5, 1.0, m)])
        got = {}
        for grid in (False, True):
            cs = ColliderSet(use_triangle_grids=grid)
            cs.add(v, t, device=device, terrain=True)
            assert (cs.triangle_grids[0] is not None) == grid
            for reach in (0.06, 0.3, 1.2):
                got[grid, reach] = mesh_surfaces(cs, p, reach, device)
        q = p.astype(np.float32).astype(np.float64)
        for reach in (0.06, 0.3, 1.2):
            (f0, o0, n0), (f1, o1, n1) = got[False, reach], got[True, reach]
            assert np.array_equal(f0, f1), reach
            hit = f0 == 1
            assert hit.sum() > (0.05 if reach < 0.1 else 0.3) * m, (reach, hit.sum())
            same = np.all(o0[hit] == o1[hit], axis=1) & np.all(n0[hit] == n1[hit], axis=1)
            assert same.mean() > 0.95, (reach, same.mean())
            # the rest: as near to another face within float32 rounding, on the same side
            assert np.abs(o0[hit, 3] - o1[hit, 3]).max() < 1.0e-6, reach
            near_bvh = np.linalg.norm(q[hit] - o0[hit, :3], axis=1)
            near_grid = np.linalg.norm(q[hit] - o1[hit, :3], axis=1)
            assert np.all(near_grid <= near_bvh + 1.0e-6), reach
            assert np.all(np.sum(n0[hit] * n1[hit], axis=1) > 0.99), reach


def test_triangle_grid_of_far_apart_triangles_and_a_sliver(device):
    """A terrain of a few small triangles kilometres apart gets a grid of a few cells a triangle
    (lightfall.shot.colliders.TRIANGLE_GRID_CELLS_PER_TRIANGLE), not one of its triangles' size
    over the whole span; a sliver (which Warp's queries skip) is not listed; and the nearest
    surface of each triangle is still found as the BVH finds it."""
    from lightfall.shot.colliders import TRIANGLE_GRID_CELLS_PER_TRIANGLE, triangle_grid

    v = np.array([[0, 0, 0], [0.5, 0, 0], [0, 0.5, 0],  # a small triangle here
                  [3000, 2000, 1], [3000.5, 2000, 1], [3000, 2000.5, 1],  # one 3.6 km away
                  [10, 10, 0], [11, 10, 0], [12, 10, 1.0e-9]], dtype=float)  # a sliver (collinear)
    t = np.array([[0, 1, 2], [3, 4, 5], [6, 7, 8]])
    origin, cell, (nx, ny), starts, entries, corners, tie, boxes = triangle_grid(v, t)
    assert nx * ny <= TRIANGLE_GRID_CELLS_PER_TRIANGLE * len(t) + nx + ny, (nx, ny)
    assert sorted(set(entries[:, 0])) == [0, 1] and starts[-1] == len(entries)
    # each cell's box holds the triangles listed in it (the search passes over a cell by it)
    listed = np.repeat(np.arange(nx * ny), np.diff(starts))
    assert (corners.min(axis=1) >= boxes[listed, 0]).all() and (corners.max(axis=1) <= boxes[listed, 1]).all()
    assert (boxes[np.diff(starts) == 0, 0] > boxes[np.diff(starts) == 0, 1]).all()

    p = np.array([[0.1, 0.1, 0.05], [3000.1, 2000.1, 1.1], [3000.3, 2000.3, 0.9], [500.0, 500.0, 0.0]])
    got = []
    for grid in (False, True):
        cs = ColliderSet(use_triangle_grids=grid)
        cs.add(v, t, device=device, terrain=True)
        found, out, _ = mesh_surfaces(cs, p, 0.3, device)
        got.append(np.column_stack([out[:, :3], found]))
    assert np.array_equal(got[0], got[1]) and list(got[1][:, 3]) == [1.0, 1.0, 1.0, 0.0], got
