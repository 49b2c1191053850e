"""A scan, made ready for the laser model: where the laser sits on the robot (the log's TF at the
scan's stamp), whether its readings are usable, the base's motion during its sweep (de-skew,
:mod:`tagloc_cli.mcl.deskew`) and the LaserObservation the filter weighs.

Each check counts and warns once through :class:`tagloc_cli.diagnostics.Counters`; a scan that
fails one is skipped by the loop.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from tagloc_cli import geometry as geo
from tagloc_cli.diagnostics import Counters
from tagloc_cli.errors import LogError
from tagloc_cli.mcl.deskew import beam_offsets_ns, sweep_problem
from tagloc_cli.mcl.laser import LaserObservation, range_limits, used_beams


def laser_pose(scan: Any, tf: Any, base_frame: str, cache: dict[str, tuple[np.ndarray, bool]],
               counters: Counters) -> tuple[np.ndarray, bool] | None:
    """The laser's planar pose in base_link and whether it is mounted upside down (its z axis
    points down: beam angles then turn the other way in base_link, as nav2 finds by turning
    angle_min and angle_increment through the TF)."""
    if scan.frame_id in cache:
        return cache[scan.frame_id]
    from tagloc_cli.logs.tf import TfError

    try:
        T = tf.lookup(base_frame, scan.frame_id, int(scan.stamp_ns))
    except TfError as exc:
        if counters.counts.get("scan_no_tf", 0) == 0 and not tf.frames():
            raise LogError(f"no TF in the log: the laser frame {scan.frame_id!r} cannot be placed "
                           f"in {base_frame!r}") from None
        counters.warn_once("scan_no_tf", f"no TF from {base_frame!r} to the laser frame "
                           f"{scan.frame_id!r} at some scans ({exc}); those scans were skipped")
        return None
    found = (geo.se3_to_se2(T), bool(T[2, 2] < 0.0))
    if tf.is_static_chain(base_frame, scan.frame_id):
        cache[scan.frame_id] = found
    return found


def has_usable_readings(scan: Any, params: Any, counters: Counters) -> bool:
    """Whether the scan has a reading the laser model can use (``params``: the filter's
    AmclParams, for laser_max_range when the scan's own range_max is not above range_min)."""
    if not scan.range_max_m > scan.range_min_m:
        counters.warn_once("scan_bad_range_max", f"scans on {scan.topic!r} give range_max "
                           f"{scan.range_max_m!r} m, not above range_min {scan.range_min_m!r} m: "
                           f"the readings were kept and laser_max_range "
                           f"({params.laser_max_range:g} m) taken as the maximum")
    _, range_max_m = range_limits(scan.range_min_m, scan.range_max_m, params)
    r = scan.ranges_m
    # usable: a return short of range_max, or a no-return (+inf); NaN and exact range_max are not.
    # PERF (every scan): r > -inf & r < max is isfinite(r) & r < max (+inf and NaN fail r < max),
    # and the +inf test only runs when no return is short of the maximum
    if not (np.logical_and(r > -np.inf, r < range_max_m).any() or np.isposinf(r).any()):
        counters.warn_once("scan_all_invalid", "scans whose ranges were all invalid (NaN) were "
                           "skipped")
        return False
    return True


def longest_reading(scan: Any) -> float:
    """The scan's longest valid reading (finite, short of its range_max): what the laser really
    reaches here, for the run's range label (a scanner rated 250 m may see 20 m indoors)."""
    r = scan.ranges_m
    # PERF (every scan): the largest reading short of range_max (+inf and NaN fail the test), in
    # one masked reduction (no mask of both bounds, no copy of the valid readings): above
    # range_min it is the longest valid reading, else no reading is valid. A zero takes the
    # two-sided mask, which keeps its sign as before (-0.0 or 0.0, the first of them).
    # (m stays a numpy scalar for the test against range_min: compared in the readings' dtype, as
    # the mask compares them)
    m = np.maximum.reduce(r, where=r < scan.range_max_m, initial=-math.inf)
    if not m > scan.range_min_m:
        return -math.inf
    if m != 0.0:
        return float(m)
    ok = np.logical_and(r < scan.range_max_m, r > scan.range_min_m)
    return float(r[ok].max())


def laser_observation(scan: Any, pose_in_base: np.ndarray, upside_down: bool,
                      beam_motion: np.ndarray | None = None) -> LaserObservation:
    """The scan as the laser model weighs it, beams turned into base_link's sense of rotation
    (``beam_motion``: :func:`beam_motion`'s, None for a scan taken at once)."""
    # Upside down, the laser frame's x axis still gives the yaw (se3_to_se2) and a beam at angle a
    # points at yaw - a in base_link.
    angles = -scan.angles_rad if upside_down else scan.angles_rad
    return LaserObservation(ranges_m=scan.ranges_m, angles_rad=angles, laser_pose_in_base=pose_in_base,
                            range_min_m=scan.range_min_m, range_max_m=scan.range_max_m,
                            beam_motion=beam_motion)


def deskewable(scan: Any, params: Any) -> bool:
    """Whether the scan is to be de-skewed: de-skew on (``params.deskew_enabled``), a non-zero
    time_increment and more than one beam (its timing is checked next: :func:`beam_motion`)."""
    return bool(params.deskew_enabled) and scan.time_increment_s != 0.0 and scan.ranges_m.size > 1


def sweep_end_ns(scan: Any, params: Any) -> int:
    """The stamp of the scan's last measured beam when it is to be de-skewed (the scan then
    waits for odometry past it), else its stamp."""
    if not deskewable(scan, params) or sweep_problem(scan.ranges_m.size, scan.time_increment_s,
                                                      scan.scan_time_s) is not None:
        return int(scan.stamp_ns)
    return int(scan.stamp_ns) + int(beam_offsets_ns(scan.ranges_m.size, scan.time_increment_s,
                                                    params.scan_stamp_at).max())


def beam_motion(scan: Any, history: Any, odom_pose: np.ndarray, max_gap_ns: int, params: Any,
                counters: Counters, rule: str | None = None) -> np.ndarray | None:
    """For a scan to de-skew (``scan_deskew`` and a non-zero time_increment), the base's pose at
    each beam's time (``stamp + i * time_increment``) in the base frame at the stamp, from the
    odometry ``history`` (:class:`tagloc_cli.replay.odometry.OdomHistory`) interpolated as for
    the scan (``odom_pose``: its pose at the stamp). None (the scan is used as if taken at once)
    for a scan without a time_increment, implausible timing or odometry not covering the sweep,
    each warned once.

    ``rule``: the laser model's subsampling rule (``LikelihoodFieldModel.rule`` and its kin): the
    motion is computed only at the beams :func:`tagloc_cli.mcl.laser.prepare_scan` keeps with
    it, the other rows are NaN (PERF: 60 of the NAV350's 1440 beams by default); the whole sweep
    is still checked, so the verdict is the same. None: at every beam (map agreement uses all)."""
    if not deskewable(scan, params):
        return None
    n = scan.ranges_m.size
    why = sweep_problem(n, scan.time_increment_s, scan.scan_time_s)
    if why is not None:
        counters.warn_once("scan_deskew_implausible", f"scans on {scan.topic!r}: {why}; those scans "
                           "were not de-skewed (used as if every beam was measured at the stamp)")
        return None
    times = int(scan.stamp_ns) + beam_offsets_ns(n, scan.time_increment_s, params.scan_stamp_at)
    # beam times are monotonic in the beam index: increasing forwards, decreasing backwards
    if not history.covers(times if scan.time_increment_s > 0 else times[::-1], max_gap_ns):
        counters.warn_once("scan_deskew_no_odom", f"scans on {scan.topic!r} whose sweep the odometry "
                           "does not cover (a reset or a gap within it) were not de-skewed")
        return None
    counters.add("scans_deskewed")
    ref = np.asarray(odom_pose, dtype=np.float64)
    if rule is None:
        return geo.se2_between(ref, history.poses_at(times, max_gap_ns))  # ref^-1 (+) poses
    kept = used_beams(n, params, rule)
    motion = np.full((n, 3), np.nan)
    motion[kept] = geo.se2_between(ref, history.poses_at(times[kept], max_gap_ns))
    return motion
