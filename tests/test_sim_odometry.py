"""Trajectory and odometry: exact integration without noise, drift with it, kidnapping."""

from __future__ import annotations

import numpy as np
import pytest

from tagloc_cli import geometry as geo
from tagloc_cli.errors import SimError
from tagloc_cli.sim.config import OdomConfig
from tagloc_cli.sim.odometry import simulate_odometry
from tagloc_cli.sim.trajectory import Path, Trajectory
from tagloc_cli.sim.worlds import get_world, path_clearance_m


def stamps(duration_s: float, rate_hz: float) -> np.ndarray:
    return np.rint(np.arange(0.0, duration_s, 1.0 / rate_hz) * 1e9).astype(np.int64)


def test_path_from_waypoints_is_continuous_and_hits_the_points() -> None:
    path = Path.from_waypoints([(0, 0), (5, 0), (5, 4), (1, 4)], 1.0)
    assert path.length_m == pytest.approx(5 + 4 + 4 - 4 * 1.0 + 2 * np.pi / 2 * 1.0)
    s = np.linspace(0, path.length_m, 2001)
    p = path.pose_at(s)
    step = np.hypot(*np.diff(p[:, :2], axis=0).T)
    assert step.max() <= (s[1] - s[0]) * 1.0001  # no jumps
    np.testing.assert_allclose(p[-1], [1, 4, np.pi], atol=1e-9)
    np.testing.assert_allclose(path.pose_at([5 - 1.0 + np.pi / 2])[0], [5, 1, np.pi / 2],
                               atol=1e-9)
    with pytest.raises(SimError, match="radius too large"):
        Path.from_waypoints([(0, 0), (1, 0), (1, 1)], 2.0)


def test_speed_profile_limits() -> None:
    path = Path.from_waypoints([(0, 0), (6, 0), (6, 6)], 0.5)
    traj = Trajectory(path, 0.6, accel_mps2=0.4, max_yaw_rate_rps=0.5, start_delay_s=1.0)
    t = stamps(traj.natural_duration_s, 100.0)
    tw = traj.twist(t)
    assert tw[:, 0].max() == pytest.approx(0.6, abs=1e-3)
    assert np.abs(tw[:, 2]).max() <= 0.5 + 1e-6
    acc = np.diff(tw[:, 0]) * 100.0
    assert np.abs(acc).max() <= 0.4 * 1.05
    assert tw[0, 0] == 0.0 and tw[-1, 0] == 0.0
    # The poses integrate the twist (finite differences agree with the reported speed).
    p = traj.kinematic(t)
    v_fd = np.hypot(*np.diff(p[:, :2], axis=0).T) * 100.0
    assert np.abs(v_fd - 0.5 * (tw[1:, 0] + tw[:-1, 0])).max() < 0.01
    np.testing.assert_allclose(p[-1], [6, 6, np.pi / 2], atol=1e-6)


@pytest.mark.parametrize("world", ["corridor", "office", "symmetric"])
def test_zero_noise_odometry_integrates_to_ground_truth(world: str) -> None:
    w = get_world(world)
    traj = Trajectory(w.path, 0.5)
    t = stamps(min(traj.natural_duration_s, 90.0), 50.0)
    gt = traj.truth(t)
    odom, tw = simulate_odometry(OdomConfig().zero_noise(), traj.kinematic(t), t,
                                 np.random.default_rng(0))
    np.testing.assert_array_equal(odom[0], [0.0, 0.0, 0.0])
    back = geo.se2_compose(gt[0][None, :], odom)
    np.testing.assert_allclose(back[:, :2], gt[:, :2], atol=1e-9)
    assert np.abs(geo.wrap_angle(back[:, 2] - gt[:, 2])).max() < 1e-9
    # Twist: the reported speed is the increment over the period.
    step = np.hypot(*np.diff(odom[:, :2], axis=0).T)
    np.testing.assert_allclose(tw[1:, 0], step * 50.0, atol=1e-6)


def test_default_odometry_drifts_like_a_real_robot() -> None:
    w = get_world("corridor")
    traj = Trajectory(w.path, 0.5)
    t = stamps(traj.natural_duration_s, 30.0)
    kin = traj.kinematic(t)
    odom, _ = simulate_odometry(OdomConfig(), kin, t, np.random.default_rng(5))
    est = geo.se2_compose(kin[0][None, :], odom)
    err = np.hypot(*(est[:, :2] - kin[:, :2]).T)
    travelled = w.path.length_m
    # Wheel scale +1 %: about 1 % of the distance, plus noise; grows along the path.
    assert 0.003 * travelled < err[-1] < 0.05 * travelled
    assert err[len(err) // 2] < err[-1]
    # Same seed, same odometry; another seed, another one.
    again, _ = simulate_odometry(OdomConfig(), kin, t, np.random.default_rng(5))
    other, _ = simulate_odometry(OdomConfig(), kin, t, np.random.default_rng(6))
    assert np.array_equal(odom, again)
    assert not np.array_equal(odom, other)
    # The random part has the configured size: along-track sigma ~ sqrt(alpha3 * d).
    finals = []
    for seed in range(40):
        cfg = OdomConfig(left_wheel_scale=1.0, right_wheel_scale=1.0, track_scale=1.0,
                         alpha1_rad2_per_rad=0.0, alpha2_rad2_per_m=0.0, alpha4_m2_per_rad=0.0)
        o, _ = simulate_odometry(cfg, kin[: len(kin) // 2], t[: len(t) // 2],
                                 np.random.default_rng(seed))
        e = geo.se2_compose(kin[0][None, :], o)[-1]
        finals.append(e[0] - kin[len(kin) // 2 - 1, 0])
    d = kin[len(kin) // 2 - 1, 0] - kin[0, 0]
    assert np.std(finals) == pytest.approx(np.sqrt(2e-4 * d), rel=0.35)


def test_kidnap_moves_ground_truth_not_odometry() -> None:
    w = get_world("symmetric")
    kid_ns = 30_000_000_000
    traj = Trajectory(w.path, 0.5, kidnap_ns=kid_ns, kidnap_transform=w.kidnap_transform)
    plain = Trajectory(w.path, 0.5)
    t = stamps(60.0, 20.0)
    gt = traj.truth(t)
    before = t < kid_ns
    np.testing.assert_array_equal(gt[before], plain.truth(t)[before])
    jump = np.hypot(*np.diff(gt[:, :2], axis=0).T)
    assert jump.max() > 5.0 and int(np.argmax(jump)) == int(np.sum(before)) - 1
    # The kidnapped robot is where the symmetric twin of its old place is: turned 180 degrees.
    np.testing.assert_allclose(gt[~before, :2], -plain.truth(t)[~before, :2], atol=1e-9)
    # Odometry comes from the kinematic path: no jump.
    odom, _ = simulate_odometry(OdomConfig().zero_noise(), traj.kinematic(t), t,
                                np.random.default_rng(0))
    assert np.hypot(*np.diff(odom[:, :2], axis=0).T).max() < 0.05


@pytest.mark.parametrize("world", ["corridor", "office", "symmetric"])
def test_scripted_paths_keep_clear_of_obstacles(world: str) -> None:
    assert path_clearance_m(get_world(world)).min() >= 0.45
