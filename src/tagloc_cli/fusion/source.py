"""Where a frame's tag sightings come from: the :class:`DetectionSource` seam, and the images.

A source turns one log event (a *frame*) into the tags seen in it, each as its detection (the
corners) and its pose in the camera optical frame (:class:`Sighting`); :mod:`.fixes` makes robot
fixes of them (camera TF, level-base refinement, eq. 1) and never asks how they were found.
:class:`ImageSource` (decode, detect, IPPE pose) is one; recorded detection messages are the
other (:class:`~.source_detections.RecordedSource`).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

from tagloc_cli.diagnostics import Counters
from tagloc_cli.errors import LogError, TaglocError
from tagloc_cli.fusion.params import FusionParams
from tagloc_cli.tags.detection import Detection

if TYPE_CHECKING:  # tags.pose loads OpenCV: imported when a frame is detected
    from tagloc_cli.tags.pose import TagPoseEstimate


@dataclass
class Sighting:
    """One tag of a frame: its detection (corners, id, margin) and its pose in the camera frame.

    ``est.cov_cam_tag`` is NaN when the detection has corners: fusion refines the pose with the
    level-base prior (:mod:`tagloc_cli.tags.level`), which gives its own covariance; a recorded
    pose-only detection carries the message's covariance."""

    det: Detection
    est: TagPoseEstimate


class DetectionSource(Protocol):
    """The frames of one log role and the tag sightings in each."""

    role: str  # the log role whose events are the frames (the replay reads that role for it)
    topic: str  # that role's topic, for messages
    family: str  # the tag family (the params', else the tag map's)
    frame_counter: str  # the Counters key that counts the frames seen
    n_frames: int  # frames read (the fusion stats' ``frames_detected``)
    unknown_ids: dict[int, int]  # times each id missing from the tag map was seen

    def is_frame(self, ev: Any) -> bool:
        """True when ``ev`` is one of this source's frames."""
        ...

    def read(self, ev: Any) -> Iterable[Sighting] | None:
        """The sightings of the frame ``ev``; None when the frame is unusable (said by the source).

        The caller goes through the iterable once, after it has placed the camera (TF) at the
        frame; a source may leave its costly work (detection) to the iteration, so that a frame
        the TF cannot place costs no more.
        """
        ...


class ImageSource:
    """Image frames: decode, detect (``tag_detector``), each known tag's pose by IPPE.

    Detections are dropped (and counted) for an id the tag map lacks, a decision margin below
    ``tag_min_decision_margin``, no pose, a tag farther than ``tag_max_distance_m`` or a
    reprojection error above ``tag_max_reprojection_px``.
    """

    role = "image"
    frame_counter = "images"

    def __init__(self, params: FusionParams, tagmap: Any, camera: Any | None, counters: Counters,
                 image_topic: str) -> None:
        from tagloc_cli.tags.detect import make_detector

        self.p = params
        self.tagmap = tagmap
        self.camera = camera
        self.counters = counters
        self.topic = image_topic
        self.family = params.tag_family or tagmap.family
        # The margin is applied below (counted), not by the detector.
        self.detector = make_detector(self.family, params.tag_detector, **params.detector_options())
        self.known_ids = frozenset(tagmap.tags)
        # one detection at a time: frames detected ahead on a worker thread (fusion.detect_ahead)
        # and a frame the replay thread reads itself share the library's detector object
        self._detect_lock = threading.Lock()
        self.n_frames = 0
        self.unknown_ids: dict[int, int] = {}

    def is_frame(self, ev: Any) -> bool:
        return type(ev).__name__ == "ImageEvent"

    def read(self, ev: Any) -> Iterable[Sighting] | None:
        """Decode now (None for a corrupt frame); detect when the result is iterated."""
        try:
            gray = ev.gray()
        except TaglocError:
            apply_ops(self, [self._corrupt_warning()])
            return None
        self.n_frames += 1
        assert self.camera is not None  # from_config refuses fused mode without intrinsics
        return self._replay(self._frame_tags(gray, self.camera))

    def _corrupt_warning(self) -> tuple[str, str, str]:
        return ("warn", "images_corrupt", f"corrupt frames on {self.topic!r} were skipped")

    def _replay(self, items: Iterable[tuple[list[tuple[Any, ...]], Sighting | None]]) -> Iterator[Sighting]:
        """The sightings of a frame's items (:meth:`_frame_tags`), their counter operations applied
        as each is taken."""
        for ops, s in items:
            apply_ops(self, ops)
            if s is not None:
                yield s

    def _detect_gray(self, gray: Any) -> list[Detection]:
        with self._detect_lock:
            return self.detector.detect(gray)

    def detect_frame(self, ev: Any) -> tuple[TaglocError | None, list[Detection] | None]:
        """A frame decoded and detected, nothing counted: (None, its detections), or (the
        decoding's error, None) for a corrupt frame. Thread-safe: the worker of
        :mod:`tagloc_cli.fusion.detect_ahead` runs it (the GIL-free part of a frame's work; its
        checks and poses are left to :meth:`frames_batch`, in the replay's thread)."""
        try:
            gray = ev.gray()
        except TaglocError as exc:
            return exc, None
        return None, self._detect_gray(gray)

    def _frame_tags(self, gray: Any, camera: Any, dets: list[Detection] | None = None
                    ) -> Iterator[tuple[list[tuple[Any, ...]], Sighting | None]]:
        """Per tag of the frame: the counter operations of its checks, and its sighting (None:
        dropped); the first item counts the detections. One tag's pose is estimated only when the
        item before it has been taken (so that :meth:`_replay` counts as it goes). ``dets``: the
        frame's detections, found already (``gray`` is then not used)."""
        from tagloc_cli.tags.pose import DegenerateTagError, estimate_tag_pose

        if dets is None:
            dets = self._detect_gray(gray)
        yield [("add", "detections", len(dets))], None
        p = self.p
        for det in dets:
            if det.id not in self.known_ids:
                yield [("unknown", det.id), ("add", "detections_unknown_id", 1)], None
                continue
            if not math.isnan(det.decision_margin) and det.decision_margin < p.tag_min_decision_margin:
                yield [("add", "detections_low_margin", 1)], None
                continue
            try:
                # PERF: no pixel-noise covariance: the level-base refinement makes its own
                est = estimate_tag_pose(det, camera, self.tagmap.size_of(det.id), sigma_px=p.tag_sigma_px,
                                        covariance=False)
            except DegenerateTagError:
                yield [("add", "detections_degenerate", 1)], None
                continue
            if est.distance_m > p.tag_max_distance_m:
                yield [("add", "detections_too_far", 1)], None
                continue
            if est.reprojection_error_px > p.tag_max_reprojection_px:
                yield [("add", "detections_bad_reprojection", 1)], None
                continue
            yield [], Sighting(det, est)

    # Frames read ahead (``FrameFixes.preload``, the fused replay's foreseen frames): each is
    # decoded, detected and posed as :meth:`read` would, its counter operations kept, not done,
    # until the replay reaches it (:meth:`replay_ops`); ``FrameFixes`` has counted it read.

    def _sightings(self, ev: Any) -> Iterator[Sighting]:
        """:meth:`read` of a frame ``FrameFixes`` has already counted read."""
        return self._replay(self._frame_ahead(ev))

    def _frame_ahead(self, ev: Any, detected: tuple[Any, Any] | None = None
                     ) -> list[tuple[list[tuple[Any, ...]], Sighting | None]]:
        """A frame's items (:meth:`_frame_tags`); ``detected``: its :meth:`detect_frame`, done
        already (else done here)."""
        assert self.camera is not None
        err, dets = detected if detected is not None else self.detect_frame(ev)
        if err is not None:  # what read() says, and no frame read (FrameFixes counted one)
            return [([self._corrupt_warning(), ("unread",)], None)]
        return list(self._frame_tags(None, self.camera, dets))

    def frames_batch(self, events: list[Any], detected: list[Any] | None = None
                     ) -> list[list[tuple[list[tuple[Any, ...]], Sighting | None]]]:
        """Per frame, per tag: (counter operations, sighting or None), what :meth:`read` does to
        the counters and yields, without doing it (:meth:`replay_ops` does). ``detected``: each
        frame's :meth:`detect_frame`, done already (on the worker thread of detect_ahead)."""
        found: list[Any] = [None] * len(events) if detected is None else detected
        return [self._frame_ahead(ev, d) for ev, d in zip(events, found, strict=True)]

    def replay_ops(self, ops: list[tuple[Any, ...]]) -> None:
        """Apply counter operations :meth:`frames_batch` returned."""
        apply_ops(self, ops)


def apply_ops(source: Any, ops: list[tuple[Any, ...]]) -> None:
    """A source's counter operations, kept by its frames' reading until the replay reaches them:
    ``("add", counter, n)``, ``("warn", key, message)`` (once), ``("unknown", tag_id)`` (an id
    the tag map lacks) and ``("unread",)`` (a frame counted read that was not)."""
    for op in ops:
        if op[0] == "add":
            source.counters.add(op[1], op[2])
        elif op[0] == "warn":
            source.counters.warn_once(op[1], op[2])
        elif op[0] == "unknown":
            source.unknown_ids[op[1]] = source.unknown_ids.get(op[1], 0) + 1
        else:  # "unread"
            source.n_frames -= 1


# ---------------------------------------------------------------------- checks before a fused replay


def image_camera(config: Any, reader: Any, tf: Any, log: str) -> Any:
    """The camera model of the log's images; refuses fused mode up front when there are no images,
    no intrinsics, or no TF that places the camera on the robot."""
    from tagloc_cli.tags.camera import load_camera_yaml, log_camera

    if "image" not in reader.roles:
        raise LogError(f"--mode fused: log {log!r} has no image topic "
                       f"(sensor_msgs/Image or CompressedImage); topics: {sorted(reader.topics)}")
    camera = None
    if config.camera_info_path is not None:
        camera = load_camera_yaml(config.camera_info_path)
        source = f"camera calibration {str(config.camera_info_path)!r}"
    else:
        camera = log_camera(reader)
        source = f"the CameraInfo on {reader.roles.get('camera_info')!r} in {log!r}"
    if camera is None:
        raise LogError(f"--mode fused: log {log!r} has no CameraInfo for the images on "
                       f"{reader.roles['image']!r}; give --camera-info FILE (a ROS camera "
                       "calibration YAML)")
    # the first image read once, for its size and its frame
    first = next(iter(reader.events(roles={"image"})), None)
    _check_image_size(camera, source, first, reader.roles["image"])
    _check_camera_tf(config, reader, tf, log, first)
    return camera


def _check_image_size(camera: Any, source: str, first: Any, topic: str) -> None:
    """Refuse a calibration of another size than the log's first image ``first`` (one decode
    for a compressed image, whose size is in its data only); a first image that does not decode
    is left to the replay (counted and warned as corrupt)."""
    from tagloc_cli.tags.camera import check_image_size

    if first is None:
        return
    width, height = first.width, first.height
    if first.compressed or not (width and height):
        try:
            height, width = first.gray().shape[:2]
        except TaglocError:
            return
    check_image_size((camera.width, camera.height), (width, height), source, repr(topic))


def camera_and_base_frames(config: Any, reader: Any, role: str, what: str, log: str,
                           first: Any = None) -> tuple[str, str]:
    """The camera frame (``--camera-frame``, else the first ``role`` event's frame_id: ``first``
    when the caller has read it already) and the robot's base frame (``--base-frame``, else the
    odometry's child frame) a fix is placed with."""
    cam_frame = config.camera_frame
    if cam_frame is None:
        if first is None:
            first = next(iter(reader.events(roles={role})), None)
        cam_frame = first.frame_id if first is not None else None
    if not cam_frame:
        raise LogError(f"--mode fused: the {what} on {reader.roles[role]!r} in {log!r} have no "
                       "frame_id; give --camera-frame (the camera's optical frame in TF)")
    base = config.base_frame
    if base is None and "odom" in reader.roles:
        for ev in reader.events(roles={"odom"}):
            base = ev.child_frame_id or "base_link"
            break
    return cam_frame, base or "base_link"


def _check_camera_tf(config: Any, reader: Any, tf: Any, log: str, first: Any) -> None:
    """Refuse fused mode up front when the camera frame cannot be placed on the robot (``first``:
    the log's first image, or None)."""
    cam_frame, base = camera_and_base_frames(config, reader, "image", "images", log, first)
    if not tf.can_transform(base, cam_frame):
        frames = tf.frames()
        raise LogError(f"--mode fused: no TF from {base!r} to the camera frame {cam_frame!r} in "
                       f"{log!r}; TF frames: {frames}; give --camera-frame FRAME")
