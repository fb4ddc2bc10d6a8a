"""Scene files (TOML): what falls, from where, when, in which fluid and wind (SPEC sections 1, 2, 8).

A scene file has five sections; every key, its unit and its default is listed in
:data:`SCHEMA` (and documented in the bundled ``scenes/*.toml``)::

    [scene]      name, fps, frames | duration, start_frame, substeps, seed, up_axis,
                 meters_per_unit, ground_height
    fluid        "air" | "water"  or  [fluid] preset, density, viscosity
    [[emitter]]  one table per emitter (at least one): name, shape, sizes, thickness,
                 density | mass, count, region, release, prototype, color, re, i_star,
                 regime, markov
    [wind]       (optional; absent, "off" or enabled = false: no wind) speed, reference_height,
                 direction, z0, cells, cell_size, orientation_noise, evolution_period,
                 time_slices, oversample, release_height, origin, seed_offset
    [output]     format, path, writers, frames_per_clip

Coordinates in a scene file are lightfall's internal frame (SPEC section 1): metres, **z up**,
whatever ``up_axis`` says; ``up_axis`` and ``meters_per_unit`` only change how the USD output
is written. Every size parameter of an emitter is a number or a ``[min, max]`` range from which
each body draws its own value uniformly (see :mod:`lightfall.population`).

Validation reports every problem of a file at once: :func:`parse_scene` raises one
:class:`SceneError` (a :class:`~lightfall.errors.LightfallError`) whose message has one line per
problem, each naming the file, the key path (emitters are numbered from 0 in file order,
``emitter[1]`` is the second ``[[emitter]]`` table), the value and what is allowed::

    scenes/x.toml: emitter[1].thickness: -0.0003 must be > 0
    scenes/x.toml: emitter[0].thicknes: unknown key; did you mean 'thickness'?
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re as _re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lightfall.bodies import FLUIDS, SHAPES, Body, Fluid, check_heavier, make_body, make_fluid, read_obj
from lightfall.errors import LightfallError
from lightfall.phase import Regime

#: Largest number of bodies of one emitter, and of a whole scene.
MAX_COUNT = 50_000_000

UP_AXES = ("Y", "Z")
FORMATS = ("usdc", "usda")
REGION_KINDS = ("point", "box", "disc", "ellipsoid")

#: USD prim names: an identifier (letters, digits, underscores; not starting with a digit).
_IDENTIFIER = _re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")

#: The keys each table accepts (used for unknown-key suggestions).
SCHEMA: dict[str, tuple[str, ...]] = {
    "": ("scene", "fluid", "emitter", "wind", "output"),
    "scene": ("name", "fps", "frames", "duration", "start_frame", "substeps", "seed", "up_axis",
              "meters_per_unit", "ground_height"),
    "fluid": ("preset", "density", "viscosity"),
    "emitter": ("name", "shape", "diameter", "length", "width", "mesh", "scale", "thickness", "density",
                "mass", "count", "region", "release", "prototype", "color", "re", "i_star", "regime",
                "markov"),
    "region": ("kind", "center", "size", "radius", "radii"),
    "release": ("at", "start", "end", "rate"),
    "prototype": ("asset", "prim", "scale"),
    "color": ("min", "max", "palette", "weights"),
    "markov": ("matrix", "initial"),
    "wind": ("enabled", "speed", "reference_height", "direction", "z0", "cells", "cell_size", "orientation_noise",
             "evolution_period", "time_slices", "oversample", "release_height", "origin", "seed_offset"),
    "output": ("format", "path", "writers", "frames_per_clip"),
}

#: Which size keys each shape takes (besides thickness, density | mass).
SHAPE_SIZES = {
    "disk": ("diameter",),
    "ellipse": ("length", "width"),
    "rectangle": ("length", "width"),
    "leaf": ("length", "width"),
    "mesh": ("mesh", "scale"),
}


class SceneError(LightfallError):
    """Every problem found in one scene file; ``problems`` holds them, one line each."""

    def __init__(self, problems: list[str]):
        super().__init__("\n".join(problems))
        #: One line per problem: ``<file>: <key path>: <value> <what is allowed>``.
        self.problems = list(problems)


# ----------------------------------------------------------------------------------------------
# Data


@dataclass(frozen=True)
class Variation:
    """A per-body quantity: each body draws ``lo + u (hi - lo)`` with u uniform in [0, 1)."""

    #: Smallest value (SI unit of the quantity).
    lo: float
    #: Largest value; equal to ``lo`` for a constant.
    hi: float

    @property
    def nominal(self) -> float:
        """The middle of the range: the emitter's representative value."""
        return 0.5 * (self.lo + self.hi)

    @property
    def is_constant(self) -> bool:
        return self.lo == self.hi

    def scaled(self, factor: float) -> "Variation":
        return Variation(self.lo * factor, self.hi * factor)


@dataclass(frozen=True)
class Region:
    """Where an emitter's bodies start (internal frame: m, z up)."""

    #: ``point``, ``box`` (axis-aligned), ``disc`` (horizontal, at the centre's height) or
    #: ``ellipsoid`` (a tree canopy; a sphere when given one radius).
    kind: str
    #: Centre (m).
    center: tuple[float, float, float]
    #: Half sizes along x, y, z (m): box size / 2, disc (r, r, 0), ellipsoid radii, point 0.
    half_extents: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def lowest(self) -> float:
        """Height of the region's lowest point (m)."""
        return self.center[2] - self.half_extents[2]


@dataclass(frozen=True)
class Release:
    """When an emitter's bodies are released (s from the scene start, t = 0 at the first frame)."""

    #: ``at`` (all at ``start``), ``interval`` (uniform in [start, end]) or ``rate``
    #: (body k of the emitter at start + k / rate).
    kind: str
    #: First release time (s).
    start: float = 0.0
    #: Last release time for ``interval`` (s); equals ``start`` for ``at``; unused for ``rate``.
    end: float = 0.0
    #: Bodies per second for ``rate``.
    rate: float | None = None

    def last(self, count: int) -> float:
        """Time (s) the last of ``count`` bodies is released."""
        if self.kind == "rate":
            return self.start + (count - 1) / self.rate
        return self.end


@dataclass(frozen=True)
class PrototypeConfig:
    """What each instance draws: the shape's own built-in mesh, or referenced USD assets."""

    #: ``builtin`` or ``asset``.
    kind: str = "builtin"
    #: Absolute paths of the referenced assets (one prototype each; bodies pick one uniformly).
    assets: tuple[Path, ...] = ()
    #: Prim path inside each asset (None: the asset's defaultPrim).
    prim: str | None = None
    #: Scale applied to the asset so that it is unit-sized in the body frame (x span, y chord).
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)

    @property
    def count(self) -> int:
        """Number of prototypes of the emitter."""
        return len(self.assets) if self.kind == "asset" else 1


@dataclass(frozen=True)
class ColorConfig:
    """Per-body display colour (linear RGB in [0, 1])."""

    #: ``constant`` (one colour), ``range`` (each channel uniform between colors[0] and
    #: colors[1]) or ``palette`` (one of ``colors``, chosen with ``weights``).
    kind: str
    colors: tuple[tuple[float, float, float], ...]
    #: Palette weights (normalised to sum 1); None for equal weights.
    weights: tuple[float, ...] | None = None


DEFAULT_COLOR = ColorConfig("constant", ((0.7, 0.7, 0.7),))


@dataclass(frozen=True)
class MarkovConfig:
    """A Markov chain of primitive motions replacing the default (SPEC section 6); stored as
    given, validated by the simulator."""

    #: 6 x 6 transition matrix, rows and columns L1..L6 (SD, PT, TC, PF, TH, PS).
    matrix: tuple[tuple[float, ...], ...] | None = None
    #: Initial distribution over L1..L6.
    initial: tuple[float, ...] | None = None


@dataclass(frozen=True)
class Emitter:
    """One kind of body released from one region."""

    #: Position in the file (0-based): bodies of emitter e follow those of emitters < e.
    index: int
    #: USD-safe identifier: the instancer is written at ``/World/<name>``.
    name: str
    #: One of :data:`lightfall.bodies.SHAPES`.
    shape: str
    #: Number of bodies.
    count: int
    #: Thickness h (m); None for a mesh read from a file (its V/S is used).
    thickness: Variation | None
    #: Density (kg/m^3), or None when ``mass`` is given.
    density: Variation | None
    #: Mass per body (kg), or None when ``density`` is given.
    mass: Variation | None
    #: Where the bodies start.
    region: Region
    #: When they are released.
    release: Release
    #: The nominal body (every size at the middle of its range), validated by make_body.
    body: Body = field(repr=False)
    #: Disk diameter (m).
    diameter: Variation | None = None
    #: Long in-plane size (m) of ellipse, rectangle, leaf.
    length: Variation | None = None
    #: Short in-plane size, the chord (m), of ellipse, rectangle, leaf.
    width: Variation | None = None
    #: Uniform scale of a mesh body (dimensionless, 1 = as modelled in metres).
    scale: Variation | None = None
    #: OBJ file of a mesh body (absolute).
    mesh_path: Path | None = None
    #: What each instance draws.
    prototype: PrototypeConfig = PrototypeConfig()
    #: Per-body display colour.
    color: ColorConfig = DEFAULT_COLOR
    #: Override of the Reynolds number (SPEC section 2), or None to compute it.
    re: float | None = None
    #: Override of I* in the classifier's (disk-equivalent) convention, or None.
    i_star: float | None = None
    #: Override of the main regime, or None to classify.
    regime: Regime | None = None
    #: Override of the Markov chain, or None for the default.
    markov: MarkovConfig | None = None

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


@dataclass(frozen=True)
class WindConfig:
    """The wind (SPEC section 7): a log-law mean profile plus fBm fluctuations on a 2D grid.
    The fields (but ``seed_offset``) and defaults are those of
    :class:`lightfall.wind.WindSettings`; :meth:`settings_kwargs` gives its arguments."""

    #: Mean wind speed (m/s) at ``reference_height``.
    speed: float
    #: Height (m) at which ``speed`` is given.
    reference_height: float = 2.0
    #: Direction the wind blows toward (degrees, counter-clockwise from +x; 180 = toward -x).
    direction: float = 0.0
    #: Roughness length z0 (m) of the log law; the mean wind is 0 below it.
    z0: float = 0.3
    #: Grid nodes (nx, ny) of the shared periodic 2D grid.
    cells: tuple[int, int] = (128, 128)
    #: Node spacing (m).
    cell_size: float = 0.5
    #: W of Eq. 19: the largest extra tilt (rad) the wind gives a body.
    orientation_noise: float = 0.0
    #: Period (s) after which the turbulence (moving with the wind) repeats.
    evolution_period: float = 60.0
    #: Time slices synthesised over one evolution period.
    time_slices: int = 32
    #: Fine nodes per grid cell of the stored slices.
    oversample: int = 2
    #: Height h0 (m) the grid holds the wind at (Eq. 18); None: ``reference_height``.
    release_height: float | None = None
    #: World position (x, y) of grid node (0, 0) (m).
    origin: tuple[float, float] = (0.0, 0.0)
    #: Added to the scene seed for the wind field's random phases.
    seed_offset: int = 0

    def settings_kwargs(self, scene_seed: int) -> dict:
        """Keyword arguments of :class:`lightfall.wind.WindSettings` for a scene seed."""
        kw = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "seed_offset"}
        kw["seed"] = (int(scene_seed) + self.seed_offset) % (2**63)
        return kw


#: Most USD writer processes (``[output] writers``, ``--writers``).
MAX_WRITERS = 64
#: Default frames per value clip when writing in parallel (``writers > 1``).
FRAMES_PER_CLIP = 8


@dataclass(frozen=True)
class OutputConfig:
    """Defaults for ``lightfall run`` (the command line overrides them)."""

    #: ``usdc`` (crate, streamed) or ``usda`` (text, held in memory until the end).
    format: str = "usdc"
    #: Output file (relative paths are relative to the current directory).
    path: Path = Path("out.usdc")
    #: USD writer processes: 1 writes one file; W > 1 writes the frames as value clips in
    #: parallel into ``<stem>.clips.<tag>/`` beside the output (see :mod:`lightfall.usd_writer`).
    writers: int = 1
    #: Frames per value clip when ``writers > 1``.
    frames_per_clip: int = FRAMES_PER_CLIP


@dataclass(frozen=True)
class Scene:
    """A whole scene: timing, fluid, emitters, wind and output defaults."""

    #: Name (default: the file's stem).
    name: str
    #: Where it was read from (for messages).
    source: str
    #: Frames per second.
    fps: float
    #: Number of frames written; frame k (0-based) is at t = k / fps (s).
    frames: int
    #: Simulator steps per frame.
    substeps: int
    #: Seed of every random draw (SPEC section 1).
    seed: int
    #: The fluid the bodies fall in.
    fluid: Fluid
    #: Emitters in file order.
    emitters: tuple[Emitter, ...]
    #: The wind, or None for still fluid.
    wind: WindConfig | None = None
    #: Output defaults.
    output: OutputConfig = OutputConfig()
    #: Up axis of the USD output (``Y`` or ``Z``); the simulation is always z-up.
    up_axis: str = "Y"
    #: Metres per USD unit of the output (0.01: centimetres).
    meters_per_unit: float = 1.0
    #: Height of the ground plane (m, internal z).
    ground_height: float = 0.0
    #: USD time code of frame k = 0 (frame k is written at start_frame + k).
    start_frame: int = 1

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
        """Body id ranges: emitter e holds ids ``offsets[e] .. offsets[e + 1] - 1``."""
        out = [0]
        for e in self.emitters:
            out.append(out[-1] + e.count)
        return tuple(out)


# ----------------------------------------------------------------------------------------------
# Reading


class _Bad:
    """Marker of a value that was wrong (its problem is already recorded)."""

    def __repr__(self):
        return "<bad>"


BAD = _Bad()
_MISSING = object()


def _fmt(value) -> str:
    """A value as the user wrote it (TOML-ish): numbers plain, strings quoted."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        if value.is_integer() and abs(value) < 1e16:
            return str(int(value))
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_fmt(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {_fmt(v)}" for k, v in value.items()) + "}"
    return repr(value)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


class _Problems:
    """Collects problems of one file; ``overridden`` key paths are marked as overrides."""

    def __init__(self, source: str, overridden=()):
        self.source = source
        self.items: list[str] = []
        self.overridden = set(overridden)

    def add(self, path: str, message: str) -> _Bad:
        note = " (given as an override)" if path in self.overridden else ""
        where = f"{path}: " if path else ""
        self.items.append(f"{self.source}: {where}{message}{note}")
        return BAD

    def add_raw(self, message: str) -> _Bad:
        self.items.append(f"{self.source}: {message}")
        return BAD


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


def _check_keys(p: _Problems, table: dict, path: str, schema_key: str) -> None:
    allowed = SCHEMA[schema_key]
    for key in table:
        if key not in allowed and path and key in SCHEMA[""]:
            p.add(_join(path, str(key)), f"unknown key; {key!r} is a top-level key: in TOML every key after a "
                                         f"[{path.split('[')[0]}] header belongs to that table, so write it "
                                         "before the first [table] header (or as its own [table])")
        elif key not in allowed:
            close = difflib.get_close_matches(str(key), allowed, n=1, cutoff=0.6)
            hint = f"did you mean {close[0]!r}?" if close else f"allowed: {', '.join(allowed)}"
            p.add(_join(path, str(key)), f"unknown key; {hint}")


def _table(p: _Problems, parent: dict, key: str, path: str, required: bool = False):
    """A sub-table, {} when absent and optional, BAD when not a table."""
    v = parent.get(key, _MISSING)
    where = _join(path, key)
    if v is _MISSING:
        if required:
            return p.add(where, "missing; a table is required")
        return {}
    if not isinstance(v, dict):
        return p.add(where, f"{_fmt(v)} is not a table; a table {{...}} of keys is required")
    return v


def _number(p: _Problems, table: dict, key: str, path: str, default=_MISSING, *, gt=None, ge=None,
            le=None, required_why: str = "") -> float | None | _Bad:
    v = table.get(key, _MISSING)
    where = _join(path, key)
    if v is _MISSING:
        if default is _MISSING:
            return p.add(where, f"missing; a number is required{required_why}")
        return default
    return _check_number(p, v, where, gt=gt, ge=ge, le=le)


def _check_number(p, v, where, *, gt=None, ge=None, le=None):
    if not _is_number(v):
        return p.add(where, f"{_fmt(v)} is not a number; a finite real number is required")
    x = float(v)
    if not math.isfinite(x):
        return p.add(where, f"{_fmt(v)} is not a finite number; a finite real number is required")
    if gt is not None and not x > gt:
        return p.add(where, f"{_fmt(v)} must be > {_fmt(gt)}")
    if ge is not None and not x >= ge:
        return p.add(where, f"{_fmt(v)} must be >= {_fmt(ge)}")
    if le is not None and not x <= le:
        return p.add(where, f"{_fmt(v)} must be <= {_fmt(le)}")
    return x


def _integer(p: _Problems, table: dict, key: str, path: str, default=_MISSING, *, ge=None, le=None,
             le_why: str = "") -> int | None | _Bad:
    v = table.get(key, _MISSING)
    where = _join(path, key)
    if v is _MISSING:
        if default is _MISSING:
            return p.add(where, "missing; an integer is required")
        return default
    if isinstance(v, float) and v.is_integer() and math.isfinite(v):
        v = int(v)
    if not isinstance(v, int) or isinstance(v, bool):
        allowed = f"an integer >= {ge}" if ge is not None else "an integer"
        return p.add(where, f"{_fmt(v)} is not an integer; {allowed} is required")
    if ge is not None and v < ge:
        return p.add(where, f"{_fmt(v)} must be >= {ge}")
    if le is not None and v > le:
        return p.add(where, f"{_fmt(v)} must be <= {le}{le_why}")
    return v


def _string(p: _Problems, table: dict, key: str, path: str, default=_MISSING, *, choices=None,
            lower: bool = True) -> str | None | _Bad:
    v = table.get(key, _MISSING)
    where = _join(path, key)
    if v is _MISSING:
        if default is _MISSING:
            allowed = f"; allowed: {', '.join(choices)}" if choices else "; a string is required"
            return p.add(where, f"missing{allowed}")
        return default
    if not isinstance(v, str):
        allowed = f"allowed: {', '.join(choices)}" if choices else "a string is required"
        return p.add(where, f"{_fmt(v)} is not a string; {allowed}")
    s = v.strip()
    if choices is not None:
        key_s = s.lower() if lower else s
        canon = {c.lower() if lower else c: c for c in choices}
        if key_s not in canon:
            close = difflib.get_close_matches(key_s, list(canon), n=1, cutoff=0.6)
            hint = f" (did you mean {canon[close[0]]!r}?)" if close else ""
            return p.add(where, f"{_fmt(v)} is not allowed{hint}; allowed: {', '.join(choices)}")
        return canon[key_s]
    return s


def _vector(p: _Problems, table: dict, key: str, path: str, n: int = 3, default=_MISSING, *, gt=None,
            ge=None, le=None) -> tuple[float, ...] | None | _Bad:
    v = table.get(key, _MISSING)
    where = _join(path, key)
    if v is _MISSING:
        if default is _MISSING:
            return p.add(where, f"missing; a list of {n} numbers is required")
        return default
    return _check_vector(p, v, where, n, gt=gt, ge=ge, le=le)


def _check_vector(p, v, where, n, *, gt=None, ge=None, le=None):
    if not isinstance(v, list) or len(v) != n or not all(_is_number(x) for x in v):
        return p.add(where, f"{_fmt(v)} is not a list of {n} numbers; a list of {n} finite numbers is required")
    out = []
    for x in v:
        if not math.isfinite(float(x)):
            return p.add(where, f"{_fmt(v)} contains a non-finite number; finite real numbers are required")
        if gt is not None and not float(x) > gt:
            return p.add(where, f"{_fmt(v)}: every element must be > {_fmt(gt)}")
        if ge is not None and not float(x) >= ge:
            return p.add(where, f"{_fmt(v)}: every element must be >= {_fmt(ge)}")
        if le is not None and not float(x) <= le:
            return p.add(where, f"{_fmt(v)}: every element must be <= {_fmt(le)}")
        out.append(float(x))
    return tuple(out)


def _variation(p: _Problems, table: dict, key: str, path: str, *, required_for: str | None = None,
               default=_MISSING) -> Variation | None | _Bad:
    """A number or a [min, max] range, every value > 0."""
    v = table.get(key, _MISSING)
    where = _join(path, key)
    if v is _MISSING:
        if required_for is not None:
            return p.add(where, f"missing; required for shape {required_for!r}")
        return None if default is _MISSING else default
    if isinstance(v, list):
        if len(v) != 2 or not all(_is_number(x) for x in v):
            return p.add(where, f"{_fmt(v)} is not a number or a [min, max] range of two numbers")
        lo, hi = float(v[0]), float(v[1])
        if not (math.isfinite(lo) and math.isfinite(hi)):
            return p.add(where, f"{_fmt(v)} contains a non-finite number; finite real numbers are required")
        if not (lo > 0 and hi > 0):
            return p.add(where, f"{_fmt(v)} must be > 0 (both ends of the range)")
        if lo > hi:
            return p.add(where, f"{_fmt(v)} is not a range; [min, max] with min <= max is required")
        return Variation(lo, hi)
    x = _check_number(p, v, where, gt=0.0)
    if x is BAD:
        return BAD
    return Variation(x, x)


# ----------------------------------------------------------------------------------------------
# Sections


def _parse_scene_table(p: _Problems, doc: dict, source: str):
    t = _table(p, doc, "scene", "")
    if t is BAD:
        return BAD
    _check_keys(p, t, "scene", "scene")
    stem = Path(source).stem if source else "scene"
    name = _string(p, t, "name", "scene", default=stem, lower=False)
    fps = _number(p, t, "fps", "scene", default=24.0, gt=0.0)
    frames = _integer(p, t, "frames", "scene", default=None, ge=1, le=10_000_000)
    duration = _number(p, t, "duration", "scene", default=None, ge=0.0)
    if frames is None and duration is None:
        p.add("scene.frames", "missing; give scene.frames (an integer >= 1) or scene.duration (s)")
        frames = BAD
    elif frames is not None and duration is not None and frames is not BAD and duration is not BAD:
        p.add("scene.frames", f"both scene.frames ({frames}) and scene.duration ({_fmt(duration)}) given; give one")
        frames = BAD
    elif frames is None and duration is not BAD and fps is not BAD:
        frames = int(round(duration * fps)) + 1  # frames at t = 0 .. duration inclusive
    elif frames is None:
        frames = BAD
    start_frame = _integer(p, t, "start_frame", "scene", default=1)
    substeps = _integer(p, t, "substeps", "scene", default=1, ge=1, le=10_000)
    seed = _integer(p, t, "seed", "scene", default=0, ge=0)
    up = t.get("up_axis", "Y")
    if isinstance(up, str) and up.strip().upper() in UP_AXES:
        up_axis = up.strip().upper()
    else:
        up_axis = p.add("scene.up_axis", f"{_fmt(up)} is not allowed; allowed: {', '.join(UP_AXES)}")
    mpu = _number(p, t, "meters_per_unit", "scene", default=1.0, gt=0.0)
    ground = _number(p, t, "ground_height", "scene", default=0.0)
    if isinstance(name, str) and not name:
        name = p.add("scene.name", "'' is empty; a non-empty name is required")
    return dict(name=name, fps=fps, frames=frames, start_frame=start_frame, substeps=substeps, seed=seed,
                up_axis=up_axis, meters_per_unit=mpu, ground_height=ground)


def _parse_fluid(p: _Problems, doc: dict):
    v = doc.get("fluid", "air")
    if isinstance(v, str):
        key = v.strip().lower()
        if key not in FLUIDS:
            return p.add("fluid", f"{_fmt(v)} is not a known fluid; allowed: {', '.join(FLUIDS)}, or a table "
                                  "{preset, density, viscosity}")
        return FLUIDS[key]
    if not isinstance(v, dict):
        return p.add("fluid", f"{_fmt(v)} is not a fluid; allowed: {', '.join(FLUIDS)}, or a table "
                              "{preset, density, viscosity}")
    _check_keys(p, v, "fluid", "fluid")
    preset = _string(p, v, "preset", "fluid", default=None, choices=tuple(FLUIDS))
    rho = _number(p, v, "density", "fluid", default=None, gt=0.0)
    nu = _number(p, v, "viscosity", "fluid", default=None, gt=0.0)
    if BAD in (preset, rho, nu):
        return BAD
    if preset is None and (rho is None or nu is None):
        missing = "fluid.density" if rho is None else "fluid.viscosity"
        return p.add(missing, "missing; give fluid.preset, or both fluid.density (kg/m^3) and "
                              "fluid.viscosity (kinematic, m^2/s)")
    return make_fluid(preset, rho, nu)


def _parse_region(p: _Problems, t: dict, path: str):
    r = _table(p, t, "region", path, required=True)
    if r is BAD:
        return BAD
    where = _join(path, "region")
    _check_keys(p, r, where, "region")
    kind = _string(p, r, "kind", where, default="point", choices=REGION_KINDS)
    center = _vector(p, r, "center", where)
    half: Any = (0.0, 0.0, 0.0)
    given = [k for k in ("size", "radius", "radii") if k in r]
    wants = {"point": (), "box": ("size",), "disc": ("radius",), "ellipsoid": ("radius", "radii")}
    if kind is not BAD:
        for k in given:
            if k not in wants[kind]:
                p.add(_join(where, k), f"not used by region kind {kind!r}; "
                                       + (f"give {' or '.join(wants[kind])}" if wants[kind] else "a point has no size"))
        if kind == "box":
            size = _vector(p, r, "size", where, ge=0.0)
            half = size if size is BAD else tuple(0.5 * s for s in size)
        elif kind == "disc":
            radius = _number(p, r, "radius", where, gt=0.0)
            half = radius if radius is BAD else (radius, radius, 0.0)
        elif kind == "ellipsoid":
            if "radii" in r and "radius" in r:
                half = p.add(_join(where, "radii"), "both radius and radii given; give one")
            elif "radius" in r:
                radius = _number(p, r, "radius", where, gt=0.0)
                half = radius if radius is BAD else (radius, radius, radius)
            else:
                half = _vector(p, r, "radii", where, gt=0.0)
    if BAD in (kind, center, half):
        return BAD
    return Region(kind, center, tuple(half))


def _parse_release(p: _Problems, t: dict, path: str):
    r = _table(p, t, "release", path)
    if r is BAD:
        return BAD
    where = _join(path, "release")
    _check_keys(p, r, where, "release")
    at = _number(p, r, "at", where, default=None, ge=0.0)
    start = _number(p, r, "start", where, default=None, ge=0.0)
    end = _number(p, r, "end", where, default=None, ge=0.0)
    rate = _number(p, r, "rate", where, default=None, gt=0.0)
    if BAD in (at, start, end, rate):
        return BAD
    allowed = "give at = t, or start and end (uniform over the interval), or rate (and start)"
    if at is not None:
        if start is not None or end is not None or rate is not None:
            return p.add(_join(where, "at"), f"combined with start/end/rate; {allowed}")
        return Release("at", at, at)
    if rate is not None:
        if end is not None:
            return p.add(_join(where, "end"), f"not used with rate; {allowed}")
        s = 0.0 if start is None else start
        return Release("rate", s, s, rate)
    if start is None and end is None:
        return Release("at", 0.0, 0.0)
    if start is None or end is None:
        missing = "start" if start is None else "end"
        return p.add(_join(where, missing), f"missing; {allowed}")
    if end < start:
        return p.add(_join(where, "end"), f"{_fmt(end)} must be >= release.start ({_fmt(start)})")
    return Release("interval", start, end)


def _parse_prototype(p: _Problems, t: dict, path: str, base_dir: Path):
    v = t.get("prototype", "builtin")
    where = _join(path, "prototype")
    if isinstance(v, str):
        if v.strip().lower() == "builtin":
            return PrototypeConfig()
        return p.add(where, f"{_fmt(v)} is not allowed; allowed: \"builtin\", or a table "
                            "{asset = \"file.usd\" | [files], prim, scale}")
    if not isinstance(v, dict):
        return p.add(where, f"{_fmt(v)} is not allowed; allowed: \"builtin\", or a table "
                            "{asset = \"file.usd\" | [files], prim, scale}")
    _check_keys(p, v, where, "prototype")
    assets = v.get("asset", _MISSING)
    if assets is _MISSING:
        return p.add(_join(where, "asset"), "missing; a USD file (or a list of them) is required")
    if isinstance(assets, str):
        assets = [assets]
    if not isinstance(assets, list) or not assets or not all(isinstance(a, str) and a.strip() for a in assets):
        return p.add(_join(where, "asset"), f"{_fmt(v.get('asset'))} is not a file name or a non-empty list of them")
    paths = []
    ok = True
    for a in assets:
        q = Path(a).expanduser()
        q = q if q.is_absolute() else base_dir / q
        if not q.is_file():
            p.add(_join(where, "asset"), f"{_fmt(a)} is not a readable file (looked for {str(q)!r})")
            ok = False
        elif q.suffix.lower() not in (".usd", ".usda", ".usdc", ".usdz"):
            p.add(_join(where, "asset"), f"{_fmt(a)} is not a USD file; allowed: .usd, .usda, .usdc, .usdz")
            ok = False
        paths.append(q.resolve())
    prim = _string(p, v, "prim", where, default=None, lower=False)
    if isinstance(prim, str) and not _re.match(r"^/[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*$", prim):
        prim = p.add(_join(where, "prim"), f"{_fmt(prim)} is not an absolute prim path like \"/Leaf\"")
    scale = v.get("scale", _MISSING)
    if scale is _MISSING:
        sc = (1.0, 1.0, 1.0)
    elif _is_number(scale):
        x = _check_number(p, scale, _join(where, "scale"), gt=0.0)
        sc = x if x is BAD else (x, x, x)
    else:
        sc = _check_vector(p, scale, _join(where, "scale"), 3, gt=0.0)
    if not ok or BAD in (prim, sc):
        return BAD
    return PrototypeConfig("asset", tuple(paths), prim, tuple(sc))


def _parse_color(p: _Problems, t: dict, path: str):
    v = t.get("color", _MISSING)
    where = _join(path, "color")
    if v is _MISSING:
        return DEFAULT_COLOR
    allowed = "[r, g, b], a palette [[r, g, b], ...], or a table {min, max} or {palette, weights}"

    def rgb(x, w):
        return _check_vector(p, x, w, 3, ge=0.0, le=1.0)

    if isinstance(v, list) and v and all(_is_number(x) for x in v):
        c = rgb(v, where)
        return c if c is BAD else ColorConfig("constant", (c,))
    if isinstance(v, list) and v and all(isinstance(x, list) for x in v):
        cs = [rgb(x, f"{where}[{i}]") for i, x in enumerate(v)]
        return BAD if BAD in cs else ColorConfig("palette", tuple(cs))
    if not isinstance(v, dict):
        return p.add(where, f"{_fmt(v)} is not a colour; allowed: {allowed}")
    _check_keys(p, v, where, "color")
    if "palette" in v:
        if "min" in v or "max" in v:
            return p.add(where, f"both a palette and min/max given; allowed: {allowed}")
        pal = v["palette"]
        if not isinstance(pal, list) or not pal:
            return p.add(_join(where, "palette"), f"{_fmt(pal)} is not a non-empty list of [r, g, b] colours")
        cs = [rgb(x, f"{where}.palette[{i}]") for i, x in enumerate(pal)]
        weights = None
        if "weights" in v:
            w = _check_vector(p, v["weights"], _join(where, "weights"), len(pal), ge=0.0)
            if w is not BAD and not sum(w) > 0:
                w = p.add(_join(where, "weights"), f"{_fmt(v['weights'])} must not all be 0")
            if w is BAD:
                return BAD
            weights = tuple(x / sum(w) for x in w)
        return BAD if BAD in cs else ColorConfig("palette", tuple(cs), weights)
    if "weights" in v:
        return p.add(_join(where, "weights"), "only used with a palette")
    lo = v.get("min", _MISSING)
    hi = v.get("max", _MISSING)
    if lo is _MISSING or hi is _MISSING:
        return p.add(_join(where, "min" if lo is _MISSING else "max"), f"missing; allowed: {allowed}")
    clo, chi = rgb(lo, _join(where, "min")), rgb(hi, _join(where, "max"))
    if BAD in (clo, chi):
        return BAD
    if any(a > b for a, b in zip(clo, chi)):
        return p.add(_join(where, "max"), f"{_fmt(hi)} must be >= color.min {_fmt(lo)} in every channel")
    return ColorConfig("range", (clo, chi))


def _parse_markov(p: _Problems, t: dict, path: str):
    m = _table(p, t, "markov", path)
    if m is BAD or not m:
        return BAD if m is BAD else None
    where = _join(path, "markov")
    _check_keys(p, m, where, "markov")
    matrix = None
    if "matrix" in m:
        rows = m["matrix"]
        if not isinstance(rows, list) or len(rows) != 6:
            matrix = p.add(_join(where, "matrix"), f"{_fmt(rows)} is not a 6 x 6 matrix (6 rows of 6 numbers, L1..L6)")
        else:
            rs = [_check_vector(p, r, f"{where}.matrix[{i}]", 6) for i, r in enumerate(rows)]
            matrix = BAD if BAD in rs else tuple(rs)
    initial = None
    if "initial" in m:
        initial = _check_vector(p, m["initial"], _join(where, "initial"), 6)
    if BAD in (matrix, initial):
        return BAD
    return MarkovConfig(matrix, initial)


def _parse_emitter(p: _Problems, t, i: int, base_dir: Path, fluid):
    path = f"emitter[{i}]"
    if not isinstance(t, dict):
        return p.add(path, f"{_fmt(t)} is not a table; write each emitter as an [[emitter]] table")
    _check_keys(p, t, path, "emitter")
    name = _string(p, t, "name", path, default=f"emitter_{i}", lower=False)
    if isinstance(name, str) and not _IDENTIFIER.match(name):
        name = p.add(_join(path, "name"), f"{_fmt(name)} is not a USD prim name; letters, digits and "
                                          "underscores, not starting with a digit, are required")
    shape = _string(p, t, "shape", path, choices=SHAPES)
    count = _integer(p, t, "count", path, default=1, ge=1, le=MAX_COUNT,
                     le_why=" (the most bodies lightfall accepts per emitter)")
    sizes: dict[str, Any] = {}
    mesh_path = None
    mesh_data = None
    thickness = None
    if shape is not BAD:
        for k in ("diameter", "length", "width", "mesh", "scale"):
            if k in t and k not in SHAPE_SIZES[shape]:
                p.add(_join(path, k), f"not used by shape {shape!r}; it takes {', '.join(SHAPE_SIZES[shape])}"
                      + (", thickness" if shape != "mesh" else ""))
        if shape == "mesh":
            mf = _string(p, t, "mesh", path, lower=False)
            if isinstance(mf, str):
                q = Path(mf).expanduser()
                q = q if q.is_absolute() else base_dir / q
                try:
                    mesh_data = read_obj(q, f"{path}.mesh")
                    mesh_path = q.resolve()
                except LightfallError as e:
                    p.add_raw(str(e))
                    mf = BAD
            sizes["scale"] = _variation(p, t, "scale", path, default=Variation(1.0, 1.0))
            if "thickness" in t:
                p.add(_join(path, "thickness"), "not used by shape 'mesh' (its thickness is volume / area)")
            if mf is BAD:
                sizes["mesh"] = BAD
        else:
            for k in SHAPE_SIZES[shape]:
                sizes[k] = _variation(p, t, k, path, required_for=shape)
            thickness = _variation(p, t, "thickness", path, required_for=shape)
    density = _variation(p, t, "density", path)
    mass = _variation(p, t, "mass", path)
    if density is not BAD and mass is not BAD:
        if density is not None and mass is not None:
            p.add(f"{path}.density", "both density and mass given; give one of them")
            density = BAD
        elif density is None and mass is None:
            p.add(f"{path}.density", "missing; give a density (kg/m^3) or a mass (kg)")
            density = BAD
    region = _parse_region(p, t, path)
    release = _parse_release(p, t, path)
    prototype = _parse_prototype(p, t, path, base_dir)
    color = _parse_color(p, t, path)
    re_ = _number(p, t, "re", path, default=None, gt=0.0)
    i_star = _number(p, t, "i_star", path, default=None, gt=0.0)
    regime = None
    if "regime" in t:
        try:
            regime = Regime.parse(t["regime"], f"{path}.regime")
        except LightfallError as e:
            regime = p.add_raw(str(e))
    markov = _parse_markov(p, t, path)

    # a region that reaches below the ground is legal: bodies released at or below it land at once
    parts = [name, shape, count, density, mass, thickness, region, release, prototype, color, re_, i_star,
             regime, markov, *sizes.values()]
    if BAD in parts:
        return BAD

    # cross-field checks through make_body: the nominal body and both corners of the ranges
    def body_at(pick) -> Body:
        kw = {}
        if shape == "mesh":
            s = pick(sizes["scale"])
            kw = dict(vertices=mesh_data[0] * s, faces=mesh_data[1])
        else:
            for k in SHAPE_SIZES[shape]:
                kw[k] = pick(sizes[k])
            kw["thickness"] = pick(thickness)
        dens = None if density is None else pick(density)
        return make_body(shape, density=dens, mass=None if mass is None else pick(mass), prefix=f"{path}.", **kw)

    try:
        if shape in ("ellipse", "rectangle", "leaf"):
            L, W = sizes["length"], sizes["width"]
            if W.hi > L.lo:
                rng = lambda v: _fmt(v.lo) if v.is_constant else _fmt([v.lo, v.hi])  # noqa: E731
                raise LightfallError(
                    f"{path}.width: {rng(W)} must stay <= length ({rng(L)}) for every body: the width is the "
                    f"chord, the short side; allowed: width max <= length min")
        body = body_at(lambda v: v.nominal)
        body_at(lambda v: v.lo)
        body_at(lambda v: v.hi)
        if fluid is not BAD:
            # the lightest body: smallest density, or smallest mass over the largest volume
            if density is not None:
                check_heavier(dataclasses.replace(body, density=density.lo), fluid, prefix=f"{path}.")
            else:
                vol_hi = body.volume * _volume_ratio(shape, sizes, thickness, body, "hi")
                if not mass.lo / vol_hi > fluid.density:
                    raise LightfallError(
                        f"{path}.mass: {_fmt(mass.lo)} kg in the largest body ({vol_hi:.4g} m^3) is a density of "
                        f"{mass.lo / vol_hi:.4g} kg/m^3; it must be > the fluid's density {fluid.density:g} kg/m^3 "
                        f"({fluid.name}), or the body does not fall")
    except LightfallError as e:
        return p.add_raw(str(e))
    if shape == "mesh":
        sizes.pop("mesh", None)
    return Emitter(index=i, name=name, shape=shape, count=count, thickness=thickness, density=density, mass=mass,
                   region=region, release=release, body=body, mesh_path=mesh_path, prototype=prototype,
                   color=color, re=re_, i_star=i_star, regime=regime, markov=markov, **sizes)


def _volume_ratio(shape, sizes, thickness, body, end: str) -> float:
    """Volume of the body at the ``end`` ('lo' or 'hi') corner over the nominal body's."""
    if shape == "mesh":
        s = sizes["scale"]
        return (getattr(s, end) / s.nominal) ** 3
    r = getattr(thickness, end) / thickness.nominal
    for k in SHAPE_SIZES[shape]:
        v = sizes[k]
        r *= (getattr(v, end) / v.nominal) ** (2 if shape == "disk" else 1)
    return r


def _parse_wind(p: _Problems, doc: dict):
    v = doc.get("wind", _MISSING)
    if v is _MISSING:
        return None
    if isinstance(v, str) and v.strip().lower() in ("off", "none"):
        return None
    if not isinstance(v, dict):
        return p.add("wind", f"{_fmt(v)} is not allowed; allowed: \"off\" or a [wind] table")
    _check_keys(p, v, "wind", "wind")
    enabled = v.get("enabled", True)
    if not isinstance(enabled, bool):
        return p.add("wind.enabled", f"{_fmt(enabled)} is not allowed; allowed: true, false")
    if not enabled:
        return None
    speed = _number(p, v, "speed", "wind", ge=0.0, required_why=" (m/s at wind.reference_height)")
    z0 = _number(p, v, "z0", "wind", default=0.3, gt=0.0)
    href = _number(p, v, "reference_height", "wind", default=2.0, gt=0.0)
    if href is not BAD and z0 is not BAD and not href > z0:
        href = p.add("wind.reference_height", f"{_fmt(href)} must be > wind.z0 ({_fmt(z0)}): the log law is 0 at z0")
    h0 = _number(p, v, "release_height", "wind", default=None, gt=0.0)
    if h0 not in (None, BAD) and z0 is not BAD and not h0 > z0:
        h0 = p.add("wind.release_height", f"{_fmt(h0)} must be > wind.z0 ({_fmt(z0)})")
    direction = _number(p, v, "direction", "wind", default=0.0)
    g = v.get("cells", _MISSING)
    if g is _MISSING:
        cells = (128, 128)
    elif isinstance(g, int) and not isinstance(g, bool):
        cells = (g, g) if 4 <= g <= 8192 else p.add("wind.cells", f"{_fmt(g)} must be in 4 .. 8192 nodes")
    elif isinstance(g, list) and len(g) == 2 and all(isinstance(x, int) and not isinstance(x, bool) for x in g):
        cells = tuple(g) if all(4 <= x <= 8192 for x in g) else p.add("wind.cells", f"{_fmt(g)}: each must be in 4 .. 8192 nodes")
    else:
        cells = p.add("wind.cells", f"{_fmt(g)} is not allowed; an integer or [nx, ny] integers (grid nodes) are required")
    cell = _number(p, v, "cell_size", "wind", default=0.5, gt=0.0)
    w = _number(p, v, "orientation_noise", "wind", default=0.0, ge=0.0, le=math.pi)
    period = _number(p, v, "evolution_period", "wind", default=60.0, gt=0.0)
    slices = _integer(p, v, "time_slices", "wind", default=32, ge=8, le=1024)
    oversample = _integer(p, v, "oversample", "wind", default=2, ge=1, le=4)
    origin = _vector(p, v, "origin", "wind", 2, default=(0.0, 0.0))
    seed_offset = _integer(p, v, "seed_offset", "wind", default=0, ge=0)
    parts = [speed, z0, href, h0, direction, cells, cell, w, period, slices, oversample, origin, seed_offset]
    if BAD in parts:
        return BAD
    return WindConfig(speed=speed, reference_height=href, direction=direction, z0=z0, cells=cells, cell_size=cell,
                      orientation_noise=w, evolution_period=period, time_slices=slices, oversample=oversample,
                      release_height=h0, origin=tuple(origin), seed_offset=seed_offset)


def _parse_output(p: _Problems, doc: dict, name):
    t = _table(p, doc, "output", "")
    if t is BAD:
        return BAD
    _check_keys(p, t, "output", "output")
    fmt = _string(p, t, "format", "output", default=None, choices=FORMATS)
    path = _string(p, t, "path", "output", default=None, lower=False)
    if isinstance(path, str):
        suffix = Path(path).suffix.lower()
        if suffix not in (".usd", ".usda", ".usdc"):
            path = p.add("output.path", f"{_fmt(path)} does not end in .usdc, .usda or .usd")
        elif fmt is None and suffix in (".usda", ".usdc"):
            fmt = suffix[1:]
        elif isinstance(fmt, str) and suffix in (".usda", ".usdc") and suffix[1:] != fmt:
            path = p.add("output.path", f"{_fmt(path)} does not match output.format {fmt!r}; use a .{fmt} or .usd file")
    writers = _integer(p, t, "writers", "output", default=1, ge=1, le=MAX_WRITERS)
    frames_per_clip = _integer(p, t, "frames_per_clip", "output", default=FRAMES_PER_CLIP, ge=1)
    if BAD in (fmt, path, writers, frames_per_clip):
        return BAD
    fmt = fmt or "usdc"
    if path is None:
        path = f"{name if isinstance(name, str) else 'out'}.{fmt}"
    return OutputConfig(fmt, Path(path), writers, frames_per_clip)


def parse_scene(doc: dict, source: str = "<scene>", *, base_dir: str | Path | None = None,
                overridden=()) -> Scene:
    """Validate a parsed TOML document and build the :class:`Scene`.

    ``source`` names the file in messages; relative asset and mesh paths are resolved against
    ``base_dir`` (default: the directory of ``source``). Raises :class:`SceneError` listing
    every problem, one per line. ``overridden`` lists key paths that came from overrides
    (their messages say so)."""
    p = _Problems(source, overridden)
    if base_dir is None:
        base_dir = Path(source).parent if source and not source.startswith("<") else Path.cwd()
    base_dir = Path(base_dir)
    if not isinstance(doc, dict):
        raise SceneError([f"{source}: not a table of sections"])
    _check_keys(p, doc, "", "")
    sc = _parse_scene_table(p, doc, source)
    fluid = _parse_fluid(p, doc)
    raw = doc.get("emitter", _MISSING)
    emitters = []
    if raw is _MISSING or (isinstance(raw, list) and not raw):
        p.add("emitter", "none given; at least one [[emitter]] table is required")
    elif isinstance(raw, dict):
        p.add("emitter", "is a single table; write each emitter as [[emitter]] (double brackets)")
    elif not isinstance(raw, list):
        p.add("emitter", f"{_fmt(raw)} is not a list of [[emitter]] tables")
    else:
        emitters = [_parse_emitter(p, t, i, base_dir, fluid) for i, t in enumerate(raw)]
        seen: dict[str, int] = {}
        for i, e in enumerate(emitters):
            if isinstance(e, Emitter):
                if e.name in seen:
                    p.add(f"emitter[{i}].name", f"{e.name!r} is already the name of emitter[{seen[e.name]}]; "
                                                "emitter names must be unique")
                seen.setdefault(e.name, i)
        good = [e for e in emitters if isinstance(e, Emitter)]
        total = sum(e.count for e in good)
        if len(good) == len(emitters) and total > MAX_COUNT:
            p.add("emitter", f"{total} bodies in all must be <= {MAX_COUNT} (the most lightfall accepts per scene)")
    wind = _parse_wind(p, doc)
    output = _parse_output(p, doc, sc["name"] if sc is not BAD else None)
    if p.items:
        raise SceneError(p.items)
    return Scene(source=source, fluid=fluid, emitters=tuple(emitters), wind=wind, output=output, **sc)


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
            if not isinstance(node.get(part), dict):
                node[part] = {}
            node = node[part]
        node[parts[-1]] = value
        done.add(key)
        if key == "scene.frames":
            node.pop("duration", None)
        elif key == "scene.duration":
            node.pop("frames", None)
        elif key == "output.format" and "path" in node and "output.path" not in dict(flat(overrides)):
            node.pop("path", None)  # the file's own path would contradict the new format
    return done


def load_scene(path: str | Path, overrides: dict | None = None) -> Scene:
    """Read and validate a scene file; ``overrides`` (e.g. ``{"scene.frames": 10,
    "scene.seed": 3, "output.format": "usda"}``) replace keys of the file before validation."""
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
    except OSError as e:
        raise SceneError([f"{source}: cannot be read: {e.strerror}"]) from None
    overridden = _apply_overrides(doc, overrides) if overrides else set()
    return parse_scene(doc, source, base_dir=p.parent, overridden=overridden)


def scaled(scene: Scene, factor: float) -> Scene:
    """The scene with every emitter's count multiplied by ``factor`` (rounded, at least 1);
    rate emitters scale their rate too, so their release spans the same time."""
    if isinstance(factor, bool) or not isinstance(factor, (int, float)) or not math.isfinite(factor) or factor <= 0:
        raise LightfallError(f"count-scale: {factor!r} must be a finite number > 0")
    emitters = []
    for e in scene.emitters:
        n = max(1, int(round(e.count * factor)))
        if n > MAX_COUNT:
            raise LightfallError(f"count-scale: {factor:g} makes emitter {e.name!r} {n} bodies; at most "
                                 f"{MAX_COUNT} per emitter are allowed")
        release = e.release
        if release.kind == "rate":
            release = dataclasses.replace(release, rate=release.rate * n / e.count)
        emitters.append(dataclasses.replace(e, count=n, release=release))
    total = sum(e.count for e in emitters)
    if total > MAX_COUNT:
        raise LightfallError(f"count-scale: {factor:g} makes {total} bodies; at most {MAX_COUNT} are allowed")
    return dataclasses.replace(scene, emitters=tuple(emitters))
