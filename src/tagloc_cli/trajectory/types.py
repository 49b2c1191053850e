"""The in-memory trajectories: :class:`Trajectory` (timed poses) and :class:`RunTable` (a run
folder's trajectory.csv: the estimates with the filter's per-update columns)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tagloc_cli import geometry
from tagloc_cli.trajectory.stamps import NS_PER_S

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


@dataclass(frozen=True)
class Trajectory:
    """Timed poses. ``poses`` is planar ``(N, 3)`` [x_m, y_m, yaw_rad]; ``positions`` (N, 3)
    and ``quats`` (N, 4, xyzw) keep the full 3D pose when the source had one (TUM, log)."""

    stamps_ns: I64
    poses: F64
    positions: F64 | None = None
    quats: F64 | None = None
    source: str = ""

    def __post_init__(self) -> None:
        n = self.stamps_ns.shape[0]
        if self.poses.shape != (n, 3):
            raise ValueError(f"poses shape {self.poses.shape} does not match {n} stamps")

    def __len__(self) -> int:
        return int(self.stamps_ns.shape[0])

    @property
    def stamps_s(self) -> F64:
        return self.stamps_ns.astype(np.float64) / NS_PER_S

    def time_range_s(self) -> tuple[float, float]:
        if len(self) == 0:
            return (math.nan, math.nan)
        return (int(self.stamps_ns[0]) / NS_PER_S, int(self.stamps_ns[-1]) / NS_PER_S)

    def full_positions(self) -> F64:
        """3D positions; z = 0 when the source was planar."""
        if self.positions is not None:
            return self.positions
        return np.column_stack([self.poses[:, :2], np.zeros(len(self))])

    def full_quats(self) -> F64:
        """Orientations as quaternions (xyzw); yaw-only when the source was planar."""
        if self.quats is not None:
            return self.quats
        return geometry.quat_from_yaw(self.poses[:, 2])

    @staticmethod
    def from_arrays(
        stamps_ns: ArrayLike, poses: ArrayLike, *, source: str = "",
        positions: ArrayLike | None = None, quats: ArrayLike | None = None,
    ) -> Trajectory:
        return Trajectory(
            stamps_ns=np.asarray(stamps_ns, dtype=np.int64).reshape(-1),
            poses=np.asarray(poses, dtype=np.float64).reshape(-1, 3),
            positions=None if positions is None else np.asarray(positions, np.float64),
            quats=None if quats is None else np.asarray(quats, np.float64),
            source=source,
        )


@dataclass(frozen=True)
class RunTable:
    """The run folder's trajectory.csv. Columns missing from the file get neutral defaults
    (NaN for numbers, 0 for counts, empty strings)."""

    trajectory: Trajectory
    cov: F64  # (N, 4): cov_xx, cov_xy, cov_yy, cov_yawyaw
    n_particles: I64
    n_eff: F64
    reason: list[str]
    n_tags: I64
    tag_ids: list[tuple[int, ...]]
    segment: list[str]
    columns: tuple[str, ...] = field(default=())
    w_fast_w_slow: F64 | None = None  # the column as read (None: an older run without it)

    @property
    def stamps_ns(self) -> I64:
        return self.trajectory.stamps_ns

    @property
    def poses(self) -> F64:
        return self.trajectory.poses

    @property
    def w_ratio(self) -> F64:
        """nav2's w_fast / w_slow per update (NaN: unset then, or a run written without it)."""
        if self.w_fast_w_slow is None:
            return np.full(len(self.trajectory), np.nan)
        return self.w_fast_w_slow
