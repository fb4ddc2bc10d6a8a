"""Bodies and fluids: the paper's input parameters (Sect. 4.1, Eqs. 1-3; docs/design.md §2, I* conventions).

A :class:`Body` is a flat lightweight rigid body (disk, ellipse, rectangle, leaf outline or a
closed triangle mesh) of uniform density. :func:`dimensionless` turns a body in a :class:`Fluid`
into the numbers the phase diagram needs:

- ``U``  terminal descent speed (m/s), Eq. 3: U = sqrt(V/S (rho_s/rho_f - 1) g);
- ``re`` Reynolds number U L / nu (Eq. 1), L the body's chord (the minor in-plane size);
- ``i_star`` dimensionless moment of inertia in the paper's convention for the shape (Eq. 2);
- ``i_star_disk`` the disk-equivalent I* = pi rho_s h / (64 rho_f L) used by the classifier.

Conventions of I* (Eq. 2), one per shape, as the paper prints them:

- disk: I_span / (rho_f d^5), closed form pi rho_s h / (64 rho_f d);
- rectangle: the 2D strip convention of the printed closed form
  8 rho_s (a^2 + b^2) b / (3 pi rho_f a^3), where the paper's a, b are the *cross-section's*
  chord and thickness (a = L = width, b = h): I per unit span over pi rho_f L^4 / 32;
- ellipse, leaf, mesh: Eq. 2 literally, the inertia about the span (long) axis over rho_f L^5
  (the ellipse has the closed form pi rho_s a h / (64 rho_f b^2), a >= b its axes).

The inertia of outlines is integrated exactly for the polygon (Green's theorem) and of meshes
by signed tetrahedra; a round outline is a polygon of ``resolution`` vertices, so the numerical
value converges to the closed form as the resolution grows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lightfall.errors import LightfallError, require_positive

#: Standard gravity (m/s^2).
GRAVITY = 9.81

SHAPES = ("disk", "ellipse", "rectangle", "leaf", "mesh")

#: Default number of outline vertices for round shapes.
DEFAULT_RESOLUTION = 256


@dataclass(frozen=True)
class Fluid:
    """A Newtonian fluid at rest."""

    name: str
    #: Density rho_f (kg/m^3).
    density: float
    #: Kinematic viscosity nu (m^2/s).
    kinematic_viscosity: float


#: Fluid presets (docs/design.md §2): air at 20 C, water at 25 C.
FLUIDS = {
    "air": Fluid("air", 1.204, 1.516e-5),
    "water": Fluid("water", 997.0, 0.893e-6),
}


def make_fluid(name: str | None = None, density=None, kinematic_viscosity=None, prefix: str = "") -> Fluid:
    """A fluid preset (``air``, ``water``), optionally with its density (kg/m^3) or kinematic
    viscosity (m^2/s) replaced, or an explicit fluid from both numbers."""
    if name is None:
        if density is None or kinematic_viscosity is None:
            raise LightfallError(
                f"{prefix}fluid: none given; use a preset ({', '.join(FLUIDS)}) or both a density and a viscosity"
            )
        base = Fluid("custom", 0.0, 0.0)
    else:
        key = str(name).strip().lower()
        if key not in FLUIDS:
            raise LightfallError(f"{prefix}fluid: {name!r} is not a known fluid; allowed: {', '.join(FLUIDS)}")
        base = FLUIDS[key]
    rho = base.density if density is None else require_positive(f"{prefix}fluid-density", density)
    nu = base.kinematic_viscosity if kinematic_viscosity is None else require_positive(
        f"{prefix}fluid-viscosity", kinematic_viscosity
    )
    return Fluid(base.name, rho, nu)


# ----------------------------------------------------------------------------------------------
# Outlines


def polygon_area(outline: np.ndarray) -> float:
    """Signed area (m^2) of a closed polygon given as (M, 2) vertices (counter-clockwise > 0)."""
    x, y = outline[:, 0], outline[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _segments_intersect(p: np.ndarray) -> bool:
    """Whether any two non-adjacent edges of the closed polygon ``p`` (M, 2) touch or cross."""
    m = len(p)
    a = p
    b = np.roll(p, -1, axis=0)
    for i in range(m):
        j = np.arange(i + 2, m)
        if i == 0:
            j = j[j != m - 1]  # the last edge is adjacent to the first
        if len(j) == 0:
            continue
        p1, p2 = a[i], b[i]
        q1, q2 = a[j], b[j]

        def cross(o, u, v):
            return (u[..., 0] - o[..., 0]) * (v[..., 1] - o[..., 1]) - (u[..., 1] - o[..., 1]) * (v[..., 0] - o[..., 0])

        d1 = cross(q1, q2, p1[None, :])
        d2 = cross(q1, q2, p2[None, :])
        d3 = cross(p1[None, :], p2[None, :], q1)
        d4 = cross(p1[None, :], p2[None, :], q2)
        proper = (d1 * d2 < 0) & (d3 * d4 < 0)
        if np.any(proper):
            return True
        # touching (collinear overlaps or a vertex on an edge)
        scale = max(float(np.ptp(p)), 1e-300)
        eps = 1e-12 * scale * scale
        for d, o, u, v in ((d1, q1, q2, p1[None, :]), (d2, q1, q2, p2[None, :]),
                           (d3, p1[None, :], p2[None, :], q1), (d4, p1[None, :], p2[None, :], q2)):
            on_line = np.abs(d) <= eps
            if np.any(on_line):
                lo = np.minimum(o, u) - 1e-12 * scale
                hi = np.maximum(o, u) + 1e-12 * scale
                inside = np.all((v >= lo) & (v <= hi), axis=-1)
                if np.any(on_line & inside):
                    return True
    return False


def validate_outline(outline, name: str = "outline") -> np.ndarray:
    """Return ``outline`` as a float64 (M, 2) counter-clockwise simple polygon (m), or raise."""
    try:
        p = np.asarray(outline, dtype=np.float64)
    except (TypeError, ValueError):
        raise LightfallError(f"{name}: not an array of (x, y) points; a simple polygon of >= 3 vertices is required") from None
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 3:
        raise LightfallError(
            f"{name}: shape {tuple(p.shape)} is not a list of >= 3 (x, y) points; a simple polygon is required"
        )
    if not np.all(np.isfinite(p)):
        raise LightfallError(f"{name}: contains a non-finite coordinate; every vertex must be finite")
    if np.allclose(p[0], p[-1]) and len(p) > 3:
        p = p[:-1]  # explicitly closed polygons are accepted
    edges = np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1)
    if np.any(edges <= 1e-12 * max(float(np.ptp(p)), 1e-300)):
        raise LightfallError(f"{name}: has repeated consecutive vertices; a simple polygon is required")
    if _segments_intersect(p):
        raise LightfallError(f"{name}: is not a simple polygon (its edges intersect); a non-self-intersecting outline is required")
    area = polygon_area(p)
    if not abs(area) > 0.0:
        raise LightfallError(f"{name}: has zero area; a simple polygon (non-self-intersecting, area > 0) is required")
    if area < 0:
        p = p[::-1].copy()
    return p


def polygon_moments(outline: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Exact area moments of a simple polygon (Green's theorem).

    Returns (area A in m^2, centroid (2,) in m, second moments about the centroid
    [[int x^2 dA, int x y dA], [int x y dA, int y^2 dA]] in m^4)."""
    x, y = outline[:, 0], outline[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    c = x * yn - xn * y
    area = 0.5 * np.sum(c)
    cx = np.sum((x + xn) * c) / (6 * area)
    cy = np.sum((y + yn) * c) / (6 * area)
    ixx = np.sum((x * x + x * xn + xn * xn) * c) / 12.0  # int x^2 dA about the origin
    iyy = np.sum((y * y + y * yn + yn * yn) * c) / 12.0
    ixy = np.sum((x * yn + 2 * x * y + 2 * xn * yn + xn * y) * c) / 24.0
    m2 = np.array([[ixx - area * cx * cx, ixy - area * cx * cy], [ixy - area * cx * cy, iyy - area * cy * cy]])
    return float(area), np.array([cx, cy]), m2


def ellipse_outline(a: float, b: float, resolution: int = DEFAULT_RESOLUTION) -> np.ndarray:
    """Ellipse of full axes a (along x) and b (along y), in m, as a ``resolution``-gon."""
    t = np.linspace(0.0, 2.0 * np.pi, int(resolution), endpoint=False)
    return np.stack([0.5 * a * np.cos(t), 0.5 * b * np.sin(t)], axis=1)


def rectangle_outline(a: float, b: float) -> np.ndarray:
    """Rectangle of length a (along x) and width b (along y), in m."""
    return np.array([[-a / 2, -b / 2], [a / 2, -b / 2], [a / 2, b / 2], [-a / 2, b / 2]], dtype=np.float64)


def leaf_outline(length: float, width: float, resolution: int = 96) -> np.ndarray:
    """The built-in leaf: a pointed, egg-shaped blade of the given length (along x) and
    maximum width (along y), in m, its extents exactly ``length`` x ``width``."""
    t = np.linspace(0.0, 2.0 * np.pi, int(resolution), endpoint=False)
    x = np.cos(t)
    # wider near the stem (x < 0), pointed at the tip (x = 1)
    y = np.sin(t) * (1.0 - 0.35 * np.cos(t)) * np.abs(np.sin(t)) ** 0.25
    x = (x - x.min()) / np.ptp(x) - 0.5
    y = y / np.ptp(y)
    return np.stack([x * length, y * width], axis=1)


# ----------------------------------------------------------------------------------------------
# Meshes


def mesh_covariance(vertices: np.ndarray, faces: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Volume (m^3), centroid (3,) (m) and covariance int x x^T dV about the centroid (m^5) of a
    closed, outward-oriented triangle mesh, by signed tetrahedra from the origin (exact)."""
    v = vertices[faces]  # (F, 3, 3): rows are the triangle's corners
    a, b, c = v[:, 0], v[:, 1], v[:, 2]
    det = np.einsum("ij,ij->i", a, np.cross(b, c))  # 6 x signed tetra volume
    volume = det.sum() / 6.0
    centroid = (det[:, None] * (a + b + c)).sum(axis=0) / (24.0 * volume)
    canon = (np.ones((3, 3)) + np.eye(3)) / 120.0
    A = np.stack([a, b, c], axis=2)  # columns a, b, c
    cov = np.einsum("f,fij,jk,flk->il", det, A, canon, A)
    cov -= volume * np.outer(centroid, centroid)
    return float(volume), centroid, cov


def read_obj(path: str | Path, name: str = "mesh") -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) and triangles (F, 3) of a Wavefront OBJ file (polygons are fanned)."""
    p = Path(path)
    if not p.is_file():
        raise LightfallError(f"{name}: {str(path)!r} is not a readable file; an OBJ triangle mesh is required")
    verts, faces = [], []
    try:
        text = p.read_text(errors="replace")
    except OSError as e:
        raise LightfallError(f"{name}: {str(path)!r} cannot be read ({e.strerror or e}); an OBJ triangle mesh "
                             "is required") from None
    for line_no, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        try:
            if parts[0] == "v":
                if len(parts) < 4:
                    raise ValueError("a vertex needs x y z")
                verts.append([float(s) for s in parts[1:4]])
            elif parts[0] == "f":
                idx = [int(s.split("/")[0]) for s in parts[1:]]
                idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
                for k in range(1, len(idx) - 1):
                    faces.append([idx[0], idx[k], idx[k + 1]])
        except ValueError:
            raise LightfallError(f"{name}: {str(path)!r} line {line_no} is not valid OBJ: {line.strip()!r}") from None
    return np.asarray(verts, dtype=np.float64).reshape(-1, 3), np.asarray(faces, dtype=np.int64).reshape(-1, 3)


def validate_mesh(vertices, faces, name: str = "mesh") -> tuple[np.ndarray, np.ndarray]:
    """Check a closed, consistently oriented triangle mesh; return it outward-oriented."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 4 or f.ndim != 2 or f.shape[1] != 3 or len(f) < 4:
        raise LightfallError(f"{name}: needs >= 4 vertices (V, 3) and >= 4 triangles (F, 3); got {v.shape} and {f.shape}")
    if not np.all(np.isfinite(v)):
        raise LightfallError(f"{name}: contains a non-finite vertex coordinate; every vertex must be finite")
    if f.min() < 0 or f.max() >= len(v):
        raise LightfallError(f"{name}: a triangle indexes vertex {int(f.max())} of {len(v)}; indices must be in 0..{len(v) - 1}")
    # closed and consistently oriented: every directed edge appears once, its reverse once
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    fwd = {tuple(e) for e in edges.tolist()}
    if len(fwd) != len(edges) or any((b, a) not in fwd for a, b in fwd):
        raise LightfallError(f"{name}: is not a closed, consistently oriented triangle mesh (an edge is open or repeated)")
    volume, _, _ = mesh_covariance(v, f)
    if not abs(volume) > 0:
        raise LightfallError(f"{name}: encloses zero volume; a closed solid is required")
    if volume < 0:
        f = f[:, ::-1].copy()
    return v, f


# ----------------------------------------------------------------------------------------------
# Bodies


@dataclass(frozen=True)
class Body:
    """A flat rigid body of uniform density, in its own frame: the broadside plane is x-y, the
    long in-plane axis x (the span axis it turns about), the chord along y, thickness along z."""

    #: One of :data:`SHAPES`.
    shape: str
    #: Density rho_s (kg/m^3).
    density: float
    #: Thickness h = V / S (m): volume over broadside area.
    thickness: float
    #: Long in-plane size a (m).
    length: float
    #: Chord L, the minor in-plane size (m): the length scale of Re and I*.
    chord: float
    #: Volume V (m^3).
    volume: float
    #: Broadside area S (m^2).
    area: float
    #: Outline in the body plane, (M, 2) float64 (m), counter-clockwise; None for a mesh.
    outline: np.ndarray | None = field(default=None, repr=False, compare=False)
    #: Closed mesh (vertices (V, 3) m, triangles (F, 3)) for ``mesh`` bodies.
    mesh: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False, compare=False)

    @property
    def mass(self) -> float:
        """Mass (kg)."""
        return self.density * self.volume


def _density(density, mass, volume: float, prefix: str) -> float:
    if density is not None and mass is not None:
        raise LightfallError(f"{prefix}density/{prefix}mass: both given ({density!r}, {mass!r}); give one of them")
    if density is None and mass is None:
        raise LightfallError(f"{prefix}density: none given; give a density (kg/m^3) or a mass (kg)")
    if density is not None:
        return require_positive(f"{prefix}density", density)
    return require_positive(f"{prefix}mass", mass) / volume


def _principal_frame(outline: np.ndarray) -> np.ndarray:
    """Outline moved to its centroid and rotated so x is its long principal axis."""
    _, c, m2 = polygon_moments(outline)
    w, vecs = np.linalg.eigh(m2)
    e1 = vecs[:, 1]  # largest spread: the long axis
    e2 = np.array([-e1[1], e1[0]])
    q = outline - c
    return np.column_stack([q @ e1, q @ e2])


def make_body(shape: str, *, diameter=None, length=None, width=None, thickness=None, density=None,
              mass=None, outline=None, vertices=None, faces=None, resolution: int = DEFAULT_RESOLUTION,
              prefix: str = "") -> Body:
    """Build a body from user parameters (SI units), validating each one.

    disk: ``diameter``, ``thickness``; ellipse: ``length`` (major axis) and ``width`` (minor
    axis), ``thickness``; rectangle: ``length`` >= ``width``, ``thickness``; leaf: ``length``,
    ``width`` (the built-in outline) or an ``outline`` (M, 2) in m, and ``thickness``; mesh: a
    closed triangle mesh (``vertices``, ``faces``) or an ``outline`` with ``thickness``. Always
    ``density`` (kg/m^3) or ``mass`` (kg). ``prefix`` starts every parameter name in messages."""
    key = str(shape).strip().lower()
    if key not in SHAPES:
        raise LightfallError(f"{prefix}shape: {shape!r} is not a known shape; allowed: {', '.join(SHAPES)}")

    def need(name, value):
        if value is None:
            raise LightfallError(f"{prefix}{name}: missing; required for shape {key!r}")
        return require_positive(f"{prefix}{name}", value)

    if key == "mesh" and vertices is not None:
        v, f = validate_mesh(vertices, faces if faces is not None else np.zeros((0, 3)), f"{prefix}mesh")
        volume, centroid, cov = mesh_covariance(v, f)
        w, axes = np.linalg.eigh(cov)  # ascending spread: normal, chord, span
        frame = axes[:, ::-1].copy()  # columns: span (x), chord (y), normal (z)
        if np.linalg.det(frame) < 0:
            frame[:, 2] *= -1.0  # keep it a rotation, so the mesh stays outward-oriented
        local = (v - centroid) @ frame
        tri = local[f]
        cross_z = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])[:, 2]
        area = 0.5 * float(np.sum(np.abs(cross_z))) / 2.0  # each broadside seen twice
        span = float(np.ptp(local[:, 0]))
        chord = float(np.ptp(local[:, 1]))
        rho = _density(density, mass, volume, prefix)
        return Body("mesh", rho, volume / area, span, chord, volume, area, None, (local, f))

    if key == "disk":
        d = need("diameter", diameter)
        poly = ellipse_outline(d, d, resolution)
    elif key == "ellipse":
        a, b = need("length", length), need("width", width)
        if b > a:
            raise LightfallError(f"{prefix}width: {width!r} must be <= length ({length!r}): ellipse axes a >= b")
        poly = ellipse_outline(a, b, resolution)
    elif key == "rectangle":
        a, b = need("length", length), need("width", width)
        if b > a:
            raise LightfallError(f"{prefix}width: {width!r} must be <= length ({length!r}): rectangle sides a >= b")
        poly = rectangle_outline(a, b)
    elif outline is not None:  # leaf or mesh from an outline
        poly = _principal_frame(validate_outline(outline, f"{prefix}outline"))
    elif key == "leaf":
        a, b = need("length", length), need("width", width)
        if b > a:
            raise LightfallError(f"{prefix}width: {width!r} must be <= length ({length!r}) for a leaf")
        poly = leaf_outline(a, b)
    else:
        raise LightfallError(f"{prefix}mesh: none given; a mesh body needs vertices and faces or an outline")
    h = need("thickness", thickness)
    area = polygon_area(poly)
    volume = area * h
    rho = _density(density, mass, volume, prefix)
    span = float(np.ptp(poly[:, 0]))
    chord = float(np.ptp(poly[:, 1]))
    if key == "disk":
        span = chord = float(diameter)
    elif key in ("ellipse", "rectangle"):
        span, chord = float(length), float(width)
    return Body(key, rho, h, span, chord, volume, area, poly, None)


# ----------------------------------------------------------------------------------------------
# Inertia (Eq. 2)


def inertia_tensor(body: Body, resolution: int | None = None) -> np.ndarray:
    """The inertia tensor (3, 3) (kg m^2) about the centre of mass, in the body frame, integrated
    numerically: exact for the polygon outline (or mesh). ``resolution`` re-samples round
    outlines (disk, ellipse) with that many vertices."""
    if body.mesh is not None:
        v, f = body.mesh
        _, _, cov = mesh_covariance(v, f)
        cov = cov * body.density
        return np.trace(cov) * np.eye(3) - cov
    poly = body.outline
    if resolution is not None and body.shape in ("disk", "ellipse"):
        poly = ellipse_outline(body.length, body.chord, resolution)
    area, _, m2 = polygon_moments(poly)
    h, rho = body.thickness, body.density
    sxx, sxy, syy = m2[0, 0], m2[0, 1], m2[1, 1]  # int x^2, int xy, int y^2 dA
    szz = area * h**2 / 12.0  # int z^2 dz dA / h
    cov = rho * h * np.array([[sxx, sxy, 0.0], [sxy, syy, 0.0], [0.0, 0.0, szz]])
    return np.trace(cov) * np.eye(3) - cov


def i_star_numeric(body: Body, fluid: Fluid, resolution: int | None = None) -> float:
    """I* of Eq. 2 by numerical integration, in the paper's convention for the body's shape
    (see the module docstring): the inertia about the span axis x over rho_f L^5, or for a
    rectangle per unit span over pi rho_f L^4 / 32."""
    i_span = inertia_tensor(body, resolution)[0, 0]
    L = body.chord
    if body.shape == "rectangle":
        return i_span / body.length / (math.pi * fluid.density * L**4 / 32.0)
    return i_span / (fluid.density * L**5)


def i_star_closed_form(body: Body, fluid: Fluid) -> float | None:
    """The paper's closed forms (thin-plate limit) where the shape has one, else None."""
    rho_s, rho_f, h, L = body.density, fluid.density, body.thickness, body.chord
    if body.shape == "disk":
        return math.pi * rho_s * h / (64.0 * rho_f * L)
    if body.shape == "rectangle":
        return 8.0 * rho_s * (L**2 + h**2) * h / (3.0 * math.pi * rho_f * L**3)
    if body.shape == "ellipse":
        return math.pi * rho_s * body.length * h / (64.0 * rho_f * L**2)
    return None


@dataclass(frozen=True)
class Dimensionless:
    """The numbers the phase diagram needs, for one body in one fluid."""

    #: Terminal descent speed U (m/s), Eq. 3.
    U: float
    #: Reynolds number U L / nu (Eq. 1).
    re: float
    #: I* in the paper's convention for the shape (Eq. 2).
    i_star: float
    #: Disk-equivalent I* (classifier convention).
    i_star_disk: float
    #: Chord L (m).
    chord: float
    #: Which convention ``i_star`` is in.
    i_star_convention: str


def check_heavier(density, fluid: Fluid, prefix: str = "") -> None:
    """Raise unless every ``density`` (kg/m^3, a number or an array) is > the fluid's: a body
    lighter than the fluid does not fall (Eq. 3 has no real root)."""
    if not np.all(np.asarray(density) > fluid.density):
        lo = float(np.min(density))
        raise LightfallError(
            f"{prefix}density: {lo:g} kg/m^3 must be > the fluid's density "
            f"{fluid.density:g} kg/m^3 ({fluid.name}); a body lighter than the fluid does not fall"
        )


def check_heavier_mass(mass: float, volume: float, fluid: Fluid, prefix: str = "") -> None:
    """Raise unless ``mass`` (kg) in ``volume`` (m^3) is denser than the fluid."""
    if not mass / volume > fluid.density:
        raise LightfallError(
            f"{prefix}mass: {float(mass):g} kg in the largest body ({volume:.4g} m^3) is a density of "
            f"{mass / volume:.4g} kg/m^3; it must be > the fluid's density {fluid.density:g} kg/m^3 "
            f"({fluid.name}), or the body does not fall")


def terminal_speed(thickness, density, fluid: Fluid):
    """Eq. 3: U = sqrt(V/S (rho_s/rho_f - 1) g) (m/s) of bodies of ``thickness`` V/S (m) and
    ``density`` rho_s (kg/m^3): numbers or numpy arrays."""
    return np.sqrt(thickness * (density / fluid.density - 1.0) * GRAVITY)


def reynolds(speed, chord, fluid: Fluid):
    """Eq. 1: Re = U L / nu of bodies falling at ``speed`` U (m/s) with chord L (m)."""
    return speed * chord / fluid.kinematic_viscosity


def i_star_disk_equivalent(thickness, density, chord, fluid: Fluid):
    """The disk-equivalent I* = pi rho_s h / (64 rho_f L) the phase diagram is stated in, of
    bodies of thickness h (m), density rho_s (kg/m^3) and chord L (m); numbers or arrays."""
    return math.pi * density * thickness / (64.0 * fluid.density * chord)


def dimensionless(body: Body, fluid: Fluid, prefix: str = "") -> Dimensionless:
    """U, Re and both I* conventions of a body in a fluid (Eqs. 1-3)."""
    check_heavier(body.density, fluid, prefix)
    U = float(terminal_speed(body.thickness, body.density, fluid))
    re = float(reynolds(U, body.chord, fluid))
    closed = i_star_closed_form(body, fluid)
    i_star = closed if closed is not None else i_star_numeric(body, fluid)
    conv = {
        "disk": "disk: I/(rho_f d^5)",
        "rectangle": "2D strip: I per span/(pi rho_f L^4/32)",
    }.get(body.shape, "Eq. 2: I_span/(rho_f L^5)")
    return Dimensionless(U, re, i_star, i_star_disk_equivalent(body.thickness, body.density, body.chord, fluid),
                         body.chord, conv)
