"""Simulator configuration: one dataclass per sensor, all fields settable by dotted name.

``SimConfig`` holds everything a run needs; ``apply_overrides(cfg, ["laser.noise_std_m=0.02"])``
and ``config_from_dict`` set any field (the CLI's ``--set`` and ``--config``), with the value
converted to the field's type. ``validate()`` names the offending field and value.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from typing import Any

from tagloc_cli.errors import ParamError
from tagloc_cli.logs.typestores import WRITE_FORMATS

NO_RETURN_ENCODINGS = ("inf", "max")
IMAGE_FORMATS = ("jpeg", "png", "raw")


#: The most beams a simulated scan may have (fov / step): 10x a 0.1-degree 360-degree laser; a
#: step of 1e-9 deg (a slip) would ask for 2.7e11 rays per scan.
MAX_SIM_BEAMS = 36_000


@dataclass
class LaserConfig:
    rate_hz: float = 10.0
    range_max_m: float = 20.0
    range_min_m: float = 0.05
    fov_deg: float = 270.0  # 360 gives a full turn without a duplicated beam
    step_deg: float = 0.5
    noise_std_m: float = 0.01  # Gaussian range noise
    dropout_prob: float = 0.005  # beams that return nothing
    no_return: str = "inf"  # how beams without return are written: "inf" (REP-117) or "max"
    mount_x_m: float = 0.20
    mount_y_m: float = 0.0
    mount_z_m: float = 0.20
    mount_yaw_deg: float = 0.0
    frame_id: str = "laser"
    topic: str = "/scan"
    latency_ms: float = 5.0  # record time after the header stamp
    # Degradation: beams that read exactly range_max although something is in range (dark or
    # glossy surfaces, a driver's error code), written as range_max whatever ``no_return`` says.
    max_range_prob: float = 0.0
    # Degradation: the scanner sits turned by this much more than the TF (mount_yaw_deg) says,
    # a mount calibration error that biases every laser-only heading estimate by as much.
    mount_yaw_error_deg: float = 0.0


@dataclass
class OdomConfig:
    """Differential-drive odometry with random and systematic errors.

    Random error is a random walk: each increment gets Gaussian noise whose VARIANCE grows
    linearly with the increment (AMCL's alpha1..4 roles; see odometry.py for the departure).
    Systematic error: the wheel radii and the track width the odometry assumes are off by
    the given scale factors, so the pose drifts consistently (distance and heading).
    """

    rate_hz: float = 30.0
    alpha1_rad2_per_rad: float = 2e-4  # rotation noise from rotation
    alpha2_rad2_per_m: float = 2e-5  # rotation noise from translation
    alpha3_m2_per_m: float = 2e-4  # translation noise from translation
    alpha4_m2_per_rad: float = 1e-4  # translation noise from rotation
    left_wheel_scale: float = 1.0098  # measured / true wheel travel
    right_wheel_scale: float = 1.0102
    track_scale: float = 1.01  # assumed / true track width
    track_m: float = 0.40
    topic: str = "/odom"
    frame_id: str = "odom"
    publish_tf: bool = True
    latency_ms: float = 2.0
    # Degradations (odometry.py): a heading drift per metre travelled (a caster pulling the robot
    # to one side, a warm gyro fused into the odometry), and wheel slip episodes (Poisson, per
    # second of the run) during which one wheel's encoder reports slip_fraction more travel
    # than the ground saw.
    heading_drift_rad_per_m: float = 0.0
    slip_rate_hz: float = 0.0
    slip_duration_s: float = 0.5
    slip_fraction: float = 0.2

    def zero_noise(self) -> OdomConfig:
        """A copy with every random and systematic error off (odometry == ground truth)."""
        return dataclasses.replace(
            self, alpha1_rad2_per_rad=0.0, alpha2_rad2_per_m=0.0, alpha3_m2_per_m=0.0,
            alpha4_m2_per_rad=0.0, left_wheel_scale=1.0, right_wheel_scale=1.0, track_scale=1.0,
            heading_drift_rad_per_m=0.0, slip_rate_hz=0.0)


@dataclass
class CameraConfig:
    rate_hz: float = 5.0  # 0 turns the camera off
    width: int = 640
    height: int = 480
    hfov_deg: float = 80.0
    # plumb_bob k1, k2, p1, p2, k3; all zero = no distortion
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    mount_x_m: float = 0.15
    mount_y_m: float = 0.05
    mount_z_m: float = 0.45
    mount_yaw_deg: float = 30.0  # towards the left; see worlds.py for why
    mount_pitch_deg: float = -5.0  # ROS convention: positive looks down, negative up
    image_format: str = "jpeg"  # jpeg / png -> CompressedImage, raw -> Image (mono8)
    jpeg_quality: int = 80
    noise_std: float = 2.0  # grey levels
    blur_sigma_px: float = 0.0
    max_tag_distance_m: float = 20.0
    tag_margin_cells: float = 1.0  # white paper around the black border (official: 1 cell)
    topic_prefix: str = "/camera"
    link_frame_id: str = "camera_link"
    frame_id: str = "camera_optical_frame"
    latency_ms: float = 30.0
    # recorded detections (sim.detections): "none", apriltag_msgs / isaac_ros (ROS2 formats),
    # apriltag_ros (ROS1 formats); written on {topic_prefix}/detections beside the images
    detections: str = "none"
    images: bool = True  # False: detections (and camera_info) only, no image topic
    # What the official library (quad_decimate 1) does on these frames, measured against the
    # true corners on corridor_low: 0.1 px RMS per axis, tags found down to a 6 px side.
    detection_sigma_px: float = 0.1
    detection_min_side_px: float = 6.0
    # Degradations (run.py, camera.py): the exposure's length, over which the robot's motion
    # blurs the image (rendered at sub-frame poses and averaged); a per-frame exposure gain
    # error (std of the gain, a fraction); the camera clock running ahead of the laser's
    # (the header says t + offset for an image taken at t); frames lost by the driver.
    motion_blur_exposure_ms: float = 0.0
    exposure_noise: float = 0.0
    clock_offset_ms: float = 0.0
    frame_drop_prob: float = 0.0


@dataclass
class GroundTruthConfig:
    rate_hz: float = 50.0
    topic: str = "/ground_truth"


@dataclass
class SimConfig:
    world: str = "corridor"
    seed: int = 0
    duration_s: float | None = None  # None: the scripted path's own length
    speed_mps: float = 0.5
    kidnap_s: float | None = None
    start_time_s: float = 1_700_000_000.0  # header stamp of the first message
    format: str = "ros1"
    ros1_compression: str | None = None  # "lz4" / "bz2" chunks for the ros1 format
    base_frame: str = "base_link"
    laser: LaserConfig = field(default_factory=LaserConfig)
    odom: OdomConfig = field(default_factory=OdomConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    ground_truth: GroundTruthConfig = field(default_factory=GroundTruthConfig)

    def validate(self) -> None:
        def positive(name: str, v: float) -> None:
            if not (math.isfinite(v) and v > 0):
                raise ParamError(f"{name} must be a positive number, got {v!r}")

        def nonneg(name: str, v: float) -> None:
            if not (math.isfinite(v) and v >= 0):
                raise ParamError(f"{name} must be >= 0, got {v!r}")

        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ParamError(f"seed must be a non-negative integer, got {self.seed!r}")
        if self.format not in WRITE_FORMATS:
            raise ParamError(f"format must be one of {sorted(WRITE_FORMATS)}, got {self.format!r}")
        if self.duration_s is not None:
            positive("duration_s", self.duration_s)
        positive("speed_mps", self.speed_mps)
        if self.speed_mps > 3.0:
            raise ParamError(f"speed_mps must be <= 3 m/s for an indoor robot, got {self.speed_mps}")
        if self.kidnap_s is not None:
            positive("kidnap_s", self.kidnap_s)
        nonneg("start_time_s", self.start_time_s)
        if self.ros1_compression not in (None, "lz4", "bz2"):
            raise ParamError(f"ros1_compression must be lz4, bz2 or empty, got "
                             f"{self.ros1_compression!r}")
        cam = self.camera
        if cam.detections != "none":
            from tagloc_cli.logs.typestores import ROS1_FORMATS
            from tagloc_cli.sim.detections import check_kind

            check_kind(cam.detections, self.format in ROS1_FORMATS)
        elif not cam.images and cam.rate_hz > 0:
            raise ParamError("camera.images false needs camera.detections (a detections topic "
                             "instead of the images)")
        nonneg("camera.detection_sigma_px", cam.detection_sigma_px)
        la = self.laser
        positive("laser.rate_hz", la.rate_hz)
        positive("laser.range_max_m", la.range_max_m)
        nonneg("laser.range_min_m", la.range_min_m)
        if la.range_min_m >= la.range_max_m:
            raise ParamError(f"laser.range_min_m ({la.range_min_m}) must be below "
                             f"laser.range_max_m ({la.range_max_m})")
        positive("laser.fov_deg", la.fov_deg)
        if la.fov_deg > 360:
            raise ParamError(f"laser.fov_deg must be <= 360, got {la.fov_deg}")
        positive("laser.step_deg", la.step_deg)
        if la.step_deg > la.fov_deg:
            raise ParamError(f"laser.step_deg ({la.step_deg}) must not exceed laser.fov_deg")
        if la.fov_deg / la.step_deg > MAX_SIM_BEAMS:  # every beam is cast: memory and time
            raise ParamError(f"laser.step_deg {la.step_deg:g} gives {la.fov_deg / la.step_deg:.3g} "
                             f"beams over {la.fov_deg:g} deg; expected at most {MAX_SIM_BEAMS}")
        nonneg("laser.noise_std_m", la.noise_std_m)
        if not 0 <= la.dropout_prob < 1:
            raise ParamError(f"laser.dropout_prob must be in [0, 1), got {la.dropout_prob!r}")
        if la.no_return not in NO_RETURN_ENCODINGS:
            raise ParamError(f"laser.no_return must be one of {list(NO_RETURN_ENCODINGS)}, got "
                             f"{la.no_return!r}")
        nonneg("laser.latency_ms", la.latency_ms)
        _probability("laser.max_range_prob", la.max_range_prob)
        if not (math.isfinite(la.mount_yaw_error_deg) and abs(la.mount_yaw_error_deg) <= 30):
            raise ParamError(f"laser.mount_yaw_error_deg must be within +-30, got "
                             f"{la.mount_yaw_error_deg!r}")
        od = self.odom
        positive("odom.rate_hz", od.rate_hz)
        for name in ("alpha1_rad2_per_rad", "alpha2_rad2_per_m", "alpha3_m2_per_m",
                     "alpha4_m2_per_rad", "latency_ms"):
            nonneg(f"odom.{name}", getattr(od, name))
        for name in ("left_wheel_scale", "right_wheel_scale", "track_scale", "track_m"):
            positive(f"odom.{name}", getattr(od, name))
        if not (math.isfinite(od.heading_drift_rad_per_m) and abs(od.heading_drift_rad_per_m) <= 0.5):
            raise ParamError(f"odom.heading_drift_rad_per_m must be within +-0.5 rad/m, got "
                             f"{od.heading_drift_rad_per_m!r}")
        nonneg("odom.slip_rate_hz", od.slip_rate_hz)
        positive("odom.slip_duration_s", od.slip_duration_s)
        if not (math.isfinite(od.slip_fraction) and -1 < od.slip_fraction <= 5):
            raise ParamError(f"odom.slip_fraction must be in (-1, 5], got {od.slip_fraction!r}")
        ca = self.camera
        nonneg("camera.rate_hz", ca.rate_hz)
        if ca.width < 16 or ca.height < 16:
            raise ParamError(f"camera size must be at least 16x16, got {ca.width}x{ca.height}")
        if not 10 <= ca.hfov_deg <= 150:
            raise ParamError(f"camera.hfov_deg must be in [10, 150], got {ca.hfov_deg}")
        if len(ca.distortion) != 5:
            raise ParamError(f"camera.distortion must be 5 numbers k1,k2,p1,p2,k3, got "
                             f"{ca.distortion!r}")
        if ca.image_format not in IMAGE_FORMATS:
            raise ParamError(f"camera.image_format must be one of {list(IMAGE_FORMATS)}, got "
                             f"{ca.image_format!r}")
        if not 1 <= ca.jpeg_quality <= 100:
            raise ParamError(f"camera.jpeg_quality must be in [1, 100], got {ca.jpeg_quality}")
        nonneg("camera.noise_std", ca.noise_std)
        nonneg("camera.blur_sigma_px", ca.blur_sigma_px)
        positive("camera.max_tag_distance_m", ca.max_tag_distance_m)
        nonneg("camera.tag_margin_cells", ca.tag_margin_cells)
        if ca.mount_z_m <= 0:
            raise ParamError(f"camera.mount_z_m must be above the floor (> 0), got {ca.mount_z_m}")
        if abs(ca.mount_pitch_deg) > 60:
            raise ParamError(f"camera.mount_pitch_deg must be within +-60, got "
                             f"{ca.mount_pitch_deg}")
        nonneg("camera.latency_ms", ca.latency_ms)
        nonneg("camera.motion_blur_exposure_ms", ca.motion_blur_exposure_ms)
        if ca.rate_hz > 0 and ca.motion_blur_exposure_ms > 1000.0 / ca.rate_hz:
            raise ParamError(f"camera.motion_blur_exposure_ms ({ca.motion_blur_exposure_ms}) must "
                             f"not exceed the frame period ({1000.0 / ca.rate_hz:g} ms)")
        if not (math.isfinite(ca.exposure_noise) and 0 <= ca.exposure_noise <= 1):
            raise ParamError(f"camera.exposure_noise must be in [0, 1], got {ca.exposure_noise!r}")
        if not (math.isfinite(ca.clock_offset_ms) and abs(ca.clock_offset_ms) <= 10_000):
            raise ParamError(f"camera.clock_offset_ms must be within +-10000 ms, got "
                             f"{ca.clock_offset_ms!r}")
        _probability("camera.frame_drop_prob", ca.frame_drop_prob, upper_open=True)
        positive("ground_truth.rate_hz", self.ground_truth.rate_hz)


def _probability(name: str, v: float, upper_open: bool = False) -> None:
    ok = math.isfinite(v) and v >= 0 and (v < 1 if upper_open else v <= 1)
    if not ok:
        raise ParamError(f"{name} must be a probability in [0, 1{')' if upper_open else ']'}, "
                         f"got {v!r}")


# --------------------------------------------------------------------------- overrides


def _convert(value: Any, tp: Any, name: str) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        empty = value is None or (isinstance(value, str)
                                  and value.lower() in ("none", "null", ""))
        if empty and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _convert(value, inner[0], name)
    if origin is tuple:
        if isinstance(value, str):
            value = [v for v in value.replace(" ", "").split(",") if v]
        if not isinstance(value, list | tuple):
            raise ParamError(f"{name}: expected a comma-separated list, got {value!r}")
        args = typing.get_args(tp)
        return tuple(_convert(v, args[0], name) for v in value)
    try:
        if tp is bool:
            if isinstance(value, bool):
                return value
            text = str(value).lower()
            if text in ("1", "true", "yes", "on"):
                return True
            if text in ("0", "false", "no", "off"):
                return False
            raise ValueError(value)
        if tp is int:
            if isinstance(value, float) and not value.is_integer():
                raise ValueError(value)
            return int(value)
        if tp is float:
            return float(value)
        if tp is str:
            return str(value)
    except (TypeError, ValueError):
        raise ParamError(f"{name}: expected {getattr(tp, '__name__', tp)}, got {value!r}") from None
    raise ParamError(f"{name}: cannot set a field of type {tp!r}")


def _fields(obj: Any) -> dict[str, Any]:
    hints = typing.get_type_hints(type(obj))
    return {f.name: hints[f.name] for f in dataclasses.fields(obj)}


def set_field(cfg: SimConfig, dotted: str, value: Any) -> None:
    """Set ``cfg.<dotted>`` (e.g. ``laser.noise_std_m``) to ``value`` converted to its type."""
    parts = dotted.strip().split(".")
    obj: Any = cfg
    for i, part in enumerate(parts):
        fields = _fields(obj)
        if part not in fields:
            where = ".".join(parts[:i]) or "the simulator config"
            raise ParamError(f"unknown setting {dotted!r}: {part!r} not in {where}; "
                             f"known: {sorted(fields)}")
        if i == len(parts) - 1:
            if dataclasses.is_dataclass(getattr(obj, part)):
                raise ParamError(f"setting {dotted!r} is a group; set one of its fields, e.g. "
                                 f"{dotted}.{sorted(_fields(getattr(obj, part)))[0]}")
            setattr(obj, part, _convert(value, fields[part], dotted))
        else:
            obj = getattr(obj, part)
            if not dataclasses.is_dataclass(obj):
                raise ParamError(f"unknown setting {dotted!r}: {part!r} has no fields")


def apply_overrides(cfg: SimConfig, items: list[str]) -> SimConfig:
    """Apply ``key=value`` strings (dotted keys) to ``cfg`` in place; returns ``cfg``."""
    for item in items:
        if "=" not in item:
            raise ParamError(f"setting {item!r} must look like key=value, e.g. laser.noise_std_m=0.02")
        key, value = item.split("=", 1)
        set_field(cfg, key, value)
    return cfg


def config_from_dict(data: Any, source: str = "<config>", base: SimConfig | None = None) -> SimConfig:
    """A config from a nested mapping (a YAML file's content) over ``base`` or the defaults."""
    cfg = base if base is not None else SimConfig()
    if not isinstance(data, dict):
        raise ParamError(f"{source}: expected a mapping of settings, got {type(data).__name__}")

    def walk(prefix: str, d: dict[str, Any]) -> None:
        for k, v in d.items():
            key = f"{prefix}{k}"
            if isinstance(v, dict):
                walk(key + ".", v)
            else:
                set_field(cfg, key, v)

    walk("", data)
    return cfg


def config_to_dict(cfg: SimConfig) -> dict[str, Any]:
    def conv(v: Any) -> Any:
        if isinstance(v, tuple):
            return [conv(x) for x in v]
        return v

    def rec(obj: Any) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            out[f.name] = rec(v) if dataclasses.is_dataclass(v) else conv(v)
        return out

    return rec(cfg)
