"""The parameter dataclasses (motion, launch, orientation models, trajectory database) are
validated by pydantic on the configuration base: a bad value, an unknown keyword or a bad
combination is one line naming the field, the value and what is allowed, also through
dataclasses.replace, and a good value is kept as given."""

import dataclasses

import pytest

from lightfall.errors import LightfallError
from lightfall.physics.database import DatabaseParams
from lightfall.physics.orientation import APWParams, Eq4Params
from lightfall.physics.primitives import MotionParams
from lightfall.simulation.types import LaunchOptions


@pytest.mark.parametrize("make, message", [
    (lambda: MotionParams(settle_tme=0.3), "params.settle_tme: unknown key; did you mean 'settle_time'?"),
    (lambda: dataclasses.replace(MotionParams(), settle_time=0.0),
     "params.settle_time: 0.0 is not allowed; allowed: a finite number > 0 (s)"),
    (lambda: MotionParams(chaos_min=5.0, chaos_max=1.0), "params.chaos_min: 5.0 is not allowed; allowed: <= chaos_max (1.0)"),
    (lambda: MotionParams(deviation={"SD": 0.1}),
     "params.deviation: {'SD': 0.1} is not allowed; allowed: a finite c_i >= 0 for each of SD, PT, TC, PF, TH, PS"),
    (lambda: MotionParams(gravity="9.81"), "params.gravity: '9.81' is not allowed; allowed: a finite number > 0 (m/s^2)"),
    (lambda: LaunchOptions(fast_math="yes"), "options.fast_math: 'yes' is not allowed; allowed: True or False"),
    (lambda: LaunchOptions(overlap=0), "options.overlap: 0 is not allowed; allowed: a whole number 1..16 (1: one range)"),
    (lambda: Eq4Params(gravity=0.0), "eq4.gravity: 0.0 must be > 0"),
    (lambda: APWParams(beta=1.0), "apw.beta: 1.0 must be in [0, 1)"),
    (lambda: APWParams(mu1=True), "apw.mu1: True is not a number; a finite real number is required"),
    (lambda: DatabaseParams(flutter_ay=(0.0, -0.1)), "flutter_ay: -0.1 must be >= 0"),
    (lambda: DatabaseParams(eq4_tumble=(), apw_tumble_i_star=()),
     "eq4_tumble, apw_tumble_i_star: both empty; tumble segments need a source"),
    (lambda: DatabaseParams(kmeans_seed=-1), "kmeans_seed: -1 must be an integer >= 0"),
])
def test_bad_parameters_are_one_line(make, message):
    with pytest.raises(LightfallError) as err:
        make()
    assert str(err.value) == message


def test_good_parameters_are_kept():
    """Values pass through unchanged (as floats), so the kernels and the cache key see the
    same numbers as before; replace() keeps the other fields."""
    p = dataclasses.replace(MotionParams(), glide_tilt=0.25)
    assert p.glide_tilt == 0.25 and p.settle_time == MotionParams().settle_time
    assert Eq4Params(lift=3).row() == (4.1, 0.9, 3.0, 21.0, -1.0, 1.0)
    assert LaunchOptions(block_dim=1024, max_registers=64) == LaunchOptions(max_registers=64, block_dim=1024)
    assert DatabaseParams(flutter_u=[0.2, 0.3]).flutter_u == (0.2, 0.3)
