"""Scripted robot trajectories: a path of lines and arcs, a speed profile, an optional kidnap.

The path is geometry only (``Path``: constant-curvature pieces, built from waypoints with
filleted corners); ``Trajectory`` puts it in time with a speed profile that respects a cruise
speed, an angular-rate limit on arcs and an acceleration limit, starting and ending at rest.

Two poses exist at every time:

- the *kinematic* pose: where the wheels took the robot, a smooth curve (odometry integrates
  this one);
- the *true* pose (ground truth): the kinematic pose, except that after a kidnapping at
  ``kidnap_ns`` it is ``K ∘ kinematic`` for the world's rigid kidnap transform ``K``. The robot
  is carried somewhere else and keeps driving the same commands; odometry never sees the jump.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tagloc_cli import geometry as geo
from tagloc_cli.errors import SimError

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Piece:
    """A constant-curvature piece of path (curvature 0: a straight line)."""

    length_m: float
    curvature_per_m: float


class Path:
    """A continuous path of :class:`Piece` s from ``start`` = (x, y, yaw)."""

    def __init__(self, start: ArrayLike, pieces: Sequence[Piece]) -> None:
        self.start = np.asarray(start, dtype=np.float64).reshape(3)
        self.pieces = [p for p in pieces if p.length_m > 1e-12]
        if not self.pieces:
            raise SimError("a path needs at least one piece of positive length")
        lengths = np.array([p.length_m for p in self.pieces])
        self.s_start = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
        self.length_m = float(lengths.sum())
        self.curv = np.array([p.curvature_per_m for p in self.pieces])
        # Pose at the start of every piece.
        poses = [self.start]
        for p in self.pieces[:-1]:
            poses.append(_advance(poses[-1][None, :], np.array([p.length_m]),
                                  np.array([p.curvature_per_m]))[0])
        self.piece_start = np.array(poses)

    @classmethod
    def from_waypoints(
        cls, points: ArrayLike, radius_m: float | Sequence[float]
    ) -> Path:
        """Polyline through ``points`` (K, 2) with each inner corner rounded by an arc.

        ``radius_m`` is one radius or one per inner corner. The path starts at the first
        point heading to the second and ends at the last point.
        """
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[0] < 2 or pts.shape[1] != 2:
            raise SimError(f"waypoints must be (K>=2, 2), got shape {pts.shape}")
        n_corners = pts.shape[0] - 2
        radii = np.broadcast_to(np.asarray(radius_m, dtype=np.float64), (n_corners,))
        seg = np.diff(pts, axis=0)
        seg_len = np.hypot(seg[:, 0], seg[:, 1])
        if np.any(seg_len <= 0):
            raise SimError("waypoints must not repeat")
        heading = np.arctan2(seg[:, 1], seg[:, 0])
        turn = geo.wrap_angle(np.diff(heading))
        tangent = radii * np.tan(np.abs(turn) / 2.0)
        pieces: list[Piece] = []
        used_prev = 0.0
        for i in range(seg.shape[0]):
            used_next = tangent[i] if i < n_corners else 0.0
            straight = seg_len[i] - used_prev - used_next
            if straight < -1e-9:
                raise SimError(
                    f"waypoint corner {i + 1} radius too large for segment {i} "
                    f"({seg_len[i]:.3f} m long)"
                )
            pieces.append(Piece(max(straight, 0.0), 0.0))
            if i < n_corners and abs(turn[i]) > 1e-12:
                pieces.append(Piece(float(radii[i] * abs(turn[i])), float(np.sign(turn[i]) / radii[i])))
            used_prev = used_next
        return cls((pts[0, 0], pts[0, 1], heading[0]), pieces)

    def piece_index(self, s: F64) -> NDArray[np.int64]:
        idx = np.searchsorted(self.s_start, s, side="right") - 1
        return np.clip(idx, 0, len(self.pieces) - 1).astype(np.int64)

    def pose_at(self, s: ArrayLike) -> F64:
        """Poses (N, 3) at arc lengths ``s`` (clipped to the path)."""
        s = np.clip(np.atleast_1d(np.asarray(s, dtype=np.float64)), 0.0, self.length_m)
        i = self.piece_index(s)
        return _advance(self.piece_start[i], s - self.s_start[i], self.curv[i])

    def curvature_at(self, s: ArrayLike) -> F64:
        s = np.clip(np.atleast_1d(np.asarray(s, dtype=np.float64)), 0.0, self.length_m)
        return self.curv[self.piece_index(s)]


def _advance(p0: F64, ds: F64, k: F64) -> F64:
    """Closed-form unicycle motion along arcs of curvature ``k`` for arc length ``ds``."""
    yaw0 = p0[:, 2]
    yaw1 = yaw0 + k * ds
    straight = np.abs(k) < 1e-12
    safe_k = np.where(straight, 1.0, k)
    x_arc = p0[:, 0] + (np.sin(yaw1) - np.sin(yaw0)) / safe_k
    y_arc = p0[:, 1] - (np.cos(yaw1) - np.cos(yaw0)) / safe_k
    x = np.where(straight, p0[:, 0] + ds * np.cos(yaw0), x_arc)
    y = np.where(straight, p0[:, 1] + ds * np.sin(yaw0), y_arc)
    return np.stack([x, y, geo.wrap_angle(yaw1)], axis=-1)


class Trajectory:
    """A path in time. Call :meth:`kinematic` / :meth:`truth` with int-ns times from 0."""

    def __init__(
        self,
        path: Path,
        speed_mps: float,
        *,
        accel_mps2: float = 0.4,
        max_yaw_rate_rps: float = 0.6,
        start_delay_s: float = 1.0,
        kidnap_ns: int | None = None,
        kidnap_transform: ArrayLike | None = None,
        ds_m: float = 0.005,
    ) -> None:
        if not speed_mps > 0:
            raise SimError(f"speed must be > 0 m/s, got {speed_mps}")
        self.path = path
        self.speed_mps = float(speed_mps)
        self.start_delay_ns = round(start_delay_s * 1e9)
        n = max(int(np.ceil(path.length_m / ds_m)), 2)
        s = np.linspace(0.0, path.length_m, n + 1)
        # Speed limit per sample: cruise, and slower on arcs so |w| = |v k| <= max yaw rate.
        k = np.abs(path.curvature_at(s))
        # A sample next to an arc takes the arc's limit too: speeds are interpolated between
        # samples, and the interval that contains the arc's start must obey it already.
        k = np.maximum(k, np.maximum(np.concatenate([[0.0], k[:-1]]), np.concatenate([k[1:], [0.0]])))
        # The backward pass below makes the robot brake before an arc, not inside it.
        vmax = np.minimum(self.speed_mps, max_yaw_rate_rps / np.maximum(k, 1e-9))
        v = vmax.copy()
        v[0] = 0.0
        v[-1] = 0.0
        step = np.diff(s)
        for i in range(1, v.size):  # forward pass: accelerate at most accel
            v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * accel_mps2 * step[i - 1]))
        for i in range(v.size - 2, -1, -1):  # backward pass: brake at most accel
            v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * accel_mps2 * step[i]))
        # Time per step with the mean speed of its ends (exact for constant acceleration).
        dt = 2.0 * step / np.maximum(v[:-1] + v[1:], 1e-12)
        self._t = np.concatenate([[0.0], np.cumsum(dt)])
        self._s = s
        self._v = v
        self.motion_s = float(self._t[-1])
        self.kidnap_ns = kidnap_ns
        self.kidnap_transform = (
            None if kidnap_transform is None else np.asarray(kidnap_transform, float).reshape(3)
        )
        if (kidnap_ns is None) != (self.kidnap_transform is None):
            raise SimError("a kidnapping needs both a time and a transform")

    @property
    def natural_duration_s(self) -> float:
        """Start delay + driving time + one second standing still at the end."""
        return self.start_delay_ns / 1e9 + self.motion_s + 1.0

    def arc_length(self, t_ns: ArrayLike) -> F64:
        t = (np.atleast_1d(np.asarray(t_ns, dtype=np.int64)) - self.start_delay_ns) / 1e9
        t = np.clip(t, 0.0, self.motion_s)
        # Constant acceleration within each sample interval: s is quadratic in t there.
        i = np.clip(np.searchsorted(self._t, t, side="right") - 1, 0, self._t.size - 2)
        tau = t - self._t[i]
        dt = self._t[i + 1] - self._t[i]
        acc = (self._v[i + 1] - self._v[i]) / np.where(dt > 0, dt, 1.0)
        s = self._s[i] + self._v[i] * tau + 0.5 * acc * tau * tau
        return np.minimum(s, self._s[i + 1])

    def speed(self, t_ns: ArrayLike) -> F64:
        t = (np.atleast_1d(np.asarray(t_ns, dtype=np.int64)) - self.start_delay_ns) / 1e9
        return np.interp(t, self._t, self._v, left=0.0, right=0.0)

    def kinematic(self, t_ns: ArrayLike) -> F64:
        """Poses (N, 3) where the wheels took the robot (no kidnapping)."""
        return self.path.pose_at(self.arc_length(t_ns))

    def twist(self, t_ns: ArrayLike) -> F64:
        """Body velocities (N, 3) = (vx, vy, wz)."""
        t_ns = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        v = self.speed(t_ns)
        w = v * self.path.curvature_at(self.arc_length(t_ns))
        return np.stack([v, np.zeros_like(v), w], axis=-1)

    def kidnapped(self, t_ns: ArrayLike) -> NDArray[np.bool_]:
        t_ns = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        if self.kidnap_ns is None:
            return np.zeros(t_ns.shape, dtype=bool)
        return t_ns >= self.kidnap_ns

    def truth(self, t_ns: ArrayLike) -> F64:
        """True poses (N, 3) in the map frame."""
        kin = self.kinematic(t_ns)
        if self.kidnap_transform is None:
            return kin
        jumped = self.kidnapped(t_ns)
        moved = geo.se2_compose(self.kidnap_transform[None, :], kin)
        return np.where(jumped[:, None], moved, kin)
