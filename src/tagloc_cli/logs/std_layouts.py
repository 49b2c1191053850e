"""The field layouts the byte parsers (fastscan, fastmsg, fastdet) assume: the default
typestores' own (``typestores.ros1_typestore`` / ``ros2_typestore``) for the few types those
parsers read, per encoding.

PERF: comparing a log's definitions against these does not build rosbags' whole ROS1 noetic or
ROS2 humble typestore (about 0.1 s per process: its module creates hundreds of message classes),
which a log that carries its own definitions never needs otherwise. GENERATED from those
typestores; tests/test_logs_layouts.py checks every entry against them (regenerate with
``python tests/test_logs_layouts.py``).
"""

from __future__ import annotations

from typing import Any

from rosbags.interfaces import Nodetype as T

Fields = list[tuple[str, Any]]

ROS1: dict[str, Fields] = {
    'apriltag_ros/msg/AprilTagDetection': [
        ('id', (T.SEQUENCE, ((T.BASE, ('int32', 0)), 0))),
        ('size', (T.SEQUENCE, ((T.BASE, ('float64', 0)), 0))),
        ('pose', (T.NAME, 'geometry_msgs/msg/PoseWithCovarianceStamped')),
    ],
    'apriltag_ros/msg/AprilTagDetectionArray': [
        ('header', (T.NAME, 'std_msgs/msg/Header')),
        ('detections', (T.SEQUENCE, ((T.NAME, 'apriltag_ros/msg/AprilTagDetection'), 0))),
    ],
    'builtin_interfaces/msg/Time': [
        ('sec', (T.BASE, ('int32', 0))),
        ('nanosec', (T.BASE, ('uint32', 0))),
    ],
    'geometry_msgs/msg/Point': [
        ('x', (T.BASE, ('float64', 0))),
        ('y', (T.BASE, ('float64', 0))),
        ('z', (T.BASE, ('float64', 0))),
    ],
    'geometry_msgs/msg/Pose': [
        ('position', (T.NAME, 'geometry_msgs/msg/Point')),
        ('orientation', (T.NAME, 'geometry_msgs/msg/Quaternion')),
    ],
    'geometry_msgs/msg/PoseWithCovariance': [
        ('pose', (T.NAME, 'geometry_msgs/msg/Pose')),
        ('covariance', (T.ARRAY, ((T.BASE, ('float64', 0)), 36))),
    ],
    'geometry_msgs/msg/PoseWithCovarianceStamped': [
        ('header', (T.NAME, 'std_msgs/msg/Header')),
        ('pose', (T.NAME, 'geometry_msgs/msg/PoseWithCovariance')),
    ],
    'geometry_msgs/msg/Quaternion': [
        ('x', (T.BASE, ('float64', 0))),
        ('y', (T.BASE, ('float64', 0))),
        ('z', (T.BASE, ('float64', 0))),
        ('w', (T.BASE, ('float64', 0))),
    ],
    'geometry_msgs/msg/Transform': [
        ('translation', (T.NAME, 'geometry_msgs/msg/Vector3')),
        ('rotation', (T.NAME, 'geometry_msgs/msg/Quaternion')),
    ],
    'geometry_msgs/msg/TransformStamped': [
        ('header', (T.NAME, 'std_msgs/msg/Header')),
        ('child_frame_id', (T.BASE, ('string', 0))),
        ('transform', (T.NAME, 'geometry_msgs/msg/Transform')),
    ],
    'geometry_msgs/msg/Twist': [
        ('linear', (T.NAME, 'geometry_msgs/msg/Vector3')),
        ('angular', (T.NAME, 'geometry_msgs/msg/Vector3')),
    ],
    'geometry_msgs/msg/TwistWithCovariance': [
        ('twist', (T.NAME, 'geometry_msgs/msg/Twist')),
        ('covariance', (T.ARRAY, ((T.BASE, ('float64', 0)), 36))),
    ],
    'geometry_msgs/msg/Vector3': [
        ('x', (T.BASE, ('float64', 0))),
        ('y', (T.BASE, ('float64', 0))),
        ('z', (T.BASE, ('float64', 0))),
    ],
    'nav_msgs/msg/Odometry': [
        ('header', (T.NAME, 'std_msgs/msg/Header')),
        ('child_frame_id', (T.BASE, ('string', 0))),
        ('pose', (T.NAME, 'geometry_msgs/msg/PoseWithCovariance')),
        ('twist', (T.NAME, 'geometry_msgs/msg/TwistWithCovariance')),
    ],
    'sensor_msgs/msg/LaserScan': [
        ('header', (T.NAME, 'std_msgs/msg/Header')),
        ('angle_min', (T.BASE, ('float32', 0))),
        ('angle_max', (T.BASE, ('float32', 0))),
        ('angle_increment', (T.BASE, ('float32', 0))),
        ('time_increment', (T.BASE, ('float32', 0))),
        ('scan_time', (T.BASE, ('float32', 0))),
        ('range_min', (T.BASE, ('float32', 0))),
        ('range_max', (T.BASE, ('float32', 0))),
        ('ranges', (T.SEQUENCE, ((T.BASE, ('float32', 0)), 0))),
        ('intensities', (T.SEQUENCE, ((T.BASE, ('float32', 0)), 0))),
    ],
    'std_msgs/msg/Header': [
        ('seq', (T.BASE, ('uint32', 0))),
        ('stamp', (T.NAME, 'builtin_interfaces/msg/Time')),
        ('frame_id', (T.BASE, ('string', 0))),
    ],
    'tf2_msgs/msg/TFMessage': [
        ('transforms', (T.SEQUENCE, ((T.NAME, 'geometry_msgs/msg/TransformStamped'), 0))),
    ],
}

CDR: dict[str, Fields] = {
    'apriltag_msgs/msg/AprilTagDetection': [
        ('family', (T.BASE, ('string', 0))),
        ('id', (T.BASE, ('int32', 0))),
        ('hamming', (T.BASE, ('int32', 0))),
        ('goodness', (T.BASE, ('float32', 0))),
        ('decision_margin', (T.BASE, ('float32', 0))),
        ('centre', (T.NAME, 'apriltag_msgs/msg/Point')),
        ('corners', (T.ARRAY, ((T.NAME, 'apriltag_msgs/msg/Point'), 4))),
        ('homography', (T.ARRAY, ((T.BASE, ('float64', 0)), 9))),
    ],
    'apriltag_msgs/msg/AprilTagDetectionArray': [
        ('header', (T.NAME, 'std_msgs/msg/Header')),
        ('detections', (T.SEQUENCE, ((T.NAME, 'apriltag_msgs/msg/AprilTagDetection'), 0))),
    ],
    'apriltag_msgs/msg/Point': [
        ('x', (T.BASE, ('float64', 0))),
        ('y', (T.BASE, ('float64', 0))),
    ],
    'builtin_interfaces/msg/Time': [
        ('sec', (T.BASE, ('int32', 0))),
        ('nanosec', (T.BASE, ('uint32', 0))),
    ],
    'geometry_msgs/msg/Point': [
        ('x', (T.BASE, ('float64', 0))),
        ('y', (T.BASE, ('float64', 0))),
        ('z', (T.BASE, ('float64', 0))),
    ],
    'geometry_msgs/msg/Pose': [
        ('position', (T.NAME, 'geometry_msgs/msg/Point')),
        ('orientation', (T.NAME, 'geometry_msgs/msg/Quaternion')),
    ],
    'geometry_msgs/msg/PoseWithCovariance': [
        ('pose', (T.NAME, 'geometry_msgs/msg/Pose')),
        ('covariance', (T.ARRAY, ((T.BASE, ('float64', 0)), 36))),
    ],
    'geometry_msgs/msg/PoseWithCovarianceStamped': [
        ('header', (T.NAME, 'std_msgs/msg/Header')),
        ('pose', (T.NAME, 'geometry_msgs/msg/PoseWithCovariance')),
    ],
    'geometry_msgs/msg/Quaternion': [
        ('x', (T.BASE, ('float64', 0))),
        ('y', (T.BASE, ('float64', 0))),
        ('z', (T.BASE, ('float64', 0))),
        ('w', (T.BASE, ('float64', 0))),
    ],
    'geometry_msgs/msg/Transform': [
        ('translation', (T.NAME, 'geometry_msgs/msg/Vector3')),
        ('rotation', (T.NAME, 'geometry_msgs/msg/Quaternion')),
    ],
    'geometry_msgs/msg/TransformStamped': [
        ('header', (T.NAME, 'std_msgs/msg/Header')),
        ('child_frame_id', (T.BASE, ('string', 0))),
        ('transform', (T.NAME, 'geometry_msgs/msg/Transform')),
    ],
    'geometry_msgs/msg/Twist': [
        ('linear', (T.NAME, 'geometry_msgs/msg/Vector3')),
        ('angular', (T.NAME, 'geometry_msgs/msg/Vector3')),
    ],
    'geometry_msgs/msg/TwistWithCovariance': [
        ('twist', (T.NAME, 'geometry_msgs/msg/Twist')),
        ('covariance', (T.ARRAY, ((T.BASE, ('float64', 0)), 36))),
    ],
    'geometry_msgs/msg/Vector3': [
        ('x', (T.BASE, ('float64', 0))),
        ('y', (T.BASE, ('float64', 0))),
        ('z', (T.BASE, ('float64', 0))),
    ],
    'nav_msgs/msg/Odometry': [
        ('header', (T.NAME, 'std_msgs/msg/Header')),
        ('child_frame_id', (T.BASE, ('string', 0))),
        ('pose', (T.NAME, 'geometry_msgs/msg/PoseWithCovariance')),
        ('twist', (T.NAME, 'geometry_msgs/msg/TwistWithCovariance')),
    ],
    'sensor_msgs/msg/LaserScan': [
        ('header', (T.NAME, 'std_msgs/msg/Header')),
        ('angle_min', (T.BASE, ('float32', 0))),
        ('angle_max', (T.BASE, ('float32', 0))),
        ('angle_increment', (T.BASE, ('float32', 0))),
        ('time_increment', (T.BASE, ('float32', 0))),
        ('scan_time', (T.BASE, ('float32', 0))),
        ('range_min', (T.BASE, ('float32', 0))),
        ('range_max', (T.BASE, ('float32', 0))),
        ('ranges', (T.SEQUENCE, ((T.BASE, ('float32', 0)), 0))),
        ('intensities', (T.SEQUENCE, ((T.BASE, ('float32', 0)), 0))),
    ],
    'std_msgs/msg/Header': [
        ('stamp', (T.NAME, 'builtin_interfaces/msg/Time')),
        ('frame_id', (T.BASE, ('string', 0))),
    ],
    'tf2_msgs/msg/TFMessage': [
        ('transforms', (T.SEQUENCE, ((T.NAME, 'geometry_msgs/msg/TransformStamped'), 0))),
    ],
}
