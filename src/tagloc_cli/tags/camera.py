"""Camera model: intrinsics and lens distortion, from a ROS calibration YAML or a CameraInfo.

Pixel convention: ``K`` is in the OpenCV / ROS ``camera_calibration`` convention, where the
centre of pixel column i lies at x = i (``cv2.calibrateCamera``, ``cv2.remap`` and
``cv2.warpPerspective`` all use it). The official AprilTag library reports corners with the
centre of pixel i at i + 0.5; :data:`OFFICIAL_TO_CAMERA_PX` converts between the two and the
pose code applies it before using ``K``.

Distortion models, named as ROS ``sensor_msgs/CameraInfo`` names them:

- ``plumb_bob``: OpenCV's radial-tangential model, ``D = [k1, k2, p1, p2, k3]`` (4, 5, 8, 12
  or 14 coefficients are accepted, as OpenCV accepts them);
- ``rational_polynomial``: the same model with 8 coefficients ``[k1, k2, p1, p2, k3, k4, k5, k6]``;
- ``equidistant``: OpenCV's fisheye model, ``D = [k1, k2, k3, k4]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from tagloc_cli.errors import CameraError

F64 = NDArray[np.float64]

# Add this to an official AprilTag pixel coordinate to get the OpenCV/ROS one.
OFFICIAL_TO_CAMERA_PX = -0.5

DISTORTION_MODELS = ("plumb_bob", "rational_polynomial", "equidistant")
_N_COEFFS: dict[str, tuple[int, ...]] = {
    "plumb_bob": (0, 4, 5, 8, 12, 14),
    "rational_polynomial": (0, 8, 12, 14),
    "equidistant": (0, 4),
}
# Iterate undistortion to convergence: OpenCV's default (5 fixed iterations) leaves errors of
# a pixel or more towards the image corners of a strongly distorted lens.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-9)


@dataclass(frozen=True)
class CameraModel:
    """Pinhole camera with optional lens distortion (``K`` in the OpenCV pixel convention)."""

    K: F64
    D: F64
    distortion_model: str
    width: int
    height: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "K", np.asarray(self.K, dtype=np.float64).reshape(3, 3))
        object.__setattr__(self, "D", np.asarray(self.D, dtype=np.float64).reshape(-1))
        _validate(self, "camera")

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.D != 0.0))

    @classmethod
    def from_camera_info_event(cls, ev: Any, source: str = "camera_info") -> CameraModel:
        """From anything with ``.K`` (9 numbers), ``.D``, ``.distortion_model``, ``.width``,
        ``.height`` (the log reader's CameraInfoEvent, a CameraInfo message turned to numpy).
        """
        try:
            k = np.asarray(ev.K, dtype=np.float64).reshape(-1)
            d = np.asarray(ev.D, dtype=np.float64).reshape(-1)
            model = str(ev.distortion_model or "")
            width, height = int(ev.width), int(ev.height)
        except (AttributeError, TypeError, ValueError) as exc:
            raise CameraError(f"{source}: not a usable CameraInfo ({exc})") from None
        if k.size != 9:
            raise CameraError(f"{source}: K has {k.size} numbers; expected 9 (row-major 3x3)")
        if not model:
            # Drivers without a calibration publish an empty model with no coefficients.
            if np.any(d != 0.0):
                raise CameraError(f"{source}: distortion_model is empty but D = {d.tolist()}")
            model = "plumb_bob"
        return _make(k.reshape(3, 3), d, model, width, height, source)

    def undistort_points(self, px: ArrayLike) -> F64:
        """Distorted pixels ``(N, 2)`` to ideal pinhole pixels ``(N, 2)`` of the same ``K``."""
        pts = np.asarray(px, dtype=np.float64).reshape(-1, 1, 2)
        if pts.shape[0] == 0 or not self.has_distortion:
            return pts.reshape(-1, 2).copy()
        if self.distortion_model == "equidistant":
            out = cv2.fisheye.undistortPoints(pts, self.K, self.D, R=np.eye(3), P=self.K)
        else:
            out = cv2.undistortPoints(
                pts, self.K, self.D, R=np.eye(3), P=self.K, criteria=_UNDISTORT_CRITERIA
            )
        return np.asarray(out, dtype=np.float64).reshape(-1, 2)

    def project(self, points_cam: ArrayLike) -> F64:
        """Points ``(N, 3)`` in the camera optical frame to distorted pixels ``(N, 2)``."""
        p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 1, 3)
        if p.shape[0] == 0:
            return np.zeros((0, 2))
        zero = np.zeros(3)
        if self.distortion_model == "equidistant" and self.has_distortion:
            out, _ = cv2.fisheye.projectPoints(p, zero, zero, self.K, self.D)
        else:
            out, _ = cv2.projectPoints(p, zero, zero, self.K, self.D if self.has_distortion
                                       else None)
        return np.asarray(out, dtype=np.float64).reshape(-1, 2)

    def to_dict(self) -> dict[str, Any]:
        return {
            "image_width": int(self.width),
            "image_height": int(self.height),
            "camera_matrix": {"rows": 3, "cols": 3, "data": [float(v) for v in self.K.ravel()]},
            "distortion_model": self.distortion_model,
            "distortion_coefficients": {
                "rows": 1, "cols": int(self.D.size), "data": [float(v) for v in self.D]
            },
        }


def _validate(cam: CameraModel, source: str) -> None:
    K = cam.K
    if not np.all(np.isfinite(K)) or not np.all(np.isfinite(cam.D)):
        raise CameraError(f"{source}: camera matrix and distortion must be finite numbers")
    if not np.any(K != 0.0):
        raise CameraError(f"{source}: camera matrix is all zeros (an uncalibrated camera); "
                          "expected fx, fy > 0")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CameraError(f"{source}: camera matrix has fx={K[0, 0]}, fy={K[1, 1]}; "
                          "expected fx, fy > 0")
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise CameraError(f"{source}: camera matrix {K.ravel().tolist()} is not of the form "
                          "[fx, s, cx, 0, fy, cy, 0, 0, 1]")
    if cam.distortion_model not in DISTORTION_MODELS:
        raise CameraError(f"{source}: distortion_model {cam.distortion_model!r} unknown; "
                          f"expected one of {list(DISTORTION_MODELS)}")
    allowed = _N_COEFFS[cam.distortion_model]
    if cam.D.size not in allowed:
        raise CameraError(f"{source}: distortion_model {cam.distortion_model!r} takes "
                          f"{' or '.join(str(n) for n in allowed if n)} coefficients, "
                          f"got {cam.D.size}")
    if cam.width <= 0 or cam.height <= 0:
        raise CameraError(f"{source}: image size {cam.width}x{cam.height}; expected positive")


def _make(K: F64, D: F64, model: str, width: int, height: int, source: str) -> CameraModel:
    try:
        return CameraModel(K, D, model, width, height)
    except CameraError as exc:
        # Re-issue with the right source name (CameraModel itself only says "camera").
        msg = str(exc)
        raise CameraError(source + msg[len("camera"):]) from None


def _matrix_entry(data: dict[str, Any], key: str, path: str, n: int | None) -> F64:
    entry = data.get(key)
    if not isinstance(entry, dict) or "data" not in entry:
        raise CameraError(f"camera calibration {path!r}: key {key!r} must be a mapping with "
                          f"'rows', 'cols', 'data'; got {entry!r}")
    raw = entry["data"]
    try:
        arr = np.array([float(v) for v in raw], dtype=np.float64)
    except (TypeError, ValueError):
        raise CameraError(f"camera calibration {path!r}: {key}.data must be a list of numbers, "
                          f"got {raw!r}") from None
    rows, cols = entry.get("rows"), entry.get("cols")
    if isinstance(rows, int) and isinstance(cols, int) and rows * cols != arr.size:
        raise CameraError(f"camera calibration {path!r}: {key} says {rows}x{cols} but has "
                          f"{arr.size} numbers")
    if n is not None and arr.size != n:
        raise CameraError(f"camera calibration {path!r}: {key}.data has {arr.size} numbers; "
                          f"expected {n}")
    return arr


def log_camera(reader: Any) -> CameraModel | None:
    """The camera model of a log's first CameraInfo message (its topic named in errors), None
    when the log has no CameraInfo topic."""
    topic = reader.roles.get("camera_info")
    if topic is None:
        return None
    for ev in reader.events(roles={"camera_info"}):
        return CameraModel.from_camera_info_event(ev, f"{topic}")
    return None


def check_image_size(calibration_wh: tuple[int, int], image_wh: tuple[int, int], camera_source: str,
                     images: str) -> None:
    """Refuse a calibration of another size than the images it is used with (CameraError naming
    both sizes and the calibration's source): replay's fused start-up, detect, and inspect (which
    reports the error as a problem). ``images``: where the images are (a topic, a file).

    Intrinsics scale with the resolution: a 320x240 calibration used on 640x480 images puts
    every tag at twice its distance. ROS's image_geometry likewise takes a CameraInfo to be of
    its image (a resized image gets a CameraInfo of its own, or binning); tagloc uses K as given,
    so it refuses rather than rescale a calibration silently."""
    (cal_w, cal_h), (width, height) = (int(v) for v in calibration_wh), (int(v) for v in image_wh)
    if (width, height) == (cal_w, cal_h):
        return
    raise CameraError(f"{camera_source} is of {cal_w}x{cal_h} images, but the images on {images} "
                      f"are {width}x{height}; expected the images' calibration (intrinsics scale "
                      "with the resolution)")


def load_camera_yaml(path: Path | str) -> CameraModel:
    """Read a ROS camera calibration YAML (``camera_calibration`` / ``camera_info_manager``)."""
    p = Path(path)
    where = f"camera calibration {str(p)!r}"
    if p.is_dir():
        raise CameraError(f"{where} is a folder; expected a file")
    if not p.is_file():
        raise CameraError(f"{where} does not exist")
    from tagloc_cli.io_utils import read_yaml  # imports YAML on first use (PERF: `detect` on
    # images needs none: 24 ms of start-up)

    data = read_yaml(p, "camera calibration", CameraError)
    if not isinstance(data, dict):
        raise CameraError(f"{where}: expected a mapping with image_width, image_height, "
                          f"camera_matrix, distortion_coefficients; got {type(data).__name__}")
    for key in ("image_width", "image_height", "camera_matrix"):
        if key not in data:
            raise CameraError(f"{where}: missing key {key!r}")
    try:
        width, height = int(data["image_width"]), int(data["image_height"])
    except (TypeError, ValueError):
        raise CameraError(f"{where}: image_width/image_height must be integers, got "
                          f"{data['image_width']!r}/{data['image_height']!r}") from None
    K = _matrix_entry(data, "camera_matrix", str(p), 9).reshape(3, 3)
    if "distortion_coefficients" in data:
        D = _matrix_entry(data, "distortion_coefficients", str(p), None)
    else:
        D = np.zeros(5)
    model = str(data.get("distortion_model") or "plumb_bob")
    return _make(K, D, model, width, height, where)
