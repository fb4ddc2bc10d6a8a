"""Scene -> simulator: the paper's numbers of every body of a population (:func:`scene_bodies`:
U, Re, I*, the main regime, with the emitters' overrides) and the
:class:`~lightfall.simulation.simulator.Simulator` of a scene with its wind, colliders, pile
and launches (:func:`scene_simulator`). docs/design.md §16.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp
from scipy.special import ndtri

from lightfall.errors import LightfallError
from lightfall.kernels.landing import Outline
from lightfall.physics.bodies import check_heavier, i_star_disk_equivalent, reynolds, terminal_speed
from lightfall.physics.database import load_database
from lightfall.physics.phase import BOUNDARY_WIDTH, classify_fuzzy
from lightfall.physics.primitives import MotionParams
from lightfall.physics.regimes import intermittent
from lightfall.scene.launch import launch_values
from lightfall.scene.pile import scene_pile
from lightfall.scene.population import sample_population
from lightfall.scene.prototypes import AssetPrototype, emitter_prototypes
from lightfall.shot.colliders import scene_colliders
from lightfall.shot.wind import Wind, WindVolume, synthesize
from lightfall.simulation.simulator import Simulator, build_model
from lightfall.simulation.types import LaunchOptions
from lightfall.streams import STREAMS, for_blocks, uniform
from lightfall.threads import run_beside


@dataclass(frozen=True)
class SceneBodies:
    """The paper's numbers for every body of a population (N,) float64 unless noted."""

    #: Terminal descent speed U (m/s), Eq. 3.
    speed: np.ndarray
    #: Reynolds number U L / nu (Eq. 1).
    re: np.ndarray
    #: Disk-equivalent I* (the classifier's convention).
    i_star: np.ndarray
    #: Main regime k (int32, 1..6): phase diagram, or the emitter's override.
    regime: np.ndarray
    #: Episode end probabilities (p_F, p_T) (N, 2) of intermittent bodies, 0 for the others
    #: (lightfall.physics.regimes.intermittent).
    episode: np.ndarray


def scene_bodies(scene, population) -> SceneBodies:
    """U, Re, I* and the main regime of every body (Eqs. 1-3, Fig. 3), overrides applied.
    Computed in blocks of bodies on the cores this process may use
    (:func:`lightfall.streams.for_blocks`): every value is its own body's alone."""
    for k in range(len(scene.emitters)):
        check_heavier(population.density[population.emitter == k], scene.fluid, f"{scene.source}: emitter[{k}].")
    n = population.count
    speed, re, i_star = np.empty(n), np.empty(n), np.empty(n)
    regime, episode = np.empty(n, dtype=np.int32), np.empty((n, 2))

    def block(a, b):
        speed[a:b], re[a:b], i_star[a:b], regime[a:b], episode[a:b] = _bodies_block(scene, population, a, b)

    for_blocks(block, n)
    return SceneBodies(speed, re, i_star, regime, episode)


def _bodies_block(scene, population, a: int, b: int):
    """:func:`scene_bodies` of the bodies a .. b-1: their U, Re, I*, regime and episode rows."""
    fluid = scene.fluid
    rho_s = population.density[a:b]
    h = population.volume[a:b] / population.area[a:b]  # V / S
    L = population.chord[a:b]
    emitter = population.emitter[a:b]
    speed = terminal_speed(h, rho_s, fluid)
    re = reynolds(speed, L, fluid)
    i_star = i_star_disk_equivalent(h, rho_s, L, fluid)
    for k, e in enumerate(scene.emitters):
        rows = emitter == k
        if e.re is not None:
            re[rows] = e.re
        if e.i_star is not None:
            i_star[rows] = e.i_star
    # near a line of the phase diagram the main regime is drawn (docs/design.md §3)
    seed, ids = scene.seed, population.ids[a:b]
    n_i_star = ndtri(uniform(seed, ids, STREAMS["regime_i_star"]).clip(1e-16, 1 - 1e-16))
    regime = classify_fuzzy(re, i_star, ndtri(uniform(seed, ids, STREAMS["regime_re"]).clip(1e-16, 1 - 1e-16)),
                            n_i_star)
    # near the flutter-tumble boundary: flutter and tumble episodes (docs/design.md §19)
    regime, episode = intermittent(np.log10(i_star) + BOUNDARY_WIDTH * n_i_star, regime)
    for k, e in enumerate(scene.emitters):
        if e.regime is not None:
            regime[emitter == k] = int(e.regime)
            episode[emitter == k] = 0.0
    return speed, re, i_star, regime, episode


def _scene_markov(scene):
    """The scene's Markov chain (a 6 x 6 matrix, or a built-in chain's name: "regime" or
    "paper", see lightfall.physics.markov.chains) and initial distribution (one for the whole scene)."""
    configs = {(e.markov.matrix if e.markov.matrix is not None else e.markov.table, e.markov.initial)
               for e in scene.emitters if e.markov is not None}
    if len(configs) > 1:
        raise LightfallError(f"{scene.source}: emitters give different [markov] tables; one table per scene is supported")
    if not configs:
        return None, None
    matrix, initial = configs.pop()
    return matrix, initial


def release_bounds(scene) -> tuple[np.ndarray, np.ndarray]:
    """The box (m, internal frame: lowest and highest corner) that holds every emitter's release
    region: the scene's own numbers, not its bodies', so the same at any count."""
    lo = np.min([np.subtract(e.region.center, e.region.half_extents) for e in scene.emitters], axis=0)
    hi = np.max([np.add(e.region.center, e.region.half_extents) for e in scene.emitters], axis=0)
    return lo, hi


def scene_wind_settings(scene):
    """The :class:`lightfall.shot.wind.WindSettings` of the scene's wind (None in still fluid). Unless
    the scene says otherwise, the grid is centred on the box of the release regions
    (:func:`release_bounds`) and its Eq. 18 height h0 is that box's middle height (or the wind's
    reference height, if that is higher): placed by the scene, never by the population, so a
    body meets the same wind at any ``--count-scale``. A wind volume not added to the fBm
    field replaces it: None then."""
    if scene.wind is None or (scene.wind.volume is not None and not scene.wind.volume.add_to_fbm):
        return None
    settings = scene.wind.settings(scene.seed)
    lo, hi = release_bounds(scene)
    centre = 0.5 * (lo + hi)
    changes = {}
    if settings.release_height is None:
        # Eq. 18 scales the grid's wind by ln(z/z0) / ln(h0/z0): singular as h0 -> z0, so the grid
        # holds the wind at the release height or at the reference height, whichever is higher
        changes["release_height"] = max(float(centre[2]), settings.reference_height)
    if settings.origin == (0.0, 0.0):
        nx, ny = settings.cells
        changes["origin"] = (float(centre[0] - nx * settings.cell_size / 2),
                             float(centre[1] - ny * settings.cell_size / 2))
    return scene.wind.settings(scene.seed, **changes)


def scene_wind(scene, device, synthesis=None, like=None):
    """The scene's :class:`lightfall.shot.wind.Wind` on ``device`` (None in still fluid), from
    :func:`scene_wind_settings` (and ``synthesis``, its :func:`lightfall.shot.wind.synthesize`, when
    made already); ``like``: an earlier wind it may be derived from (Wind's ``like``)."""
    settings = scene_wind_settings(scene)
    if settings is None:
        return None
    return Wind(settings, device, like=like, synthesis=synthesis)


def scene_wind_synthesis(scene):
    """The :func:`lightfall.shot.wind.synthesize` of the scene's wind (None in still fluid): host
    work only (numpy), so that it can run beside the model's build."""
    settings = scene_wind_settings(scene)
    return None if settings is None else synthesize(settings)


#: Shapes whose drawn outline is round: contact with their enclosing ellipse.
ROUND_SHAPES = ("disk", "ellipse", "leaf")


def outline_extents(emitter) -> tuple[int, tuple[float, float]]:
    """The ground-contact outline of an emitter's bodies, from the prototype that is drawn (unit
    size; a body's half sizes are these factors times its (length, chord)): its
    :class:`~lightfall.kernels.landing.Outline` kind and the half extents (f_x, f_y) along body
    x and y. Round shapes: the smallest axis-aligned centred ellipse holding every outline
    vertex (the leaf's pointed blade reaches beyond the ellipse of its own extents); others: the
    vertices' bounding box (exact for a rectangle, never inside any outline); a referenced asset:
    the unit box its scale brings to the body's size. The thickness is neglected."""
    protos = [p for p in emitter_prototypes(emitter) if not isinstance(p, AssetPrototype)]
    if not protos:
        return int(Outline.BOX), (0.5, 0.5)
    pts = np.concatenate([np.asarray(p.points, dtype=np.float64)[:, :2] for p in protos])
    if emitter.shape not in ROUND_SHAPES:
        fx, fy = np.abs(pts).max(axis=0)
        return int(Outline.BOX), (float(fx), float(fy))
    # the ellipse of aspect r holding every vertex has x half axis max sqrt(x^2 + (y / r)^2) and
    # area pi r f_x^2: the least over a fine grid of r, its half axes 1e-4 larger (rounding)
    r = np.exp(np.linspace(-2.0, 2.0, 8001))
    fx = np.sqrt((pts[:, 0][None] ** 2 + (pts[:, 1][None] / r[:, None]) ** 2).max(axis=1))
    k = int(np.argmin(r * fx * fx))
    return int(Outline.ELLIPSE), (float(fx[k]) * 1.0001, float(fx[k] * r[k]) * 1.0001)


def scene_simulator(scene, population=None, device="cpu", database=None, use_graph=None, wind_like=None, *,
                    options: LaunchOptions = LaunchOptions(), group_bodies=None):
    """A :class:`~lightfall.simulation.simulator.Simulator` of ``population`` (default: every body); its
    wind derived from ``wind_like`` where only speed and direction differ (:func:`scene_wind`).
    ``options`` (a :class:`~lightfall.simulation.types.LaunchOptions`; by default the device's choices) and
    ``group_bodies`` (:func:`~lightfall.simulation.simulator.build_model`'s; default on a GPU
    only) choose how the step runs, never what it gives: the CPU can run a GPU's way."""
    device = wp.get_device(device)
    population = population if population is not None else sample_population(scene)
    # the wind's synthesis (FFTs) on a thread of its own while the bodies and the model are built
    # (a wind derived from ``wind_like`` needs none: Wind synthesises one itself where it cannot be)
    synthesis, model = run_beside(lambda: None if wind_like is not None else scene_wind_synthesis(scene),
                                  lambda: scene_model(scene, population, device, database, group_bodies=group_bodies))
    wind = scene_wind(scene, device, synthesis, like=wind_like)
    noise = wind.orientation_noise if wind is not None else 0.0
    return Simulator(model, fps=scene.fps, substeps=scene.substeps, wind=wind, noise_amplitude=noise,
                     use_graph=use_graph, options=options, colliders=scene_colliders(scene, device),
                     wind_volume=scene_wind_volume(scene, device),
                     pile=scene_pile(scene, model, population, wind, device))


def scene_model(scene, population, device, database=None, *, group_bodies=None):
    """The :class:`~lightfall.simulation.types.Model` of ``population``'s bodies on ``device``: the paper's
    numbers (:func:`scene_bodies`), sizes and outlines, launches and the scene's Markov chain
    (``group_bodies``: :func:`~lightfall.simulation.simulator.build_model`'s)."""
    bodies = scene_bodies(scene, population)
    database = database or load_database()
    matrix, initial = _scene_markov(scene)
    params = MotionParams(ground_height=scene.ground_height)
    outlines = [outline_extents(e) for e in scene.emitters]
    factors = np.array([f for _, f in outlines] or np.zeros((0, 2)), dtype=np.float64).reshape(-1, 2)
    launched = launch_values(scene.emitters, population.emitter, population.ids, scene.seed)
    if population.source_velocity is not None:  # a moving source's velocity, with any launch
        launched = ((population.source_velocity, np.zeros((population.count, 3))) if launched is None
                    else (launched[0] + population.source_velocity, launched[1]))
    return build_model(speed=bodies.speed, chord=population.chord, regime=bodies.regime,
                       release_time=population.release_time, release_position=population.position,
                       body_id=population.ids,
                       half_size=np.column_stack([population.length, population.chord]) * factors[population.emitter],
                       outline=np.array([k for k, _ in outlines], dtype=np.int64)[population.emitter],
                       seed=scene.seed, database=database, matrix=matrix, initial=initial,
                       params=params, device=device, release_orientation=population.orientation,
                       release_velocity=None if launched is None else launched[0],
                       release_spin=None if launched is None else launched[1], jets=scene.jets,
                       episode=bodies.episode, group_bodies=group_bodies)


def scene_wind_volume(scene, device):
    """The scene's :class:`lightfall.shot.wind.WindVolume` (``[wind] volume``) on ``device``, or None."""
    v = scene.wind.volume if scene.wind is not None else None
    if v is None:
        return None
    return WindVolume.from_read(v.grids, device, interval=v.interval, scale=v.scale, offset=v.offset,
                                up_axis=v.up_axis, meters_per_unit=v.meters_per_unit)
