""":class:`InstancerWriter`: a scene's frames streamed into a UsdGeom.PointInstancer stage,
one file or value clips written in parallel (docs/design.md §9, §12).

The writer builds the stage (:mod:`lightfall.output.stage`) in a temporary file beside the output
(:mod:`lightfall.output.files`), then authors each frame's samples (:mod:`lightfall.output.samples`)
into it, or hands them to the clip writer processes (:mod:`lightfall.output.clips`), and at
``close()`` moves the result into place in one rename. Its scene-level options (fps, up axis,
metres per unit, writers, frames per clip, emitters) are the scene parser's, already checked
there; what it checks is what only it sees: the output path, and every frame the simulator
hands it (shapes, finite values, increasing times), so that no bad value reaches a file.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import weakref
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Sequence

import numpy as np
from pxr import Sdf

from lightfall import __version__
from lightfall.errors import LightfallError
from lightfall.output import files
from lightfall.output.clips import ClipWriters, author_clip_set, clip_folder_in_use, clip_folder_of, write_manifest
from lightfall.output.samples import FRAME_PRIMVARS, Frame, SampleLayer
from lightfall.output.stage import EmitterSpec, build_stage
from lightfall.scene.prototypes import emitter_prototypes
from lightfall.scene.schema import FRAMES_PER_CLIP
from lightfall.shot.assets import unique_temp
from lightfall.simulation.build import scene_bodies
from lightfall.streams import FIRST_FREE_STREAM, uniform

#: Default amount of new sample data (bytes) after which a crate layer is saved.
SAVE_EVERY_BYTES = 256 << 20
#: Half the shutter (frames): samples span frame - 1/4 .. frame + 1/4, a 180-degree shutter
#: centred on the frame (docs/design.md §12).
HALF_SHUTTER = 0.25
#: The population hash stream of the ``random`` primvar; user primvars take the streams after it.
PRIMVAR_STREAM = FIRST_FREE_STREAM + 32


def shutter_offsets(motion_samples: int) -> tuple[float, ...]:
    """The time offsets (frames) of a frame's ``motion_samples`` samples: (0,), (-1/4, +1/4) or
    (-1/4, 0, +1/4)."""
    if motion_samples not in (1, 2, 3):
        raise LightfallError(f"motion_samples: {motion_samples!r} is not allowed; allowed: 1, 2 or 3")
    if motion_samples == 1:
        return (0.0,)
    return tuple(np.linspace(-HALF_SHUTTER, HALF_SHUTTER, motion_samples).tolist())


def clip_stamp(stem: str, specs, metadata: dict, *options):
    """The digest (``hashlib.blake2b``, 12 hex digits) that tags a clip folder's name,
    ``<stem>.clips.<tag>``, of what the output holds: its emitters' names, counts, ids and
    constant data, the metadata and the writer's options here, each frame's time, positions and
    visibility as they are written (``update``); the same output gets the same folder, two
    different ones never share one."""
    h = hashlib.blake2b(digest_size=6)
    h.update(repr((stem, sorted((str(k), repr(v)) for k, v in metadata.items()), options)).encode())
    for e in specs:
        h.update(repr((e.name, int(e.count), e.before_release, e.frame_primvars,
                       [getattr(p, "name", "") for p in e.prototypes])).encode())
        for a in (e.ids, e.colors, e.proto_indices, e.scales, e.release_time, *e.primvars.values()):
            if a is not None:
                h.update(np.ascontiguousarray(a).tobytes())
    return h


def emitter_primvars(scene, k: int, population, regime) -> dict:
    """The constant per-instance primvars of emitter ``k`` (name -> (n,) or (n, 3) array): the
    scene's ``[output] primvars`` built-ins ``random`` (uniform in [0, 1) from (seed, body id)),
    ``regime`` (main regime 1..6), ``size`` (length L, m) and the emitter's own
    (:class:`lightfall.scene.schema.PrimvarConfig`: a uniform range or a pick from listed values, each
    from (seed, body id, its name))."""
    a, b = scene.emitter_offsets[k], scene.emitter_offsets[k + 1]
    ids = population.ids[a:b]
    out = {}
    if "random" in scene.output.primvars:
        out["random"] = uniform(scene.seed, ids, PRIMVAR_STREAM).astype(np.float32)
    if "regime" in scene.output.primvars:
        out["regime"] = np.asarray(regime[a:b], dtype=np.int32)
    if "size" in scene.output.primvars:
        out["size"] = np.asarray(population.length[a:b], dtype=np.float32)
    for name, cfg in scene.emitters[k].primvars.items():
        stream = PRIMVAR_STREAM + 1 + int.from_bytes(hashlib.blake2b(name.encode(), digest_size=3).digest(), "little")
        out[name] = cfg.draw(uniform(scene.seed, ids, stream))
    return out


class InstancerWriter:
    """Writes frames of all bodies to USD, one PointInstancer per emitter.

    ``emitters`` are :class:`~lightfall.output.stage.EmitterSpec` (or tuples of its fields in
    order) whose counts add up to the N bodies of each :meth:`write_frame`, in order (emitter e
    owns a contiguous range). Use as a context manager: a clean exit calls :meth:`close`, an
    exception :meth:`abort`.

    ``fps`` (frames/s), ``start_frame`` .. ``end_frame`` (time codes), ``up_axis`` ("Y" or "Z")
    and ``meters_per_unit`` (m) are the stage's; ``format`` ("usdc" or "usda", default from the
    file name). ``time_sample_constants=True`` also writes the constant attributes at every
    frame (with ``writers > 1`` they are then only time-sampled: a default beside the clips
    would hide the clips' samples). ``save_every_bytes``: new sample data (B) after which a
    crate layer is saved. ``prepared=True``: every frame comes prepared for the stage on the
    device (:class:`lightfall.output.device.DeviceFrames`; :meth:`write_frame`'s ``orientations_h``
    and ``extents``). ``motion_samples`` (1..3) time samples a frame at frame +
    :attr:`offsets` (:func:`shutter_offsets`: a shutter of +-1/4 frame), ``accelerations``
    written with them; ``root`` the prim the instancers are under (its first prim the
    defaultPrim) and ``kind`` the root's model kind (docs/design.md §12).

    ``writers=1`` writes one file. ``writers=W > 1`` writes the per-frame samples as value clips:
    chunks of ``frames_per_clip`` frames (each with the first frame of the next chunk too, so
    that values interpolate across the chunk boundary), written in parallel by W worker
    processes into ``<stem>.clips.<digest>/`` beside the output (:func:`clip_stamp`); the output
    file holds the scene, the constant attributes and the clip set on the root prim (with a
    manifest), and USD composes the samples back: a reader sees the same values at every time
    as from one file.

    The output path never holds a partial file: an exception inside the ``with`` block,
    :meth:`abort`, or a writer that is garbage-collected unclosed stops any worker processes and
    removes the temporaries, and an earlier output (and its clip folder) is left as it was."""

    def __init__(self, path: str | Path, *, emitters: Sequence[EmitterSpec], fps: float, start_frame: int,
                 end_frame: int, up_axis: str = "Y", meters_per_unit: float = 1.0, format: str | None = None,
                 save_every_bytes: int = SAVE_EVERY_BYTES, time_sample_constants: bool = False,
                 metadata: dict | None = None, writers: int = 1, frames_per_clip: int = FRAMES_PER_CLIP,
                 motion_samples: int = 1, accelerations: bool = False, root: str = "/World",
                 kind: str = "assembly", prepared: bool = False):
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
        #: The shutter: each frame's time samples at frame + offset (frames).
        self.offsets = shutter_offsets(motion_samples)
        self.accelerations = bool(accelerations)
        self.root = str(root)
        #: Frames come prepared for the stage on the device (write_frame's orientations_h, extents).
        self.prepared = bool(prepared)
        self.frames_written = 0
        self._last_frame: float | None = None
        self._closed = False
        self._layer = None
        self._main_saves = 0
        self._samples: SampleLayer | None = None
        self._clips: ClipWriters | None = None

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.temp_path = tmp = unique_temp(self.path)
        #: the clip folder (``writers > 1``): where it goes (named by the output's stem and a stamp
        #: of what it holds: :func:`clip_stamp`), and where it is written until close
        self.clip_dir = self.temp_clip_dir = None
        self._stamp = None
        self._stamp_pool = self._stamping = None
        if self.writers > 1:
            self._stamp = clip_stamp(self.path.stem, specs, metadata or {}, fps, start_frame, end_frame, self.offsets,
                                     self.root, up_axis, meters_per_unit, self.accelerations,
                                     self.time_sample_constants)
            self.temp_clip_dir = files.clip_dirs(self.path)[1]
            self._stamp_pool = ThreadPoolExecutor(1, thread_name_prefix="lightfall-stamp")
            weakref.finalize(self, self._stamp_pool.shutdown, wait=False)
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
                out_dir=self.path.parent.resolve(), defaults=not (self.writers > 1 and self.time_sample_constants),
                root=self.root, kind=kind, accelerations=self.accelerations)
            self._hidden = np.concatenate([np.full(len(r.ids), r.hidden_before_release) for r in self._instancers])
            self._primvars = any(r.frame_primvars for r in self._instancers)
            self.count = sum(len(r.ids) for r in self._instancers)
            if self.writers > 1:
                self.temp_clip_dir.mkdir()
                self._clips = ClipWriters(self.writers, self.temp_clip_dir, self.path.stem, self._instancers,
                                          self.up_axis, self.meters_per_unit, self.fps, self.time_sample_constants,
                                          self.save_every_bytes, self.frames_per_clip, self.end_frame,
                                          self.offsets, self.accelerations, prepared,
                                          frames=self.end_frame - self.start_frame + 1)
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
        if population.count != scene.total_count or not np.array_equal(population.ids, scene.body_ids):
            raise ValueError("population must hold every body of the scene, in id order")
        path = Path(path)
        if format is None and path.suffix.lower() == ".usd":
            format = scene.output.format
        scales = population.scales
        regime = None
        if "regime" in scene.output.primvars:

            regime = scene_bodies(scene, population).regime
        specs = []
        for k, e in enumerate(scene.emitters):
            a, b = scene.emitter_offsets[k], scene.emitter_offsets[k + 1]
            specs.append(EmitterSpec(e.name, emitter_prototypes(e), e.count, population.color[a:b],
                                     population.proto_index[a:b], scales[a:b], population.ids[a:b],
                                     primvars=emitter_primvars(scene, k, population, regime),
                                     release_time=population.release_time[a:b], before_release=e.before_release,
                                     frame_primvars=tuple(p for p in scene.output.primvars
                                                          if f"primvars:{p}" in FRAME_PRIMVARS)))

        meta = {"lightfall:version": __version__, "lightfall:scene": scene.name, "lightfall:seed": int(scene.seed),
                # the scene file by name: the output carries no path of the machine it was written on
                "lightfall:source": Path(scene.source).name if scene.source else "",
                # where bodies rest (m, the simulator's z up): lightfall stats measures outlines against it
                "lightfall:ground_height": float(scene.ground_height)}
        meta.update(kwargs.pop("metadata", None) or {})
        kwargs.setdefault("root", scene.output.root)
        kwargs.setdefault("kind", scene.output.kind)
        return cls(path, emitters=specs, fps=scene.fps,
                   start_frame=scene.start_frame if start_frame is None else start_frame,
                   end_frame=scene.end_frame if end_frame is None else end_frame, up_axis=scene.up_axis,
                   meters_per_unit=scene.meters_per_unit, format=format, metadata=meta, **kwargs)

    # ------------------------------------------------------------------------------------------
    # frames

    def _vec(self, v, name: str, frame, width: int = 3) -> np.ndarray:
        s = len(self.offsets)
        a = np.asarray(v, dtype=np.float32)
        if a.shape == (self.count, width) and s == 1:
            a = a[None]
        if a.shape != (s, self.count, width):
            raise ValueError(f"frame {frame}: {name} has shape {a.shape}, expected "
                             + (f"({self.count}, {width})" if s == 1 else f"({s}, {self.count}, {width})"))
        if not np.all(np.isfinite(a)):
            raise ValueError(f"frame {frame}: {name} contains non-finite values")
        return a

    def write_frame(self, frame: int, positions, orientations, velocities, angular_velocities, released, *,
                    accelerations=None, landed=None, motion=None, orientations_h=None, extents=None) -> None:
        """Author the samples of one frame at time code ``frame`` (start_frame .. end_frame,
        increasing) for all N bodies, all in the simulator's z-up frame: positions (N, 3) m,
        orientations (N, 4) xyzw unit quaternions, velocities (N, 3) m/s, angular velocities
        (N, 3) rad/s, accelerations (N, 3) m/s^2 (required when the writer writes them),
        released (N,) bool (False: not yet released; hidden, listed in invisibleIds, where the
        emitter hides its bodies until release, else drawn); with S > 1 motion samples each
        has a leading axis of the S samples at frame + :attr:`offsets`. ``landed`` (N,) bool and
        ``motion`` (N,) int (primitive 1..6) at the frame time feed the time-varying primvars
        (required when some are written). ``orientations_h`` ((N, 4) float16) and ``extents``
        ((E, 2, 3): lo, hi per instancer, all instances drawn), each with the sample axis too
        when S > 1, say that the arrays were prepared for the stage on the device
        (:class:`lightfall.output.device.DeviceFrames`): in its axes and units already."""
        if self._closed:
            raise ValueError("write_frame on a closed writer")
        t = float(frame)
        if not (self.start_frame <= t <= self.end_frame):
            raise ValueError(f"frame {frame} is outside {self.start_frame} .. {self.end_frame}")
        if self._last_frame is not None and not t > self._last_frame:
            raise ValueError(f"frame {frame} is not after the previous frame {self._last_frame:g}")
        s = len(self.offsets)
        pos = self._vec(positions, "positions", frame)
        vel = self._vec(velocities, "velocities", frame)
        ang = self._vec(angular_velocities, "angular_velocities", frame)
        q = self._vec(orientations, "orientations", frame, 4)
        acc = None
        if self.accelerations:
            if accelerations is None:
                raise ValueError(f"frame {frame}: accelerations are required (the writer writes them)")
            acc = self._vec(accelerations, "accelerations", frame)
        rel = np.asarray(released, dtype=bool)
        if rel.shape == (self.count,) and s == 1:
            rel = rel[None]
        if rel.shape != (s, self.count):
            raise ValueError(f"frame {frame}: released has shape {rel.shape}, expected "
                             + (f"({self.count},)" if s == 1 else f"({s}, {self.count})"))
        extra = {}
        if (orientations_h is not None) != self.prepared:
            raise ValueError(f"frame {frame}: orientations_h and extents are " + (
                "required (the writer was made for prepared frames)" if self.prepared else
                "for a writer made with prepared=True"))
        if orientations_h is not None:
            qh = np.asarray(orientations_h, dtype=np.float16)
            ext = np.asarray(extents, dtype=np.float32)
            if s == 1 and qh.ndim == 2:
                qh, ext = qh[None], ext[None]
            if qh.shape != q.shape or ext.shape != (s, len(self._instancers), 2, 3):
                raise ValueError(f"frame {frame}: orientations_h / extents have shapes {qh.shape} / {ext.shape}, "
                                 f"expected {q.shape} / {(s, len(self._instancers), 2, 3)}")
            extra.update(orientation_h=qh, extent=ext)
        if self._primvars:
            if landed is None or motion is None:
                raise ValueError(f"frame {frame}: landed and motion are required (time-varying primvars)")
            extra.update(landed=np.asarray(landed, dtype=bool).reshape(self.count),
                         motion=np.asarray(motion, dtype=np.int8).reshape(self.count))
        out = Frame(code=t, time=(t - self.start_frame) / self.fps, position=pos, orientation=q, velocity=vel,
                    angular_velocity=ang, visible=rel | ~self._hidden, acceleration=acc, **extra)
        if self._clips is not None:
            self._stamp_frame(t, pos, out.visible)
            self._clips.write(out)
        else:
            self._samples.write(out, self.offsets)
        self._last_frame = t
        self.frames_written += 1

    def _stamp_frame(self, t: float, pos: np.ndarray, visible: np.ndarray) -> None:
        """Add a frame's time, positions and visibility to the clip folder's stamp
        (:func:`clip_stamp`), hashed on a thread of its own (hashlib releases the GIL) from one
        copy of them, at most one frame behind: the stamp's bytes and order are the frames'."""
        data = bytearray(8 + pos.nbytes + visible.nbytes)
        data[:8] = np.float64(t).tobytes()
        np.copyto(np.frombuffer(data, dtype=pos.dtype, count=pos.size, offset=8).reshape(pos.shape), pos)
        np.copyto(np.frombuffer(data, dtype=visible.dtype, offset=8 + pos.nbytes).reshape(visible.shape), visible)
        self._stamp_done()
        self._stamping = self._stamp_pool.submit(self._stamp.update, data)

    def _stamp_done(self) -> None:
        """Wait for the stamp's last frame (and raise its error, if any)."""
        if self._stamping is not None:
            self._stamping.result()
            self._stamping = None

    def _save(self) -> None:
        if not self._layer.Save():
            raise LightfallError(f"output: could not write {str(self.temp_path)!r}")
        self._main_saves += 1

    @property
    def instancers(self):
        """The :class:`~lightfall.output.stage.Instancer` of each emitter, in order."""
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
        the output path (an existing file there is untouched) and the error is re-raised. The
        clip folder of the output replaced is removed unless another output beside it (a copy)
        still reads it."""
        if self._closed:
            return self.path
        moved = False
        old_same = None
        try:
            if self._clips is not None:
                self._stamp_done()
                self._stamp_pool.shutdown()
                self.clip_dir = self.path.parent / f"{self.path.stem}.clips.{self._stamp.hexdigest()}"
                chunks, first, last = self._clips.finish()
                write_manifest(self.temp_clip_dir, self._instancers, self.time_sample_constants, self.accelerations)
                if chunks:
                    author_clip_set(self._layer, self.root, self.clip_dir.name, self.path.stem, chunks, first, last)
            self._save()
            self._layer = None  # release the layer (and the crate file) before the rename
            if self._samples is not None:
                self._samples.layer = None
            previous = clip_folder_of(self.path)
            if self.temp_clip_dir is not None:
                if self.clip_dir.exists():  # the same output written before: its folder set aside
                    old_same = files.clip_dirs(self.path)[1]
                    os.replace(self.clip_dir, old_same)
                os.replace(self.temp_clip_dir, self.clip_dir)  # a name only this output reads
                moved = True
            os.replace(self.temp_path, self.path)  # the one step that changes the output
        except BaseException:
            if moved:
                shutil.rmtree(self.clip_dir, ignore_errors=True)
            if old_same is not None:
                os.replace(old_same, self.clip_dir)
            self.abort()
            raise
        if old_same is not None:
            shutil.rmtree(old_same, ignore_errors=True)
        if previous is not None and previous != self.clip_dir and not clip_folder_in_use(previous):
            shutil.rmtree(previous, ignore_errors=True)  # the replaced output's clips, read by no other
        self._closed = True
        self._finalizer.detach()
        return self.path

    def abort(self) -> None:
        """Discard everything written: worker processes stopped, the temporary file (and clip
        folder) removed, the output path untouched."""
        if self._clips is not None:
            self._clips.terminate()  # (once: a no-op after close)
        if self._stamp_pool is not None:
            self._stamp_pool.shutdown(cancel_futures=True)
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
