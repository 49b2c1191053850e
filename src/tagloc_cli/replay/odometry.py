"""Odometry between the log and the filter: the history of poses, interpolated at scan stamps."""

from __future__ import annotations

from collections import deque

import numpy as np

from tagloc_cli import geometry as geo

# Odometry holes longer than this are not interpolated across (the scan is skipped).
MAX_ODOM_GAP_NS = 500_000_000
# A jump of odometry between two consecutive messages beyond these is a reset, not motion.
ODOM_JUMP_M = 1.0
ODOM_JUMP_RAD = 1.0


class OdomHistory:
    """A short, stamp-ordered history of odometry poses, interpolated at a query stamp.

    Odometry arrives at 20-50 Hz, scans at ~10 Hz with their own stamps: the filter wants the
    odometry pose *at the scan's stamp*, as nav2 gets it from the odom -> base TF.
    """

    def __init__(self, max_len: int = 512) -> None:
        self._stamps: deque[int] = deque(maxlen=max_len)
        self._poses: deque[np.ndarray] = deque(maxlen=max_len)

    def __len__(self) -> int:
        return len(self._stamps)

    @property
    def last_stamp_ns(self) -> int | None:
        return self._stamps[-1] if self._stamps else None

    @property
    def first_stamp_ns(self) -> int | None:
        return self._stamps[0] if self._stamps else None

    def push(self, stamp_ns: int, pose: np.ndarray) -> None:
        if self._stamps and stamp_ns <= self._stamps[-1]:
            if stamp_ns == self._stamps[-1]:
                # A burst with identical stamps: keep the newest pose for that instant.
                self._poses[-1] = np.asarray(pose, dtype=np.float64)
            return
        self._stamps.append(int(stamp_ns))
        self._poses.append(np.asarray(pose, dtype=np.float64))

    def reset(self) -> None:
        self._stamps.clear()
        self._poses.clear()

    def at(self, stamp_ns: int, max_gap_ns: int) -> np.ndarray | None:
        """Pose at ``stamp_ns`` by linear interpolation (yaw on the shortest arc).

        None when the stamp is outside the history or the neighbouring samples are more than
        ``max_gap_ns`` apart (a hole in the odometry: the caller skips and counts the scan).
        """
        if not self._stamps:
            return None
        stamps = self._stamps
        if stamp_ns < stamps[0] or stamp_ns > stamps[-1]:
            return None
        arr = np.fromiter(stamps, dtype=np.int64, count=len(stamps))
        i = int(np.searchsorted(arr, stamp_ns, side="left"))
        if arr[i] == stamp_ns:
            return self._poses[i].copy()
        t0, t1 = int(arr[i - 1]), int(arr[i])
        if t1 - t0 > max_gap_ns:
            return None
        f = (stamp_ns - t0) / (t1 - t0)
        return geo.se2_interpolate(self._poses[i - 1], self._poses[i], f)
