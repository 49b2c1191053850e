"""Odometry motion models with nav2_amcl's noise (``motion_model/*_motion_model.cpp``).

Both take the odometry pose at the previous filter update and the current one (odom frame), and
move every particle by the same relative motion plus noise. Noise parameters are nav2's
"corrected" form: each alpha multiplies a *squared* motion term and the standard deviation is
the square root of the sum (the old ROS 1 ``diff`` model used ``alpha * |x|`` as a variance).
Vectorized over particles; one ``rng.standard_normal((N, 3))`` draw per call.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tagloc_cli.geometry import wrap_angle

F64 = NDArray[np.float64]


def angle_diff(a: float, b: float) -> float:
    """nav2's ``angleutils::angle_diff``: a - b wrapped into [-pi, pi]."""
    d = float(np.arctan2(np.sin(a - b), np.cos(a - b)))
    return d


def _angle_diffs(d: list[float]) -> list[float]:
    """``angle_diff(a, b)`` of several pairs from their differences ``a - b``: one call of each
    ufunc for all (elementwise: each element's bits are those of one scalar call)."""
    a = np.array(d)
    return np.arctan2(np.sin(a), np.cos(a)).tolist()


# nav2's differential model takes no bearing (rot1 = 0) from a translation shorter than this.
IN_PLACE_TRANS_M = 0.01


def differential_increments(prev: ArrayLike, now: ArrayLike) -> tuple[F64, F64, F64]:
    """(rot1, trans, rot2) arrays of the increments from ``prev`` to ``now`` (both (M, 3) planar
    poses, each pair in its own frame), decomposed as :meth:`DifferentialMotionModel.decompose`
    does one increment; vectorized for calibration (``mcl.motion_fit``)."""
    a = np.asarray(prev, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(now, dtype=np.float64).reshape(-1, 3)
    dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    trans = np.hypot(dx, dy)
    rot1 = np.where(trans < IN_PLACE_TRANS_M, 0.0, wrap_angle(np.arctan2(dy, dx) - a[:, 2]))
    rot2 = wrap_angle(wrap_angle(b[:, 2] - a[:, 2]) - rot1)
    return rot1, trans, rot2


def noise_magnitude(rot: F64) -> F64:
    """nav2's rotation magnitude for the noise terms: the smaller of the angle to 0 and to pi,
    so that driving backwards is not taken for a half turn."""
    r = np.asarray(rot, dtype=np.float64)
    return np.minimum(np.abs(wrap_angle(r)), np.abs(wrap_angle(r - np.pi)))


class MotionModel(Protocol):
    def sample(self, poses: F64, odom_prev: ArrayLike, odom_now: ArrayLike,
               rng: np.random.Generator) -> F64:
        """Return new ``(N, 3)`` poses; ``poses`` is not modified."""
        ...


def _odom_delta(odom_prev: ArrayLike, odom_now: ArrayLike) -> tuple[F64, F64]:
    prev = np.asarray(odom_prev, dtype=np.float64).reshape(3)
    now = np.asarray(odom_now, dtype=np.float64).reshape(3)
    # nav2 (amcl_node.cpp shouldUpdateFilter): dx, dy in the odom frame, dyaw wrapped.
    delta = np.array([now[0] - prev[0], now[1] - prev[1], angle_diff(now[2], prev[2])])
    return prev, delta


class DifferentialMotionModel:
    """nav2's DifferentialMotionModel (Probabilistic Robotics' sample_motion_model_odometry)."""

    wraps_yaw = True  # sample's yaws are wrap_angle's output (ParticleFilter relies on it)

    def __init__(self, alpha1: float, alpha2: float, alpha3: float, alpha4: float,
                 alpha5: float = 0.0) -> None:
        self.alpha1, self.alpha2, self.alpha3, self.alpha4 = alpha1, alpha2, alpha3, alpha4
        self.alpha5 = alpha5  # unused by the differential model, as in nav2

    def decompose(self, odom_prev: ArrayLike, odom_now: ArrayLike) -> tuple[float, float, float]:
        """(rot1, trans, rot2) of the odometry increment, as nav2 computes them."""
        return self._increment(odom_prev, odom_now)[:3]

    def stddevs(self, odom_prev: ArrayLike, odom_now: ArrayLike) -> tuple[float, float, float]:
        """Noise standard deviations of (rot1, trans, rot2), nav2's formulas."""
        return self._increment(odom_prev, odom_now)[3:]

    def _increment(self, odom_prev: ArrayLike, odom_now: ArrayLike
                   ) -> tuple[float, float, float, float, float, float]:
        """(rot1, trans, rot2) and their noise standard deviations.

        nav2: dyaw = angle_diff(yaw', yaw); rot1 = angle_diff(atan2(dy, dx), yaw) (0 for a
        translation below IN_PLACE_TRANS_M: no bearing from two nearly identical positions);
        rot2 = angle_diff(dyaw, rot1); the noise takes each rotation's smaller angle to 0 and to
        pi, so that backward motion is noised like forward motion.
        PERF: each ``angle_diff`` is ``atan2(sin(a - b), cos(a - b))``; the ones that do not
        depend on each other share one call of each ufunc on a small array (the same
        elementwise loops, so the same bits as one numpy scalar call each, tested): 4 rounds
        of calls instead of 7 angle_diff calls and the scalar atan2 / hypot / sqrt.
        """
        px, py, pa = np.asarray(odom_prev, dtype=np.float64).reshape(3).tolist()
        nx, ny, na = np.asarray(odom_now, dtype=np.float64).reshape(3).tolist()
        dx, dy = nx - px, ny - py
        trans = float(np.hypot(dx, dy))
        # round 1: dyaw = angle_diff(na, pa) and the bearing atan2(dy, dx) by one atan2
        yx = np.array([[0.0, dy], [0.0, dx]])
        np.sin(na - pa, out=yx[0, :1])
        np.cos(na - pa, out=yx[1, :1])
        dyaw, bearing = np.arctan2(yx[0], yx[1]).tolist()
        rot1 = 0.0
        if not trans < IN_PLACE_TRANS_M:  # (nav2's test: a NaN translation takes a bearing)
            rot1 = _angle_diffs([bearing - pa])[0]
        # round 2 (above): rot1; round 3: rot2 = angle_diff(dyaw, rot1) and rot1's angles to 0
        # and to pi; round 4: rot2's
        rot2, r1a, r1b = _angle_diffs([dyaw - rot1, rot1 - 0.0, rot1 - np.pi])
        r2a, r2b = _angle_diffs([rot2 - 0.0, rot2 - np.pi])
        r1 = min(abs(r1a), abs(r1b))
        r2 = min(abs(r2a), abs(r2b))
        s1, st, s2 = np.sqrt(np.array([
            self.alpha1 * r1 * r1 + self.alpha2 * trans * trans,
            self.alpha3 * trans * trans + self.alpha4 * r1 * r1 + self.alpha4 * r2 * r2,
            self.alpha1 * r2 * r2 + self.alpha2 * trans * trans])).tolist()
        return rot1, trans, rot2, s1, st, s2

    def sample(self, poses: F64, odom_prev: ArrayLike, odom_now: ArrayLike,
               rng: np.random.Generator) -> F64:
        p = np.asarray(poses, dtype=np.float64)
        rot1, trans, rot2, s1, st, s2 = self._increment(odom_prev, odom_now)
        n = p.shape[0]
        z = rng.standard_normal((n, 3))
        # nav2: rot1_hat = angle_diff(rot1, n1), trans_hat = trans - n2, rot2_hat = angle_diff(rot2, n3)
        # PERF: the two noisy angles as one contiguous (2, N) block (rot1_hat, rot2_hat rows,
        # wrapped by one call: a strided block's every pass takes numpy's slower 2-D loop),
        # cos and sin of the heading as one (2, N) block: the same operations on each element
        # as column by column, in fewer calls.
        hat = np.empty((3, n))  # rows rot1_hat, rot2_hat, trans_hat
        np.multiply(z.T[::2], np.array([[s1], [s2]]), out=hat[:2])
        np.subtract(np.array([[rot1], [rot2]]), hat[:2], out=hat[:2])
        np.multiply(z[:, 1], st, out=hat[2])
        np.subtract(trans, hat[2], out=hat[2])
        rot_hat = wrap_angle(hat[:2])  # (its own array)
        heading = np.add(p[:, 2], rot_hat[0])
        cs = np.empty((2, n))
        np.cos(heading, out=cs[0])
        np.sin(heading, out=cs[1])
        cs *= hat[2]  # trans_hat cos, trans_hat sin
        out = np.empty_like(p)
        np.add(p[:, 0], cs[0], out=out[:, 0])  # row by row: cs.T's inner axis would be 2 long
        np.add(p[:, 1], cs[1], out=out[:, 1])
        # DEPARTURE: nav2 leaves particle yaw unwrapped; we wrap into (-pi, pi] (the KLD bins and
        # cluster means assume wrapped angles; no other effect).
        heading += rot_hat[1]
        out[:, 2] = wrap_angle(heading)
        return out


class OmniMotionModel:
    """nav2's OmniMotionModel: translation along the odometry bearing, strafe and rotation."""

    wraps_yaw = True  # sample's yaws are wrap_angle's output (ParticleFilter relies on it)

    def __init__(self, alpha1: float, alpha2: float, alpha3: float, alpha4: float,
                 alpha5: float) -> None:
        self.alpha1, self.alpha2, self.alpha3 = alpha1, alpha2, alpha3
        self.alpha4, self.alpha5 = alpha4, alpha5

    def stddevs(self, odom_prev: ArrayLike, odom_now: ArrayLike) -> tuple[float, float, float]:
        """Noise standard deviations of (trans, rot, strafe), nav2's formulas."""
        _, delta = _odom_delta(odom_prev, odom_now)
        trans = float(np.hypot(delta[0], delta[1]))
        rot = float(delta[2])
        s_trans = np.sqrt(self.alpha3 * trans * trans + self.alpha4 * rot * rot)
        s_rot = np.sqrt(self.alpha1 * rot * rot + self.alpha2 * trans * trans)
        s_strafe = np.sqrt(self.alpha4 * rot * rot + self.alpha5 * trans * trans)
        return float(s_trans), float(s_rot), float(s_strafe)

    def sample(self, poses: F64, odom_prev: ArrayLike, odom_now: ArrayLike,
               rng: np.random.Generator) -> F64:
        p = np.asarray(poses, dtype=np.float64)
        prev, delta = _odom_delta(odom_prev, odom_now)
        trans = float(np.hypot(delta[0], delta[1]))
        rot = float(delta[2])
        s_trans, s_rot, s_strafe = self.stddevs(odom_prev, odom_now)
        z = rng.standard_normal((p.shape[0], 3))
        bearing = angle_diff(float(np.arctan2(delta[1], delta[0])), prev[2]) + p[:, 2]
        cb, sb = np.cos(bearing), np.sin(bearing)
        trans_hat = trans + s_trans * z[:, 0]
        rot_hat = rot + s_rot * z[:, 1]
        strafe_hat = s_strafe * z[:, 2]
        out = np.empty_like(p)
        out[:, 0] = p[:, 0] + trans_hat * cb + strafe_hat * sb
        out[:, 1] = p[:, 1] + trans_hat * sb - strafe_hat * cb
        out[:, 2] = wrap_angle(p[:, 2] + rot_hat)  # DEPARTURE: wrapped, see the differential model
        return out


def make_motion_model(kind: str, alpha1: float, alpha2: float, alpha3: float, alpha4: float,
                      alpha5: float) -> DifferentialMotionModel | OmniMotionModel:
    """'differential' or 'omnidirectional' (see ``AmclParams.motion_model``)."""
    if kind == "omnidirectional":
        return OmniMotionModel(alpha1, alpha2, alpha3, alpha4, alpha5)
    if kind == "differential":
        return DifferentialMotionModel(alpha1, alpha2, alpha3, alpha4, alpha5)
    raise ValueError(f"motion model {kind!r}; expected 'differential' or 'omnidirectional'")
