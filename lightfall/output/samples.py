"""The time samples of each frame, and the layer that receives them (docs/design.md §9, §12).

Each frame has the samples of its shutter (``motion_samples`` = S time codes
frame + offset, offsets in frames: (0,), (-1/4, +1/4) or (-1/4, 0, +1/4)), each of

- ``positions`` (point3f[], stage units), ``velocities`` (vector3f[], units/s) and, when
  written, ``accelerations`` (vector3f[], units/s^2), at the same times;
- ``orientations`` (quath[], unit): the one orientation attribute, the schema's original that
  every client reads (Blender reads it alone; ``orientationsf`` is not written: two attributes
  could disagree, and pxr would prefer the one Blender never sees; docs/design.md §9);
- ``angularVelocities`` (vector3f[], degrees/s, in the instancer's space);
- ``invisibleIds`` (int64[]: the ids of bodies hidden at that time);
- ``extent`` (float3[2]): what ``UsdGeomPointInstancer.ComputeExtentAtTime`` gives: the union
  over visible instances of each prototype's box under the instance transform, the empty box
  ((FLT_MAX,) * 3, (-FLT_MAX,) * 3) when none is visible.

The time-varying per-instance primvars (``primvars:age``, ``primvars:landed``,
``primvars:primitive``) are sampled once a frame, at the frame's time code.

``constants=True`` (``time_sample_constants``) also samples ``ids``, ``protoIndices``,
``scales`` and ``primvars:displayColor`` at every frame, for readers that want every attribute
sampled.

A value that repeats an earlier one (every array of a frame where no body moves, an
unchanged ``invisibleIds``) is stored once: crate deduplicates identical values, so such a
sample costs its time-sample entry only.

Frames are authored with ``Sdf.Layer.SetTimeSample`` inside ``Sdf.ChangeBlock`` from Vt
arrays made in one memory copy each (:func:`lightfall.output.stage.vt_array`). A crate (``usdc``)
layer is saved whenever about ``save_every_bytes`` of new samples have accumulated: crate saves are incremental (only new data
is appended) and saved samples are no longer held in memory, so memory stays flat however many
frames are written. Text (``usda``) layers cannot be appended to: they are held in memory and
written when the output is closed.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from pxr import Sdf, Vt

from lightfall.errors import LightfallError
from lightfall.output.stage import Instancer, vt_array
from lightfall.shot.axes import frame_to_stage, vector_to_stage
from lightfall.shot.extent import instance_extent

#: The attributes sampled at every time sample, with their USD types.
SAMPLED = {
    "positions": Sdf.ValueTypeNames.Point3fArray,
    "velocities": Sdf.ValueTypeNames.Vector3fArray,
    "orientations": Sdf.ValueTypeNames.QuathArray,
    "angularVelocities": Sdf.ValueTypeNames.Vector3fArray,
    "invisibleIds": Sdf.ValueTypeNames.Int64Array,
    "extent": Sdf.ValueTypeNames.Float3Array,
}
#: Sampled with the motion when accelerations are written.
ACCELERATIONS = {"accelerations": Sdf.ValueTypeNames.Vector3fArray}
#: The time-varying built-in primvars (sampled once a frame), with their USD types.
FRAME_PRIMVARS = {
    "primvars:age": Sdf.ValueTypeNames.FloatArray,
    "primvars:landed": Sdf.ValueTypeNames.IntArray,
    "primvars:primitive": Sdf.ValueTypeNames.IntArray,
}
#: The constant attributes, sampled at every frame too with ``constants``.
CONSTANT = {
    "ids": Sdf.ValueTypeNames.Int64Array,
    "protoIndices": Sdf.ValueTypeNames.IntArray,
    "scales": Sdf.ValueTypeNames.Float3Array,
    "primvars:displayColor": Sdf.ValueTypeNames.Color3fArray,
}
#: The extent of no visible instance, as ``ComputeExtentAtTime`` gives it (an empty GfRange3f).
EMPTY_EXTENT = np.array([[np.finfo(np.float32).max] * 3, [-np.finfo(np.float32).max] * 3], dtype=np.float32)
#: Bytes per element of the Vt arrays of a frame (what accumulates in a layer until it is saved).
_ELEMENT_BYTES = {Vt.Vec3fArray: 12, Vt.QuatfArray: 16, Vt.QuathArray: 8, Vt.Int64Array: 8, Vt.IntArray: 4,
                  Vt.FloatArray: 4}


@dataclass
class Frame:
    """One frame as the writer authors it: S time samples (the shutter's) of every body, in the
    simulator's frame (z up, SI units), checked (finite, shaped)."""

    #: The frame's time code.
    code: float
    #: The frame's time (s since the scene's start): what ``age`` counts from.
    time: float
    #: (S, N, 3) float32, m.
    position: np.ndarray
    #: (S, N, 4) float32, xyzw unit quaternions.
    orientation: np.ndarray
    #: (S, N, 3) float32, m/s.
    velocity: np.ndarray
    #: (S, N, 3) float32, rad/s.
    angular_velocity: np.ndarray
    #: (S, N) bool: drawn at that sample (not in invisibleIds).
    visible: np.ndarray
    #: (S, N, 3) float32, m/s^2, or None when not written.
    acceleration: np.ndarray | None = None
    #: (N,) bool at the frame time, or None when no time-varying primvar is written.
    landed: np.ndarray | None = None
    #: (N,) int8, the current primitive motion 1..6 (with ``landed``).
    motion: np.ndarray | None = None
    #: With these (prepared on the device, lightfall.output.device), the arrays above are already
    #: in the stage's axes and units (orientations unit, angular velocities in degrees/s):
    #: (S, N, 4) float16 orientations and (S, E, 2, 3) float32 extents of each instancer with
    #: all its instances drawn.
    orientation_h: np.ndarray | None = None
    extent: np.ndarray | None = None


def frame_samples(instancers: Sequence[Instancer], up_axis: str, meters_per_unit: float, positions: np.ndarray,
                  orientations: np.ndarray, velocities: np.ndarray, angular_velocities: np.ndarray,
                  visible: np.ndarray, constants: bool, accelerations: np.ndarray | None = None,
                  orientations_h: np.ndarray | None = None,
                  extents: np.ndarray | None = None) -> list[list[tuple[str, object]]]:
    """The values of one time sample, per instancer a list of (attribute name, Vt array), from
    checked float32 simulator arrays (z-up, metres, rad/s, m/s^2) and the visible flags; with
    ``orientations_h`` and ``extents`` (prepared on the device) the arrays are the stage's
    already and each instancer's extent with all its instances drawn is given."""
    if orientations_h is None:
        pos32, qf, vel32, ang32 = frame_to_stage(positions, orientations, velocities, angular_velocities, up_axis,
                                                 meters_per_unit)
        acc32 = None if accelerations is None else vector_to_stage(accelerations, up_axis, meters_per_unit)
        qh = qf.astype(np.float16)
    else:
        pos32, qf, vel32, ang32, acc32, qh = (positions, orientations, velocities, angular_velocities,
                                              accelerations, orientations_h)
    out = []
    for e, r in enumerate(instancers):
        a, b = r.start, r.stop
        vis = visible[a:b]
        if extents is not None and vis.all():
            ext = extents[e].astype(np.float64)
        else:
            # turned by the orientation written (half precision), as ComputeExtentAtTime turns it
            ext = instance_extent(pos32[a:b], qh[a:b].astype(np.float32), r.scales, r.proto_indices, r.proto_lo,
                                  r.proto_hi, None if vis.all() else vis)
        values = [
            ("positions", vt_array(Vt.Vec3fArray, pos32[a:b])),
            ("velocities", vt_array(Vt.Vec3fArray, vel32[a:b])),
            ("orientations", vt_array(Vt.QuathArray, qh[a:b])),
            ("angularVelocities", vt_array(Vt.Vec3fArray, ang32[a:b])),
            ("invisibleIds", vt_array(Vt.Int64Array, np.ascontiguousarray(r.ids[~vis]))),
            ("extent", vt_array(Vt.Vec3fArray, EMPTY_EXTENT if ext is None else ext.astype(np.float32))),
        ]
        if acc32 is not None:
            values.append(("accelerations", vt_array(Vt.Vec3fArray, acc32[a:b])))
        if constants:
            values += [("ids", vt_array(Vt.Int64Array, r.ids)),
                       ("protoIndices", vt_array(Vt.IntArray, r.proto_indices)),
                       ("scales", vt_array(Vt.Vec3fArray, r.scales))]
            if r.colors is not None:
                values.append(("primvars:displayColor", vt_array(Vt.Vec3fArray, r.colors)))
        out.append(values)
    return out


def primvar_samples(instancers: Sequence[Instancer], t: float, landed: np.ndarray,
                    motion: np.ndarray) -> list[list[tuple[str, object]]]:
    """The time-varying built-in primvars of one frame at time ``t`` (s) that each instancer
    writes: ``age`` (s since release, 0 before), ``landed`` (0/1), ``primitive`` (the current
    primitive motion 1..6)."""
    out = []
    for r in instancers:
        a, b = r.start, r.stop
        values = []
        if "age" in r.frame_primvars:
            values.append(("primvars:age", vt_array(
                Vt.FloatArray, np.maximum(np.float32(t) - r.release_time, np.float32(0)).astype(np.float32))))
        if "landed" in r.frame_primvars:
            values.append(("primvars:landed", vt_array(Vt.IntArray, landed[a:b].astype(np.int32))))
        if "primitive" in r.frame_primvars:
            values.append(("primvars:primitive", vt_array(Vt.IntArray, motion[a:b].astype(np.int32))))
        out.append(values)
    return out


def _sample_bytes(samples) -> int:
    """Bytes of a frame's sample data."""
    return sum(len(v) * _ELEMENT_BYTES.get(type(v), 16) for values in samples for _, v in values)


def declare_sampled(layer, instancers: Sequence[Instancer], constants: bool, accelerations: bool) -> None:
    """``over`` specs of the instancers (and their ancestors) with the sampled attributes (and
    the constant ones with ``constants``) declared, no values: the skeleton of a clip layer and
    of the manifest."""
    for r in instancers:
        for p in r.path.GetParentPath().GetPrefixes():
            Sdf.CreatePrimInLayer(layer, p).specifier = Sdf.SpecifierOver
        prim = Sdf.CreatePrimInLayer(layer, r.path)
        prim.specifier = Sdf.SpecifierOver
        names = dict(SAMPLED)
        if accelerations:
            names.update(ACCELERATIONS)
        names.update({k: v for k, v in FRAME_PRIMVARS.items() if k.split(":")[1] in r.frame_primvars})
        if constants:
            names.update(CONSTANT)
            if r.colors is None:
                del names["primvars:displayColor"]
        for name, type_name in names.items():
            Sdf.AttributeSpec(prim, name, type_name)


class SampleLayer:
    """A crate (or text) layer that receives the time samples of frames; a crate layer is saved
    whenever about ``save_every_bytes`` of new samples accumulated (incremental, memory flat).
    ``what`` names the file in errors."""

    def __init__(self, layer, instancers: Sequence[Instancer], up_axis: str, meters_per_unit: float,
                 constants: bool, save_every_bytes: int, what: str):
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

    def write(self, frame: Frame, offsets: Sequence[float]) -> None:
        """Author one :class:`Frame`: its sample j at time code ``frame.code + offsets[j]``
        (frames), its primvars at ``frame.code``."""
        t0 = time.perf_counter()
        per_time = []
        for j, dt in enumerate(offsets):
            per_time.append((frame.code + dt, frame_samples(
                self.instancers, self.up_axis, self.meters_per_unit, frame.position[j], frame.orientation[j],
                frame.velocity[j], frame.angular_velocity[j], frame.visible[j], self.constants and dt == offsets[0],
                None if frame.acceleration is None else frame.acceleration[j],
                None if frame.orientation_h is None else frame.orientation_h[j],
                None if frame.extent is None else frame.extent[j])))
        if frame.landed is not None:
            per_time.append((frame.code, primvar_samples(self.instancers, frame.time, frame.landed,
                                                         frame.motion)))
        t1 = time.perf_counter()
        layer = self.layer
        with Sdf.ChangeBlock():
            for t, samples in per_time:
                for r, values in zip(self.instancers, samples):
                    for name, value in values:
                        layer.SetTimeSample(r.attr(name), t, value)
        t2 = time.perf_counter()
        self.prepare_s += t1 - t0
        self.author_s += t2 - t1
        self.pending += sum(_sample_bytes(s) for _, s in per_time)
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
