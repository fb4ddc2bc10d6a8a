"""Bodies and fluids -> U, Re, I* (paper Sect. 4.1, Eqs. 1-3)."""

import math

import numpy as np
import pytest

from lightfall.errors import LightfallError
from lightfall.physics.bodies import (
    FLUIDS,
    Fluid,
    check_heavier,
    dimensionless,
    i_star_closed_form,
    i_star_disk_equivalent,
    i_star_numeric,
    make_body,
    make_fluid,
    reynolds,
    terminal_speed,
    validate_outline,
)

WATER_089 = Fluid("water", 997.0, 0.89e-6)  # the paper's worked example uses nu = 0.89e-6


def coin(**kw):
    return make_body("disk", diameter=0.02, thickness=0.0015, density=2700, **kw)


def test_worked_coin_example():
    d = dimensionless(coin(), WATER_089)
    assert d.U == pytest.approx(0.158, rel=0.01)
    assert d.re == pytest.approx(3.55e3, rel=0.02)
    assert d.i_star == pytest.approx(9.94e-3, rel=0.01)
    assert d.i_star_disk == pytest.approx(d.i_star, rel=1e-12)
    # the preset water (nu = 0.893e-6) gives the same within the tolerance
    d2 = dimensionless(coin(), FLUIDS["water"])
    assert d2.re == pytest.approx(3.55e3, rel=0.02)


def test_mass_instead_of_density():
    volume = math.pi * 0.01**2 * 0.0015
    b = make_body("disk", diameter=0.02, thickness=0.0015, mass=2700 * volume)
    assert b.density == pytest.approx(2700, rel=1e-3)  # polygonal area is within 1e-4 of the circle


@pytest.mark.parametrize("body", [
    make_body("disk", diameter=0.02, thickness=0.0015, density=2700),
    make_body("disk", diameter=0.05, thickness=0.0001, density=800),
    make_body("rectangle", length=0.08, width=0.02, thickness=0.0001, density=800),
    make_body("rectangle", length=0.05, width=0.05, thickness=0.002, density=1500),
    make_body("ellipse", length=0.08, width=0.02, thickness=0.0001, density=800),
])
def test_numerical_eq2_matches_closed_forms(body):
    fluid = FLUIDS["air"]
    closed = i_star_closed_form(body, fluid)
    numeric = i_star_numeric(body, fluid, resolution=2048)
    assert numeric == pytest.approx(closed, rel=0.01)


def test_numerical_eq2_converges_with_resolution():
    body = make_body("disk", diameter=0.02, thickness=0.0001, density=2700)
    fluid = FLUIDS["water"]
    # exact for the cylinder including its thickness term m h^2 / 12
    r, h = 0.01, 0.0001
    exact = 2700 * math.pi * r**2 * h * (3 * r**2 + h**2) / 12 / (fluid.density * 0.02**5)
    errors = [abs(i_star_numeric(body, fluid, resolution=n) - exact) for n in (16, 32, 64, 128)]
    assert all(e1 > e2 for e1, e2 in zip(errors, errors[1:]))
    ratios = [e1 / e2 for e1, e2 in zip(errors, errors[1:])]
    assert all(3.5 < q < 4.5 for q in ratios), ratios  # second order in the polygon's vertex count
    assert errors[-1] / exact < 1e-3


def prism_mesh(outline: np.ndarray, thickness: float) -> tuple[np.ndarray, np.ndarray]:
    """A closed triangle mesh of the outline (M, 2) extruded to z in [-h/2, h/2] (m)."""
    m = len(outline)
    bottom = np.column_stack([outline, np.full(m, -thickness / 2)])
    top = np.column_stack([outline, np.full(m, thickness / 2)])
    centre = outline.mean(axis=0)
    v = np.vstack([bottom, top, [[*centre, -thickness / 2], [*centre, thickness / 2]]])
    cb, ct = 2 * m, 2 * m + 1
    faces = []
    for i in range(m):
        j = (i + 1) % m
        faces += [[cb, j, i], [ct, m + i, m + j], [i, j, m + j], [i, m + j, m + i]]
    return v, np.asarray(faces, dtype=np.int64)


def test_mesh_body_matches_outline_body():
    outline = make_body("ellipse", length=0.06, width=0.03, thickness=0.001, density=900).outline
    v, f = prism_mesh(outline, 0.001)
    rot = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # any pose: the principal frame is found
    mesh = make_body("mesh", vertices=v @ rot.T + [1.0, 2.0, 3.0], faces=f, density=900)
    flat = make_body("leaf", outline=outline, thickness=0.001, density=900)
    fluid = FLUIDS["air"]
    assert mesh.thickness == pytest.approx(0.001, rel=1e-6)
    assert mesh.chord == pytest.approx(0.03, rel=1e-3)
    assert i_star_numeric(mesh, fluid) == pytest.approx(i_star_numeric(flat, fluid), rel=1e-5)  # chord from an eigen-frame
    assert dimensionless(mesh, fluid).re == pytest.approx(dimensionless(flat, fluid).re, rel=1e-6)


def test_leaf_outline_uses_the_short_side_as_chord():
    leaf = make_body("leaf", length=0.073, width=0.042, thickness=0.0003, density=600)
    assert leaf.chord == pytest.approx(0.042, rel=1e-6)
    assert leaf.length == pytest.approx(0.073, rel=1e-6)
    # a rotated copy of the same outline is put into its principal frame
    t = 0.7
    rot = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
    turned = make_body("leaf", outline=leaf.outline @ rot.T, thickness=0.0003, density=600)
    assert turned.chord == pytest.approx(leaf.chord, rel=1e-3)


@pytest.mark.parametrize("kwargs, message", [
    (dict(shape="disk", diameter=-0.02, thickness=0.0015, density=2700), "diameter: -0.02 must be > 0"),
    (dict(shape="disk", diameter=0.0, thickness=0.0015, density=2700), "diameter: 0.0 must be > 0"),
    (dict(shape="disk", diameter=0.02, thickness=float("nan"), density=2700), "thickness: nan is not a finite number"),
    (dict(shape="disk", diameter=0.02, thickness=0.001, density=float("inf")), "density: inf is not a finite number"),
    (dict(shape="blob", diameter=0.02, thickness=0.001, density=1), "shape: 'blob' is not a known shape; allowed: disk"),
    (dict(shape="rectangle", length=0.01, width=0.02, thickness=0.001, density=900), "width: 0.02 must be <= length"),
    (dict(shape="leaf", outline=[[0, 0], [1, 1], [1, 0], [0, 1]], thickness=0.001, density=900), "not a simple polygon"),
    (dict(shape="leaf", outline=[[0, 0], [1, 1]], thickness=0.001, density=900), ">= 3 (x, y) points"),
    (dict(shape="disk", diameter=0.02, thickness=0.001), "density: none given"),
])
def test_bad_bodies_give_clear_errors(kwargs, message):
    shape = kwargs.pop("shape")
    with pytest.raises(LightfallError) as e:
        make_body(shape, **kwargs)
    assert message in str(e.value)
    assert "\n" not in str(e.value)


def test_body_lighter_than_fluid_is_refused():
    with pytest.raises(LightfallError, match=r"density: 800 kg/m\^3 must be > the fluid's density 997 kg/m\^3 \(water\)"):
        dimensionless(make_body("disk", diameter=0.02, thickness=0.001, density=800), FLUIDS["water"])


def test_array_numbers_equal_the_scalar_ones_bit_for_bit():
    """The per-body arrays of a population (lightfall.simulation.build.scene_bodies) and one body's
    dimensionless() use the same functions, so they agree exactly."""
    water = FLUIDS["water"]
    h = np.array([0.0015, 0.001, 3e-4])
    rho = np.array([2700.0, 1100.0, 8000.0])
    L = np.array([0.02, 0.031, 0.005])
    U = terminal_speed(h, rho, water)
    re = reynolds(U, L, water)
    i_disk = i_star_disk_equivalent(h, rho, L, water)
    for k in range(3):
        d = dimensionless(make_body("disk", diameter=L[k], thickness=h[k], density=rho[k]), water)
        assert (d.U, d.re, d.i_star_disk) == (U[k], re[k], i_disk[k])
    assert U[0] == math.sqrt(0.0015 * (2700 / 997 - 1) * 9.81)
    check_heavier(rho, water)
    with pytest.raises(LightfallError, match=r"^e\.density: 990 kg/m\^3 must be > the fluid's density 997"):
        check_heavier(np.array([2700.0, 990.0]), water, "e.")


def test_fluids():
    assert make_fluid("AIR") == FLUIDS["air"]
    assert make_fluid("water", kinematic_viscosity=0.89e-6).kinematic_viscosity == 0.89e-6
    assert make_fluid(None, 1000.0, 1e-6).density == 1000.0
    with pytest.raises(LightfallError, match="fluid: 'oil' is not a known fluid; allowed: air, water"):
        make_fluid("oil")
    with pytest.raises(LightfallError, match="fluid-density: -1.0 must be > 0"):
        make_fluid("water", density=-1.0)


def test_outline_validation_orients_counter_clockwise():
    square_cw = [[0, 0], [0, 1], [1, 1], [1, 0]]
    p = validate_outline(square_cw)
    assert 0.5 * np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1]) > 0
