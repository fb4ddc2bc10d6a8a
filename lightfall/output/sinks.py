"""Frame sinks: where a run's frames go (docs/design.md §16).

A run is one pipeline, scene -> simulator -> sinks (:func:`lightfall.output.run.simulate`): the
simulator advances frame by frame, and at each frame every sink that takes it reads from the
simulator what it needs (one host copy, the writer's arrays prepared on the device, samples
across the shutter). Every output is a :class:`FrameSink`:

- :class:`UsdSink` the USD writer (:class:`lightfall.output.writer.InstancerWriter`, wrapped, not
  changed): one file, value clips written in parallel, or a farm task's chunk file (a frame
  range and its stamp);
- :class:`PathsSink` the sampled paths ``lightfall preview`` draws;
- :class:`lightfall.analysis.view.ViewSink` the live view in the browser (``lightfall view``);
- :class:`NullSink` takes every frame and keeps nothing (tests, benchmarks of the simulator
  with its per-frame copy).

A sink names the time codes it takes (``first`` .. ``last``; None: the scene's); the pipeline
simulates from the scene's first frame to the last frame any sink takes, so a sink that starts
later sees exactly the bodies of a run that writes everything (the simulation never skips).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from lightfall.output import files
from lightfall.output.detach import write_detach_layers
from lightfall.output.device import DeviceFrames
from lightfall.output.writer import InstancerWriter


class FrameSink:
    """The interface of every output of a run. The pipeline calls, in order: :meth:`begin`
    (before the simulator is built: a sink may start worker processes meanwhile),
    :meth:`attach` (the simulator is built, at the scene's first frame), :meth:`take` at every
    time code ``first`` .. ``last`` (the simulator holds that frame), then :meth:`close`; on any
    error or interruption :meth:`abort` instead of close."""

    #: First and last time codes it takes (None: the scene's start_frame / end_frame).
    first: int | None = None
    last: int | None = None
    #: Set by a sink that wants no more frames (the live view restarting or stopping): the
    #: pipeline stops after the current frame and closes the sinks.
    done: bool = False

    def begin(self, scene, population, device) -> None:
        """The scene, its bodies (:class:`lightfall.scene.population.Population`) and the device, before
        the simulator is built."""

    def attach(self, sim) -> None:
        """The :class:`~lightfall.simulation.simulator.Simulator`, built."""

    def take(self, code: int, sim) -> None:
        """The simulator holds the frame of time code ``code``: consume it."""

    def close(self) -> dict:
        """Every frame was taken: finish (for a file: save and move into place). Returns this
        sink's part of the run's summary."""
        return {}

    def abort(self) -> None:
        """The run failed or was interrupted: leave no partial output."""


class NullSink(FrameSink):
    """Takes every frame of the scene (or ``first`` .. ``last``), copies it to the host as a
    writer would (:meth:`~lightfall.simulation.simulator.Simulator.frame_to_host`) and keeps only the
    count, the time codes seen and the last frame's time (s)."""

    def __init__(self, first: int | None = None, last: int | None = None, *, copy: bool = True):
        self.first, self.last, self.copy = first, last, copy
        self.codes: list[int] = []
        self.time = None
        self.bodies = 0
        self.closed = self.aborted = False

    def begin(self, scene, population, device) -> None:
        self.bodies = int(population.count)

    def take(self, code: int, sim) -> None:
        self.codes.append(int(code))
        self.time = sim.frame_to_host().time if self.copy else sim.time

    def close(self) -> dict:
        self.closed = True
        return {"frames": len(self.codes)}

    def abort(self) -> None:
        self.aborted = True


class PathsSink(FrameSink):
    """Keeps every frame's positions (m), orientations (xyzw), primitive motion (0 once landed)
    and visibility (released) of the bodies: the paths ``lightfall preview`` draws
    (:func:`lightfall.analysis.preview.scene_paths`), ``frames`` of them from the scene's first."""

    def __init__(self, frames: int | None = None):
        self.frames = frames
        self.position, self.orientation, self.motion, self.visible = [], [], [], []

    def begin(self, scene, population, device) -> None:
        self.last = scene.start_frame + (self.frames or scene.frames) - 1

    def take(self, code: int, sim) -> None:
        f = sim.frame_arrays()
        self.position.append(f.position)
        self.orientation.append(f.orientation)
        self.motion.append(np.where(f.landed, 0, f.motion))
        self.visible.append(f.released)

    def close(self) -> dict:
        return {"frames": len(self.position)}


def _derivative(f_minus, f_mid, f_plus, h1: float, h2: float) -> np.ndarray:
    """The first derivative at the middle of three samples at t - h1, t, t + h2 (s): the
    second-order finite difference on an uneven grid."""
    return (h1 * h1 * f_plus - h2 * h2 * f_minus + (h2 * h2 - h1 * h1) * f_mid) / (h1 * h2 * (h1 + h2))


class ShutterSampler:
    """The samples of each frame across the shutter (docs/design.md §12), from the simulator:
    frame k's state, and the states a quarter and three quarters of a frame on
    (:meth:`~lightfall.simulation.simulator.Simulator.sample_ahead`), kept for the next frame's early
    samples. Accelerations are the derivative of the simulated velocities over the
    neighbouring quarter-frame samples. A body not released at a sample's time is marked so and
    has zero rates (it waits at its release pose); before t = 0 everything is as at t = 0."""

    def __init__(self, sim, offsets: tuple, accelerations: bool, release_time: np.ndarray, prep=None):
        self.sim = sim
        #: The frames' preparation for the stage on the device (lightfall.output.device.DeviceFrames).
        self.prep = prep
        self.offsets = offsets
        self.accelerations = accelerations
        self.probes = len(offsets) > 1 or accelerations
        self.release_time = np.asarray(release_time, dtype=np.float64)
        self._prev = None  # (k - 3/4, k - 1/4): the previous frame's probes

    def frame(self, k: int) -> dict:
        """write_frame's keyword arrays for frame k (the simulator's current frame)."""
        fps = self.sim.fps
        # the samples ahead first: the frame's own arrays are reused buffers that they would overwrite
        ahead = self.sim.sample_ahead([0.25, 0.75], self.prep) if self.probes else None
        current = self.sim.frame_to_host(self.prep)  # reused (pinned) buffers: the writer copies them
        prepared = {}
        # (the simulator's rates of a body not yet released are 0: it waits)
        if not self.probes:
            if current.stage:
                prepared = dict(orientations_h=current.orientation_h, extents=current.extent)
            return dict(positions=current.position, orientations=current.orientation, velocities=current.velocity,
                        angular_velocities=current.angular_velocity,
                        released=self.release_time <= current.time + 1e-9, landed=current.landed,
                        motion=current.motion, **prepared)
        if self._prev is None:  # before t = 0: everything waits where frame 0 has it
            self._prev = (current, current)
        times = [(k - 0.75) / fps, (k - 0.25) / fps, k / fps, (k + 0.25) / fps, (k + 0.75) / fps]
        seq = [*self._prev, current, *ahead]
        rel = [self.release_time <= max(t, 0.0) + 1e-9 for t in times]  # before t = 0: as at 0
        vel = [f.velocity for f in seq]
        q = 0.25 / fps
        pick = {-0.25: 1, 0.0: 2, 0.25: 3}
        rows = [pick[o] for o in self.offsets]
        out = dict(positions=np.stack([seq[i].position for i in rows]),
                   orientations=np.stack([seq[i].orientation for i in rows]),
                   velocities=np.stack([vel[i] for i in rows]),
                   angular_velocities=np.stack([seq[i].angular_velocity for i in rows]),
                   released=np.stack([rel[i] for i in rows]), landed=current.landed, motion=current.motion)
        if current.stage:
            out.update(orientations_h=np.stack([seq[i].orientation_h for i in rows]),
                       extents=np.stack([seq[i].extent for i in rows]))
        if self.accelerations:
            h = {1: (2 * q, q), 2: (q, q), 3: (q, 2 * q)}  # neighbours: seq[i - 1], seq[i + 1]
            acc = [_derivative(vel[i - 1], vel[i], vel[i + 1], *h[i]) for i in rows]
            for a, i in zip(acc, rows):
                a[~rel[i]] = 0.0  # a body waiting does not accelerate yet
            out["accelerations"] = np.stack(acc).astype(np.float32, copy=False)
        if len(self.offsets) == 1:
            out = {name: (a[0] if name not in ("landed", "motion") else a) for name, a in out.items()}
        self._prev = (ahead[0], ahead[1])
        return out


class UsdSink(FrameSink):
    """The USD writer (:class:`lightfall.output.writer.InstancerWriter`) as a sink: every frame of the
    scene into ``output`` (one file; value clips with ``writers`` > 1), or, given ``first`` ..
    ``last`` and the chunk's stamp in ``metadata``, a farm task's chunk file of those time codes
    (lightfall.output.farm). Frames are prepared for the stage on the device
    (:class:`lightfall.output.device.DeviceFrames`) and sampled across the shutter
    (:class:`ShutterSampler`, ``motion_samples`` a frame). A chunk that starts after the
    scene's first frame also takes the frame before it, unwritten, when it samples the
    shutter: its late samples are the first written frame's early ones. ``detach_layers``:
    after the output is in place, the layers that hide detached source instances
    (:func:`write_detach_layers`; a chunk writes none, ``lightfall assemble`` does).
    ``seal(output)`` runs once the output is in place (a farm chunk's stamp).
    ``hook(writer, k)`` runs after each written frame (k from 0 at the scene's first frame;
    tests inject faults through it)."""

    def __init__(self, output, *, format: str | None = None, writers: int = 1, frames_per_clip: int,
                 motion_samples: int = 1, accelerations: bool = False, first: int | None = None,
                 last: int | None = None, metadata: dict | None = None, detach_layers: bool = True, hook=None,
                 seal=None):
        self._writer_class, self._device_frames, self.files = InstancerWriter, DeviceFrames, files
        self.output = files.output_target(Path(output))
        self.format, self.writers, self.frames_per_clip = format, writers, frames_per_clip
        self.motion_samples, self.accelerations = motion_samples, accelerations
        self.write_first, self.write_last = first, last
        self.chunk = first is not None or last is not None
        self.metadata = dict(metadata or {})
        self.detach_layers, self.hook, self.seal = detach_layers, hook, seal
        self.writer = self.shutter = None
        self.written = False  # the output is in place (what fails after it did not undo it)
        self.copy_s = self.write_s = 0.0

    def begin(self, scene, population, device) -> None:
        self.scene, self.population = scene, population
        start = scene.start_frame
        self.write_first = start if self.write_first is None else self.write_first
        self.write_last = scene.end_frame if self.write_last is None else self.write_last
        self.first, self.last = self.write_first, self.write_last
        chunk = {"start_frame": self.write_first, "end_frame": self.write_last} if self.chunk else {}
        self.files.remove_stale(self.output)  # what killed runs into this output left behind
        self.writer = self._writer_class.from_scene(
            self.output, scene, population, format=self.format, writers=self.writers,
            frames_per_clip=self.frames_per_clip, motion_samples=self.motion_samples,
            accelerations=self.accelerations, prepared=True,
            metadata={"lightfall:device": str(device), **self.metadata}, **chunk)

    def attach(self, sim) -> None:
        scene = self.scene
        prep = self._device_frames(sim, self.writer.instancers, scene.up_axis, scene.meters_per_unit)
        self.shutter = ShutterSampler(sim, self.writer.offsets, self.accelerations, self.population.release_time, prep)
        if self.shutter.probes and self.write_first > scene.start_frame:
            self.first = self.write_first - 1  # the frame before: only its samples ahead are kept

    def take(self, code: int, sim) -> None:
        k = code - self.scene.start_frame
        t0 = time.perf_counter()
        samples = self.shutter.frame(k)
        t1 = time.perf_counter()
        self.copy_s += t1 - t0
        if code < self.write_first:
            return
        self.writer.write_frame(code, **samples)
        if self.hook is not None:
            self.hook(self.writer, k)
        self.write_s += time.perf_counter() - t1

    def close(self) -> dict:
        t0 = time.perf_counter()
        self.writer.close()  # the final save and rename (and waiting for the writers)
        if self.seal is not None:  # a farm chunk's stamp file: its content digest (lightfall.output.farm)
            self.seal(self.output)
        self.written = True
        self.write_s += time.perf_counter() - t0
        layers = write_detach_layers(self.scene, self.population, self.output) if self.detach_layers else []
        w = self.writer
        return {"output": str(self.output), "frames": self.write_last - self.write_first + 1,
                "first_frame": self.write_first, "last_frame": self.write_last, "copy_s": self.copy_s,
                "write_s": self.write_s, "file_bytes": w.bytes_on_disk, "usd_write": w.stats(),
                "clip_folder": str(w.clip_dir) if w.clip_dir is not None else None,
                "detach_layers": [str(p) for p in layers]}

    def abort(self) -> None:
        if self.writer is not None:
            self.writer.abort()

