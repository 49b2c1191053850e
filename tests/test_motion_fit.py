"""The motion-noise fit (mcl.motion_fit): recovers the alphas the noise was drawn with."""

from __future__ import annotations

import numpy as np
import pytest

from tagloc_cli.mcl.motion import DifferentialMotionModel, OmniMotionModel, differential_increments
from tagloc_cli.mcl.motion_fit import fit_alphas, increment_errors


def _increments(rng: np.random.Generator, m: int, *, in_place_every: int = 4, backward_every: int = 0):
    """Measured increments from random start poses: translations up to 0.4 m (some in place,
    some backwards), bearings within +-0.3 rad, rotations within +-0.5 rad."""
    o0 = np.zeros((m, 3))
    o0[:, :2] = rng.uniform(-5, 5, (m, 2))
    o0[:, 2] = rng.uniform(-np.pi, np.pi, m)
    t = rng.uniform(0.05, 0.4, m)
    t[::in_place_every] = 0.0
    if backward_every:
        t[::backward_every] *= -1.0
    b = rng.uniform(-0.3, 0.3, m)
    r = rng.uniform(-0.5, 0.5, m)
    o1 = np.column_stack([o0[:, 0] + t * np.cos(o0[:, 2] + b), o0[:, 1] + t * np.sin(o0[:, 2] + b),
                          o0[:, 2] + r])
    return o0, o1


def _truth(model, o0, o1, rng):
    """The true end pose: the motion model's own sample of each increment from the true start
    (= the measured start)."""
    return np.vstack([model.sample(o0[i:i + 1], o0[i], o1[i], rng) for i in range(o0.shape[0])])


@pytest.mark.parametrize(("kind", "cls", "alphas"), [
    ("differential", DifferentialMotionModel, (0.02, 0.001, 0.01, 0.005, 0.0)),
    ("omnidirectional", OmniMotionModel, (0.02, 0.001, 0.01, 0.005, 0.003)),
])
def test_recovers_the_alphas_the_noise_was_drawn_with(kind, cls, alphas):
    rng = np.random.default_rng(7)
    o0, o1 = _increments(rng, 3000)
    g1 = _truth(cls(*alphas), o0, o1, rng)
    fit = fit_alphas(increment_errors(kind, o0, o1, o0, g1))
    n = 4 if kind == "differential" else 5
    np.testing.assert_allclose(fit.alphas[:n], alphas[:n], rtol=0.15)
    if kind == "differential":
        assert np.isnan(fit.alphas[4]) and not fit.observed[4]  # alpha5 is omni only
    assert 0.93 < fit.within_2sigma < 0.975
    assert fit.n_outliers <= 0.005 * o0.shape[0]


def test_fit_is_about_the_increment_frame_not_the_world():
    """The same increments, started anywhere and in any heading, give the same errors."""
    rng = np.random.default_rng(3)
    o0, o1 = _increments(rng, 200)
    g1 = _truth(DifferentialMotionModel(0.02, 0.001, 0.01, 0.005), o0, o1, rng)
    a = increment_errors("differential", o0, o1, o0, g1)
    shift = np.array([100.0, -40.0, 0.0])
    b = increment_errors("differential", o0 + shift, o1 + shift, o0 - shift, g1 - shift)
    np.testing.assert_allclose(a.errors, b.errors, atol=1e-9)


def test_vectorized_decomposition_matches_the_filter_one():
    rng = np.random.default_rng(11)
    o0, o1 = _increments(rng, 500, backward_every=5)
    o1[::9, :2] = o0[::9, :2] + 0.004  # below nav2's 1 cm: no bearing
    model = DifferentialMotionModel(0, 0, 0, 0)
    r1, t, r2 = differential_increments(o0, o1)
    ref = np.array([model.decompose(o0[i], o1[i]) for i in range(o0.shape[0])])
    np.testing.assert_allclose(np.column_stack([r1, t, r2]), ref, atol=1e-12)


def test_noise_free_odometry_gives_zero_alphas():
    rng = np.random.default_rng(0)
    o0, o1 = _increments(rng, 100)
    fit = fit_alphas(increment_errors("differential", o0, o1, o0, o1))
    np.testing.assert_array_equal(fit.alphas[:4], 0.0)
    assert fit.n_outliers == 0


def test_a_kidnap_is_left_out_not_fitted():
    rng = np.random.default_rng(5)
    o0, o1 = _increments(rng, 1500)
    alphas = (0.02, 0.001, 0.01, 0.005)
    g1 = _truth(DifferentialMotionModel(*alphas), o0, o1, rng)
    clean = fit_alphas(increment_errors("differential", o0, o1, o0, g1))
    g1[100] += [3.0, -2.0, 2.5]  # the ground truth jumps: a kidnap or a motion-capture glitch
    fit = fit_alphas(increment_errors("differential", o0, o1, o0, g1))
    assert fit.n_outliers >= 1
    np.testing.assert_allclose(fit.alphas[:4], clean.alphas[:4], rtol=0.05)
    with pytest.raises(ValueError, match="outlier_sigmas"):
        fit_alphas(increment_errors("differential", o0, o1, o0, g1), outlier_sigmas=0.0)


def test_unexcited_alphas_are_reported_not_invented():
    """Straight driving along the heading: no rotation, so alpha1 (rotation from rotation) and
    alpha4 (translation from rotation) cannot be measured."""
    m = 400
    o0 = np.zeros((m, 3))
    o0[:, 0] = np.arange(m) * 0.3
    o1 = o0 + np.array([0.3, 0.0, 0.0])
    rng = np.random.default_rng(2)
    g1 = o1 + np.column_stack([rng.normal(0, 0.01, m), rng.normal(0, 0.002, m), rng.normal(0, 0.003, m)])
    fit = fit_alphas(increment_errors("differential", o0, o1, o0, g1))
    assert fit.observed[:4] == (False, True, True, False)
    assert np.isnan(fit.alphas[0]) and np.isnan(fit.alphas[3])
    assert fit.alphas[1] > 0 and fit.alphas[2] > 0


def test_a_systematic_scale_error_shows_in_the_mean_and_counts_as_noise():
    """Odometry that reads 2 % long: the mean translation error is -2 % of the motion, and the
    translation alpha covers it (the filter has to)."""
    m = 300
    o0 = np.zeros((m, 3))
    o0[:, 0] = np.arange(m) * 0.306
    g1 = o0 + np.array([0.30, 0.0, 0.0])
    o1 = o0 + np.array([0.306, 0.0, 0.0])
    fit = fit_alphas(increment_errors("differential", o0, o1, o0, g1))
    assert fit.mean_error[1] == pytest.approx(-0.006, abs=1e-9)
    # sigma_trans = sqrt(alpha3) * t must explain a 6 mm error on a 0.306 m step
    assert np.sqrt(fit.alphas[2]) * 0.306 == pytest.approx(0.006, rel=1e-3)


def test_unknown_model_is_refused():
    with pytest.raises(ValueError, match="motion model"):
        increment_errors("ackermann", np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)))


def _chain(model, n, rng, *, scale: float = 1.0):
    """n consecutive increments of one drive: odometry steps of 0.3 m with turns; the truth steps
    are the model's samples of the odometry steps, shortened by ``scale`` (a wheel-radius error)."""
    odom = np.zeros((n + 1, 3))
    for i in range(1, n + 1):
        odom[i] = odom[i - 1] + [0.3 * np.cos(odom[i - 1, 2]), 0.3 * np.sin(odom[i - 1, 2]), 0.3 * np.sin(0.3 * i)]
    truth = np.zeros_like(odom)
    for i in range(1, n + 1):
        step = odom[i] - odom[i - 1]
        short = odom[i - 1] + np.array([scale * step[0], scale * step[1], step[2]])
        truth[i] = model.sample(truth[i - 1:i], odom[i - 1], short, rng)[0]
    return odom[:-1], odom[1:], truth[:-1], truth[1:]


def test_drift_check_is_one_for_independent_errors_and_shows_a_bias():
    from tagloc_cli.mcl.motion_fit import drift_check

    model = DifferentialMotionModel(0.02, 0.002, 0.01, 0.005)
    rng = np.random.default_rng(8)
    o0, o1, g0, g1 = _chain(model, 2000, rng)
    inc = increment_errors("differential", o0, o1, g0, g1)
    fit = fit_alphas(inc)
    d = drift_check(inc, fit, np.ones(len(o0) - 1, bool), window=10)
    assert d is not None and d.n_windows == 200
    assert 0.75 < d.yaw_ratio < 1.33 and 0.75 < d.distance_ratio < 1.33
    # odometry reading 3 % long, its noise as large as that bias (9 mm per step): the bias adds up
    # over a window (10 x 9 mm), the independent noise only as its square root
    o0, o1, g0, g1 = _chain(DifferentialMotionModel(0.02, 0.002, 0.001, 0.005), 2000, rng, scale=0.97)
    inc = increment_errors("differential", o0, o1, g0, g1)
    fit = fit_alphas(inc)
    d = drift_check(inc, fit, np.ones(len(o0) - 1, bool), window=10)
    assert d.distance_ratio > 2.0
    assert d.covering_factor == pytest.approx(max(1.0, d.yaw_ratio, d.distance_ratio))
    # a window never spans a break; too few windows: no check
    breaks = np.ones(len(o0) - 1, bool)
    breaks[::5] = False
    assert drift_check(inc, fit, breaks, window=10) is None
    with pytest.raises(ValueError, match="chained"):
        drift_check(inc, fit, np.ones(3, bool))
