"""The survey's robot poses: the robot's planar pose in the map frame at each image stamp.

Either the log's ground truth (``GROUND_TRUTH``, taken to be in the map frame) or a ``tagloc
replay`` run folder, whose map -> odom correction is composed with the log's odometry between
filter updates where the run and the log agree on that odometry (:class:`RobotPoses`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli import geometry as geo
from tagloc_cli.errors import EvaluationError, LogError, TaglocError
from tagloc_cli.trajectory import interpolate_planar, sort_by_stamp  # interpolate_planar: also importable from here

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

GROUND_TRUTH = "ground-truth"
NS_PER_S = 1_000_000_000


@dataclass
class RobotPoses:
    """Planar robot poses in the map frame at arbitrary stamps.

    Two ways to get them from a replay run (``kind``):

    - ``"run+odometry"``: the run's map -> odom correction ``C_k = est_k ∘ odom_k⁻¹`` at its
      updates, interpolated at the image stamp, composed with the log's odometry at that stamp:
      ``T_map_base(t) = C(t) ∘ odom(t)``. This is what AMCL's map -> odom TF gives a robot
      between updates, and it keeps the camera's pose right while the robot turns between two
      filter updates (updates come only every 0.25 m / 0.2 rad).
    - ``"run"`` / ``"ground-truth"``: the poses themselves, interpolated (linear in x, y,
      shortest arc in yaw) between samples at most ``max_gap_ns`` apart.
    """

    kind: str
    source: str
    stamps_ns: I64
    poses: F64  # (N, 3) the interpolated quantity: robot pose, or the map->odom correction
    max_gap_ns: int
    odom_stamps_ns: I64 | None = None
    odom_poses: F64 | None = None
    odom_max_gap_ns: int = NS_PER_S // 2
    warnings: list[str] = field(default_factory=list)

    def time_range_ns(self) -> tuple[int, int]:
        lo, hi = int(self.stamps_ns[0]), int(self.stamps_ns[-1])
        if self.odom_stamps_ns is not None and self.odom_stamps_ns.size:
            lo = max(lo, int(self.odom_stamps_ns[0]))
            hi = min(hi, int(self.odom_stamps_ns[-1]))
        return lo, hi

    def describe_range(self) -> str:
        lo, hi = self.time_range_ns()
        return f"{lo / NS_PER_S:.3f}..{hi / NS_PER_S:.3f} s"

    def at(self, stamps_ns: I64) -> tuple[NDArray[np.bool_], F64]:
        """``(valid, poses)``: which stamps the poses cover, and the (N, 3) poses there."""
        st = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        ok, p = interpolate_planar(self.stamps_ns, self.poses, st, self.max_gap_ns)
        if self.odom_stamps_ns is None or self.odom_poses is None:
            return ok, p
        ok_o, odom = interpolate_planar(self.odom_stamps_ns, self.odom_poses, st,
                                        self.odom_max_gap_ns)
        return ok & ok_o, geo.se2_compose(p, odom)


def read_log_odometry(log_path: Path, topic: str | None) -> tuple[I64, F64, str]:
    from tagloc_cli.logs import OdomEvent, open_log
    from tagloc_cli.logs.tf_odometry import odometry_events, resolve_odometry

    topics = {"odom": topic} if topic else None
    stamps: list[int] = []
    poses: list[F64] = []
    with open_log(log_path, topics=topics) as reader:
        tf_odom = resolve_odometry(reader)  # no odom topic: TF odom -> base, as the replay reads it
        name = reader.roles["odom"] if tf_odom is None else tf_odom.describe()
        for ev in odometry_events(reader, {"odom"}, tf_odom):
            if isinstance(ev, OdomEvent):
                stamps.append(int(ev.stamp_ns))
                poses.append(np.asarray(ev.pose, dtype=np.float64))
    if not stamps:
        raise LogError(f"odometry topic {name!r} in {str(log_path)!r} has no messages")
    st, ps = sort_by_stamp(stamps, np.stack(poses))
    return st, ps, name


def ground_truth_poses(log_path: Path | str, topic: str | None = None,
                       max_gap_ns: int = NS_PER_S) -> RobotPoses:
    """The log's ground truth (its ``ground_truth`` role, taken to be in the map frame)."""
    from tagloc_cli.evaluation.api import read_log_ground_truth
    from tagloc_cli.logs import open_log

    log_path = Path(log_path)
    with open_log(log_path, topics={"ground_truth": topic} if topic else None) as reader:
        if "ground_truth" not in reader.roles:
            try:
                reader.topic_for("ground_truth")
            except TaglocError as exc:
                raise LogError(f"{exc}; without ground truth, survey from a replay's poses: "
                               "--poses RUN_DIR") from None
    traj = read_log_ground_truth(log_path, topic)
    return RobotPoses(GROUND_TRUTH, traj.source, traj.stamps_ns, traj.poses, int(max_gap_ns))


def run_poses(run_dir: Path | str, log_path: Path | str, *, max_gap_ns: int = NS_PER_S,
              use_odometry: bool = True) -> RobotPoses:
    """Poses from a ``tagloc replay --out RUN_DIR`` folder (``trajectory.tum``).

    With ``odometry.tum`` in the run and odometry in the log (the topic named in run.json, else
    the log's odom role), the run's map -> odom correction is combined with the log's odometry
    at each stamp (:class:`RobotPoses`); otherwise the run's poses are interpolated.
    """
    from tagloc_cli.trajectory import read_tum

    run = Path(run_dir)
    if not run.exists():
        raise EvaluationError(f"run folder {str(run)!r} does not exist; expected a folder "
                              "written by 'tagloc replay --out' (or --poses ground-truth)")
    if not run.is_dir():
        raise EvaluationError(f"--poses {str(run)!r} is not a folder; expected a run folder "
                              "written by 'tagloc replay --out' (or ground-truth)")
    tum = run / "trajectory.tum"
    if not tum.is_file():
        raise EvaluationError(f"run folder {str(run)!r} has no trajectory.tum; expected a "
                              "folder written by 'tagloc replay --out'")
    est = read_tum(tum)
    warnings: list[str] = []
    info: dict[str, Any] = {}
    rj = run / "run.json"
    if rj.is_file():
        try:
            loaded = json.loads(rj.read_text(encoding="utf-8"))
            info = loaded if isinstance(loaded, dict) else {}
        except (json.JSONDecodeError, UnicodeDecodeError):
            warnings.append(f"{str(rj)!r} is not valid JSON; ignored")
    logged = info.get("log") if isinstance(info.get("log"), dict) else None
    if logged and logged.get("abspath") and \
            Path(str(logged["abspath"])).resolve() != Path(log_path).resolve():
        warnings.append(f"run {str(run)!r} was replayed from {logged['abspath']!r}, not from "
                        f"{str(log_path)!r}; its poses may not belong to these images")
    odo = run / "odometry.tum"
    if use_odometry and odo.is_file():
        try:
            odom_run = read_tum(odo)
        except EvaluationError as exc:
            warnings.append(f"odometry.tum not used: {exc}")
            odom_run = None
        topics = info.get("topics") if isinstance(info.get("topics"), dict) else {}
        odom_topic = topics.get("odom") if isinstance(topics, dict) else None
        if isinstance(topics, dict) and topics.get("odom_from_tf"):
            odom_topic = None  # the run read odometry from TF; so does read_log_odometry
        if odom_run is not None and np.array_equal(odom_run.stamps_ns, est.stamps_ns):
            try:
                o_st, o_ps, o_name = read_log_odometry(Path(log_path), odom_topic or None)
            except TaglocError as exc:
                warnings.append(f"log odometry not used ({exc}); run poses interpolated")
            else:
                # The log's odometry must be the one the run used, else C ∘ odom is nonsense.
                ok, at_updates = interpolate_planar(o_st, o_ps, est.stamps_ns, NS_PER_S // 2)
                d = np.hypot(*(at_updates[ok, :2] - odom_run.poses[ok, :2]).T) if ok.any() \
                    else np.array([np.inf])
                if ok.mean() > 0.5 and float(np.median(d)) < 0.01:
                    corr = geo.se2_compose(est.poses, geo.se2_inverse(odom_run.poses))
                    return RobotPoses("run+odometry", f"{tum} + {log_path}:{o_name}",
                                      est.stamps_ns, corr, 2**62, o_st, o_ps,
                                      NS_PER_S // 2, warnings)
                warnings.append(f"odometry {o_name!r} of the log does not match the run's "
                                "odometry.tum; run poses interpolated instead")
        elif odom_run is not None:
            warnings.append("odometry.tum stamps differ from trajectory.tum; run poses "
                            "interpolated instead")
    return RobotPoses("run", str(tum), est.stamps_ns, est.poses, int(max_gap_ns),
                      warnings=warnings)
