"""Odometry between the log and the filter: which odometry messages count, and the pose at a scan.

Every odometry rule of the replay lives here (the calibration uses the same reset rule):

- a message that is not finite is skipped (a driver's NaN would poison every particle);
- a message older than the last one kept is skipped (the reader already sorts each topic by
  header stamp within its reorder window; what is still out of order is counted);
- a **reset** is a physically implausible motion for the time it took: faster than
  ``ODOM_MAX_SPEED_MPS`` or turning faster than ``ODOM_MAX_TURN_RATE_RAD_S`` over the time since the
  previous pose *began* (odometry that froze and then caught up moved over the whole freeze),
  or a pose that snaps back to the origin. No motion is applied across a reset;
- any other motion across a gap, however long, is one increment: the motion model scales its
  noise with its size, as for any increment;
- a scan waits until odometry has passed its stamp and takes the pose interpolated there, across
  gaps up to ``odom_max_gap`` (default 10 s, tf2's buffer length: nav2 reads odometry through tf2,
  which interpolates between any two samples it holds). Gaps over 0.5 s that are bridged are
  counted; a scan in a longer gap is skipped, counted, and the longest such gap reported.

DEPARTURE: nav2 applies whatever odometry delta tf2 gives as motion; tagloc treats a physically
implausible one as a reset (an odometry driver restarting, a log spliced from two runs), which
would otherwise throw every particle metres away. The bounds are physical, not fitted: real logs
have a 2.95 s hole in which the robot turned 1.06 rad, odometry frozen 0.8 s that then caught up
by 0.47 m and 1.49 rad, and odometry in bursts 0.5-2 s apart, all of it real motion (a fixed
1 m / 1 rad step rule, tagloc's earlier one, took the first two for resets).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tagloc_cli import geometry as geo
from tagloc_cli.diagnostics import Counters
from tagloc_cli.geometry import wrap_scalar  # (a plain name in the per-message loops)
from tagloc_cli.trajectory.interpolation import interpolate_planar

#: tf2's default buffer: the longest odometry gap a scan is interpolated across (``--odom-max-gap``).
DEFAULT_ODOM_MAX_GAP_S = 10.0
#: Bridged gaps longer than this are counted and reported (shorter ones are sample spacing).
BRIDGED_GAP_NS = 500_000_000
#: A reset: faster than any robot a planar laser localizes indoors drives (the fastest warehouse
#: and service robots: 2-3 m/s), or turning faster than half a turn per second sustained ...
ODOM_MAX_SPEED_MPS = 10.0
ODOM_MAX_TURN_RATE_RAD_S = math.pi
#: ... judged over at least the reader's reorder window (0.5 s): the stamp uncertainty tagloc
#: accepts everywhere else. Real odometry is stamped on arrival in bursts (intel: 1 ms apart,
#: then 0.5-3 s of nothing), so content that caught up by 0.9 m or 0.9 rad carries a stamp 1 ms
#: after the last; that time says nothing about speed. A reset therefore needs > 5 m, or a heading
#: jump of > 90 degrees, at once (or a snap to the origin, at any size over ODOM_SNAP_MIN_M).
ODOM_MIN_DT_NS = 500_000_000
#: A pose this close to the origin, reached by a step longer than ODOM_SNAP_MIN_M, is a driver
#: (re)start: odometry restarting at zero, whatever the time since the last message.
ODOM_ORIGIN_EPS = 1e-4
ODOM_SNAP_MIN_M = 0.1
_isfinite = math.isfinite

# Why a step is a reset (the codes :func:`reset_reasons` returns).
RESET_NONE, RESET_SPEED, RESET_TURN, RESET_ORIGIN = 0, 1, 2, 3
RESET_WORDS = {RESET_SPEED: "speed", RESET_TURN: "turn rate", RESET_ORIGIN: "snap to the origin"}


def reset_reasons(dist_m: ArrayLike, dyaw_rad: ArrayLike, dt_ns: ArrayLike, pose: ArrayLike) -> NDArray[np.int64]:
    """Per step, why it is a reset (``RESET_*``; ``RESET_NONE`` for motion).

    ``dist_m`` / ``dyaw_rad``: the step's length and (wrapped) rotation; ``dt_ns``: the time it took
    (since the previous pose began, capped at the bridging limit by the caller); ``pose``: ``(..., 3)``
    the pose the step ends at. Vectorized: the replay calls it per message, the calibration over a
    whole log."""
    dist = np.asarray(dist_m, dtype=np.float64)
    dyaw = np.abs(np.asarray(dyaw_rad, dtype=np.float64))
    dt_s = np.maximum(np.asarray(dt_ns, dtype=np.float64), ODOM_MIN_DT_NS) / 1e9
    p = np.asarray(pose, dtype=np.float64)
    at_origin = np.all(np.abs(p) < ODOM_ORIGIN_EPS, axis=-1) & (dist > ODOM_SNAP_MIN_M)
    out = np.where(dist / dt_s > ODOM_MAX_SPEED_MPS, RESET_SPEED, RESET_NONE)
    out = np.where((out == RESET_NONE) & (dyaw / dt_s > ODOM_MAX_TURN_RATE_RAD_S), RESET_TURN, out)
    return np.where(at_origin, RESET_ORIGIN, out).astype(np.int64)


def reset_reason(dist_m: float, dyaw_rad: float, dt_ns: int, x: float, y: float, yaw: float) -> int:
    """:func:`reset_reasons` for one step, in Python floats (the same operations, so the same
    verdicts; tests compare both). PERF: the replay asks once per odometry message."""
    dyaw = abs(dyaw_rad)
    dt_s = float(max(dt_ns, ODOM_MIN_DT_NS)) / 1e9
    if abs(x) < ODOM_ORIGIN_EPS and abs(y) < ODOM_ORIGIN_EPS and abs(yaw) < ODOM_ORIGIN_EPS \
            and dist_m > ODOM_SNAP_MIN_M:
        return RESET_ORIGIN
    if dist_m / dt_s > ODOM_MAX_SPEED_MPS:
        return RESET_SPEED
    if dyaw / dt_s > ODOM_MAX_TURN_RATE_RAD_S:
        return RESET_TURN
    return RESET_NONE


def odometry_resets(stamps_ns: NDArray[np.int64], poses: NDArray[np.float64],
                    max_gap_ns: int = round(DEFAULT_ODOM_MAX_GAP_S * 1e9)) -> NDArray[np.int64]:
    """:func:`reset_reasons` for each step ``i-1 -> i`` of a stamp-ordered odometry, ``(N-1,)``: the
    rule :class:`OdomFeed` applies message by message, over a whole array."""
    n = int(stamps_ns.shape[0])
    if n < 2:
        return np.zeros(0, dtype=np.int64)
    step = np.diff(poses, axis=0)
    # Where each run of identical poses began: the previous pose's time for the next step.
    changed = np.r_[True, np.any(step != 0.0, axis=1)]
    began = np.maximum.accumulate(np.where(changed, np.arange(n), 0))
    dt = np.minimum(stamps_ns[1:] - stamps_ns[began[:-1]], max_gap_ns)
    return reset_reasons(np.hypot(step[:, 0], step[:, 1]), geo.wrap_angle(step[:, 2]), dt, poses[1:])


def pose_floats(pose: ArrayLike) -> tuple[float, float, float]:
    """``(x, y, yaw)`` of a pose as three Python floats (the same values as ``float()`` of each).

    PERF: it runs for every odometry message; tolist of the float64 (3,) array is several times
    faster than converting element by element."""
    x, y, yaw = np.asarray(pose, dtype=np.float64).reshape(3).tolist()
    return x, y, yaw


class OdomHistory:
    """A short, stamp-ordered history of odometry poses, interpolated at a query stamp.

    Odometry arrives at 20-50 Hz, scans at ~10 Hz with their own stamps: the filter wants the
    odometry pose *at the scan's stamp*, as nav2 gets it from the odom -> base TF.
    ``max_gap_ns`` is the longest gap :meth:`at` interpolates across unless told otherwise.
    """

    def __init__(self, max_len: int = 512, max_gap_ns: int = round(DEFAULT_ODOM_MAX_GAP_S * 1e9)) -> None:
        # PERF: plain lists searched by bisect (a deque's middle is O(n) to index, and building
        # an array of it for every query cost more than the rest of the odometry feed).
        self._stamps: list[int] = []
        self._poses: list[tuple[float, float, float]] = []
        self._max_len = int(max_len)
        self.max_gap_ns = int(max_gap_ns)

    def __len__(self) -> int:
        return len(self._stamps)

    @property
    def last_stamp_ns(self) -> int | None:
        return self._stamps[-1] if self._stamps else None

    @property
    def first_stamp_ns(self) -> int | None:
        return self._stamps[0] if self._stamps else None

    def push(self, stamp_ns: int, pose: ArrayLike) -> None:
        self.push_xyz(stamp_ns, *pose_floats(pose))

    def push_xyz(self, stamp_ns: int, x: float, y: float, yaw: float) -> None:
        stamps = self._stamps
        if stamps and stamp_ns <= stamps[-1]:
            if stamp_ns == stamps[-1]:
                # A burst with identical stamps: keep the newest pose for that instant.
                self._poses[-1] = (x, y, yaw)
            return
        stamps.append(int(stamp_ns))
        self._poses.append((x, y, yaw))
        if len(stamps) > self._max_len:  # the oldest sample leaves, as from a bounded deque
            del stamps[0]
            del self._poses[0]

    def reset(self) -> None:
        self._stamps.clear()
        self._poses.clear()

    def bracket_gap_ns(self, stamp_ns: int) -> int | None:
        """The spacing of the two samples around ``stamp_ns`` (0 on a sample; None outside)."""
        stamps = self._stamps
        if not stamps or stamp_ns < stamps[0] or stamp_ns > stamps[-1]:
            return None
        i = bisect.bisect_left(stamps, stamp_ns)
        return 0 if stamps[i] == stamp_ns else stamps[i] - stamps[i - 1]

    def at(self, stamp_ns: int, max_gap_ns: int | None = None) -> np.ndarray | None:
        """Pose at ``stamp_ns`` by linear interpolation (yaw on the shortest arc).

        None when the stamp is outside the history or the neighbouring samples are more than
        ``max_gap_ns`` (default: the history's own) apart (the caller skips and counts the scan).
        """
        stamps = self._stamps
        if not stamps:
            return None
        limit = self.max_gap_ns if max_gap_ns is None else max_gap_ns
        if stamp_ns < stamps[0] or stamp_ns > stamps[-1]:
            return None
        i = bisect.bisect_left(stamps, stamp_ns)
        if stamps[i] == stamp_ns:
            return np.array(self._poses[i], dtype=np.float64)
        t0, t1 = stamps[i - 1], stamps[i]
        if t1 - t0 > limit:
            return None
        f = (stamp_ns - t0) / (t1 - t0)
        # geometry.se2_interpolate's operations on floats (the same bits; tests compare both)
        a, b = self._poses[i - 1], self._poses[i]
        yaw = wrap_scalar(a[2] + f * wrap_scalar(b[2] - a[2]))
        return np.array((a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), yaw), dtype=np.float64)


    def covers(self, stamps_ns: NDArray[np.int64], max_gap_ns: int | None = None) -> bool:
        """Whether :meth:`poses_at` would give a pose at every one of the increasing stamps
        ``stamps_ns`` (k,), without interpolating them: all within the history, none strictly
        inside a gap longer than ``max_gap_ns`` (de-skew: the whole sweep is checked, only the
        beams the laser model uses are interpolated)."""
        stamps = self._stamps
        if not stamps or stamps_ns.size == 0:
            return False
        t_lo, t_hi = int(stamps_ns[0]), int(stamps_ns[-1])
        if t_lo < stamps[0] or t_hi > stamps[-1]:
            return False
        limit = self.max_gap_ns if max_gap_ns is None else max_gap_ns
        # the samples from the last at or before the first stamp to the first at or after the last
        lo = bisect.bisect_right(stamps, t_lo) - 1
        hi = bisect.bisect_left(stamps, t_hi)
        for k in range(lo, hi):
            a, b = stamps[k], stamps[k + 1]
            # a long gap with a stamp strictly inside it
            if b - a > limit and np.searchsorted(stamps_ns, b, "left") > np.searchsorted(stamps_ns, a, "right"):
                return False
        return True

    def poses_at(self, stamps_ns: NDArray[np.int64], max_gap_ns: int | None = None) -> np.ndarray | None:
        """The poses at many stamps ``(k,)`` at once, ``(k, 3)``, by the evaluation's rule
        (:func:`tagloc_cli.trajectory.interpolation.interpolate_planar`: the pose itself on a
        sample, else linear between the two around it, yaw on the shortest arc, as :meth:`at`);
        None when any of them is outside the history or between samples more than ``max_gap_ns``
        apart (scan de-skew: a pose per beam)."""
        stamps = self._stamps
        if not stamps or stamps_ns.size == 0:
            return None
        t_lo, t_hi = int(stamps_ns.min()), int(stamps_ns.max())
        if t_lo < stamps[0] or t_hi > stamps[-1]:
            return None
        limit = self.max_gap_ns if max_gap_ns is None else max_gap_ns
        # only the few samples around the queries (a sweep spans a few odometry messages)
        lo = max(0, bisect.bisect_left(stamps, t_lo) - 1)
        hi = bisect.bisect_right(stamps, t_hi) + 1
        valid, poses = interpolate_planar(np.asarray(stamps[lo:hi], dtype=np.int64),
                                          np.asarray(self._poses[lo:hi], dtype=np.float64), stamps_ns, limit)
        return poses if bool(valid.all()) else None


OdomVerdict = Literal["skip", "reset", "motion"]


@dataclass
class _Gaps:
    """Scans met in gaps of one kind, and the longest such gap with its start (for the closing
    warning)."""

    scans: int = 0
    gap_ns: int = 0
    start_ns: int = 0

    def gap(self, gap_ns: int, start_ns: int) -> None:
        if gap_ns > self.gap_ns:
            self.gap_ns, self.start_ns = gap_ns, start_ns


class OdomFeed:
    """The replay's odometry messages, checked one by one into an :class:`OdomHistory`.

    :meth:`push` says what a message was: ``"skip"`` (not used), ``"reset"`` (implausible motion:
    the history restarts at it and the filter must apply no motion across it) or ``"motion"``.
    :meth:`finish` adds the closing warnings (bridged and over-long gaps) to the counters.
    """

    def __init__(self, counters: Counters, max_gap_s: float = DEFAULT_ODOM_MAX_GAP_S) -> None:
        self.max_gap_ns = round(max_gap_s * 1e9)
        self.history = OdomHistory(max_gap_ns=self.max_gap_ns)
        self.before_reset: OdomHistory | None = None  # the history the last reset closed
        self._counters = counters
        self._last_pose: tuple[float, float, float] | None = None
        self._began_ns = 0  # when the last pose value was first seen (odometry may freeze)
        self._bridged = _Gaps()
        self._too_long = _Gaps()
        self._topic = ""
        self._first_ns: int | None = None

    def push(self, stamp_ns: int, pose: ArrayLike, topic: str) -> OdomVerdict:
        """Check one odometry message (``pose`` in the odom frame, from ``topic``) and keep it."""
        counters = self._counters
        self._topic = topic
        if self._first_ns is None:
            self._first_ns = stamp_ns
        x, y, yaw = pose_floats(pose)
        if not (_isfinite(x) and _isfinite(y) and _isfinite(yaw)):
            counters.warn_once("odom_not_finite", f"odometry on {topic!r} with NaN/inf poses "
                               "was skipped")
            return "skip"
        verdict: OdomVerdict = "motion"
        last = self._last_pose
        if last is not None:
            last_stamp_ns = self.history.last_stamp_ns
            if last_stamp_ns is not None and stamp_ns < last_stamp_ns:
                counters.warn_once("odom_backwards", f"odometry on {topic!r} went back in "
                                   "time beyond the reader's reorder window; those messages were skipped")
                return "skip"
            dx, dy = x - last[0], y - last[1]
            dist, dyaw = math.hypot(dx, dy), wrap_scalar(yaw - last[2])
            dt_ns = min(stamp_ns - self._began_ns, self.max_gap_ns)
            why = reset_reason(dist, dyaw, dt_ns, x, y, yaw)
            if why != RESET_NONE:
                counters.add(f"odom_reset_{RESET_WORDS[why].replace(' ', '_')}")
                rate = (f"{dist / max(dt_ns, ODOM_MIN_DT_NS) * 1e9:.1f} m/s, "
                        f"{abs(dyaw) / max(dt_ns, ODOM_MIN_DT_NS) * 1e9:.1f} rad/s")
                counters.warn_once("odom_jump", f"odometry on {topic!r} jumped by {dist:.2f} m and "
                                   f"{abs(dyaw):.2f} rad in {dt_ns / 1e9:.3f} s at {self._when(stamp_ns)} "
                                   f"({rate}; trigger: {RESET_WORDS[why]}, bounds {ODOM_MAX_SPEED_MPS:g} m/s, "
                                   f"{ODOM_MAX_TURN_RATE_RAD_S:.2f} rad/s, or a snap to the origin): treated as "
                                   "a reset (no motion applied)")
                # the history restarts; the one before stays for the scans it reached, whose
                # sweep the reset cut (used without de-skew: the loop)
                self.before_reset = self.history
                self.history = OdomHistory(max_gap_ns=self.max_gap_ns)
                verdict = "reset"
            elif last_stamp_ns is not None and stamp_ns - last_stamp_ns > BRIDGED_GAP_NS:
                counters.add("odom_gaps_over_0_5s")
                if stamp_ns - last_stamp_ns > self.max_gap_ns:
                    self._too_long.gap(stamp_ns - last_stamp_ns, last_stamp_ns)
        if last is None or verdict == "reset" or (x, y, yaw) != last:
            self._began_ns = stamp_ns
        self._last_pose = (x, y, yaw)
        self.history.push_xyz(stamp_ns, x, y, yaw)
        return verdict

    def passed(self, stamp_ns: int) -> bool:
        """Whether odometry has reached ``stamp_ns`` (a scan there can be interpolated)."""
        return self.history.last_stamp_ns is not None and stamp_ns <= self.history.last_stamp_ns

    def beyond_reach(self, stamp_ns: int) -> bool:
        """Whether a scan at ``stamp_ns`` can no longer be bridged: the odometry's last sample is
        more than the gap limit before it (the next one can only come later)."""
        last = self.history.last_stamp_ns
        return last is not None and stamp_ns - last > self.max_gap_ns

    def skip_unbridgeable(self) -> None:
        """Count a scan dropped in an odometry gap longer than the limit (its length is known when
        odometry comes back: :meth:`push` notes it)."""
        self._too_long.scans += 1
        self._counters.add("scan_odom_gap")

    def at_scan(self, stamp_ns: int, history: OdomHistory | None = None) -> np.ndarray | None:
        """The odometry pose at a scan's stamp (in ``history``, default the current one); None
        (counted) outside the odometry or in a gap longer than the limit."""
        history = self.history if history is None else history
        gap = history.bracket_gap_ns(stamp_ns)
        if gap is None:
            self._counters.warn_once("scan_outside_odom", "scans outside the odometry's time span "
                                     "(before its first message or right after a reset) were skipped")
            return None
        if gap > self.max_gap_ns:
            self.skip_unbridgeable()
            return None
        if gap > BRIDGED_GAP_NS:
            self._bridged.scans += 1
            self._bridged.gap(gap, stamp_ns)
            self._counters.add("scan_odom_gap_bridged")
        return history.at(stamp_ns, self.max_gap_ns)

    def _when(self, stamp_ns: int) -> str:
        rel = (stamp_ns - (self._first_ns or stamp_ns)) / 1e9
        return f"t={rel:.2f} s into the odometry (stamp {stamp_ns / 1e9:.3f} s)"

    def finish(self) -> None:
        """The closing warnings: what was bridged, what was too long (with the longest of each)."""
        limit = f"--odom-max-gap {self.max_gap_ns / 1e9:g} s"
        b, t = self._bridged, self._too_long
        if b.scans:
            self._counters.warnings.append(
                f"{b.scans} scan(s) interpolated across odometry gaps over {BRIDGED_GAP_NS / 1e9:g} s on "
                f"{self._topic!r} (longest {b.gap_ns / 1e9:.2f} s, around {self._when(b.start_ns)}), as tf2 "
                f"does within its buffer ({limit})")
        if t.scans:
            longest = (f"longest {t.gap_ns / 1e9:.2f} s, from {self._when(t.start_ns)}" if t.gap_ns
                       else "odometry did not come back")
            self._counters.warnings.append(
                f"{t.scans} scan(s) in odometry gaps longer than {limit} on {self._topic!r} were skipped "
                f"({longest})")
