"""The run as an MCAP for Foxglove: estimate, particles, map -> odom, tag fixes.

Topics: ``/tagloc/pose`` (geometry_msgs/PoseWithCovarianceStamped, map frame),
``/tagloc/particles`` (geometry_msgs/PoseArray), ``/tf`` with map -> odom (REP-105: computed from
the map -> base estimate and the odometry's odom -> base at the same stamp), and in fused mode
``/tagloc/tag_fixes`` (PoseArray of the robot poses the tags implied, at the updates that used
them). Open it beside the original log: the stamps are the log's header stamps.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from tagloc_cli import geometry as geo


def _pose_msg(store: Any, pose: np.ndarray) -> Any:
    q = geo.quat_from_yaw(pose[2])
    P = store.types["geometry_msgs/msg/Pose"]
    Pt = store.types["geometry_msgs/msg/Point"]
    Q = store.types["geometry_msgs/msg/Quaternion"]
    return P(position=Pt(x=float(pose[0]), y=float(pose[1]), z=0.0),
             orientation=Q(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))


def write_run_mcap(result: Any, path: Path) -> None:
    from tagloc_cli.logs import LogWriter, build

    odom_frame = "odom"
    base_frame = result.config.base_frame or "base_link"
    fixes_by_stamp: dict[int, list[list[float]]] = {}
    for f in result.fusion_stats.get("fix_log", []):
        if f.get("accepted"):
            fixes_by_stamp.setdefault(int(f["stamp_ns"]), []).append(f["pose"])
    # LogWriter is atomic itself; ``path`` is already inside the run's temporary folder.
    with LogWriter(path, "mcap") as w:
        s = w.store
        w.add_topic("/tagloc/pose", "geometry_msgs/msg/PoseWithCovarianceStamped")
        w.add_topic("/tagloc/particles", "geometry_msgs/msg/PoseArray")
        w.add_topic("/tf", "tf2_msgs/msg/TFMessage")
        if fixes_by_stamp:
            w.add_topic("/tagloc/tag_fixes", "geometry_msgs/msg/PoseArray")
        PoseArray = s.types["geometry_msgs/msg/PoseArray"]
        for r in result.records:
            t = int(r.stamp_ns)
            cov6 = np.zeros((6, 6))
            cov6[:2, :2] = r.cov[:2, :2]
            cov6[5, 5] = r.cov[2, 2]
            cov6[0, 5] = cov6[5, 0] = r.cov[0, 2]
            cov6[1, 5] = cov6[5, 1] = r.cov[1, 2]
            w.write("/tagloc/pose", t, build.pose_with_covariance_stamped(s, t, "map", tuple(r.pose), cov6))
            if r.particles is not None:
                msg = PoseArray(header=build.header(s, t, "map"),
                                poses=[_pose_msg(s, p) for p in r.particles])
                w.write("/tagloc/particles", t, msg)
            map_odom = geo.se2_compose(r.pose, geo.se2_inverse(r.odom_pose))
            q = geo.quat_from_yaw(map_odom[2])
            w.write("/tf", t, build.tf_message(s, [(t, "map", odom_frame,
                                                    (map_odom[0], map_odom[1], 0.0), tuple(q))]))
            if t in fixes_by_stamp:
                msg = PoseArray(header=build.header(s, t, "map"),
                                poses=[_pose_msg(s, np.array(p)) for p in fixes_by_stamp[t]])
                w.write("/tagloc/tag_fixes", t, msg)
    del base_frame
