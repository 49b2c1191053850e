"""Wheel odometry of a differential-drive robot, from the kinematic trajectory.

Each odometry period takes the true body-frame increment of the *kinematic* pose (a kidnapping
is invisible to the wheels) and turns it into what the encoders report:

1. systematic error: the increment is split into left / right wheel travel, each scaled by its
   wheel's radius error, and recombined with the (wrong) track width the odometry assumes;
2. random error: Gaussian noise on the translation and on the rotation (split half before,
   half after the translation, as in the rot1-trans-rot2 odometry model).

DEPARTURE: the noise VARIANCE grows linearly with the increment (var = alpha1 |rot| + alpha2
|trans| for rotation, alpha3 |trans| + alpha4 |rot| for translation), a random walk, where
AMCL's sampler squares the increment. With squared increments the drift of a robot would
shrink as the odometry rate grows; with linear variance, the error after a path does not
depend on how often odometry is published (after d metres the along-track sigma is
sqrt(alpha3 d)).

Degradations (off by default): a heading drift proportional to the distance travelled
(``heading_drift_rad_per_m``, a caster pulling to one side), and wheel slip episodes: a
Poisson process of ``slip_rate_hz`` over the run's time, each lasting ``slip_duration_s`` on a
random wheel whose encoder then reports ``slip_fraction`` more travel than the ground saw (a
spinning wheel on a smooth floor). A slip turns the odometry's heading by about
slip_fraction * travel / track: the burst errors AMCL's smooth alphas do not expect.
Their random draws come after the noise's, so the odometry without them is unchanged.

With every alpha 0 and every scale 1 the odometry is exactly the start-relative kinematic pose.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from tagloc_cli import geometry as geo
from tagloc_cli.sim.config import OdomConfig

F64 = NDArray[np.float64]


def simulate_odometry(
    cfg: OdomConfig, kinematic: F64, stamps_ns: NDArray[np.int64], rng: np.random.Generator
) -> tuple[F64, F64]:
    """Odometry poses (N, 3) in the odom frame (starting at 0) and twists (N, 3) (vx, vy, wz).

    ``kinematic`` are the kinematic poses (N, 3) at ``stamps_ns``.
    """
    kin = np.asarray(kinematic, dtype=np.float64)
    n = kin.shape[0]
    delta = geo.se2_between(kin[:-1], kin[1:])  # (N-1, 3) body-frame increments
    dx, dy, dth = delta[:, 0], delta[:, 1], delta[:, 2]
    trans = np.hypot(dx, dy)
    backwards = dx < 0
    trans = np.where(backwards, -trans, trans)
    rot1 = np.where(np.abs(trans) < 1e-12, 0.0,
                    np.arctan2(np.where(backwards, -dy, dy), np.where(backwards, -dx, dx)))
    # 2. random: always draw three normals per step so the stream does not depend on settings.
    z = rng.standard_normal((max(n - 1, 0), 3))
    # 1. systematic: wheel radii and track width, slipping wheels, heading drift.
    half_track = 0.5 * cfg.track_m
    slip_left, slip_right = _slip(cfg, np.asarray(stamps_ns, dtype=np.int64), rng)
    left = (trans - dth * half_track) * cfg.left_wheel_scale * slip_left
    right = (trans + dth * half_track) * cfg.right_wheel_scale * slip_right
    trans_m = 0.5 * (left + right)
    dth_m = (right - left) / (cfg.track_m * cfg.track_scale)
    dth_m = dth_m + cfg.heading_drift_rad_per_m * np.abs(trans)
    var_rot = cfg.alpha1_rad2_per_rad * np.abs(dth) + cfg.alpha2_rad2_per_m * np.abs(trans)
    var_trans = cfg.alpha3_m2_per_m * np.abs(trans) + cfg.alpha4_m2_per_rad * np.abs(dth)
    sd_half_rot = np.sqrt(0.5 * var_rot)
    rot1_n = rot1 + sd_half_rot * z[:, 0]
    trans_n = trans_m + np.sqrt(var_trans) * z[:, 1]
    rot2_n = (dth_m - rot1) + sd_half_rot * z[:, 2]
    inc = np.stack([trans_n * np.cos(rot1_n), trans_n * np.sin(rot1_n), rot1_n + rot2_n], axis=-1)
    poses = np.zeros((n, 3))
    x = y = th = 0.0
    for i in range(n - 1):  # sequential by nature; scalar math is fast enough at 50 Hz
        c, s = np.cos(th), np.sin(th)
        x += c * inc[i, 0] - s * inc[i, 1]
        y += s * inc[i, 0] + c * inc[i, 1]
        th = float(geo.wrap_angle(th + inc[i, 2]))
        poses[i + 1] = (x, y, th)
    twists = np.zeros((n, 3))
    if n > 1:
        dt = np.diff(np.asarray(stamps_ns, dtype=np.int64)).astype(np.float64) / 1e9
        twists[1:, 0] = trans_n / dt
        twists[1:, 2] = (rot1_n + rot2_n) / dt
    return poses, twists


def _slip(cfg: OdomConfig, stamps_ns: NDArray[np.int64], rng: np.random.Generator) -> tuple[F64, F64]:
    """Per-increment factors on the left and right encoder travel (1 where no wheel slips).

    Always draws two uniforms per increment (episode start, which wheel)."""
    m = max(stamps_ns.size - 1, 0)
    u = rng.random((m, 2))
    left, right = np.ones(m), np.ones(m)
    if cfg.slip_rate_hz <= 0 or m == 0:
        return left, right
    dt_s = np.diff(stamps_ns).astype(np.float64) / 1e9
    starts = np.nonzero(u[:, 0] < -np.expm1(-cfg.slip_rate_hz * dt_s))[0]
    t_s = stamps_ns[:-1].astype(np.float64) / 1e9
    for i in starts:  # few episodes: a loop over them, each a vectorized window
        window = (t_s >= t_s[i]) & (t_s < t_s[i] + cfg.slip_duration_s)
        target = left if u[i, 1] < 0.5 else right
        target[window] = 1.0 + cfg.slip_fraction
    return left, right
