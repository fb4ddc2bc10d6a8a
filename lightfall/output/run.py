"""The main job: scene -> simulator -> sinks (``lightfall run``, ``view``, ``preview``).

:func:`lightfall.simulation.build.scene_simulator` builds the simulator of a scene;
:func:`simulate` is the one pipeline of
every run, advancing it and handing each frame to the frame sinks (:mod:`lightfall.output.sinks`);
:func:`run_scene` is that pipeline into the USD writer's sink, with a summary of where the
time went (simulate / copy to host / USD write). docs/design.md §16.
"""

from __future__ import annotations

import os
import resource
import shutil
import sys
import time
from pathlib import Path

import warp as wp
from tqdm import tqdm

from lightfall.errors import LightfallError
from lightfall.output.clips import frame_layout
from lightfall.output.farm import chunk_metadata, seal_chunk
from lightfall.output.sinks import UsdSink
from lightfall.output.writer import SAVE_EVERY_BYTES
from lightfall.scene.pile import write_rest_layer
from lightfall.scene.population import sample_population
from lightfall.scene.schema import FRAMES_PER_CLIP
from lightfall.signals import Interrupted, signal_guard
from lightfall.simulation.build import scene_simulator, scene_wind_settings
from lightfall.simulation.simulator import Simulator
from lightfall.simulation.types import MODEL_BODY_FIELDS, State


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


#: Bytes of output a body-frame takes (positions, orientations, velocities, angular velocities
#: and the unreleased ids), measured by benchmarks/run_size.py (docs/performance.md): a crate
#: 60-61 B (parallel writers' clips 53-66 B), text 163-205 B; the estimate is the upper end.
OUTPUT_BYTES_PER_BODY_FRAME = {"usdc": 66, "usda": 210}
#: Bytes of a file's own structure (stage, prototypes, metadata): a few KiB, rounded up.
OUTPUT_FIXED_BYTES = 64 << 10
#: Host bytes a body-frame holds in a single writer's process until the final save (the layer's
#: samples; the same for both formats), measured 58-62 B; with parallel writers each clip is
#: saved and freed after its frames.
HELD_BYTES_PER_BODY_FRAME = 62
#: How much more a body-frame takes with 2 and 3 motion samples (and accelerations) than with
#: one, in the file and held until the save: measured 61, 144 and 213 B a body-frame
#: (docs/performance.md, writing with motion samples).
SAMPLE_BYTES_FACTOR = {1: 1.0, 2: 2.4, 3: 3.5}
#: Bytes a node of the wind's stored slices takes (3 float32), and how many copies of them the
#: host holds while the wind is built (the synthesis, and on the CPU device Warp's own array):
#: measured 2.0-2.1 on the CPU device.
WIND_NODE_BYTES = 12
WIND_HOST_COPIES = {"cpu": 2, "cuda": 1}
#: And the synthesis's transient spectrum of one slice (2 complex128 fields a fine node).
WIND_SYNTHESIS_BYTES_PER_NODE = 64
#: Host bytes of the running process before any body (Python, Warp, USD, numpy), measured ~300 MiB.
PROCESS_BYTES = 320 << 20


def wind_slice_bytes(settings) -> int:
    """Bytes of the wind's stored slices (:class:`lightfall.shot.wind.WindSettings`): time_slices x
    (oversample nx) x (oversample ny) nodes of 3 float32; 0 for no wind."""
    if settings is None:
        return 0
    nx, ny = settings.cells
    return WIND_NODE_BYTES * settings.time_slices * settings.oversample**2 * nx * ny


def estimate_memory(body_count: int, writers: int = 1, frames_per_clip: int = FRAMES_PER_CLIP,
                    cuda: bool = False, frames: int = 0, format: str = "usdc", wind=None,
                    motion_samples: int = 1) -> dict:
    """Bytes a run of ``body_count`` bodies needs: on the device the State and the per-body
    Model arrays (measured from their dtypes; on a GPU, ``cuda``, also the int32 slots of the
    grouped bodies and the frame gather's scratch), on the host the population, one frame and
    the writer's per-frame arrays; with ``writers`` > 1 also the shared frame ring (W (K + 1)
    frames of about 53 B per body and motion sample, lightfall.output.clips' slot layout) and each
    writer process's arrays and unsaved samples; with one writer the ``frames`` it holds until
    its final save (:data:`HELD_BYTES_PER_BODY_FRAME`, times :data:`SAMPLE_BYTES_FACTOR` of
    ``motion_samples``); the wind's slices (:func:`wind_slice_bytes`, ``wind`` its settings) on
    the device and, while built, on the host; and ``output_bytes``, the size of the file (and
    clips) written in ``format``. The writer's arrays prepared on the device
    (lightfall.output.device) take about 60 B a body there; with motion samples (> 1) a copy of the
    State (Simulator.sample_ahead) and the samples' host arrays are added."""
    probe = State.allocate(1, "cpu")
    state_bytes = sum(a.capacity for a in vars(probe).values() if isinstance(a, wp.array))
    device_per_body = state_bytes + sum(wp.types.type_size_in_bytes(t) for t in MODEL_BODY_FIELDS.values())
    device_per_body += 12 + 16 + 8 + 12 + 12 + 4  # the prepared frame (lightfall.output.device)
    if motion_samples > 1:
        device_per_body += state_bytes  # the copy that samples ahead
    device_fixed = 0
    # population (~16 float64 columns), one frame on the host (~17 float32), USD arrays (~30 float32)
    host_per_body = 16 * 8 + 17 * 4 + 30 * 4 + (motion_samples - 1) * 2 * 60  # + the samples kept
    if cuda:
        device_per_body += 4  # the frame gather's slots of a grouped model
        # the gather's scratch: one chunk of a frame's fields
        device_fixed = min(body_count, Simulator.GATHER_CHUNK) * sum(
            getattr(probe, name).capacity for name in Simulator.FRAME_FIELDS)
        host_per_body += 8 + 8  # Model.body_order and Simulator.body_slot (int64)
    host_fixed = 0
    if writers > 1:

        slot_per_body = frame_layout(max(1, body_count), motion_samples, motion_samples > 1)[1] / max(1, body_count)
        host_per_body += slot_per_body * writers * (frames_per_clip + 1) + writers * (30 * 4 + 48)
        host_fixed = writers * SAVE_EVERY_BYTES
    else:
        host_per_body += HELD_BYTES_PER_BODY_FRAME * SAMPLE_BYTES_FACTOR[motion_samples] * frames
    grid = wind_slice_bytes(wind)
    device_fixed += grid
    host_fixed += grid * WIND_HOST_COPIES["cuda" if cuda else "cpu"]
    if grid:
        host_fixed += WIND_SYNTHESIS_BYTES_PER_NODE * grid // (WIND_NODE_BYTES * wind.time_slices)
    # what the host holds in all: on the CPU device the device arrays too (the wind's slices are
    # already among the host's copies)
    need_per_body = host_per_body + (0 if cuda else device_per_body)
    need_fixed = host_fixed + (0 if cuda else device_fixed - grid)
    return {"device_bytes": device_per_body * body_count + device_fixed, "host_bytes": host_per_body * body_count + host_fixed,
            "device_bytes_per_body": device_per_body, "host_bytes_per_body": host_per_body, "host_fixed_bytes": host_fixed,
            "device_fixed_bytes": device_fixed, "wind_bytes": grid, "host_need_bytes_per_body": need_per_body,
            "host_need_fixed_bytes": need_fixed, "host_need_bytes": need_per_body * body_count + need_fixed,
            "output_bytes": (OUTPUT_BYTES_PER_BODY_FRAME[format] * SAMPLE_BYTES_FACTOR[motion_samples] * body_count
                             * frames + OUTPUT_FIXED_BYTES) if frames else 0}


def _gib(b: float) -> str:
    return f"{b / 2**40:.2f} TiB" if b >= 2**40 else f"{b / 2**30:.2f} GiB"


def check_memory(body_count: int, device, writers: int = 1, frames_per_clip: int = FRAMES_PER_CLIP, *,
                 frames: int = 0, format: str = "usdc", wind=None, output: Path | None = None,
                 motion_samples: int = 1, assets: int = 0) -> dict:
    """Refuse, before allocating, a run whose bodies, frames and wind grid would not fit the
    device or host memory (on a GPU, with the ``assets``' bytes, lightfall.scene.schema.Scene.asset_bytes,
    which go there too; on the host they were counted as they were read), or whose output
    would not fit the free space of ``output``'s folder, with the estimate and what fits.
    Returns the estimate."""
    est = estimate_memory(body_count, writers, frames_per_clip, cuda=device.is_cuda, frames=frames, format=format,
                          wind=wind, motion_samples=motion_samples)
    limits = []
    try:
        avail_host = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        limits.append(("host", avail_host, est["host_need_bytes_per_body"], est["host_need_fixed_bytes"]))
    except (ValueError, OSError, AttributeError):
        pass
    if device.is_cuda:
        free_bytes = getattr(device, "free_memory", None) or device.total_memory
        limits.append((f"device {device}", free_bytes, est["device_bytes_per_body"], est["device_fixed_bytes"] + assets))
    hint = "use --count-scale" + (", or fewer --writers / --frames-per-clip" if writers > 1 else "")
    if frames and writers == 1:
        hint += ", fewer frames, or --writers 2 or more (clips are saved as they fill)"
    for where, have, per_body, fixed in limits:
        need = per_body * body_count + fixed
        if need > 0.8 * have:
            if fixed > 0.8 * have:
                raise LightfallError(
                    f"wind: the grid's {est['wind_bytes'] / 2**30:.2f} GiB of slices need about {_gib(fixed)} of "
                    f"{where} memory, {_gib(have)} is free; use fewer wind.cells, wind.time_slices or wind.oversample")
            fits = max(0, int((0.8 * have - fixed) / per_body))
            what = f"{body_count} bodies" + (f" x {frames} frames" if frames else "")
            raise LightfallError(
                f"bodies: {what} need about {_gib(need)} of {where} memory, {_gib(have)} is free; at most "
                f"about {fits} bodies fit ({hint})")
    if output is not None and est["output_bytes"]:
        folder = Path(output).parent
        try:
            free = shutil.disk_usage(folder if str(folder) else ".").free
        except OSError:
            free = None
        if free is not None and est["output_bytes"] > free:
            raise LightfallError(
                f"output: {body_count} bodies x {frames} frames make about {_gib(est['output_bytes'])} of {format}, "
                f"{_gib(free)} is free in {str(folder) or '.'!r}; use fewer frames, --count-scale or another disk")
    return est


def simulate(scene, sinks, *, device="cpu", population=None, database=None, progress: bool = False,
             wind_like=None) -> dict:
    """The pipeline of every run: scene -> simulator -> ``sinks`` (docs/design.md §16).

    Samples the bodies (``population``, default every body of the scene), lets each
    :class:`~lightfall.output.sinks.FrameSink` begin, builds the simulator, and advances it from the
    scene's first frame to the last time code any sink takes, handing each frame to the sinks
    that take it; then closes them (with the signal guard held: a signal while an output is
    moved into place does not interrupt it). Any error or signal aborts every sink begun. Stops
    early after a frame at which a sink is ``done``. Returns where the time went: ``setup_s``
    (bodies, sinks begun, simulator built), ``simulate_s`` (steps), ``fast_forward_s`` (steps
    before any sink's first frame, in simulate_s), ``sinks_s`` (take and close), ``loop_s``
    (from the first frame to the sinks closed), ``steps`` and each sink's own summary
    (``sinks``). ``wind_like``: a wind of an earlier run the new one may be derived from
    (:func:`scene_wind`; the live view's wind controls)."""
    device = wp.get_device(device)
    t_start = time.perf_counter()
    population = population if population is not None else sample_population(scene)
    start = scene.start_frame
    t_sim = t_skip = t_sinks = 0.0
    steps = 0
    begun = []
    bar = None
    try:
        with signal_guard as guard:
            for s in sinks:
                begun.append(s)
                s.begin(scene, population, device)  # (a writer's processes start while the simulator is built)
            sim = scene_simulator(scene, population, device=device, database=database, wind_like=wind_like)
            for s in sinks:
                s.attach(sim)
            spans = [(start if s.first is None else s.first, scene.end_frame if s.last is None else s.last)
                     for s in sinks]
            first = min(a for a, _ in spans)
            end = max(b for _, b in spans)
            if progress:
                bar = tqdm(total=end - start + 1, unit="frame", desc=scene.name, dynamic_ncols=True, leave=False)
            t_setup = time.perf_counter()
            for code in range(start, end + 1):
                guard.check()
                t0 = time.perf_counter()
                if code > start:
                    sim.step()
                    wp.synchronize_device(device)
                    steps += 1
                t1 = time.perf_counter()
                t_sim += t1 - t0
                if code < first:
                    t_skip += t1 - t0
                for s, (a, b) in zip(sinks, spans):
                    if a <= code <= b:
                        s.take(code, sim)
                t_sinks += time.perf_counter() - t1
                if bar is not None:
                    bar.update(1)
                if any(s.done for s in sinks):
                    break
            guard.check()
            t0 = time.perf_counter()
            with guard.committing():
                summaries = [s.close() for s in sinks]
            t_sinks += time.perf_counter() - t0
    except BaseException:
        for s in begun:
            s.abort()
        raise
    finally:
        if bar is not None:
            bar.close()
    t_end = time.perf_counter()
    return {"bodies": int(population.count), "steps": steps, "setup_s": t_setup - t_start, "simulate_s": t_sim,
            "fast_forward_s": t_skip, "sinks_s": t_sinks, "loop_s": t_end - t_setup, "wall_s": t_end - t_start,
            "sinks": summaries}


def run_scene(scene, output, *, device="cpu", format=None, progress: bool = True, database=None,
              writer_hook=None, writers: int | None = None, frames_per_clip: int | None = None,
              motion_samples: int | None = None, frame_range=None) -> dict:
    """Simulate every frame of ``scene`` and stream it to ``output`` (.usdc / .usda): the
    pipeline :func:`simulate` into one :class:`~lightfall.output.sinks.UsdSink`.

    Frame k = 0 .. frames-1 is the state at t = k / fps, written at time code start_frame + k.
    Returns the summary (bodies, frames, wall time, body-frames per second, file size and the
    split simulate / copy / write). On any failure or interruption the output path is left as
    it was and the temporary file is removed. ``writer_hook(writer, frame)`` is called after
    each frame (tests inject faults through it). ``writers`` / ``frames_per_clip`` (default:
    the scene's [output]) > 1 write value clips in parallel processes; ``motion_samples`` (default
    the scene's) time samples per frame across the shutter (:class:`~lightfall.output.sinks.ShutterSampler`).
    ``frame_range`` (a :class:`lightfall.output.farm.FrameRange`, a farm task): write only its frames
    (and the next chunk's first) into ``output``, a chunk file with its stamp."""
    device = wp.get_device(device)
    t_start = time.perf_counter()
    writers = scene.output.writers if writers is None else writers
    frames_per_clip = scene.output.frames_per_clip if frames_per_clip is None else frames_per_clip
    motion_samples = scene.output.motion_samples if motion_samples is None else motion_samples
    accelerations = scene.output.accelerations
    accelerations = motion_samples > 1 if accelerations is None else accelerations
    chunk = {}
    if frame_range is not None:  # a farm task: one chunk file of these frames (docs/design.md §14)
        chunk = dict(first=frame_range.first, last=frame_range.write_last, metadata=chunk_metadata(scene, frame_range),
                     detach_layers=False)  # lightfall assemble writes the layers of the whole shot
        chunk["seal"] = lambda path: seal_chunk(path, scene, frame_range)
    sink = UsdSink(output, format=format, writers=writers, frames_per_clip=frames_per_clip,
                   motion_samples=motion_samples, accelerations=accelerations, hook=writer_hook, **chunk)
    output, files = sink.output, sink.files
    check_memory(scene.total_count, device, writers, frames_per_clip, frames=scene.frames,
                 format=files.output_format(output, format or (scene.output.format if output.suffix.lower() == ".usd"
                                                               else None)),
                 wind=scene_wind_settings(scene), output=output, motion_samples=motion_samples,
                 assets=scene.asset_bytes)
    try:
        run = simulate(scene, [sink], device=device, database=database, progress=progress)
        # the settled pile as set dressing (lightfall.scene.pile)
        rest_layer = write_rest_layer(output) if scene.pile.write_rest and frame_range is None else None
    except Exception as e:
        if signal_guard.raised and not signal_guard.committed:
            # the signal's exception turned into another one on its way (a library's wrapper)
            raise Interrupted(signal_guard.signum) from None
        text = files.failure_text(e)
        if text is None or isinstance(e, OSError):  # an OSError is the caller's to report
            raise
        if sink.written:  # the output is in place: only what follows it failed
            raise LightfallError(f"output: {str(output)!r} was written, but its detach layers were not ({text})") from None
        raise LightfallError(f"output: writing {str(output)!r} failed ({text}); nothing was written there") from None
    usd = run["sinks"][0]
    n, frames = run["bodies"], usd["frames"]
    wall = time.perf_counter() - t_start
    loop = run["loop_s"]
    return {
        "scene": scene.name, "output": usd["output"], "device": str(device), "bodies": n, "frames": frames,
        "wall_s": wall, "body_frames_per_s": n * frames / wall, "frames_per_s": frames / wall,
        # the frame loop alone (after set-up: population, simulator, writer processes started)
        "loop_s": loop, "loop_frames_per_s": frames / loop, "loop_body_frames_per_s": n * frames / loop,
        "file_bytes": usd["file_bytes"], "simulate_s": run["simulate_s"], "copy_s": usd["copy_s"],
        "write_s": usd["write_s"], "setup_s": wall - run["simulate_s"] - usd["copy_s"] - usd["write_s"],
        "writers": writers, "frames_per_clip": frames_per_clip, "motion_samples": motion_samples,
        "accelerations": accelerations, "fast_forward_s": run["fast_forward_s"],  # (fast-forward: in simulate_s)
        "first_frame": usd["first_frame"], "last_frame": usd["last_frame"], "usd_write": usd["usd_write"],
        "clip_folder": usd["clip_folder"], "peak_host_bytes": peak_host_bytes(), "detach_layers": usd["detach_layers"],
        "rest_layer": str(rest_layer) if rest_layer is not None else None,
    }

