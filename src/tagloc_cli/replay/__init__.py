"""Replay a log through the filter: log events in stamp order -> estimates -> a run folder.

The package's names, as ``tagloc_cli.replay`` has always offered them.
"""

from tagloc_cli.replay.loop import (
    MAX_ODOM_GAP_NS,
    ODOM_JUMP_M,
    ODOM_JUMP_RAD,
    InitialPose,
    ProgressFn,
    ReplayConfig,
    ReplayProgress,
    ReplayResult,
    UpdateRecord,
    run_json,
    run_replay,
    write_run,
)
from tagloc_cli.replay.odometry import OdomHistory

__all__ = [
    "MAX_ODOM_GAP_NS",
    "ODOM_JUMP_M",
    "ODOM_JUMP_RAD",
    "InitialPose",
    "OdomHistory",
    "ProgressFn",
    "ReplayConfig",
    "ReplayProgress",
    "ReplayResult",
    "UpdateRecord",
    "run_json",
    "run_replay",
    "write_run",
]
