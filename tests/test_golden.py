"""The advance kernels against their golden trajectories (tests/golden: the default kernel in a
turbulent 2D wind, the shot kernel with colliders and a wind volume; regenerate with
``python -m tests.golden regen``, see tests/golden/__init__.py). Every frame's flags (Markov
state, side, release, settle, landing) and database segment must be the same; positions,
orientations and rates agree to float32 rounding accumulated over 2 s (on a GPU also its
fast-math transcendentals)."""

import numpy as np
import pytest

from lightfall.kernels.flags import MOTION_COUNT, BodyFlags
from tests import golden

#: (absolute, relative) tolerance per field: m, unit quaternion, m/s, rad/s.
TOLERANCE = {"position": (2e-5, 1e-5), "orientation": (2e-5, 0.0), "velocity": (2e-4, 1e-4),
             "angular_velocity": (2e-3, 1e-4)}


@pytest.mark.parametrize("case", golden.CASES)
def test_kernel_reproduces_its_golden_trajectories(database, device, case):
    want = dict(np.load(golden.path(case)))
    got = golden.record(case, database, device)
    assert set(got) == set(want)
    for name in ("flags", "segment_index"):
        frame = np.argwhere((got[name] != want[name]).any(axis=1))
        assert frame.size == 0, f"{case}: {name} differs from frame {frame.min() if frame.size else None} on"
    for name, (atol, rtol) in TOLERANCE.items():
        np.testing.assert_allclose(got[name], want[name], atol=atol, rtol=rtol, err_msg=f"{case}: {name}")


def test_golden_cases_exercise_the_kernels():
    """The goldens hold every motion, splices, landings and motion in the wind (so that they
    guard those paths), in files that stay small."""
    default, shot = (dict(np.load(golden.path(c))) for c in golden.CASES)
    for d in (default, shot):
        flags = d["flags"].astype(int)
        assert ((flags[-1] & int(BodyFlags.LANDED)) != 0).sum() >= 2
        assert len(np.unique(d["segment_index"][d["segment_index"] >= 0])) > 5  # splices into new segments
    assert set(np.unique(default["flags"] & int(BodyFlags.STATE_MASK))) == set(range(1, MOTION_COUNT + 1))
    drift = default["position"][-1, :, :2] - default["position"][0, :, :2]
    assert np.linalg.norm(drift, axis=1).min() > 1.0  # carried by the 3 m/s wind
    assert sum(golden.path(c).stat().st_size for c in golden.CASES) < 100_000
