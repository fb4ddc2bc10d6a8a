"""Launches and jets: how a fall begins (docs/design.md, "Release transients: launch, jets and
wind pick-up"); the kernels' side is :mod:`lightfall.kernels.transient`.

- An emitter's ``launch = { speed, direction, cone, spin }`` (:class:`LaunchConfig`): each
  body is thrown at its own speed (m/s, a number or a ``[min, max]`` range) along a direction
  uniform over the spherical cap of half-angle ``cone`` (degrees) about ``direction`` (scene
  axes, z up), spinning at ``spin`` rad/s (a number or a range) about a uniformly random axis.
  :func:`launch_values` draws them from (scene seed, body id) only (lightfall.scene.population's
  hash streams), like every other per-body value.
- ``[[jet]]`` tables (:class:`JetConfig`): round turbulent jets of the carrier air (a confetti
  cannon's blast, a fan, a leaf blower) at ``origin`` blowing along ``direction`` at ``speed``
  (m/s at the nozzle) from a nozzle of ``diameter`` (m), from ``start`` for ``duration`` s
  (omitted: always on). Bodies respond to the local air (jets, wind, wind volume) with their
  drag lag.
"""

from __future__ import annotations

import math
from typing import Annotated

import numpy as np
from pydantic import Field, PlainValidator, ValidationInfo, model_validator
from pydantic_core import PydanticCustomError

from lightfall.streams import FIRST_FREE_STREAM, uniform
from lightfall.validation import Config, Number, Variation, Vector, _variation, fail, fmt

#: Fastest launch and jet speed (m/s): quadratic drag of an incompressible flow holds to about
#: Mach 0.3.
MAX_SPEED = 100.0
#: Fastest launch spin (rad/s): a few hundred turns a second, beyond any thrown body's.
MAX_SPIN = 2000.0
#: Largest coordinate of a nozzle (m), as any position of a scene.
MAX_DISTANCE = 1e5
#: The population hash streams (lightfall.scene.population) of the launch draws, from its first
#: free stream (64) + 16: speed, the direction's cosine and azimuth in the cap, the spin's rate
#: and its axis (two).
LAUNCH_STREAM_OFFSET = 16


def _nonnegative_range(le: float, unit: str):
    """A number in [0, le] or a ``[min, max]`` range of them, as a Variation."""
    return Annotated[Variation, PlainValidator(lambda v: _variation(v, 0.0, le, unit))]


def _direction(v: tuple[float, float, float], key: str) -> tuple[float, float, float]:
    if not math.hypot(*v) > 0.0:
        raise fail(f"{fmt(list(v))} is a zero vector; a non-zero direction (x, y, z), z up, is required", at=key)
    return v


class LaunchConfig(Config):
    """An emitter's ``launch`` table: the velocity and spin its bodies are released with."""

    #: Launch speed (m/s), a number or a ``[min, max]`` range each body draws from.
    speed: _nonnegative_range(MAX_SPEED, " m/s") = Field(default_factory=lambda: Variation(0.0, 0.0))
    #: The cone's axis in scene axes (z up); any non-zero length.
    direction: Vector(3, ge=-1e6, le=1e6) = (0.0, 0.0, 1.0)
    #: Half-angle of the cone of directions (degrees): uniform over its spherical cap.
    cone: Number = Field(0.0, ge=0.0, le=180.0)
    #: Spin (rad/s) about a uniformly random axis, a number or a ``[min, max]`` range.
    spin: _nonnegative_range(MAX_SPIN, " rad/s") = Field(default_factory=lambda: Variation(0.0, 0.0))

    @model_validator(mode="after")
    def _check(self):
        _direction(self.direction, "direction")
        return self


class JetConfig(Config):
    """A ``[[jet]]`` table: a round turbulent jet of the carrier air (kernels.transient.Jet)."""

    #: The nozzle's centre (m, scene axes, z up); above the ground.
    origin: Vector(3, ge=-MAX_DISTANCE, le=MAX_DISTANCE)
    #: The jet's axis (z up); any non-zero length.
    direction: Vector(3, ge=-1e6, le=1e6) = (0.0, 0.0, 1.0)
    #: Speed at the nozzle U_j (m/s).
    speed: Number = Field(gt=0.0, le=MAX_SPEED)
    #: Nozzle diameter d (m).
    diameter: Number = Field(gt=0.0, le=10.0)
    #: When it starts blowing (s).
    start: Number = Field(0.0, ge=0.0, le=1e6)
    #: How long it blows (s); omitted: from ``start`` on.
    duration: Number | None = Field(None, gt=0.0, le=1e6)

    @model_validator(mode="after")
    def _check(self):
        _direction(self.direction, "direction")
        return self


def check_jets(jets: tuple[JetConfig, ...], info: ValidationInfo) -> tuple[JetConfig, ...]:
    """The scene's jets, each nozzle above the ground plane (``[scene] ground_height``)."""
    table = info.data.get("table")
    if table is None:
        return jets
    lines = [f"jet[{k}].origin: {fmt(list(j.origin))} puts the nozzle at z = {fmt(j.origin[2])} m, inside the "
             f"ground (ground_height {fmt(table.ground_height)} m); a nozzle above the ground is required"
             for k, j in enumerate(jets) if not j.origin[2] > table.ground_height]
    if lines:
        raise PydanticCustomError("lightfall", "{message}", {"message": "; ".join(lines), "lines": lines})
    return jets


def _unit(v) -> np.ndarray:
    d = np.asarray(v, dtype=np.float64)
    return d / np.linalg.norm(d)


def cone_directions(axis, cone_deg: float, u_cos: np.ndarray, u_phi: np.ndarray) -> np.ndarray:
    """Unit vectors (N, 3) uniform over the spherical cap of half-angle ``cone_deg`` about
    ``axis``, from two uniforms per body: cos(theta) uniform in [cos(cone), 1] (equal areas of
    the cap), the azimuth uniform."""
    a = _unit(axis)
    cos_t = 1.0 - u_cos * (1.0 - math.cos(math.radians(cone_deg)))
    sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t * cos_t))
    phi = 2.0 * np.pi * u_phi
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(a, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    return (cos_t[:, None] * a + (sin_t * np.cos(phi))[:, None] * e1 + (sin_t * np.sin(phi))[:, None] * e2)


def launch_values(emitters, emitter: np.ndarray, ids: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The release velocity (N, 3) m/s and spin (N, 3) rad/s (world frame, z up) of the bodies
    ``ids`` of emitters ``emitter`` (N,) (indices into ``emitters``), from (seed, body id)
    only; None when no emitter launches (every body at rest)."""
    # deferred: lightfall.scene.population imports the scene, whose emitters hold this module's models

    if not any(e.launch is not None for e in emitters):
        return None
    n = len(ids)
    velocity = np.zeros((n, 3))
    spin = np.zeros((n, 3))
    u = [uniform(seed, ids, FIRST_FREE_STREAM + LAUNCH_STREAM_OFFSET + k) for k in range(6)]
    for k, e in enumerate(emitters):
        rows = np.flatnonzero(emitter == k)
        if e.launch is None or rows.size == 0:
            continue
        lc = e.launch
        speed = lc.speed.lo + u[0][rows] * (lc.speed.hi - lc.speed.lo)
        velocity[rows] = speed[:, None] * cone_directions(lc.direction, lc.cone, u[1][rows], u[2][rows])
        rate = lc.spin.lo + u[3][rows] * (lc.spin.hi - lc.spin.lo)
        axis = cone_directions((0.0, 0.0, 1.0), 180.0, u[4][rows], u[5][rows])  # uniform on the sphere
        spin[rows] = rate[:, None] * axis
    return velocity, spin
