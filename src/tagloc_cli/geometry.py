"""SE(2) and SE(3) math, vectorized over leading dimensions. Pure numpy.

Conventions (the one place they are defined):

- SE(2) poses are arrays ``[..., 3]`` of ``[x_m, y_m, yaw_rad]``; many particles are ``(N, 3)``.
- SE(3) poses are homogeneous matrices ``[..., 4, 4]``.
- Quaternions are ``[..., 4]`` in ROS order ``[qx, qy, qz, qw]``.
- ``compose(a, b)`` is ``a ∘ b``: ``b`` expressed in ``a``'s frame, mapped to ``a``'s parent.
- ``oplus(a, b) = a ∘ b`` and ``ominus(a, b) = a ∘ b⁻¹``, so ``ominus(oplus(a, b), b) == a``.
  This is the reading the paper's eq. 1 needs: ξ_R = ξ_T ⊖ (^Rξ_C ⊕ ^Cξ_T).
- Angles are wrapped into (-π, π].
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]

# Rotation from a body frame (x forward, y left, z up) to its optical frame
# (z forward, x right, y down), REP-103: rpy(-pi/2, 0, -pi/2).
OPTICAL_FROM_BODY_QUAT_XYZW = np.array([-0.5, 0.5, -0.5, 0.5])


_TWO_PI = 2.0 * np.pi


def wrap_angle(angle_rad: ArrayLike) -> F64:
    """Wrap angles into (-π, π]."""
    a = np.asarray(angle_rad, dtype=np.float64)
    # (a + π) mod 2π - π, with mod as numpy's (fmod, plus 2π where negative: the same bits,
    # 3x faster than np.mod's divmod), in place.
    wrapped = np.add(a, np.pi, out=np.empty_like(a))
    lo = hi = math.nan
    if wrapped.size:
        # ufunc reductions, not .min() / .max(): their Python wrappers cost ~1 us a call
        lo = float(np.minimum.reduce(wrapped, axis=None))
        hi = float(np.maximum.reduce(wrapped, axis=None))
    if lo > -_TWO_PI and hi < 2.0 * _TWO_PI:
        # the usual case, |a| < 3π: fmod(w, 2π) is w, or w - 2π for w >= 2π (exact: Sterbenz),
        # so two masked additions give its bits (2.5x faster than fmod at 10^5).
        # PERF: a masked pass whose mask is provably empty (known from lo and hi) is skipped
        # (each costs 2-5 us at 2 000 angles, most of a wrap of small increments)
        if hi >= _TWO_PI:
            np.subtract(wrapped, _TWO_PI, out=wrapped, where=wrapped >= _TWO_PI)
        if lo < 0.0:
            np.add(wrapped, _TWO_PI, out=wrapped, where=wrapped < 0.0)
        wrapped -= np.pi
        # with no masked pass, the smallest result is lo - π (rounding is monotonic): the
        # last fix-up below has nothing to do unless that is <= -π. (lo - π > -π implies
        # lo > 0, so no addition ran; with hi < 2π no subtraction either.)
        if hi < _TWO_PI and lo - math.pi > -math.pi:
            return wrapped
    else:
        np.fmod(wrapped, _TWO_PI, out=wrapped)
        np.add(wrapped, _TWO_PI, out=wrapped, where=wrapped < 0.0)
        wrapped -= np.pi
    # mod maps +π to -π; the half-open interval we promise is (-π, π].
    np.add(wrapped, _TWO_PI, out=wrapped, where=wrapped <= -np.pi)
    return wrapped


def wrap_scalar(a: float) -> float:
    """:func:`wrap_angle` of one Python float, its bits (Python's % is numpy's mod: fmod, then the
    divisor's sign; tests compare both).

    PERF: wrap_angle's array path costs ~15 us on a single angle; this, under 1 us."""
    w = (a + _PI_F) % _TWO_PI_F - _PI_F
    return w + _TWO_PI_F if w <= -_PI_F else w


_PI_F = math.pi
_TWO_PI_F = 2.0 * math.pi  # Python floats (geometry's _TWO_PI is numpy's: slower in float arithmetic)


# --------------------------------------------------------------------------- SE(2)


def se2_compose(a: ArrayLike, b: ArrayLike) -> F64:
    """``a ∘ b`` for SE(2) poses ``[..., 3]`` (broadcasting)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    c = np.cos(a[..., 2])
    s = np.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    yaw = wrap_angle(a[..., 2] + b[..., 2])
    return np.stack(np.broadcast_arrays(x, y, yaw), axis=-1)


def se2_inverse(a: ArrayLike) -> F64:
    """Inverse of SE(2) poses ``[..., 3]``."""
    a = np.asarray(a, dtype=np.float64)
    c = np.cos(a[..., 2])
    s = np.sin(a[..., 2])
    x = -c * a[..., 0] - s * a[..., 1]
    y = s * a[..., 0] - c * a[..., 1]
    return np.stack([x, y, wrap_angle(-a[..., 2])], axis=-1)


def se2_oplus(a: ArrayLike, b: ArrayLike) -> F64:
    """``a ⊕ b = a ∘ b``."""
    return se2_compose(a, b)


def se2_ominus(a: ArrayLike, b: ArrayLike) -> F64:
    """``a ⊖ b = a ∘ b⁻¹`` (undoes ``⊕ b``)."""
    return se2_compose(a, se2_inverse(b))


def se2_between(a: ArrayLike, b: ArrayLike) -> F64:
    """``a⁻¹ ∘ b``: pose ``b`` expressed in frame ``a`` (odometry increments)."""
    return se2_compose(se2_inverse(a), b)


def se2_interpolate(p0: ArrayLike, p1: ArrayLike, fraction: ArrayLike) -> F64:
    """Poses ``[..., 3]`` between ``p0`` (fraction 0) and ``p1`` (fraction 1): x, y linear,
    yaw on the shortest arc (wrapped)."""
    a = np.asarray(p0, dtype=np.float64)
    b = np.asarray(p1, dtype=np.float64)
    f = np.asarray(fraction, dtype=np.float64)
    xy = a[..., :2] + f[..., None] * (b[..., :2] - a[..., :2])
    yaw = wrap_angle(a[..., 2] + f * wrap_angle(b[..., 2] - a[..., 2]))
    return np.concatenate([xy, yaw[..., None]], axis=-1)


def se2_transform_points(pose: ArrayLike, points: ArrayLike) -> F64:
    """Map points ``[..., 2]`` given in ``pose``'s frame into its parent frame."""
    pose = np.asarray(pose, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    c = np.cos(pose[..., 2])[..., None]
    s = np.sin(pose[..., 2])[..., None]
    x = pose[..., 0][..., None] + c * p[..., 0] - s * p[..., 1]
    y = pose[..., 1][..., None] + s * p[..., 0] + c * p[..., 1]
    return np.stack([x, y], axis=-1)


def se2_to_matrix(a: ArrayLike) -> F64:
    """SE(2) ``[..., 3]`` to homogeneous ``[..., 3, 3]``."""
    a = np.asarray(a, dtype=np.float64)
    c = np.cos(a[..., 2])
    s = np.sin(a[..., 2])
    m = np.zeros((*a.shape[:-1], 3, 3))
    m[..., 0, 0] = c
    m[..., 0, 1] = -s
    m[..., 1, 0] = s
    m[..., 1, 1] = c
    m[..., 0, 2] = a[..., 0]
    m[..., 1, 2] = a[..., 1]
    m[..., 2, 2] = 1.0
    return m


# --------------------------------------------------------------------------- quaternions


def quat_normalize(q: ArrayLike) -> F64:
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n == 0.0):
        raise ValueError("zero-length quaternion")
    return q / n


def quat_to_matrix(q: ArrayLike) -> F64:
    """Quaternions ``[..., 4]`` (xyzw) to rotation matrices ``[..., 3, 3]``."""
    x, y, z, w = np.moveaxis(quat_normalize(q), -1, 0)
    m = np.empty((*x.shape, 3, 3))
    m[..., 0, 0] = 1 - 2 * (y * y + z * z)
    m[..., 0, 1] = 2 * (x * y - z * w)
    m[..., 0, 2] = 2 * (x * z + y * w)
    m[..., 1, 0] = 2 * (x * y + z * w)
    m[..., 1, 1] = 1 - 2 * (x * x + z * z)
    m[..., 1, 2] = 2 * (y * z - x * w)
    m[..., 2, 0] = 2 * (x * z - y * w)
    m[..., 2, 1] = 2 * (y * z + x * w)
    m[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return m


def matrix_to_quat(m: ArrayLike) -> F64:
    """Rotation matrices ``[..., 3, 3]`` to quaternions ``[..., 4]`` (xyzw, qw >= 0)."""
    m = np.asarray(m, dtype=np.float64)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # Shepperd's method: pick the largest of the four squared components for stability.
    cands = np.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22],
        axis=-1,
    )
    k = np.argmax(cands, axis=-1)
    r = np.sqrt(np.maximum(np.take_along_axis(cands, k[..., None], -1)[..., 0], 1e-300))
    q = np.empty((*m.shape[:-2], 4))
    s = 0.5 / r
    w0 = 0.5 * r
    # k == 0: w largest
    q0 = np.stack(
        [(m[..., 2, 1] - m[..., 1, 2]) * s, (m[..., 0, 2] - m[..., 2, 0]) * s,
         (m[..., 1, 0] - m[..., 0, 1]) * s, w0], axis=-1)
    q1 = np.stack(
        [w0, (m[..., 0, 1] + m[..., 1, 0]) * s, (m[..., 0, 2] + m[..., 2, 0]) * s,
         (m[..., 2, 1] - m[..., 1, 2]) * s], axis=-1)
    q2 = np.stack(
        [(m[..., 0, 1] + m[..., 1, 0]) * s, w0, (m[..., 1, 2] + m[..., 2, 1]) * s,
         (m[..., 0, 2] - m[..., 2, 0]) * s], axis=-1)
    q3 = np.stack(
        [(m[..., 0, 2] + m[..., 2, 0]) * s, (m[..., 1, 2] + m[..., 2, 1]) * s, w0,
         (m[..., 1, 0] - m[..., 0, 1]) * s], axis=-1)
    q = np.select([k[..., None] == i for i in range(4)], [q0, q1, q2, q3])
    q = np.where(q[..., 3:4] < 0, -q, q)
    return quat_normalize(q)


def quat_from_yaw(yaw_rad: ArrayLike) -> F64:
    """Rotation about +z by ``yaw_rad`` as quaternions ``[..., 4]`` (xyzw)."""
    h = 0.5 * np.asarray(yaw_rad, dtype=np.float64)
    z = np.zeros_like(h)
    return np.stack([z, z, np.sin(h), np.cos(h)], axis=-1)


def yaw_from_quat(q: ArrayLike) -> F64:
    """Yaw (rotation about +z, ZYX Euler) of quaternions ``[..., 4]`` (xyzw)."""
    x, y, z, w = np.moveaxis(np.asarray(q, dtype=np.float64), -1, 0)
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def yaw_from_matrix(r: ArrayLike) -> F64:
    """Yaw (ZYX Euler) of rotation matrices ``[..., 3, 3]``."""
    r = np.asarray(r, dtype=np.float64)
    return np.arctan2(r[..., 1, 0], r[..., 0, 0])


def quat_from_rpy(roll_rad: ArrayLike, pitch_rad: ArrayLike, yaw_rad: ArrayLike) -> F64:
    """Fixed-axis roll, pitch, yaw (as ROS tf ``setRPY``) to quaternions (xyzw)."""
    r = 0.5 * np.asarray(roll_rad, dtype=np.float64)
    p = 0.5 * np.asarray(pitch_rad, dtype=np.float64)
    y = 0.5 * np.asarray(yaw_rad, dtype=np.float64)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.stack(
        [
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy,
        ],
        axis=-1,
    )


def quat_slerp(q0: ArrayLike, q1: ArrayLike, fraction: ArrayLike) -> F64:
    """Spherical interpolation from ``q0`` (fraction 0) to ``q1`` (fraction 1), shortest arc."""
    a = quat_normalize(q0)
    b = quat_normalize(q1)
    t = np.asarray(fraction, dtype=np.float64)[..., None]
    dot = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(dot < 0, -b, b)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    small = sin_theta < 1e-9
    safe = np.where(small, 1.0, sin_theta)
    wa = np.where(small, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    wb = np.where(small, t, np.sin(t * theta) / safe)
    return quat_normalize(wa * a + wb * b)


# --------------------------------------------------------------------------- SE(3)


def skew(v: ArrayLike) -> F64:
    """[v]x ``(..., 3, 3)`` of vectors ``(..., 3)``: ``skew(v) @ w == cross(v, w)``."""
    v = np.asarray(v, dtype=np.float64)
    k = np.zeros((*v.shape[:-1], 3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 0] = -v[..., 2], v[..., 1], v[..., 2]
    k[..., 1, 2], k[..., 2, 0], k[..., 2, 1] = -v[..., 0], -v[..., 1], v[..., 0]
    return k


def se3_from_tq(t: ArrayLike, q: ArrayLike) -> F64:
    """Translation ``[..., 3]`` and quaternion ``[..., 4]`` (xyzw) to ``[..., 4, 4]``."""
    t = np.asarray(t, dtype=np.float64)
    r = quat_to_matrix(q)
    shape = np.broadcast_shapes(t.shape[:-1], r.shape[:-2])
    m = np.zeros((*shape, 4, 4))
    m[..., :3, :3] = r
    m[..., :3, 3] = t
    m[..., 3, 3] = 1.0
    return m


def se3_to_tq(m: ArrayLike) -> tuple[F64, F64]:
    """``[..., 4, 4]`` to translation ``[..., 3]`` and quaternion ``[..., 4]`` (xyzw)."""
    m = np.asarray(m, dtype=np.float64)
    return m[..., :3, 3].copy(), matrix_to_quat(m[..., :3, :3])


def se3_from_rt(r: ArrayLike, t: ArrayLike) -> F64:
    r = np.asarray(r, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    m = np.zeros((*r.shape[:-2], 4, 4))
    m[..., :3, :3] = r
    m[..., :3, 3] = t
    m[..., 3, 3] = 1.0
    return m


def se3_compose(a: ArrayLike, b: ArrayLike) -> F64:
    """``a ∘ b`` for ``[..., 4, 4]`` (broadcasting)."""
    return np.asarray(a, dtype=np.float64) @ np.asarray(b, dtype=np.float64)


def se3_inverse(a: ArrayLike) -> F64:
    """Inverse of rigid transforms ``[..., 4, 4]`` (uses Rᵀ, not a general inverse)."""
    a = np.asarray(a, dtype=np.float64)
    rt = np.swapaxes(a[..., :3, :3], -1, -2)
    m = np.zeros_like(a)
    m[..., :3, :3] = rt
    m[..., :3, 3] = -(rt @ a[..., :3, 3:4])[..., 0]
    m[..., 3, 3] = 1.0
    return m


def se3_oplus(a: ArrayLike, b: ArrayLike) -> F64:
    return se3_compose(a, b)


def se3_ominus(a: ArrayLike, b: ArrayLike) -> F64:
    """``a ⊖ b = a ∘ b⁻¹``."""
    return se3_compose(a, se3_inverse(b))


def se3_from_se2(pose: ArrayLike, z_m: float = 0.0) -> F64:
    """Planar poses ``[..., 3]`` lifted to ``[..., 4, 4]`` at height ``z_m``."""
    pose = np.asarray(pose, dtype=np.float64)
    c = np.cos(pose[..., 2])
    s = np.sin(pose[..., 2])
    m = np.zeros((*pose.shape[:-1], 4, 4))
    m[..., 0, 0] = c
    m[..., 0, 1] = -s
    m[..., 1, 0] = s
    m[..., 1, 1] = c
    m[..., 2, 2] = 1.0
    m[..., 0, 3] = pose[..., 0]
    m[..., 1, 3] = pose[..., 1]
    m[..., 2, 3] = z_m
    m[..., 3, 3] = 1.0
    return m


def se3_to_se2(m: ArrayLike) -> F64:
    """Project ``[..., 4, 4]`` onto the plane: ``[x, y, yaw]`` (roll/pitch dropped)."""
    m = np.asarray(m, dtype=np.float64)
    return np.stack([m[..., 0, 3], m[..., 1, 3], yaw_from_matrix(m[..., :3, :3])], axis=-1)


def rotation_angle(r: ArrayLike) -> F64:
    """Angle of rotation matrices ``[..., 3, 3]`` in [0, π]."""
    r = np.asarray(r, dtype=np.float64)
    tr = np.trace(r, axis1=-2, axis2=-1)
    return np.arccos(np.clip(0.5 * (tr - 1.0), -1.0, 1.0))
