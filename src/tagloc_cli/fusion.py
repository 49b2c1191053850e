"""Tag fusion: AprilTag fixes into the particle filter (the paper's Algorithm 1, and beyond).

Per filter update (when the odometry gate opens), :class:`TagFusion`:

1. takes the image frames seen since the last update (then clears them), decodes and detects
   only the ones the update needs (``tag_frames``: the newest frame, every frame in the window,
   or every frame as it arrives: the slow path, kept to measure it);
2. estimates each tag's pose in the camera optical frame (IPPE, with a covariance propagated
   from ``tag_sigma_px``), moves it into base_link through the log's TF and computes the robot's
   map pose by eq. 1, ξ_R = ξ_T ⊖ (^Rξ_C ⊕ ^Cξ_T) (:mod:`tagloc_cli.tags.fix`); every tag of a
   frame is used (information-weighted);
3. carries the fix from the image stamp to the scan stamp with the odometry increment between
   them (the robot moved meanwhile);
4. applies it by ``tag_update``:

   - ``resample`` (the paper): a fraction ``tag_resample_fraction`` of the particles is drawn
     anew around the fix from its covariance, inflated by ``tag_single_inflation`` when the frame
     held one tag (the paper's contribution 2); w_slow / w_fast are reset after an injection
     (the paper's conclusion). Not gated, as in the paper.
   - ``weight``: the fix is a measurement; every particle's log-weight gains
     log N(fix; particle, Σ_fix) in the same update as the laser. Gated.
   - ``hybrid``: weights as ``weight`` and injects as ``resample`` only when the filter is lost.

Gating (``weight`` and ``hybrid``): a fix whose Mahalanobis distance to the current estimate
(with the estimate's and the fix's covariances) exceeds ``tag_gate_chi2`` is rejected, so that
a wrong id or a tag moved since the survey cannot drag a converged filter away. The filter
counts as *lost* when nav2's recovery ratio w_fast / w_slow falls below ``tag_lost_ratio`` (only
with recovery_alpha_* set), or when rejected fixes that agree with each other keep coming for
``tag_lost_s`` seconds (at least ``tag_lost_fixes`` frames) with no accepted fix meanwhile. Lost
fixes bypass the gate.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from tagloc_cli import geometry as geo
from tagloc_cli.errors import LogError, ParamError, TaglocError
from tagloc_cli.replay_support import Counters

TAG_UPDATES = ("resample", "weight", "hybrid")
TAG_FRAMES = ("latest", "window", "all")


@dataclass
class FusionParams:
    """Tag-fusion parameters (tagloc names; nav2 has none of these)."""

    tag_update: str = "resample"  # resample (paper) | weight | hybrid
    tag_resample_fraction: float = 0.1  # share of particles drawn around a fix
    tag_single_inflation: float = 4.0  # covariance scale for single-tag frames (paper contrib. 2)
    tag_max_distance_m: float = 6.0  # farther detections are ignored
    tag_max_age_s: float = 0.5  # frames older than this at the update are ignored
    tag_min_decision_margin: float = 0.0  # detections below are ignored (nan margin: kept)
    tag_max_reprojection_px: float = 2.0  # PnP solutions worse than this are ignored
    tag_sigma_px: float = 1.0  # corner pixel noise propagated into the fix covariance
    tag_min_sigma_xy_m: float = 0.02  # floor of the fix's position std (mount, map error)
    tag_min_sigma_yaw_rad: float = 0.01  # floor of the fix's yaw std
    tag_skip_ambiguous: bool = True  # drop fixes whose IPPE solutions are nearly equally good
    tag_frames: str = "latest"  # latest | window | all (detect every frame: the slow path)
    tag_gate_chi2: float = 16.27  # Mahalanobis² gate, 3 dof (99.9 %)
    tag_lost_ratio: float = 0.1  # w_fast / w_slow below this: lost (needs recovery_alpha_*)
    tag_lost_s: float = 1.0  # consistent rejected fixes for this long: lost
    tag_lost_fixes: int = 3  # ... and at least this many frames of them
    tag_detector: str = "opencv"  # opencv | apriltag (pupil-apriltags)
    tag_family: str = ""  # empty: the tag map's family

    @classmethod
    def from_mapping(cls, data: dict[str, Any]) -> FusionParams:
        names = {f.name: f for f in fields(cls)}
        kwargs: dict[str, Any] = {}
        for key, value in data.items():
            if key not in names:
                import difflib

                close = difflib.get_close_matches(key, list(names), n=1)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                raise ParamError(f"unknown tag-fusion parameter {key!r}{hint}")
            default = getattr(cls, key)
            try:
                if isinstance(default, bool):
                    kwargs[key] = _as_bool(value)
                elif isinstance(default, int):
                    kwargs[key] = int(value)
                elif isinstance(default, float):
                    kwargs[key] = float(value)
                else:
                    kwargs[key] = str(value)
            except (TypeError, ValueError):
                raise ParamError(f"tag-fusion parameter {key}: expected {type(default).__name__}, "
                                 f"got {value!r}") from None
        p = cls(**kwargs)
        p.validate()
        return p

    def validate(self) -> None:
        if self.tag_update not in TAG_UPDATES:
            raise ParamError(f"tag_update: expected one of {list(TAG_UPDATES)}, got {self.tag_update!r}")
        if self.tag_frames not in TAG_FRAMES:
            raise ParamError(f"tag_frames: expected one of {list(TAG_FRAMES)}, got {self.tag_frames!r}")
        if not 0.0 < self.tag_resample_fraction <= 1.0:
            raise ParamError(f"tag_resample_fraction: expected a number in (0, 1], got "
                             f"{self.tag_resample_fraction}")
        for name in ("tag_single_inflation", "tag_max_distance_m", "tag_max_age_s", "tag_sigma_px",
                     "tag_gate_chi2", "tag_max_reprojection_px"):
            if not getattr(self, name) > 0:
                raise ParamError(f"{name}: expected a positive number, got {getattr(self, name)}")
        for name in ("tag_min_sigma_xy_m", "tag_min_sigma_yaw_rad", "tag_lost_s", "tag_lost_ratio"):
            if not getattr(self, name) >= 0:
                raise ParamError(f"{name}: expected a non-negative number, got {getattr(self, name)}")
        if self.tag_lost_fixes < 1:
            raise ParamError(f"tag_lost_fixes: expected at least 1, got {self.tag_lost_fixes}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _as_bool(value: Any) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, int | float):
        return bool(value)
    text = str(value).strip().lower()
    if text in ("true", "1", "yes", "on"):
        return True
    if text in ("false", "0", "no", "off"):
        return False
    raise ValueError(value)


def fix_log_likelihood(poses: np.ndarray, fix_pose: np.ndarray, fix_cov: np.ndarray) -> np.ndarray:
    """log N(fix; particle, Σ) for every particle (up to a constant), yaw residual wrapped."""
    d = np.empty_like(poses)
    d[:, 0] = poses[:, 0] - fix_pose[0]
    d[:, 1] = poses[:, 1] - fix_pose[1]
    d[:, 2] = geo.wrap_angle(poses[:, 2] - fix_pose[2])
    info = np.linalg.inv(fix_cov)
    return -0.5 * np.einsum("ni,ij,nj->n", d, info, d)


def mahalanobis2(a: np.ndarray, b: np.ndarray, cov: np.ndarray) -> float:
    d = np.array([a[0] - b[0], a[1] - b[1], float(geo.wrap_angle(a[2] - b[2]))])
    return float(d @ np.linalg.solve(cov, d))


def sample_around(fix_pose: np.ndarray, fix_cov: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` poses drawn from N(fix_pose, fix_cov), yaw wrapped."""
    c = 0.5 * (fix_cov + fix_cov.T)
    w, v = np.linalg.eigh(c)
    a = v * np.sqrt(np.maximum(w, 0.0))
    z = rng.standard_normal((n, 3))
    s = fix_pose[None, :] + z @ a.T
    s[:, 2] = geo.wrap_angle(s[:, 2])
    return s


@dataclass
class _Frame:
    event: Any
    detected: list[Any] | None = None  # fixes, once detected (tag_frames == "all")


class TagFusion:
    """Turns image events into tag fixes and applies them to the filter at each update."""

    def __init__(self, params: FusionParams, tagmap: Any, camera: Any | None, tf: Any,
                 camera_frame: str | None, counters: Counters, image_topic: str) -> None:
        from tagloc_cli.tags.detect import make_detector

        self.p = params
        self.tagmap = tagmap
        self.camera = camera
        self.tf = tf
        self.camera_frame = camera_frame
        self.counters = counters
        self.image_topic = image_topic
        family = params.tag_family or tagmap.family
        self.detector = make_detector(family, params.tag_detector)
        self.tag_poses = {tid: t.T_map_tag for tid, t in tagmap.tags.items()}
        self.frames: deque[_Frame] = deque(maxlen=64)
        self.odom: Any = None
        self.base_frame = "base_link"
        self._T_base_cam: dict[str, np.ndarray] = {}
        self._last_tag_ns: int | None = None
        self._unknown_ids: dict[int, int] = {}
        self._rejected: list[tuple[int, np.ndarray, np.ndarray]] = []  # (stamp, pose, cov)
        self._lost_fix_ns: int | None = None
        self.fixes_log: list[dict[str, Any]] = []
        self.n_detect_frames = 0

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_config(cls, config: Any, reader: Any, tf: Any, occ_map: Any, counters: Counters) -> TagFusion:
        from tagloc_cli.tagmap import load_tagmap
        from tagloc_cli.tags.camera import CameraModel, load_camera_yaml

        params = FusionParams.from_mapping(config.fusion)
        if config.tags_path is None:
            raise ParamError("--mode fused needs --tags TAGMAP.yaml")
        tagmap = load_tagmap(config.tags_path)
        if "image" not in reader.roles:
            raise LogError(f"--mode fused: log {str(config.log_path)!r} has no image topic "
                           f"(sensor_msgs/Image or CompressedImage); topics: {sorted(reader.topics)}")
        camera = None
        if config.camera_info_path is not None:
            camera = load_camera_yaml(config.camera_info_path)
        elif "camera_info" in reader.roles:
            for ev in reader.events(roles={"camera_info"}):
                camera = CameraModel.from_camera_info_event(ev, f"{reader.roles['camera_info']}")
                break
        if camera is None:
            raise LogError(f"--mode fused: log {str(config.log_path)!r} has no CameraInfo; give "
                           "--camera-info FILE (a ROS camera calibration YAML)")
        fusion = cls(params, tagmap, camera, tf, config.camera_frame, counters, reader.roles["image"])
        return fusion

    def roles(self) -> set[str]:
        return {"image"}

    def bind(self, odom_history: Any, base_frame: str) -> None:
        self.odom = odom_history
        self.base_frame = base_frame

    # ------------------------------------------------------------------ events

    def on_event(self, ev: Any) -> None:
        if type(ev).__name__ != "ImageEvent":
            return
        self.counters.add("images")
        frame = _Frame(ev)
        if self.p.tag_frames == "all":
            frame.detected = self._detect(ev)
        self.frames.append(frame)

    def _camera_T(self, ev: Any) -> np.ndarray | None:
        from tagloc_cli.logs.tf import TfError

        cam_frame = self.camera_frame or ev.frame_id
        if cam_frame in self._T_base_cam:
            return self._T_base_cam[cam_frame]
        try:
            T = self.tf.lookup(self.base_frame, cam_frame, int(ev.stamp_ns))
        except TfError as exc:
            if not self._T_base_cam and self.counters.counts.get("image_no_tf", 0) > 20:
                raise LogError(f"--mode fused: no TF from {self.base_frame!r} to the camera frame "
                               f"{cam_frame!r} ({exc}); give --camera-frame") from None
            self.counters.warn_once("image_no_tf", f"no TF from {self.base_frame!r} to camera frame "
                                    f"{cam_frame!r} for some images; skipped")
            return None
        if self.tf.is_static_chain(self.base_frame, cam_frame):
            self._T_base_cam[cam_frame] = T
        return np.asarray(T)

    def _detect(self, ev: Any) -> list[Any]:
        """Decode one frame, detect, and return its usable fixes (pose at the image stamp)."""
        from tagloc_cli.tags.fix import combine_fixes, robot_pose_from_tag
        from tagloc_cli.tags.pose import DegenerateTagError, estimate_tag_pose

        try:
            gray = ev.gray()
        except TaglocError:
            self.counters.warn_once("image_corrupt", f"corrupt frames on {self.image_topic!r} were "
                                    "skipped")
            return []
        self.n_detect_frames += 1
        assert self.camera is not None  # from_config refuses fused mode without intrinsics
        T_base_cam = self._camera_T(ev)
        if T_base_cam is None:
            return []
        dets = self.detector.detect(gray)
        self.counters.add("detections", len(dets))
        fixes = []
        p = self.p
        for det in dets:
            if det.id not in self.tag_poses:
                self._unknown_ids[det.id] = self._unknown_ids.get(det.id, 0) + 1
                self.counters.add("detections_unknown_id")
                continue
            if not math.isnan(det.decision_margin) and det.decision_margin < p.tag_min_decision_margin:
                self.counters.add("detections_low_margin")
                continue
            try:
                est = estimate_tag_pose(det, self.camera, self.tagmap.size_of(det.id), sigma_px=p.tag_sigma_px)
            except DegenerateTagError:
                self.counters.add("detections_degenerate")
                continue
            if est.distance_m > p.tag_max_distance_m:
                self.counters.add("detections_too_far")
                continue
            if est.reprojection_error_px > p.tag_max_reprojection_px:
                self.counters.add("detections_bad_reprojection")
                continue
            if est.ambiguous and p.tag_skip_ambiguous:
                self.counters.add("detections_ambiguous")
                continue
            fixes.append(robot_pose_from_tag(self.tag_poses[det.id], T_base_cam, est, int(ev.stamp_ns)))
        if not fixes:
            return []
        fix = combine_fixes(fixes)
        cov = np.array(fix.cov, dtype=np.float64)
        if len(fixes) == 1:
            cov = cov * p.tag_single_inflation
        # floors: the tag map and the camera mount are not exact, whatever the pixels say
        cov[0, 0] = max(cov[0, 0], p.tag_min_sigma_xy_m ** 2)
        cov[1, 1] = max(cov[1, 1], p.tag_min_sigma_xy_m ** 2)
        cov[2, 2] = max(cov[2, 2], p.tag_min_sigma_yaw_rad ** 2)
        return [(fix, cov)]

    # ------------------------------------------------------------------ per update

    def _fixes_for_update(self, stamp_ns: int, odom_now: np.ndarray) -> list[tuple[Any, np.ndarray, np.ndarray]]:
        """Fixes from the frames since the last update, carried to ``stamp_ns``."""
        max_age_ns = int(self.p.tag_max_age_s * 1e9)
        frames = [f for f in self.frames if 0 <= stamp_ns - int(f.event.stamp_ns) <= max_age_ns]
        later = [f for f in self.frames if int(f.event.stamp_ns) > stamp_ns]
        self.counters.add("images_too_old", len(self.frames) - len(frames) - len(later))
        self.frames = deque(later, maxlen=64)
        if self.p.tag_frames == "latest" and frames:
            frames = frames[-1:]
        out = []
        for f in frames:
            results = f.detected if f.detected is not None else self._detect(f.event)
            for fix, cov in results:
                odom_then = self.odom.at(int(f.event.stamp_ns), 500_000_000) if self.odom is not None else None
                if odom_then is None:
                    self.counters.add("fixes_no_odom")
                    continue
                delta = geo.se2_between(odom_then, odom_now)
                pose_now = geo.se2_compose(fix.pose, delta)
                out.append((fix, pose_now, cov))
        return out

    def before_laser(self, amcl: Any, stamp_ns: int, odom_now: np.ndarray) -> list[int]:
        """Apply the fixes of this update; returns the tag ids used."""
        fixes = self._fixes_for_update(stamp_ns, odom_now)
        if not fixes:
            return []
        used: list[int] = []
        mode = self.p.tag_update
        for fix, pose, cov in fixes:
            if mode == "resample":
                self._inject(amcl, pose, cov)
                accepted = True
            else:
                accepted = self._gate(amcl, stamp_ns, pose, cov)
                if accepted:
                    amcl.correct(fix_log_likelihood(amcl.filter.poses, pose, cov))
                    self.counters.add("fixes_weighted")
                    if mode == "hybrid" and self._lost(amcl):
                        self._inject(amcl, pose, cov)
            self.fixes_log.append({"stamp_ns": int(stamp_ns), "tags": list(fix.tag_ids),
                                   "pose": [round(float(v), 4) for v in pose],
                                   "accepted": bool(accepted)})
            if accepted:
                used.extend(int(t) for t in fix.tag_ids)
                self._last_tag_ns = stamp_ns
        return sorted(set(used))

    def after_laser(self, amcl: Any, stamp_ns: int) -> None:
        return None

    def _inject(self, amcl: Any, pose: np.ndarray, cov: np.ndarray) -> None:
        n = max(1, round(self.p.tag_resample_fraction * amcl.filter.n))
        amcl.filter.inject(sample_around(pose, cov, n, amcl.rng))
        amcl.filter.reset_recovery()
        self.counters.add("fixes_injected")

    def _lost(self, amcl: Any) -> bool:
        # nav2's w_diff = max(0, 1 - w_fast / w_slow); it stays 0 unless recovery_alpha_* are set
        return bool(amcl.filter.w_diff > 1.0 - self.p.tag_lost_ratio)

    def _gate(self, amcl: Any, stamp_ns: int, pose: np.ndarray, cov: np.ndarray) -> bool:
        est = amcl.estimate()
        d2 = mahalanobis2(pose, est.pose, np.asarray(est.cov) + cov)
        if d2 <= self.p.tag_gate_chi2:
            self._rejected.clear()
            return True
        if self._lost(amcl):
            self.counters.add("fixes_accepted_lost")
            self._rejected.clear()
            return True
        # A run of rejected fixes that agree with each other: the filter, not the tag, is wrong.
        self._rejected = [r for r in self._rejected
                          if mahalanobis2(pose, r[1], cov + r[2]) <= self.p.tag_gate_chi2]
        self._rejected.append((stamp_ns, pose, cov))
        span_s = (stamp_ns - self._rejected[0][0]) / 1e9
        if len(self._rejected) >= self.p.tag_lost_fixes and span_s >= self.p.tag_lost_s:
            self.counters.add("lost_by_tags")
            self._rejected.clear()
            if self.p.tag_update == "hybrid":
                self._inject(amcl, pose, cov)
            return True
        self.counters.add("fixes_rejected")
        return False

    def segment(self, stamp_ns: int) -> str:
        if self._last_tag_ns is not None and stamp_ns - self._last_tag_ns <= 3_000_000_000:
            return "tags"
        return "no_tags"

    def stats(self) -> dict[str, Any]:
        return {
            "params": self.p.to_dict(),
            "frames_detected": self.n_detect_frames,
            "unknown_tag_ids": {str(k): v for k, v in sorted(self._unknown_ids.items())},
            "fixes": len(self.fixes_log),
            "fixes_accepted": sum(1 for f in self.fixes_log if f["accepted"]),
            "fix_log": self.fixes_log,
        }
