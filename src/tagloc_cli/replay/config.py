"""What a replay is asked to do: the log, map, mode and parameters (ReplayConfig), how the filter
starts (InitialPose), and what a progress report says (ReplayProgress, ProgressFn).

Plain data, no log reading: the CLI, the experiment and the batch build these.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from tagloc_cli.errors import ParamError

#: nav2's default odom_frame_id, and ReplayConfig's (and replay --odom-frame's): an option left
#: at it does not override a parameters file's odom_frame_id (it cannot be told apart from one
#: not given; replay/frames).
DEFAULT_ODOM_FRAME = "odom"

if TYPE_CHECKING:
    from tagloc_cli.diagnostics import Counters
    from tagloc_cli.maps import OccupancyMap


def check_start_pose(pose: np.ndarray, occ_map: OccupancyMap, kind: str, counters: Counters) -> None:
    """Refuse a start outside the map (the filter would run to the end, lost, and say nothing);
    warn for a start on an occupied or unknown cell (a wrong map, origin or frame is likely)."""
    from tagloc_cli.maps import FREE, UNKNOWN

    where = "the first ground-truth pose (--initial-pose gt)" if kind == "gt" else "--initial-pose"
    x, y = float(pose[0]), float(pose[1])
    cell = occ_map.world_to_cell(np.array([x, y]))
    if not bool(occ_map.in_bounds(cell)):
        xmin, xmax, ymin, ymax = occ_map.world_extent()
        raise ParamError(f"{where} ({x:.3f}, {y:.3f}) is outside the map (x {xmin:.3f}..{xmax:.3f}, "
                         f"y {ymin:.3f}..{ymax:.3f} m); expected a start in the map frame")
    value = int(occ_map.grid[int(cell[1]), int(cell[0])])
    if value != FREE:
        what = "unknown" if value == UNKNOWN else "occupied"
        counters.warn_once("start_not_free", f"{where} ({x:.3f}, {y:.3f}) is on an {what} cell of "
                           "the map; check the map, its origin and the pose's frame")


@dataclass
class InitialPose:
    """How the filter starts: a pose with covariance, the first ground-truth pose, or global."""

    kind: str = "pose"  # "pose" | "gt" | "global"
    pose: np.ndarray = field(default_factory=lambda: np.zeros(3))
    # None: the filter parameters' initial_cov_xx / _yy / _aa (nav2: 0.25, 0.25, (pi/12)^2)
    cov_diag: tuple[float, float, float] | None = None
    # Who chose this start and the covariance (run.json says so): an option, a file, a manifest.
    source: str = "given"
    cov_source: str = "given"

    def used(self, pose: np.ndarray | None, cov_diag: tuple[float, float, float] | None,
             pose_from: str) -> dict[str, Any]:
        """What run.json records: the start and covariance the filter actually got, and whence."""
        return {
            "kind": self.kind, "source": self.source,
            "pose": None if pose is None else [float(v) for v in pose], "pose_from": pose_from,
            "cov_diag": None if cov_diag is None else [float(v) for v in cov_diag],
            "cov_from": (None if cov_diag is None else self.cov_source if self.cov_diag is not None
                         else "filter parameters initial_cov_xx, initial_cov_yy, initial_cov_aa"),
        }

    def check(self) -> None:
        """ParamError for a global start given a covariance (it would be dropped: a global start
        is uniform over the map's free space), naming who gave each; every replay passes here."""
        if self.kind == "global" and self.cov_diag is not None:
            raise ParamError(f"a global start ({self.source}) takes no covariance, but "
                             f"{self.cov_source} gave {','.join(f'{v:g}' for v in self.cov_diag)}: a "
                             "global start is uniform over the map's free space; give one or the other")

    @classmethod
    def from_nav2(cls, value: Any, cov_diag: tuple[float, float, float] | None = None) -> InitialPose:
        """nav2's ``initial_pose: {x, y, z, yaw}`` (or a 3-list) from a parameters file."""
        if isinstance(value, dict):
            try:
                vals = [float(value.get("x", 0.0)), float(value.get("y", 0.0)), float(value.get("yaw", 0.0))]
            except (TypeError, ValueError):
                raise ParamError(f"initial_pose: expected numbers x, y, yaw, got {value!r}") from None
        else:
            return cls.parse(",".join(str(v) for v in value), cov_diag)
        return cls("pose", np.array(vals), cov_diag)

    @classmethod
    def parse(cls, text: str | None, cov_diag: tuple[float, float, float] | None = None) -> InitialPose:
        cov = cov_diag
        if text is None or text == "gt":
            return cls("gt", np.zeros(3), cov)
        if text == "global":
            return cls("global", np.zeros(3), cov)
        parts = text.split(",")
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            vals = []
        if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
            raise ParamError(f"--initial-pose: expected 'x,y,yaw', 'gt' or 'global', got {text!r}")
        return cls("pose", np.array(vals), cov)


@dataclass
class ReplayProgress:
    log_time_s: float
    log_duration_s: float
    updates: int
    wall_s: float


@dataclass
class ReplayConfig:
    log_path: Path
    map_path: Path
    mode: str = "amcl"  # "amcl" | "fused"
    params: dict[str, Any] = field(default_factory=dict)  # filter parameters (nav2 names)
    fusion: dict[str, Any] = field(default_factory=dict)  # tag fusion parameters
    tags_path: Path | None = None
    seed: int = 0
    initial: InitialPose = field(default_factory=InitialPose)
    topics: dict[str, str] = field(default_factory=dict)
    camera_info_path: Path | None = None
    camera_frame: str | None = None
    base_frame: str | None = None  # default: the odometry's child frame
    odom_frame: str = DEFAULT_ODOM_FRAME  # odometry from TF odom_frame -> base when the log has no odom topic
    # Longest odometry gap a scan is interpolated across (tf2's buffer length, as nav2 reads odometry).
    odom_max_gap_s: float = 10.0
    mcap_out: bool = False
    # Replay-time errors of the tag pipeline (fusion.degrade.Degradation): a sensitivity study's
    # wrong tag map, calibration and detections; None: the log's own.
    degradation: Any | None = None

    def __post_init__(self) -> None:
        # numpy's generators take seeds >= 0 only; say so here rather than as numpy's ValueError
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ParamError(f"seed must be a non-negative integer, got {self.seed!r}")


ProgressFn = Callable[[ReplayProgress], None]


class ReplaySink(Protocol):
    """What the replay loop streams its updates to as they happen (run.mcap:
    :class:`tagloc_cli.replay.mcap_out.RunMcap`)."""

    def roles(self, available: dict[str, Any]) -> set[str]:
        """Log roles to read besides the loop's own (their events go to :meth:`ground_truth`)."""
        ...

    def start(self, occ_map: Any, tf: Any, roles: dict[str, Any]) -> None: ...

    def ground_truth(self, ev: Any) -> None: ...

    def update(self, rec: Any, scan: Any, amcl: Any, fusion: Any, base_frame: str) -> None: ...
