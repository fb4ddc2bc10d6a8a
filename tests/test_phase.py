"""The Re-I* phase diagram (Fig. 3; docs/design.md §3) and the classifier."""

import itertools

import numpy as np
import pytest

from lightfall.errors import LightfallError
from lightfall.physics.bodies import FLUIDS, make_body
from lightfall.physics.phase import (
    PHASE_DIAGRAM,
    PhaseBoundaries,
    PhaseDiagram,
    Regime,
    classify,
    classify_body,
    classify_many,
)


def test_paper_examples_given_as_overrides():
    assert classify_body(re=6.8e3, i_star=2.2e-3).regime == Regime.PS  # paper ellipse, Fig. 16
    assert classify_body(re=1.2e4, i_star=6.3e-3).regime == Regime.TH  # leaf, Fig. 17a
    assert classify(3.55e3, 9.94e-3) == Regime.PF  # coin, Fig. 15


def test_coin_body_is_fluttering():
    coin = make_body("disk", diameter=0.02, thickness=0.0015, density=2700)
    c = classify_body(coin, FLUIDS["water"])
    assert c.regime == Regime.PF and c.source == "phase diagram"


@pytest.mark.parametrize("i_star", [1e-6, 1e-3, 1e-2, 0.1, 10.0, 1e4])
def test_low_reynolds_is_steady_descent(i_star):
    assert classify(99.0, i_star) == Regime.SD
    assert classify(1e-3, i_star) == Regime.SD


def test_dense_thick_body_at_high_re_tumbles():
    # a thick steel plate in air: I* of order 10, Re of order 1e4
    plate = make_body("rectangle", length=0.05, width=0.03, thickness=0.005, density=7800)
    c = classify_body(plate, FLUIDS["air"])
    assert c.re > 1e3 and c.i_star_disk > 1
    assert c.regime == Regime.PT


def test_physical_paper_tumbles_as_spec_says():
    paper = make_body("ellipse", length=0.08, width=0.02, thickness=0.0001, density=800)
    c = classify_body(paper, FLUIDS["air"])
    assert 0.05 < c.i_star_disk < 5
    assert c.regime == Regime.PT


def test_boundaries_are_half_open_as_the_table():
    b = PhaseBoundaries()
    # each regime's lower/left edges belong to it
    assert PHASE_DIAGRAM.locate(b.log_re_steady, 0.0) == Regime.PT
    assert PHASE_DIAGRAM.locate(2.5, b.log_i_tumble) == Regime.PT
    assert PHASE_DIAGRAM.locate(2.5, b.log_i_chaos) == Regime.TC
    assert PHASE_DIAGRAM.locate(b.log_re_3d, -2.2) == Regime.TH
    assert PHASE_DIAGRAM.locate(3.29, -2.2) == Regime.PF
    assert PHASE_DIAGRAM.locate(4.0, b.log_i_helix) == Regime.PF
    assert PHASE_DIAGRAM.locate(4.0, b.log_i_spiral) == Regime.TH
    assert PHASE_DIAGRAM.locate(4.0, b.log_i_spiral - 1e-9) == Regime.PS


def test_regions_tile_the_plane_and_match_the_table():
    """Every point of a fine grid lies in exactly one region, the one the design's table names
    (docs/design.md §3)."""

    def table(x, y):
        if x < 2:
            return Regime.SD
        if y >= -1.4:
            return Regime.PT
        if y >= -1.9:
            return Regime.TC
        if x < 3.3 or y >= -2.15:
            return Regime.PF
        return Regime.TH if y >= -2.45 else Regime.PS

    xs = np.linspace(-1, 7, 81) + 1e-6
    ys = np.linspace(-5, 2, 71) + 1e-6
    for x, y in itertools.product(xs, ys):
        hits = [r for r, poly in PHASE_DIAGRAM.regions.items() if PhaseDiagram._inside(poly, x, y)]
        assert hits == [table(x, y)], (x, y, hits)
    X, Y = np.meshgrid(xs, ys)
    many = classify_many(10**X, 10**Y)
    assert all(many.flat[i] == table(X.flat[i], Y.flat[i]) for i in range(X.size))


def test_far_outside_the_frame_is_clamped():
    assert classify(1e30, 1e-30) == Regime.PS
    assert classify(1e30, 1e30) == Regime.PT


def test_overrides():
    coin = make_body("disk", diameter=0.02, thickness=0.0015, density=2700)
    assert classify_body(coin, FLUIDS["water"], regime="TH").regime == Regime.TH
    assert classify_body(coin, FLUIDS["water"], regime=6).regime == Regime.PS
    assert classify_body(coin, FLUIDS["water"], i_star=2.2e-3).regime == Regime.PS
    assert classify_body(coin, FLUIDS["water"], re=50).regime == Regime.SD
    with pytest.raises(LightfallError, match="regime: 'XX' is not a regime; allowed: SD \\(L1\\)"):
        classify_body(re=1e3, i_star=1e-2, regime="XX")
    with pytest.raises(LightfallError, match="re: -5.0 must be > 0"):
        classify_body(re=-5.0, i_star=1e-2)


def test_diagram_is_data():
    moved = PhaseDiagram(PhaseBoundaries(log_re_3d=4.0))
    assert moved.classify(6.8e3, 2.2e-3) == Regime.PF
    assert PHASE_DIAGRAM.classify(6.8e3, 2.2e-3) == Regime.PS



def test_fuzzy_boundary_draws_the_regime_only_near_a_line():
    """With the boundary width w (a Gaussian jitter of log10 Re and log10 I*), 4000 bodies:
    far from every line (PT at I* = 1, 1.4 decades = 28 w away) all keep their regime; in the
    middle of the TH band (0.15 decades = 3 w from both lines) the expected share that crosses is
    2 P(n > 3) = 0.27 %, bounded here by 1 %; on the PF / TH line about half take each side (0.5
    within 4 binomial standard deviations, 0.032); width 0 is the sharp diagram."""
    from lightfall.physics.phase import BOUNDARY_WIDTH, classify_fuzzy

    assert BOUNDARY_WIDTH == pytest.approx(0.05)
    rng = np.random.default_rng(3)
    n = 4000
    n1, n2 = rng.standard_normal(n), rng.standard_normal(n)
    re = np.full(n, 1e4)
    assert np.all(classify_fuzzy(re, np.ones(n), n1, n2) == Regime.PT)
    mid_th = classify_fuzzy(re, np.full(n, 10 ** -2.3), n1, n2)
    assert np.mean(mid_th != Regime.TH) < 0.01
    on_line = classify_fuzzy(re, np.full(n, 10 ** -2.15), n1, n2)
    assert set(np.unique(on_line).tolist()) <= {int(Regime.PF), int(Regime.TH)}
    assert abs(np.mean(on_line == Regime.PF) - 0.5) < 4 * np.sqrt(0.25 / n)
    assert np.array_equal(classify_fuzzy(re, np.full(n, 10 ** -2.15), n1, n2, width=0.0),
                          classify_many(re, np.full(n, 10 ** -2.15)))


def _points_on_the_lines(rng, n, diagram=PHASE_DIAGRAM):
    """log10 (Re, I*) points: a third anywhere (beyond the frame too), a third on a vertex
    coordinate or its clamp in x, a third in y, each moved by 0 to 3 ulps either way."""
    b = diagram.boundaries
    xs = np.unique(np.concatenate([p[:, 0] for p in diagram.regions.values()] + [[b.x_max - 1e-9]]))
    ys = np.unique(np.concatenate([p[:, 1] for p in diagram.regions.values()] + [[b.y_max - 1e-9]]))
    x, y = rng.uniform(-14.0, 14.0, n), rng.uniform(-14.0, 8.0, n)
    k = n // 3
    x[:k] = rng.choice(xs, k)
    y[k:2 * k] = rng.choice(ys, k)
    ulps = rng.integers(-3, 4, n)
    x = x + ulps * np.spacing(x)
    y = y + ulps[::-1] * np.spacing(y)
    return x, y


@pytest.mark.parametrize("slanted", [False, True])
def test_classify_many_is_the_point_test_on_and_beside_every_line(slanted):
    """The vectorised classifier gives each point exactly the region of the scalar polygon test
    (PhaseDiagram.locate), on the lines and an ulp or three beside them; also for a diagram
    with a slanted edge (its own crossing test, no cell table)."""
    diagram = PhaseDiagram()
    if slanted:  # move one corner of PF and TH's shared edge: that edge is no longer vertical
        pf, th = diagram.regions[Regime.PF], diagram.regions[Regime.TH]
        pf[2] = th[3] = [3.5, diagram.boundaries.log_i_helix]
    rng = np.random.default_rng(11)
    x, y = _points_on_the_lines(rng, 3000, diagram)
    many = classify_many(10.0**x, 10.0**y, diagram)
    lx, ly = np.log10(10.0**x), np.log10(10.0**y)  # what classify_many takes the logarithms to be
    assert [int(diagram.locate(float(a), float(c))) for a, c in zip(lx, ly)] == many.tolist()


def test_classify_fuzzy_is_the_sharp_classifier_of_the_jittered_numbers():
    """The fuzzy classifier is classify_many of 10^(log10 Re + w n1), 10^(log10 I* + w n2) for
    every body, bit for bit, also where the jittered logarithm lands on a line or an ulp beside
    it, where log10(10^y) and y may lie on either side: a diagram whose tumbling line is such a
    y (the first of a fixed scan where the round trip moves it; |y| < 1 has many)."""
    from lightfall.physics.phase import BOUNDARY_WIDTH, classify_fuzzy

    scan = -0.5 + np.arange(1, 20001) * 1e-6
    line = float(scan[np.log10(10.0**scan) != scan][0])
    diagram = PhaseDiagram(PhaseBoundaries(log_i_tumble=line))
    rng = np.random.default_rng(12)
    n = 30000
    x, y = _points_on_the_lines(rng, n, diagram)
    y[2 * n // 3:] = line + rng.integers(-3, 4, n - 2 * n // 3) * np.spacing(line)
    n1, n2 = rng.standard_normal(n), rng.standard_normal(n)
    # bodies whose jittered logarithm is (about) the point: log10 Re = x - w n1
    re, i_star = 10.0 ** (x - BOUNDARY_WIDTH * n1), 10.0 ** (y - BOUNDARY_WIDTH * n2)
    jx = np.log10(re) + BOUNDARY_WIDTH * n1
    jy = np.log10(i_star) + BOUNDARY_WIDTH * n2
    moved = np.log10(10.0**jy)
    assert np.any((jy < line) != (moved < line))  # the round trip does take some across the line
    assert np.array_equal(classify_fuzzy(re, i_star, n1, n2, diagram=diagram),
                          classify_many(10.0**jx, 10.0**jy, diagram))
