"""The Re-I* phase diagram (paper Fig. 3; docs/design.md §3) and the classifier of the main regime.

The diagram is data: one polygon per regime in x = log10 Re, y = log10 I* (disk convention),
built from the six boundary constants of :class:`PhaseBoundaries`, each one polygon edge. A
point is classified by a crossing-number test whose half-open convention matches the table
(lower and left edges belong to a region, upper and right edges do not), so the regions tile
the plane without gaps or overlaps. Refine the table by passing other boundaries.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lightfall.errors import LightfallError, require_positive
from lightfall.kernels.flags import Motion
from lightfall.physics.bodies import dimensionless

#: The main regime of a body: the primitive motion its chain settles into (paper Sect. 5.1),
#: the one motion enum of host and kernels (:class:`lightfall.kernels.flags.Motion`, with its
#: ``long_name`` and ``parse``).
Regime = Motion


@dataclass(frozen=True)
class PhaseBoundaries:
    """The lines of the phase diagram (paper Fig. 3; docs/design.md §3), in log10 units.

    Sources: steady/oscillating at Re ~ 100 (Willmarth 1964, Field et al. 1997); flutter ->
    chaos -> tumbling as I* rises past ~1e-2 .. 4e-2 (Field et al. 1997); onset of 3D (spiral)
    motion at Re_cr ~ 2000 for thin disks (Zhong et al. 2011, 2013); fitted to the paper's
    three examples (coin PF, paper ellipse PS, leaf TH)."""

    #: log10 Re below which every body descends steadily (SD).
    log_re_steady: float = 2.0
    #: log10 Re above which three-dimensional motions (TH, PS) appear.
    log_re_3d: float = 3.3
    #: log10 I* (disk) at or above which bodies tumble (PT).
    log_i_tumble: float = -1.4
    #: log10 I* (disk) at or above which motion is chaotic (TC), below it fluttering.
    log_i_chaos: float = -1.9
    #: log10 I* (disk) at or above which high-Re bodies flutter (PF), below it helical.
    log_i_helix: float = -2.15
    #: log10 I* (disk) below which high-Re bodies spiral (PS).
    log_i_spiral: float = -2.45

    # the diagram's frame: points outside are clamped onto it before classification
    x_min: float = -12.0
    x_max: float = 12.0
    y_min: float = -12.0
    y_max: float = 6.0


class PhaseDiagram:
    """Regions of the Re-I* plane as polygons (x = log10 Re, y = log10 I*)."""

    def __init__(self, boundaries: PhaseBoundaries = PhaseBoundaries()):
        b = boundaries
        if not (b.log_i_spiral < b.log_i_helix < b.log_i_chaos < b.log_i_tumble) or not (b.log_re_steady < b.log_re_3d):
            raise LightfallError("phase boundaries: must satisfy spiral < helix < chaos < tumble and re_steady < re_3d")
        self.boundaries = b
        x0, x1, y0, y1 = b.x_min, b.x_max, b.y_min, b.y_max
        xs, x3 = b.log_re_steady, b.log_re_3d
        self.regions: dict[Regime, np.ndarray] = {
            Regime.SD: np.array([[x0, y0], [xs, y0], [xs, y1], [x0, y1]]),
            Regime.PT: np.array([[xs, b.log_i_tumble], [x1, b.log_i_tumble], [x1, y1], [xs, y1]]),
            Regime.TC: np.array([[xs, b.log_i_chaos], [x1, b.log_i_chaos], [x1, b.log_i_tumble], [xs, b.log_i_tumble]]),
            Regime.PF: np.array([[xs, y0], [x3, y0], [x3, b.log_i_helix], [x1, b.log_i_helix],
                                 [x1, b.log_i_chaos], [xs, b.log_i_chaos]]),
            Regime.TH: np.array([[x3, b.log_i_spiral], [x1, b.log_i_spiral], [x1, b.log_i_helix], [x3, b.log_i_helix]]),
            Regime.PS: np.array([[x3, y0], [x1, y0], [x1, b.log_i_spiral], [x3, b.log_i_spiral]]),
        }

    @staticmethod
    def _inside(poly: np.ndarray, x: float, y: float) -> bool:
        """Crossing number with a ray to +x: left/lower edges inclusive, right/upper exclusive."""
        inside = False
        n = len(poly)
        for i in range(n):
            xi, yi = poly[i]
            xj, yj = poly[(i + 1) % n]
            if (yi > y) != (yj > y):
                x_cross = xi + (y - yi) * (xj - xi) / (yj - yi)
                if x < x_cross:
                    inside = not inside
        return inside

    def locate(self, log_re: float, log_i_star: float) -> Regime:
        """The regime whose region holds (log10 Re, log10 I*)."""
        b = self.boundaries
        span = 1e-9
        x = min(max(log_re, b.x_min), b.x_max - span)
        y = min(max(log_i_star, b.y_min), b.y_max - span)
        for regime, poly in self.regions.items():
            if self._inside(poly, x, y):
                return regime
        raise AssertionError(f"phase diagram has a gap at ({x}, {y})")  # the regions tile the frame

    def classify(self, re: float, i_star: float) -> Regime:
        """The main regime of a body of Reynolds number ``re`` and disk-convention ``i_star``."""
        re = require_positive("re", re)
        i_star = require_positive("i_star", i_star)
        return self.locate(math.log10(re), math.log10(i_star))


#: The default diagram (paper Fig. 3; docs/design.md §3).
PHASE_DIAGRAM = PhaseDiagram()


def classify(re: float, i_star: float) -> Regime:
    """The main regime L1..L6 for Reynolds number ``re`` and disk-convention ``i_star``."""
    return PHASE_DIAGRAM.classify(re, i_star)


@dataclass(frozen=True)
class Classification:
    """A body's dimensionless numbers and its main regime, with the overrides applied."""

    #: Terminal descent speed U (m/s); None when only Re and I* were given.
    U: float | None
    #: Reynolds number used for classification.
    re: float | None
    #: I* in the paper's convention for the shape (None when overridden or not computed).
    i_star: float | None
    #: Disk-convention I* used for classification.
    i_star_disk: float | None
    #: The main regime.
    regime: Regime
    #: What decided the regime: "phase diagram" or "override".
    source: str
    #: Chord L (m), when a body was given.
    chord: float | None = None

    def as_dict(self) -> dict:
        return {
            "U": self.U,
            "re": self.re,
            "i_star": self.i_star,
            "i_star_disk": self.i_star_disk,
            "chord": self.chord,
            "regime": self.regime.name,
            "regime_index": int(self.regime),
            "regime_name": self.regime.long_name,
            "source": self.source,
        }


def classify_body(body=None, fluid=None, *, re=None, i_star=None, regime=None,
                  diagram: PhaseDiagram = PHASE_DIAGRAM, prefix: str = "") -> Classification:
    """Classify a body in a fluid (or given numbers). ``re`` and ``i_star`` (disk convention)
    override the computed numbers; ``regime`` overrides the phase diagram altogether."""
    U = i_paper = chord = None
    re_used = None if re is None else require_positive(f"{prefix}re", re)
    i_used = None if i_star is None else require_positive(f"{prefix}i_star", i_star)
    if body is not None:
        d = dimensionless(body, fluid, prefix)
        U, chord = d.U, d.chord
        i_paper = d.i_star if i_star is None else i_used
        re_used = d.re if re_used is None else re_used
        i_used = d.i_star_disk if i_used is None else i_used
    if regime is not None:
        return Classification(U, re_used, i_paper, i_used, Regime.parse(regime, f"{prefix}regime"), "override", chord)
    if re_used is None or i_used is None:
        missing = "re" if re_used is None else "i_star"
        raise LightfallError(f"{prefix}{missing}: missing; give a body, or both re and i_star, or a regime")
    if i_paper is None:
        i_paper = i_used
    return Classification(U, re_used, i_paper, i_used, diagram.classify(re_used, i_used), "phase diagram", chord)



def _crossing_regimes(x: np.ndarray, y: np.ndarray, diagram: PhaseDiagram) -> np.ndarray:
    """Main regime indices (int32, 0 outside every region) of the points (x, y) (log10 units,
    already clamped to the frame) by the crossing-number test of :meth:`PhaseDiagram._inside`,
    whole arrays at a time."""
    out = np.zeros(x.shape, dtype=np.int32)
    for regime, poly in diagram.regions.items():
        inside = np.zeros(x.shape, dtype=bool)
        for (xi, yi), (xj, yj) in zip(poly, np.roll(poly, -1, axis=0)):
            if yi == yj:
                continue
            crosses = (yi > y) != (yj > y)
            x_cross = xi + (y - yi) * (xj - xi) / (yj - yi)
            inside ^= crosses & (x < x_cross)
        out[inside & (out == 0)] = int(regime)
    return out


def _cell_table(diagram: PhaseDiagram):
    """For a diagram whose edges are all horizontal or vertical (every built-in one): the
    sorted distinct vertex coordinates ``xs``, ``ys`` and the regime of each cell between them,
    (len(xs) + 1, len(ys) + 1) int32; None for a diagram with a slanted edge.

    The crossing test then depends on a point only through ``x < v`` for the xs and ``v > y``
    for the ys (a vertical edge's crossing is its own x, exactly; horizontal edges are
    skipped), that is through the cell (searchsorted(xs, x, "right"), searchsorted(ys, y,
    "right")): each cell is classified once, at a point of it (the coordinate at its lower
    side, or below the first)."""
    polys = list(diagram.regions.values())
    if any(np.any((p[:, 0] != np.roll(p[:, 0], -1)) & (p[:, 1] != np.roll(p[:, 1], -1))) for p in polys):
        return None
    xs = np.unique(np.concatenate([p[:, 0] for p in polys]))
    ys = np.unique(np.concatenate([p[:, 1] for p in polys]))
    cx = np.concatenate([[xs[0] - 1.0], xs])
    cy = np.concatenate([[ys[0] - 1.0], ys])
    gx, gy = np.meshgrid(cx, cy, indexing="ij")
    return xs, ys, _crossing_regimes(gx, gy, diagram)


#: Points per block of :func:`_clamped_regimes`: a block's masks and indices stay in cache.
CELL_BLOCK = 1 << 15


def _clamped_regimes(x: np.ndarray, y: np.ndarray, diagram: PhaseDiagram, round_trip: bool = False) -> np.ndarray:
    """Main regimes (int32) of log10 Re ``x`` and log10 I* ``y`` after clamping them onto the
    frame as :meth:`PhaseDiagram.locate` does: by the cell table (:func:`_cell_table`) where the
    diagram has one, else by the crossing test itself. ``round_trip``: classify log10(10^v)
    for each coordinate v instead, computed only within :data:`ROUND_TRIP_MARGIN` of a vertex
    coordinate or of the clamp (or beyond +-300 decades), where it could fall on the other
    side: elsewhere it is a few ulps from v, in v's cell."""
    b = diagram.boundaries
    lo, hi = np.array([b.x_min, b.y_min]), np.array([b.x_max - 1e-9, b.y_max - 1e-9])
    x, y = (np.ascontiguousarray(v, dtype=np.float64) for v in np.broadcast_arrays(x, y))
    table = _cell_table(diagram)
    if table is None:
        if round_trip:
            x, y = np.log10(10.0 ** x), np.log10(10.0 ** y)
        return _crossing_regimes(np.clip(x, lo[0], hi[0]), np.clip(y, lo[1], hi[1]), diagram)
    xs, ys, cells = table
    flat = cells.reshape(-1)
    width = len(ys) + 1
    index_type = np.uint8 if flat.size <= 256 else np.int64
    out = np.empty(x.shape, dtype=np.int32)
    xf, yf, of = x.reshape(-1), y.reshape(-1), out.reshape(-1)
    m = min(CELL_BLOCK, xf.size)
    index, part, mask, other, value = (np.empty(m, dtype=t) for t in (index_type, index_type, bool, bool, np.float64))
    for a in range(0, xf.size, CELL_BLOCK):
        e = min(a + CELL_BLOCK, xf.size)
        k = e - a
        cell, mk = index[:k], mask[:k]
        for axis, (src, verts) in enumerate(((xf, xs), (yf, ys))):
            v = value[:k]
            v[...] = src[a:e]
            if round_trip:
                near, ok = other[:k], mk
                np.less(np.abs(v), 300.0, out=ok)
                np.logical_not(ok, out=near)
                for line in (*verts, lo[axis], hi[axis]):
                    # within the margin of the line: v < line + margin but not v < line - margin
                    np.less(v, line + ROUND_TRIP_MARGIN, out=ok)
                    near |= ok & ~(v < line - ROUND_TRIP_MARGIN)
                if near.any():
                    v[near] = np.log10(10.0 ** v[near])
            np.clip(v, lo[axis], hi[axis], out=v)
            # the cell along this axis: how many vertex coordinates are <= v (NaN: all of them,
            # as searchsorted has it)
            c = cell if axis == 0 else part[:k]
            c.fill(len(verts))
            for w in verts:
                np.less(v, w, out=mk)
                c -= mk
        cell *= index_type(width)
        cell += part[:k]
        np.take(flat, cell, out=of[a:e])
    return out


def classify_many(re, i_star, diagram: PhaseDiagram = PHASE_DIAGRAM) -> np.ndarray:
    """Vectorised :func:`classify`: main regime indices (int32, 1..6) for arrays of Re and
    disk-convention I* (both > 0), by the same polygon test as :meth:`PhaseDiagram.locate`."""
    return _clamped_regimes(np.log10(np.asarray(re, dtype=np.float64)), np.log10(np.asarray(i_star, dtype=np.float64)),
                            diagram)


#: Width of the phase diagram's boundaries (decades, the standard deviation of a Gaussian jitter
#: of log10 Re and log10 I* before classification; docs/design.md §3). Experiments show no sharp
#: lines: a strip's flutter -> tumble transition sits at Fr = 0.67 +- 0.05 (Belmonte et al. 1998:
#: +-7 %, 0.03 decades), bodies of one kind tumble or not by chance near it (Tinklenberg et al.
#: 2023), and periodic motion turns chaotic through intermittency (Field et al. 1997). 0.05 decades
#: (+-12 %) makes bodies within about 0.1 decade of a line take either side, and leaves bodies
#: farther away alone.
BOUNDARY_WIDTH = 0.05
#: Decades from a line of the diagram within which :func:`classify_fuzzy` classifies
#: log10(10^x) rather than x: far above their difference (a few ulps, < 1e-14 for |x| < 300).
ROUND_TRIP_MARGIN = 1e-9


def classify_fuzzy(re, i_star, normal_re, normal_i_star, width: float = BOUNDARY_WIDTH,
                   diagram: PhaseDiagram = PHASE_DIAGRAM) -> np.ndarray:
    """Main regimes (int32, 1..6) of bodies near the diagram's lines drawn at random:
    :func:`classify_many` of 10^(log10 Re + width n1) and 10^(log10 I* + width n2), with
    ``normal_re``, ``normal_i_star`` the bodies' standard normal draws (n1, n2) and ``width`` in
    decades (0: the sharp diagram).

    The powers are never formed where they cannot change a regime (:func:`_clamped_regimes`'
    ``round_trip``): every regime is exactly that of classify_many of the powers."""
    if not width > 0.0:
        return classify_many(re, i_star, diagram)
    x = np.log10(np.asarray(re, dtype=np.float64)) + width * np.asarray(normal_re, dtype=np.float64)
    y = np.log10(np.asarray(i_star, dtype=np.float64)) + width * np.asarray(normal_i_star, dtype=np.float64)
    return _clamped_regimes(x, y, diagram, round_trip=True)
