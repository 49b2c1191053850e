"""The route a plan is made for: read from a log, a run folder or a pose file; resampled; checked.

A route is where the robot will drive, as planar poses. It comes from

- a log (``.bag``, ``.mcap``, a rosbag2 folder): its ground truth, or its wheel odometry
  (``source="odometry"``; odometry drifts, so a route from it is only as good as the odometry);
- a run folder written by ``tagloc replay`` (its trajectory);
- a TUM file, a run folder's ``trajectory.csv``, or a plain CSV with columns ``x,y[,yaw]``
  (or ``x_m,y_m[,yaw_rad]``; without yaw the heading is the route's tangent).

The plan looks at the route at equal steps of arc length (:func:`resample`): a robot standing
still for a minute is not more in need of tags than one driving past.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from tagloc_cli import geometry as geo
from tagloc_cli.errors import PlanError
from tagloc_cli.log_files import LOG_SUFFIXES
from tagloc_cli.maps import FREE, OCCUPIED, OccupancyMap

F64 = NDArray[np.float64]

ROUTE_SOURCES = ("auto", "ground-truth", "odometry")


@dataclass(frozen=True)
class Route:
    """Planar poses ``(N, 3)`` in the map frame, in driving order, and where they came from."""

    poses: F64
    source: str


def is_run_folder(p: Path) -> bool:
    return p.is_dir() and ((p / "trajectory.csv").is_file() or (p / "trajectory.tum").is_file())


def is_log(p: Path) -> bool:
    """A log file or a rosbag2 folder; not a run folder, though ``replay --mcap-out`` leaves a
    run.mcap in it (the run's own output, not the robot's log: no sensors to read)."""
    if p.is_dir():
        return (p / "metadata.yaml").is_file() or (
            not is_run_folder(p) and (any(p.glob("*.mcap")) or any(p.glob("*.db3"))))
    return p.suffix.lower() in LOG_SUFFIXES


def read_route(spec: str | Path, source: str = "auto") -> Route:
    """The route in ``spec`` (a log, a run folder, a TUM or CSV file); see the module docstring."""
    if source not in ROUTE_SOURCES:
        raise PlanError(f"route source {source!r} is unknown; expected one of {list(ROUTE_SOURCES)}")
    p = Path(spec)
    if not p.exists():
        raise PlanError(f"route {str(spec)!r} does not exist; expected a log, a run folder, "
                        "a TUM file or a CSV of poses")
    if is_run_folder(p):
        from tagloc_cli.evaluation.run_folder import load_run

        run = load_run(p)
        return Route(np.asarray(run.estimate.poses, np.float64), f"run folder {str(p)!r}")
    if is_log(p):
        return _from_log(p, source)
    if p.is_dir():
        raise PlanError(f"route {str(p)!r} is a folder that is neither a run folder "
                        "(trajectory.csv / .tum) nor a rosbag2 log (metadata.yaml)")
    if p.suffix.lower() == ".csv":
        return _from_csv(p)
    from tagloc_cli.trajectory.tum import read_tum

    return Route(np.asarray(read_tum(p).poses, np.float64), f"TUM file {str(p)!r}")


def _from_log(p: Path, source: str) -> Route:
    """The log's ground truth (``auto``: when it has one), else its odometry, read by the readers
    evaluate and tag-survey use: the ground truth sorted by stamp, the odometry from TF odom ->
    base when the log has no Odometry topic, as replay reads it."""
    from tagloc_cli.evaluation.ground_truth import log_has_ground_truth, read_log_ground_truth
    from tagloc_cli.tags.survey.poses import read_log_odometry

    if source != "odometry":
        if log_has_ground_truth(p, None):
            return Route(read_log_ground_truth(p).poses, f"ground-truth of log {str(p)!r}")
        if source == "ground-truth":
            raise PlanError(f"route log {str(p)!r} has no ground-truth topic; pass "
                            "--route-source odometry or a pose file")
    _, poses, _ = read_log_odometry(p, None)
    return Route(poses, f"odometry of log {str(p)!r}")


_X_NAMES, _Y_NAMES, _YAW_NAMES = ("x", "x_m"), ("y", "y_m"), ("yaw", "yaw_rad")


def _from_csv(p: Path) -> Route:
    text = p.read_text(encoding="utf-8", errors="replace")
    rows = [r for r in csv.reader(io.StringIO(text)) if r and any(c.strip() for c in r)]
    if not rows:
        raise PlanError(f"route {str(p)!r} is empty; expected a header x,y[,yaw] and rows")
    header = [h.strip().lower() for h in rows[0]]

    def column(names: tuple[str, ...]) -> int | None:
        return next((header.index(n) for n in names if n in header), None)

    ix, iy, iyaw = column(_X_NAMES), column(_Y_NAMES), column(_YAW_NAMES)
    if ix is None or iy is None:
        raise PlanError(f"route {str(p)!r} line 1: header {rows[0]} has no x and y columns; "
                        "expected x,y[,yaw] or x_m,y_m[,yaw_rad] (or a run's trajectory.csv)")
    vals = []
    for lineno, row in enumerate(rows[1:], start=2):
        try:
            x, y = float(row[ix]), float(row[iy])
            yaw = float(row[iyaw]) if iyaw is not None else np.nan
        except (ValueError, IndexError):
            raise PlanError(f"route {str(p)!r} line {lineno}: {','.join(row)!r} is not numbers "
                            f"in the columns {','.join(header)}") from None
        if not (np.isfinite(x) and np.isfinite(y)):
            raise PlanError(f"route {str(p)!r} line {lineno}: pose ({x}, {y}) is not finite")
        vals.append((x, y, yaw))
    if not vals:
        raise PlanError(f"route {str(p)!r} has a header but no poses")
    arr = np.asarray(vals, np.float64)
    if iyaw is None:
        arr[:, 2] = _tangent_yaw(arr[:, :2])
    return Route(arr, f"CSV file {str(p)!r}")


def _tangent_yaw(xy: F64) -> F64:
    """Heading along a polyline: each point faces the next one (the last faces as the one before)."""
    if len(xy) < 2:
        return np.zeros(len(xy))
    d = np.diff(xy, axis=0)
    yaw = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([yaw, yaw[-1:]])


def moving_poses(poses: F64, min_step_m: float = 1e-3) -> F64:
    """The poses with standing still removed: each kept pose is ``min_step_m`` from the last."""
    keep = [0]
    last = poses[0, :2]
    for i in range(1, len(poses)):
        if np.hypot(*(poses[i, :2] / 2 - last / 2)) >= min_step_m / 2:  # halves: no overflow
            keep.append(i)
            last = poses[i, :2]
    return poses[keep]


def resample(poses: F64, step_m: float) -> tuple[F64, F64]:
    """Poses at equal arc length ``step_m`` along the route, and their arc lengths ``(N,)``.

    Position is interpolated linearly along the polyline and yaw on the unwrapped angle, so a
    route that turns on the spot keeps its turn (it has no length there, and shows no step).
    """
    if not step_m > 0:
        raise PlanError(f"--step-m must be > 0, got {step_m}")
    moved = moving_poses(poses)
    if len(moved) < 2:
        raise PlanError(f"the route does not move (all {len(poses)} poses within 1 mm); "
                        "expected a route of positive length")
    seg = np.hypot(*np.diff(moved[:, :2], axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(np.floor(s[-1] / step_m + 1e-9)), 1)
    q: F64 = np.arange(n + 1, dtype=np.float64) * step_m
    if s[-1] - n * step_m > 1e-6:
        q = np.concatenate([q, s[-1:]])
    x = np.interp(q, s, moved[:, 0])
    y = np.interp(q, s, moved[:, 1])
    yaw = geo.wrap_angle(np.interp(q, s, np.unwrap(moved[:, 2])))
    return np.column_stack([x, y, yaw]), q


def check_route(poses: F64, occ: OccupancyMap, route_name: str, map_name: str) -> None:
    """Refuse a route that leaves the map, stands on an unmapped cell or crosses an obstacle.

    Consecutive poses are joined by straight segments checked at a quarter of a cell, so a
    route whose samples are 1 m apart still cannot jump through a wall.
    """
    if not occ.free.any():
        raise PlanError(f"map {map_name!r} has no free cell; a route needs free space to drive in")
    moved = moving_poses(poses)
    pts = [moved[:1, :2]]
    step = occ.resolution_m / 4
    x0, x1, y0, y1 = occ.world_extent()
    reach = float(np.hypot(x1 - x0, y1 - y0)) + occ.resolution_m  # more than any in-map segment
    for a, b in zip(moved[:-1, :2], moved[1:, :2], strict=True):
        half = b / 2 - a / 2  # halves: no overflow for any finite ends (a route at 1e308 m)
        length = 2 * float(np.hypot(*half))
        if length <= reach:
            k = max(int(np.ceil(length / step)), 1)
            t = (np.arange(1, k + 1) / k)[:, None]
            pts.append(a + t * (b - a))
        else:
            # Longer than the map's diagonal: its far part is off the map, so samples over the
            # first `reach` metres (where the first problem is) and the end point are enough;
            # sampling all of it would take memory without bound.
            u = half / np.hypot(*half)
            d = np.arange(1, int(np.ceil(reach / step)) + 1)[:, None] * step
            pts.append(np.concatenate([a + d * u, b[None]]))
    xy = np.concatenate(pts)
    cells = occ.world_to_cell(xy)
    inside = occ.in_bounds(cells)
    value = np.full(len(xy), OCCUPIED + 1, np.int16)  # off the map: neither free nor a wall
    value[inside] = occ.grid[cells[inside, 1], cells[inside, 0]]
    # The first problem along the route is the one reported (where the user should look).
    bad = np.flatnonzero(value != FREE)
    if bad.size == 0:
        return
    i = int(bad[0])
    at = f"({xy[i, 0]:.2f}, {xy[i, 1]:.2f}) m"
    if not inside[i]:
        x0, x1, y0, y1 = occ.world_extent()
        raise PlanError(f"route {route_name}: leaves map {map_name!r} at {at}; the map covers "
                        f"x {x0:.2f}..{x1:.2f}, y {y0:.2f}..{y1:.2f} m")
    # As nav2 reads a map: exactly 100 is an obstacle, exactly 0 free, anything else unknown.
    what = "crosses a wall (occupied cell)" if value[i] == OCCUPIED else \
        "enters unmapped space (unknown cell)"
    raise PlanError(f"route {route_name}: {what} of map {map_name!r} at {at}; expected a "
                    "route in free space")


__all__ = ["ROUTE_SOURCES", "Route", "check_route", "is_log", "is_run_folder", "moving_poses", "read_route",
           "resample"]
