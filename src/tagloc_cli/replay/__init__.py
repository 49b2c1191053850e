"""Replay a log through the filter: log events in stamp order -> estimates -> a run folder.

The data flow, one module each: :mod:`~tagloc_cli.replay.config` (what to replay) ->
:mod:`~tagloc_cli.replay.loop` (the event loop, fed by :mod:`~tagloc_cli.replay.odometry` and
:mod:`~tagloc_cli.replay.scans`) -> :mod:`~tagloc_cli.replay.outputs` (the run folder).
The names below are the package's API, importable from ``tagloc_cli.replay`` as before.
"""

from tagloc_cli.replay.config import InitialPose, ProgressFn, ReplayConfig, ReplayProgress
from tagloc_cli.replay.loop import ReplayResult, UpdateRecord, run_replay
from tagloc_cli.replay.odometry import DEFAULT_ODOM_MAX_GAP_S, OdomHistory, odometry_resets
from tagloc_cli.replay.outputs import replay_to_folder, run_json, write_run

__all__ = [
    "DEFAULT_ODOM_MAX_GAP_S",
    "InitialPose",
    "OdomHistory",
    "ProgressFn",
    "ReplayConfig",
    "ReplayProgress",
    "ReplayResult",
    "UpdateRecord",
    "odometry_resets",
    "replay_to_folder",
    "run_json",
    "run_replay",
    "write_run",
]
