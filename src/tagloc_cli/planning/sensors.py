"""The sensors a plan assumes: the laser's geometry, the camera's, the tags to be printed.

Defaults are the simulator's (``sim/config.py``), so a plan for a simulated world needs no
options. A log given as the route gives the laser's range, field of view and mount instead
(its first scan, and the TF from the base frame to the scan's frame), and the camera's
resolution, focal length and mount (its first CameraInfo and the TF to its optical frame), both
from one opening of the log (:func:`sensors_from_log`). Options the user gives override both.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from tagloc_cli import geometry as geo
from tagloc_cli.errors import PlanError, TaglocError


@dataclass(frozen=True)
class LaserGeometry:
    range_max_m: float = 20.0
    angle_min_rad: float = float(np.deg2rad(-135.0))
    angle_max_rad: float = float(np.deg2rad(135.0))
    # The beams AMCL uses (nav2's max_beams), spread evenly over the field of view.
    beams: int = 60
    mount_x_m: float = 0.20
    mount_y_m: float = 0.0
    mount_yaw_rad: float = 0.0
    # The likelihood field's sigma_hit (nav2's default): a beam endpoint's distance noise.
    sigma_m: float = 0.2

    def check(self) -> None:
        for name, value in (("--laser-range-m", self.range_max_m), ("--laser-sigma-m", self.sigma_m)):
            if not value > 0:
                raise PlanError(f"{name} must be > 0, got {value:g}")
        if self.beams < 2:
            raise PlanError(f"--laser-beams must be >= 2, got {self.beams}")
        if not self.angle_max_rad > self.angle_min_rad:
            raise PlanError("the laser's field of view must be > 0 deg")

    def angles_rad(self) -> np.ndarray:
        return np.linspace(self.angle_min_rad, self.angle_max_rad, self.beams)


@dataclass(frozen=True)
class CameraGeometry:
    """A pinhole camera on the robot; yaw to the left and pitch as ROS (positive looks down)."""

    width_px: int = 640
    height_px: int = 480
    hfov_deg: float = 80.0
    mount_x_m: float = 0.15
    mount_y_m: float = 0.05
    mount_z_m: float = 0.45
    mount_yaw_deg: float = 30.0
    mount_pitch_deg: float = -5.0

    @property
    def f_px(self) -> float:
        return 0.5 * self.width_px / float(np.tan(np.deg2rad(self.hfov_deg) / 2))

    @property
    def vfov_rad(self) -> float:
        return 2.0 * float(np.arctan(0.5 * self.height_px / self.f_px))

    def check(self) -> None:
        if self.width_px < 1 or self.height_px < 1:
            raise PlanError(f"camera resolution must be >= 1 px, got {self.width_px}x{self.height_px}")
        if not 0 < self.hfov_deg < 180:
            raise PlanError(f"--camera-hfov-deg must be in (0, 180), got {self.hfov_deg:g}")


@dataclass(frozen=True)
class TagSpec:
    """The tags to print and hang: their size, height and the detection rule's pixel count."""

    size_m: float = 0.2
    height_m: float = 0.8
    # A tag counts as detected when its black square is at least this many pixels across
    # (after foreshortening). APRILTAG-FACTS: OpenCV misses most tags of 10-19 px; the official
    # library finds them down to ~6 px. 20 px holds for either detector.
    min_px: float = 20.0
    # Largest angle between the tag's normal and the line of sight (beyond it the decoder fails
    # and the pose from the corners is poor).
    max_incidence_deg: float = 60.0
    # Corner noise behind the fix's predicted error (the official library: 0.0-0.3 px).
    corner_sigma_px: float = 0.5
    # Placement error of a hung tag (a floor the fix's error never goes below).
    placement_sigma_m: float = 0.03

    def check(self) -> None:
        for name, value in (("--tag-size-m", self.size_m), ("--min-tag-px", self.min_px)):
            if not value > 0:
                raise PlanError(f"{name} must be > 0, got {value:g}")
        if not 0 < self.max_incidence_deg < 90:
            raise PlanError(f"--max-incidence-deg must be in (0, 90), got {self.max_incidence_deg:g}")

    def max_distance_m(self, camera: CameraGeometry) -> float:
        """The farthest a tag seen head-on is still ``min_px`` pixels across."""
        return camera.f_px * self.size_m / self.min_px


def sensors_from_log(path: Path | str, laser: LaserGeometry, camera: CameraGeometry,
                     base_frame: str = "base_link") -> tuple[LaserGeometry, CameraGeometry]:
    """``laser`` and ``camera`` with what the log says of them, from one opening of the log
    (one TF pass serves both mounts): :func:`_laser_from` and :func:`_camera_from`."""
    from tagloc_cli.logs import open_log

    with open_log(path) as reader:
        return _laser_from(reader, laser, base_frame), _camera_from(reader, camera, base_frame)


def _laser_from(reader: Any, base: LaserGeometry, base_frame: str) -> LaserGeometry:
    """``base`` with the range, field of view and mount of the log's first scan.

    Without a TF from ``base_frame`` to the scan's frame the mount stays ``base``'s (the
    plan says so in its summary through the returned geometry, not by guessing).
    """
    from tagloc_cli.logs import ScanEvent

    try:
        reader.topic_for("scan")
    except TaglocError:
        return base
    scan = next((e for e in reader.events(roles={"scan"}) if isinstance(e, ScanEvent)), None)
    if scan is None:
        return base
    amin = float(scan.angle_min_rad)
    amax = amin + float(scan.angle_increment_rad) * (len(scan.ranges_m) - 1)
    out = replace(base, range_max_m=float(scan.range_max_m), angle_min_rad=min(amin, amax),
                  angle_max_rad=max(amin, amax))
    try:
        T = reader.tf_buffer().lookup(base_frame, scan.frame_id, int(scan.stamp_ns))
    except TaglocError:
        return out
    x, y, yaw = geo.se3_to_se2(T)
    return replace(out, mount_x_m=float(x), mount_y_m=float(y), mount_yaw_rad=float(yaw))


def _camera_from(reader: Any, base: CameraGeometry, base_frame: str) -> CameraGeometry:
    """``base`` with the resolution and focal length of the log's first CameraInfo, and the
    camera's mount from the TF (its optical z axis gives the yaw and the pitch). A log without
    camera_info gives ``base`` back; without the TF, the mount stays ``base``'s."""
    from tagloc_cli.logs import CameraInfoEvent

    try:
        reader.topic_for("camera_info")
    except TaglocError:
        return base
    info = next((e for e in reader.events(roles={"camera_info"})
                 if isinstance(e, CameraInfoEvent)), None)
    if info is None or info.width < 1 or not info.K[0, 0] > 0:
        return base
    hfov = float(np.degrees(2 * np.arctan(0.5 * info.width / info.K[0, 0])))
    out = replace(base, width_px=int(info.width), height_px=int(info.height), hfov_deg=hfov)
    try:
        T = reader.tf_buffer().lookup(base_frame, info.frame_id, int(info.stamp_ns))
    except TaglocError:
        return out
    z = T[:3, 2]  # the optical axis in base_link
    yaw = float(np.degrees(np.arctan2(z[1], z[0])))
    pitch = float(np.degrees(-np.arcsin(np.clip(z[2], -1.0, 1.0))))  # ROS: > 0 looks down
    return replace(out, mount_x_m=float(T[0, 3]), mount_y_m=float(T[1, 3]),
                   mount_z_m=float(T[2, 3]), mount_yaw_deg=yaw, mount_pitch_deg=pitch)


__all__ = ["CameraGeometry", "LaserGeometry", "TagSpec", "sensors_from_log"]
