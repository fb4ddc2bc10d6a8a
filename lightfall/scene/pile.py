"""Piles (host side; kernels in lightfall.kernels.pile, docs/design.md §20): the ``[pile]``
table, the pile's device state (the rest poses, their hash grid, rebuilt on the device when
they changed, and the double buffer a step reads and writes), the moving colliders (a
``[[collider]]`` whose USD prim has time-sampled points or transforms, brought on the device to
every step's time code) and the settled pile written as a static PointInstancer. Every launch
here reads its times and flags from device memory: a frame's launches, pile and moving
colliders included, are captured as one CUDA graph.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import warp as wp
from pxr import Sdf, Usd, UsdGeom
from pydantic import Field

from lightfall.errors import LightfallError
from lightfall.kernels import pile as kp
from lightfall.kernels.pile import Pile, PileInput
from lightfall.shot.assets import unique_temp
from lightfall.shot.usd_source import MESH, open_prim, read_mesh
from lightfall.validation import Config, Number

#: von Karman's constant of the log law (docs/design.md §7).
KARMAN = 0.40
#: Gravity (m/s^2).
GRAVITY = 9.81
#: A jet's friction velocity on the ground per its air speed there: sqrt(c_f / 2) of a plane
#: turbulent wall jet, c_f = 0.0315 Re^-0.182 (Launder & Rodi 1981) about 0.005 at Re 10^4-10^5
#: (docs/design.md §20).
JET_FRICTION = 0.05


class PileConfig(Config):
    """How landed bodies pile up and move again: the ``[pile]`` table (docs/design.md §20)."""

    #: Bodies that land where others rest lie on them (false: each rests on the ground alone,
    #: its mid-plane on the surface, as before piles).
    stacking: Annotated[bool, Field(strict=True)] = True
    #: Resting bodies move again: a friction velocity over their threshold, a moving collider.
    relift: Annotated[bool, Field(strict=True)] = True
    #: A in the threshold friction velocity u*_t = A sqrt(sigma g / rho_f) (sigma the body's
    #: mass per area, kg/m^2; rho_f the fluid's density): 0.43 puts a 0.3 mm leaf of 600 kg/m^3
    #: at u*_t = 0.52 m/s, 5.5 m/s at 2 m over short grass (z0 = 0.03 m).
    threshold_coefficient: Number = Field(0.43, gt=0.0, le=100.0)
    #: Steepest rest plane on other bodies (degrees).
    max_tilt: Number = Field(25.0, ge=0.0, le=60.0)
    #: Time (s) a settled body keeps fitting its rest plane to those below before it is landed.
    settle_extra: Number = Field(0.2, ge=0.0, le=10.0)
    #: Hop height of a lifted body over its length, at twice its threshold (grows as (u*/u*_t)^2).
    hop: Number = Field(1.0, ge=0.0, le=100.0)
    #: Write the last frame's rest poses as a static PointInstancer, ``<output stem>.pile.usda``.
    write_rest: Annotated[bool, Field(strict=True)] = False


@dataclass
class ColliderMotion:
    """A moving collider's vertices at its time samples: ``times`` (K,) time codes, increasing,
    ``vertices`` (K, V, 3) m in the internal frame (the triangles are the same at every sample)."""

    times: np.ndarray
    vertices: np.ndarray

    def at(self, time_code: float, fps: float) -> tuple[np.ndarray, np.ndarray]:
        """Vertices (V, 3) m at ``time_code`` (linear between samples, held outside them) and
        their velocities (V, 3) m/s (time codes at ``fps`` frames a second; 0 outside)."""
        t = self.times
        if time_code <= t[0] or len(t) == 1:
            return self.vertices[0], np.zeros_like(self.vertices[0])
        if time_code >= t[-1]:
            return self.vertices[-1], np.zeros_like(self.vertices[-1])
        k = int(np.searchsorted(t, time_code, side="right")) - 1
        w = (time_code - t[k]) / (t[k + 1] - t[k])
        v = self.vertices[k] * (1.0 - w) + self.vertices[k + 1] * w
        return v, (self.vertices[k + 1] - self.vertices[k]) * (fps / (t[k + 1] - t[k]))


def read_collider_motion(path: Path, prim: str | None, name: str) -> ColliderMotion | None:
    """The time samples of a USD collider prim (its points' and every transform's of it and its
    ancestors), None when it has none (a static collider) or is not USD. Broken samples (a
    changing point count or faces, a non-finite point) raise one LightfallError line."""


    if Path(path).suffix.lower() not in (".usd", ".usda", ".usdc", ".usdz"):
        return None
    _, target = open_prim(path, prim, name, (MESH,))
    times = set(UsdGeom.Mesh(target).GetPointsAttr().GetTimeSamples())
    p = target
    while p and p.IsValid() and not p.IsPseudoRoot():
        xf = UsdGeom.Xformable(p)
        if xf:
            for op in xf.GetOrderedXformOps():
                times.update(op.GetAttr().GetTimeSamples())
        p = p.GetParent()
    times = sorted(float(t) for t in times)
    if len(times) < 2:
        return None
    first = read_mesh(path, prim, name, time=times[0])
    verts = [first.vertices]
    for t in times[1:]:
        m = read_mesh(path, prim, name, time=t)
        if m.vertices.shape != first.vertices.shape or not np.array_equal(m.triangles, first.triangles):
            raise LightfallError(f"{name}.asset: {Path(path).name} has {len(m.vertices)} points / {len(m.triangles)} "
                                 f"triangles at time code {t:g}, {len(first.vertices)} / {len(first.triangles)} at "
                                 f"{times[0]:g}; a moving collider must keep its points and faces at every time sample")
        if not np.all(np.isfinite(m.vertices)):
            raise LightfallError(f"{name}.asset: {Path(path).name} has a non-finite point at time code {t:g}; every "
                                 "time sample must be finite")
        verts.append(m.vertices)
    return ColliderMotion(np.asarray(times), np.stack(verts))


class MovingColliders:
    """The moving meshes of ``colliders`` (a lightfall.shot.colliders.ColliderSet) on the device:
    each one's time samples (times codes and vertices) uploaded once; :meth:`launch` brings
    every one to a step's time code from the device clock, its points and velocities written,
    its BVH refitted (``wp.Mesh.refit``) and its bounding box written into the kernels'
    record (``view``, the Colliders, in place): graph-safe, no host value per step."""

    def __init__(self, colliders, view, *, start_frame: float, fps: float):
        self.view = view
        self.start_frame, self.fps = float(start_frame), float(fps)
        self.meshes = []
        for k, motion in enumerate(colliders.motions):
            if motion is None:
                continue
            mesh = colliders.meshes[k]
            device = mesh.points.device
            times = wp.array(np.asarray(motion.times, dtype=np.float32), dtype=float, device=device)
            verts = wp.array(np.ascontiguousarray(motion.vertices.reshape(-1, 3), dtype=np.float32), dtype=wp.vec3,
                             device=device)
            self.meshes.append((k, mesh, times, verts, int(motion.vertices.shape[1])))

    def launch(self, clock, substep: int, substeps: int) -> None:
        """Every moving mesh at the end of substep ``substep`` of ``substeps`` of the frame
        ``clock[0]`` (a device array): time code start_frame + clock + (substep + 1) / substeps."""
        fraction = float((substep + 1) / substeps)
        for k, mesh, times, verts, count in self.meshes:
            wp.launch(kp.collider_at, dim=count, device=mesh.points.device,
                      inputs=[times, verts, count, clock, fraction, self.start_frame, self.fps],
                      outputs=[mesh.points, mesh.velocities])
            mesh.refit()
            wp.launch(kp.collider_box, dim=1, device=mesh.points.device, inputs=[mesh.points, k],
                      outputs=[self.view.meshes])




def threshold_friction_velocity(density, thickness, fluid_density: float, coefficient: float) -> np.ndarray:
    """u*_t = A sqrt(sigma g / rho_f) (m/s) of bodies of ``density`` (kg/m^3) and ``thickness``
    (m), sigma their mass per area (docs/design.md §20)."""
    sigma = np.asarray(density, dtype=np.float64) * np.asarray(thickness, dtype=np.float64)
    return coefficient * np.sqrt(np.maximum(sigma, 0.0) * GRAVITY / fluid_density)


def when(flag, work, *, allocates: bool = False) -> None:
    """Run ``work()`` where ``flag[0]`` (a (1,) int32 device array) is not 0: a conditional node
    of the CUDA graph being captured (where the toolkit and driver have them), a read of host
    memory on the CPU; else (a GPU launching without a graph, or no conditional nodes) always,
    which every ``work`` here allows (the flag only saves work that would change nothing).
    ``allocates``: ``work`` allocates device memory as it runs (the hash grid's radix sort takes
    its scratch from the graph's memory pool): CUDA forbids allocation nodes in a conditional
    body, whose graph then fails to instantiate, so a CUDA capture records such work always."""
    device = flag.device
    if device.is_cpu or (device.is_capturing and not allocates and wp.is_conditional_graph_supported()):
        wp.capture_if(flag, on_true=work)
    else:
        work()


class PileState:
    """The pile on the device for ``n`` bodies (arrays in the model's slots): the rest poses a
    step reads (rest_*) and writes (next_*), the hash grid over the resting ones (grouped: the
    bodies in the pile group 0), rebuilt at a frame's start when a rest pose changed since it
    was built (:meth:`build`), the support each body rests on, and the kernels'
    :class:`~lightfall.kernels.pile.Pile` views. Nothing is read back to the host: a run
    whose bodies are all airborne launches nothing for the pile."""

    #: Grid cells along z (the pile lies within a few of them; higher ones alias, filtered).
    GRID_DIM_Z = 4

    def __init__(self, *, n: int, device, body_id, thickness, half_size, outline, threshold, config: PileConfig,
                 ustar_per_speed: float, start_frame: float = 1.0, fps: float = 24.0):
        self.device = wp.get_device(device)
        self.n = n
        self.config = config
        self.start_frame, self.fps = float(start_frame), float(fps)
        f32 = np.float32

        def arr(a, dtype):
            return wp.array(np.ascontiguousarray(a), dtype=dtype, device=device)

        self.rest_point = wp.zeros(n, dtype=wp.vec3, device=device)
        self.rest_quat = wp.zeros(n, dtype=wp.quat, device=device)
        self.rest_rank = wp.full(n, -1, dtype=wp.int32, device=device)
        self.next_point = wp.zeros(n, dtype=wp.vec3, device=device)
        self.next_quat = wp.zeros(n, dtype=wp.quat, device=device)
        self.next_rank = wp.full(n, -1, dtype=wp.int32, device=device)
        self.support = wp.full(n, -1, dtype=wp.int32, device=device)
        self._group = wp.ones(max(n, 1), dtype=wp.int32, device=device)
        self._grid_points = self.rest_point if n else wp.zeros(1, dtype=wp.vec3, device=device)
        #: (1,) int32: a step wrote the next arrays (cleared by :meth:`commit`).
        self.changed = wp.zeros(1, dtype=wp.int32, device=device)
        #: (1,) int32: the rest poses changed since the grid was built (cleared by :meth:`build`).
        self.stale = wp.zeros(1, dtype=wp.int32, device=device)
        reach = float(np.max(np.asarray(half_size, dtype=np.float64))) if n else 0.0
        #: Query radius (m): two of the largest outline reaches (half extents), and 2 cm of slack.
        self.radius = 2.0 * reach + 0.02
        # cells along x and y: about one per body (a 10^6-body pile of 0.11 m cells over 110 m
        # before it aliases), between 128 and 1024
        dim = int(min(1024, max(128, 1 << max(0, math.ceil(math.log2(max(1.0, math.sqrt(n))))))))
        self.grid = wp.HashGrid(dim, dim, self.GRID_DIM_Z, device=device)
        self.grid.reserve(max(n, 1), with_groups=True)
        self._build_grid()  # every body in group 1: a query finds nothing until one rests
        self._view = Pile()
        v = self._view
        v.enabled = 1 if config.stacking or config.relift else 0
        v.grid = self.grid.id
        v.radius = self.radius
        v.first = 0
        v.max_tilt_tan = math.tan(math.radians(config.max_tilt)) if config.stacking else 0.0
        v.settle_extra = float(config.settle_extra)
        v.ustar_per_speed = float(ustar_per_speed)
        v.jet_ustar = JET_FRICTION if config.relift else 0.0
        v.hop = float(config.hop)
        v.body_id = arr(np.asarray(body_id, dtype=np.int32), wp.int32)
        v.thickness = arr(np.asarray(thickness, dtype=f32), float)
        v.half_size = arr(np.asarray(half_size, dtype=f32).reshape(-1, 2), wp.vec2)
        v.outline = arr(np.asarray(outline, dtype=np.uint8), wp.uint8)
        #: Thickness per slot (N,) float32, m (the flight's touchdown: half of it above the ground).
        self.thickness = v.thickness
        thr = np.asarray(threshold, dtype=f32) if config.relift else np.zeros(n, dtype=f32)
        v.threshold = arr(thr, float)
        self._probe_next = None
        self._bind(v, probe=False)
        self._views = {}

    def _bind(self, v: Pile, probe: bool) -> None:
        v.rest_point, v.rest_quat, v.rest_rank = self.rest_point, self.rest_quat, self.rest_rank
        v.support = self.support
        if probe:
            v.next_point, v.next_quat, v.next_rank, v.next_support, v.changed = self._probe_next
        else:
            v.next_point, v.next_quat, v.next_rank = self.next_point, self.next_quat, self.next_rank
            v.next_support, v.changed = self.support, self.changed

    @staticmethod
    def off(device) -> PileInput:
        """The kernels' pile input of no pile: no record."""
        v = PileInput()
        v.records = wp.empty(0, dtype=Pile, device=device)
        return v

    def view(self, first: int, probe: bool = False) -> PileInput:
        """The kernels' pile input for a launch whose bodies start at slot ``first``: one
        :class:`~lightfall.kernels.pile.Pile` record (a probe's writes go to scratch arrays,
        never the pile's)."""
        key = (int(first), bool(probe))
        if key not in self._views:
            v = Pile()
            for name in Pile.vars:
                setattr(v, name, getattr(self._view, name))
            v.first = int(first)
            if probe:
                if self._probe_next is None:
                    self._probe_next = (wp.zeros(self.n, dtype=wp.vec3, device=self.device),
                                        wp.zeros(self.n, dtype=wp.quat, device=self.device),
                                        wp.zeros(self.n, dtype=wp.int32, device=self.device),
                                        wp.zeros(self.n, dtype=wp.int32, device=self.device),
                                        wp.zeros(1, dtype=wp.int32, device=self.device))
                self._bind(v, probe=True)
            ref = PileInput()
            ref.records = wp.array([v], dtype=Pile, device=self.device)
            self._views[key] = ref
        return self._views[key]

    def build(self) -> None:
        """The hash grid over the rest points, the bodies in the pile its group 0 (at a frame's
        start, where a rest pose changed since the last build)."""
        when(self.stale, self._build_grid, allocates=True)

    def _build_grid(self) -> None:
        wp.launch(kp.pile_groups, dim=max(self.n, 1), device=self.device, inputs=[self.rest_rank, self.n],
                  outputs=[self._group, self.stale])
        self.grid.build(self._grid_points, self.radius, groups=self._group)

    def commit(self) -> None:
        """This step's rest poses become the next step's input (where a step wrote them)."""
        when(self.changed, self._commit)

    def _commit(self) -> None:
        wp.copy(self.rest_point, self.next_point)
        wp.copy(self.rest_quat, self.next_quat)
        wp.copy(self.rest_rank, self.next_rank)
        wp.launch(kp.pile_committed, dim=1, device=self.device, outputs=[self.changed, self.stale])

    def resting(self) -> int:
        """Bodies in the pile now (a host read: for reports and benchmarks, never the step)."""
        return int(np.count_nonzero(self.rest_rank.numpy() >= 0))


def scene_pile(scene, model, population, wind, device) -> PileState | None:
    """The scene's pile (``[pile]``) for ``model`` (its slots) of ``population`` in ``wind`` (a
    lightfall.shot.wind.Wind or None), or None when both stacking and re-lift are off."""
    cfg = scene.pile
    if not (cfg.stacking or cfg.relift):
        return None
    order = model.body_order if model.body_order is not None else np.arange(model.body_count)
    thickness = np.asarray(population.thickness, dtype=np.float64)[order]
    threshold = threshold_friction_velocity(np.asarray(population.density)[order], thickness,
                                            scene.fluid.density, cfg.threshold_coefficient)
    if not cfg.stacking:
        thickness = np.zeros_like(thickness)
    ustar = 0.0
    if wind is not None and wind.reference_height > wind.z0 > 0.0:
        ustar = KARMAN / math.log(wind.reference_height / wind.z0)
    return PileState(n=model.body_count, device=device, body_id=model.body_id.numpy(), thickness=thickness,
                     half_size=model.body_half_size.numpy(), outline=model.body_outline.numpy(), threshold=threshold,
                     config=cfg, ustar_per_speed=ustar, start_frame=scene.start_frame, fps=scene.fps)


def rest_layer_path(output: Path) -> Path:
    """``<output stem>.pile.usda`` beside the output."""
    output = Path(output)
    return output.with_name(f"{output.stem}.pile.usda")


def write_rest_layer(output: Path) -> Path:
    """The settled pile of the run's ``output`` as set dressing: for each PointInstancer of it, a
    static one (``/Pile/<name>``) of the instances at rest in the last frame (zero velocity and
    angular velocity) with their positions, orientations, scales, prototype indices, ids and
    colours, its prototypes referenced from the output's own; the output's up axis and units.
    Written to :func:`rest_layer_path` through a temporary file (never half-written)."""

    src = Usd.Stage.Open(str(output))
    t = src.GetEndTimeCode()
    path = rest_layer_path(output)
    tmp = unique_temp(path)  # this process's own name (lightfall.output.files.remove_stale clears it later)
    stage = Usd.Stage.CreateNew(str(tmp))
    try:
        UsdGeom.SetStageUpAxis(stage, UsdGeom.GetStageUpAxis(src))
        UsdGeom.SetStageMetersPerUnit(stage, UsdGeom.GetStageMetersPerUnit(src))
        root = UsdGeom.Xform.Define(stage, "/Pile")
        stage.SetDefaultPrim(root.GetPrim())
        for prim in src.Traverse():
            if not prim.IsA(UsdGeom.PointInstancer):
                continue
            _rest_instancer(stage, UsdGeom.PointInstancer(prim), t, Path(output).name)
        stage.GetRootLayer().Save()
        del stage
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _rebind_outside(stage, src, src_protos: Sdf.Path, protos: Sdf.Path, output_name: str) -> None:
    """The relationships of the referenced prototypes (``src_protos`` of ``src``, referenced at
    ``protos``) that target prims outside them (a material under the output's ``/World/Looks``):
    a reference does not carry such a target across (USD drops it with a warning, and the pile's
    prototypes would lose their material), so each such prim is referenced into the pile layer
    too (``/Pile/<its path below the output's root>``) and the relationship retargeted there."""
    root = Sdf.Path("/Pile")
    for prim in Usd.PrimRange(src.GetPrimAtPath(src_protos)):
        for rel in prim.GetRelationships():
            targets = rel.GetTargets()
            if all(t.HasPrefix(src_protos) for t in targets):
                continue
            mapped = []
            for t in targets:
                if t.HasPrefix(src_protos):
                    mapped.append(t.ReplacePrefix(src_protos, protos))
                    continue
                target = t.GetPrimPath()
                top = target.GetPrefixes()[0]  # the output's root prim (/World)
                local = root.AppendChild(target.name) if target == top else root.AppendPath(
                    target.MakeRelativePath(top))
                if not stage.GetPrimAtPath(local):
                    stage.DefinePrim(local).GetReferences().AddReference(output_name, target)
                mapped.append(t.ReplacePrefix(target, local))
            stage.OverridePrim(prim.GetPath().ReplacePrefix(src_protos, protos)).CreateRelationship(
                rel.GetName()).SetTargets(mapped)


def _rest_instancer(stage, inst, t, output_name: str) -> None:
    """One output instancer's resting instances at time code ``t`` as a static instancer."""

    vel = np.asarray(inst.GetVelocitiesAttr().Get(t) or [], dtype=np.float64).reshape(-1, 3)
    ang = np.asarray(inst.GetAngularVelocitiesAttr().Get(t) or [], dtype=np.float64).reshape(-1, 3)
    pos = inst.GetPositionsAttr().Get(t)
    n = len(pos or [])
    rows = np.arange(n)
    if len(vel) == n and len(ang) == n:
        rows = np.flatnonzero((np.abs(vel).max(axis=1, initial=0) == 0) & (np.abs(ang).max(axis=1, initial=0) == 0))
    hidden = set(inst.GetInvisibleIdsAttr().Get(t) or [])
    ids = np.asarray(inst.GetIdsAttr().Get(t) or np.arange(n))
    rows = np.array([r for r in rows if int(ids[r]) not in hidden], dtype=np.int64)
    name = inst.GetPrim().GetName()
    out = UsdGeom.PointInstancer.Define(stage, f"/Pile/{name}")
    protos = stage.DefinePrim(f"/Pile/{name}/Prototypes")
    src_protos = inst.GetPrim().GetPath().AppendChild("Prototypes")
    protos.GetReferences().AddReference(output_name, src_protos)
    _rebind_outside(stage, inst.GetPrim().GetStage(), src_protos, protos.GetPath(), output_name)
    out.CreatePrototypesRel().SetTargets([Sdf.Path(f"/Pile/{name}/Prototypes/{p.name}")
                                          for p in inst.GetPrototypesRel().GetTargets()])
    for attr in ("positions", "orientations", "orientationsf", "scales", "protoIndices", "ids",
                 "primvars:displayColor"):
        a = inst.GetPrim().GetAttribute(attr)
        if not a or a.Get(t) is None:
            continue
        value = a.Get(t)
        if len(value) == n:
            value = type(value)([value[int(r)] for r in rows])
        b = out.GetPrim().CreateAttribute(attr, a.GetTypeName())
        if attr.startswith("primvars:"):
            UsdGeom.Primvar(b).SetInterpolation(UsdGeom.Primvar(a).GetInterpolation())
        b.Set(value)
