"""The bodies of a scene: one row per body, every random value a pure function of its id.

:func:`sample_population` turns a :class:`~lightfall.scene.schema.Scene` into per-body numpy arrays
over all emitters concatenated in file order. Body i of emitter e has the id
``e * ID_STRIDE + i`` (:meth:`lightfall.scene.schema.Scene.emitter_ids`): it depends only on
(emitter, index in emitter), so a body keeps its id, its draws and its path whatever the other
emitters' counts and whatever ``--count-scale`` (docs/design.md §1, identity and randomness).

Every random draw of a body is a stateless hash of (scene seed, body id, stream)
(:mod:`lightfall.streams`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lightfall.scene.schema import ID_STRIDE, Emitter, Scene, Variation
from lightfall.shot.sources import source_bodies
from lightfall.streams import STREAMS, for_blocks, uniform


@dataclass(frozen=True)
class Population:
    """Per-body values (one row per body, in the order of ``ids``)."""

    #: Body ids (int64), unique across the scene: ``emitter * ID_STRIDE + index in emitter``.
    ids: np.ndarray
    #: Emitter index of each body (int32).
    emitter: np.ndarray
    #: Release position (float64 (N, 3), m, internal frame: z up).
    position: np.ndarray
    #: Release time (float64, s).
    release_time: np.ndarray
    #: Long in-plane size (float64, m): the span along the body's x axis.
    length: np.ndarray
    #: Chord L (float64, m): the short in-plane size along y, the length scale of Re and I*.
    chord: np.ndarray
    #: Thickness h = V / S (float64, m).
    thickness: np.ndarray
    #: Broadside area S (float64, m^2).
    area: np.ndarray
    #: Volume V (float64, m^3).
    volume: np.ndarray
    #: Density rho_s (float64, kg/m^3).
    density: np.ndarray
    #: Display colour (float32 (N, 3), linear RGB in [0, 1]).
    color: np.ndarray
    #: Prototype of each body within its emitter's prototypes (int32).
    proto_index: np.ndarray
    #: Row ranges of the whole scene's population: emitter e owns rows offsets[e] .. offsets[e + 1] - 1.
    offsets: tuple[int, ...] = field(default=())
    #: Release orientation (float64 (N, 4) xyzw; NaN rows: the motion's own), from a USD source.
    orientation: np.ndarray | None = None
    #: Instance scales (float32 (N, 3); NaN rows: the body's sizes), from a source instancer.
    instance_scale: np.ndarray | None = None
    #: Release velocity of a moving source (float64 (N, 3), m/s; zero rows: at rest), or None.
    source_velocity: np.ndarray | None = None

    @property
    def count(self) -> int:
        return int(len(self.ids))

    @property
    def mass(self) -> np.ndarray:
        """Mass per body (kg)."""
        return self.density * self.volume

    @property
    def scales(self) -> np.ndarray:
        """Per-instance scales (float32 (N, 3), m) of the unit-size prototypes: (length, chord,
        thickness) along the body axes x, y, z; a body detached from a source instancer keeps
        its instance's scale (the source prototype at its modelled size)."""
        out = np.stack([self.length, self.chord, self.thickness], axis=1).astype(np.float32)
        if self.instance_scale is not None:
            own = np.isfinite(self.instance_scale[:, 0])
            out[own] = self.instance_scale[own]
        return out

    def rows(self, emitter: int) -> np.ndarray:
        """Indices of the rows that belong to ``emitter``."""
        return np.flatnonzero(self.emitter == emitter)


def _lerp(v: Variation, u: np.ndarray) -> np.ndarray:
    if v.is_constant:
        return np.full(u.shape, v.lo)
    return v.lo + u * (v.hi - v.lo)


def _positions(e: Emitter, seed: int, ids: np.ndarray) -> np.ndarray:
    r = e.region
    n = len(ids)
    c = np.asarray(r.center, dtype=np.float64)
    h = np.asarray(r.half_extents, dtype=np.float64)
    if r.kind == "point" or n == 0:
        return np.tile(c, (n, 1))
    u = [uniform(seed, ids, STREAMS[f"position_{k}"]) for k in range(3)]
    if r.kind == "box":
        local = np.stack([(2.0 * uk - 1.0) for uk in u], axis=1) * h
    elif r.kind == "disc":
        rad = np.sqrt(u[0])
        phi = 2.0 * np.pi * u[1]
        local = np.stack([rad * np.cos(phi), rad * np.sin(phi), np.zeros(n)], axis=1) * h
    else:  # ellipsoid: uniform in the volume
        rad = np.cbrt(u[0])
        cos_t = 2.0 * u[1] - 1.0
        sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t * cos_t))
        phi = 2.0 * np.pi * u[2]
        local = np.stack([rad * sin_t * np.cos(phi), rad * sin_t * np.sin(phi), rad * cos_t], axis=1) * h
    return c + local


def _release_times(e: Emitter, seed: int, ids: np.ndarray, local: np.ndarray) -> np.ndarray:
    r = e.release
    times = r.times(local)
    return times if times is not None else r.start + uniform(seed, ids, STREAMS["release_time"]) * (r.end - r.start)


def _colors(e: Emitter, seed: int, ids: np.ndarray) -> np.ndarray:
    c = e.color
    n = len(ids)
    if c.kind == "constant":
        return np.tile(np.asarray(c.colors[0], dtype=np.float32), (n, 1))
    if c.kind == "range":
        lo, hi = np.asarray(c.colors[0]), np.asarray(c.colors[1])
        u = np.stack([uniform(seed, ids, STREAMS[f"color_{k}"]) for k in range(3)], axis=1)
        return (lo + u * (hi - lo)).astype(np.float32)
    pal = np.asarray(c.colors, dtype=np.float32)
    w = np.full(len(pal), 1.0 / len(pal)) if c.weights is None else np.asarray(c.weights, dtype=np.float64)
    cum = np.cumsum(w)
    cum[-1] = 1.0
    idx = np.searchsorted(cum, uniform(seed, ids, STREAMS["color_0"]), side="right")
    return pal[np.minimum(idx, len(pal) - 1)]


def _sizes(e: Emitter, seed: int, ids: np.ndarray):
    """(length, chord, thickness, area, volume) per body (m, m^2, m^3)."""
    b = e.body
    ua = uniform(seed, ids, STREAMS["size_a"])
    if e.shape == "mesh":
        r = _lerp(e.scale, ua) / e.scale.nominal
        return b.length * r, b.chord * r, b.thickness * r, b.area * r * r, b.volume * r**3
    if e.shape == "disk":
        length = _lerp(e.diameter, ua)
        chord = length
    else:
        length = _lerp(e.length, ua)
        chord = _lerp(e.width, uniform(seed, ids, STREAMS["size_b"]))
    thickness = _lerp(e.thickness, uniform(seed, ids, STREAMS["thickness"]))
    area = (b.area / (b.length * b.chord)) * length * chord  # the outline scaled along x and y
    return length, chord, thickness, area, area * thickness


def _emitter_rows(scene: Scene, k: int, ids: np.ndarray, rows, out: dict) -> None:
    """Write the values of emitter ``k``'s bodies ``ids[rows]`` (all of them this emitter's)
    into the rows ``rows`` of the arrays of ``out``."""
    e, seed = scene.emitters[k], scene.seed
    eid = ids[rows]
    local = eid - k * ID_STRIDE
    src = None
    if e.region.kind == "usd":
        u = [uniform(seed, eid, STREAMS[f"position_{j}"]) for j in range(3)] + [
            uniform(seed, eid, STREAMS["surface_heading"])]
        src = source_bodies(e.region.source, u, local)
        out["position"][rows] = src.position
        if src.orientation is not None:
            out["orientation"][rows] = src.orientation
        if src.scale is not None:
            out["instance_scale"][rows] = src.scale
        if src.velocity is not None:
            out.setdefault("source_velocity", np.zeros((len(ids), 3)))[rows] = src.velocity
    else:
        out["position"][rows] = _positions(e, seed, eid)
    out["release_time"][rows] = _release_times(e, seed, eid, local)
    length, chord, thickness, area, volume = _sizes(e, seed, eid)
    out["length"][rows] = length
    out["chord"][rows] = chord
    out["thickness"][rows] = thickness
    out["area"][rows] = area
    out["volume"][rows] = volume
    ud = uniform(seed, eid, STREAMS["density"])
    out["density"][rows] = _lerp(e.density, ud) if e.density is not None else _lerp(e.mass, ud) / volume
    out["color"][rows] = _colors(e, seed, eid)
    nproto = e.prototype.count
    if src is not None and src.proto_index is not None:
        out["proto_index"][rows] = src.proto_index
    elif nproto > 1:
        pi = np.floor(uniform(seed, eid, STREAMS["prototype"]) * nproto).astype(np.int32)
        out["proto_index"][rows] = np.minimum(pi, nproto - 1)


def sample_population(scene: Scene, ids=None) -> Population:
    """Per-body values of ``scene`` for every body (``ids=None``: ``scene.body_ids``) or for the
    given body ids (any order, each one of ``scene.body_ids``); row i of the result is body
    ``ids[i]``."""
    offsets = np.asarray(scene.emitter_offsets, dtype=np.int64)
    counts = np.diff(offsets)
    if ids is None:
        ids = scene.body_ids
    else:
        ids = np.asarray(ids)
        if ids.ndim != 1 or (ids.size and not np.issubdtype(ids.dtype, np.integer)):
            raise ValueError("ids must be a 1-D array of integer body ids")
        ids = ids.astype(np.int64)
        e_of, i_of = np.divmod(ids, ID_STRIDE)
        if ids.size and (ids.min() < 0 or e_of.max() >= len(counts) or np.any(i_of >= counts[np.minimum(
                e_of, len(counts) - 1)])):
            raise ValueError("body ids must be ids of the scene: emitter * ID_STRIDE + index < the emitter's count")
    n = len(ids)
    emitter = (ids // ID_STRIDE).astype(np.int32)
    out = dict(
        position=np.zeros((n, 3)), release_time=np.zeros(n), length=np.zeros(n), chord=np.zeros(n),
        thickness=np.zeros(n), area=np.zeros(n), volume=np.zeros(n), density=np.zeros(n),
        color=np.zeros((n, 3), dtype=np.float32), proto_index=np.zeros(n, dtype=np.int32),
    )
    from_source = [k for k, e in enumerate(scene.emitters) if e.region.kind == "usd"]
    if from_source:
        out["orientation"] = np.full((n, 4), np.nan)
        out["instance_scale"] = np.full((n, 3), np.nan, dtype=np.float32)
    for k, e in enumerate(scene.emitters):
        rows = np.flatnonzero(emitter == k)
        if rows.size == 0:
            continue
        if rows[-1] - rows[0] + 1 == rows.size:  # the emitter's rows in one run (ids in order): a view
            rows = slice(int(rows[0]), int(rows[-1]) + 1)
        if k in from_source or not isinstance(rows, slice):
            _emitter_rows(scene, k, ids, rows, out)
        else:  # every draw is per body: blocks of the run on the cores this process may use
            def block(a, b, k=k, start=rows.start):
                _emitter_rows(scene, k, ids, slice(start + a, start + b), out)

            for_blocks(block, rows.stop - rows.start)
    return Population(ids=ids, emitter=emitter, offsets=tuple(int(o) for o in offsets), **out)
