"""Scan de-skew: motion compensation within one laser sweep.

A scanning laser measures its beams one after the other: a SICK NAV350 takes 125 ms for its 1440
beams, a Hokuyo 66 ms for 681. A robot turning at 0.5 rad/s meanwhile turns 3.6 degrees, so the
scan's last end points are 0.6 m off at 10 m if every beam is placed from the pose at the scan's
stamp, as nav2 does (it has no de-skew). sensor_msgs/LaserScan gives what is needed to undo it:
``time_increment`` ("time between measurements [seconds] - if your scanner is moving, this will
be used in interpolating position of 3d points") and the header stamp, "the acquisition time of
the first ray in the scan". Beam ``i`` is measured at ``stamp + i * time_increment`` (a negative
increment, as some drivers publish for a reversed sweep, puts the beams before the stamp; the
formula is the same).

The reference time is the header stamp (the first beam). The filter's pose, its odometry
increment and the output trajectory are stamped there already, and so are nav2's pose and the
ground truths tagloc is judged against: de-skewing to the stamp changes where the beams land,
nothing else. (The middle of the sweep halves the largest correction, but every pose would then
have to move to stamp + sweep / 2: the trajectory's stamps, the odometry lookup and the
comparison with nav2 all change for a gain the odometry's own accuracy over 60 ms does not need.)
A driver that stamps another beam (``scan_stamp_at``: "mid_sweep", "last_beam", e.g. one stamping
on arrival) only moves every beam's time; the reference stays the header stamp.

For every beam the base's motion from the stamp to the beam's time, ``motion_i`` (the base at
the beam's time in the base frame at the stamp, from the odometry interpolated as for the scan
itself), gives the beam's origin ``o_i = motion_i (+) laser`` and bearing ``b_i = yaw(motion_i) +
yaw(laser) + angle_i`` in the base frame at the stamp, hence its end point ``e_i = o_i + r_i
(cos b_i, sin b_i)``. The prepared scan then holds the *virtual scan* of those end points seen
from the laser's position at the stamp: ``r'_i = |e_i - laser|`` and ``b'_i`` its direction. Every
laser model reads end points as ``laser position + r' (cos, sin) b'`` (rotated by the particle),
so the likelihood fields (end points on the distance field) see exactly the de-skewed points.
A max-range, +inf or NaN reading has no end point: it keeps its reading and its bearing is
turned by the beam's rotation ``yaw(motion_i)``.

DEPARTURE (beam models): the ray is cast from the laser's position at the stamp to the
de-skewed end point, not from the beam's own origin ``o_i``. The two rays end at the same point
and start at most the distance the laser moved in one sweep apart (7.9 cm at jarvis' 0.63 m/s);
their expected ranges differ only where the two paths meet different obstacles (a corner seen
at grazing incidence). Casting from ``o_i`` would need an origin per ray in the ray caster,
whose layout is per particle.

Implausible timing is not trusted (:func:`sweep_problem`): a sweep longer than ``MAX_SWEEP_S``
or longer than the scan period (``scan_time``, with 10 % for a driver's rounding: the NAV350's
1439 x 8.6866e-05 s is its scan_time of 0.125 s to 5e-9 s, a driver dividing by the beam count
instead of the gaps is 1 / n shorter), or a time_increment that is not finite. Such scans are
used as if taken at once (warned once by the replay).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]

#: The longest sweep de-skewed: planar scanners sweep in 25-200 ms; a second is a driver's error.
MAX_SWEEP_S = 1.0
#: How much longer than the scan period (scan_time) a sweep may be (drivers round both).
SWEEP_TOLERANCE = 1.1


def sweep_s(n_beams: int, time_increment_s: float) -> float:
    """The time from the first beam to the last, ``(n - 1) |time_increment|``."""
    return max(0, n_beams - 1) * abs(float(time_increment_s))


def sweep_problem(n_beams: int, time_increment_s: float, scan_time_s: float) -> str | None:
    """Why this timing cannot be de-skewed (one phrase naming the values), or None when it can."""
    ti = float(time_increment_s)
    if not math.isfinite(ti):
        return f"time_increment {ti!r} s is not finite"
    sweep = sweep_s(n_beams, ti)
    if sweep > MAX_SWEEP_S:
        return (f"time_increment {ti:.6g} s x {n_beams} beams is a {sweep:.3g} s sweep, longer than "
                f"{MAX_SWEEP_S:g} s")
    st = float(scan_time_s)
    if math.isfinite(st) and st > 0.0 and sweep > SWEEP_TOLERANCE * st:
        return (f"time_increment {ti:.6g} s x {n_beams} beams is a {sweep:.3g} s sweep, longer than "
                f"the scan period (scan_time {st:.6g} s)")
    return None


#: Which beam the header stamp is (``scan_stamp_at``), as a fraction of the sweep's n - 1 gaps.
_STAMP_FRACTION = {"first_beam": 0.0, "mid_sweep": 0.5, "last_beam": 1.0}


def beam_offsets_ns(n_beams: int, time_increment_s: float, stamp_at: str = "first_beam") -> NDArray[np.int64]:
    """Each beam's time after the scan's stamp in integer nanoseconds: ``i * time_increment``
    (``stamp_at`` "first_beam", sensor_msgs/LaserScan's convention), ``(i - (n - 1) / 2) *
    time_increment`` ("mid_sweep") or ``(i - (n - 1)) * time_increment`` ("last_beam": a driver
    stamping the sweep's end)."""
    i = np.arange(n_beams, dtype=np.float64) - _STAMP_FRACTION[stamp_at] * max(0, n_beams - 1)
    return np.rint(i * (float(time_increment_s) * 1e9)).astype(np.int64)


def deskew_beams(ranges_m: F64, angles_rad: F64, motion: F64, laser_pose_in_base: F64,
                 range_max_m: float) -> tuple[F64, F64]:
    """The virtual scan ``(ranges, bearings in the base frame)`` of the beams' end points seen from
    the laser's position at the reference time (see the module).

    ``ranges_m`` (B,): the readings after the range rules (``prepare_scan``); ``angles_rad`` (B,):
    in the laser frame; ``motion`` (B, 3): the base at each beam's time in the base frame at the
    reference time. A reading that is not a return short of ``range_max_m`` keeps its value; a
    return's new range stays below ``range_max_m`` (a return is never turned into a max-range
    reading, nor the reverse).
    """
    lx, ly, lyaw = (float(v) for v in laser_pose_in_base)
    dyaw = motion[:, 2]
    bearings = dyaw + (angles_rad + lyaw)
    c, s = np.cos(dyaw), np.sin(dyaw)
    # the beam's origin, relative to the laser's position at the reference time
    ox = motion[:, 0] + c * lx - s * ly - lx
    oy = motion[:, 1] + s * lx + c * ly - ly
    with np.errstate(invalid="ignore"):
        ret = np.isfinite(ranges_m) & (ranges_m < range_max_m)
    r = ranges_m.copy()
    rr = ranges_m[ret]
    ex = ox[ret] + rr * np.cos(bearings[ret])
    ey = oy[ret] + rr * np.sin(bearings[ret])
    r[ret] = np.minimum(np.hypot(ex, ey), np.nextafter(range_max_m, 0.0))
    bearings[ret] = np.arctan2(ey, ex)
    return r, bearings
