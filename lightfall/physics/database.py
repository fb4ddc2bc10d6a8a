"""The precomputed trajectory database (paper Sect. 4.2, Figs. 4-6; docs/design.md §4).

The paper builds its database in three steps, and so does :func:`build_database`:

1. **Positions from Eq. 6** (harmonic fluttering) over a sweep of A_x, A_y and U with Omega
   fixed (Fig. 5: Omega = 9.8), cut at the turning points t_k = (2k + 1) pi / (2 Omega), where
   the horizontal velocity vanishes. Each half period is one glide, right or left, with feature
   vector V = P1 - P0 = (+-2 A_x / Omega, -U pi / Omega).
2. **Orientation from an ODE model** (Eq. 4, or the Andersen-Pesavento-Wang model,
   docs/design.md §4), integrated by RK4 (:mod:`lightfall.physics.orientation`): a flutter half
   period between two turning points of the angle (omega = 0), time-normalised onto the
   segment's samples (Fig. 6). **Tumbling** half-turn segments come from the same models in a
   tumbling regime, positions and angle both, cut where the plate is horizontal.
3. **Classes** by k-means on the feature vectors (``scipy.cluster.vq.kmeans2``, fixed seed),
   one clustering per (kind, side), so a class is a search key of the trajectory-search tree
   (Fig. 7): the runtime picks the nearest class of the wanted kind and side, then a member.

Everything is stored **nondimensionally**, so one database serves every body:

- time is tau = Omega t (rad): a flutter glide lasts pi, a tumble half-turn is mapped to pi;
- lengths are over L = U / Omega, the descent per radian of tau. A harmonic segment is then
  s(tau) = -(A_x/U)(sin tau - sin tau0), z(tau) = -(tau - tau0) - (A_y/2U)(cos 2tau - cos 2tau0)
  (tau0 = pi/2 for a right glide, 3 pi/2 for a left one): descent rate 1, end velocities (0, -1).
  A tumble half-turn of model duration T and model displacement (dx, dy) uses Omega = pi / T
  and L = -dy / pi, so it too descends pi in tau = pi (descent rate 1); its lateral drift
  dx / L = pi dx / |dy| keeps the model's glide angle.

At run time a body with its own U and Omega (docs/design.md §5) maps tau = Omega t, s -> s U / Omega
(in-plane offset) and z -> z U / (Omega * segment_descent_rate).

The packed :class:`TrajectoryDatabase` is the contract with the motion-synthesis kernels: flat
arrays with CSR offsets, a version and a content hash, cached on disk by :func:`load_database`
in a versioned ``.npz`` named by the hash of the build parameters.

Segment order: base segments in build order (the harmonic sweep in U, A_x, A_y order, each
nondimensional (A_x/U, A_y/U) once; then the tumble runs, Eq. 4 before APW), each as a right
glide at id 2i and its mirror (s -> -s, theta -> -theta) at id 2i + 1.

Reproducibility: the build is deterministic (RK4 in float64, k-means with a fixed seed), and the
cache file is written with fixed zip timestamps, so the same parameters on the same machine and
Warp device give the same bytes and hash. The ODE runs on another CPU or on CUDA may differ in
the last bits (fused multiply-adds), which can change a float32 sample by one ulp and so the
hash; the cache key (the parameters' hash) does not depend on the device.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import stat
import sys
import tempfile
import warnings
import zipfile
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Callable

import numpy as np
from pydantic import field_validator, model_validator
from scipy.cluster.vq import kmeans2
from tqdm import tqdm

from lightfall import __version__
from lightfall.errors import LightfallError
from lightfall.kernels.flags import SegmentKind
from lightfall.physics import orientation as ori
from lightfall.physics.orientation import summarize, zero_crossings
from lightfall.validation import config_dataclass, fail, real

#: Format version of the packed database (and of its cache file name). Bump on any change of
#: meaning or layout. (Version 1 was a pre-release whose sample_theta had the opposite sign.)
VERSION = 2

#: Segment kinds (the kernels' ``Database.segment_kind``), from the one definition.
KIND_FLUTTER = int(SegmentKind.FLUTTER)
KIND_TUMBLE = int(SegmentKind.TUMBLE)
KIND_NAMES = {KIND_FLUTTER: "flutter", KIND_TUMBLE: "tumble"}

#: ``segment_source``: which model made a segment.
#: 0: Eq. 6 positions + Eq. 4 orientation (flutter).
SOURCE_EQ6_EQ4 = 0
#: 1: the Andersen-Pesavento-Wang model: for a flutter segment its orientation on Eq. 6
#: positions, for a tumble segment both positions and orientation.
SOURCE_APW = 1
#: 2: Eq. 4 in a tumbling regime, positions and orientation (tumble).
SOURCE_EQ4_TUMBLE = 2
SOURCE_NAMES = {SOURCE_EQ6_EQ4: "Eq.6+Eq.4", SOURCE_APW: "APW", SOURCE_EQ4_TUMBLE: "Eq.4 tumble"}

SIDE_RIGHT = 1
SIDE_LEFT = -1

CACHE_ENV = "LIGHTFALL_CACHE"


def _floats(values, positive: bool = False, nonnegative: bool = False) -> tuple[float, ...]:
    if isinstance(values, (str, bytes, dict)) or not hasattr(values, "__iter__"):
        raise fail(f"{values!r} is not a list of numbers")
    out = tuple(real(v, positive=positive) for v in values)
    for v, x in zip(values, out):
        if nonnegative and x < 0:
            raise fail(f"{v!r} must be >= 0")
    return out


#: The lists of DatabaseParams: name -> (every value > 0, every value >= 0, at least one value).
_LISTS = {"flutter_u": (True, False, True), "flutter_ax": (True, False, True), "flutter_ay": (False, True, True),
          "eq4_flutter_lift": (True, False, False), "apw_flutter_i_star": (True, False, False),
          "apw_tumble_i_star": (True, False, False)}
#: The integers of DatabaseParams: name -> smallest allowed.
_INTEGERS = {"tumble_segments_per_run": 1, "record_every": 1, "samples_per_segment": 3, "flutter_classes": 1,
             "tumble_classes": 1, "kmeans_iter": 1, "kmeans_seed": 0}


@config_dataclass("")
class DatabaseParams:
    """Everything the database is built from; its hash (:meth:`key`) names the cache file.

    Lists are normalised to tuples of floats, so equal parameters compare and hash equal.
    """

    #: Omega of Eq. 6 (rad/s), held fixed over the sweep as in Fig. 5. The stored segments are
    #: nondimensional, so it only relates them to the dimensional sweep below.
    omega: float = 9.8
    #: Sweep of Eq. 6 (Fig. 5): mean descent speeds U (m/s).
    flutter_u: tuple = (0.15, 0.20, 0.25, 0.30)
    #: Sweep of Eq. 6: horizontal velocity amplitudes A_x (m/s); A_x / U is the lateral
    #: half-swing in units of L.
    flutter_ax: tuple = (0.06, 0.12, 0.18, 0.24, 0.30, 0.36, 0.42, 0.48, 0.54, 0.60)
    #: Sweep of Eq. 6: vertical velocity amplitudes A_y (m/s) of the cos 2 Omega t term.
    flutter_ay: tuple = (0.0, 0.05, 0.10, 0.15)
    #: Eq. 4 flutter orientation profiles: lift parameters K (docs/design.md §4's reading) ...
    eq4_flutter_lift: tuple = (2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0)
    #: ... each with K_theta = this ratio * K (3: the printed 3 pi rho_f).
    eq4_flutter_torque_ratio: float = 3.0
    #: Eq. 4 drag coefficients A_perp, A_par (the paper's fluttering example, Fig. 4a).
    eq4_a_perp: float = 4.1
    eq4_a_par: float = 0.9
    #: Eq. 4 tumble runs, (K, K_theta) pairs (tumbling needs K_theta / K >~ 40).
    eq4_tumble: tuple = ((10.0, 630.0), (8.0, 400.0))
    #: Release tilt (rad) of the Eq. 4 runs (from rest).
    eq4_release_theta: float = 0.8
    #: APW flutter orientation profiles: I* values (clean flutter for I* ~ 0.2-1.2).
    apw_flutter_i_star: tuple = (0.2, 0.3, 0.5, 0.7)
    #: APW tumble runs: I* values (clean periodic tumble for I* ~ 1.30-1.41).
    apw_tumble_i_star: tuple = (1.30, 1.35, 1.40)
    #: Release tilt (rad) of the APW runs (from rest).
    apw_release_theta: float = 0.3
    #: Consecutive half-turns kept from each tumble run.
    tumble_segments_per_run: int = 4
    #: RK4 step and record stride (model time units / steps).
    dt: float = 0.002
    record_every: int = 2
    #: Transient discarded from every run, then the analysed window (model time units).
    t_transient: float = 200.0
    t_window: float = 60.0
    #: Largest relative spread of consecutive half-period (half-turn) times for a run to count
    #: as periodic.
    periodic_tolerance: float = 0.02
    #: Samples per segment, uniform in tau from 0 to the duration inclusive.
    samples_per_segment: int = 33
    #: k-means classes per side: flutter and tumble.
    flutter_classes: int = 8
    tumble_classes: int = 3
    #: k-means seed and iterations (scipy.cluster.vq.kmeans2, k-means++ init).
    kmeans_seed: int = 2013
    kmeans_iter: int = 50

    @field_validator("*", mode="before")
    @classmethod
    def _allowed(cls, value, info):
        name = info.field_name
        if name in _INTEGERS:
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < _INTEGERS[name]:
                raise fail(f"{value!r} must be an integer >= {_INTEGERS[name]}")
            return int(value)
        if name in _LISTS:
            positive, nonnegative, needed = _LISTS[name]
            out = _floats(value, positive=positive, nonnegative=nonnegative)
            if needed and not out:
                raise fail("empty; the Eq. 6 sweep needs at least one value")
            return out
        if name == "eq4_tumble":
            if isinstance(value, (str, bytes, dict)) or not hasattr(value, "__iter__"):
                raise fail(f"{value!r} is not a list of (K, K_theta) pairs")
            pairs = []
            for pair in value:
                pairs.append(_floats(pair, positive=True))
                if len(pairs[-1]) != 2:
                    raise fail(f"{pair!r} is not a (K, K_theta) pair")
            return tuple(pairs)
        return real(value, positive=name not in ("eq4_release_theta", "apw_release_theta"))

    @model_validator(mode="after")
    def _sources(self):
        if not self.eq4_flutter_lift and not self.apw_flutter_i_star:
            raise fail("both empty; flutter segments need an orientation source", at="eq4_flutter_lift, apw_flutter_i_star")
        if not self.eq4_tumble and not self.apw_tumble_i_star:
            raise fail("both empty; tumble segments need a source", at="eq4_tumble, apw_tumble_i_star")
        return self

    def to_json(self) -> str:
        """Canonical JSON (sorted keys, no spaces): what the cache key and content hash read."""
        return json.dumps(asdict(self), sort_keys=True, separators=(",", ":"))

    @classmethod
    def from_json(cls, text: str) -> "DatabaseParams":
        d = json.loads(text)
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise LightfallError(f"database parameters: unknown field(s) {', '.join(sorted(unknown))}")
        return cls(**d)

    def key(self) -> str:
        """sha256 hex of the format version and the canonical parameters: the cache key."""
        return hashlib.sha256(f"lightfall-trajdb-v{VERSION}\0{self.to_json()}".encode()).hexdigest()


# ----------------------------------------------------------------------------------------------
# The packed database

#: The array fields of :class:`TrajectoryDatabase`: name -> (dtype, trailing shape).
ARRAY_FIELDS = {
    "segment_sample_start": (np.int32, ()),
    "sample_pos": (np.float32, (2,)),
    "sample_vel": (np.float32, (2,)),
    "sample_theta": (np.float32, ()),
    "sample_omega": (np.float32, ()),
    "segment_duration": (np.float32, ()),
    "segment_descent_rate": (np.float32, ()),
    "segment_feature": (np.float32, (2,)),
    "segment_side": (np.int32, ()),
    "segment_kind": (np.int32, ()),
    "segment_source": (np.int32, ()),
    "segment_class": (np.int32, ()),
    "segment_mirror": (np.int32, ()),
    "segment_eq6": (np.float32, (3,)),
    "segment_model": (np.float32, (2,)),
    "class_member_start": (np.int32, ()),
    "class_members": (np.int32, ()),
    "class_centroid": (np.float32, (2,)),
    "class_kind": (np.int32, ()),
    "class_side": (np.int32, ()),
}


@dataclass
class TrajectoryDatabase:
    """The trajectory database, packed (host side, numpy). S segments, T = S * samples_per_segment
    samples, C classes. Lengths in L = U / Omega, time tau = Omega t (see the module docstring).
    """

    #: Format version (:data:`VERSION`).
    version: int
    #: sha256 hex of the version, the build parameters and every array (dtype, shape, bytes).
    content_hash: str
    #: The parameters it was built from; their :meth:`DatabaseParams.key` names the cache file.
    build_params: DatabaseParams
    #: Samples of every segment, uniformly spaced in tau from 0 to its duration inclusive.
    samples_per_segment: int
    #: int32[S+1], CSR offsets: segment i's samples are [start[i], start[i+1]) (= i * samples_per_segment).
    segment_sample_start: np.ndarray
    #: float32[T, 2], (s, z): in-plane horizontal and vertical (z < 0 down) offset from the
    #: segment's start, in L (sample 0 is (0, 0)).
    sample_pos: np.ndarray
    #: float32[T, 2], d(s, z)/d tau (L per rad; analytic for Eq. 6 segments, the model's velocity for tumbles).
    sample_vel: np.ndarray
    #: float32[T], tilt theta (rad) about the horizontal axis normal to the plane of motion,
    #: n = z x s (with s = (cos phi, sin phi, 0): n = (-sin phi, cos phi, 0)), right-handed: theta
    #: > 0 lowers the +s edge of the chord (clockwise in an (s, z) picture with s right, z up).
    #: Flutter: absolute, one extreme at the start and the other at the end (a right glide starts
    #: with its +s edge down, theta > 0, and ends pitched up, theta < 0); tumble: relative, 0 at
    #: the start and +-pi at the end (cut where the plate is horizontal, theta = 0 mod pi; a
    #: right-drifting tumble turns backspin, theta 0 -> -pi).
    sample_theta: np.ndarray
    #: float32[T], d theta / d tau (rad per rad); 0 at both ends of a flutter segment.
    sample_omega: np.ndarray
    #: float32[S], duration in tau (pi for every segment of this version).
    segment_duration: np.ndarray
    #: float32[S], -dz/dtau averaged over the segment (L per rad, > 0; 1 by construction here).
    segment_descent_rate: np.ndarray
    #: float32[S, 2], feature vector V = P1 - P0 = (delta s, delta z) in L.
    segment_feature: np.ndarray
    #: int32[S], +1 glide right (delta s > 0), -1 glide left.
    segment_side: np.ndarray
    #: int32[S], 0 flutter, 1 tumble.
    segment_kind: np.ndarray
    #: int32[S], 0 Eq. 6 positions + Eq. 4 orientation; 1 APW (flutter: orientation on Eq. 6
    #: positions; tumble: positions and orientation); 2 Eq. 4 tumble (positions and orientation).
    segment_source: np.ndarray
    #: int32[S], the segment's k-means class.
    segment_class: np.ndarray
    #: int32[S], id of the mirrored twin (s -> -s, theta -> -theta): 2i <-> 2i+1.
    segment_mirror: np.ndarray
    #: float32[S, 3], (A_x, A_y, U) of Eq. 6 in m/s at Omega = build_params.omega for flutter
    #: segments; NaN for tumble segments.
    segment_eq6: np.ndarray
    #: float32[S, 2], parameters of the ODE run that made the orientation: Eq. 4 (K, K_theta),
    #: APW (I*, beta).
    segment_model: np.ndarray
    #: int32[C+1], CSR offsets into class_members: class c's segments are
    #: class_members[class_member_start[c]:class_member_start[c+1]] (ascending ids).
    class_member_start: np.ndarray
    #: int32[S], segment ids grouped by class.
    class_members: np.ndarray
    #: float32[C, 2], k-means centroid of the class's feature vectors (L).
    class_centroid: np.ndarray
    #: int32[C], kind of every member of the class (classes never mix kinds).
    class_kind: np.ndarray
    #: int32[C], side of every member of the class (classes never mix sides).
    class_side: np.ndarray

    # -- sizes ----------------------------------------------------------------------------
    @property
    def num_segments(self) -> int:
        return int(len(self.segment_duration))

    @property
    def num_samples(self) -> int:
        return int(len(self.sample_theta))

    @property
    def num_classes(self) -> int:
        return int(len(self.class_kind))

    def class_segments(self, c: int) -> np.ndarray:
        """int32 ids of the segments of class ``c``."""
        return self.class_members[self.class_member_start[c]:self.class_member_start[c + 1]]

    def arrays(self) -> dict[str, np.ndarray]:
        """The array fields in :data:`ARRAY_FIELDS` order."""
        return {name: getattr(self, name) for name in ARRAY_FIELDS}

    def compute_hash(self) -> str:
        """The content hash of the current arrays and parameters (see :attr:`content_hash`)."""
        return _content_hash(self.version, self.build_params, self.arrays())

    def validate(self) -> None:
        """Raise :class:`LightfallError` if dtypes, shapes, offsets or the hash are inconsistent."""
        S, T, C, n = self.num_segments, self.num_samples, self.num_classes, self.samples_per_segment
        expect = {"segment_sample_start": S + 1, "sample_pos": T, "sample_vel": T, "sample_theta": T,
                  "sample_omega": T, "class_member_start": C + 1, "class_members": S, "class_centroid": C,
                  "class_kind": C, "class_side": C}
        for name, (dtype, tail) in ARRAY_FIELDS.items():
            a = getattr(self, name)
            rows = expect.get(name, S)
            if not isinstance(a, np.ndarray) or a.dtype != dtype or a.shape != (rows, *tail):
                got = (getattr(a, "dtype", type(a)), getattr(a, "shape", None))
                raise LightfallError(f"trajectory database: {name} is {got}, expected {np.dtype(dtype)} {(rows, *tail)}")
        if T != S * n or not np.array_equal(self.segment_sample_start, np.arange(S + 1, dtype=np.int32) * n):
            raise LightfallError("trajectory database: segment_sample_start is not i * samples_per_segment")
        if self.class_member_start[0] != 0 or self.class_member_start[-1] != S or np.any(np.diff(self.class_member_start) < 0):
            raise LightfallError("trajectory database: class_member_start is not a CSR offset array over all segments")
        self._check_contents()
        if self.compute_hash() != self.content_hash:
            raise LightfallError("trajectory database: content hash does not match its arrays (corrupt or edited)")

    def _check_contents(self) -> None:
        """Every index in range and every value what the builder makes: the kernels index with
        these arrays unchecked, and a hash anyone can recompute proves nothing about them. Each
        segment starts at (0, 0), ends at its feature vector, lasts pi and descends pi (a rate of
        1 L per rad, as built); mirrored twins are mirror images; Eq. 6 glides are recomputed
        from their (A_x, A_y, U); each class's members are of its kind and side."""
        S, C, n = self.num_segments, self.num_classes, self.samples_per_segment

        def bad(what):
            raise LightfallError(f"trajectory database: {what} (corrupt or edited)")

        if S < 2 or C < 1 or not 2 <= n <= 4096:
            bad(f"{S} segments, {C} classes, {n} samples per segment")
        for name in ("class_members", "segment_mirror"):
            a = getattr(self, name)
            if a.min() < 0 or a.max() >= S:
                bad(f"{name} holds {int(a.min())} .. {int(a.max())}; segment ids are 0 .. {S - 1}")
        if not np.array_equal(np.sort(self.class_members), np.arange(S)):
            bad("class_members does not list every segment once")
        if self.segment_class.min() < 0 or self.segment_class.max() >= C:
            bad(f"segment_class holds {int(self.segment_class.min())} .. {int(self.segment_class.max())}; classes are 0 .. {C - 1}")
        for name, allowed in (("segment_kind", KIND_NAMES), ("class_kind", KIND_NAMES), ("segment_source", SOURCE_NAMES),
                              ("segment_side", (SIDE_LEFT, SIDE_RIGHT)), ("class_side", (SIDE_LEFT, SIDE_RIGHT))):
            if not np.all(np.isin(getattr(self, name), list(allowed))):
                bad(f"{name} holds values other than {sorted(allowed)}")
        for name in ("sample_pos", "sample_vel", "sample_theta", "sample_omega", "segment_duration",
                     "segment_descent_rate", "segment_feature", "segment_model", "class_centroid"):
            a = getattr(self, name)
            if not np.all(np.isfinite(a)) or np.abs(a).max(initial=0.0) > 1e4:
                bad(f"{name} holds non-finite or huge values")
        pos = self.sample_pos.reshape(S, n, 2)
        if np.any(pos[:, 0] != 0.0) or np.abs(pos[:, -1] - self.segment_feature).max() > 1e-5:
            bad("a segment does not start at (0, 0) or end at its feature vector")
        if np.abs(self.segment_duration - math.pi).max() > 1e-5 or np.abs(self.segment_descent_rate - 1.0).max() > 1e-5 \
                or np.abs(pos[:, -1, 1] + math.pi).max() > 1e-4:
            bad("a segment does not last pi and descend pi (a descent rate of 1 L per rad)")
        m = self.segment_mirror
        theta = self.sample_theta.reshape(S, n)
        if not np.array_equal(m[m], np.arange(S)) or np.any(m == np.arange(S)) or \
                np.abs(pos[m] * [-1.0, 1.0] - pos).max() > 1e-5 or np.abs(theta[m] + theta).max() > 1e-5:
            bad("a segment and its mirror twin are not mirror images")
        if np.any(self.class_kind[self.segment_class] != self.segment_kind) or \
                np.any(self.class_side[self.segment_class] != self.segment_side):
            bad("a class holds segments of another kind or side")
        flutter = np.flatnonzero(self.segment_kind == KIND_FLUTTER)
        eq6 = self.segment_eq6[flutter]
        if not np.all(np.isfinite(eq6)) or np.any(eq6[:, 2] <= 0) or \
                not np.all(np.isnan(self.segment_eq6[self.segment_kind == KIND_TUMBLE])):
            bad("segment_eq6 is not finite with U > 0 for every flutter segment and NaN for tumbles")
        for i, (ax, ay, u) in zip(flutter, eq6.astype(np.float64)):
            expect, _ = harmonic_segment(ax / u, ay / u, int(self.segment_side[i]), n)
            if np.abs(expect - pos[i]).max() > 1e-4:
                bad(f"flutter segment {int(i)} is not the Eq. 6 glide of its (A_x, A_y, U)")

    # -- files ----------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> Path:
        """Write a versioned ``.npz`` atomically (temporary file beside it, then rename).

        The file is byte-for-byte reproducible: stored (uncompressed) zip members with a fixed
        timestamp, in a fixed order, plus a ``meta`` member (JSON: version, hash, parameters).
        """
        path = Path(path)
        meta = json.dumps({"format": "lightfall-trajectory-database", "version": self.version,
                           "content_hash": self.content_hash, "samples_per_segment": self.samples_per_segment,
                           "build_params": json.loads(self.build_params.to_json())}, sort_keys=True)
        members = {"meta": np.frombuffer(meta.encode(), dtype=np.uint8), **self.arrays()}
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                _write_npz(f, members)
                f.flush()
                os.fsync(f.fileno())
            os.chmod(tmp, 0o644)  # mkstemp makes it private; a cache is for every user of the folder
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "TrajectoryDatabase":
        """Read a file written by :meth:`save`; check its version, shapes and content hash."""
        path = Path(path)
        try:
            # only a regular file is opened (a FIFO would block, a device never end); the file
            # is read by a descriptor checked to be that regular file
            fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
        except OSError as e:
            raise LightfallError(f"trajectory database: {str(path)!r} cannot be read ({e.strerror or e})") from None
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            os.close(fd)
            raise LightfallError(f"trajectory database: {str(path)!r} is not a regular file")
        try:
            with os.fdopen(fd, "rb") as f:
                fd = None
                with np.load(f, allow_pickle=False) as z:
                    data = {k: z[k] for k in z.files}
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
            raise LightfallError(f"trajectory database: {str(path)!r} cannot be read ({e})") from None
        finally:
            if fd is not None:
                os.close(fd)
        try:
            meta = json.loads(bytes(data.pop("meta")).decode())
            if not isinstance(meta, dict):
                raise ValueError("not a record")
        except (KeyError, ValueError, UnicodeDecodeError):
            raise LightfallError(f"trajectory database: {str(path)!r} has no readable meta record") from None
        if meta.get("format") != "lightfall-trajectory-database" or meta.get("version") != VERSION:
            raise LightfallError(f"trajectory database: {str(path)!r} is version {meta.get('version')!r}; "
                                 f"this lightfall reads version {VERSION} (rebuild it)")
        missing = set(ARRAY_FIELDS) - set(data)
        if missing:
            raise LightfallError(f"trajectory database: {str(path)!r} lacks {', '.join(sorted(missing))}")
        try:
            params = DatabaseParams.from_json(json.dumps(meta["build_params"]))
            db = cls(version=int(meta["version"]), content_hash=str(meta["content_hash"]), build_params=params,
                     samples_per_segment=int(meta["samples_per_segment"]), **{k: data[k] for k in ARRAY_FIELDS})
        except (KeyError, TypeError, ValueError, OverflowError) as e:  # (a LightfallError too: the params')
            raise LightfallError(f"trajectory database: {str(path)!r} has a malformed meta record ({e})") from None
        db.validate()
        return db

    # -- summaries ------------------------------------------------------------------------
    def summary(self) -> dict:
        """Counts per kind, side, source and class, and ranges: what ``lightfall db info`` prints."""
        n = self.samples_per_segment
        th = self.sample_theta.reshape(-1, n)
        out = {"version": self.version, "content_hash": self.content_hash, "params_key": self.build_params.key(),
               "segments": self.num_segments, "samples": self.num_samples, "classes": self.num_classes,
               "samples_per_segment": n, "kinds": {}, "classes_detail": []}
        for kind, kname in KIND_NAMES.items():
            m = self.segment_kind == kind
            if not m.any():
                continue
            feat = self.segment_feature[m]
            d = {"segments": int(m.sum()),
                 "by_side": {("right" if side > 0 else "left"): int((m & (self.segment_side == side)).sum())
                             for side in (SIDE_RIGHT, SIDE_LEFT)},
                 "by_source": {SOURCE_NAMES[s]: int((m & (self.segment_source == s)).sum())
                               for s in SOURCE_NAMES if (m & (self.segment_source == s)).any()},
                 "classes": int((self.class_kind == kind).sum()),
                 "delta_s": [float(feat[:, 0].min()), float(feat[:, 0].max())],
                 "delta_z": [float(feat[:, 1].min()), float(feat[:, 1].max())],
                 "duration": [float(self.segment_duration[m].min()), float(self.segment_duration[m].max())],
                 "descent_rate": [float(self.segment_descent_rate[m].min()), float(self.segment_descent_rate[m].max())]}
            if kind == KIND_FLUTTER:
                amp = np.abs(th[m]).max(axis=1)
                d["theta_amplitude_deg"] = [float(np.degrees(amp.min())), float(np.degrees(amp.max()))]
            else:
                d["theta_turn_deg"] = [float(np.degrees(np.abs(th[m][:, -1]).min())),
                                       float(np.degrees(np.abs(th[m][:, -1]).max()))]
            out["kinds"][kname] = d
        for c in range(self.num_classes):
            members = self.class_segments(c)
            out["classes_detail"].append({
                "class": c, "kind": KIND_NAMES[int(self.class_kind[c])],
                "side": "right" if self.class_side[c] > 0 else "left", "members": int(len(members)),
                "centroid": [float(self.class_centroid[c, 0]), float(self.class_centroid[c, 1])],
                "delta_s": [float(self.segment_feature[members, 0].min()), float(self.segment_feature[members, 0].max())],
            })
        return out


def _content_hash(version: int, params: DatabaseParams, arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    h.update(f"lightfall-trajdb-v{version}\0{params.to_json()}\0".encode())
    for name, a in arrays.items():
        a = np.ascontiguousarray(a)
        h.update(f"{name}:{a.dtype.str}:{a.shape}\0".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _write_npz(f, members: dict[str, np.ndarray]) -> None:
    """An ``np.load``-able zip with deterministic bytes (no timestamps, no compression)."""
    with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_STORED) as zf:
        for name, a in members.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.external_attr = 0o644 << 16
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(a), allow_pickle=False)
            zf.writestr(info, buf.getvalue())


# ----------------------------------------------------------------------------------------------
# Building


@dataclass
class _Segment:
    """One right-glide base segment before packing (float64)."""

    kind: int
    source: int
    pos: np.ndarray     # [n, 2]
    vel: np.ndarray     # [n, 2]
    theta: np.ndarray   # [n]
    omega: np.ndarray   # [n]
    duration: float
    eq6: tuple          # (A_x, A_y, U) or NaNs
    model: tuple        # (K, K_theta) or (I*, beta)


@dataclass
class _Profile:
    """A flutter orientation profile: theta(tau), dtheta/dtau on tau in [0, pi], right glide."""

    source: int
    theta: np.ndarray
    omega: np.ndarray
    amplitude: float
    model: tuple


def harmonic_segment(ax_over_u: float, ay_over_u: float, side: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 6 nondimensional (Omega = 1, L = U / Omega): positions and velocities of one glide.

    s(tau) = -a_x (sin tau - sin tau0), z(tau) = -(tau - tau0) - a_y/2 (cos 2 tau - cos 2 tau0)
    for tau from tau0 to tau0 + pi at n uniform samples; tau0 = pi/2 (right glide, side +1) or
    3 pi/2 (left glide, side -1), the turning points t_k = (2k + 1) pi / (2 Omega).
    Returns float64 [n, 2] positions (s, z) and [n, 2] velocities d(s, z)/d tau.
    """
    tau0 = 0.5 * math.pi if side > 0 else 1.5 * math.pi
    tau = tau0 + np.linspace(0.0, math.pi, n)
    s = -ax_over_u * (np.sin(tau) - math.sin(tau0))
    z = -(tau - tau0) - 0.5 * ay_over_u * (np.cos(2 * tau) - math.cos(2 * tau0))
    ds = -ax_over_u * np.cos(tau)
    dz = -1.0 + ay_over_u * np.sin(2 * tau)
    # the turning points are exact: cos(tau0) = cos(tau0 + pi) = 0, sin(2 tau0) = 0
    ds[0] = ds[-1] = 0.0
    dz[0] = dz[-1] = -1.0
    s[0] = z[0] = 0.0
    s[-1] = 2.0 * ax_over_u * side
    z[-1] = -math.pi
    return np.stack([s, z], axis=1), np.stack([ds, dz], axis=1)


def _hermite(t: np.ndarray, f: np.ndarray, df: np.ndarray, tq: np.ndarray) -> np.ndarray:
    """Cubic Hermite interpolation of samples f (with derivatives df) at times t, at tq."""
    i = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, len(t) - 2)
    h = t[i + 1] - t[i]
    x = (tq - t[i]) / h
    h00 = (1 + 2 * x) * (1 - x) ** 2
    h10 = x * (1 - x) ** 2
    h01 = x * x * (3 - 2 * x)
    h11 = x * x * (x - 1)
    return h00 * f[i] + h10 * h * df[i] + h01 * f[i + 1] + h11 * h * df[i + 1]


def _describe(model, p) -> str:
    if model == "eq4":
        return f"Eq. 4 (K = {p.lift:g}, K_theta = {p.torque:g})"
    return f"APW (I* = {p.i_star:g})"


def _flutter_profile(t, lab, n, source, model_name, p, tol) -> _Profile:
    """A right-glide flutter half period between two zeros of omega, time-normalised to tau in [0, pi].

    The last right-moving half period (x grows between the zeros) is averaged with the mirror
    (theta -> -theta) of the left-moving half period that follows it, so the profile ends at
    exactly minus its start: a right glide and its mirrored left glide join in theta as well.
    """

    summ = summarize(t, lab)
    if summ.kind != "flutter" or not summ.period_spread <= tol:
        raise LightfallError(f"database: {_describe(model_name, p)} does not flutter periodically after the "
                             f"transient (found {summ.kind}, half-period spread {summ.period_spread:.3g}); "
                             "choose parameters in its flutter range (docs/design.md §4)")
    tw, _ = zero_crossings(t, lab[:, 5])
    x = lab[:, 0]
    for j in range(len(tw) - 3, -1, -1):
        xa, xb = np.interp(tw[j:j + 2], t, x)
        if xb > xa:
            break
    else:  # pragma: no cover - a periodic flutter always moves both ways
        raise LightfallError(f"database: {_describe(model_name, p)} has no right-moving half period")
    thetas, omegas = [], []
    for m, (ta, tb) in ((1.0, tw[j:j + 2]), (-1.0, tw[j + 1:j + 3])):
        tq = ta + (tb - ta) * np.linspace(0.0, 1.0, n)
        tq[-1] = tb
        th = _hermite(t, lab[:, 2], lab[:, 5], tq)
        w = np.interp(tq, t, lab[:, 5]) * ((tb - ta) / math.pi)  # d theta / d tau
        w[0] = w[-1] = 0.0  # the zeros of the interpolated omega (exact up to round-off)
        thetas.append(m * th)
        omegas.append(m * w)
    th = 0.5 * (thetas[0] + thetas[1])
    w = 0.5 * (omegas[0] + omegas[1])
    model = (p.lift, p.torque) if model_name == "eq4" else (p.i_star, p.beta)
    return _Profile(source, th, w, float(np.abs(th).max()), model)


def _tumble_segments(t, lab, n, count, source, model_name, p, tol) -> list[_Segment]:
    """The last ``count`` half-turns (theta from k pi to (k +- 1) pi), as right-drifting segments."""

    summ = summarize(t, lab)
    what = _describe(model_name, p)
    if summ.kind != "tumble":
        raise LightfallError(f"database: {what} does not tumble after the transient (found {summ.kind}); "
                             "choose parameters in its tumbling range (docs/design.md §4)")
    th = lab[:, 2]
    idx = np.nonzero(np.diff(np.floor(th / math.pi)) != 0)[0]
    # crossing times of theta = k pi, linear in theta between the bracketing records
    k = np.maximum(np.floor(th[idx] / math.pi), np.floor(th[idx + 1] / math.pi))
    tc = t[idx] + (k * math.pi - th[idx]) / (th[idx + 1] - th[idx]) * (t[idx + 1] - t[idx])
    if len(tc) < count + 1:
        raise LightfallError(f"database: {what} makes only {len(tc) - 1} half-turns in the window; "
                             "lengthen t_window or lower tumble_segments_per_run")
    tc = tc[-(count + 1):]
    d = np.diff(tc)
    spread = float(np.ptp(d) / d.mean()) if len(d) > 1 else 0.0
    tw, _ = zero_crossings(t, lab[:, 5])
    if spread > tol or np.any((tw > tc[0]) & (tw < tc[-1])):
        raise LightfallError(f"database: {what} does not tumble periodically (half-turn spread {spread:.3g}, "
                             f"omega changes sign {int(np.sum((tw > tc[0]) & (tw < tc[-1])))} times); "
                             "choose parameters in its clean tumbling range (docs/design.md §4)")
    segs = []
    model = (p.lift, p.torque) if model_name == "eq4" else (p.i_star, p.beta)
    for ta, tb in zip(tc[:-1], tc[1:]):
        tq = ta + (tb - ta) * np.linspace(0.0, 1.0, n)
        tq[-1] = tb
        x = _hermite(t, lab[:, 0], lab[:, 3], tq)
        y = _hermite(t, lab[:, 1], lab[:, 4], tq)
        thq = _hermite(t, th, lab[:, 5], tq)
        u = np.interp(tq, t, lab[:, 3])
        v = np.interp(tq, t, lab[:, 4])
        w = np.interp(tq, t, lab[:, 5])
        dx, dy = x[-1] - x[0], y[-1] - y[0]
        if dy >= 0 or dx == 0:
            raise LightfallError(f"database: {what} half-turn does not descend and drift; not a usable tumble")
        m = 1.0 if dx > 0 else -1.0          # mirror so that the base segment drifts right
        length = -dy / math.pi               # L = U / Omega with Omega = pi / T
        scale = (tb - ta) / math.pi          # dt / dtau
        pos = np.stack([m * (x - x[0]), y - y[0]], axis=1) / length
        vel = np.stack([m * u, v], axis=1) * (scale / length)
        rel = m * (thq - thq[0])
        turn = math.copysign(math.pi, rel[-1])
        rel[0], rel[-1] = 0.0, turn          # snap the exact cut values (interpolation error < 1e-6)
        pos[0] = 0.0
        pos[-1, 1] = -math.pi
        segs.append(_Segment(KIND_TUMBLE, source, pos, vel, rel, m * w * scale, math.pi,
                             (math.nan, math.nan, math.nan), model))
    return segs


def _kmeans(features: np.ndarray, k: int, seed: int, iters: int) -> tuple[np.ndarray, np.ndarray]:
    """k-means labels and centroids of [n, 2] features, classes ordered by centroid (delta s, delta z);
    empty classes dropped. Deterministic for a given seed."""

    data = np.asarray(features, dtype=np.float64)
    k = max(1, min(k, len(np.unique(data, axis=0))))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            _, labels = kmeans2(data, k, iter=iters, minit="++", rng=np.random.default_rng(seed))
        except TypeError:  # scipy < 1.15
            _, labels = kmeans2(data, k, iter=iters, minit="++", seed=seed)
    used = np.unique(labels)
    cents = np.array([data[labels == c].mean(axis=0) for c in used])
    order = np.lexsort((cents[:, 1], cents[:, 0]))
    remap = np.empty(labels.max() + 1, dtype=np.int64)
    remap[used[order]] = np.arange(len(used))
    return remap[labels], cents[order]


def build_database(params: DatabaseParams = DatabaseParams(), device="cpu", progress: bool | Callable = False) -> TrajectoryDatabase:
    """Build the trajectory database (Sect. 4.2) from ``params``; the ODE runs go to ``device``.

    ``progress``: True for a tqdm bar on stderr, or a callable ``progress(fraction, stage)``.
    """

    if not isinstance(params, DatabaseParams):
        raise LightfallError(f"database parameters: {type(params).__name__} is not DatabaseParams")
    n = params.samples_per_segment
    tol = params.periodic_tolerance
    t_end = params.t_transient + params.t_window
    n_steps = int(round(t_end / params.dt))
    chunks = 20

    eq4_flutter = [ori.Eq4Params(a_perp=params.eq4_a_perp, a_par=params.eq4_a_par, lift=k,
                                 torque=params.eq4_flutter_torque_ratio * k) for k in params.eq4_flutter_lift]
    eq4_tumble = [ori.Eq4Params(a_perp=params.eq4_a_perp, a_par=params.eq4_a_par, lift=k, torque=kt)
                  for k, kt in params.eq4_tumble]
    apw_flutter = [ori.APWParams(i_star=i) for i in params.apw_flutter_i_star]
    apw_tumble = [ori.APWParams(i_star=i) for i in params.apw_tumble_i_star]
    groups = [(m, ps, th0) for m, ps, th0 in (("eq4", eq4_flutter + eq4_tumble, params.eq4_release_theta),
                                              ("apw", apw_flutter + apw_tumble, params.apw_release_theta)) if ps]

    total = len(groups) * n_steps + n_steps // 4  # the rest of the build counts as a quarter run
    bar = None
    if progress is True:

        bar = tqdm(total=total, desc="trajectory database", unit="step", unit_scale=True, leave=False)

    def report(steps, stage):
        report.done += steps
        if bar is not None:
            bar.set_postfix_str(stage, refresh=False)
            bar.update(steps)
        elif callable(progress):
            progress(min(1.0, report.done / total), stage)

    report.done = 0
    try:
        runs = {}
        for model, ps, th0 in groups:
            runs[model] = ori.integrate(ps, t_end, params.dt, state0=ori.rest_state(th0), record_from=params.t_transient,
                                        record_every=params.record_every, device=device, chunks=chunks,
                                        progress=lambda k, m=model: report(k, f"RK4 {m}"))

        # orientation profiles of the flutter segments, and the tumble segments
        profiles: list[_Profile] = []
        tumbles: list[_Segment] = []
        for model, ps, _ in groups:
            r = runs[model]
            n_flutter = len(eq4_flutter) if model == "eq4" else len(apw_flutter)
            for i, p in enumerate(ps):
                if i < n_flutter:
                    src = SOURCE_EQ6_EQ4 if model == "eq4" else SOURCE_APW
                    profiles.append(_flutter_profile(r.t, r.lab[i], n, src, model, p, tol))
                else:
                    src = SOURCE_EQ4_TUMBLE if model == "eq4" else SOURCE_APW
                    tumbles.extend(_tumble_segments(r.t, r.lab[i], n, params.tumble_segments_per_run, src, model, p, tol))
        profiles.sort(key=lambda pr: pr.amplitude)

        # Eq. 6 sweep (Fig. 5), nondimensionalised (a segment depends on A_x/U and A_y/U only, so
        # sweep points giving the same ratios are kept once); each glide gets the profile whose
        # place in tilt amplitude matches that of its lateral swing A_x / U on a log scale: wider
        # swings tilt more.
        sweep, seen = [], set()
        for u in params.flutter_u:
            for ax in params.flutter_ax:
                for ay in params.flutter_ay:
                    key = (round(ax / u, 9), round(ay / u, 9))  # the nondimensional segment
                    if key not in seen:
                        seen.add(key)
                        sweep.append((ax, ay, u))
        ratios = np.array([ax / u for ax, _, u in sweep])
        lo, hi = math.log(ratios.min()), math.log(ratios.max())
        base: list[_Segment] = []
        for (ax, ay, u), r_ax in zip(sweep, ratios):
            frac = 0.0 if hi == lo else (math.log(r_ax) - lo) / (hi - lo)
            pr = profiles[min(len(profiles) - 1, int(round(frac * (len(profiles) - 1))))]
            pos, vel = harmonic_segment(ax / u, ay / u, SIDE_RIGHT, n)
            base.append(_Segment(KIND_FLUTTER, pr.source, pos, vel, pr.theta, pr.omega, math.pi, (ax, ay, u), pr.model))
        base.extend(tumbles)
        report(n_steps // 8, "segments")

        db = _pack(params, base)
        report(total - report.done, "done")
    finally:
        if bar is not None:
            bar.close()
    return db


def _pack(params: DatabaseParams, base: list[_Segment]) -> TrajectoryDatabase:
    """Mirror, cluster and pack the base (right-glide) segments."""
    n = params.samples_per_segment
    S = 2 * len(base)
    pos = np.empty((S, n, 2))
    vel = np.empty((S, n, 2))
    theta = np.empty((S, n))
    omega = np.empty((S, n))
    duration = np.empty(S)
    side = np.empty(S, dtype=np.int32)
    kind = np.empty(S, dtype=np.int32)
    source = np.empty(S, dtype=np.int32)
    eq6 = np.empty((S, 3))
    model = np.empty((S, 2))
    mirror = np.empty(S, dtype=np.int32)
    flip = np.array([-1.0, 1.0])
    for i, sg in enumerate(base):
        for j, m in ((2 * i, 1), (2 * i + 1, -1)):
            pos[j] = sg.pos * (flip if m < 0 else 1.0)
            vel[j] = sg.vel * (flip if m < 0 else 1.0)
            # the models' theta is counter-clockwise in the (s, z) plane; the database stores the
            # right-handed tilt about n = z x s, which is minus that (see sample_theta)
            theta[j] = -m * sg.theta
            omega[j] = -m * sg.omega
            duration[j] = sg.duration
            side[j] = m
            kind[j] = sg.kind
            source[j] = sg.source
            eq6[j] = sg.eq6
            model[j] = sg.model
        mirror[2 * i], mirror[2 * i + 1] = 2 * i + 1, 2 * i
    feature = pos[:, -1, :] - pos[:, 0, :]
    descent = -feature[:, 1] / duration

    # k-means per kind on the right glides; a left glide takes its twin's class, mirrored
    seg_class = np.empty(S, dtype=np.int32)
    cents, ckind, cside = [], [], []
    for kd, k in ((KIND_FLUTTER, params.flutter_classes), (KIND_TUMBLE, params.tumble_classes)):
        right = np.nonzero((kind == kd) & (side == SIDE_RIGHT))[0]
        if len(right) == 0:
            continue
        labels, c = _kmeans(feature[right], k, params.kmeans_seed, params.kmeans_iter)
        first = len(cents)
        seg_class[right] = first + labels
        seg_class[mirror[right]] = first + len(c) + labels
        cents.extend(c)
        cents.extend(c * flip)
        ckind.extend([kd] * (2 * len(c)))
        cside.extend([SIDE_RIGHT] * len(c) + [SIDE_LEFT] * len(c))
    C = len(cents)
    order = np.argsort(seg_class, kind="stable")
    counts = np.bincount(seg_class, minlength=C)
    member_start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)

    f32 = np.float32
    arrays = dict(
        segment_sample_start=(np.arange(S + 1) * n).astype(np.int32),
        sample_pos=pos.reshape(-1, 2).astype(f32),
        sample_vel=vel.reshape(-1, 2).astype(f32),
        sample_theta=theta.reshape(-1).astype(f32),
        sample_omega=omega.reshape(-1).astype(f32),
        segment_duration=duration.astype(f32),
        segment_descent_rate=descent.astype(f32),
        segment_feature=feature.astype(f32),
        segment_side=side,
        segment_kind=kind,
        segment_source=source,
        segment_class=seg_class,
        segment_mirror=mirror,
        segment_eq6=eq6.astype(f32),
        segment_model=model.astype(f32),
        class_member_start=member_start,
        class_members=order.astype(np.int32),
        class_centroid=np.array(cents, dtype=np.float64).reshape(-1, 2).astype(f32),
        class_kind=np.array(ckind, dtype=np.int32),
        class_side=np.array(cside, dtype=np.int32),
    )
    arrays = {k: np.ascontiguousarray(arrays[k]) for k in ARRAY_FIELDS}
    return TrajectoryDatabase(version=VERSION, content_hash=_content_hash(VERSION, params, arrays), build_params=params,
                              samples_per_segment=n, **arrays)


# ----------------------------------------------------------------------------------------------
# Cache


def default_cache_dir() -> Path:
    """``$LIGHTFALL_CACHE``, else ``~/.cache/lightfall``."""
    env = os.environ.get(CACHE_ENV)
    return Path(env).expanduser() if env else Path.home() / ".cache" / "lightfall"


def cache_path(params: DatabaseParams = DatabaseParams(), cache_dir: str | os.PathLike | None = None) -> Path:
    """Where :func:`load_database` keeps the database of ``params``: a versioned file named by
    the parameters' hash."""
    d = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
    return d / f"trajdb-v{VERSION}-{cache_key(params)[:20]}.npz"


def cache_key(params: DatabaseParams = DatabaseParams()) -> str:
    """sha256 hex of the code that builds the database (lightfall's version and this module's
    source) and of the build parameters: a new lightfall, or any change of the builder, builds
    its own cache file instead of reading one an older builder made."""

    try:
        source = Path(__file__).read_bytes()
    except OSError:
        source = b""
    h = hashlib.sha256(f"lightfall {__version__}\0{params.key()}\0".encode())
    h.update(source)
    return h.hexdigest()


def load_database(params: DatabaseParams = DatabaseParams(), cache_dir: str | os.PathLike | None = None, device="cpu",
                  progress: bool | Callable = False, rebuild: bool = False) -> TrajectoryDatabase:
    """The database of ``params`` from the cache, built (on ``device``) and cached if missing,
    unreadable, of another version or of other parameters, or if ``rebuild``. The cache file is
    written atomically; rebuilding with the same parameters gives the same bytes."""
    path = cache_path(params, cache_dir)
    if (path.exists() or path.is_symlink()) and not rebuild:
        try:
            db = TrajectoryDatabase.load(path)
            if db.build_params != params:
                raise LightfallError(f"trajectory database: {str(path)!r} was built from other parameters")
            return db
        except LightfallError as e:  # never trusted: rebuilt (and the file replaced)
            print(f"lightfall: warning: {e}; rebuilding the trajectory database", file=sys.stderr)
    db = build_database(params, device=device, progress=progress)
    try:
        db.save(path)
    except OSError as e:
        raise LightfallError(f"trajectory database cache: cannot write {str(path)!r} ({e}); "
                             f"set ${CACHE_ENV} to a writable folder") from None
    return db
