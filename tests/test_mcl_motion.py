"""Motion models: exact odometry without noise, nav2's noise statistics."""

import numpy as np
import pytest

from tagloc_cli.geometry import se2_between, se2_compose, wrap_angle
from tagloc_cli.mcl.motion import DifferentialMotionModel, OmniMotionModel


def _poses(n, rng):
    return np.column_stack([rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), rng.uniform(-3, 3, n)])


@pytest.mark.parametrize("model", [DifferentialMotionModel(0, 0, 0, 0), OmniMotionModel(0, 0, 0, 0, 0)])
def test_zero_noise_applies_the_odometry_increment_exactly(model):
    rng = np.random.default_rng(1)
    poses = _poses(50, rng)
    prev = np.array([1.0, 2.0, 0.3])
    now = np.array([1.4, 2.3, 0.9])  # translation > 0.01: nav2 computes the bearing
    out = model.sample(poses, prev, now, rng)
    expected = se2_compose(poses, se2_between(prev, now))
    np.testing.assert_allclose(out, expected, atol=1e-12)


def test_differential_in_place_rotation_has_no_bearing():
    m = DifferentialMotionModel(0, 0, 0, 0)
    rot1, trans, rot2 = m.decompose([0, 0, 0], [0.005, 0.005, 0.5])
    assert rot1 == 0.0 and trans == pytest.approx(0.005 * np.sqrt(2)) and rot2 == pytest.approx(0.5)


def test_differential_noise_matches_nav2_formula():
    # small translation noise so that |trans_hat| never folds a negative sample
    a1, a2, a3, a4 = 0.1, 0.05, 0.02, 0.02
    m = DifferentialMotionModel(a1, a2, a3, a4)
    prev, now = np.array([0.0, 0.0, 0.0]), np.array([0.5, 0.2, 0.4])
    rot1, trans, rot2 = m.decompose(prev, now)
    s1 = np.sqrt(a1 * rot1**2 + a2 * trans**2)
    st = np.sqrt(a3 * trans**2 + a4 * rot1**2 + a4 * rot2**2)
    s2 = np.sqrt(a1 * rot2**2 + a2 * trans**2)
    assert m.stddevs(prev, now) == pytest.approx((s1, st, s2))
    rng = np.random.default_rng(2)
    n = 200_000
    out = m.sample(np.zeros((n, 3)), prev, now, rng)
    d = np.hypot(out[:, 0], out[:, 1])
    heading = np.arctan2(out[:, 1], out[:, 0])
    assert d.mean() == pytest.approx(trans, abs=4 * st / np.sqrt(n))
    assert d.std() == pytest.approx(st, rel=0.02)
    assert heading.std() == pytest.approx(s1, rel=0.03)
    yaw = out[:, 2]
    assert yaw.mean() == pytest.approx(rot1 + rot2, abs=1e-3)
    assert yaw.std() == pytest.approx(np.hypot(s1, s2), rel=0.03)


def test_differential_backward_motion_is_noised_like_forward():
    m = DifferentialMotionModel(0.1, 0.1, 0.1, 0.1)
    fwd = m.stddevs([0, 0, 0], [0.5, 0.0, 0.0])
    back = m.stddevs([0, 0, 0], [-0.5, 0.0, 0.0])  # rot1 = pi, rot2 = -pi
    assert back == pytest.approx(fwd)


def test_omni_noise_matches_nav2_formula():
    a1, a2, a3, a4, a5 = 0.1, 0.05, 0.2, 0.02, 0.3
    m = OmniMotionModel(a1, a2, a3, a4, a5)
    prev, now = np.array([0.0, 0.0, 0.0]), np.array([0.4, 0.0, 0.2])
    trans, rot = 0.4, 0.2
    s_t = np.sqrt(a3 * trans**2 + a4 * rot**2)
    s_r = np.sqrt(a1 * rot**2 + a2 * trans**2)
    s_s = np.sqrt(a4 * rot**2 + a5 * trans**2)
    assert m.stddevs(prev, now) == pytest.approx((s_t, s_r, s_s))
    out = m.sample(np.zeros((200_000, 3)), prev, now, np.random.default_rng(3))
    assert out[:, 0].std() == pytest.approx(s_t, rel=0.02)  # along the bearing (x here)
    assert out[:, 1].std() == pytest.approx(s_s, rel=0.02)  # strafe
    assert out[:, 2].std() == pytest.approx(s_r, rel=0.02)
    assert out[:, 0].mean() == pytest.approx(trans, abs=2e-3)


def test_same_seed_same_samples():
    m = DifferentialMotionModel(0.2, 0.2, 0.2, 0.2)
    poses = _poses(100, np.random.default_rng(0))
    a = m.sample(poses, [0, 0, 0], [0.3, 0.1, 0.2], np.random.default_rng(7))
    b = m.sample(poses, [0, 0, 0], [0.3, 0.1, 0.2], np.random.default_rng(7))
    assert np.array_equal(a, b)


def _scalar_angle_diff(a, b):
    return float(np.arctan2(np.sin(a - b), np.cos(a - b)))


def _scalar_increment(m, prev, now):
    """The differential model's increment and noise as one numpy scalar call per operation (the
    form DifferentialMotionModel._increment batches)."""
    prev, now = np.asarray(prev, dtype=np.float64), np.asarray(now, dtype=np.float64)
    delta = np.array([now[0] - prev[0], now[1] - prev[1], _scalar_angle_diff(now[2], prev[2])])
    trans = float(np.hypot(delta[0], delta[1]))
    rot1 = (0.0 if trans < 0.01
            else _scalar_angle_diff(float(np.arctan2(delta[1], delta[0])), prev[2]))
    rot2 = _scalar_angle_diff(float(delta[2]), rot1)
    r1 = min(abs(_scalar_angle_diff(rot1, 0.0)), abs(_scalar_angle_diff(rot1, np.pi)))
    r2 = min(abs(_scalar_angle_diff(rot2, 0.0)), abs(_scalar_angle_diff(rot2, np.pi)))
    s1 = float(np.sqrt(m.alpha1 * r1 * r1 + m.alpha2 * trans * trans))
    st = float(np.sqrt(m.alpha3 * trans * trans + m.alpha4 * r1 * r1 + m.alpha4 * r2 * r2))
    s2 = float(np.sqrt(m.alpha1 * r2 * r2 + m.alpha2 * trans * trans))
    return rot1, trans, rot2, s1, st, s2


def test_differential_increment_is_the_scalar_formulas_bit_for_bit():
    m = DifferentialMotionModel(0.2, 0.05, 0.3, 0.1)
    rng = np.random.default_rng(4)
    pairs = [([0, 0, 0], [0.005, 0.005, 0.5]),  # in place: no bearing
             ([0, 0, 0], [0.0, 0.0, 0.0]), ([1, 2, 3.1], [0.5, 2.0, -3.1]),  # the seam
             ([0, 0, 0], [-0.5, 0.0, 0.0]), ([0, 0, -np.pi], [0.3, -0.2, np.pi]),
             ([1e5, -1e5, 2.0], [1e5 + 0.1, -1e5 - 0.05, 2.2]),
             ([0, 0, 0], [np.nan, 0.0, 0.1]), ([0, 0, 0], [0.2, 0.1, np.inf])]
    for _ in range(300):
        prev = rng.uniform(-20, 20, 3)
        prev[2] = rng.uniform(-4, 4)
        step = rng.normal(0, [0.3, 0.3, 0.5]) * rng.choice([1e-3, 1.0, 10.0])
        pairs.append((prev, prev + step))
    for prev, now in pairs:
        with np.errstate(invalid="ignore"):  # sin / cos of the infinite yaw
            got = m._increment(prev, now)
            want = _scalar_increment(m, prev, now)
            parts = m.decompose(prev, now), m.stddevs(prev, now)
        assert np.array(got).tobytes() == np.array(want).tobytes(), (prev, now)
        assert np.array(parts).tobytes() == np.array(got).tobytes()
    # sample draws its noise with these and moves every particle alike: the same poses as the
    # scalar formulas' (nav2's rot1 - n1 ... with the same draws)
    poses = _poses(40, rng)
    prev, now = np.array([1.0, 2.0, 0.3]), np.array([1.3, 2.1, 0.5])
    rot1, trans, rot2, s1, st, s2 = _scalar_increment(m, prev, now)
    z = np.random.default_rng(9).standard_normal((40, 3))
    out = m.sample(poses, prev, now, np.random.default_rng(9))
    r1h = wrap_angle(rot1 - s1 * z[:, 0])
    th = trans - st * z[:, 1]
    heading = poses[:, 2] + r1h
    assert out[:, 0].tobytes() == (poses[:, 0] + th * np.cos(heading)).tobytes()
    assert out[:, 1].tobytes() == (poses[:, 1] + th * np.sin(heading)).tobytes()
    assert out[:, 2].tobytes() == wrap_angle(heading + wrap_angle(rot2 - s2 * z[:, 2])).tobytes()
