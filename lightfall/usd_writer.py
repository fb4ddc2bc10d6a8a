"""Streamed ``UsdGeom.PointInstancer`` output (SPEC section 9). The only module that imports pxr.

:class:`InstancerWriter` writes one PointInstancer per emitter at ``/World/<emitter>``, its
prototypes under ``/World/<emitter>/Prototypes``, and one time sample per frame of

- ``positions`` (point3f[], stage units), ``velocities`` (vector3f[], units/s), at the same times;
- ``orientations`` (quath[]) and ``orientationsf`` (quatf[], which readers prefer), unit;
- ``angularVelocities`` (vector3f[], degrees/s, in the instancer's space);
- ``invisibleIds`` (int64[]: the ids of bodies not yet released);
- ``extent`` (float3[2]): what ``UsdGeomPointInstancer.ComputeExtentAtTime`` gives: the
  union over visible instances of each prototype's box under the instance transform (over all
  instances while none is visible yet).

What does not change over time is authored once, as default values: ``ids`` (int64, the body
ids of the scene), ``protoIndices``, ``scales`` (each body's (length, chord, thickness) over
metres per unit; the built-in prototypes are unit-sized, see :mod:`lightfall.prototypes`) and
``primvars:displayColor`` (color3f[], ``vertex`` interpolation: one colour per instance, the
PointInstancer rule for per-instance primvars). ``time_sample_constants=True`` also writes
them at every frame, for readers that want every attribute sampled (with parallel writers they
are then only time-sampled: a default beside the clips would hide the clips' samples).

Axes and units. The simulator is z-up in metres (SPEC section 1). For ``up_axis="Y"`` every
point and vector (x, y, z) is written as (x, z, -y), a rotation of -90 degrees about x, and
every orientation q as c * q with c that rotation, so instances look the same as in the z-up
frame; positions, velocities and scales are divided by ``meters_per_unit``. Stage metadata:
``upAxis``, ``metersPerUnit``, ``timeCodesPerSecond`` = ``framesPerSecond`` = fps,
``startTimeCode``, ``endTimeCode``, ``defaultPrim`` = World.

Streaming and safety. The layer is created (``Sdf.Layer.CreateNew``) on a temporary file
beside the output, ``.<name>.<pid>-<random>.tmp<suffix>``; frames are authored with
``Sdf.Layer.SetTimeSample`` inside ``Sdf.ChangeBlock`` from ``Vt.*Array.FromNumpy`` arrays.
For crate (``usdc``) the layer is saved whenever about ``save_every_bytes`` of new samples
have accumulated: crate saves are incremental (only new data is appended) and saved samples
are no longer held in memory, so memory stays flat however many frames are written. Text
(``usda``) layers cannot be appended to: they are held in memory and written at ``close()``.
``close()`` saves and renames the temporary file onto the output path (``os.replace``, atomic);
an exception inside the ``with`` block, ``abort()``, or a writer that is garbage-collected
unclosed removes the temporary file, so the output path never holds a partial file and a file
already there is left untouched.

Parallel writing (``writers=W > 1``). One process writing crate reaches about 2-3 million
body-frames/s; W child processes (plain ``python -c`` children, so the caller's ``__main__``
is never re-imported) write the per-frame samples as value clips instead. The i-th frame
written belongs to chunk i // frames_per_clip, written by process chunk mod W into
``<stem>.clips.<tag>/<stem>.<chunk>.usdc``; a chunk also holds the first frame of the next one,
so a reader interpolates across the boundary exactly as in one file. Frames reach the processes
through a ring of shared-memory slots (copied once; W x (frames_per_clip + 1) slots, so that
each process can hold a whole chunk), announced over a pipe each; the caller blocks (and memory
stays bounded) only when every slot is taken. ``close()`` waits for them, writes
``manifest.usda`` (the sampled attributes, so readers need not open every clip to find them)
and authors the clip set on ``/World``: ``assetPaths``, ``primPath``, ``active`` (each chunk
from its first frame), ``times`` (identity over the frames written), ``manifestAssetPath``.
Every write has a clip folder of its own (``<tag>`` random), named only by its file, so the
output still changes in one step, the rename of the file; the folder of the output it replaced
is removed after. Any failure (a bad frame, an exception, a process that dies) or a writer
garbage-collected unclosed stops the processes and removes both temporaries, leaving an earlier
output and its clip folder as they were.
"""

from __future__ import annotations

import math
import os
import secrets
import shutil
import subprocess
import sys
import time
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
from pxr import Gf, Kind, Sdf, Usd, UsdGeom, Vt

from lightfall.errors import LightfallError
from lightfall.prototypes import AssetPrototype, ProtoMesh, emitter_prototypes
from lightfall.scene import FRAMES_PER_CLIP, MAX_WRITERS

FORMATS = ("usdc", "usda")
#: Default amount of new sample data (bytes) after which a crate layer is saved.
SAVE_EVERY_BYTES = 256 << 20

_S = math.sqrt(0.5)


@dataclass(frozen=True)
class EmitterSpec:
    """One emitter's instancer: its prototypes and its constant per-body data."""

    #: Prim name (USD identifier): the instancer is ``/World/<name>``.
    name: str
    #: Prototypes in proto-index order.
    prototypes: Sequence[ProtoMesh | AssetPrototype]
    #: Number of bodies (instances).
    count: int
    #: Per-body display colour (float32 (n, 3)), or None for none.
    colors: np.ndarray | None = field(default=None, repr=False)
    #: Per-body prototype index (int32 (n,)), or None for all 0.
    proto_indices: np.ndarray | None = field(default=None, repr=False)
    #: Per-body size (float32 (n, 3), metres): the scale of the unit-size prototype along its
    #: x, y, z; None for 1 m.
    scales: np.ndarray | None = field(default=None, repr=False)
    #: Per-body ids (int64 (n,)); None for consecutive ids after the previous emitters'.
    ids: np.ndarray | None = field(default=None, repr=False)
    #: Extra constant per-instance primvars (name -> (n,) or (n, k) array), vertex interpolation.
    primvars: dict = field(default_factory=dict, repr=False)


def _output_format(path: Path, fmt: str | None) -> str:
    suffix = path.suffix.lower()
    if suffix not in (".usd", ".usda", ".usdc"):
        raise LightfallError(f"output: {str(path)!r} does not end in .usdc, .usda or .usd")
    if fmt is None:
        return "usda" if suffix == ".usda" else "usdc"
    if fmt not in FORMATS:
        raise LightfallError(f"format: {fmt!r} is not allowed; allowed: {', '.join(FORMATS)}")
    if suffix != ".usd" and suffix[1:] != fmt:
        raise LightfallError(f"format: {fmt!r} does not match the output file {str(path)!r}; "
                             f"use a .{fmt} or .usd file name")
    return fmt


def _cleanup(stop_first: list, path: str, folder: str | None) -> None:
    """A writer's finalizer: stop its clip writer processes, then remove its temporaries."""
    for stop in stop_first:
        stop()
    _remove(path, folder)


def _previous_clip_dir(path: Path) -> Path | None:
    """The clip folder that the lightfall output now at ``path`` reads (to remove once it is
    replaced), or None: not ours, not USD, or no clips."""
    if not path.is_file():
        return None
    try:
        layer = Sdf.Layer.OpenAsAnonymous(str(path), metadataOnly=False)
        prim = layer.GetPrimAtPath("/World") if layer else None
        clips = prim.GetInfo("clips") if prim and prim.HasInfo("clips") else None
        assets = list(clips["default"]["assetPaths"]) if clips else []
    except Exception:  # noqa: BLE001 - whatever is there, it is not a folder of ours to remove
        return None
    if not assets:
        return None
    parts = Path(assets[0].path).parts  # "./<stem>.clips.<tag>/<stem>.0000.usdc"
    parts = [q for q in parts if q != "."]
    if len(parts) != 2 or not parts[0].startswith(f"{path.stem}.clips."):
        return None
    folder = path.parent / parts[0]
    return folder if folder.is_dir() else None


def _remove(path: str, folder: str | None = None) -> None:
    """Remove a temporary file (and a temporary folder), if they are there."""
    try:
        os.remove(path)
    except FileNotFoundError:
        pass
    if folder:
        shutil.rmtree(folder, ignore_errors=True)


def _z_to_y(v: np.ndarray) -> np.ndarray:
    """Points/vectors (N, 3) from z-up to Y-up: (x, y, z) -> (x, z, -y)."""
    out = np.empty_like(v)
    out[:, 0] = v[:, 0]
    out[:, 1] = v[:, 2]
    np.subtract(0, v[:, 1], out=out[:, 2])  # 0 - y: no negative zeros in the file
    return out


def _quat_z_to_y(q: np.ndarray) -> np.ndarray:
    """Orientations (N, 4) xyzw from z-up to Y-up: c * q, c = -90 degrees about x."""
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    out = np.empty_like(q)
    np.subtract(x, w, out=out[:, 0])
    np.add(y, z, out=out[:, 1])
    np.subtract(z, y, out=out[:, 2])
    np.add(w, x, out=out[:, 3])
    out *= q.dtype.type(_S)
    return out


def _unit_quats(q: np.ndarray) -> np.ndarray:
    """Normalised xyzw quaternions (same float dtype); zero ones become the identity. Rows
    already unit to float32 rounding (the simulator's) are returned as they are."""
    n2 = np.einsum("ij,ij->i", q, q)
    if len(n2) and float(np.max(np.abs(n2 - 1.0))) < 4e-7:
        return q
    bad = ~(n2 > 1e-24)
    if np.any(bad):
        q = q.copy()
        q[bad] = (0.0, 0.0, 0.0, 1.0)
        n2[bad] = 1.0
    return q * (1.0 / np.sqrt(n2))[:, None].astype(q.dtype)


def instance_extent(positions: np.ndarray, orientations: np.ndarray, scales: np.ndarray,
                    proto_indices: np.ndarray, proto_lo: np.ndarray, proto_hi: np.ndarray,
                    visible: np.ndarray | None = None, chunk: int = 1 << 16) -> np.ndarray | None:
    """The axis-aligned box [[min], [max]] (float64 (2, 3)) of every instance's prototype box
    (``proto_lo``/``proto_hi`` (P, 3)) under scale, rotation (xyzw unit quaternions) and
    translation, as ``UsdGeomPointInstancer.ComputeExtentAtTime`` computes it (here in float32
    arithmetic: equal to it within float32 rounding); only the instances where ``visible``
    (bool (N,), all if None) is true count, and None if there are none."""
    n = len(positions)
    if n == 0 or (visible is not None and not visible.any()):
        return None
    lo_all = np.full(3, np.inf)
    hi_all = np.full(3, -np.inf)
    pc = (0.5 * (proto_lo + proto_hi)).astype(np.float32)
    ph = (0.5 * (proto_hi - proto_lo)).astype(np.float32)
    centred = not np.any(pc)
    single = len(pc) == 1
    for a in range(0, n, chunk):
        b = min(n, a + chunk)
        m = None if visible is None else visible[a:b]
        if m is not None and not m.any():
            continue
        # hidden instances get a box of half-size -inf: it widens neither min nor max
        pad = None if m is None or m.all() else np.where(m, np.float32(0), np.float32(-np.inf))
        x, y, z, w = np.ascontiguousarray(orientations[a:b].T)  # contiguous rows: faster arithmetic
        s = scales[a:b]
        h = np.ascontiguousarray((np.abs(s) * (ph[0] if single else ph[proto_indices[a:b]])).T)
        c = None if centred else np.ascontiguousarray((s * (pc[0] if single else pc[proto_indices[a:b]])).T)
        thick = bool(np.any(h[2])) or c is not None  # the third column is needed
        xx, yy, zz = x * x, y * y, z * z
        xy, xz, yz = x * y, x * z, y * z
        wx, wy, wz = w * x, w * y, w * z
        rows = (
            (1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy) if thick else None),
            (2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx) if thick else None),
            (2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy) if thick else None),
        )
        p = np.ascontiguousarray(positions[a:b].T)
        for i, r in enumerate(rows):
            half = np.abs(r[0])
            half *= h[0]
            t = np.abs(r[1])
            t *= h[1]
            half += t
            if thick and np.any(h[2]):
                t = np.abs(r[2])
                t *= h[2]
                half += t
            centre = p[i]
            if c is not None:
                centre = centre + r[0] * c[0] + r[1] * c[1] + r[2] * c[2]
            if pad is not None:
                half += pad
            lo_all[i] = min(lo_all[i], float(np.min(centre - half)))
            hi_all[i] = max(hi_all[i], float(np.max(centre + half)))
    return np.stack([lo_all, hi_all])


def _primvar_type(arr: np.ndarray):
    if arr.ndim == 1:
        if np.issubdtype(arr.dtype, np.floating):
            return Sdf.ValueTypeNames.FloatArray, Vt.FloatArray, np.float32
        if arr.dtype == np.int64:
            return Sdf.ValueTypeNames.Int64Array, Vt.Int64Array, np.int64
        if np.issubdtype(arr.dtype, np.integer) or arr.dtype == np.bool_:
            return Sdf.ValueTypeNames.IntArray, Vt.IntArray, np.int32
    elif arr.ndim == 2 and np.issubdtype(arr.dtype, np.floating) and arr.shape[1] in (2, 3, 4):
        t = {2: (Sdf.ValueTypeNames.Float2Array, Vt.Vec2fArray), 3: (Sdf.ValueTypeNames.Float3Array, Vt.Vec3fArray),
             4: (Sdf.ValueTypeNames.Float4Array, Vt.Vec4fArray)}[arr.shape[1]]
        return t[0], t[1], np.float32
    raise ValueError(f"primvar arrays must be (n,) numbers or (n, 2..4) floats; got {arr.dtype} {arr.shape}")


class _Instancer:
    """Per-emitter bookkeeping of the writer (plain numpy data: it is sent to the clip writer
    processes as it is)."""

    def __init__(self, name: str, start: int, ids: np.ndarray, scales: np.ndarray,
                 proto_indices: np.ndarray, colors: np.ndarray | None):
        self.name = name
        self.start = start
        self.stop = start + len(ids)
        self.ids = ids
        self.scales = scales  # stage units
        self.proto_indices = proto_indices
        self.colors = colors
        self.proto_lo: np.ndarray | None = None
        self.proto_hi: np.ndarray | None = None

    @property
    def path(self) -> Sdf.Path:
        return Sdf.Path("/World").AppendChild(self.name)

    def attr(self, name: str) -> Sdf.Path:
        return self.path.AppendProperty(name)


#: The attributes sampled at every frame, with their USD types.
_SAMPLED = {
    "positions": Sdf.ValueTypeNames.Point3fArray,
    "velocities": Sdf.ValueTypeNames.Vector3fArray,
    "orientationsf": Sdf.ValueTypeNames.QuatfArray,
    "orientations": Sdf.ValueTypeNames.QuathArray,
    "angularVelocities": Sdf.ValueTypeNames.Vector3fArray,
    "invisibleIds": Sdf.ValueTypeNames.Int64Array,
    "extent": Sdf.ValueTypeNames.Float3Array,
}
#: The constant attributes, sampled at every frame too with ``time_sample_constants``.
_CONSTANT = {
    "ids": Sdf.ValueTypeNames.Int64Array,
    "protoIndices": Sdf.ValueTypeNames.IntArray,
    "scales": Sdf.ValueTypeNames.Float3Array,
    "primvars:displayColor": Sdf.ValueTypeNames.Color3fArray,
}


def _frame_samples(instancers: Sequence[_Instancer], up_axis: str, meters_per_unit: float, positions: np.ndarray,
                   orientations: np.ndarray, velocities: np.ndarray, angular_velocities: np.ndarray,
                   released: np.ndarray, constants: bool) -> list[list[tuple[str, object]]]:
    """The values of one frame, per instancer a list of (attribute name, Vt array), from
    checked float32 simulator arrays (z-up, metres, rad/s) and the released flags."""
    q = _unit_quats(orientations)
    pos, vel, ang = positions, velocities, angular_velocities
    if up_axis == "Y":
        pos, vel, ang, q = _z_to_y(pos), _z_to_y(vel), _z_to_y(ang), _quat_z_to_y(q)
    k = np.float32(1.0 / meters_per_unit)
    pos32 = np.ascontiguousarray(pos * k if meters_per_unit != 1.0 else pos)
    vel32 = np.ascontiguousarray(vel * k if meters_per_unit != 1.0 else vel)
    ang32 = np.ascontiguousarray(ang * np.float32(180.0 / math.pi))
    qf = np.ascontiguousarray(q)
    qh = qf.astype(np.float16)
    out = []
    for r in instancers:
        a, b = r.start, r.stop
        vis = released[a:b]
        # the visible instances' box; with none visible yet, the box of all of them
        ext = instance_extent(pos32[a:b], qf[a:b], r.scales, r.proto_indices, r.proto_lo, r.proto_hi,
                              None if vis.all() or not vis.any() else vis)
        values = [
            ("positions", Vt.Vec3fArray.FromNumpy(pos32[a:b])),
            ("velocities", Vt.Vec3fArray.FromNumpy(vel32[a:b])),
            ("orientationsf", Vt.QuatfArray.FromNumpy(qf[a:b])),
            ("orientations", Vt.QuathArray.FromNumpy(qh[a:b])),
            ("angularVelocities", Vt.Vec3fArray.FromNumpy(ang32[a:b])),
            ("invisibleIds", Vt.Int64Array.FromNumpy(np.ascontiguousarray(r.ids[~vis]))),
            ("extent", Vt.Vec3fArray.FromNumpy(ext.astype(np.float32))),
        ]
        if constants:
            values += [("ids", Vt.Int64Array.FromNumpy(r.ids)),
                       ("protoIndices", Vt.IntArray.FromNumpy(r.proto_indices)),
                       ("scales", Vt.Vec3fArray.FromNumpy(r.scales))]
            if r.colors is not None:
                values.append(("primvars:displayColor", Vt.Vec3fArray.FromNumpy(r.colors)))
        out.append(values)
    return out


def _sample_bytes(samples) -> int:
    """Bytes of a frame's sample data (what accumulates in a layer until it is saved)."""
    total = 0
    for values in samples:
        for _, v in values:
            total += len(v) * {Vt.Vec3fArray: 12, Vt.QuatfArray: 16, Vt.QuathArray: 8, Vt.Int64Array: 8,
                               Vt.IntArray: 4}.get(type(v), 16)
    return total


def _declare_sampled(layer, instancers: Sequence[_Instancer], constants: bool) -> None:
    """``over`` specs of /World/<emitter> with the sampled attributes (and the constant ones
    with ``constants``) declared, no values: the skeleton of a clip layer and of the manifest."""
    Sdf.CreatePrimInLayer(layer, "/World").specifier = Sdf.SpecifierOver
    for r in instancers:
        prim = Sdf.CreatePrimInLayer(layer, r.path)
        prim.specifier = Sdf.SpecifierOver
        names = dict(_SAMPLED)
        if constants:
            names.update(_CONSTANT)
            if r.colors is None:
                del names["primvars:displayColor"]
        for name, type_name in names.items():
            Sdf.AttributeSpec(prim, name, type_name)


class _SampleLayer:
    """A crate (or text) layer that receives the time samples of frames; a crate layer is saved
    whenever about ``save_every_bytes`` of new samples accumulated (incremental, memory flat)."""

    def __init__(self, layer, instancers, up_axis: str, meters_per_unit: float, constants: bool,
                 save_every_bytes: int, what: str):
        self.layer = layer
        self.instancers = instancers
        self.up_axis = up_axis
        self.meters_per_unit = meters_per_unit
        self.constants = constants
        self.save_every_bytes = save_every_bytes
        self.crate = layer.GetFileFormat().formatId == "usdc"
        self.what = what
        self.pending = 0
        self.saves = 0
        #: seconds spent preparing the arrays, authoring them and saving
        self.prepare_s = self.author_s = self.save_s = 0.0

    def write(self, t: float, positions, orientations, velocities, angular_velocities, released) -> None:
        t0 = time.perf_counter()
        samples = _frame_samples(self.instancers, self.up_axis, self.meters_per_unit, positions, orientations,
                                 velocities, angular_velocities, released, self.constants)
        t1 = time.perf_counter()
        layer = self.layer
        with Sdf.ChangeBlock():
            for r, values in zip(self.instancers, samples):
                for name, value in values:
                    layer.SetTimeSample(r.attr(name), t, value)
        t2 = time.perf_counter()
        self.prepare_s += t1 - t0
        self.author_s += t2 - t1
        self.pending += _sample_bytes(samples)
        if self.crate and self.pending >= self.save_every_bytes:
            self.save()

    def save(self) -> None:
        t0 = time.perf_counter()
        if not self.layer.Save():
            raise LightfallError(f"output: could not write {self.what!r}")
        self.pending = 0
        self.saves += 1
        self.save_s += time.perf_counter() - t0

    def stats(self) -> dict:
        return {"prepare_s": self.prepare_s, "author_s": self.author_s, "save_s": self.save_s, "saves": self.saves}


class InstancerWriter:
    """Writes frames of all bodies to USD, one PointInstancer per emitter.

    ``emitters`` are :class:`EmitterSpec` (or tuples of its fields in order) whose counts add up
    to the N bodies of each :meth:`write_frame`, in order (emitter e owns a contiguous range).
    Use as a context manager: a clean exit calls :meth:`close`, an exception :meth:`abort`.

    ``writers=1`` writes one file. ``writers=W > 1`` writes the per-frame samples as value clips:
    chunks of ``frames_per_clip`` frames (each with the first frame of the next chunk too, so
    that values interpolate across the chunk boundary), written in parallel by W worker
    processes into ``<stem>.clips.<tag>/`` beside the output; the output file holds the scene, the
    constant attributes and the clip set on ``/World`` (with a manifest), and USD composes the
    samples back: a reader sees the same values at every time as from one file."""

    def __init__(self, path: str | Path, *, emitters: Sequence[EmitterSpec], fps: float, start_frame: int,
                 end_frame: int, up_axis: str = "Y", meters_per_unit: float = 1.0, format: str | None = None,
                 save_every_bytes: int = SAVE_EVERY_BYTES, time_sample_constants: bool = False,
                 metadata: dict | None = None, writers: int = 1, frames_per_clip: int = FRAMES_PER_CLIP):
        self.path = Path(path)
        self.format = _output_format(self.path, format)
        if up_axis not in ("Y", "Z"):
            raise LightfallError(f"up_axis: {up_axis!r} is not allowed; allowed: Y, Z")
        if not (math.isfinite(fps) and fps > 0):
            raise LightfallError(f"fps: {fps!r} must be > 0")
        if not (math.isfinite(meters_per_unit) and meters_per_unit > 0):
            raise LightfallError(f"meters_per_unit: {meters_per_unit!r} must be > 0")
        if isinstance(writers, bool) or not isinstance(writers, int) or not 1 <= writers <= MAX_WRITERS:
            raise LightfallError(f"writers: {writers!r} is not allowed; allowed: an integer 1 .. {MAX_WRITERS}")
        if isinstance(frames_per_clip, bool) or not isinstance(frames_per_clip, int) or frames_per_clip < 1:
            raise LightfallError(f"frames_per_clip: {frames_per_clip!r} is not allowed; allowed: an integer >= 1")
        if int(end_frame) < int(start_frame):
            raise ValueError(f"end_frame {end_frame} must be >= start_frame {start_frame}")
        specs = [e if isinstance(e, EmitterSpec) else EmitterSpec(*e) for e in emitters]
        if not specs:
            raise ValueError("at least one emitter is required")
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise ValueError(f"emitter names must be unique: {names}")
        if self.path.is_dir():
            raise LightfallError(f"output: {str(self.path)!r} is a directory; a .usdc/.usda file path is required")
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
        self._samples: _SampleLayer | None = None
        self._clips: _ClipWriters | None = None

        parent = self.path.parent if str(self.path.parent) else Path(".")
        parent.mkdir(parents=True, exist_ok=True)
        tag = f"{os.getpid()}-{secrets.token_hex(4)}"
        tmp = parent / f".{self.path.name}.{tag}.tmp{self.path.suffix}"
        self.temp_path = tmp
        #: the clip folder (``writers > 1``): where it goes, and where it is written until close
        # a clip folder of its own per write (the file names it), so that the output changes
        # with one atomic rename of the file: an earlier output keeps reading its own clips
        self.clip_dir = parent / f"{self.path.stem}.clips.{secrets.token_hex(4)}" if self.writers > 1 else None
        self.temp_clip_dir = parent / f".{self.clip_dir.name}.tmp" if self.writers > 1 else None
        self._workers_stop: list = []  # the clip writers' own finalizer, run first
        self._finalizer = weakref.finalize(self, _cleanup, self._workers_stop, str(tmp),
                                           self.temp_clip_dir and str(self.temp_clip_dir))
        try:
            self._layer = Sdf.Layer.CreateNew(str(tmp), {"format": self.format})
            if self._layer is None:
                raise LightfallError(f"output: cannot create {str(tmp)!r}")
            self._build(specs, metadata or {})
            if self.writers > 1:
                self.temp_clip_dir.mkdir()
                self._clips = _ClipWriters(self.writers, self.temp_clip_dir, self.path.stem, self._instancers,
                                           self.up_axis, self.meters_per_unit, self.fps, self.time_sample_constants,
                                           self.save_every_bytes, self.frames_per_clip, self.end_frame)
                self._workers_stop.append(self._clips.finalizer)
            else:
                self._samples = _SampleLayer(self._layer, self._instancers, self.up_axis, self.meters_per_unit,
                                             self.time_sample_constants, self.save_every_bytes, str(tmp))
            if self.format == "usdc":
                self._save()
        except BaseException:
            self.abort()
            raise

    # ------------------------------------------------------------------------------------------
    # construction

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
                "lightfall:source": str(scene.source)}
        meta.update(kwargs.pop("metadata", None) or {})
        return cls(path, emitters=specs, fps=scene.fps,
                   start_frame=scene.start_frame if start_frame is None else start_frame,
                   end_frame=scene.end_frame if end_frame is None else end_frame, up_axis=scene.up_axis,
                   meters_per_unit=scene.meters_per_unit, format=format, metadata=meta, **kwargs)

    def _build(self, specs: list[EmitterSpec], metadata: dict) -> None:
        stage = Usd.Stage.Open(self._layer)
        stage.SetStartTimeCode(self.start_frame)
        stage.SetEndTimeCode(self.end_frame)
        stage.SetTimeCodesPerSecond(self.fps)
        stage.SetFramesPerSecond(self.fps)
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y if self.up_axis == "Y" else UsdGeom.Tokens.z)
        UsdGeom.SetStageMetersPerUnit(stage, self.meters_per_unit)
        world = UsdGeom.Xform.Define(stage, "/World")
        Usd.ModelAPI(world.GetPrim()).SetKind(Kind.Tokens.assembly)
        stage.SetDefaultPrim(world.GetPrim())
        self._layer.documentation = "Falling lightweight bodies written by lightfall (Xie & Miyata 2013)."
        if metadata:
            self._layer.customLayerData = {str(k): v for k, v in metadata.items()}

        self._instancers: list[_Instancer] = []
        start = 0
        out_dir = self.path.parent.resolve()
        for spec in specs:
            n = int(spec.count)
            if n < 1:
                raise ValueError(f"emitter {spec.name!r}: count must be >= 1")
            if not spec.prototypes:
                raise ValueError(f"emitter {spec.name!r}: no prototypes")
            ids = (np.arange(start, start + n, dtype=np.int64) if spec.ids is None
                   else np.ascontiguousarray(spec.ids, dtype=np.int64))
            pidx = (np.zeros(n, dtype=np.int32) if spec.proto_indices is None
                    else np.ascontiguousarray(spec.proto_indices, dtype=np.int32))
            scales = (np.ones((n, 3)) if spec.scales is None else np.asarray(spec.scales, dtype=np.float64))
            scales = np.ascontiguousarray(scales / self.meters_per_unit, dtype=np.float32)
            colors = None if spec.colors is None else np.ascontiguousarray(spec.colors, dtype=np.float32)
            for what, arr, shape in (("ids", ids, (n,)), ("proto_indices", pidx, (n,)), ("scales", scales, (n, 3)),
                                     ("colors", colors, (n, 3))):
                if arr is not None and arr.shape != shape:
                    raise ValueError(f"emitter {spec.name!r}: {what} has shape {arr.shape}, expected {shape}")
            if pidx.size and (pidx.min() < 0 or pidx.max() >= len(spec.prototypes)):
                raise ValueError(f"emitter {spec.name!r}: proto indices must be in 0 .. {len(spec.prototypes) - 1}")

            path = Sdf.Path("/World").AppendChild(spec.name)
            inst = UsdGeom.PointInstancer.Define(stage, path)
            Usd.ModelAPI(inst.GetPrim()).SetKind(Kind.Tokens.group)
            protos = UsdGeom.Scope.Define(stage, path.AppendChild("Prototypes"))
            Usd.ModelAPI(protos.GetPrim()).SetKind(Kind.Tokens.group)
            rel = inst.CreatePrototypesRel()
            proto_paths = []
            for proto in spec.prototypes:
                ppath = protos.GetPath().AppendChild(proto.name)
                if isinstance(proto, ProtoMesh):
                    self._define_mesh(stage, ppath, proto)
                else:
                    self._define_asset(stage, ppath, proto, out_dir)
                rel.AddTarget(ppath)
                proto_paths.append(ppath)

            rec = _Instancer(spec.name, start, ids, scales, pidx, colors)
            # a default in this layer would hide the clips' samples of the same attribute: with
            # clips and time-sampled constants, the constants are only in the clips
            defaults = not (self.writers > 1 and self.time_sample_constants)
            inst.CreateIdsAttr(Vt.Int64Array.FromNumpy(ids) if defaults else None)
            inst.CreateProtoIndicesAttr(Vt.IntArray.FromNumpy(pidx) if defaults else None)
            inst.CreateScalesAttr(Vt.Vec3fArray.FromNumpy(scales) if defaults else None)
            pv = UsdGeom.PrimvarsAPI(inst.GetPrim())
            if colors is not None:
                color = pv.CreatePrimvar("displayColor", Sdf.ValueTypeNames.Color3fArray, UsdGeom.Tokens.vertex)
                if defaults:
                    color.Set(Vt.Vec3fArray.FromNumpy(colors))
            for pname, parr in spec.primvars.items():
                parr = np.asarray(parr)
                if len(parr) != n:
                    raise ValueError(f"emitter {spec.name!r}: primvar {pname!r} has {len(parr)} rows, expected {n}")
                tname, vt, dt = _primvar_type(parr)
                pv.CreatePrimvar(pname, tname, UsdGeom.Tokens.vertex).Set(vt.FromNumpy(np.ascontiguousarray(parr, dt)))
            for create in (inst.CreatePositionsAttr, inst.CreateOrientationsAttr, inst.CreateOrientationsfAttr,
                           inst.CreateVelocitiesAttr, inst.CreateAngularVelocitiesAttr, inst.CreateInvisibleIdsAttr,
                           inst.CreateExtentAttr):
                create()

            # prototype boxes, as ComputeExtentAtTime sees them (untransformed bound, then the
            # prototype's own transform, which for our prims is at most a scale)
            cache = UsdGeom.BBoxCache(Usd.TimeCode.EarliestTime(),
                                      [UsdGeom.Tokens.default_, UsdGeom.Tokens.proxy, UsdGeom.Tokens.render])
            lo, hi = [], []
            for proto, ppath in zip(spec.prototypes, proto_paths):
                rng = cache.ComputeUntransformedBound(stage.GetPrimAtPath(ppath)).ComputeAlignedRange()
                if rng.IsEmpty():
                    raise LightfallError(f"emitter {spec.name!r}: prototype {ppath} has no geometry (empty bounds)")
                ps = np.asarray(proto.scale if isinstance(proto, AssetPrototype) else (1.0, 1.0, 1.0))
                a_, b_ = np.asarray(rng.GetMin()) * ps, np.asarray(rng.GetMax()) * ps
                lo.append(np.minimum(a_, b_))
                hi.append(np.maximum(a_, b_))
            rec.proto_lo, rec.proto_hi = np.array(lo), np.array(hi)
            self._instancers.append(rec)
            start += n
        self.count = start
        del stage  # the layer is authored directly from now on

    @staticmethod
    def _define_mesh(stage, path: Sdf.Path, proto: ProtoMesh) -> None:
        mesh = UsdGeom.Mesh.Define(stage, path)
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(proto.points, np.float32)))
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(proto.face_vertex_counts, np.int32)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(proto.face_vertex_indices, np.int32)))
        mesh.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(proto.extent))
        mesh.CreateDoubleSidedAttr(bool(proto.double_sided))
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        if proto.normals is not None:
            mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(proto.normals, np.float32)))
            mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
        if proto.st is not None:
            UsdGeom.PrimvarsAPI(mesh.GetPrim()).CreatePrimvar(
                "st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex).Set(
                Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(proto.st, np.float32)))

    @staticmethod
    def _define_asset(stage, path: Sdf.Path, proto: AssetPrototype, out_dir: Path) -> None:
        xf = UsdGeom.Xform.Define(stage, path)
        asset = Path(proto.asset).resolve()
        try:
            rel = os.path.relpath(asset, out_dir)
            ref = rel if rel.startswith("..") else f"./{rel}"
        except ValueError:  # another drive
            ref = str(asset)
        ref = ref.replace(os.sep, "/")
        if proto.prim:
            xf.GetPrim().GetReferences().AddReference(ref, Sdf.Path(proto.prim))
        else:
            xf.GetPrim().GetReferences().AddReference(ref)
        if tuple(proto.scale) != (1.0, 1.0, 1.0):
            xf.AddScaleOp().Set(Gf.Vec3f(*[float(s) for s in proto.scale]))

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
        """Size of what was written so far (s bytes: the file, plus its clip folder with clips;
        the temporary ones until close)."""
        main = self.path if self._closed else self.temp_path
        folder = self.clip_dir if self._closed else self.temp_clip_dir
        total = 0
        for p in [main] + (sorted(folder.iterdir()) if folder is not None and folder.is_dir() else []):
            try:
                total += p.stat().st_size
            except OSError:
                pass
        return total

    # ------------------------------------------------------------------------------------------
    # ending

    def _author_clips(self, chunks: list[tuple[int, float]], first: float, last: float) -> None:
        """The clip set on /World: one clip per chunk (index, time of its first frame), active
        from that frame on, identity time mapping over the frames written. Authored as layer
        metadata (no stage: the clip folder is not at its final place yet)."""
        folder = f"./{self.clip_dir.name}"
        clip_set = {
            "assetPaths": Sdf.AssetPathArray([Sdf.AssetPath(f"{folder}/{_clip_name(self.path.stem, c)}")
                                              for c, _ in chunks]),
            "primPath": "/World",
            "active": Vt.Vec2dArray([(t, i) for i, (_, t) in enumerate(chunks)]),
            "times": Vt.Vec2dArray([(first, first)] if last == first else [(first, first), (last, last)]),
            "manifestAssetPath": Sdf.AssetPath(f"{folder}/{MANIFEST_NAME}"),
        }
        self._layer.GetPrimAtPath("/World").SetInfo("clips", {"default": clip_set})

    def close(self) -> Path:
        """Save and move the output into place; returns its path. On failure nothing is left at
        the output path (an existing file there is untouched) and the error is re-raised."""
        if self._closed:
            return self.path
        moved = False
        try:
            if self._clips is not None:
                chunks, first, last = self._clips.finish()
                manifest = Sdf.Layer.CreateNew(str(self.temp_clip_dir / MANIFEST_NAME))
                _declare_sampled(manifest, self._instancers, self.time_sample_constants)
                if not manifest.Save():
                    raise LightfallError(f"output: could not write {str(self.temp_clip_dir / MANIFEST_NAME)!r}")
                del manifest
                if chunks:
                    self._author_clips(chunks, first, last)
            self._save()
            self._layer = None  # release the layer (and the crate file) before the rename
            if self._samples is not None:
                self._samples.layer = None
            previous = _previous_clip_dir(self.path)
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


# ----------------------------------------------------------------------------------------------
# parallel clip writers

MANIFEST_NAME = "manifest.usda"


def _clip_name(stem: str, chunk: int) -> str:
    return f"{stem}.{chunk:04d}.usdc"


class WriterProcessError(LightfallError):
    """A clip writer process failed or exited."""


def _frame_layout(n: int) -> tuple[list[tuple[int, tuple, np.dtype]], int]:
    """Byte offsets, shapes and dtypes of one frame's arrays in a ring slot, and its size (B)."""
    fields = [((n, 3), np.float32), ((n, 4), np.float32), ((n, 3), np.float32), ((n, 3), np.float32),
              ((n,), np.bool_)]
    out, offset = [], 0
    for shape, dtype in fields:
        out.append((offset, shape, np.dtype(dtype)))
        offset += int(np.prod(shape)) * np.dtype(dtype).itemsize
        offset = (offset + 63) // 64 * 64
    return out, offset


def _slot_arrays(ring: np.ndarray, slot: int, layout) -> list[np.ndarray]:
    """Views of (positions, orientations, velocities, angular velocities, released) in a slot."""
    row = ring[slot]
    return [row[o:o + int(np.prod(shape)) * dt.itemsize].view(dt).reshape(shape) for o, shape, dt in layout]


def _shared_buffer(size: int, folder: Path):
    """A file descriptor of ``size`` bytes of memory to share with child processes: an
    anonymous memfd on Linux (not bounded by /dev/shm), else an unlinked file in ``folder``."""
    if hasattr(os, "memfd_create"):
        fd = os.memfd_create("lightfall-frames")
    else:  # pragma: no cover - non-Linux POSIX
        path = folder / f".frames-{secrets.token_hex(4)}"
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
        os.unlink(path)
    os.ftruncate(fd, size)
    return fd


class _ClipWriters:
    """W worker processes that write the value clips; chunk c goes to worker c mod W.

    Frames are copied once into a ring of shared-memory slots (a memfd both sides map); a
    worker is told ("frame", t, slot) over its pipe and answers ("free", slot) once the frame is
    authored. The ring has W * (frames_per_clip + 1) slots, so every worker can hold a whole
    chunk while it writes; the caller blocks only when all slots are taken (back-pressure keeps
    memory bounded: the ring is slots x 53 B per body)."""

    def __init__(self, count: int, folder: Path, stem: str, instancers, up_axis: str, meters_per_unit: float,
                 fps: float, constants: bool, save_every_bytes: int, frames_per_clip: int, end_frame: int):
        import mmap
        from collections import deque
        from multiprocessing.connection import Connection

        if os.name != "posix":
            raise LightfallError(f"writers: {count} parallel writers need a POSIX system here; use writers = 1")
        self.folder = folder
        self.stem = stem
        self.frames_per_clip = frames_per_clip
        self.end_frame = end_frame
        self.count = sum(len(r.ids) for r in instancers)
        self._layout, self._slot_bytes = _frame_layout(self.count)
        self.slots = count * (frames_per_clip + 1)
        self._procs, self._data, self._results, self._started = [], [], [], []
        self._chunks: list[tuple[int, float]] = []  # (chunk, time of its first frame), in order
        self._open: tuple[int, int] | None = None  # (chunk, worker) of the chunk being filled
        self._written = 0
        self._first: float | None = None
        self._last: float | None = None
        self._done: dict[int, dict] = {}
        self._refs = [0] * self.slots
        self._free = deque(range(self.slots))
        self._wait_s = self._copy_s = 0.0
        self._init = {"instancers": instancers, "up_axis": up_axis, "meters_per_unit": meters_per_unit,
                      "fps": fps, "constants": constants, "save_every_bytes": save_every_bytes,
                      "count": self.count, "slots": self.slots, "slot_bytes": self._slot_bytes}
        self._fds: list[int] = []  # raw descriptors this side owns (the ring)
        self._mmap = None
        self._ring = None
        # runs once: at terminate(), or when this object is garbage-collected unclosed
        self.finalizer = weakref.finalize(self, _stop_writers, self._procs, self._data, self._results, self._fds)
        try:
            ring_fd = _shared_buffer(self.slots * self._slot_bytes, folder)
            self._fds.append(ring_fd)
            # touch every page now (set-up), not at a slot's first frame
            flags = mmap.MAP_SHARED | getattr(mmap, "MAP_POPULATE", 0)
            self._mmap = mmap.mmap(ring_fd, self.slots * self._slot_bytes, flags=flags)
            self._ring = np.frombuffer(self._mmap, dtype=np.uint8).reshape(self.slots, self._slot_bytes)
            # Plain child processes (not multiprocessing's spawn, which re-imports the caller's
            # __main__ in every child) running _clip_worker over two pipes and the shared ring.
            package_root = str(Path(__file__).resolve().parent.parent)
            code = ("import sys; sys.path.insert(0, sys.argv[1]); from lightfall.usd_writer import _clip_worker_main; "
                    "_clip_worker_main(*map(int, sys.argv[2:5]))")
            for w in range(count):
                data_r, data_w = os.pipe()
                res_r, res_w = os.pipe()
                self._data.append(Connection(data_w, readable=False))
                self._results.append(Connection(res_r, writable=False))
                try:
                    proc = subprocess.Popen(
                        [sys.executable, "-c", code, package_root, str(data_r), str(res_w), str(ring_fd)],
                        pass_fds=(data_r, res_w, ring_fd), stdin=subprocess.DEVNULL)
                finally:
                    os.close(data_r)
                    os.close(res_w)
                self._procs.append(proc)
                self._started.append(False)
        except BaseException:
            self.terminate()
            raise

    # -- messages -------------------------------------------------------------------------------

    def _take(self, w: int, msg) -> bool:
        """Handle one message of worker w; True when it says it stopped."""
        if msg[0] == "error":
            raise WriterProcessError(f"output: USD writer process {w} failed: {msg[1]}")
        if msg[0] == "free":
            self._refs[msg[1]] -= 1
            if self._refs[msg[1]] == 0:
                self._free.append(msg[1])
        elif msg[0] == "done":
            self._done[msg[1]] = msg[2]
        return msg[0] == "stopped"

    def _recv(self, w: int):
        try:
            return self._results[w].recv()
        except (EOFError, OSError):
            code = self._procs[w].poll()
            raise WriterProcessError(f"output: USD writer process {w} exited unexpectedly (exit code {code})") from None

    def _check(self) -> None:
        """Take every message waiting, without blocking."""
        for w, conn in enumerate(self._results):
            while conn.poll():
                self._take(w, self._recv(w))

    def _acquire(self) -> int:
        """A free ring slot, waiting for the workers to free one if none is."""
        from multiprocessing.connection import wait

        self._check()
        if not self._free:
            t0 = time.perf_counter()
            index = {conn: w for w, conn in enumerate(self._results)}
            while not self._free:
                for conn in wait(list(index)):
                    self._take(index[conn], self._recv(index[conn]))
            self._wait_s += time.perf_counter() - t0
        return self._free.popleft()

    def _send(self, w: int, message) -> None:
        try:
            if not self._started[w]:
                self._data[w].send(("init", self._init))
                self._started[w] = True
            self._data[w].send(message)
        except (BrokenPipeError, ConnectionResetError, EOFError):
            self._check()  # raises with the worker's own message, if it left one
            raise WriterProcessError(f"output: USD writer process {w} stopped reading") from None

    # -- frames ---------------------------------------------------------------------------------

    def write(self, t: float, pos, q, vel, ang, rel) -> None:
        """Frame number i (0-based, in the order written) opens chunk i // frames_per_clip when
        i is a multiple of it, and is then also the previous chunk's last frame (the overlap)."""
        slot = self._acquire()
        t0 = time.perf_counter()
        for view, arr in zip(_slot_arrays(self._ring, slot, self._layout), (pos, q, vel, ang, rel)):
            np.copyto(view, arr)
        self._copy_s += time.perf_counter() - t0
        opens = self._written % self.frames_per_clip == 0
        if opens and self._open is not None:
            c, w = self._open
            self._refs[slot] += 1
            self._send(w, ("frame", t, slot))  # the overlap frame
            self._send(w, ("end", c))
            self._open = None
            if t >= self.end_frame:  # the last frame: the previous clip, which holds it, stays active
                opens = False
        if opens or self._open is not None:
            if opens:
                chunk = self._written // self.frames_per_clip
                w = chunk % len(self._procs)
                self._send(w, ("begin", chunk, str(self.folder / _clip_name(self.stem, chunk))))
                self._open = (chunk, w)
                self._chunks.append((chunk, t))
            self._refs[slot] += 1
            self._send(self._open[1], ("frame", t, slot))
        if self._refs[slot] == 0:
            self._free.append(slot)
        self._written += 1
        self._first = t if self._first is None else self._first
        self._last = t

    def finish(self) -> tuple[list[tuple[int, float]], float | None, float | None]:
        """End the open chunk, wait for every worker; returns the chunks written (index, time of
        the first frame), in order, and the first and last frame times."""
        if self._open is not None:
            self._send(self._open[1], ("end", self._open[0]))
            self._open = None
        t0 = time.perf_counter()
        for w in range(len(self._procs)):
            if self._started[w]:
                self._send(w, ("stop",))
                while not self._take(w, self._recv(w)):
                    pass
        for w, proc in enumerate(self._procs):
            if not self._started[w]:
                self._data[w].close()  # an idle worker sees EOF and leaves
            proc.wait()
        self._wait_s += time.perf_counter() - t0
        missing = [c for c, _ in self._chunks if c not in self._done]
        if missing:
            raise WriterProcessError(f"output: clip chunks {missing} were not written")
        self.terminate()
        return list(self._chunks), self._first, self._last

    def stats(self) -> dict:
        out = {"writers": len(self._procs), "clips": len(self._chunks), "ring_slots": self.slots,
               "copy_s": self._copy_s, "wait_s": self._wait_s}
        for key in ("prepare_s", "author_s", "save_s", "saves"):
            out[key] = sum(d.get(key, 0) for d in self._done.values())
        return out

    def terminate(self) -> None:
        """Stop every worker (if still running) and release the pipes and the ring."""
        self._ring = None
        if self._mmap is not None:
            try:
                self._mmap.close()
            except BufferError:  # a view still alive: the mapping goes with it
                pass
            self._mmap = None
        self.finalizer()


def _stop_writers(procs: list, data: list, results: list, fds: list) -> None:
    """Stop clip writer processes and close what the parent holds of them (runs once)."""
    for proc in procs:
        if proc.poll() is None:
            proc.terminate()
    for proc in procs:
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    for conn in data + results:
        try:
            conn.close()
        except OSError:
            pass
    for fd in fds:
        try:
            os.close(fd)
        except OSError:
            pass
    fds.clear()


def _clip_worker_main(data_fd: int, results_fd: int, ring_fd: int) -> None:
    """Entry of a clip writer process: the two pipe ends and the shared ring it was given."""
    from multiprocessing.connection import Connection

    _clip_worker(Connection(data_fd, writable=False), Connection(results_fd, readable=False), ring_fd)


def _clip_worker(data, results, ring_fd: int) -> None:
    """A clip writer process: receives ``init`` once, then ``begin`` / ``frame`` / ``end`` of
    its chunks and ``stop``; answers ``free`` per frame, ``done`` per chunk, ``stopped`` at the
    end, or ``error``."""
    import mmap
    import signal
    import traceback

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and stops us
    try:
        msg = data.recv()
    except (EOFError, OSError):
        return  # never used
    try:
        init = msg[1]
        layout, slot_bytes = _frame_layout(init["count"])
        assert slot_bytes == init["slot_bytes"]
        ring = np.frombuffer(mmap.mmap(ring_fd, init["slots"] * slot_bytes), dtype=np.uint8).reshape(
            init["slots"], slot_bytes)
        writer = None
        while True:
            try:
                m = data.recv()
            except (EOFError, OSError):
                return  # the parent is gone
            if m[0] == "begin":
                chunk, path = m[1], m[2]
                layer = Sdf.Layer.CreateNew(path, {"format": "usdc"})
                if layer is None:
                    raise LightfallError(f"output: cannot create {path!r}")
                layer.timeCodesPerSecond = layer.framesPerSecond = init["fps"]
                _declare_sampled(layer, init["instancers"], init["constants"])
                writer = _SampleLayer(layer, init["instancers"], init["up_axis"], init["meters_per_unit"],
                                      init["constants"], init["save_every_bytes"], path)
            elif m[0] == "frame":
                writer.write(m[1], *_slot_arrays(ring, m[2], layout))
                results.send(("free", m[2]))
            elif m[0] == "end":
                writer.save()
                results.send(("done", m[1], writer.stats()))
                writer = None
            elif m[0] == "stop":
                results.send(("stopped",))
                return
    except BaseException as e:  # noqa: BLE001 - reported to the parent, which aborts the output
        try:
            results.send(("error", f"{type(e).__name__}: {e}\n{traceback.format_exc()}"))
        finally:
            os._exit(1)


def validation_errors(path: str | Path, include_warnings: bool = False) -> list[str]:
    """Run every registered ``pxr.UsdValidation`` validator on the stage at ``path``; return
    one line per error (and per warning when asked), empty when the stage is clean."""
    from pxr import UsdValidation

    registry = UsdValidation.ValidationRegistry()
    context = UsdValidation.ValidationContext(registry.GetOrLoadAllValidators())
    stage = Usd.Stage.Open(str(path))
    out = []
    for err in context.Validate(stage):
        if err.HasNoError():
            continue
        kind = err.GetType()
        if kind == UsdValidation.ValidationErrorType.Error or (
                include_warnings and kind == UsdValidation.ValidationErrorType.Warn):
            out.append(f"{err.GetValidator().GetMetadata().name if err.GetValidator() else '?'}: "
                       f"{err.GetErrorAsString()}")
    return out
