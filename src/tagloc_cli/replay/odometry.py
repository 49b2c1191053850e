"""Odometry between the log and the filter: which odometry messages count, and the pose at a scan.

Every odometry rule of the replay lives here: a message that is not finite or goes back in time
is skipped, one that jumps further than ODOM_JUMP_M / ODOM_JUMP_RAD is a reset (no motion across
it), a scan waits until odometry has passed its stamp and takes the pose interpolated there,
and a scan in a hole longer than MAX_ODOM_GAP_NS is skipped.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from tagloc_cli import geometry as geo
from tagloc_cli.diagnostics import Counters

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


OdomVerdict = Literal["skip", "reset", "motion"]


class OdomFeed:
    """The replay's odometry messages, checked one by one into an :class:`OdomHistory`.

    :meth:`push` says what a message was: ``"skip"`` (not used), ``"reset"`` (a jump: the history
    restarts at it and the filter must apply no motion across it) or ``"motion"``.
    """

    def __init__(self, counters: Counters) -> None:
        self.history = OdomHistory()
        self._counters = counters
        self._last_pose: np.ndarray | None = None

    def push(self, stamp_ns: int, pose: ArrayLike, topic: str) -> OdomVerdict:
        """Check one odometry message (``pose`` in the odom frame, from ``topic``) and keep it."""
        counters = self._counters
        pose = np.asarray(pose, dtype=np.float64)
        if not np.all(np.isfinite(pose)):
            # A driver's NaN (e.g. an uninitialised quaternion) would poison every particle.
            counters.warn_once("odom_not_finite", f"odometry on {topic!r} with NaN/inf poses "
                               "was skipped")
            return "skip"
        verdict: OdomVerdict = "motion"
        if self._last_pose is not None:
            last_stamp_ns = self.history.last_stamp_ns
            if last_stamp_ns is not None and stamp_ns < last_stamp_ns:
                counters.warn_once("odom_backwards", f"odometry on {topic!r} went back in "
                                   "time; those messages were skipped")
                return "skip"
            d = pose - self._last_pose
            if math.hypot(d[0], d[1]) > ODOM_JUMP_M or abs(geo.wrap_angle(d[2])) > ODOM_JUMP_RAD:
                counters.warn_once("odom_jump", f"odometry on {topic!r} jumped by "
                                   f"{math.hypot(d[0], d[1]):.2f} m at t={stamp_ns / 1e9:.3f} s; "
                                   "treated as a reset (no motion applied)")
                self.history.reset()
                verdict = "reset"
        self._last_pose = pose
        self.history.push(stamp_ns, pose)
        return verdict

    def passed(self, stamp_ns: int) -> bool:
        """Whether odometry has reached ``stamp_ns`` (a scan there can be interpolated)."""
        return self.history.last_stamp_ns is not None and stamp_ns <= self.history.last_stamp_ns

    def at_scan(self, stamp_ns: int) -> np.ndarray | None:
        """The odometry pose at a scan's stamp; None (counted once) in a gap of the odometry."""
        odom_pose = self.history.at(stamp_ns, MAX_ODOM_GAP_NS)
        if odom_pose is None:
            self._counters.warn_once("scan_odom_gap", "scans falling in a gap of the odometry were skipped")
        return odom_pose
