"""Tag survey: the tag map (where each AprilTag hangs in the map) from a log and robot poses.

For every image with detections, one tag pose in the map per sighting::

    T_map_tag = T_map_base(stamp) · T_base_cam · T_cam_tag

- ``T_map_base``: the robot's planar pose at the image stamp, lifted to 3D with z = 0, either
  interpolated from the log's ground truth (``poses="ground-truth"``) or taken from a
  ``tagloc replay`` run folder (``poses=RUN_DIR``; see :class:`RobotPoses`);
- ``T_base_cam``: the camera mount from the log's TF (base frame -> the image's frame_id);
- ``T_cam_tag``: PnP on the detected corners (``tags.pose``), the official tag frame.

Per tag id the sightings are aggregated robustly (:func:`aggregate_sightings`): sightings
with a large PnP reprojection error are dropped; the planar-ambiguous ones take whichever of
their two PnP solutions agrees with the others; sightings far from the median position or
rotation are dropped; positions are averaged and rotations take their chordal L2 mean (SVD
projection of the summed matrices onto SO(3)), both weighted by the inverse of each
sighting's PnP variance (a tag's depth error grows with the square of its distance).

The mean is then polished (:func:`refine_tag_pose`) by a joint least-squares fit of the tag's
6-DoF map pose to the corners of all its kept sightings (robot poses and extrinsics fixed).
Measured on the simulated corridor log with ground-truth poses (benchmarks/survey_accuracy.py)
this cut the worst position error from 1.6 cm to 0.3 cm and the worst rotation error from
3.5° to 1.5°. The fit is only kept when its corner RMS stays below ``max_refine_rms_px``:
with robot poses that disagree between images (a laser-only replay) no single tag pose fits
the corners, and the fit tilts the tag to share the disagreement out (up to 12° there), so
the robust mean is kept. Finally a tag can be snapped onto the nearest wall of an occupancy
map (:func:`snap_to_wall`).

A tag's *yaw* here is the direction its printed face looks at (its outward normal in the map
plane), the angle :func:`tagloc_cli.tagmap.wall_tag_orientation` takes.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli import geometry as geo
from tagloc_cli.errors import EvaluationError, LogError, MapError, ParamError, TaglocError
from tagloc_cli.tagmap import TagMap, TagPose
from tagloc_cli.tags.camera import OFFICIAL_TO_CAMERA_PX, CameraModel
from tagloc_cli.tags.detect import TagDetector, detect_inputs, make_detector
from tagloc_cli.tags.pose import (
    DegenerateTagError,
    TagPoseEstimate,
    estimate_tag_pose,
    so3_exp,
    tag_object_points,
)
from tagloc_cli.trajectory import interpolate_planar, sort_by_stamp  # interpolate_planar: also importable from here

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

GROUND_TRUTH = "ground-truth"
NS_PER_S = 1_000_000_000

#: Progress callback: (frames read so far, frames in the log or None when unknown).
Progress = Callable[[int, int | None], None]


# =========================================================================== robot poses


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


def _read_log_odometry(log_path: Path, topic: str | None) -> tuple[I64, F64, str]:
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
            odom_topic = None  # the run read odometry from TF; so does _read_log_odometry
        if odom_run is not None and np.array_equal(odom_run.stamps_ns, est.stamps_ns):
            try:
                o_st, o_ps, o_name = _read_log_odometry(Path(log_path), odom_topic or None)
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


# =========================================================================== sightings


@dataclass
class Sighting:
    """One detection of one tag, with everything needed to place it in the map."""

    tag_id: int
    stamp_ns: int
    size_m: float
    T_map_cam: F64  # (4, 4)
    T_map_tag: F64  # (4, 4) from the chosen PnP solution
    alt_T_map_tag: F64  # (4, 4) from the other IPPE solution
    ambiguous: bool
    reprojection_error_px: float
    distance_m: float
    K: F64  # (3, 3) the camera matrix (OpenCV pixel convention)
    corners_ideal_px: F64  # (4, 2) undistorted corners in K's pixel convention
    var_position_m2: float = 1.0  # trace of the PnP position covariance (1 px corner noise)
    var_rotation_rad2: float = 1.0  # trace of the PnP rotation covariance


def make_sighting(est: TagPoseEstimate, corners_px: F64, camera: CameraModel, T_map_cam: F64,
                  stamp_ns: int) -> Sighting:
    """The map-frame sighting of a PnP estimate (``corners_px`` official convention)."""
    und = camera.undistort_points(np.asarray(corners_px, dtype=np.float64).reshape(4, 2)
                                  + OFFICIAL_TO_CAMERA_PX)
    return Sighting(
        tag_id=int(est.tag_id), stamp_ns=int(stamp_ns), size_m=float(est.size_m),
        T_map_cam=T_map_cam, T_map_tag=T_map_cam @ est.T_cam_tag,
        alt_T_map_tag=T_map_cam @ est.alt_T_cam_tag, ambiguous=bool(est.ambiguous),
        reprojection_error_px=float(est.reprojection_error_px), distance_m=est.distance_m,
        K=camera.K.copy(), corners_ideal_px=und,
        var_position_m2=float(np.trace(est.cov_cam_tag[:3, :3]) / est.sigma_px**2),
        var_rotation_rad2=float(np.trace(est.cov_cam_tag[3:, 3:]) / est.sigma_px**2),
    )


# =========================================================================== aggregation


def chordal_mean_rotation(rotations: F64, weights: F64 | None = None) -> F64:
    """The rotation closest (Frobenius) to the (weighted) mean of rotation matrices (N, 3, 3).

    The chordal L2 mean: project ``sum w_i R_i`` onto SO(3) with an SVD (det fixed to +1).
    """
    r = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    w = np.ones(r.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64)
    m = np.einsum("n,nij->ij", w, r)
    u, _s, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    return np.asarray(u @ np.diag([1.0, 1.0, d]) @ vt, dtype=np.float64)


def facing_yaw(R_map_tag: F64) -> F64:
    """Yaw of the direction the tag's face looks at (−z of the tag frame) in the map plane."""
    r = np.asarray(R_map_tag, dtype=np.float64)
    return np.asarray(np.arctan2(-r[..., 1, 2], -r[..., 0, 2]), dtype=np.float64)


def _angles_to(rotations: F64, ref: F64) -> F64:
    return geo.rotation_angle(np.swapaxes(rotations, -1, -2) @ ref)


def _medoid_rotation(rotations: F64) -> F64:
    """The sample rotation with the smallest summed angle to all others (robust start)."""
    r = rotations
    if r.shape[0] > 400:
        # O(n²) pairs: a strided subset is enough for a starting point.
        r = r[:: math.ceil(r.shape[0] / 400)]
    pair = geo.rotation_angle(np.swapaxes(r[:, None], -1, -2) @ r[None, :])
    return np.asarray(r[int(np.argmin(pair.sum(axis=1)))], dtype=np.float64)


@dataclass
class TagEstimate:
    """The surveyed pose of one tag and how it was obtained."""

    tag_id: int
    size_m: float
    T_map_tag: F64  # (4, 4) final (after refinement and snapping, where done)
    n_sightings: int  # detections with a pose
    n_used: int  # kept after outlier rejection
    n_rejected_reprojection: int
    n_rejected_outlier: int
    n_ambiguous_flipped: int  # ambiguous sightings whose other PnP solution was taken
    # Spreads of the kept sightings about the mean, weighted like the mean (inverse PnP
    # variance), so that they say whether the precise sightings agree:
    std_position_m: float  # weighted RMS 3D distance from the mean
    std_xyz_m: F64  # (3,) weighted per-axis std
    std_yaw_rad: float  # weighted std of the facing yaw
    mean_distance_m: float  # mean camera-to-tag distance of the kept sightings
    mean_reprojection_px: float  # mean PnP RMS error of the kept sightings
    T_map_tag_mean: F64  # (4, 4) the robust mean, before refinement / snapping
    std_position_unweighted_m: float = math.nan  # plain RMS distance from the mean
    std_yaw_unweighted_rad: float = math.nan
    refined: bool = False
    refine_rms_before_px: float = math.nan  # joint corner RMS at the mean
    refine_rms_px: float = math.nan  # joint corner RMS after refinement
    refine_shift_m: float = math.nan
    snap_correction_m: float | None = None  # signed move along the tag normal (+: into wall)
    snap_angle_rad: float | None = None
    wall_offset_m: float | None = None  # distance to the map's wall along the normal
    warnings: list[str] = field(default_factory=list)
    flags: list[str] = field(default_factory=list)  # short forms of the warnings, for tables

    @property
    def position_m(self) -> F64:
        return self.T_map_tag[:3, 3].copy()

    @property
    def yaw_rad(self) -> float:
        return float(facing_yaw(self.T_map_tag[:3, :3]))

    def extra(self) -> dict[str, Any]:
        """Statistics for the tag map's per-tag extra keys (plain YAML types)."""

        def f(v: float | None, nd: int = 6) -> float | None:
            return None if v is None or not math.isfinite(v) else round(float(v), nd)

        d: dict[str, Any] = {
            "sightings": int(self.n_sightings),
            "sightings_used": int(self.n_used),
            "rejected_reprojection": int(self.n_rejected_reprojection),
            "rejected_outlier": int(self.n_rejected_outlier),
            "std_position_m": f(self.std_position_m),
            "std_xyz_m": [f(v) for v in self.std_xyz_m],
            "std_yaw_rad": f(self.std_yaw_rad),
            "std_position_unweighted_m": f(self.std_position_unweighted_m),
            "std_yaw_unweighted_rad": f(self.std_yaw_unweighted_rad),
            "yaw_rad": f(self.yaw_rad),
            "mean_distance_m": f(self.mean_distance_m, 4),
            "mean_reprojection_px": f(self.mean_reprojection_px, 4),
            "refined": bool(self.refined),
        }
        if self.refined:
            d["refine_rms_px"] = f(self.refine_rms_px, 4)
            d["refine_shift_m"] = f(self.refine_shift_m)
        if self.snap_correction_m is not None:
            d["snap_correction_m"] = f(self.snap_correction_m)
            d["snap_angle_rad"] = f(self.snap_angle_rad)
        if self.wall_offset_m is not None:
            d["wall_offset_m"] = f(self.wall_offset_m)
        if self.warnings:
            d["warnings"] = list(self.warnings)
        return d


@dataclass
class AggregateOptions:
    max_reprojection_px: float = 2.0
    outlier_factor: float = 3.0  # x the median distance / angle from the median
    min_outlier_m: float = 0.03  # never reject closer than this to the median position
    min_outlier_rad: float = math.radians(3.0)


def _resolve_ambiguous(sightings: list[Sighting], ref_R: F64) -> tuple[F64, int]:
    """Each sighting's T_map_tag; ambiguous ones take the IPPE solution closer to ``ref_R``."""
    T = np.stack([s.T_map_tag for s in sightings])
    flipped = 0
    for k, s in enumerate(sightings):
        if not s.ambiguous:
            continue
        a = float(geo.rotation_angle(s.T_map_tag[:3, :3].T @ ref_R))
        b = float(geo.rotation_angle(s.alt_T_map_tag[:3, :3].T @ ref_R))
        if b < a:
            T[k] = s.alt_T_map_tag
            flipped += 1
    return T, flipped


def aggregate_sightings(
    sightings: list[Sighting], options: AggregateOptions | None = None
) -> tuple[TagEstimate, list[Sighting]]:
    """Robust aggregate of one tag's sightings (module docstring); needs at least one.

    Returns the estimate and the sightings it kept.
    """
    opt = options or AggregateOptions()
    if not sightings:
        raise ValueError("aggregate_sightings needs at least one sighting")
    tid, size = sightings[0].tag_id, sightings[0].size_m
    n_all = len(sightings)
    reproj = np.array([s.reprojection_error_px for s in sightings])
    good = [s for s, e in zip(sightings, reproj, strict=True) if e <= opt.max_reprojection_px]
    rej_reproj = n_all - len(good)
    warnings: list[str] = []
    flags: list[str] = []
    if not good:
        # Keep the best one rather than nothing: a visible warning beats a missing tag.
        good = [sightings[int(np.argmin(reproj))]]
        rej_reproj = n_all - 1
        warnings.append(f"every sighting had reprojection error > {opt.max_reprojection_px:g} "
                        "px; the best one was used")
        flags.append("reprojection")
    clear = [s for s in good if not s.ambiguous] or good
    ref_R = _medoid_rotation(np.stack([s.T_map_tag[:3, :3] for s in clear]))
    T, flipped = _resolve_ambiguous(good, ref_R)
    pos = T[:, :3, 3]
    rot = T[:, :3, :3]
    med = np.median(pos, axis=0)
    d = np.linalg.norm(pos - med, axis=1)
    ref_R = _medoid_rotation(rot)
    ang = _angles_to(rot, ref_R)
    keep = (d <= max(opt.outlier_factor * float(np.median(d)), opt.min_outlier_m)) & \
        (ang <= max(opt.outlier_factor * float(np.median(ang)), opt.min_outlier_rad))
    if not keep.any():
        keep = d == d.min()
    T, pos, rot = T[keep], pos[keep], rot[keep]
    kept = [s for s, k in zip(good, keep, strict=True) if k]
    # Inverse-variance weights from each sighting's PnP covariance: the depth error of a tag
    # grows with the square of its distance, so one far sighting must not count as much as a
    # close one (the variances are relative: 1 px corner noise for all).
    wp = 1.0 / np.maximum([s.var_position_m2 for s in kept], 1e-18)
    wr = 1.0 / np.maximum([s.var_rotation_rad2 for s in kept], 1e-18)
    wp, wr = wp / wp.sum(), wr / wr.sum()
    mean_p = wp @ pos
    mean_R = chordal_mean_rotation(rot, wr)
    T_mean = geo.se3_from_rt(mean_R, mean_p)
    dev = pos - mean_p
    yaw_dev = geo.wrap_angle(facing_yaw(rot) - float(facing_yaw(mean_R)))
    est = TagEstimate(
        tag_id=tid, size_m=size, T_map_tag=T_mean.copy(), n_sightings=n_all, n_used=len(kept),
        n_rejected_reprojection=rej_reproj, n_rejected_outlier=int((~keep).sum()),
        n_ambiguous_flipped=flipped,
        std_position_m=float(np.sqrt(wp @ np.sum(dev**2, axis=1))),
        std_xyz_m=np.sqrt(wp @ dev**2),
        std_yaw_rad=float(np.sqrt(wr @ yaw_dev**2)),
        std_position_unweighted_m=float(np.sqrt(np.mean(np.sum(dev**2, axis=1)))),
        std_yaw_unweighted_rad=float(np.sqrt(np.mean(yaw_dev**2))),
        mean_distance_m=float(np.mean([s.distance_m for s in kept])),
        mean_reprojection_px=float(np.mean([s.reprojection_error_px for s in kept])),
        T_map_tag_mean=T_mean, warnings=warnings, flags=flags,
    )
    return est, kept


# =========================================================================== refinement


@dataclass
class RefineResult:
    T_map_tag: F64
    rms_before_px: float
    rms_px: float
    iterations: int
    cov: F64  # (6, 6) Gauss-Newton covariance of [δt, δr] (map frame), sigma_px corner noise


def _skew(v: F64) -> F64:
    """[v]× for v (..., 3)."""
    z = np.zeros(v.shape[:-1])
    return np.stack([
        np.stack([z, -v[..., 2], v[..., 1]], axis=-1),
        np.stack([v[..., 2], z, -v[..., 0]], axis=-1),
        np.stack([-v[..., 1], v[..., 0], z], axis=-1),
    ], axis=-2)


class _JointProblem:
    """Corner residuals of one tag pose in all its sightings, vectorized over sightings."""

    def __init__(self, sightings: list[Sighting]) -> None:
        self.obj = tag_object_points(sightings[0].size_m)  # (4, 3)
        T_cam_map = geo.se3_inverse(np.stack([s.T_map_cam for s in sightings]))
        self.Rc = T_cam_map[:, :3, :3]  # (N, 3, 3)
        self.tc = T_cam_map[:, :3, 3]  # (N, 3)
        K = np.stack([s.K for s in sightings])
        self.fx, self.fy = K[:, 0, 0, None], K[:, 1, 1, None]
        self.skew, self.cx, self.cy = K[:, 0, 1, None], K[:, 0, 2, None], K[:, 1, 2, None]
        self.obs = np.stack([s.corners_ideal_px for s in sightings])  # (N, 4, 2)

    def residuals(self, T: F64, jacobian: bool = False) -> tuple[F64, F64 | None, bool]:
        """Residuals (N, 4, 2), Jacobian (N, 4, 2, 6) w.r.t. [δt, δr], all points in front."""
        RX = self.obj @ T[:3, :3].T  # (4, 3) tag corners rotated into the map frame
        Xm = RX + T[:3, 3]
        Xc = np.einsum("nij,kj->nki", self.Rc, Xm) + self.tc[:, None, :]  # (N, 4, 3)
        z = Xc[..., 2]
        front = bool(np.all(z > 1e-6))
        zs = np.where(z > 1e-6, z, 1e-6)
        x, y = Xc[..., 0] / zs, Xc[..., 1] / zs
        u = self.fx * x + self.skew * y + self.cx
        v = self.fy * y + self.cy
        r = np.stack([u, v], axis=-1) - self.obs
        if not jacobian:
            return r, None, front
        # d(u, v)/dXc (N, 4, 2, 3)
        Jp = np.zeros((*z.shape, 2, 3))
        Jp[..., 0, 0] = self.fx / zs
        Jp[..., 0, 1] = self.skew / zs
        Jp[..., 0, 2] = -(self.fx * x + self.skew * y) / zs
        Jp[..., 1, 1] = self.fy / zs
        Jp[..., 1, 2] = -self.fy * y / zs
        # dXc/dδt = Rc; dXc/dδr = -Rc [R X]× (R' = Exp(δr) R, left perturbation in the map).
        dt = np.broadcast_to(self.Rc[:, None], (*z.shape, 3, 3))
        dr = -np.einsum("nij,kjl->nkil", self.Rc, _skew(RX))
        J = np.concatenate([Jp @ dt, Jp @ dr], axis=-1)
        return r, J, front


def _huber(norms: F64, delta: float) -> tuple[float, F64]:
    """Huber cost and IRLS weights of corner residual norms."""
    quad = norms <= delta
    cost = np.where(quad, 0.5 * norms**2, delta * (norms - 0.5 * delta))
    w = np.where(quad, 1.0, delta / np.maximum(norms, 1e-12))
    return float(cost.sum()), w


def _perturb(T: F64, delta: F64) -> F64:
    out = T.copy()
    out[:3, :3] = so3_exp(delta[3:]) @ T[:3, :3]
    out[:3, 3] = T[:3, 3] + delta[:3]
    return out


def refine_tag_pose(
    T_init: F64, sightings: list[Sighting], *, huber_px: float = 1.5, sigma_px: float = 1.0,
    max_iterations: int = 50,
) -> RefineResult:
    """Joint least squares of one tag's 6-DoF map pose over the corners of ``sightings``.

    Minimises the Huber-robust sum of squared corner reprojection errors (ideal pixels, each
    sighting's own camera, robot pose and extrinsics fixed) by Levenberg-Marquardt from
    ``T_init``. Close sightings pin the tag down more than far ones, which a plain average of
    per-image PnP poses cannot do.
    """
    prob = _JointProblem(sightings)
    T = np.asarray(T_init, dtype=np.float64).copy()
    r, J, front = prob.residuals(T, jacobian=True)
    assert J is not None
    norms = np.linalg.norm(r, axis=-1)
    rms0 = float(np.sqrt(np.mean(norms**2)))
    cost, w = _huber(norms, huber_px)
    if not front:
        cost = math.inf
    lam = 1e-3
    it = 0
    converged = False
    delta = np.zeros(6)
    for it in range(1, max_iterations + 1):  # noqa: B007 (used after the loop)
        Jf = J.reshape(-1, 6)
        wf = np.repeat(w.reshape(-1), 2)
        H = Jf.T @ (Jf * wf[:, None])
        g = Jf.T @ (wf * r.reshape(-1))
        step_taken = False
        while lam < 1e10:
            A = H + lam * np.diag(np.maximum(np.diag(H), 1e-12))
            try:
                delta = np.asarray(-np.linalg.solve(A, g), dtype=np.float64)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            T_new = _perturb(T, delta)
            r_new, J_new, front_new = prob.residuals(T_new, jacobian=True)
            assert J_new is not None
            n_new = np.linalg.norm(r_new, axis=-1)
            c_new, w_new = _huber(n_new, huber_px)
            if front_new and c_new <= cost:
                T, r, J, w, norms = T_new, r_new, J_new, w_new, n_new
                converged = cost - c_new <= 1e-12 * max(cost, 1.0)
                cost = c_new
                lam = max(lam / 10.0, 1e-9)
                step_taken = True
                break
            lam *= 10.0
        if not step_taken or converged or float(np.linalg.norm(delta)) < 1e-10:
            break
    Jf = J.reshape(-1, 6)
    wf = np.repeat(w.reshape(-1), 2)
    H = Jf.T @ (Jf * wf[:, None])
    cov = np.asarray(np.linalg.pinv(H) * sigma_px**2, dtype=np.float64)
    return RefineResult(T, rms0, float(np.sqrt(np.mean(norms**2))), it, cov)


# =========================================================================== snapping


@dataclass
class SnapResult:
    T_map_tag: F64
    correction_m: float  # signed move along the tag normal, + into the wall
    angle_rad: float  # rotation applied to make the normal perpendicular to the wall
    wall_direction_known: bool


def _rotation_between(a: F64, b: F64) -> F64:
    """The smallest rotation taking unit vector ``a`` to unit vector ``b``."""
    axis = np.cross(a, b)
    s = float(np.linalg.norm(axis))
    c = float(np.clip(np.dot(a, b), -1.0, 1.0))
    if s < 1e-12:
        return np.eye(3)  # parallel (antiparallel cannot happen: normals are < 90° apart)
    return so3_exp(axis / s * math.atan2(s, c))


def snap_to_wall(
    T_map_tag: F64, occ: Any, *, max_snap_m: float = 0.3, fit_radius_m: float = 0.3,
    max_angle_rad: float = math.radians(20.0),
) -> SnapResult | None:
    """Move a tag along its normal onto the nearest wall surface of an occupancy map.

    The wall surface is the boundary between a non-occupied and an occupied cell crossed by the
    line through the tag along its horizontal normal, the crossing nearest to the tag within
    ``max_snap_m``. Where the occupied cells bordering free space near that point line up
    (a straight wall, found by a principal-axis fit within ``fit_radius_m``), the crossing is
    taken on the fitted wall line and the tag is turned so that its normal is perpendicular to
    the wall (if that turn is below ``max_angle_rad``); at a corner or a curved wall the
    orientation is kept. ``None`` when the tag is not on a vertical surface or no wall is near.
    """
    T = np.asarray(T_map_tag, dtype=np.float64)
    R, p = T[:3, :3], T[:3, 3]
    face = -R[:, 2]
    h = float(np.hypot(face[0], face[1]))
    if h < 0.7:  # the tag is tilted more than ~45° from vertical: not hung on a wall
        return None
    n = face[:2] / h
    res = float(occ.resolution_m)
    step = res / 4.0
    us = np.arange(-max_snap_m, max_snap_m + 0.5 * step, step)

    def occupied(u: F64) -> NDArray[np.bool_]:
        xy = p[:2][None, :] - np.asarray(u, dtype=np.float64).reshape(-1)[:, None] * n
        c = occ.world_to_cell(xy)
        inside = occ.in_bounds(c)
        out = np.zeros(len(xy), dtype=bool)
        out[inside] = occ.occupied[c[inside, 1], c[inside, 0]]
        return out

    o = occupied(us)
    ks = np.flatnonzero(~o[:-1] & o[1:])
    if ks.size == 0:
        return None
    cands = []
    for k in ks:
        lo, hi = float(us[k]), float(us[k + 1])
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            if occupied(np.array([mid]))[0]:
                hi = mid
            else:
                lo = mid
        cands.append(0.5 * (lo + hi))
    u_star = min(cands, key=abs)
    hit = p[:2] - u_star * n
    # Boundary edges near the hit: occupied cells with a free neighbour on the tag's side.
    theta = float(occ.origin[2])
    gx = np.array([math.cos(theta), math.sin(theta)])
    gy = np.array([-math.sin(theta), math.cos(theta)])
    occ_mask = occ.occupied
    free = ~occ_mask
    rows, cols = occ_mask.shape
    c0 = occ.world_to_cell(hit)
    rad = math.ceil(fit_radius_m / res) + 1
    r_lo, r_hi = max(int(c0[1]) - rad, 0), min(int(c0[1]) + rad + 1, rows)
    c_lo, c_hi = max(int(c0[0]) - rad, 0), min(int(c0[0]) + rad + 1, cols)
    pts: list[F64] = []
    for dc, dr, dirv in ((1, 0, gx), (-1, 0, -gx), (0, 1, gy), (0, -1, -gy)):
        if float(np.dot(dirv, n)) <= 0.3:
            continue
        rr, cc = np.mgrid[r_lo:r_hi, c_lo:c_hi]
        nr, nc = rr + dr, cc + dc
        ok = (nr >= 0) & (nr < rows) & (nc >= 0) & (nc < cols)
        sel = np.zeros_like(ok)
        sel[ok] = occ_mask[rr[ok], cc[ok]] & free[nr[ok], nc[ok]]
        if sel.any():
            centres = occ.cell_to_world(np.stack([cc[sel], rr[sel]], axis=-1))
            pts.append(centres + 0.5 * res * dirv)
    R_new = R
    known = False
    if pts:
        P = np.concatenate(pts)
        P = P[np.linalg.norm(P - hit, axis=1) <= fit_radius_m]
        if len(P) >= 3:
            centroid = P.mean(axis=0)
            evals, evecs = np.linalg.eigh(np.cov((P - centroid).T))
            spread = float(np.sqrt(max(evals[1], 0.0)))
            if spread > 0 and evals[0] <= (0.25 * res) ** 2 + 1e-3 * evals[1]:
                d = evecs[:, 1]
                n_wall = np.array([-d[1], d[0]])
                if float(np.dot(n_wall, n)) < 0:
                    n_wall = -n_wall
                ang = math.acos(float(np.clip(np.dot(n_wall, n), -1.0, 1.0)))
                along = float(np.dot(n, n_wall))
                if ang <= max_angle_rad and along > 1e-6:
                    # The crossing on the fitted wall line (not the cell staircase).
                    u_line = float(np.dot(p[:2] - centroid, n_wall)) / along
                    if abs(u_line - u_star) <= res:
                        u_star = u_line
                    z_new = -np.array([n_wall[0], n_wall[1], 0.0])
                    R_new = _rotation_between(R[:, 2], z_new) @ R
                    known = True
    out = T.copy()
    out[:3, :3] = R_new
    out[:2, 3] = p[:2] - u_star * n
    return SnapResult(out, float(u_star), float(geo.rotation_angle(R_new @ R.T)), known)


# =========================================================================== the survey


@dataclass
class SurveyResult:
    """What :func:`survey_tags` found; ``tagmap`` is ready for ``save_tagmap``."""

    tagmap: TagMap
    tags: dict[int, TagEstimate]
    log_path: str
    image_topic: str
    poses_kind: str  # "ground-truth", "run", "run+odometry"
    poses_source: str
    n_frames: int = 0
    n_frames_with_detections: int = 0
    n_frames_no_pose: int = 0  # frames with detections outside the poses' time range
    n_frames_no_camera: int = 0  # frames with detections but no intrinsics
    n_frames_no_tf: int = 0  # frames whose camera mount TF could not be looked up
    n_detections: int = 0
    n_sightings: int = 0
    n_degenerate: int = 0  # detections PnP could not solve
    warnings: list[str] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        return {
            "log": self.log_path, "image_topic": self.image_topic, "poses": self.poses_kind,
            "poses_source": self.poses_source, "frames": self.n_frames,
            "frames_with_detections": self.n_frames_with_detections,
            "frames_without_pose": self.n_frames_no_pose, "detections": self.n_detections,
            "sightings": self.n_sightings, "tags": len(self.tags),
        }


@dataclass
class _Frame:
    stamp_ns: int
    frame_id: str
    camera: CameraModel | None
    detections: list[Any]


def parse_tag_sizes(text: str | None) -> dict[int, float]:
    """``"3=0.16,7=0.25"`` -> ``{3: 0.16, 7: 0.25}`` (ParamError naming the bad item)."""
    out: dict[int, float] = {}
    if not text:
        return out
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        key, sep, value = item.partition("=")
        try:
            if not sep:
                raise ValueError
            tid, size = int(key), float(value)
        except ValueError:
            raise ParamError(f"--tag-sizes item {item!r}: expected ID=METRES, e.g. 3=0.16") from None
        if not (size > 0 and math.isfinite(size)):
            raise ParamError(f"--tag-sizes item {item!r}: size must be a positive number of metres")
        out[tid] = size
    return out


def _positive(name: str, value: float) -> None:
    if not (value > 0 and math.isfinite(value)):
        raise ParamError(f"{name} {value!r}: expected a positive number")


def survey_tags(
    log_path: Path | str,
    poses: Path | str = GROUND_TRUTH,
    *,
    map_path: Path | str | None = None,
    snap_to_map: bool = False,
    family: str = "tag36h11",
    backend: str = "opencv",
    detector: TagDetector | None = None,
    tag_size_m: float = 0.2,
    tag_sizes_m: Mapping[int, float] | None = None,
    image_topic: str | None = None,
    camera: CameraModel | None = None,
    base_frame: str = "base_link",
    ground_truth_topic: str | None = None,
    min_sightings: int = 5,
    max_spread_m: float = 0.05,
    max_spread_yaw_rad: float = math.radians(5.0),
    refine: bool = True,
    max_refine_rms_px: float = 1.5,
    max_gap_s: float = 1.0,
    sigma_px: float = 1.0,
    aggregate: AggregateOptions | None = None,
    max_snap_m: float = 0.3,
    progress: Progress | None = None,
) -> SurveyResult:
    """Survey the tags of ``log_path`` with robot poses from the ground truth or a run folder.

    ``poses`` is ``"ground-truth"`` (the log's ground-truth role, in the map frame) or a
    ``tagloc replay`` run folder. See the module docstring for the method.
    """
    from tagloc_cli.logs import TfError, open_log

    log = Path(log_path)
    if not log.exists():
        raise LogError(f"log {str(log)!r} does not exist")
    _positive("tag size", tag_size_m)
    sizes = dict(tag_sizes_m or {})
    for tid, s in sizes.items():
        _positive(f"tag size of id {tid}", s)
    _positive("max gap (s)", max_gap_s)
    _positive("max refine RMS (px)", max_refine_rms_px)
    _positive("max spread (m)", max_spread_m)
    _positive("max snap distance (m)", max_snap_m)
    if min_sightings < 1:
        raise ParamError(f"min sightings {min_sightings!r}: expected an integer >= 1")
    if snap_to_map and map_path is None:
        raise ParamError("--snap-to-map needs the occupancy map: pass --map MAP.yaml")
    occ = None
    if map_path is not None:
        from tagloc_cli.maps import load_map

        if not Path(map_path).exists():
            raise MapError(f"map {str(map_path)!r} does not exist")
        occ = load_map(map_path)
    max_gap_ns = round(max_gap_s * NS_PER_S)
    if str(poses) == GROUND_TRUTH:
        robot = ground_truth_poses(log, ground_truth_topic, max_gap_ns)
    else:
        robot = run_poses(poses, log, max_gap_ns=max_gap_ns)
    det = detector if detector is not None else make_detector(family, backend)
    warnings = list(robot.warnings)

    with open_log(log, topics={"image": image_topic} if image_topic else None) as reader:
        topic = reader.topic_for("image")
        total = reader.topics[topic].count
        tf = reader.tf_buffer()
        frames: list[_Frame] = []
        n_frames = 0

        def on_frame(_source: str) -> None:
            nonlocal n_frames
            n_frames += 1
            if progress is not None:
                progress(n_frames, total)

        for fd in detect_inputs([log], det, camera=camera, image_topic=topic,
                                sigma_px=sigma_px, progress=on_frame):
            if fd.detections:
                frames.append(_Frame(int(fd.stamp_ns or 0), str(fd.frame_id or ""), fd.camera,
                                     fd.detections))
        result = SurveyResult(TagMap(family=det.family, default_size_m=tag_size_m), {},
                              str(log), topic, robot.kind, robot.source, n_frames=n_frames,
                              n_frames_with_detections=len(frames))
        if not frames:
            raise LogError(
                f"no {det.family} tags detected in {n_frames} frames of image topic {topic!r} "
                f"in {str(log)!r}; wrong --family, or tags too small (under ~15 px) or "
                "blurred?")
        stamps = np.array([f.stamp_ns for f in frames], dtype=np.int64)
        valid, base_poses = robot.at(stamps)
        result.n_frames_no_pose = int((~valid).sum())
        if not valid.any():
            raise EvaluationError(
                f"poses from {robot.source} cover {robot.describe_range()} but none of the "
                f"{len(frames)} frames with detections ({stamps.min() / NS_PER_S:.3f}.."
                f"{stamps.max() / NS_PER_S:.3f} s) fall inside (or within --max-gap "
                f"{max_gap_s:g} s of pose samples); same log and clock?")
        if result.n_frames_no_pose:
            warnings.append(
                f"{result.n_frames_no_pose} of {len(frames)} frames with detections are outside "
                f"the poses' time range ({robot.describe_range()}) or in a gap longer than "
                f"{max_gap_s:g} s; skipped")
        T_map_base = geo.se3_from_se2(base_poses)
        checked: set[str] = set()
        by_tag: dict[int, list[Sighting]] = {}
        for k, fr in enumerate(frames):
            result.n_detections += len(fr.detections)
            if not valid[k]:
                continue
            if fr.camera is None:
                result.n_frames_no_camera += 1
                continue
            if fr.frame_id not in checked:
                if not fr.frame_id:
                    raise LogError(f"images on {topic!r} in {str(log)!r} have an empty "
                                   "frame_id; the camera mount cannot be looked up in TF")
                if not tf.can_transform(base_frame, fr.frame_id):
                    raise LogError(
                        f"no TF from {base_frame!r} to the camera frame {fr.frame_id!r} in "
                        f"{str(log)!r}; frames: {tf.frames()} (choose the robot frame with "
                        "--base-frame)")
                checked.add(fr.frame_id)
            try:
                T_base_cam = tf.lookup(base_frame, fr.frame_id, fr.stamp_ns)
            except TfError:
                result.n_frames_no_tf += 1
                continue
            T_map_cam = T_map_base[k] @ T_base_cam
            for d in fr.detections:
                size = sizes.get(int(d.id), tag_size_m)
                try:
                    pnp = estimate_tag_pose(d, fr.camera, size, sigma_px=sigma_px)
                except DegenerateTagError:
                    result.n_degenerate += 1
                    continue
                by_tag.setdefault(int(d.id), []).append(
                    make_sighting(pnp, d.corners_px, fr.camera, T_map_cam, fr.stamp_ns))
                result.n_sightings += 1
        if not by_tag:
            if result.n_frames_no_camera:
                raise LogError(f"no CameraInfo for image topic {topic!r} in {str(log)!r}; "
                               "pass --camera-info CALIBRATION.yaml")
            raise LogError(f"no tag pose could be computed from the {result.n_detections} "
                           f"detections on {topic!r} in {str(log)!r} (TF or PnP failures)")
        if result.n_frames_no_camera:
            warnings.append(f"{result.n_frames_no_camera} frames with detections had no "
                            "CameraInfo yet; skipped")
        if result.n_frames_no_tf:
            warnings.append(f"{result.n_frames_no_tf} frames: camera mount TF not available "
                            "at their stamp; skipped")
        warnings.extend(reader.stats.warnings)

    inconsistent: list[int] = []
    for tid in sorted(by_tag):
        est, kept = aggregate_sightings(by_tag[tid], aggregate)
        if refine:
            rr = refine_tag_pose(est.T_map_tag, kept, sigma_px=sigma_px)
            shift = float(np.linalg.norm(rr.T_map_tag[:3, 3] - est.T_map_tag[:3, 3]))
            est.refine_rms_before_px, est.refine_rms_px = rr.rms_before_px, rr.rms_px
            est.refine_shift_m = shift
            if rr.rms_px > max_refine_rms_px:
                # The sightings disagree by more than corner noise: the robot poses (or the
                # extrinsics) are off between images. Corners cannot tell which image is
                # wrong, and the fit then tilts the tag to share out the disagreement (12°
                # on the corridor log with laser-only poses); the robust mean is safer.
                inconsistent.append(tid)
            elif shift <= max(3.0 * est.std_position_m, 0.05):
                est.T_map_tag = rr.T_map_tag
                est.refined = True
            else:
                est.warnings.append(f"joint refinement moved the tag {shift:.3f} m from the "
                                    "mean (more than 3x its spread); mean kept")
                est.flags.append("refine")
        if occ is not None:
            snap = snap_to_wall(est.T_map_tag, occ, max_snap_m=max_snap_m)
            if snap is None:
                est.warnings.append(f"no wall of the map within {max_snap_m:g} m along the "
                                    "tag's normal")
                est.flags.append("no wall")
            else:
                est.wall_offset_m = snap.correction_m
                if snap_to_map:
                    est.T_map_tag = snap.T_map_tag
                    est.snap_correction_m = snap.correction_m
                    est.snap_angle_rad = snap.angle_rad
                    if not snap.wall_direction_known:
                        est.warnings.append("wall direction unclear (corner?); orientation "
                                            "kept")
                        est.flags.append("corner")
        if est.n_used < min_sightings:
            est.warnings.append(f"seen {est.n_used} times (< --min-sightings {min_sightings})")
            est.flags.append("few")
        if est.std_position_m > max_spread_m:
            est.warnings.append(f"position spread {est.std_position_m:.3f} m "
                                f"(> --max-spread-m {max_spread_m:g})")
            est.flags.append("spread")
        if est.std_yaw_rad > max_spread_yaw_rad:
            est.warnings.append(f"yaw spread {math.degrees(est.std_yaw_rad):.1f} deg "
                                f"(> {math.degrees(max_spread_yaw_rad):g} deg)")
            est.flags.append("yaw spread")
        result.tags[tid] = est
        t, q = geo.se3_to_tq(est.T_map_tag)
        result.tagmap.tags[tid] = TagPose(tid, est.size_m, t, q, est.extra())
    if inconsistent:
        warnings.append(
            f"joint refinement not used for {len(inconsistent)} of {len(by_tag)} tags "
            f"({', '.join(map(str, inconsistent))}): their sightings disagree by more than "
            f"{max_refine_rms_px:g} px RMS (robot poses inconsistent between images?); "
            "robust mean kept")
    result.warnings = warnings
    return result


def pose_errors(surveyed: TagMap, truth: TagMap) -> dict[int, tuple[float, float]]:
    """``{id: (position error m, rotation error rad)}`` for ids in both maps."""
    out: dict[int, tuple[float, float]] = {}
    for tid in surveyed.ids():
        if tid not in truth.tags:
            continue
        a, b = surveyed.tags[tid].T_map_tag, truth.tags[tid].T_map_tag
        out[tid] = (float(np.linalg.norm(a[:3, 3] - b[:3, 3])),
                    float(geo.rotation_angle(a[:3, :3].T @ b[:3, :3])))
    return out
