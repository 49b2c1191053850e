"""ROS logs: reading (any supported format) into typed events, TF, and writing.

Formats read (``open_log``):

- ROS1 ``.bag`` (v2.0), plain or with bz2 / lz4 chunks;
- rosbag2 folders (``metadata.yaml``) with sqlite3 (``.db3``) or mcap storage, including
  split bags of several files; a bare ``.db3`` file;
- standalone ``.mcap`` with the ``ros2`` profile (CDR) or the ``ros1`` profile (ros1msg).

Logs without message definitions (or with some missing) are read with the default typestore
(ROS1 noetic + tf2_msgs for ROS1 logs, ROS2 humble otherwise). Logs are streamed, never held
in memory. Written by ``LogWriter`` in the same formats.

Stamp-order guarantee: ``LogReader.events()`` yields events in non-decreasing *header* stamp
order. The log is read in record-time order and events wait in a reorder buffer until the
record time has passed their stamp by the reorder window (0.5 s by default). An event that
arrives after a later-stamped event was already yielded (its stamp lags its record time by
more than the window) is dropped, counted in ``stats.late_dropped`` with one warning, and the
window grows to cover that lag (up to 5 s), so a topic with a steady lag loses only its first
messages. Equal stamps come out as tf, odom, ground_truth, camera_info, scan, image, then in
arrival order, so every format gives the same stream. Static TF events are exempt: they are
yielded as soon as they are read, whatever their stamps. A header stamp of 0 is replaced by
the record time (counted in ``stats.zero_stamp``).

Corrupt-log policy: a truncated or corrupted log fails clearly rather than being read in
part: opening it, or reaching the damaged part while streaming, raises one ``LogError`` line
naming the file, the reader's complaint and the repair tool (``rosbag reindex``,
``ros2 bag reindex``, ``mcap recover``). Localization from a silently shortened log would look
like a valid result; a repaired log is one command away.

Every bad input is a ``LogError`` (``TfError`` for TF lookups) with one line naming the file,
topic or frame.
"""

from typing import TYPE_CHECKING

from tagloc_cli.lazy_exports import lazy_exports
from tagloc_cli.logs.events import (
    CameraInfoEvent,
    Event,
    GroundTruthEvent,
    ImageEvent,
    OdomEvent,
    ScanEvent,
    TfEvent,
)
from tagloc_cli.logs.reader import LogReader, ReaderStats, TopicInfo, open_log
from tagloc_cli.logs.roles import ROLES
from tagloc_cli.logs.tf import TfBuffer, TfError
from tagloc_cli.logs.typestores import WRITE_FORMATS, typestore_for

if TYPE_CHECKING:
    from tagloc_cli.logs.writer import LogWriter

# PERF: the writer (rosbags' rosbag2 and mcap writers) loads on first use: a replay only reads.
__getattr__, __dir__ = lazy_exports(globals(), {"LogWriter": "tagloc_cli.logs.writer"})

__all__ = [
    "ROLES",
    "WRITE_FORMATS",
    "CameraInfoEvent",
    "Event",
    "GroundTruthEvent",
    "ImageEvent",
    "LogReader",
    "LogWriter",
    "OdomEvent",
    "ReaderStats",
    "ScanEvent",
    "TfBuffer",
    "TfError",
    "TfEvent",
    "TopicInfo",
    "open_log",
    "typestore_for",
]
