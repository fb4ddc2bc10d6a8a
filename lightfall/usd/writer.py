""":class:`InstancerWriter`: a scene's frames streamed into a UsdGeom.PointInstancer stage,
one file or value clips written in parallel (docs/design.md §9).

The writer builds the stage (:mod:`lightfall.usd.stage`) in a temporary file beside the output
(:mod:`lightfall.usd.files`), then authors each frame's samples (:mod:`lightfall.usd.samples`)
into it, or hands them to the clip writer processes (:mod:`lightfall.usd.clips`), and at
``close()`` moves the result into place in one rename. Its scene-level options (fps, up axis,
metres per unit, writers, frames per clip, emitters) are the scene parser's, already checked
there; what it checks is what only it sees: the output path, and every frame the simulator
hands it (shapes, finite values, increasing times), so that no bad value reaches a file.
"""

from __future__ import annotations

import os
import shutil
import weakref
from pathlib import Path
from typing import Sequence

import numpy as np
from pxr import Sdf

from lightfall.errors import LightfallError
from lightfall.scene import FRAMES_PER_CLIP
from lightfall.usd import files
from lightfall.usd.clips import ClipWriters, author_clip_set, write_manifest
from lightfall.usd.prototypes import emitter_prototypes
from lightfall.usd.samples import SampleLayer
from lightfall.usd.stage import EmitterSpec, build_stage

#: Default amount of new sample data (bytes) after which a crate layer is saved.
SAVE_EVERY_BYTES = 256 << 20


class InstancerWriter:
    """Writes frames of all bodies to USD, one PointInstancer per emitter.

    ``emitters`` are :class:`~lightfall.usd.stage.EmitterSpec` (or tuples of its fields in
    order) whose counts add up to the N bodies of each :meth:`write_frame`, in order (emitter e
    owns a contiguous range). Use as a context manager: a clean exit calls :meth:`close`, an
    exception :meth:`abort`.

    ``fps`` (frames/s), ``start_frame`` .. ``end_frame`` (time codes), ``up_axis`` ("Y" or "Z")
    and ``meters_per_unit`` (m) are the stage's; ``format`` ("usdc" or "usda", default from the
    file name). ``time_sample_constants=True`` also writes the constant attributes at every
    frame (with ``writers > 1`` they are then only time-sampled: a default beside the clips
    would hide the clips' samples). ``save_every_bytes``: new sample data (B) after which a
    crate layer is saved.

    ``writers=1`` writes one file. ``writers=W > 1`` writes the per-frame samples as value clips:
    chunks of ``frames_per_clip`` frames (each with the first frame of the next chunk too, so
    that values interpolate across the chunk boundary), written in parallel by W worker
    processes into ``<stem>.clips.<tag>/`` beside the output; the output file holds the scene, the
    constant attributes and the clip set on ``/World`` (with a manifest), and USD composes the
    samples back: a reader sees the same values at every time as from one file.

    The output path never holds a partial file: an exception inside the ``with`` block,
    :meth:`abort`, or a writer that is garbage-collected unclosed stops any worker processes and
    removes the temporaries, and an earlier output (and its clip folder) is left as it was."""

    def __init__(self, path: str | Path, *, emitters: Sequence[EmitterSpec], fps: float, start_frame: int,
                 end_frame: int, up_axis: str = "Y", meters_per_unit: float = 1.0, format: str | None = None,
                 save_every_bytes: int = SAVE_EVERY_BYTES, time_sample_constants: bool = False,
                 metadata: dict | None = None, writers: int = 1, frames_per_clip: int = FRAMES_PER_CLIP):
        self.path = Path(path)
        self.format = files.output_format(self.path, format)
        if self.path.is_dir():
            raise LightfallError(f"output: {str(self.path)!r} is a directory; a .usdc/.usda file path is required")
        specs = [e if isinstance(e, EmitterSpec) else EmitterSpec(*e) for e in emitters]
        self.fps = float(fps)
        self.start_frame = int(start_frame)
        self.end_frame = int(end_frame)
        self.up_axis = up_axis
        self.meters_per_unit = float(meters_per_unit)
        self.time_sample_constants = bool(time_sample_constants)
        self.save_every_bytes = int(save_every_bytes)
        self.writers = int(writers)
        self.frames_per_clip = int(frames_per_clip)
        self.frames_written = 0
        self._last_frame: float | None = None
        self._closed = False
        self._layer = None
        self._main_saves = 0
        self._samples: SampleLayer | None = None
        self._clips: ClipWriters | None = None

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.temp_path = tmp = files.temp_path(self.path)
        #: the clip folder (``writers > 1``): where it goes, and where it is written until close
        self.clip_dir, self.temp_clip_dir = files.clip_dirs(self.path) if self.writers > 1 else (None, None)
        self._workers_stop: list = []  # the clip writers' own finalizer, run first
        self._finalizer = weakref.finalize(self, files.cleanup, self._workers_stop, str(tmp),
                                           self.temp_clip_dir and str(self.temp_clip_dir))
        try:
            self._layer = Sdf.Layer.CreateNew(str(tmp), {"format": self.format})
            if self._layer is None:
                raise LightfallError(f"output: cannot create {str(tmp)!r}")
            # a default in this layer would hide the clips' samples of the same attribute: with
            # clips and time-sampled constants, the constants are only in the clips
            self._instancers = build_stage(
                self._layer, specs, fps=self.fps, start_frame=self.start_frame, end_frame=self.end_frame,
                up_axis=self.up_axis, meters_per_unit=self.meters_per_unit, metadata=metadata or {},
                out_dir=self.path.parent.resolve(), defaults=not (self.writers > 1 and self.time_sample_constants))
            self.count = sum(len(r.ids) for r in self._instancers)
            if self.writers > 1:
                self.temp_clip_dir.mkdir()
                self._clips = ClipWriters(self.writers, self.temp_clip_dir, self.path.stem, self._instancers,
                                          self.up_axis, self.meters_per_unit, self.fps, self.time_sample_constants,
                                          self.save_every_bytes, self.frames_per_clip, self.end_frame)
                self._workers_stop.append(self._clips.finalizer)
            else:
                self._samples = SampleLayer(self._layer, self._instancers, self.up_axis, self.meters_per_unit,
                                            self.time_sample_constants, self.save_every_bytes, str(tmp))
            if self.format == "usdc":
                self._save()
        except BaseException:
            self.abort()
            raise

    @classmethod
    def from_scene(cls, path: str | Path, scene, population, *, format: str | None = None,
                   start_frame: int | None = None, end_frame: int | None = None, **kwargs) -> "InstancerWriter":
        """A writer for every body of ``scene`` (``population`` from ``sample_population(scene)``,
        all ids in order); frames default to the scene's start_frame .. end_frame."""
        if population.count != scene.total_count or not np.array_equal(
                population.ids, np.arange(scene.total_count)):
            raise ValueError("population must hold every body of the scene, in id order")
        path = Path(path)
        if format is None and path.suffix.lower() == ".usd":
            format = scene.output.format
        scales = population.scales
        specs = []
        for k, e in enumerate(scene.emitters):
            a, b = scene.emitter_offsets[k], scene.emitter_offsets[k + 1]
            specs.append(EmitterSpec(e.name, emitter_prototypes(e), e.count, population.color[a:b],
                                     population.proto_index[a:b], scales[a:b], population.ids[a:b]))
        from lightfall import __version__

        meta = {"lightfall:version": __version__, "lightfall:scene": scene.name, "lightfall:seed": int(scene.seed),
                "lightfall:source": str(scene.source),
                # where bodies rest (m, the simulator's z up): lightfall stats measures outlines against it
                "lightfall:ground_height": float(scene.ground_height)}
        meta.update(kwargs.pop("metadata", None) or {})
        return cls(path, emitters=specs, fps=scene.fps,
                   start_frame=scene.start_frame if start_frame is None else start_frame,
                   end_frame=scene.end_frame if end_frame is None else end_frame, up_axis=scene.up_axis,
                   meters_per_unit=scene.meters_per_unit, format=format, metadata=meta, **kwargs)

    # ------------------------------------------------------------------------------------------
    # frames

    def _vec(self, v, name: str, frame) -> np.ndarray:
        a = np.asarray(v, dtype=np.float32)
        if a.shape != (self.count, 3):
            raise ValueError(f"frame {frame}: {name} has shape {a.shape}, expected ({self.count}, 3)")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"frame {frame}: {name} contains non-finite values")
        return a

    def write_frame(self, frame: int, positions, orientations, velocities, angular_velocities, released) -> None:
        """Author the samples of one frame at time code ``frame`` (start_frame .. end_frame,
        increasing) for all N bodies: positions (N, 3) m, orientations (N, 4) xyzw unit
        quaternions, velocities (N, 3) m/s and angular velocities (N, 3) rad/s, all in the
        simulator's z-up frame; released (N,) bool (False: hidden, listed in invisibleIds)."""
        if self._closed:
            raise ValueError("write_frame on a closed writer")
        t = float(frame)
        if not (self.start_frame <= t <= self.end_frame):
            raise ValueError(f"frame {frame} is outside {self.start_frame} .. {self.end_frame}")
        if self._last_frame is not None and not t > self._last_frame:
            raise ValueError(f"frame {frame} is not after the previous frame {self._last_frame:g}")
        pos = self._vec(positions, "positions", frame)
        vel = self._vec(velocities, "velocities", frame)
        ang = self._vec(angular_velocities, "angular_velocities", frame)
        q = np.ascontiguousarray(orientations, dtype=np.float32)
        if q.shape != (self.count, 4) or not np.all(np.isfinite(q)):
            raise ValueError(f"frame {frame}: orientations must be finite, shape ({self.count}, 4); got {q.shape}")
        rel = np.ascontiguousarray(released, dtype=bool)
        if rel.shape != (self.count,):
            raise ValueError(f"frame {frame}: released has shape {rel.shape}, expected ({self.count},)")
        if self._clips is not None:
            self._clips.write(t, pos, q, vel, ang, rel)
        else:
            self._samples.write(t, pos, q, vel, ang, rel)
        self._last_frame = t
        self.frames_written += 1

    def _save(self) -> None:
        if not self._layer.Save():
            raise LightfallError(f"output: could not write {str(self.temp_path)!r}")
        self._main_saves += 1

    @property
    def instancers(self):
        """The :class:`~lightfall.usd.stage.Instancer` of each emitter, in order."""
        return self._instancers

    @property
    def saves(self) -> int:
        """How many times the output layer was saved (its structure, as samples accumulated,
        and at close)."""
        return self._main_saves + (self._samples.saves if self._samples is not None else 0)

    def stats(self) -> dict:
        """Where the writing time went (s): preparing arrays, authoring samples, saving; summed
        over the worker processes with clips, plus ``wait_s``, the time the caller waited for
        them (sending frames, back-pressure and the end)."""
        if self._clips is not None:
            return self._clips.stats()
        return {"writers": 1, **self._samples.stats()} if self._samples is not None else {"writers": 1}

    @property
    def bytes_on_disk(self) -> int:
        """Size (bytes) of what was written so far: the file, plus its clip folder with clips;
        the temporary ones until close."""
        if self._closed:
            return files.bytes_on_disk(self.path, self.clip_dir)
        return files.bytes_on_disk(self.temp_path, self.temp_clip_dir)

    # ------------------------------------------------------------------------------------------
    # ending

    def close(self) -> Path:
        """Save and move the output into place; returns its path. On failure nothing is left at
        the output path (an existing file there is untouched) and the error is re-raised."""
        if self._closed:
            return self.path
        moved = False
        try:
            if self._clips is not None:
                chunks, first, last = self._clips.finish()
                write_manifest(self.temp_clip_dir, self._instancers, self.time_sample_constants)
                if chunks:
                    author_clip_set(self._layer, self.clip_dir.name, self.path.stem, chunks, first, last)
            self._save()
            self._layer = None  # release the layer (and the crate file) before the rename
            if self._samples is not None:
                self._samples.layer = None
            previous = files.previous_clip_dir(self.path)
            if self.temp_clip_dir is not None:
                os.replace(self.temp_clip_dir, self.clip_dir)  # a new name nothing reads yet
                moved = True
            os.replace(self.temp_path, self.path)  # the one step that changes the output
        except BaseException:
            if moved:
                shutil.rmtree(self.clip_dir, ignore_errors=True)
            self.abort()
            raise
        if previous is not None and previous != self.clip_dir:
            shutil.rmtree(previous, ignore_errors=True)  # the replaced output's clips
        self._closed = True
        self._finalizer.detach()
        return self.path

    def abort(self) -> None:
        """Discard everything written: worker processes stopped, the temporary file (and clip
        folder) removed, the output path untouched."""
        if self._clips is not None:
            self._clips.terminate()  # (once: a no-op after close)
        self._layer = None
        if self._samples is not None:
            self._samples.layer = None
        self._closed = True
        self._finalizer()  # stops any clip writers, removes the temporaries

    def __enter__(self) -> "InstancerWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            self.close()
        else:
            self.abort()
        return False
