"""Intermittent regimes (lightfall.physics.regimes, lightfall.kernels.regime; docs/design.md §15): bodies
near the flutter-tumble boundary flutter, tumble and switch; splices continuous in orientation
and angular velocity. Measured from the written USD with benchmarks/falls.py, which reads the
file with pxr alone."""

import numpy as np
import pytest

from benchmarks import falls
from lightfall.analysis import stats
from lightfall.cli import main
from lightfall.kernels.flags import Motion
from lightfall.physics.regimes import INTERMITTENCY, intermittent, tumble_share

PAPER = """
fluid = "air"
[scene]
fps = {fps}
duration = {duration}
substeps = 1
seed = 4
[[emitter]]
name = "paper"
shape = "rectangle"
length = 0.10
width = 0.07
thickness = 0.0001
density = 800
count = {count}
region = {{ kind = "box", center = [0.0, 0.0, 4.0], size = [1.0, 1.0, 0.2] }}
release = {{ at = 0.0 }}
"""


def write(tmp_path, name, fps, duration, count):
    scene = tmp_path / f"{name}.toml"
    scene.write_text(PAPER.format(fps=fps, duration=duration, count=count))
    out = tmp_path / f"{name}.usdc"
    assert main(["run", str(scene), "-o", str(out), "--no-progress", "--device", "cpu"]) == 0
    return out


def test_tumbling_share_crosses_the_boundary():
    """Half the fall tumbling on the diagram's tumbling line, monotone, 10-90 % within a third
    of a decade either side; bodies farther away keep the diagram's regime, and the episode
    chain's stationary share of tumbling, p_F / (p_F + p_T), is the body's share."""
    y = INTERMITTENCY.log_i_center + np.array([-1.0, -0.33, 0.0, 0.33, 1.0])
    p = tumble_share(y)
    assert p[2] == pytest.approx(0.5) and np.all(np.diff(p) > 0)
    assert p[1] == pytest.approx(0.1, abs=0.01) and p[3] == pytest.approx(0.9, abs=0.01)
    regime, episode = intermittent(y, np.full(5, int(Motion.TC)))
    assert list(regime) == [Motion.TC] * 5 and np.all(episode[[0, 4]] == 0) and np.all(episode[1:4] > 0)
    share = episode[1:4, 0] / episode[1:4].sum(axis=1)
    assert share == pytest.approx(p[1:4])
    # the helix and spiral keep their regime whatever the I* given
    regime, episode = intermittent(y[1:4], np.full(3, int(Motion.TH)))
    assert np.all(regime == Motion.TH) and np.all(episode == 0)


@pytest.fixture(scope="module")
def paper_24(tmp_path_factory):
    return falls.measure(write(tmp_path_factory.mktemp("paper"), "paper", 24, 3.0, 120))["paper"]


def test_paper_flutters_tumbles_and_switches(paper_24):
    """A 10 x 7 cm sheet of 80 g/m^2 paper (disk I* 0.047, 0.07 decades above the tumbling line:
    it should tumble a little over half its fall) tumbles 20-80 % and flutters >= 15 % of its
    airborne frames, and at least 30 % of the sheets do both within a 4 m drop (at the
    4-segment episodes, about 3 switches a sheet over 3 s)."""
    assert 0.2 <= paper_24["tumbling"] <= 0.8
    assert paper_24["fluttering"] >= 0.15
    assert paper_24["both_flutter_and_tumble"] >= 0.3


def test_paper_loses_its_period(paper_24):
    """A chaotic fall: the lateral velocity's autocorrelation after 5 periods is below 0.5."""
    assert paper_24["autocorrelation_5"] is not None and paper_24["autocorrelation_5"] <= 0.5


def test_no_pops_at_1200_fps(tmp_path):
    """At 1200 fps (0.83 ms a frame) no frame rotates more than 3x the median of its 10
    neighbours + 1 deg while sheets switch between flutter and tumble, and the written angular
    velocity is the orientation's rate: the rotation between two frames is the mean of their
    angular velocities times the frame within 0.2 deg (second order in the frame: 0.01-0.03
    deg measured)."""
    r = falls.measure(write(tmp_path, "paper1200", 1200, 1.0, 12))["paper"]
    assert r["pop_frames_tested"] > 10000
    assert r["pops"] == 0
    assert r["rate_miss_max_deg"] <= 0.2


def test_stats_reports_the_regime_mix(tmp_path, capsys):
    """`lightfall stats` reports the regime mix, the autocorrelation and the pops."""
    out = write(tmp_path, "paper_stats", 24, 2.0, 30)
    capsys.readouterr()
    assert main(["stats", str(out)]) == 0
    text = capsys.readouterr().out
    for label in ("tumbling (airborne frames)", "fluttering (airborne frames)", "pops per body-second",
                  "lateral velocity autocorrelation after 5 periods"):
        assert label in text


def test_frame_regimes_of_known_motions():
    """The stats' frame classes: a plate turning over steadily tumbles, one on a circle with its
    normal up is helical, one swinging back and forth flutters."""
    t = np.arange(0.0, 2.0, 1 / 120)
    w = 2 * np.pi * 2.0
    up_tumble = np.cos(w * t / 2)  # turns over twice a second
    up_flat = np.ones_like(t)
    circle = np.column_stack([-np.sin(w * t), np.cos(w * t)])
    swing = np.column_stack([np.cos(w * t), np.zeros_like(t)])
    inner = slice(40, -40)
    assert np.all(stats.frame_regimes(t, up_tumble, swing)[inner] == 3)
    assert np.all(stats.frame_regimes(t, up_flat, circle)[inner] == 2)
    assert np.all(stats.frame_regimes(t, up_flat, swing)[inner] == 1)


def test_episodes_are_the_bodys_own_at_any_count_scale(tmp_path):
    """An intermittent body's episodes come from its own (seed, id) stream: the first 12 sheets
    of a scene of 24 written at count scale 0.5 follow the paths of the same 12 at scale 1."""
    scene = tmp_path / "p.toml"
    scene.write_text(PAPER.format(fps=24, duration=2.0, count=24))
    paths = {}
    for scale in ("1", "0.5"):
        out = tmp_path / f"p{scale}.usdc"
        assert main(["run", str(scene), "-o", str(out), "--no-progress", "--device", "cpu",
                     "--count-scale", scale]) == 0
        name, t, pos, q, *_ = falls.read(out)[0]
        paths[scale] = (pos, q)
    assert paths["0.5"][0].shape[1] == 12
    assert np.array_equal(paths["0.5"][0], paths["1"][0][:, :12])
    assert np.array_equal(paths["0.5"][1], paths["1"][1][:, :12])
    assert np.ptp(paths["1"][0][:, :, 2], axis=0).min() > 1.0  # they fell while compared
