"""The file endings of ROS logs: one list for every place that tells a log from another file by
its name (a route, a ground truth, a batch manifest's labels, the simulator's outputs), and the
size of a log as run.json records it.

A module of its own that imports nothing: telling a TUM file from a log must not load the log
readers (rosbags, mcap). What a path actually holds is :mod:`tagloc_cli.logs.formats.detect`'s
business; a rosbag2 log is a folder and has no ending.
"""

from __future__ import annotations

from pathlib import Path

#: ROS1 bags, MCAP files (standalone or a rosbag2 storage), rosbag2 sqlite3 storage files.
LOG_SUFFIXES = (".bag", ".mcap", ".db3")


def log_size_bytes(path: str | Path) -> int:
    """A log's size in bytes, as replay records it in run.json and evaluate compares it.

    A rosbag2 log counts its metadata.yaml and its top-level storage files only: a ground truth
    or a run folder saved into the bag folder after the replay is not part of the recording. A
    storage file with a metadata.yaml beside it is that folder's log (``office/office.mcap`` and
    ``office/`` are one recording, one size). Anything else: the file's own size."""
    p = Path(path)
    if p.is_file() and p.suffix.lower() in LOG_SUFFIXES and (p.parent / "metadata.yaml").is_file():
        p = p.parent
    if not p.is_dir():
        return p.stat().st_size
    return sum(f.stat().st_size for f in p.iterdir()
               if f.is_file() and (f.name == "metadata.yaml" or f.suffix.lower() in LOG_SUFFIXES))
