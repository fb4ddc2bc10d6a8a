"""The per-frame time samples, and the layer that receives them (docs/design.md §9).

One time sample per frame of

- ``positions`` (point3f[], stage units), ``velocities`` (vector3f[], units/s), at the same times;
- ``orientations`` (quath[]) and ``orientationsf`` (quatf[], which readers prefer), unit;
- ``angularVelocities`` (vector3f[], degrees/s, in the instancer's space);
- ``invisibleIds`` (int64[]: the ids of bodies not yet released);
- ``extent`` (float3[2]): what ``UsdGeomPointInstancer.ComputeExtentAtTime`` gives: the union
  over visible instances of each prototype's box under the instance transform (over all
  instances while none is visible yet).

``constants=True`` (``time_sample_constants``) also samples ``ids``, ``protoIndices``,
``scales`` and ``primvars:displayColor`` at every frame, for readers that want every attribute
sampled.

Frames are authored with ``Sdf.Layer.SetTimeSample`` inside ``Sdf.ChangeBlock`` from
``Vt.*Array.FromNumpy`` arrays. A crate (``usdc``) layer is saved whenever about
``save_every_bytes`` of new samples have accumulated: crate saves are incremental (only new data
is appended) and saved samples are no longer held in memory, so memory stays flat however many
frames are written. Text (``usda``) layers cannot be appended to: they are held in memory and
written when the output is closed.
"""

from __future__ import annotations

import time
from typing import Sequence

import numpy as np
from pxr import Sdf, Vt

from lightfall.errors import LightfallError
from lightfall.usd.axes import frame_to_stage
from lightfall.usd.extent import instance_extent
from lightfall.usd.stage import Instancer

#: The attributes sampled at every frame, with their USD types.
SAMPLED = {
    "positions": Sdf.ValueTypeNames.Point3fArray,
    "velocities": Sdf.ValueTypeNames.Vector3fArray,
    "orientationsf": Sdf.ValueTypeNames.QuatfArray,
    "orientations": Sdf.ValueTypeNames.QuathArray,
    "angularVelocities": Sdf.ValueTypeNames.Vector3fArray,
    "invisibleIds": Sdf.ValueTypeNames.Int64Array,
    "extent": Sdf.ValueTypeNames.Float3Array,
}
#: The constant attributes, sampled at every frame too with ``constants``.
CONSTANT = {
    "ids": Sdf.ValueTypeNames.Int64Array,
    "protoIndices": Sdf.ValueTypeNames.IntArray,
    "scales": Sdf.ValueTypeNames.Float3Array,
    "primvars:displayColor": Sdf.ValueTypeNames.Color3fArray,
}
#: Bytes per element of the Vt arrays of a frame (what accumulates in a layer until it is saved).
_ELEMENT_BYTES = {Vt.Vec3fArray: 12, Vt.QuatfArray: 16, Vt.QuathArray: 8, Vt.Int64Array: 8, Vt.IntArray: 4}


def frame_samples(instancers: Sequence[Instancer], up_axis: str, meters_per_unit: float, positions: np.ndarray,
                  orientations: np.ndarray, velocities: np.ndarray, angular_velocities: np.ndarray,
                  released: np.ndarray, constants: bool) -> list[list[tuple[str, object]]]:
    """The values of one frame, per instancer a list of (attribute name, Vt array), from
    checked float32 simulator arrays (z-up, metres, rad/s) and the released flags."""
    pos32, qf, vel32, ang32 = frame_to_stage(positions, orientations, velocities, angular_velocities, up_axis,
                                             meters_per_unit)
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
    """Bytes of a frame's sample data."""
    return sum(len(v) * _ELEMENT_BYTES.get(type(v), 16) for values in samples for _, v in values)


def declare_sampled(layer, instancers: Sequence[Instancer], constants: bool) -> None:
    """``over`` specs of /World/<emitter> with the sampled attributes (and the constant ones
    with ``constants``) declared, no values: the skeleton of a clip layer and of the manifest."""
    Sdf.CreatePrimInLayer(layer, "/World").specifier = Sdf.SpecifierOver
    for r in instancers:
        prim = Sdf.CreatePrimInLayer(layer, r.path)
        prim.specifier = Sdf.SpecifierOver
        names = dict(SAMPLED)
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

    def write(self, t: float, positions, orientations, velocities, angular_velocities, released) -> None:
        """Author one frame's samples at time code ``t`` (checked simulator arrays, see
        :func:`frame_samples`)."""
        t0 = time.perf_counter()
        samples = frame_samples(self.instancers, self.up_axis, self.meters_per_unit, positions, orientations,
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
