"""Scene files (TOML): what falls, from where, when, in which fluid and wind.

A scene file has five sections, each a pydantic model below that holds its keys, units,
defaults and ranges (and the bundled ``scenes/*.toml`` show them in use)::

    [scene]      SceneTable: name, fps, frames | duration, start_frame, substeps, seed, up_axis,
                 meters_per_unit, ground_height
    fluid        "air" | "water"  or  [fluid] FluidTable: preset, density, viscosity
    [[emitter]]  Emitter, one table per emitter (at least one): name, shape, sizes, thickness,
                 density | mass, count, region, release, before_release, prototype, color,
                 primvars, re, i_star, regime, markov
    [wind]       WindTable (optional; absent, "off" or enabled = false: no wind): the fields of
                 lightfall.shot.wind.WindParameters and seed_offset
    [output]     OutputTable: format, path, writers, frames_per_clip, motion_samples, root, kind,
                 primvars
    [[jet]]      lightfall.scene.launch.JetConfig (optional, any number): round turbulent jets of the air

Coordinates in a scene file are lightfall's internal frame (docs/design.md §1, conventions):
metres, **z up**, whatever ``up_axis`` says; ``up_axis`` and ``meters_per_unit`` only change
how the USD output is written. Every size parameter of an emitter is a number or a
``[min, max]`` range from which each body draws its own value uniformly (see
:mod:`lightfall.scene.population`).

Validation reports every problem of a file at once: :func:`parse_scene` raises one
:class:`SceneError` (a :class:`~lightfall.errors.LightfallError`) whose message has one line per
problem, each naming the file, the key path (emitters are numbered from 0 in file order,
``emitter[1]`` is the second ``[[emitter]]`` table), the value and what is allowed::

    scenes/x.toml: emitter[1].thickness: -0.0003 must be in 1e-06 .. 10 m
    scenes/x.toml: emitter[0].thicknes: unknown key; did you mean 'thickness'?

Rules that need several tables (a body heavier than the fluid, unique emitter names) are
checked once every table is valid.
"""

from __future__ import annotations

import math
import os
import re as _re
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import numpy as np
from pydantic import (
    AfterValidator,
    BeforeValidator,
    Field,
    PlainValidator,
    PrivateAttr,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from lightfall.errors import LightfallError
from lightfall.physics.bodies import (
    FLUIDS,
    SHAPES,
    Body,
    Fluid,
    check_heavier,
    check_heavier_mass,
    make_body,
    make_fluid,
)
from lightfall.physics.phase import Regime
from lightfall.scene.launch import JetConfig, LaunchConfig, check_jets
from lightfall.scene.pile import PileConfig, read_collider_motion
from lightfall.shot import usd_source as source
from lightfall.shot.assets import check_not_input, check_points, memory_budget, read_obj, usd_digest, usd_layers
from lightfall.shot.colliders import SURFACE_SUFFIXES, read_surface
from lightfall.shot.usd_source import SourceMesh
from lightfall.shot.wind import VOLUME_SUFFIXES, WindParameters, WindSettings, read_volume_file
from lightfall.validation import (
    Config,
    Integer,
    Number,
    Range,
    StrictInteger,
    Text,
    Variation,
    Vector,
    choice,
    fail,
    fmt,
    problems,
    vector_check,
)

__all__ = ["Scene", "SceneError", "Emitter", "Variation", "load_scene", "parse_scene", "scaled", "MAX_COUNT",
           "MAX_WRITERS", "FRAMES_PER_CLIP", "ID_STRIDE", "MAX_EMITTERS", "resolve"]

#: Largest number of bodies of one emitter, and of a whole scene.
MAX_COUNT = 50_000_000
#: Body ids of emitter e are ``e * ID_STRIDE + i`` for its i-th body (i < count <= MAX_COUNT): a
#: body's id depends only on (emitter, index in emitter), never on other emitters' counts.
ID_STRIDE = 1 << 26
#: Most emitters of a scene: every body id stays below 2^31 (the kernels' int32 body id).
MAX_EMITTERS = (1 << 31) // ID_STRIDE

# The bounds of a scene's numbers (SI units). Each keeps the float32 the simulator and the USD
# output hold meaningful: a position to 1 cm at 100 km, a body between a micron and 10 m.
#: Largest distance from the origin of any position or height (m).
MAX_DISTANCE = 1e5
#: Body sizes (diameter, length, width, thickness, a mesh body's extents) (m).
MIN_SIZE, MAX_SIZE = 1e-6, 10.0
#: Body density (kg/m^3): from aerogel to beyond osmium; mass (kg).
MIN_DENSITY, MAX_DENSITY = 1e-2, 1e5
MIN_MASS, MAX_MASS = 1e-15, 1e4
#: Any time of a scene: a release, the duration (s).
MAX_TIME = 1e6
#: Most frames of a scene (``frames``, or round(duration fps) + 1), and simulator steps in all.
MAX_FRAMES = 10_000_000
MAX_STEPS = 100_000_000
#: Largest USD time code magnitude of the first frame: every frame's time code stays exact.
MAX_START_FRAME = 1_000_000_000
#: Largest seed: a 64-bit signed integer, stored exactly in the output.
MAX_SEED = 2**63 - 1
#: Most USD writer processes (``[output] writers``, ``--writers``).
MAX_WRITERS = 64
#: Default frames per value clip when writing in parallel (``writers > 1``).
FRAMES_PER_CLIP = 8

#: Which size keys each shape takes (besides thickness, density | mass).
SHAPE_SIZES = {
    "disk": ("diameter",),
    "ellipse": ("length", "width"),
    "rectangle": ("length", "width"),
    "leaf": ("length", "width"),
    "mesh": ("mesh", "scale"),
}

#: USD prim names: an identifier (letters, digits, underscores; not starting with a digit).
_IDENTIFIER = _re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_PRIM_PATH = _re.compile(r"^/[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*$")

Positive = Annotated[Number, Field(gt=0.0)]
NonNegative = Annotated[Number, Field(ge=0.0)]
#: A time of the scene (s).
Time = Annotated[Number, Field(ge=0.0, le=MAX_TIME)]
#: A height or coordinate (m).
Coordinate = Annotated[Number, Field(ge=-MAX_DISTANCE, le=MAX_DISTANCE)]
Distance = Annotated[Number, Field(gt=0.0, le=MAX_DISTANCE)]
#: A body size (m) and its per-body range.
Size = Range(MIN_SIZE, MAX_SIZE, " m")
#: A linear RGB colour, each channel in [0, 1].
_rgb = vector_check(3, ge=0.0, le=1.0)
RGB = Annotated[tuple[float, float, float], BeforeValidator(_rgb)]


class SceneError(LightfallError):
    """Every problem found in one scene file; ``problems`` holds them, one line each."""

    def __init__(self, problems: list[str]):
        super().__init__("\n".join(problems))
        #: One line per problem: ``<file>: <key path>: <value> <what is allowed>``.
        self.problems = list(problems)


def _base_dir(info: ValidationInfo) -> Path:
    return Path((info.context or {}).get("base_dir") or Path.cwd())


def _relative(e: LightfallError) -> PydanticCustomError:
    """A ``key: message`` LightfallError (no prefix) as an error at that key."""
    key, _, text = str(e).partition(": ")
    return fail(text, at=key)


# ----------------------------------------------------------------------------------------------
# Surfaces: the terrain ([scene] ground) and [[collider]] meshes (lightfall.shot.colliders)


def _prim(v):
    if not _PRIM_PATH.match(v):
        raise fail(f"{fmt(v)} is not an absolute prim path like \"/Leaf\"")
    return v


def _file(v, info: ValidationInfo) -> Path:
    if not isinstance(v, str) or not v.strip():
        raise fail(f"{fmt(v)} is not a file name; a path (relative to the scene file) is required")
    q = Path(v.strip()).expanduser()
    return Path(os.path.abspath(q if q.is_absolute() else _base_dir(info) / q))  # no file is looked at here


#: A file path, relative to the scene file.
FilePath = Annotated[Path, PlainValidator(_file)]


#: Suffixes of a USD file.
USD_SUFFIXES = (".usd", ".usda", ".usdc", ".usdz")


class Surface(Config):
    """A surface mesh: a USD ``Mesh`` prim, an OBJ (m, z up) or a height field ``.npz``
    (``height`` (nx, ny) m, ``cell_size`` m, ``origin`` (x, y) m), read once (lightfall.shot.colliders)."""

    #: The file (.usd, .usda, .usdc, .usdz, .obj or .npz), relative to the scene file.
    asset: FilePath = Field(json_schema_extra={"missing": "a surface file (.usd*, .obj, .npz) is required"})
    #: The Mesh prim of a USD asset (None: its default prim).
    prim: Annotated[Text, AfterValidator(_prim)] | None = None
    #: Friction angle (degrees): a face steeper than it slides a settling body off.
    friction_angle: Annotated[Number, Field(ge=0.0, le=90.0)] = 40.0
    _vertices: np.ndarray | None = PrivateAttr(None)
    _triangles: np.ndarray | None = PrivateAttr(None)

    @field_validator("asset")
    @classmethod
    def _surface_suffix(cls, v):
        if v.suffix.lower() not in SURFACE_SUFFIXES:
            raise fail(f"{str(v)!r} is not a surface file; allowed: {', '.join(SURFACE_SUFFIXES)}")
        return v

    @model_validator(mode="after")
    def _prim_of_usd(self):
        if self.prim is not None and self.asset.suffix.lower() in (".obj", ".npz"):
            raise fail(f"{self.prim!r} is only used with a USD asset, not {self.asset.name}", at="prim")
        return self

    def _resolve(self, key: str, found: "_Found") -> None:
        self._vertices, self._triangles, files, digest = read_surface(self.asset, self.prim, key)
        found.add(self.asset, files, digest)

    vertices = property(lambda self: _resolved(self, "_vertices"), doc="Vertices (V, 3) m, internal frame.")
    triangles = property(lambda self: _resolved(self, "_triangles"), doc="Triangles (T, 3) int.")


class ColliderConfig(Surface):
    """A static collider mesh (a roof, a table, steps): a ``[[collider]]`` table."""

    #: What it does to a body that touches it: settle against its normal, stick, or remove it.
    response: choice("settle", "stick", "remove") = "settle"
    #: true: it shadows the wind (a body under it, a roof or a canopy, sees none).
    shadows_wind: Annotated[bool, Field(strict=True)] = False
    _motion: object = PrivateAttr(None)

    def _resolve(self, key: str, found: "_Found") -> None:
        super()._resolve(key, found)
        self._motion = read_collider_motion(self.asset, self.prim, key)  # time-sampled: it moves (lightfall.scene.pile)

    motion = property(lambda self: self._motion, doc="Its lightfall.scene.pile.ColliderMotion, or None: static.")


# ----------------------------------------------------------------------------------------------
# [scene]


class SceneTable(Config):
    """Timing and the output frame: the ``[scene]`` table."""

    #: Name (default: the file's stem).
    name: Text | None = None
    #: Frames per second.
    fps: Number = Field(24.0, ge=1e-3, le=10_000.0)
    #: Number of frames written; frame k (0-based) is at t = k / fps (s). Or give ``duration``.
    frames: Annotated[Integer, Field(ge=1, le=MAX_FRAMES)] | None = None
    #: Time of the last frame (s): frames = round(duration fps) + 1.
    duration: Time | None = None
    #: USD time code of frame k = 0 (frame k is written at start_frame + k).
    start_frame: Integer = Field(1, ge=-MAX_START_FRAME, le=MAX_START_FRAME)
    #: Simulator steps per frame.
    substeps: Integer = Field(1, ge=1, le=10_000)
    #: Seed of every random draw (docs/design.md §1, identity and randomness): an integer
    #: 0 .. 2^63 - 1, written as one.
    seed: StrictInteger = Field(0, ge=0, le=MAX_SEED)
    #: Up axis of the USD output; the simulation is always z-up.
    up_axis: choice("Y", "Z", case=str.upper) = "Y"
    #: Metres per USD unit of the output (0.01: centimetres).
    meters_per_unit: Number = Field(1.0, ge=1e-6, le=1e6)
    #: Height of the ground plane (m, internal z).
    ground_height: Coordinate = 0.0
    #: A terrain mesh replacing the ground plane: ``{ asset, prim, friction_angle }``.
    ground: Surface | None = None

    @model_validator(mode="after")
    def _frames(self, info: ValidationInfo):
        if self.frames is None and self.duration is None:
            raise fail("missing; give scene.frames (an integer >= 1) or scene.duration (s)", at="frames")
        if self.frames is not None and self.duration is not None:
            raise fail(f"both scene.frames ({self.frames}) and scene.duration ({fmt(self.duration)}) given; give one",
                       at="frames")
        if self.frames is None:
            frames = self.duration * self.fps
            if frames + 1 > MAX_FRAMES:
                raise fail(f"{fmt(self.duration)} s at {fmt(self.fps)} fps is {frames + 1:.3g} frames; at most "
                           f"{MAX_FRAMES} frames are allowed (duration x fps + 1)", at="duration")
            self.frames = int(round(frames)) + 1  # frames at t = 0 .. duration inclusive
        if self.frames * self.substeps > MAX_STEPS:
            raise fail(f"{self.substeps} x {self.frames} frames is {self.frames * self.substeps} simulator steps; "
                       f"at most {MAX_STEPS} are allowed (frames x substeps)", at="substeps")
        if self.start_frame + self.frames - 1 > MAX_START_FRAME:
            raise fail(f"{self.start_frame} puts the last frame at time code {self.start_frame + self.frames - 1}; "
                       f"time codes up to {MAX_START_FRAME} are allowed", at="start_frame")
        if self.name is None:
            source = (info.context or {}).get("source")
            self.name = Path(source).stem if source else "scene"
        elif not self.name:
            raise fail("'' is empty; a non-empty name is required", at="name")
        return self


# ----------------------------------------------------------------------------------------------
# fluid


class FluidTable(Config):
    """A ``[fluid]`` table: a preset with its numbers replaced, or both numbers."""

    preset: choice(*FLUIDS) | None = None
    #: Density rho_f (kg/m^3): from a thin gas to beyond any liquid.
    density: Annotated[Number, Field(ge=1e-3, le=3e4)] | None = None
    #: Kinematic viscosity nu (m^2/s): from below any gas's to beyond honey's.
    viscosity: Annotated[Number, Field(ge=1e-9, le=1e2)] | None = None

    @model_validator(mode="after")
    def _complete(self):
        if self.preset is None and (self.density is None or self.viscosity is None):
            raise fail("missing; give fluid.preset, or both fluid.density (kg/m^3) and fluid.viscosity "
                       "(kinematic, m^2/s)", at="density" if self.density is None else "viscosity")
        return self


def _fluid_name(v):
    allowed = f"allowed: {', '.join(FLUIDS)}, or a table {{preset, density, viscosity}}"
    if isinstance(v, str):
        if v.strip().lower() not in FLUIDS:
            raise fail(f"{fmt(v)} is not a known fluid; {allowed}")
        return {"preset": v}
    if not isinstance(v, dict):
        raise fail(f"{fmt(v)} is not a fluid; {allowed}")
    return v


#: ``fluid``: validated as a FluidTable, held as a :class:`lightfall.physics.bodies.Fluid`.
FluidSpec = Annotated[FluidTable, BeforeValidator(_fluid_name),
                      AfterValidator(lambda t: make_fluid(t.preset, t.density, t.viscosity))]


# ----------------------------------------------------------------------------------------------
# emitter parts


class _Region(Config):
    #: Centre (m).
    center: Vector(3, ge=-MAX_DISTANCE, le=MAX_DISTANCE)

    @property
    def lowest(self) -> float:
        """Height of the region's lowest point (m)."""
        return self.center[2] - self.half_extents[2]


class PointRegion(_Region):
    """Every body starts at ``center``."""

    kind: Literal["point"] = "point"

    @property
    def half_extents(self) -> tuple[float, float, float]:
        return (0.0, 0.0, 0.0)


class BoxRegion(_Region):
    """An axis-aligned box."""

    kind: Literal["box"]
    #: Full sizes along x, y, z (m).
    size: Vector(3, ge=0.0, le=MAX_DISTANCE)

    @property
    def half_extents(self) -> tuple[float, float, float]:
        return tuple(0.5 * s for s in self.size)


class DiscRegion(_Region):
    """A horizontal disc at the centre's height."""

    kind: Literal["disc"]
    #: Radius (m).
    radius: Distance

    @property
    def half_extents(self) -> tuple[float, float, float]:
        return (self.radius, self.radius, 0.0)


class EllipsoidRegion(_Region):
    """An ellipsoid (a tree canopy): ``radii`` (m) along x, y, z, or one ``radius`` (a sphere)."""

    kind: Literal["ellipsoid"]
    radius: Distance | None = None
    radii: Vector(3, gt=0.0, le=MAX_DISTANCE) | None = None

    @model_validator(mode="after")
    def _one(self):
        if self.radius is not None and self.radii is not None:
            raise fail("both radius and radii given; give one", at="radii")
        if self.radius is None and self.radii is None:
            raise fail("missing; a list of 3 numbers is required", at="radii")
        return self

    @property
    def half_extents(self) -> tuple[float, float, float]:
        return (self.radius,) * 3 if self.radius is not None else self.radii


class UsdRegion(Config):
    """Bodies start on / from a prim of the user's USD asset (lightfall.shot.usd_source): a ``Mesh``
    (uniform by area on its surface, oriented to it; optionally only a ``subset`` (a GeomSubset)
    or where a per-face ``primvar`` is non-zero), ``Points`` (body k at point k) or a
    ``PointInstancer`` (body k *is* instance k: its pose, scale and prototype; the instances
    detached are hidden on the source from their release by a layer written beside the output).
    Read at the time code ``time`` (default: the earliest), the stage's units and up axis honoured."""

    kind: Literal["usd"]
    #: The USD file, relative to the scene file.
    asset: FilePath = Field(json_schema_extra={"missing": "a USD file is required"})
    #: The prim (None: the default prim).
    prim: Annotated[Text, AfterValidator(_prim)] | None = None
    #: A GeomSubset of a Mesh prim to emit from.
    subset: Text | None = None
    #: A uniform (per-face) primvar of a Mesh prim: emit only from faces where it is non-zero.
    primvar: Text | None = None
    #: USD time code the source is read at (None: its earliest time sample).
    time: Annotated[Number, Field(ge=-MAX_START_FRAME, le=MAX_START_FRAME)] | None = None
    _source: Any = PrivateAttr(None)

    @field_validator("asset")
    @classmethod
    def _usd_suffix(cls, v):
        if v.suffix.lower() not in USD_SUFFIXES:
            raise fail(f"{v.name!r} is not a USD file; allowed: {', '.join(USD_SUFFIXES)}")
        return v

    def _resolve(self, key: str, found: "_Found") -> None:

        found.usd(self.asset, f"{key}.asset")
        try:
            with np.errstate(invalid="ignore", over="ignore"):  # non-finite points: refused below, in one line
                self._source = source.read_source(self.asset, self.prim, key, time=self.time, subset=self.subset,
                                                  primvar=self.primvar)
        except LightfallError:
            raise
        except ValueError as e:  # numpy / scipy on a degenerate source
            raise LightfallError(f"{key}.asset: {str(self.asset)!r} cannot be used ({' '.join(str(e).split())[:160]})") from None
        check_source(self._source, f"{key}.asset", self.asset)

    @property
    def source(self):
        """The source read: a lightfall.shot.usd_source.SourceMesh, SourcePoints or SourceInstances."""
        return _resolved(self, "_source")

    @property
    def half_extents(self) -> tuple[float, float, float]:
        lo, hi = self.source.bounds
        return tuple(float(x) for x in (hi - lo) / 2)

    @property
    def center(self) -> tuple[float, float, float]:
        lo, hi = self.source.bounds
        return tuple(float(x) for x in (hi + lo) / 2)

    @property
    def lowest(self) -> float:
        return float(self.source.bounds[0][2])


def _region_kind(v):
    if not isinstance(v, dict):
        raise fail(f"{fmt(v)} is not a table; a table {{...}} of keys is required")
    v = dict(v)
    kind = v.setdefault("kind", "point")
    if isinstance(kind, str):
        v["kind"] = kind.strip().lower()
    return v


#: Where an emitter's bodies start (internal frame: m, z up); ``kind`` picks the model.
Region = Annotated[Union[PointRegion, BoxRegion, DiscRegion, EllipsoidRegion, UsdRegion], Field(discriminator="kind"),
                   BeforeValidator(_region_kind)]


class Release(Config):
    """When an emitter's bodies are released (s from the scene start, t = 0 at the first frame):
    ``at`` (all at once), ``start`` and ``end`` (uniform over the interval) or ``rate`` (``count``
    bodies spread evenly over the span count / rate from ``start``: body k at
    start + span frac(k / phi), the golden-ratio sequence, so every prefix of the bodies is
    spread over the whole span and a body's time does not depend on how many there are, see
    :func:`lightfall.scene.schema.scaled`). :attr:`kind` says which."""

    at: Time | None = None
    #: First release time (s).
    start: Time | None = None
    #: Last release time (s) of ``interval``; equals ``start`` for ``at`` and ``rate``.
    end: Time | None = None
    #: Bodies per second (count / rate is at most MAX_TIME s).
    rate: Annotated[Number, Field(gt=0.0, le=1e12)] | None = None
    _kind: str = PrivateAttr("at")
    #: The time (s) over which a rate release spreads its bodies: count / rate of the emitter as
    #: written (kept by :func:`scaled`, which scales the rate and the count together).
    _span: float = PrivateAttr(0.0)

    @model_validator(mode="after")
    def _kind_of(self):
        allowed = "give at = t, or start and end (uniform over the interval), or rate (and start)"
        if self.at is not None:
            if (self.start, self.end, self.rate) != (None, None, None):
                raise fail(f"combined with start/end/rate; {allowed}", at="at")
            self._kind, self.start, self.end = "at", self.at, self.at
        elif self.rate is not None:
            if self.end is not None:
                raise fail(f"not used with rate; {allowed}", at="end")
            self._kind = "rate"
            self.start = self.end = 0.0 if self.start is None else self.start
        elif self.start is None and self.end is None:
            self._kind, self.start, self.end = "at", 0.0, 0.0
        elif self.start is None or self.end is None:
            raise fail(f"missing; {allowed}", at="start" if self.start is None else "end")
        elif self.end < self.start:
            raise fail(f"{fmt(self.end)} must be >= release.start ({fmt(self.start)})", at="end")
        else:
            self._kind = "interval"
        return self

    @property
    def kind(self) -> str:
        """``at``, ``interval`` or ``rate``."""
        return self._kind

    @property
    def span(self) -> float:
        """Time (s) over which a rate release spreads its bodies (0 for ``at``; end - start for
        an interval)."""
        return self._span if self.kind == "rate" else self.end - self.start

    def times(self, local: np.ndarray) -> np.ndarray | None:
        """Release times (s, float64) of the bodies of index ``local`` in their emitter for
        ``at`` and ``rate`` releases (None for ``interval``: those are drawn per body)."""
        if self.kind == "at":
            return np.full(len(local), self.start)
        if self.kind == "interval":
            return None
        # frac(k / phi): the fractional part of k (sqrt(5) - 1) / 2 in float64, exact in k
        return self.start + self._span * np.modf(np.asarray(local, dtype=np.float64) * GOLDEN_FRACTION)[0]


def _assets(v, info: ValidationInfo) -> tuple[Path, ...]:
    items = [v] if isinstance(v, str) else v
    if not isinstance(items, list) or not items or not all(isinstance(a, str) and a.strip() for a in items):
        raise fail(f"{fmt(v)} is not a file name or a non-empty list of them")
    out = []
    for a in items:
        q = _file(a, info)
        if q.suffix.lower() not in USD_SUFFIXES:
            raise fail(f"{fmt(a)} is not a USD file; allowed: {', '.join(USD_SUFFIXES)}")
        out.append(q)
    return tuple(out)


class PrototypeConfig(Config):
    """What each instance draws: ``"builtin"`` (the shape's own mesh) or referenced USD assets."""

    #: Absolute paths of the referenced assets (one prototype each; bodies pick one uniformly).
    asset: Annotated[tuple[Path, ...], PlainValidator(_assets)] = Field(
        json_schema_extra={"missing": "a USD file (or a list of them) is required"})
    #: Prim path inside each asset (None: the asset's defaultPrim).
    prim: Annotated[Text, AfterValidator(_prim)] | None = None
    #: Scale applied to the asset so that it is unit-sized in the body frame (x span, y chord).
    scale: Annotated[Vector(3, ge=1e-6, le=1e6), BeforeValidator(lambda v: [v] * 3 if isinstance(v, (int, float))
                                                          and not isinstance(v, bool) else v)] = (1.0, 1.0, 1.0)

    @classmethod
    def builtin(cls) -> "PrototypeConfig":
        return cls.model_construct(asset=(), prim=None, scale=(1.0, 1.0, 1.0))

    @property
    def kind(self) -> str:
        """``builtin`` or ``asset``."""
        return "asset" if self.asset else "builtin"

    @property
    def assets(self) -> tuple[Path, ...]:
        return self.asset

    @property
    def count(self) -> int:
        """Number of prototypes of the emitter."""
        return len(self.asset) if self.asset else 1


def _prototype(v):
    allowed = "allowed: \"builtin\", or a table {asset = \"file.usd\" | [files], prim, scale}"
    if isinstance(v, str) and v.strip().lower() == "builtin":
        return PrototypeConfig.builtin()
    if not isinstance(v, (dict, PrototypeConfig)):
        raise fail(f"{fmt(v)} is not allowed; {allowed}")
    return v


class ColorConfig(Config):
    """Per-body display colour (linear RGB in [0, 1]): ``[r, g, b]``, a palette
    ``[[r, g, b], ...]``, or a table ``{min, max}`` (each channel uniform between them) or
    ``{palette, weights}``. :attr:`kind` is ``constant``, ``range`` or ``palette``."""

    min: RGB | None = None
    max: RGB | None = None
    palette: Annotated[tuple[RGB, ...], Field(min_length=1)] | None = None
    #: Palette weights, normalised to sum 1 (None: equal weights).
    weights: tuple[Annotated[Number, Field(ge=0.0, le=1e6)], ...] | None = None

    @model_validator(mode="after")
    def _kind_of(self):
        allowed = "[r, g, b], a palette [[r, g, b], ...], or a table {min, max} or {palette, weights}"
        if self.palette is not None:
            if self.min is not None or self.max is not None:
                raise fail(f"both a palette and min/max given; allowed: {allowed}")
            if self.weights is not None:
                n = len(self.palette)
                if len(self.weights) != n:
                    raise fail(f"{fmt(self.weights)} is not a list of {n} numbers; a weight per palette colour "
                               "is required", at="weights")
                if not sum(self.weights) > 0:
                    raise fail(f"{fmt(self.weights)} must not all be 0", at="weights")
                self.weights = tuple(x / sum(self.weights) for x in self.weights)
            return self
        if self.weights is not None:
            raise fail("only used with a palette", at="weights")
        if self.min is None or self.max is None:
            raise fail(f"missing; allowed: {allowed}", at="min" if self.min is None else "max")
        if any(a > b for a, b in zip(self.min, self.max)):
            raise fail(f"{fmt(self.max)} must be >= color.min {fmt(self.min)} in every channel", at="max")
        return self

    @property
    def kind(self) -> str:
        if self.palette is not None:
            return "palette"
        return "constant" if self.min == self.max else "range"

    @property
    def colors(self) -> tuple[tuple[float, float, float], ...]:
        """The palette, (min, max) of a range, or the one constant colour."""
        return {"palette": self.palette, "constant": (self.min,)}.get(self.kind, (self.min, self.max))


def _color(v):
    if isinstance(v, list) and v and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
        c = _rgb(v)  # one colour: a range from it to itself
        return {"min": c, "max": c}
    if isinstance(v, list) and v and all(isinstance(x, list) for x in v):
        return {"palette": v}
    if not isinstance(v, (dict, ColorConfig)):
        raise fail(f"{fmt(v)} is not a colour; allowed: [r, g, b], a palette [[r, g, b], ...], or a table "
                   "{min, max} or {palette, weights}")
    return v


GREY = (0.7, 0.7, 0.7)


def _matrix(v):
    if not isinstance(v, list) or len(v) != 6:
        raise fail(f"{fmt(v)} is not a 6 x 6 matrix (6 rows of 6 numbers, L1..L6)")
    return v


class MarkovConfig(Config):
    """A Markov chain of primitive motions replacing the default (paper Sect. 5.2, Table 1);
    stored as given, validated by the simulator."""

    #: The built-in chains: "regime" (each main regime's own chain, lightfall.physics.markov) or
    #: "paper" (Table 1 restricted to <= k); a ``matrix`` replaces it.
    table: Literal["regime", "paper"] = "regime"
    #: 6 x 6 transition matrix, rows and columns L1..L6 (SD, PT, TC, PF, TH, PS).
    matrix: Annotated[tuple[Vector(6, ge=0.0, le=1.0), ...], BeforeValidator(_matrix)] | None = None
    #: Initial distribution over L1..L6.
    initial: Vector(6, ge=0.0, le=1.0) | None = None


def _regime(v) -> Regime:
    try:
        return Regime.parse(v, "")
    except LightfallError as e:
        raise fail(str(e).partition(": ")[2]) from None


#: 1 / phi = (sqrt(5) - 1) / 2: the golden-ratio sequence of rate releases.
GOLDEN_FRACTION = (math.sqrt(5.0) - 1.0) / 2.0


def _mesh_file(v, info: ValidationInfo) -> Path:
    if not isinstance(v, str):
        raise fail(f"{fmt(v)} is not a string; an OBJ file name is required")
    return _file(v, info)


# ----------------------------------------------------------------------------------------------
# [[emitter]]


class PrimvarConfig(Config):
    """A user per-instance primvar of an emitter (constant over time, one value per body from
    (seed, body id, its name)): ``{range = [lo, hi]}`` (a float, uniform in [lo, hi]) or
    ``{values = [...]}`` (a pick among the values, equal odds: whole numbers give an int
    primvar, numbers a float one, [r, g, b] triples a float3 one)."""

    range: tuple[Number, Number] | None = None
    values: Annotated[tuple[Union[Number, tuple[Number, Number, Number]], ...], Field(min_length=1)] | None = None

    @model_validator(mode="after")
    def _one_kind(self):
        if (self.range is None) == (self.values is None):
            raise fail("give range = [lo, hi] or values = [...]")
        if self.range is not None and self.range[0] > self.range[1]:
            raise fail(f"{fmt(list(self.range))} is not a range; [lo, hi] with lo <= hi is required", at="range")
        if self.values is not None and len({isinstance(v, tuple) for v in self.values}) > 1:
            raise fail(f"{fmt(list(self.values))} mixes numbers and triples; one kind is required", at="values")
        return self

    def draw(self, u: np.ndarray) -> np.ndarray:
        """Each body's value from its uniform u in [0, 1) (n,): (n,) float32 / int32 or (n, 3)."""
        if self.range is not None:
            return (self.range[0] + u * (self.range[1] - self.range[0])).astype(np.float32)
        values = np.asarray(self.values)
        pick = values[np.minimum((u * len(values)).astype(np.int64), len(values) - 1)]
        whole = values.ndim == 1 and np.all(values == np.round(values)) and np.all(np.abs(values) < 2**31)
        return pick.astype(np.int32) if whole else pick.astype(np.float32)


class Emitter(Config):
    """One kind of body released from one region: an ``[[emitter]]`` table."""

    #: USD-safe identifier: the instancer is written at ``/World/<name>`` (default ``emitter_<i>``).
    name: Text | None = None
    #: One of :data:`lightfall.physics.bodies.SHAPES`.
    shape: choice(*SHAPES)
    #: Number of bodies.
    count: Integer = Field(1, ge=1, le=MAX_COUNT, json_schema_extra={"why": "the most bodies lightfall accepts "
                                                                            "per emitter"})
    #: Disk diameter (m).
    diameter: Size | None = Field(None, validate_default=True)
    #: Long in-plane size (m) of ellipse, rectangle, leaf.
    length: Size | None = Field(None, validate_default=True)
    #: Short in-plane size, the chord (m), of ellipse, rectangle, leaf.
    width: Size | None = Field(None, validate_default=True)
    #: OBJ file of a mesh body (relative to the scene file).
    mesh: Annotated[Path, PlainValidator(_mesh_file)] | None = Field(None, validate_default=True)
    #: Uniform scale of a mesh body (dimensionless, 1 = as modelled in metres).
    scale: Range(1e-6, 1e6) | None = Field(None, validate_default=True)
    #: Thickness h (m); None for a mesh (its V/S is used).
    thickness: Size | None = Field(None, validate_default=True)
    #: Density (kg/m^3), or None when ``mass`` is given.
    density: Range(MIN_DENSITY, MAX_DENSITY, " kg/m^3") | None = None
    #: Mass per body (kg), or None when ``density`` is given.
    mass: Range(MIN_MASS, MAX_MASS, " kg") | None = None
    #: Where the bodies start.
    region: Region
    #: When they are released.
    release: Release = Field(default_factory=Release)
    #: Until released, bodies wait at their release pose drawn ("wait": a leaf hangs on its
    #: tree; the instance list never changes, so renderers pair instances right across the
    #: shutter) or are hidden ("hidden": a cannon's confetti, invisibleIds until the burst).
    before_release: choice("wait", "hidden") = "wait"
    #: Per-instance primvars of the user (name -> PrimvarConfig), e.g. a hue or a texture index.
    primvars: dict[Annotated[str, AfterValidator(lambda v: _primvar_name(v))], PrimvarConfig] = Field(
        default_factory=dict)
    #: What each instance draws.
    prototype: Annotated[PrototypeConfig, BeforeValidator(_prototype)] = Field(default_factory=PrototypeConfig.builtin)
    #: Per-body display colour.
    color: Annotated[ColorConfig, BeforeValidator(_color)] = Field(default_factory=lambda: ColorConfig(min=GREY,
                                                                                                       max=GREY))
    #: Override of the Reynolds number (Eq. 1), or None to compute it.
    re: Annotated[Number, Field(ge=1e-3, le=1e9)] | None = None
    #: Override of I* in the classifier's (disk-equivalent) convention, or None.
    i_star: Annotated[Number, Field(ge=1e-6, le=1e4)] | None = None
    #: Override of the main regime, or None to classify.
    regime: Annotated[Regime, PlainValidator(_regime)] | None = None
    #: Override of the Markov chain, or None for the default.
    markov: Annotated[MarkovConfig, BeforeValidator(lambda v: None if v == {} else v)] | None = None
    #: The velocity and spin the bodies are released with (lightfall.scene.launch), or None: at rest.
    launch: LaunchConfig | None = None

    _body: Body | None = PrivateAttr(None)
    _mesh: tuple | None = PrivateAttr(None)

    @field_validator("name")
    @classmethod
    def _prim_name(cls, v):
        if v is not None and not _IDENTIFIER.match(v):
            raise fail(f"{fmt(v)} is not a USD prim name; letters, digits and underscores, not starting with a "
                       "digit, are required")
        return v

    @field_validator("diameter", "length", "width", "mesh", "scale", "thickness")
    @classmethod
    def _size_of_shape(cls, v, info: ValidationInfo):
        shape = info.data.get("shape")
        if shape is None:
            return v  # the shape is wrong: its problem is reported
        key = info.field_name
        takes = SHAPE_SIZES[shape] + (("thickness",) if shape != "mesh" else ())
        if v is not None and key not in takes:
            if key == "thickness":
                raise fail("not used by shape 'mesh' (its thickness is volume / area)")
            raise fail(f"not used by shape {shape!r}; it takes {', '.join(takes)}")
        if v is None and key == "scale" and shape == "mesh":
            return Variation(1.0, 1.0)
        if v is None and key in takes:
            raise fail(f"missing; required for shape {shape!r}")
        return v

    @model_validator(mode="after")
    def _nominal_body(self):
        self._release_span(fail)
        if self.density is not None and self.mass is not None:
            raise fail("both density and mass given; give one of them", at="density")
        if self.density is None and self.mass is None:
            raise fail("missing; give a density (kg/m^3) or a mass (kg)", at="density")
        if self.shape in ("ellipse", "rectangle", "leaf") and self.width.hi > self.length.lo:
            L, W = self.length, self.width
            rng = lambda v: fmt(v.lo) if v.is_constant else fmt([v.lo, v.hi])  # noqa: E731
            raise fail(f"{rng(W)} must stay <= length ({rng(L)}) for every body: the width is the chord, the "
                       "short side; allowed: width max <= length min", at="width")
        if self.shape != "mesh":  # a mesh body is made once its file is read (resolve)
            try:
                self._make_bodies()
            except LightfallError as e:
                raise _relative(e) from None
        return self

    def _make_bodies(self) -> None:
        """The nominal body; make_body checks each body: the nominal one and both corners of the
        ranges (and a mesh body's sizes, its OBJ's extents times the scale)."""
        self._body = self._body_at(lambda v: v.nominal)
        corners = (self._body_at(lambda v: v.lo), self._body_at(lambda v: v.hi))
        if self.shape == "mesh":
            for b in corners:
                for what, x in (("length", b.length), ("chord", b.chord), ("thickness", b.thickness)):
                    if not MIN_SIZE <= x <= MAX_SIZE:
                        raise LightfallError(f"scale: {fmt(self.scale.lo) if b is corners[0] else fmt(self.scale.hi)} "
                                             f"makes a body {x:.3g} m in {what}; body sizes must be in {fmt(MIN_SIZE)} "
                                             f".. {fmt(MAX_SIZE)} m")

    def _release_span(self, fail) -> None:
        """A rate release's span (count / rate, s), at most MAX_TIME; else ``fail``'s error."""
        if self.release.kind == "rate":
            self.release._span = self.count / self.release.rate
            if self.release._span > MAX_TIME:
                raise fail(f"{fmt(self.release.rate)} per second releases {self.count} bodies over "
                           f"{self.release._span:.3g} s; at most {fmt(MAX_TIME)} s is allowed (rate >= count / "
                           f"{fmt(MAX_TIME)})", at="release.rate")

    def _resolve(self, key: str, found: "_Found") -> None:
        """Read the emitter's files (its OBJ, its USD region, its prototypes' assets) and check
        what needs them. An emitter on a source instancer without a ``count`` emits every shown
        instance (each body one instance)."""
        if self.shape == "mesh":
            vertices, faces, digest = read_obj(self.mesh, f"{key}.mesh")
            found.add(self.mesh, [self.mesh], digest)
            self._mesh = (vertices, faces)
            try:
                self._make_bodies()
            except LightfallError as e:
                k, _, text = str(e).partition(": ")
                raise LightfallError(f"{key}.{'mesh' if k == 'mesh' else k}: {text}") from None
        if self.region.kind == "usd":
            self.region._resolve(f"{key}.region", found)
            have = self.region.source.count
            if have is not None and "count" not in self.model_fields_set and self.region.source.what == "instances":
                self.count = int(have)
                self._release_span(lambda text, at: LightfallError(f"{key}.{at}: {text}"))
            if have is not None and self.count > have:
                raise LightfallError(f"{key}.count: {self.count} must be <= {have}, the {self.region.source.what} of "
                                     f"{self.region.prim or 'the default prim'} (each body is one of them)")
        for i, a in enumerate(self.prototype.asset):
            k = f"{key}.prototype.asset" + (f"[{i}]" if len(self.prototype.asset) > 1 else "")
            found.usd(a, k)

    def _body_at(self, pick) -> Body:
        kw: dict[str, Any] = {}
        if self.shape == "mesh":
            kw = dict(vertices=self._mesh[0] * pick(self.scale), faces=self._mesh[1])
        else:
            for k in SHAPE_SIZES[self.shape]:
                kw[k] = pick(getattr(self, k))
            kw["thickness"] = pick(self.thickness)
        return make_body(self.shape, density=None if self.density is None else pick(self.density),
                         mass=None if self.mass is None else pick(self.mass), **kw)

    def check_falls(self, fluid: Fluid) -> None:
        """Raise unless the emitter's lightest body is denser than ``fluid``: the smallest
        density, or the smallest mass in the largest volume."""
        if self.density is not None:
            check_heavier(self.density.lo, fluid)
            return
        b = self.body
        if self.shape == "mesh":
            ratio = (self.scale.hi / self.scale.nominal) ** 3
        else:
            ratio = self.thickness.hi / self.thickness.nominal
            for k in SHAPE_SIZES[self.shape]:
                v = getattr(self, k)
                ratio *= (v.hi / v.nominal) ** (2 if self.shape == "disk" else 1)
        check_heavier_mass(self.mass.lo, b.volume * ratio, fluid)

    @property
    def body(self) -> Body:
        """The nominal body (every size at the middle of its range)."""
        return _resolved(self, "_body")

    @property
    def mesh_path(self) -> Path | None:
        """The OBJ file of a mesh body (absolute), else None."""
        return self.mesh

    @property
    def chord(self) -> Variation:
        """The chord L (m): the diameter of a disk, the width of other flat shapes."""
        if self.shape == "disk":
            return self.diameter
        if self.shape == "mesh":
            return self.scale.scaled(self.body.chord / self.scale.nominal)
        return self.width

    @property
    def span(self) -> Variation:
        """The long in-plane size (m)."""
        if self.shape == "disk":
            return self.diameter
        if self.shape == "mesh":
            return self.scale.scaled(self.body.length / self.scale.nominal)
        return self.length


def _emitter_list(v):
    if isinstance(v, dict):
        raise fail("is a single table; write each emitter as [[emitter]] (double brackets)")
    if isinstance(v, (list, tuple)) and not v:
        raise fail("none given; at least one [[emitter]] table is required")
    if not isinstance(v, (list, tuple)):
        raise fail(f"{fmt(v)} is not a list of [[emitter]] tables")
    return v


# ----------------------------------------------------------------------------------------------
# [wind], [output]


def _files(v):
    return [v] if isinstance(v, str) else v


class VolumeConfig(Config):
    """The user's wind: a velocity volume (``[wind] volume``), lightfall.shot.wind.WindVolume."""

    #: A .nvdb (vec3 grids) or .npz file, or a list of them: a time sequence, ``interval`` apart.
    file: Annotated[tuple[FilePath, ...], BeforeValidator(_files), Field(min_length=1)] = Field(
        json_schema_extra={"missing": "a .nvdb or .npz file (or a list of them) is required"})
    #: Factor on its velocities (dimensionless; negative reverses them).
    scale: Number = Field(1.0, ge=-1e3, le=1e3)
    #: Where the file's origin sits (m, internal frame).
    offset: Vector(3, ge=-MAX_DISTANCE, le=MAX_DISTANCE) = (0.0, 0.0, 0.0)
    #: Up axis of the file (Houdini: Y).
    up_axis: choice("Y", "Z", case=str.upper) = "Z"
    #: Metres per unit of the file's positions and velocities.
    meters_per_unit: Number = Field(1.0, ge=1e-6, le=1e6)
    #: Time between a sequence's samples (s); the last is held.
    interval: Number = Field(0.0, ge=0.0, le=MAX_TIME)
    #: true: added to lightfall's own fBm wind (the [wind] keys); false: the volume alone.
    add_to_fbm: Annotated[bool, Field(strict=True)] = False

    _grids: list | None = PrivateAttr(None)

    @field_validator("file")
    @classmethod
    def _suffixes(cls, v):
        for f in v:
            if f.suffix.lower() not in VOLUME_SUFFIXES:
                raise fail(f"{f.name!r} is not a wind volume; allowed: {', '.join(VOLUME_SUFFIXES)}")
        return v

    @property
    def grids(self) -> list:
        """The volume's time samples as read (lightfall.shot.wind.VolumeGrid), after :func:`resolve`."""
        return _resolved(self, "_grids")


class WindTable(WindParameters):
    """The ``[wind]`` table: :class:`lightfall.shot.wind.WindParameters` (the wind's every default
    and range) plus ``enabled``, ``seed_offset`` and the user's ``volume``."""

    #: A velocity volume from a file (None: lightfall's fBm wind only); with one, ``speed``
    #: defaults to 0 (the fBm field only where ``volume.add_to_fbm`` and a speed are given).
    volume: VolumeConfig | None = None

    @model_validator(mode="before")
    @classmethod
    def _volume_alone(cls, v):
        if isinstance(v, dict) and v.get("volume") is not None and "speed" not in v:
            v = {**v, "speed": 0.0}
        return v

    #: false: no wind (as if the table were absent).
    enabled: Annotated[bool, Field(strict=True)] = True
    #: Added to the scene seed for the wind field's random phases.
    seed_offset: StrictInteger = Field(0, ge=0, le=MAX_SEED)

    def settings(self, scene_seed: int, **changes) -> WindSettings:
        """The :class:`lightfall.shot.wind.WindSettings` of this table for a scene seed, with
        ``changes`` to its fields."""
        fields = {k: getattr(self, k) for k in WindParameters.model_fields}
        return WindSettings(**{**fields, **changes}, seed=(int(scene_seed) + self.seed_offset) % (2**63))


def _wind(v):
    if isinstance(v, str) and v.strip().lower() in ("off", "none"):
        return None
    if not isinstance(v, (dict, WindTable)):
        raise fail(f"{fmt(v)} is not allowed; allowed: \"off\" or a [wind] table")
    return v


#: The built-in per-instance primvars ``[output] primvars`` may ask for.
BUILTIN_PRIMVARS = ("age", "landed", "random", "regime", "primitive", "size")


def _primvar_name(v: str) -> str:
    if not _IDENTIFIER.match(v) or v in BUILTIN_PRIMVARS + ("displayColor", "displayOpacity"):
        raise fail(f"{fmt(v)} is not allowed as a primvar name; an identifier (letters, digits, underscores) "
                   f"other than {', '.join(BUILTIN_PRIMVARS)}, displayColor, displayOpacity is required")
    return v


def _builtin_primvars(v: tuple) -> tuple:
    bad = [x for x in v if x not in BUILTIN_PRIMVARS]
    if bad:
        raise fail(f"{fmt(bad[0])} is not allowed; allowed: {', '.join(BUILTIN_PRIMVARS)}")
    return tuple(dict.fromkeys(v))


def _root_path(v: str) -> str:
    parts = v.split("/")
    if len(parts) < 2 or parts[0] != "" or not all(_IDENTIFIER.match(q) for q in parts[1:]):
        raise fail(f"{fmt(v)} is not an absolute prim path; \"/Name\" or \"/a/b/c\" (identifiers) is required")
    return v


class OutputTable(Config):
    """Defaults for ``lightfall run`` (the command line overrides them): the ``[output]`` table."""

    #: ``usdc`` (crate, streamed) or ``usda`` (text, held in memory until the end); default from
    #: the path's suffix, else usdc.
    format: choice("usdc", "usda") | None = None
    #: Output file (relative paths are relative to the current directory; default <name>.<format>).
    path: Text | None = None
    #: USD writer processes: 1 writes one file; W > 1 writes the frames as value clips in
    #: parallel into ``<stem>.clips.<tag>/`` beside the output (see :mod:`lightfall.output.clips`).
    writers: Integer = Field(1, ge=1, le=MAX_WRITERS)
    #: Frames per value clip when ``writers > 1``.
    frames_per_clip: Integer = Field(FRAMES_PER_CLIP, ge=1, le=10_000)
    #: Time samples per frame across the shutter, frame -1/4 .. +1/4 (1: the frame; 2: its
    #: ends; 3: ends and middle), each simulated at its own time (docs/design.md §12).
    motion_samples: Integer = Field(1, ge=1, le=3)
    #: Write ``accelerations`` (from the velocities simulated a quarter frame either side of each
    #: sample); default: with motion_samples > 1.
    accelerations: bool | None = None
    #: Prim path the instancers are written under (``<root>/<emitter>``); its first prim is the
    #: layer's defaultPrim.
    root: Annotated[str, AfterValidator(_root_path)] = "/World"
    #: Model kind of the root prim (its ancestors are groups).
    kind: choice("assembly", "group") = "assembly"
    #: Built-in per-instance primvars written (of BUILTIN_PRIMVARS).
    primvars: Annotated[tuple[str, ...], AfterValidator(lambda v: _builtin_primvars(v))] = ()

    @model_validator(mode="after")
    def _format_of_path(self):
        if self.path is not None:
            suffix = Path(self.path).suffix.lower()
            if suffix not in (".usd", ".usda", ".usdc"):
                raise fail(f"{fmt(str(self.path))} does not end in .usdc, .usda or .usd", at="path")
            if self.format is None and suffix in (".usda", ".usdc"):
                self.format = suffix[1:]
            elif suffix in (".usda", ".usdc") and suffix[1:] != self.format:
                raise fail(f"{fmt(str(self.path))} does not match output.format {self.format!r}; use a "
                           f".{self.format} or .usd file", at="path")
        self.format = self.format or "usdc"
        return self


# ----------------------------------------------------------------------------------------------
# The scene


class Scene(Config):
    """A whole scene: timing, fluid, emitters, wind and output defaults. The ``[scene]``
    table's keys are attributes of the scene itself (``scene.fps``, ``scene.frames``, ...)."""

    #: The ``[scene]`` table.
    table: SceneTable = Field(default_factory=dict, alias="scene", validate_default=True)
    #: The fluid the bodies fall in.
    fluid: FluidSpec = Field("air", validate_default=True)
    #: Emitters in file order: bodies of emitter e follow those of emitters < e.
    emitters: Annotated[tuple[Emitter, ...], BeforeValidator(_emitter_list)] = Field(
        default_factory=tuple, alias="emitter", validate_default=True)
    #: The wind, or None for still fluid.
    wind: Annotated[WindTable | None, BeforeValidator(_wind)] = None
    #: Static collider meshes, in file order.
    colliders: tuple[ColliderConfig, ...] = Field(default_factory=tuple, alias="collider")
    #: How landed bodies pile up and move again (lightfall.scene.pile).
    pile: PileConfig = Field(default_factory=dict, validate_default=True)
    #: Output defaults.
    output: OutputTable = Field(default_factory=dict, validate_default=True)
    #: Round turbulent jets of the carrier air (``[[jet]]`` tables, lightfall.scene.launch), in file order.
    jets: Annotated[tuple[JetConfig, ...], AfterValidator(check_jets)] = Field(default_factory=tuple, alias="jet")

    _source: str = PrivateAttr("<scene>")
    #: Asset file (absolute path) -> SHA-256 of its content, filled by :func:`resolve`.
    _digests: dict | None = PrivateAttr(None)
    _inputs: tuple | None = PrivateAttr(None)
    _asset_bytes: int = PrivateAttr(0)

    @model_validator(mode="after")
    def _whole_scene(self, info: ValidationInfo):
        self._source = (info.context or {}).get("source", "<scene>")
        lines = []
        seen: dict[str, int] = {}
        for i, e in enumerate(self.emitters):
            if e.name is None:
                e.name = f"emitter_{i}"
            if e.name in seen:
                lines.append(f"emitter[{i}].name: {e.name!r} is already the name of emitter[{seen[e.name]}]; "
                             "emitter names must be unique")
            seen.setdefault(e.name, i)
            if e.shape != "mesh":  # a mesh body's volume is known once its file is read (resolve)
                try:
                    e.check_falls(self.fluid)
                except LightfallError as err:
                    lines.append(f"emitter[{i}].{err}")
        if len(self.emitters) > MAX_EMITTERS:
            lines.append(f"emitter: {len(self.emitters)} [[emitter]] tables; at most {MAX_EMITTERS} are allowed "
                         "(every body id must fit the simulator's 32-bit ids)")
        if self.total_count > MAX_COUNT:
            lines.append(f"emitter: {self.total_count} bodies in all must be <= {MAX_COUNT} (the most lightfall "
                         "accepts per scene)")
        if lines:
            raise PydanticCustomError("lightfall", "{message}", {"message": "; ".join(lines), "lines": lines})
        if self.wind is not None and not self.wind.enabled:
            self.wind = None
        self.output.path = Path(self.output.path or f"{self.name}.{self.output.format}")
        return self

    source = property(lambda self: self._source, doc="Where the scene was read from (for messages).")
    resolved = property(lambda self: self._digests is not None, doc="Whether :func:`resolve` read its assets.")
    asset_bytes = property(lambda self: self._asset_bytes,
                           doc="Host memory (bytes) the assets :func:`resolve` read take (lightfall.shot.assets.check_memory).")
    asset_digests = property(lambda self: dict(_resolved(self, "_digests")),
                             doc="Every asset file the scene reads (absolute path) -> SHA-256 of its content.")

    @property
    def input_files(self) -> tuple[Path, ...]:
        """Every file the scene reads: its assets and every file their USD composition opens
        (after :func:`resolve`); an output must never name one."""
        return tuple(_resolved(self, "_inputs"))
    name = property(lambda self: self.table.name, doc="Name (default: the file's stem).")
    fps = property(lambda self: self.table.fps, doc="Frames per second.")
    frames = property(lambda self: self.table.frames, doc="Frames written; frame k is at t = k / fps (s).")
    start_frame = property(lambda self: self.table.start_frame, doc="USD time code of frame 0.")
    substeps = property(lambda self: self.table.substeps, doc="Simulator steps per frame.")
    seed = property(lambda self: self.table.seed, doc="Seed of every random draw.")
    up_axis = property(lambda self: self.table.up_axis, doc="Up axis of the USD output (Y or Z).")
    meters_per_unit = property(lambda self: self.table.meters_per_unit, doc="Metres per USD unit of the output.")
    ground_height = property(lambda self: self.table.ground_height, doc="Height of the ground plane (m, z).")

    @property
    def dt(self) -> float:
        """Simulation time step (s): one substep."""
        return 1.0 / (self.fps * self.substeps)

    @property
    def duration(self) -> float:
        """Time of the last frame (s)."""
        return (self.frames - 1) / self.fps

    @property
    def end_frame(self) -> int:
        """USD time code of the last frame."""
        return self.start_frame + self.frames - 1

    @property
    def total_count(self) -> int:
        """Bodies over all emitters."""
        return sum(e.count for e in self.emitters)

    @property
    def emitter_offsets(self) -> tuple[int, ...]:
        """Row ranges of the whole population: emitter e's bodies are rows
        ``offsets[e] .. offsets[e + 1] - 1`` (their ids are :meth:`emitter_ids`)."""
        out = [0]
        for e in self.emitters:
            out.append(out[-1] + e.count)
        return tuple(out)

    def emitter_ids(self, e: int) -> np.ndarray:
        """Body ids of emitter ``e`` (int64): ``e * ID_STRIDE + i`` for i = 0 .. count - 1."""
        return e * ID_STRIDE + np.arange(self.emitters[e].count, dtype=np.int64)

    @property
    def body_ids(self) -> np.ndarray:
        """Every body id of the scene (int64), emitters in file order."""
        return np.concatenate([self.emitter_ids(e) for e in range(len(self.emitters))])


# ----------------------------------------------------------------------------------------------
# Resolving: the one step that reads the scene's files


def _resolved(model, attr: str):
    value = getattr(model, attr)
    if value is None:
        raise LightfallError(f"{type(model).__name__}: its files are not read yet; lightfall.scene.schema.resolve(scene) "
                             "reads them")
    return value


def check_source(src, key: str, path: Path) -> None:
    """What a body needs of a USD source it starts on: finite points within reach, a mesh with
    area to draw points from."""

    if isinstance(src, SourceMesh):
        check_points(src.vertices, key, path, "mesh")
        t = np.asarray(src.triangles, dtype=np.int64)
        if not len(t):
            raise LightfallError(f"{key}: {str(path)!r} mesh has no faces to emit from; a mesh with area is required")
        v = src.vertices
        area = 0.5 * np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1).sum()
        if not area > 0:
            raise LightfallError(f"{key}: {str(path)!r} mesh has zero area; a mesh with area is required to emit from")
    elif hasattr(src, "points"):
        check_points(src.points, key, path, "points")


class _Found:
    """What :func:`resolve` read: each asset's digest and every file the scene reads."""

    def __init__(self):
        self.digests: dict[Path, str] = {}
        self.inputs: list[Path] = []

    def add(self, asset: Path, files, digest: str) -> None:
        self.digests[asset] = digest
        self.inputs += [Path(f) for f in files]

    def usd(self, asset: Path, key: str) -> None:
        layers = usd_layers(asset, key)
        self.add(asset, layers, usd_digest(layers, key))


def resolve(scene: Scene) -> Scene:
    """Read every file the (validated, pure-data) ``scene`` names, once, each bounded and
    checked before it is allocated (lightfall.shot.assets): the terrain and collider meshes, the
    emitters' OBJ meshes, USD sources and prototype assets, the wind volume's grids; then
    check what needs them (a mesh body's sizes and weight, a source's count and units). Each
    asset's content digest is kept (:attr:`Scene.asset_digests`, the farm's stamps cover it).
    Raises :class:`SceneError` listing the problems, one line each. Returns ``scene``."""
    found, lines = _Found(), []
    with memory_budget() as budget:
        _resolve_into(scene, found, lines)
    if lines:
        raise SceneError(lines)
    scene._digests = found.digests
    scene._inputs = tuple(dict.fromkeys(found.inputs))
    scene._asset_bytes = int(budget.used)
    return scene


def _resolve_into(scene: Scene, found: "_Found", lines: list[str]) -> None:
    """Read each of the scene's assets into ``found``; each problem appended to ``lines``."""

    def attempt(key, fn):
        try:
            fn()
        except LightfallError as e:
            lines.append(f"{scene.source}: {e}" if not str(e).startswith(f"{scene.source}: ") else str(e))

    if scene.table.ground is not None:
        attempt("scene.ground", lambda: scene.table.ground._resolve("scene.ground", found))
    for i, c in enumerate(scene.colliders):
        attempt(f"collider[{i}]", lambda c=c, i=i: c._resolve(f"collider[{i}]", found))
    for i, e in enumerate(scene.emitters):
        key = f"emitter[{i}]"
        before = len(lines)
        attempt(key, lambda e=e, key=key: e._resolve(key, found))
        if len(lines) > before:
            continue
        if e.shape == "mesh":
            attempt(key, lambda e=e, key=key: _prefixed(key, lambda: e.check_falls(scene.fluid)))
        src = e.region.source if e.region.kind == "usd" else None
        if src is not None and getattr(src, "prototypes", None) and (
                src.up_axis != scene.up_axis or not math.isclose(src.meters_per_unit, scene.meters_per_unit)):
            # the detach layer and the output compose in one stage: one up axis and unit
            lines.append(f"{scene.source}: {key}.region.asset: {src.asset.name} is {src.up_axis}-up at "
                         f"{fmt(src.meters_per_unit)} m a unit, the output {scene.up_axis}-up at "
                         f"{fmt(scene.meters_per_unit)}; set [scene] up_axis = \"{src.up_axis}\" and meters_per_unit "
                         f"= {fmt(src.meters_per_unit)} so that the output composes with the source")
    volume = scene.wind.volume if scene.wind is not None else None
    if volume is not None:
        def read_volume():
            grids = []
            for f in volume.file:
                g, digest = read_volume_file(f, "wind.volume.file", scale=volume.scale,
                                             meters_per_unit=volume.meters_per_unit)
                found.add(f, [f], digest)
                grids += g
            volume._grids = grids

        attempt("wind.volume", read_volume)


def detach_layer_path(output: str | Path, emitter: str) -> Path:
    """The layer beside ``output`` that hides an emitter's detached source instances:
    ``<output stem>.<emitter>.detach.usda``."""
    output = Path(output)
    return output.with_name(f"{output.stem}.{emitter}.detach.usda")


def check_output(scene: Scene, output: str | Path, scene_file: str | Path | None = None, *,
                 key: str = "output") -> None:
    """Refuse, in one line, an ``output`` (or a detach layer written beside it) that is a file
    the (resolved) ``scene`` reads, or the scene file itself: a write would destroy the user's
    own data (lightfall.shot.assets.check_not_input)."""
    inputs = list(scene.input_files) + ([Path(scene_file)] if scene_file is not None else [])
    written = [Path(output)] + [detach_layer_path(output, e.name) for e in scene.emitters if e.region.kind == "usd"]
    for w in written:
        check_not_input(w, inputs, key)


def _prefixed(key: str, fn) -> None:
    try:
        fn()
    except LightfallError as e:
        raise LightfallError(f"{key}.{e}") from None


# ----------------------------------------------------------------------------------------------
# Reading


def parse_scene(doc: dict, source: str = "<scene>", *, base_dir: str | Path | None = None,
                overridden=(), read_assets: bool = True) -> Scene:
    """Validate a parsed TOML document and build the :class:`Scene`.

    ``source`` names the file in messages; relative asset and mesh paths are resolved against
    ``base_dir`` (default: the directory of ``source``). Raises :class:`SceneError` listing
    every problem, one per line. ``overridden`` lists key paths that came from overrides, or
    maps them to how they were given (``"--frames"``); their messages say so. The scene is then
    read by :func:`resolve` unless ``read_assets`` is false: pure data then."""
    if base_dir is None:
        base_dir = Path(source).parent if source and not source.startswith("<") else Path.cwd()
    if not isinstance(doc, dict):
        raise SceneError([f"{source}: not a table of sections"])
    try:
        scene = Scene.model_validate(doc, context={"source": source, "base_dir": Path(base_dir)})
    except ValidationError as e:
        raise SceneError(problems(e, Scene, source, overridden)) from None
    except RecursionError:
        raise SceneError([f"{source}: nested too deeply; a scene is a few levels of tables and lists"]) from None
    return resolve(scene) if read_assets else scene


def _apply_overrides(doc: dict, overrides: dict) -> set[str]:
    """Set dotted key paths (``"scene.frames"``) or nested tables of ``overrides`` in ``doc``."""
    done: set[str] = set()

    def flat(d, prefix=""):
        for k, v in d.items():
            key = f"{prefix}.{k}" if prefix else str(k)
            if isinstance(v, dict) and v:
                yield from flat(v, key)
            else:
                yield key, v

    for key, value in flat(overrides):
        if value is None:
            continue
        parts = key.split(".")
        node = doc
        for part in parts[:-1]:
            if part not in node:
                node[part] = {}
            node = node[part]
            if not isinstance(node, dict):  # the file's own value is not a table: validation says so
                break
        else:
            node[parts[-1]] = value
        if not isinstance(node, dict):
            continue
        done.add(key)
        if key == "scene.frames":
            node.pop("duration", None)
        elif key == "scene.duration":
            node.pop("frames", None)
        elif key == "output.format" and "path" in node and "output.path" not in dict(flat(overrides)):
            node.pop("path", None)  # the file's own path would contradict the new format
    return done


def load_scene(path: str | Path, overrides: dict | None = None, *, given_as: dict | None = None) -> Scene:
    """Read and validate a scene file; ``overrides`` (e.g. ``{"scene.frames": 10,
    "scene.seed": 3, "output.format": "usda"}``) replace keys of the file before validation.
    A problem with an override says so, naming it by ``given_as[key]`` (e.g. ``"--frames"``)
    where given."""
    source = str(path)
    p = Path(path)
    if not p.is_file():
        raise SceneError([f"{source}: no such scene file; a TOML scene file is required"])
    try:
        doc = tomllib.loads(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError as e:
        raise SceneError([f"{source}: not UTF-8 text ({e.reason} at byte {e.start}); a TOML file is required"]) from None
    except tomllib.TOMLDecodeError as e:
        raise SceneError([f"{source}: invalid TOML: {e}"]) from None
    except RecursionError:
        raise SceneError([f"{source}: invalid TOML: nested too deeply; a scene is a few levels of tables and "
                          "lists"]) from None
    except OSError as e:
        raise SceneError([f"{source}: cannot be read: {e.strerror}"]) from None
    overridden = _apply_overrides(doc, overrides) if overrides else set()
    names = given_as or {}
    return parse_scene(doc, source, base_dir=p.parent,
                       overridden={key: names.get(key, "an override") for key in overridden})


def scaled(scene: Scene, factor: float) -> Scene:
    """The scene with every emitter's count multiplied by ``factor`` (rounded, at least 1);
    rate emitters scale their rate too, so their release spans the same time. Body i of an
    emitter keeps its id, its draws and its release time: the scaled scene's bodies are the
    first ones of each emitter of the full scene, on the same paths."""
    if isinstance(factor, bool) or not isinstance(factor, (int, float)) or not math.isfinite(factor) or factor <= 0:
        raise LightfallError(f"count-scale: {factor!r} must be a finite number > 0")
    emitters = []
    for e in scene.emitters:
        x = e.count * factor  # a float: inf past float64's range
        if not x <= MAX_COUNT:
            raise LightfallError(f"count-scale: {factor:g} makes emitter {e.name!r} {x:.6g} bodies; at most "
                                 f"{MAX_COUNT} per emitter are allowed")
        n = max(1, int(round(x)))
        have = e.region.source.count if e.region.kind == "usd" else None
        if have is not None and n > have:
            raise LightfallError(f"count-scale: {factor:g} makes emitter {e.name!r} {n} bodies; its source has "
                                 f"{have} {e.region.source.what} (each body is one of them)")
        release = e.release
        if release.kind == "rate":
            release = release.model_copy(update={"rate": release.rate * n / e.count})
        emitters.append(e.model_copy(update={"count": n, "release": release}))
    total = sum(e.count for e in emitters)
    if total > MAX_COUNT:
        raise LightfallError(f"count-scale: {factor:g} makes {total} bodies; at most {MAX_COUNT} are allowed")
    return scene.model_copy(update={"emitters": tuple(emitters)})
