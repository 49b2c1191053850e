"""Which frames and scan topic a replay uses: its options (ReplayConfig), else a nav2 parameters
file's ``base_frame_id`` / ``odom_frame_id`` / ``scan_topic`` (the robot's own nav2 setup), else
what the log shows; and which frames cannot be the robot's base.

A nav2 file's value the log does not have (nav2's stock file says ``base_footprint`` and ``scan``;
many logs have neither) is not an error: the detected one is used, with one warning, as the run
went before these keys were read.
"""

from __future__ import annotations

from typing import Any

from tagloc_cli.diagnostics import Counters
from tagloc_cli.replay.config import DEFAULT_ODOM_FRAME


def base_frame_problem(base_frame: str | None, odom_frame: str, map_frame: str = "map",
                       what: str = "--base-frame") -> str | None:
    """Why ``base_frame`` cannot be the robot's base, or None: the map frame is what the filter
    localizes the base in (a log's map -> odom or inverted odom -> map edge is a localizer's
    output, and odometry 'to' it is that localizer's estimate, not wheel motion), and the
    odometry frame is the base's reference (odometry to itself never moves)."""
    if base_frame is None:
        return None
    name = base_frame.lstrip("/")
    for frame, why in ((map_frame.lstrip("/"), "the map frame (the filter localizes the base in it)"),
                       (odom_frame.lstrip("/"), "the odometry frame (--odom-frame)")):
        if name == frame:
            return (f"{what} {base_frame!r} is {why}; it cannot be the robot's base: expected "
                    "the odometry's child frame (e.g. 'base_link' or 'base_footprint')")
    return None


def _param(params: dict[str, Any], key: str) -> str | None:
    """A frame or topic name of the parameters, without ROS 1's leading '/'; None when absent."""
    value = params.get(key)
    if value is None:
        return None
    text = str(value).strip().lstrip("/")
    return text or None


def global_frame_id(params: dict[str, Any]) -> str:
    """nav2's ``global_frame_id`` in the filter parameters (default 'map'; ROS 1's '/map' is
    'map'). The filter localizes in the map's frame whatever its name (the run's files call it
    'map'); this name is only the frame a base frame cannot be."""
    return _param(params, "global_frame_id") or "map"


def file_base_frame(config: Any) -> str | None:
    """The parameters' base_frame_id when --base-frame was not given (ROS 1's '/base' is 'base')."""
    return None if config.base_frame is not None else _param(config.params, "base_frame_id")


def file_scan_topic(config: Any) -> str | None:
    """The parameters' scan_topic as a log's topic name ('scan' -> '/scan': a log records
    absolute names) when --scan-topic was not given."""
    if "scan" in config.topics:
        return None
    name = _param(config.params, "scan_topic")
    return None if name is None else "/" + name


def scan_topic_choice(config: Any, reader: Any, counters: Counters) -> str | None:
    """The parameters' scan_topic when the log has it as a LaserScan topic the reader did not pick
    already (the log is then opened with it chosen), else None (warned once when it is absent)."""
    from tagloc_cli.logs.roles import ROLE_TYPES

    wanted = file_scan_topic(config)
    if wanted is None or reader.roles.get("scan") == wanted:
        return None
    info = reader.topics.get(wanted)
    if info is None or info.msgtype not in ROLE_TYPES["scan"]:
        counters.warn_once("params_scan_topic_absent", f"the parameters' scan_topic "
                           f"{config.params['scan_topic']!r}: no LaserScan topic {wanted!r} in the "
                           "log; the scan topic was detected instead (or give --scan-topic)")
        return None
    return wanted


def frames_from_params(config: Any, tf: Any, counters: Counters, odom_from_tf: bool
                       ) -> tuple[str | None, str]:
    """(base frame, odom frame) for the replay: the options', else the parameters'
    base_frame_id / odom_frame_id when the log's TF has that frame (else warned once and left to
    detection: the odometry's child, 'odom'). The odom frame only matters, and is only looked at,
    for odometry from TF (``odom_from_tf``: the log has no odometry topic)."""
    from tagloc_cli.errors import ParamError

    frames = set(tf.frames())
    base = config.base_frame
    odom = config.odom_frame
    file_odom = (_param(config.params, "odom_frame_id") if odom_from_tf and odom == DEFAULT_ODOM_FRAME
                 else None)
    if file_odom is not None:
        if file_odom in frames:
            odom = file_odom
        elif file_odom != DEFAULT_ODOM_FRAME:
            counters.warn_once("params_odom_frame_absent", f"the parameters' odom_frame_id "
                               f"{file_odom!r} is not a frame of the log's TF; "
                               f"{DEFAULT_ODOM_FRAME!r} was used (or give --odom-frame)")
    file_base = file_base_frame(config)
    # the base asked for (the option's, else the file's) against the odom frame resolved above
    # (a file's odom_frame_id may have replaced --odom-frame's default): checked once, here
    asked, what = ((base, "--base-frame") if base is not None else
                   (file_base, "the parameters' base_frame_id"))
    problem = base_frame_problem(asked, odom, global_frame_id(config.params), what)
    if problem is not None:
        raise ParamError(problem)
    if file_base is not None:
        if file_base in frames:
            base = file_base
        else:
            counters.warn_once("params_base_frame_absent", f"the parameters' base_frame_id "
                               f"{file_base!r} is not a frame of the log's TF; the odometry's "
                               "child frame was used (or give --base-frame)")
    return base, odom
