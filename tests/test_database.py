"""The precomputed trajectory database (paper Sect. 4.2, docs/design.md §4)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import lightfall.physics.database as dbm
from lightfall.errors import LightfallError
from lightfall.physics.database import (
    KIND_FLUTTER,
    KIND_TUMBLE,
    SIDE_LEFT,
    SIDE_RIGHT,
    SOURCE_APW,
    SOURCE_EQ4_TUMBLE,
    SOURCE_EQ6_EQ4,
    DatabaseParams,
    TrajectoryDatabase,
    build_database,
    cache_path,
    harmonic_segment,
    load_database,
)

#: A small database for the cache tests (fewer runs and sweep values).
SMALL = DatabaseParams(flutter_u=(0.2, 0.3), flutter_ax=(0.1, 0.3, 0.5), flutter_ay=(0.0, 0.1),
                       eq4_flutter_lift=(3.0, 7.0), apw_flutter_i_star=(0.5,), eq4_tumble=((10.0, 630.0),),
                       apw_tumble_i_star=(1.35,), t_window=40.0, flutter_classes=3, tumble_classes=2)


@pytest.fixture(scope="module")
def db(device):
    return build_database(DatabaseParams(), device=device)


def per_segment(db, a):
    return a.reshape(db.num_segments, db.samples_per_segment, *a.shape[1:])


def test_layout_and_counts(db):
    db.validate()
    n = db.samples_per_segment
    assert n == 33
    assert 200 <= db.num_segments <= 2000
    assert db.num_samples == db.num_segments * n
    np.testing.assert_array_equal(db.segment_sample_start, np.arange(db.num_segments + 1) * n)
    kinds = set(db.segment_kind.tolist())
    assert kinds == {KIND_FLUTTER, KIND_TUMBLE}
    # both orientation models are used and each segment says which one made it
    flutter = db.segment_kind == KIND_FLUTTER
    assert set(db.segment_source[flutter].tolist()) == {SOURCE_EQ6_EQ4, SOURCE_APW}
    assert set(db.segment_source[~flutter].tolist()) == {SOURCE_APW, SOURCE_EQ4_TUMBLE}
    pos = per_segment(db, db.sample_pos)
    np.testing.assert_array_equal(pos[:, 0], 0.0)
    np.testing.assert_allclose(db.segment_feature, pos[:, -1] - pos[:, 0], atol=1e-6)
    np.testing.assert_allclose(db.segment_duration, math.pi, rtol=1e-7)
    np.testing.assert_allclose(db.segment_descent_rate, -db.segment_feature[:, 1] / db.segment_duration, rtol=1e-6)
    assert np.all(db.segment_descent_rate > 0)
    assert np.all(np.sign(db.segment_feature[:, 0]) == db.segment_side)


def test_flutter_segments_start_and_end_at_turning_points(db):
    """Horizontal and angular velocity vanish at both ends, the vertical velocity is -1 there, so
    any flutter segment splices onto any other with continuous velocity."""
    f = db.segment_kind == KIND_FLUTTER
    vel = per_segment(db, db.sample_vel)[f]
    om = per_segment(db, db.sample_omega)[f]
    th = per_segment(db, db.sample_theta)[f]
    for end in (0, -1):
        np.testing.assert_allclose(vel[:, end, 0], 0.0, atol=1e-6)
        np.testing.assert_allclose(vel[:, end, 1], -1.0, atol=1e-6)
        np.testing.assert_allclose(om[:, end], 0.0, atol=1e-6)
    # the tilt is at one extreme at the start and the opposite one at the end; a right glide
    # starts with its leading (+s) edge down (theta > 0 lowers the +s edge) and ends pitched up
    right = db.segment_side[f] == SIDE_RIGHT
    assert np.all(th[right, 0] > 0) and np.all(th[right, -1] < 0)
    amp = np.abs(th).max(axis=1)
    np.testing.assert_allclose(np.abs(th[:, 0]), amp, rtol=1e-6)
    np.testing.assert_allclose(th[:, -1], -th[:, 0], rtol=1e-4, atol=1e-5)
    # end velocity of every segment = start velocity of every other one
    ends, starts = vel[:, -1], vel[:, 0]
    assert np.abs(ends[:, None, :] - starts[None, :, :]).max() < 1e-6
    # the orientation varies across the database (several model parameter sets)
    assert np.degrees(amp.min()) < 10 and np.degrees(amp.max()) > 40
    assert len(np.unique(np.round(amp, 4))) >= 8


def test_flutter_feature_vectors_are_those_of_eq6(db):
    """V = (+-2 A_x / Omega, -U pi / Omega), in units of L = U / Omega."""
    f = np.nonzero(db.segment_kind == KIND_FLUTTER)[0]
    omega = db.build_params.omega
    ax, ay, u = db.segment_eq6[f].astype(np.float64).T
    L = u / omega
    expect = np.stack([db.segment_side[f] * 2 * ax / omega, -u * math.pi / omega], axis=1) / L[:, None]
    np.testing.assert_allclose(db.segment_feature[f], expect, rtol=1e-5, atol=1e-5)
    # the sweep covers the parameters as given (Fig. 5)
    p = db.build_params
    ratios = {(round(ax / u, 9), round(ay / u, 9)) for u in p.flutter_u for ax in p.flutter_ax for ay in p.flutter_ay}
    assert len(f) == 2 * len(ratios)
    got = {(round(float(a) / float(c), 5), round(float(b) / float(c), 5)) for a, b, c in db.segment_eq6[f]}
    assert got == {(round(x, 5), round(y, 5)) for x, y in ratios}


def test_flutter_positions_are_eq6(db):
    """Samples are Eq. 6 (dimensional, Omega = 9.8) between turning points, divided by U / Omega."""
    n = db.samples_per_segment
    pos = per_segment(db, db.sample_pos)
    vel = per_segment(db, db.sample_vel)
    omega = db.build_params.omega
    for i in np.nonzero(db.segment_kind == KIND_FLUTTER)[0][::7]:
        ax, ay, u = (float(x) for x in db.segment_eq6[i])
        k = 0 if db.segment_side[i] > 0 else 1
        tk = (2 * k + 1) * math.pi / (2 * omega)
        t = tk + np.linspace(0.0, math.pi / omega, n)
        x = -(ax / omega) * np.sin(omega * t)
        y = -u * t - ay / (2 * omega) * np.cos(2 * omega * t)
        L = u / omega
        np.testing.assert_allclose(pos[i, :, 0], (x - x[0]) / L, atol=2e-6)
        np.testing.assert_allclose(pos[i, :, 1], (y - y[0]) / L, atol=2e-6)
        xd = -ax * np.cos(omega * t)
        yd = -u + ay * np.sin(2 * omega * t)
        np.testing.assert_allclose(vel[i, :, 0], xd / u, atol=2e-6)  # d(x/L)/d(Omega t) = xdot / U
        np.testing.assert_allclose(vel[i, :, 1], yd / u, atol=2e-6)


def test_tumble_segments_turn_by_pi_monotonically_and_drift_to_one_side(db):
    t = np.nonzero(db.segment_kind == KIND_TUMBLE)[0]
    assert len(t) >= 8
    side = db.segment_side[t][:, None].astype(np.float64)
    th = per_segment(db, db.sample_theta)[t]
    om = per_segment(db, db.sample_omega)[t]
    pos = per_segment(db, db.sample_pos)[t]
    vel = per_segment(db, db.sample_vel)[t]
    np.testing.assert_array_equal(th[:, 0], 0.0)
    # backspin: a right-drifting tumble turns its +s edge up, theta 0 -> -pi (theta > 0 lowers +s)
    np.testing.assert_allclose(th[:, -1], -side[:, 0] * math.pi, rtol=1e-7)
    assert np.all(np.diff(th, axis=1) * side < 0)  # monotonic
    assert np.all(om * side < 0)
    assert np.all(vel[:, :, 0] * side > 0)  # the drift never reverses: one side throughout
    assert np.all(pos[:, 1:, 0] * side > 0)
    # sustained descent: the velocity at the end matches the next half-turn's start (periodic runs)
    np.testing.assert_allclose(vel[:, -1], vel[:, 0], atol=0.02)


def test_mirrored_twins(db):
    """Every segment exists for both sides: 2i is a right glide, 2i+1 its mirror (s, theta -> -s, -theta)."""
    pos = per_segment(db, db.sample_pos)
    th = per_segment(db, db.sample_theta)
    r = np.arange(0, db.num_segments, 2)
    assert np.all(db.segment_side[r] == SIDE_RIGHT) and np.all(db.segment_side[r + 1] == SIDE_LEFT)
    np.testing.assert_array_equal(db.segment_mirror[r], r + 1)
    np.testing.assert_array_equal(pos[r + 1, :, 0], -pos[r, :, 0])
    np.testing.assert_array_equal(pos[r + 1, :, 1], pos[r, :, 1])
    np.testing.assert_array_equal(th[r + 1], -th[r])
    np.testing.assert_array_equal(db.segment_kind[r + 1], db.segment_kind[r])


def test_classes_are_kmeans_classes_of_one_kind_and_side(db):
    C = db.num_classes
    assert C == 2 * (db.build_params.flutter_classes + db.build_params.tumble_classes)
    np.testing.assert_array_equal(np.sort(db.class_members), np.arange(db.num_segments))
    for c in range(C):
        m = db.class_segments(c)
        assert len(m) > 0
        assert np.all(db.segment_class[m] == c)
        assert np.all(db.segment_kind[m] == db.class_kind[c])
        assert np.all(db.segment_side[m] == db.class_side[c])
        np.testing.assert_allclose(db.class_centroid[c], db.segment_feature[m].mean(axis=0), atol=1e-4)
    # converged k-means: each segment's nearest centroid of its kind and side is its own class
    for i in range(db.num_segments):
        same = np.nonzero((db.class_kind == db.segment_kind[i]) & (db.class_side == db.segment_side[i]))[0]
        d = np.linalg.norm(db.class_centroid[same] - db.segment_feature[i], axis=1)
        assert d[same == db.segment_class[i]][0] <= d.min() + 1e-5


def test_device_database_is_the_database_in_the_kernels_layout(db, device):
    """The one device copy the kernels read: each sample one (s, z, ds, dz, theta, dtheta) record,
    and the classes regrouped by (kind, side) with their members and centroids, so that the
    search tree's scan of one group finds the class the host's nearest-centroid rule finds."""
    from lightfall.simulation.simulator import device_database

    d = device_database(db, device)
    assert d.samples_per_segment == db.samples_per_segment and d.segment_count == db.num_segments
    assert d.class_count == db.num_classes
    rec = d.samples.numpy()
    np.testing.assert_array_equal(rec[:, 0:2], db.sample_pos)
    np.testing.assert_array_equal(rec[:, 2:4], db.sample_vel)
    np.testing.assert_array_equal(rec[:, 4], db.sample_theta)
    np.testing.assert_array_equal(rec[:, 5], db.sample_omega)
    np.testing.assert_array_equal(d.segment_scale.numpy(), np.column_stack([db.segment_duration,
                                                                           db.segment_descent_rate]).astype(np.float32))
    np.testing.assert_array_equal(d.segment_mirror.numpy(), db.segment_mirror)
    group_start = d.class_group_start.numpy()
    kind, side, centroid = d.class_kind.numpy(), d.class_side.numpy(), d.class_centroid.numpy()
    start, members = d.class_member_start.numpy(), d.class_members.numpy()
    assert group_start[0] == 0 and group_start[-1] == db.num_classes and np.all(np.diff(group_start) >= 0)
    host = {(int(db.class_kind[c]), int(db.class_side[c]), tuple(db.class_centroid[c])):
            sorted(db.class_members[db.class_member_start[c]:db.class_member_start[c + 1]]) for c in range(db.num_classes)}
    seen = []
    for g in range(4):
        for c in range(group_start[g], group_start[g + 1]):
            assert 2 * kind[c] + (side[c] > 0) == g  # every class in the group of its kind and side
            key = (int(kind[c]), int(side[c]), tuple(centroid[c]))
            assert sorted(members[start[c]:start[c + 1]]) == host[key]
            assert np.all(db.segment_kind[members[start[c]:start[c + 1]]] == kind[c])
            seen.append(key)
    assert sorted(seen) == sorted(host)  # each class once


def test_harmonic_segment_sides():
    pr, vr = harmonic_segment(1.5, 0.4, SIDE_RIGHT, 17)
    pl, vl = harmonic_segment(1.5, 0.4, SIDE_LEFT, 17)
    np.testing.assert_allclose(pl * [-1, 1], pr, atol=1e-12)
    np.testing.assert_allclose(vl * [-1, 1], vr, atol=1e-12)
    assert pr[-1, 0] == pytest.approx(3.0) and pr[-1, 1] == pytest.approx(-math.pi)


def test_cache_same_params_same_bytes_changed_params_rebuild(tmp_path, device, monkeypatch):
    calls = []
    real_build = dbm.build_database

    def counting_build(params, device="cpu", progress=False):
        calls.append(params)
        return real_build(params, device=device, progress=progress)

    monkeypatch.setattr(dbm, "build_database", counting_build)
    a = load_database(SMALL, cache_dir=tmp_path, device=device)
    path = cache_path(SMALL, tmp_path)
    assert path.exists() and len(calls) == 1
    assert path.name.startswith(f"trajdb-v{dbm.VERSION}-")
    first = path.read_bytes()

    b = load_database(SMALL, cache_dir=tmp_path, device=device)  # from the cache
    assert len(calls) == 1
    assert b.content_hash == a.content_hash
    for name, arr in a.arrays().items():
        np.testing.assert_array_equal(getattr(b, name), arr)

    path.unlink()  # a rebuild gives the same bytes
    c = load_database(SMALL, cache_dir=tmp_path, device=device)
    assert len(calls) == 2 and c.content_hash == a.content_hash
    assert path.read_bytes() == first

    path.write_bytes(first[: len(first) // 2])  # a damaged file is rebuilt
    load_database(SMALL, cache_dir=tmp_path, device=device)
    assert len(calls) == 3 and path.read_bytes() == first

    changed = DatabaseParams(**{**SMALL.__dict__, "flutter_ax": (0.1, 0.3, 0.6)})
    d = load_database(changed, cache_dir=tmp_path, device=device)
    assert len(calls) == 4
    assert cache_path(changed, tmp_path) != path and cache_path(changed, tmp_path).exists()
    assert d.content_hash != a.content_hash and changed.key() != SMALL.key()
    assert not list(tmp_path.glob(".*.tmp"))  # atomic writes leave no temporary files

    monkeypatch.setenv("LIGHTFALL_CACHE", str(tmp_path / "env"))
    assert cache_path(SMALL).parent == tmp_path / "env"


def test_save_load_roundtrip_and_tamper(tmp_path, device):
    db = build_database(SMALL, device=device)
    p = db.save(tmp_path / "x.npz")
    back = TrajectoryDatabase.load(p)
    assert back.build_params == SMALL and back.content_hash == db.content_hash
    db.sample_theta[5] += 1.0
    db.content_hash = db.content_hash  # stale on purpose
    with pytest.raises(LightfallError, match="corrupt or edited"):
        db.validate()


def test_params_normalised_and_checked():
    a = DatabaseParams(flutter_u=[0.2, 0.3], eq4_tumble=[[10, 630]])
    b = DatabaseParams(flutter_u=(0.2, 0.3), eq4_tumble=((10.0, 630.0),))
    assert a == b and a.key() == b.key()
    assert DatabaseParams.from_json(a.to_json()) == a
    with pytest.raises(LightfallError, match="flutter_u"):
        DatabaseParams(flutter_u=())
    with pytest.raises(LightfallError, match="samples_per_segment"):
        DatabaseParams(samples_per_segment=2)
    with pytest.raises(LightfallError, match="eq4_tumble"):
        DatabaseParams(eq4_tumble=((10.0,),))


def test_bad_model_parameters_are_user_errors(device):
    """A tumble run that flutters is refused with a message naming the run."""
    p = DatabaseParams(**{**SMALL.__dict__, "apw_tumble_i_star": (0.5,)})
    with pytest.raises(LightfallError, match=r"APW \(I\* = 0.5\) does not tumble"):
        build_database(p, device=device)


@pytest.mark.slow
def test_cli_db_info_and_plot(tmp_path, capsys):
    from lightfall.cli import main

    out = tmp_path / "db.png"
    assert main(["db", "build", "--cache-dir", str(tmp_path), "--no-progress"]) == 0
    assert main(["db", "info", "--cache-dir", str(tmp_path), "--plot", str(out)]) == 0
    text = capsys.readouterr().out
    assert "flutter" in text and "tumble" in text and "hash" in text
    assert out.exists() and out.stat().st_size > 10000
    assert main(["db", "info", "--cache-dir", str(tmp_path), "--plot", str(tmp_path / "no" / "x.png")]) == 2
