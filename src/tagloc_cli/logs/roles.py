"""Which topic plays which role (scan, odom, image, camera_info, tf, tf_static, ground_truth).

Candidates are found by message type, then narrowed by the usual topic names:

- ``scan``: sensor_msgs/LaserScan; several -> the one named ``/scan``.
- ``odom``: nav_msgs/Odometry whose name is not a ground-truth name; several -> ``/odom``.
- ``ground_truth``: Odometry, PoseStamped or PoseWithCovarianceStamped on a ground-truth
  name: ``/ground_truth``, ``/gt``, ``/base_pose_ground_truth``, anything containing
  ``ground_truth`` / ``groundtruth``, a ``gt`` name segment, or under ``/mocap``, ``/vicon``,
  ``/optitrack``. (So ``/amcl_pose`` or ``/goal_pose`` are never ground truth.)
- ``image``: sensor_msgs/Image or CompressedImage; depth images are dropped when others
  remain; when the remaining ones are one camera published raw and compressed
  (``X`` and ``X/compressed``) the raw ``Image`` is chosen: it is lossless (JPEG artefacts
  move tag corners) and needs no decoding.
- ``camera_info``: sensor_msgs/CameraInfo; several -> the one in the image's namespace.
- ``detections``: recorded AprilTag detections (``apriltag_ros/AprilTagDetectionArray`` of ROS1,
  ``apriltag_msgs/msg/AprilTagDetectionArray``, ``isaac_ros_apriltag_interfaces/msg/
  AprilTagDetectionArray``); several -> the one named ``detections`` (``.../detections``).
- ``tf`` / ``tf_static``: tf2_msgs/TFMessage (or ROS1 tf/tfMessage) on ``/tf`` /
  ``/tf_static`` (or a single ``.../tf`` / ``.../tf_static``).

A role with several candidates left is *ambiguous*: it is reported, never guessed, and using
it is an error listing the candidates. Explicit choices (``topics={"scan": "/front/scan"}``)
always win.
"""

from __future__ import annotations

from tagloc_cli.logs.typestores import DETECTION_ARRAY_TYPES, ros2_name

ROLES = ("scan", "odom", "image", "camera_info", "tf", "tf_static", "ground_truth", "detections")

_TF_TYPES = frozenset({"tf2_msgs/msg/TFMessage", "tf/msg/tfMessage"})
ROLE_TYPES: dict[str, frozenset[str]] = {
    "scan": frozenset({"sensor_msgs/msg/LaserScan"}),
    "odom": frozenset({"nav_msgs/msg/Odometry"}),
    "ground_truth": frozenset(
        {
            "nav_msgs/msg/Odometry",
            "geometry_msgs/msg/PoseStamped",
            "geometry_msgs/msg/PoseWithCovarianceStamped",
        }
    ),
    "image": frozenset({"sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"}),
    "camera_info": frozenset({"sensor_msgs/msg/CameraInfo"}),
    "tf": _TF_TYPES,
    "tf_static": _TF_TYPES,
    "detections": frozenset(DETECTION_ARRAY_TYPES),
}

#: The command-line option that chooses each role.
ROLE_OPTIONS = {
    "scan": "--scan-topic",
    "odom": "--odom-topic",
    "image": "--image-topic",
    "camera_info": "--camera-info-topic",
    "ground_truth": "--ground-truth-topic",
    "detections": "--detections-topic",
}

_GT_EXACT = ("/ground_truth", "/base_pose_ground_truth", "/gt")
_GT_ROOTS = frozenset({"mocap", "vicon", "optitrack", "qualisys"})


def is_ground_truth_name(topic: str) -> bool:
    low = topic.lower()
    segs = [s for s in low.split("/") if s]
    if "ground_truth" in low or "groundtruth" in low:
        return True
    if segs and segs[0] in _GT_ROOTS:
        return True
    return any(s == "gt" or s.startswith("gt_") or s.endswith("_gt") for s in segs)


def _segments(topic: str) -> list[str]:
    return [s for s in topic.split("/") if s]


def _image_base(topic: str) -> str:
    return topic[: -len("/compressed")] if topic.endswith("/compressed") else topic


def _namespace(topic: str) -> str:
    segs = _segments(topic)
    return "/" + "/".join(segs[:-1])


def _narrow_exact(cands: list[str], names: tuple[str, ...]) -> list[str]:
    for name in names:
        if name in cands:
            return [name]
    return cands


def detect_roles(
    topics: dict[str, str], chosen: dict[str, str] | None = None
) -> tuple[dict[str, str], dict[str, list[str]]]:
    """``(roles, ambiguous)`` from ``{topic: msgtype}`` (any spelling) and explicit choices.

    ``chosen`` is trusted here (the reader validates it); topics with message types outside
    :data:`ROLE_TYPES` never play a role.
    """
    chosen = dict(chosen or {})
    types = {t: ros2_name(m) for t, m in topics.items() if m}
    roles: dict[str, str] = {}
    ambiguous: dict[str, list[str]] = {}

    def of(role: str) -> list[str]:
        return sorted(t for t, m in types.items() if m in ROLE_TYPES[role])

    def settle(role: str, cands: list[str]) -> None:
        if role in chosen:
            roles[role] = chosen[role]
        elif len(cands) == 1:
            roles[role] = cands[0]
        elif len(cands) > 1:
            ambiguous[role] = cands

    settle("scan", _narrow_exact(of("scan"), ("/scan",)))
    odom = [t for t in of("odom") if not is_ground_truth_name(t)]
    settle("odom", _narrow_exact(odom, ("/odom",)))
    gt = [t for t in of("ground_truth") if is_ground_truth_name(t)]
    settle("ground_truth", _narrow_exact(gt, _GT_EXACT))

    imgs = of("image")
    no_depth = [t for t in imgs if "depth" not in t.lower()]
    if no_depth:
        imgs = no_depth
    if len(imgs) > 1 and len({_image_base(t) for t in imgs}) == 1:
        raw = [t for t in imgs if types[t] == "sensor_msgs/msg/Image"]
        imgs = raw if len(raw) == 1 else imgs
    settle("image", imgs)

    infos = of("camera_info")
    image_topic = roles.get("image")
    if len(infos) > 1 and image_topic is not None:
        ns = _namespace(_image_base(image_topic))
        near = [t for t in infos if _namespace(t) == ns]
        infos = near or infos
    settle("camera_info", infos)

    dets = of("detections")
    if len(dets) > 1:
        named = [t for t in dets if _segments(t)[-1:] == ["detections"]]
        dets = named if len(named) == 1 else dets
    settle("detections", dets)

    for role, last in (("tf", "tf"), ("tf_static", "tf_static")):
        cands = [t for t in of(role) if _segments(t)[-1:] == [last]]
        settle(role, _narrow_exact(cands, (f"/{last}",)))
    return roles, ambiguous
