"""Which format a path holds (from its first bytes or its metadata.yaml), and the backend that reads it."""

from __future__ import annotations

import struct
from pathlib import Path

import yaml

from tagloc_cli.errors import LogError
from tagloc_cli.logs.formats.base import REPAIR, Source, why
from tagloc_cli.logs.formats.rosbags_source import RosbagsSource

ROS1_MAGIC = b"#ROSBAG V2.0\n"
MCAP_MAGIC = b"\x89MCAP0\r\n"
SQLITE_MAGIC = b"SQLite format 3\x00"


def _detect(path: Path) -> tuple[str, str]:
    """(kind, detail): kind in ros1, ros2-dir, db3, mcap; detail = storage id or profile."""
    if not path.exists():
        raise LogError(f"log {str(path)!r} does not exist")
    if path.is_dir():
        meta = path / "metadata.yaml"
        if not meta.is_file():
            data = sorted(p.name for p in path.iterdir() if p.suffix in {".db3", ".mcap"})
            hint = f" (data files {data}: run 'ros2 bag reindex')" if data else ""
            raise LogError(f"{str(path)!r} is a folder without metadata.yaml, not a rosbag2 bag{hint}")
        try:
            info = yaml.safe_load(meta.read_text(encoding="utf-8"))
            storage = str(info["rosbag2_bagfile_information"]["storage_identifier"])
        except Exception as exc:  # any YAML or layout problem is a bad metadata file
            raise LogError(f"{str(meta)!r}: unreadable rosbag2 metadata ({why(exc)})") from None
        return "ros2-dir", storage
    with path.open("rb") as f:
        head = f.read(16)
    if head.startswith(ROS1_MAGIC):
        return "ros1", ""
    if head.startswith(b"#ROSBAG V"):
        version = head[9:12].decode("ascii", "replace")
        raise LogError(f"{str(path)!r}: ROS1 bag version {version} not supported; expected 2.0")
    if head.startswith(MCAP_MAGIC):
        try:
            with path.open("rb") as f:
                f.seek(len(MCAP_MAGIC))
                # Header record: opcode 0x01, u64 length, then profile string (u32 length).
                opcode, _length, n = struct.unpack("<BQI", f.read(13))
                profile = f.read(n).decode("utf-8", "replace") if opcode == 1 else ""
        except struct.error:
            raise LogError(f"{str(path)!r}: truncated MCAP file (no header record)") from None
        return "mcap", profile
    if head.startswith(SQLITE_MAGIC):
        if path.suffix != ".db3":
            raise LogError(f"{str(path)!r}: SQLite file is read as a rosbag2 storage only as .db3")
        return "db3", ""
    raise LogError(
        f"{str(path)!r} is not a ROS log: expected a ROS1 .bag, an .mcap file, a rosbag2 "
        f"folder or a .db3 (first bytes {head[:8]!r})"
    )


def open_source(path: Path) -> Source:
    """The backend for ``path``, its format detected; LogError when it is no readable log."""
    kind, detail = _detect(path)
    if kind == "ros2-dir":
        fmt = {"sqlite3": "ros2-sqlite3", "mcap": "ros2-mcap"}.get(detail)
        if fmt is None:
            raise LogError(
                f"{str(path)!r}: rosbag2 storage {detail!r} not supported; expected sqlite3 or mcap"
            )
    elif kind == "db3":
        fmt = "ros2-sqlite3"
    elif kind == "mcap":
        fmt = "mcap" if detail == "ros2" and path.suffix == ".mcap" else "mcap-ros1"
    else:
        fmt = "ros1"
    source: Source
    try:
        if kind == "mcap" and fmt == "mcap-ros1":
            # PERF: the mcap library is imported for the logs that need it only (start-up time)
            from tagloc_cli.logs.formats.mcap_source import McapSource

            source = McapSource(path, detail)
        else:
            source = RosbagsSource(path, fmt)
    except LogError:
        raise
    except Exception as exc:
        # rosbags, mcap, sqlite and the decompressors each raise their own kinds on a
        # damaged file; all of them mean the same thing to the user.
        raise LogError(
            f"{str(path)!r}: cannot read {fmt} log, truncated or corrupted? "
            f"({why(exc)}; "
            f"try '{REPAIR[fmt]}')"
        ) from None
    return source
