"""AprilTag detection with the official library (pupil-apriltags, ``tags.apriltag_lib``, the
default) or OpenCV's ArUco module.

Every detector returns :class:`Detection` objects in the OFFICIAL AprilTag conventions, whatever
the backend:

- corner order p0..p3 = images of the tag points (-1, +1), (+1, +1), (+1, -1), (-1, -1) of the
  official tag frame (x right, y down, z into the tag): bottom-left, bottom-right, top-right,
  top-left of an upright tag, counter-clockwise on screen. This is the order the official
  library (and so apriltag_ros) reports.
- pixel centres: the centre of pixel column i is at x = i + 0.5 (the official library's rule;
  OpenCV's own convention puts it at i).

OpenCV's ``DICT_APRILTAG_*`` bitmaps are the official ones turned by 180°, so OpenCV's corners
c0..c3 are the official p1, p0, p3, p2: ``official = [c1, c0, c3, c2]``.

:func:`detect_inputs` runs a detector over image files and logs and, where intrinsics and the
tag size are known, estimates each tag's pose (``tags.pose``).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from tagloc_cli.errors import CameraError, LogError, ParamError
from tagloc_cli.io_utils import check_input_file
from tagloc_cli.tags.camera import CameraModel, check_image_size
from tagloc_cli.tags.detection import Detection, quad_center  # also imported from here by callers
from tagloc_cli.tags.families import FAMILIES, dictionary
from tagloc_cli.tags.pose import DegenerateTagError, TagPoseEstimate, estimate_tag_pose

F64 = NDArray[np.float64]

BACKENDS = ("apriltag", "opencv")  # the first is the default
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".pgm", ".ppm", ".pnm", ".bmp", ".tif", ".tiff")

# OpenCV corner i -> official corner: official[k] = opencv[_OPENCV_TO_OFFICIAL[k]].
_OPENCV_TO_OFFICIAL = np.array([1, 0, 3, 2])

_REFINEMENTS = {
    "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
    "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
    "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    "none": cv2.aruco.CORNER_REFINE_NONE,
}

def is_convex_ccw(corners_px: F64) -> bool:
    """True when the quad p0..p3 is convex and counter-clockwise on screen (y down)."""
    c = np.asarray(corners_px, dtype=np.float64)
    e = np.roll(c, -1, axis=0) - c
    cross = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
    return bool(np.all(cross < 0))


def as_gray(image: NDArray[Any], source: str = "image") -> NDArray[np.uint8]:
    """A 2-D uint8 greyscale view of ``image`` (BGR / BGRA are converted)."""
    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise ParamError(f"{source}: expected an 8-bit image, got dtype {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    elif img.ndim == 3 and img.shape[2] in (3, 4):
        code = cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        img = cv2.cvtColor(img, code)
    if img.ndim != 2:
        raise ParamError(f"{source}: expected a greyscale or BGR image, got shape {img.shape}")
    return np.ascontiguousarray(img)


class TagDetector:
    """Base of the detector backends: ``detect(gray_uint8) -> list[Detection]``.

    ``min_decision_margin``: detections whose decision margin is below are dropped after
    detection (the official library's confidence; OpenCV reports none, nan, and keeps all).
    """

    backend: str = ""

    def __init__(self, family: str, min_decision_margin: float = 0.0) -> None:
        if family not in FAMILIES:
            raise ParamError(f"unknown tag family {family!r}; known: {sorted(FAMILIES)}")
        if not (min_decision_margin >= 0 and math.isfinite(min_decision_margin)):
            raise ParamError(f"min_decision_margin {min_decision_margin!r}: expected a "
                             "non-negative number")
        self.family = family
        self.min_decision_margin = float(min_decision_margin)

    def detect(self, gray: NDArray[np.uint8]) -> list[Detection]:
        raise NotImplementedError

    def keep_confident(self, dets: list[Detection]) -> list[Detection]:
        m = self.min_decision_margin
        return [d for d in dets if not d.decision_margin < m]  # nan: no margin, kept

    def settings(self) -> dict[str, Any]:
        """The backend and its options, as a run records them."""
        return {"backend": self.backend, "family": self.family,
                "min_decision_margin": self.min_decision_margin}


def _camel(name: str) -> str:
    head, *rest = name.split("_")
    return head + "".join(w[:1].upper() + w[1:] for w in rest)


class OpenCVTagDetector(TagDetector):
    """``cv2.aruco.ArucoDetector`` with the family's dictionary.

    Defaults follow the measurements on real photos (APRILTAG-FACTS): APRILTAG refinement with
    ``perspectiveRemovePixelPerCell=8`` and ``errorCorrectionRate=1.0`` had the best recall of
    the OpenCV settings (0.945 against the official library, vs 0.86 with OpenCV's defaults)
    at the same corner accuracy (0.16 px median) and the same speed (~50 ms per 640x480
    image); NONE/SUBPIX are 7x faster but read corners 5x worse (0.8-1.0 px). Other
    ``DetectorParameters`` fields can be passed in snake_case (``min_marker_perimeter_rate``).
    """

    backend = "opencv"

    def __init__(
        self,
        family: str = "tag36h11",
        corner_refinement: str = "apriltag",
        perspective_remove_pixel_per_cell: int = 8,
        error_correction_rate: float = 1.0,
        min_decision_margin: float = 0.0,
        **params: Any,
    ) -> None:
        super().__init__(family, min_decision_margin)
        if corner_refinement not in _REFINEMENTS:
            raise ParamError(f"corner_refinement {corner_refinement!r} unknown; expected one of "
                             f"{sorted(_REFINEMENTS)}")
        self.corner_refinement = corner_refinement
        p = cv2.aruco.DetectorParameters()
        p.cornerRefinementMethod = _REFINEMENTS[corner_refinement]
        p.perspectiveRemovePixelPerCell = int(perspective_remove_pixel_per_cell)
        p.errorCorrectionRate = float(error_correction_rate)
        for key, value in params.items():
            attr = _camel(key)
            if attr.startswith("_") or not hasattr(p, attr) or callable(getattr(p, attr)):
                known = sorted(a for a in dir(p) if not a.startswith("_")
                               and not callable(getattr(p, a)))
                raise ParamError(f"OpenCV detector option {key!r} unknown; known "
                                 f"DetectorParameters fields: {known}")
            try:
                setattr(p, attr, type(getattr(p, attr))(value))
            except (TypeError, ValueError):
                raise ParamError(f"OpenCV detector option {key!r}: bad value {value!r}") from None
        self.params = p
        self.options = {"corner_refinement": corner_refinement,
                        "perspective_remove_pixel_per_cell": int(perspective_remove_pixel_per_cell),
                        "error_correction_rate": float(error_correction_rate), **params}
        self._detector = cv2.aruco.ArucoDetector(dictionary(family), p)
        # CORNER_REFINE_APRILTAG already reports official pixel coordinates (centre at i+0.5);
        # the other refinements use OpenCV's (centre at i) and read 0.5 px low in x and y.
        self._px_shift = 0.0 if corner_refinement == "apriltag" else 0.5

    def detect(self, gray: NDArray[np.uint8]) -> list[Detection]:
        img = as_gray(gray)
        corners, ids, _rejected = self._detector.detectMarkers(img)
        out: list[Detection] = []
        if ids is None:
            return out
        for c, i in zip(corners, np.asarray(ids).reshape(-1), strict=True):
            cv = np.asarray(c, dtype=np.float64).reshape(4, 2)
            official = cv[_OPENCV_TO_OFFICIAL] + self._px_shift
            if not is_convex_ccw(official):
                # DEPARTURE from OpenCV: the image of a planar square seen from its front is
                # a convex quad, counter-clockwise on screen in the official order; anything
                # else cannot be a tag (and would give PnP nonsense). A defensive check: it
                # costs nothing, but convex false positives (seen with
                # errorCorrectionRate=1.0, benchmarks/detector_compare.py) still pass.
                continue
            out.append(Detection(int(i), official, quad_center(official), math.nan, -1,
                                 self.family))
        out.sort(key=lambda d: d.id)
        return out

    def settings(self) -> dict[str, Any]:
        return {**super().settings(), **self.options}


def make_detector(family: str = "tag36h11", backend: str = "apriltag", **options: Any) -> TagDetector:
    """A detector for ``family`` with the ``"apriltag"`` (official library, the default) or
    ``"opencv"`` backend; ``options`` are the backend's (``tags.apriltag_lib``, or
    :class:`OpenCVTagDetector`)."""
    if backend == "opencv":
        return OpenCVTagDetector(family, **options)
    if backend == "apriltag":
        from tagloc_cli.tags.apriltag_lib import AprilTagLibDetector

        try:
            return AprilTagLibDetector(family, **options)
        except TypeError as exc:
            raise ParamError(f"detector 'apriltag': {exc}") from None
    raise ParamError(f"detector backend {backend!r} unknown; expected one of {list(BACKENDS)}")


# --------------------------------------------------------------------------- inputs


@dataclass
class FrameDetections:
    """The detections in one image (a file, or one image message of a log)."""

    source: str  # the image path, or "<log>:<topic>@<stamp_ns>"
    detections: list[Detection]
    poses: list[TagPoseEstimate | None]  # aligned with detections; None: no intrinsics/size
    width: int
    height: int
    image_path: str | None = None
    log_path: str | None = None
    topic: str | None = None
    stamp_ns: int | None = None
    frame_id: str | None = None
    camera: CameraModel | None = None
    gray: NDArray[np.uint8] | None = field(default=None, repr=False)
    error: str | None = None  # set (no detections) when this input could not be read


TagSize = float | Mapping[int, float] | None


def _size_for(tag_size_m: TagSize, tag_id: int) -> float | None:
    if tag_size_m is None:
        return None
    if isinstance(tag_size_m, Mapping):
        v = tag_size_m.get(tag_id)
        return None if v is None else float(v)
    return float(tag_size_m)


def read_gray_image(path: Path | str) -> NDArray[np.uint8]:
    """Read an image file as 8-bit greyscale, or raise :class:`CameraError` in one line."""
    p = Path(path)
    check_input_file(p, "image", CameraError)
    data = np.fromfile(p, dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE) if data.size else None
    if img is None:
        raise CameraError(f"image {str(p)!r} cannot be decoded; expected a PNG, JPEG or PGM file")
    return np.ascontiguousarray(img)


def _poses(dets: list[Detection], camera: CameraModel | None, tag_size_m: TagSize,
           sigma_px: float) -> list[TagPoseEstimate | None]:
    out: list[TagPoseEstimate | None] = []
    for d in dets:
        size = _size_for(tag_size_m, d.id)
        if camera is None or size is None:
            out.append(None)
            continue
        try:
            out.append(estimate_tag_pose(d, camera, size, sigma_px=sigma_px))
        except DegenerateTagError:
            out.append(None)
    return out


def camera_info_topic_for(image_topic: str) -> str:
    """The CameraInfo topic beside an image topic (image_transport naming)."""
    t = image_topic.rstrip("/")
    for suffix in ("/compressed", "/compressedDepth", "/theora"):
        if t.endswith(suffix):
            t = t[: -len(suffix)]
    parent = t.rsplit("/", 1)[0] if "/" in t else ""
    return f"{parent}/camera_info"


def _open_log_function(path: Path) -> Callable[..., Any]:
    """``open_log`` of the log reader, imported only when a log is given."""
    try:
        from tagloc_cli.logs import reader
    except ImportError:
        raise LogError(f"input {str(path)!r} is not an image ({', '.join(IMAGE_SUFFIXES)}) and "
                       "this tagloc cannot read logs") from None
    fn: Callable[..., Any] = reader.open_log
    return fn


def is_image_path(path: Path) -> bool:
    return path.suffix.lower() in IMAGE_SUFFIXES


def detect_inputs(
    inputs: Sequence[Path | str],
    detector: TagDetector,
    *,
    camera: CameraModel | None = None,
    tag_size_m: TagSize = None,
    image_topic: str | None = None,
    sigma_px: float = 1.0,
    keep_images: bool = False,
    progress: Callable[[str], None] | None = None,
    keep_going: bool = False,
) -> Iterator[FrameDetections]:
    """Detect tags in image files and logs, one :class:`FrameDetections` per image.

    Image files are recognised by their suffix (:data:`IMAGE_SUFFIXES`); any other path is
    opened as a log (``tagloc_cli.logs.open_log``), whose image events are used (only those on
    ``image_topic`` when given). Poses are estimated when intrinsics (``camera``, else the
    log's CameraInfo for that image topic) and the tag size are known. The paths and
    parameters are checked before the first frame is produced.

    With ``keep_going``, an input that cannot be read (a missing or undecodable image, one
    that does not fit the calibration, a log that cannot be opened) does not stop the others:
    it gives one :class:`FrameDetections` with ``error`` set (after the frames it did give),
    and the next input is processed. Only the parameters are then checked up front.
    """
    paths = [Path(p) for p in inputs]
    if not paths:
        raise ParamError("no input given; expected image files or logs")
    for p in [] if keep_going else paths:
        if not p.exists():
            if is_image_path(p):
                raise CameraError(f"image {str(p)!r} does not exist")
            raise LogError(f"input {str(p)!r} does not exist")
        # A cheap look at the file signature, so that a bad image fails before any output.
        if is_image_path(p) and p.is_file() and not cv2.haveImageReader(str(p)):
            raise CameraError(f"image {str(p)!r} cannot be decoded; expected a PNG, JPEG or "
                              "PGM file")
    if isinstance(tag_size_m, Mapping):
        bad = {k: v for k, v in tag_size_m.items() if not (float(v) > 0 and math.isfinite(v))}
        if bad:
            raise ParamError(f"tag sizes must be positive metres, got {bad}")
    elif tag_size_m is not None and not (tag_size_m > 0 and math.isfinite(tag_size_m)):
        raise ParamError(f"tag size {tag_size_m!r} m: expected a positive number of metres")
    if not (sigma_px > 0 and math.isfinite(sigma_px)):
        raise ParamError(f"sigma_px {sigma_px!r}: expected a positive number of pixels")
    return _detect_inputs(paths, detector, camera, tag_size_m, image_topic, sigma_px,
                          keep_images, progress, keep_going)


def _detect_inputs(
    paths: list[Path],
    detector: TagDetector,
    camera: CameraModel | None,
    tag_size_m: TagSize,
    image_topic: str | None,
    sigma_px: float,
    keep_images: bool,
    progress: Callable[[str], None] | None,
    keep_going: bool = False,
) -> Iterator[FrameDetections]:
    for path in paths:
        try:
            yield from _detect_one(path, detector, camera, tag_size_m, image_topic, sigma_px,
                                   keep_images, progress)
        except (CameraError, LogError, ParamError) as exc:
            if not keep_going:
                raise
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            image = is_image_path(path) and not path.is_dir()
            yield FrameDetections(source=str(path), detections=[], poses=[], width=0, height=0,
                                  image_path=str(path) if image else None,
                                  log_path=None if image else str(path), error=msg)


def _detect_one(
    path: Path,
    detector: TagDetector,
    camera: CameraModel | None,
    tag_size_m: TagSize,
    image_topic: str | None,
    sigma_px: float,
    keep_images: bool,
    progress: Callable[[str], None] | None,
) -> Iterator[FrameDetections]:
    if is_image_path(path) and not path.is_dir():
        if progress:
            progress(str(path))
        gray = read_gray_image(path)
        h, w = gray.shape
        if camera is not None:
            check_image_size((camera.width, camera.height), (w, h), "the camera calibration",
                             repr(str(path)))
        dets = detector.detect(gray)
        yield FrameDetections(
            source=str(path), detections=dets,
            poses=_poses(dets, camera, tag_size_m, sigma_px), width=w, height=h,
            image_path=str(path), camera=camera, gray=gray if keep_images else None,
        )
    else:
        yield from _detect_log(path, detector, camera, tag_size_m, image_topic, sigma_px,
                               keep_images, progress)


def _detect_log(
    path: Path,
    detector: TagDetector,
    camera: CameraModel | None,
    tag_size_m: TagSize,
    image_topic: str | None,
    sigma_px: float,
    keep_images: bool,
    progress: Callable[[str], None] | None,
) -> Iterator[FrameDetections]:
    open_log = _open_log_function(path)
    topics = {"image": image_topic} if image_topic else None
    log = open_log(path, topics=topics)
    ctx = log if hasattr(log, "__enter__") else contextlib.nullcontext(log)
    infos: dict[str, CameraModel] = {}
    n_images = 0
    with ctx as reader:
        roles = ["image"]
        if camera is None and "camera_info" in getattr(reader, "roles", {"camera_info": ""}):
            roles.append("camera_info")
        for ev in reader.events(roles=roles):
            topic = str(getattr(ev, "topic", ""))
            if hasattr(ev, "K") and not hasattr(ev, "gray"):
                if camera is None:
                    # A driver without calibration publishes zeros: no pose from it, not an
                    # error (the detections are still useful).
                    with contextlib.suppress(CameraError):
                        infos[topic] = CameraModel.from_camera_info_event(
                            ev, f"{path}: {topic} CameraInfo")
                continue
            if not hasattr(ev, "gray"):
                continue
            if image_topic is not None and topic != image_topic:
                continue
            n_images += 1
            stamp_ns = int(ev.stamp_ns)
            source = f"{path}:{topic}@{stamp_ns}"
            if progress:
                progress(source)
            gray = as_gray(ev.gray(), source)
            h, w = gray.shape
            cam, cam_source = camera, "the camera calibration"
            if cam is None:
                # The log's CameraInfo in the image's namespace, else the only one there is.
                # One that arrives after its image (same stamp, any order) serves the next.
                info_topic = camera_info_topic_for(topic)
                if info_topic not in infos and len(infos) == 1:
                    info_topic = next(iter(infos))
                cam, cam_source = infos.get(info_topic), f"the CameraInfo on {info_topic!r}"
            if cam is not None:
                check_image_size((cam.width, cam.height), (w, h), cam_source,
                                 f"{topic!r} in {str(path)!r} (at {stamp_ns})")
            dets = detector.detect(gray)
            yield FrameDetections(
                source=source, detections=dets, poses=_poses(dets, cam, tag_size_m, sigma_px),
                width=w, height=h, log_path=str(path), topic=topic, stamp_ns=stamp_ns,
                frame_id=getattr(ev, "frame_id", None), camera=cam,
                gray=gray if keep_images else None,
            )
    if n_images == 0:
        what = f"on topic {image_topic!r}" if image_topic else "at all"
        raise LogError(f"log {str(path)!r} has no images {what}")
