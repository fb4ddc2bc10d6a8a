"""The main job: scene -> bodies -> model -> simulate -> streamed USD (``lightfall run``).

:func:`scene_bodies` turns a scene's population into the per-body numbers of the paper
(U, Re, I*, the main regime, with the emitters' overrides); :func:`scene_simulator` builds the
:class:`~lightfall.simulator.Simulator` (and its wind); :func:`run_scene` streams every frame
into a :class:`~lightfall.usd.InstancerWriter` and returns a summary with where the
time went (simulate / copy to host / USD write).
"""

from __future__ import annotations

import os
import resource
import signal
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
from scipy.special import ndtri

from lightfall.bodies import check_heavier, i_star_disk_equivalent, reynolds, terminal_speed
from lightfall.errors import LightfallError
from lightfall.markov import CHAOTIC_FLUTTER
from lightfall.phase import chaotic_flutter, classify_fuzzy
from lightfall.population import STREAMS, uniform
from lightfall.primitives import MotionParams
from lightfall.scene import FRAMES_PER_CLIP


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
    #: Markov chain (int32, 1..7): the main regime's own, or lightfall.markov.CHAOTIC_FLUTTER
    #: for a flutterer with chaotic episodes (lightfall.phase.chaotic_flutter; none where the
    #: emitter overrides the regime).
    chain: np.ndarray


def scene_bodies(scene, population) -> SceneBodies:
    """U, Re, I* and the main regime of every body (Eqs. 1-3, Fig. 3), overrides applied."""
    fluid = scene.fluid
    rho_s = population.density
    h = population.volume / population.area  # V / S
    L = population.chord
    for k in range(len(scene.emitters)):
        check_heavier(rho_s[population.emitter == k], fluid, f"{scene.source}: emitter[{k}].")
    speed = terminal_speed(h, rho_s, fluid)
    re = reynolds(speed, L, fluid)
    i_star = i_star_disk_equivalent(h, rho_s, L, fluid)
    for k, e in enumerate(scene.emitters):
        rows = population.emitter == k
        if e.re is not None:
            re[rows] = e.re
        if e.i_star is not None:
            i_star[rows] = e.i_star
    # near a line of the phase diagram the main regime is drawn (docs/design.md §3)
    seed, ids = scene.seed, population.ids
    n_re = ndtri(uniform(seed, ids, STREAMS["regime_re"]).clip(1e-16, 1 - 1e-16))
    n_i = ndtri(uniform(seed, ids, STREAMS["regime_i_star"]).clip(1e-16, 1 - 1e-16))
    regime = classify_fuzzy(re, i_star, n_re, n_i)
    chain = np.where(chaotic_flutter(regime, i_star, n_i, uniform(seed, ids, STREAMS["intermittency"])),
                     CHAOTIC_FLUTTER, regime)
    for k, e in enumerate(scene.emitters):
        if e.regime is not None:
            regime[population.emitter == k] = int(e.regime)
            chain[population.emitter == k] = int(e.regime)
    return SceneBodies(speed, re, i_star, regime.astype(np.int32), chain.astype(np.int32))


def _scene_markov(scene):
    """The scene's Markov chain (a 6 x 6 matrix, or a built-in chain's name: "regime" or
    "paper", see lightfall.markov.chains) and initial distribution (one for the whole scene)."""
    configs = {(e.markov.matrix if e.markov.matrix is not None else e.markov.table, e.markov.initial)
               for e in scene.emitters if e.markov is not None}
    if len(configs) > 1:
        raise LightfallError(f"{scene.source}: emitters give different [markov] tables; one table per scene is supported")
    if not configs:
        return None, None
    matrix, initial = configs.pop()
    return matrix, initial


def scene_wind_settings(scene, population):
    """The :class:`lightfall.wind.WindSettings` of the scene's wind (None in still fluid). Unless
    the scene says otherwise, the grid is centred on the release points and its Eq. 18 height h0
    is the mean release height (or the wind's reference height, if that is higher)."""
    if scene.wind is None:
        return None
    settings = scene.wind.settings(scene.seed)
    changes = {}
    if settings.release_height is None:
        # Eq. 18 scales the grid's wind by ln(z/z0) / ln(h0/z0): singular as h0 -> z0, so the grid
        # holds the wind at the mean release height or at the reference height, whichever is higher
        changes["release_height"] = max(float(population.position[:, 2].mean()), settings.reference_height)
    if settings.origin == (0.0, 0.0):
        nx, ny = settings.cells
        centre = population.position[:, :2].mean(axis=0)
        changes["origin"] = (float(centre[0] - nx * settings.cell_size / 2),
                             float(centre[1] - ny * settings.cell_size / 2))
    return scene.wind.settings(scene.seed, **changes)


def scene_wind(scene, population, device):
    """The scene's :class:`lightfall.wind.Wind` on ``device`` (None in still fluid), from
    :func:`scene_wind_settings`."""
    settings = scene_wind_settings(scene, population)
    if settings is None:
        return None
    from lightfall.wind import Wind

    return Wind(settings, device)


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
    from lightfall.kernels.landing import Outline
    from lightfall.usd.prototypes import AssetPrototype, emitter_prototypes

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


def scene_simulator(scene, population=None, device="cpu", database=None, use_graph=None):
    """A :class:`~lightfall.simulator.Simulator` of ``population`` (default: every body)."""
    import warp as wp

    from lightfall.database import load_database
    from lightfall.population import sample_population
    from lightfall.simulator import Simulator, build_model

    device = wp.get_device(device)
    population = population if population is not None else sample_population(scene)
    bodies = scene_bodies(scene, population)
    database = database or load_database()
    matrix, initial = _scene_markov(scene)
    params = MotionParams(ground_height=scene.ground_height)
    outlines = [outline_extents(e) for e in scene.emitters]
    factors = np.array([f for _, f in outlines] or np.zeros((0, 2)), dtype=np.float64).reshape(-1, 2)
    model = build_model(speed=bodies.speed, chord=population.chord, regime=bodies.regime, chain=bodies.chain,
                        release_time=population.release_time, release_position=population.position,
                        body_id=population.ids,
                        half_size=np.column_stack([population.length, population.chord]) * factors[population.emitter],
                        outline=np.array([k for k, _ in outlines], dtype=np.int64)[population.emitter],
                        seed=scene.seed, database=database, matrix=matrix, initial=initial,
                        params=params, device=device)
    wind = scene_wind(scene, population, device)
    noise = wind.orientation_noise if wind is not None else 0.0
    return Simulator(model, fps=scene.fps, substeps=scene.substeps, wind=wind, noise_amplitude=noise,
                     use_graph=use_graph)


def peak_host_bytes() -> int:
    """This process's peak resident memory (bytes): VmHWM of its own address space where /proc
    has it (ru_maxrss would also count a parent's footprint inherited through fork + exec)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak if sys.platform == "darwin" else peak * 1024  # bytes on macOS, KiB elsewhere


class Interrupted(Exception):
    """SIGINT or SIGTERM during a run."""


@contextmanager
def _signals_raise():
    """Turn SIGINT / SIGTERM into :class:`Interrupted` so the writer can clean up."""

    def handler(signum, frame):
        raise Interrupted(signal.Signals(signum).name)

    old = {}
    try:
        for s in (signal.SIGINT, signal.SIGTERM):
            old[s] = signal.signal(s, handler)
    except ValueError:  # not the main thread: leave signals alone
        pass
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def estimate_memory(body_count: int, writers: int = 1, frames_per_clip: int = FRAMES_PER_CLIP,
                    cuda: bool = False) -> dict:
    """Bytes a run of ``body_count`` bodies needs: on the device the State and the per-body
    Model arrays (measured from their dtypes; on a GPU, ``cuda``, also the int32 slots of the
    grouped bodies and the frame gather's scratch), on
    the host the population, one frame and the writer's per-frame arrays; with ``writers`` > 1 also the shared frame ring (W (K + 1) frames
    of about 53 B per body, lightfall.usd.clips' slot layout) and each writer process's arrays and
    unsaved samples."""
    import warp as wp

    from lightfall.types import MODEL_BODY_FIELDS, State

    probe = State.allocate(1, "cpu")
    state_bytes = sum(a.capacity for a in vars(probe).values() if isinstance(a, wp.array))
    device_per_body = state_bytes + sum(wp.types.type_size_in_bytes(t) for t in MODEL_BODY_FIELDS.values())
    device_fixed = 0
    # population (~16 float64 columns), one frame on the host (~17 float32), USD arrays (~30 float32)
    host_per_body = 16 * 8 + 17 * 4 + 30 * 4
    if cuda:
        device_per_body += 4  # the frame gather's slots of a grouped model
        # the gather's scratch: one chunk of a frame's fields
        from lightfall.simulator import Simulator

        device_fixed = min(body_count, Simulator.GATHER_CHUNK) * sum(
            getattr(probe, name).capacity for name in Simulator.FRAME_FIELDS)
        host_per_body += 8 + 8  # Model.body_order and Simulator.body_slot (int64)
    host_fixed = 0
    if writers > 1:
        from lightfall.usd import SAVE_EVERY_BYTES, frame_layout

        slot_per_body = frame_layout(max(1, body_count))[1] / max(1, body_count)  # 53 B and the alignment
        host_per_body += slot_per_body * writers * (frames_per_clip + 1) + writers * (30 * 4 + 48)
        host_fixed = writers * SAVE_EVERY_BYTES
    return {"device_bytes": device_per_body * body_count + device_fixed, "host_bytes": host_per_body * body_count + host_fixed,
            "device_bytes_per_body": device_per_body, "host_bytes_per_body": host_per_body, "host_fixed_bytes": host_fixed,
            "device_fixed_bytes": device_fixed}


def check_memory(body_count: int, device, writers: int = 1, frames_per_clip: int = FRAMES_PER_CLIP) -> None:
    """Refuse, before allocating, a run whose bodies would not fit the device or host memory,
    with the estimate and the largest count that fits."""
    est = estimate_memory(body_count, writers, frames_per_clip, cuda=device.is_cuda)
    limits = []
    try:
        avail_host = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        per = est["host_bytes_per_body"] + (0 if device.is_cuda else est["device_bytes_per_body"])
        limits.append(("host", avail_host, per, est["host_fixed_bytes"]))
    except (ValueError, OSError, AttributeError):
        pass
    if device.is_cuda:
        free_bytes = getattr(device, "free_memory", None) or device.total_memory
        limits.append((f"device {device}", free_bytes, est["device_bytes_per_body"], est["device_fixed_bytes"]))
    hint = "use --count-scale" + (", or fewer --writers / --frames-per-clip" if writers > 1 else "")
    for where, have, per_body, fixed in limits:
        need = per_body * body_count + fixed
        if need > 0.8 * have:
            fits = max(0, int((0.8 * have - fixed) / per_body))
            raise LightfallError(
                f"bodies: {body_count} bodies need about {need / 2**30:.2f} GiB of {where} memory, "
                f"{have / 2**30:.2f} GiB is free; at most about {fits} bodies fit ({hint})")


def run_scene(scene, output, *, device="cpu", format=None, progress: bool = True, database=None,
              writer_hook=None, writers: int | None = None, frames_per_clip: int | None = None,
              frame_range=None) -> dict:
    """Simulate every frame of ``scene`` and stream it to ``output`` (.usdc / .usda).

    Frame k = 0 .. frames-1 is the state at t = k / fps, written at time code start_frame + k.
    Returns the summary (bodies, frames, wall time, body-frames per second, file size and the
    split simulate / copy / write). On any failure or interruption the output path is left as
    it was and the temporary file is removed. ``writer_hook(writer, frame)`` is called after
    each frame (tests inject faults through it). ``writers`` / ``frames_per_clip`` (default:
    the scene's [output]) > 1 write value clips in parallel processes. ``frame_range``
    (a :class:`lightfall.farm.FrameRange`, a farm task): simulate from the start but write only
    its frames (and the next chunk's first) into ``output``, a chunk file with its stamp."""
    import warp as wp

    from lightfall.population import sample_population

    try:
        from lightfall.usd import InstancerWriter
    except ImportError:
        raise LightfallError("output: USD support (usd-core) is not installed; install lightfall[usd]") from None

    device = wp.get_device(device)
    writers = scene.output.writers if writers is None else writers
    frames_per_clip = scene.output.frames_per_clip if frames_per_clip is None else frames_per_clip
    first, last, chunk = scene.start_frame, scene.end_frame, {}
    if frame_range is not None:  # a farm task: one chunk file of these frames (docs/design.md §12)
        from lightfall.farm import chunk_metadata

        first, last = frame_range.first, frame_range.write_last
        chunk = {"start_frame": first, "end_frame": last, "metadata": chunk_metadata(scene, frame_range)}
    t_start = time.perf_counter()
    check_memory(scene.total_count, device, writers, frames_per_clip)
    population = sample_population(scene)
    n = scene.total_count
    t_sim = t_copy = t_write = t_skip = 0.0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=last - scene.start_frame + 1, unit="frame", desc=scene.name, dynamic_ncols=True, leave=False)
    try:
        with _signals_raise(), InstancerWriter.from_scene(output, scene, population, format=format, writers=writers,
                                                          frames_per_clip=frames_per_clip, **chunk) as writer:
            # the writer processes start while the simulator is built
            sim = scene_simulator(scene, population, device=device, database=database)
            t_setup = time.perf_counter()
            for k in range(last - scene.start_frame + 1):
                t0 = time.perf_counter()
                if k > 0:
                    sim.step()
                    wp.synchronize_device(device)
                t1 = time.perf_counter()
                if scene.start_frame + k < first:  # before the task's frames: simulated, not written
                    t_sim += t1 - t0
                    t_skip += t1 - t0
                    if bar is not None:
                        bar.update(1)
                    continue
                frame = sim.frame_to_host()  # reused (pinned) buffers: the writer copies them
                t2 = time.perf_counter()
                writer.write_frame(scene.start_frame + k, frame.position, frame.orientation, frame.velocity,
                                   frame.angular_velocity, frame.released)
                if writer_hook is not None:
                    writer_hook(writer, k)
                t3 = time.perf_counter()
                t_sim += t1 - t0
                t_copy += t2 - t1
                t_write += t3 - t2
                if bar is not None:
                    bar.update(1)
            t4 = time.perf_counter()
        t_write += time.perf_counter() - t4  # the final save and rename (and waiting for the writers)
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t_start
    frames_wall = wall - (t_setup - t_start)
    frames = last - first + 1
    return {
        "scene": scene.name, "output": str(output), "device": str(device), "bodies": n, "frames": frames,
        "wall_s": wall, "body_frames_per_s": n * frames / wall, "frames_per_s": frames / wall,
        # the frame loop alone (after set-up: population, simulator, writer processes started)
        "loop_s": frames_wall, "loop_frames_per_s": frames / frames_wall,
        "loop_body_frames_per_s": n * frames / frames_wall,
        "file_bytes": writer.bytes_on_disk, "simulate_s": t_sim, "copy_s": t_copy, "write_s": t_write,
        "setup_s": wall - t_sim - t_copy - t_write, "writers": writers, "frames_per_clip": frames_per_clip,
        "fast_forward_s": t_skip, "first_frame": first, "last_frame": last,  # (fast-forward: in simulate_s)
        "usd_write": writer.stats(), "clip_folder": str(writer.clip_dir) if writer.clip_dir is not None else None,
        "peak_host_bytes": peak_host_bytes(),
    }
