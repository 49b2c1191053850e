"""The tag map file: which AprilTags hang where in the map.

Format (YAML)::

    frame_id: map              # the frame the poses are in (another is warned of, used as map)
    family: tag36h11           # AprilTag family (official name)
    default_size_m: 0.2        # black-border edge length for tags without their own size
    tags:
      - id: 3
        size_m: 0.2            # optional, else default_size_m
        position: [x, y, z]    # metres, in frame_id
        orientation: [qx, qy, qz, qw]   # the official AprilTag frame in frame_id
        # any other keys (survey statistics, notes) are kept and written back

The tag frame is the official AprilTag one (as apriltag_ros uses): x right, y down and z *into*
the tag, as seen by a viewer facing it. A tag on a wall whose surface faces the room along unit
normal n has its z axis along -n.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from tagloc_cli import geometry as geo
from tagloc_cli.errors import TagMapError
from tagloc_cli.io_utils import check_input_file, read_yaml, write_text_atomic
from tagloc_cli.tags.families import FAMILIES, FAMILY_SIZES

F64 = np.ndarray


@dataclass
class TagPose:
    id: int
    size_m: float
    position_m: np.ndarray  # (3,)
    orientation_xyzw: np.ndarray  # (4,)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def T_map_tag(self) -> np.ndarray:
        """Pose of the tag frame in the map frame, 4x4."""
        return geo.se3_from_tq(self.position_m, self.orientation_xyzw)


@dataclass
class TagMap:
    family: str = "tag36h11"
    default_size_m: float = 0.2
    frame_id: str = "map"
    tags: dict[int, TagPose] = field(default_factory=dict)

    def size_of(self, tag_id: int) -> float:
        t = self.tags.get(tag_id)
        return t.size_m if t is not None else self.default_size_m

    def ids(self) -> list[int]:
        return sorted(self.tags)

    def to_dict(self) -> dict[str, Any]:
        tags = []
        for tid in self.ids():
            t = self.tags[tid]
            entry: dict[str, Any] = {
                "id": int(tid),
                "size_m": float(t.size_m),
                "position": [round(float(v), 6) for v in t.position_m],
                "orientation": [round(float(v), 9) for v in t.orientation_xyzw],
            }
            entry.update(t.extra)
            tags.append(entry)
        return {
            "frame_id": self.frame_id,
            "family": self.family,
            "default_size_m": float(self.default_size_m),
            "tags": tags,
        }


def _number_list(value: Any, n: int, where: str) -> np.ndarray:
    if not isinstance(value, list | tuple) or len(value) != n:
        raise TagMapError(f"{where}: expected a list of {n} numbers, got {value!r}")
    try:
        arr = np.array([float(v) for v in value], dtype=np.float64)
    except (TypeError, ValueError):
        raise TagMapError(f"{where}: expected a list of {n} numbers, got {value!r}") from None
    if not np.all(np.isfinite(arr)):
        raise TagMapError(f"{where}: expected finite numbers, got {value!r}")
    return arr


def _positive(value: Any, where: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise TagMapError(f"{where}: expected a positive number, got {value!r}") from None
    if not (np.isfinite(v) and v > 0):
        raise TagMapError(f"{where}: expected a positive number, got {value!r}")
    return v


#: The frame the filter localizes in, as tagloc's outputs name it (nav2's default global_frame_id).
MAP_FRAME = "map"

#: The tag map's top-level keys (per-tag entries may carry extra keys: the survey's statistics).
TOP_KEYS = ("frame_id", "family", "default_size_m", "tags")


def tagmap_from_dict(data: Any, source: str = "<tag map>") -> TagMap:
    if not isinstance(data, dict):
        raise TagMapError(f"{source}: expected a mapping with a 'tags' list, got {type(data).__name__}")
    for key in data:
        if key not in TOP_KEYS:
            # A typo (tag_size_m for default_size_m) would otherwise fall back to a default unseen.
            close = difflib.get_close_matches(str(key), TOP_KEYS, n=1, cutoff=0.5)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise TagMapError(f"{source}: unknown key {key!r}{hint} (known: {list(TOP_KEYS)})")
    family = str(data.get("family", "tag36h11"))
    if family not in FAMILIES:
        raise TagMapError(f"{source}: family {family!r} unknown; known: {sorted(FAMILIES)}")
    default_size = _positive(data.get("default_size_m", 0.2), f"{source}: default_size_m")
    raw_frame = data.get("frame_id")
    frame_id = MAP_FRAME if raw_frame is None else str(raw_frame)  # 'frame_id:' (null) is missing
    raw_tags = data.get("tags")
    if not isinstance(raw_tags, list):
        raise TagMapError(f"{source}: expected key 'tags' with a list of tags, got {raw_tags!r}")
    tags: dict[int, TagPose] = {}
    for i, entry in enumerate(raw_tags):
        where = f"{source}: tags[{i}]"
        if not isinstance(entry, dict):
            raise TagMapError(f"{where}: expected a mapping, got {entry!r}")
        for key in ("id", "position", "orientation"):
            if key not in entry:
                raise TagMapError(f"{where}: missing key {key!r}")
        raw_id = entry["id"]
        tid = _exact_int(raw_id)
        if tid is None:
            raise TagMapError(f"{where}.id: expected an integer, got {raw_id!r}")
        if not 0 <= tid < FAMILY_SIZES[family]:
            raise TagMapError(f"{where}.id: {tid} is not a {family} id; expected 0 .. "
                              f"{FAMILY_SIZES[family] - 1}")
        if tid in tags:
            raise TagMapError(f"{where}: tag id {tid} listed twice")
        pos = _number_list(entry["position"], 3, f"{where}.position")
        q = _number_list(entry["orientation"], 4, f"{where}.orientation")
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > 1e-3:
            raise TagMapError(f"{where}.orientation: expected a unit quaternion [qx, qy, qz, qw], "
                              f"got norm {norm:.6f}")
        size = _positive(entry.get("size_m", default_size), f"{where}.size_m")
        extra = {k: v for k, v in entry.items()
                 if k not in ("id", "size_m", "position", "orientation")}
        tags[tid] = TagPose(tid, size, pos, q / norm, extra)
    return TagMap(family=family, default_size_m=default_size, frame_id=frame_id, tags=tags)


def _exact_int(value: Any) -> int | None:
    """``value`` as an int when it is one exactly (an int, an integral float, a numeral string),
    else None: int() alone would take 1.5 and True as tag 1, a slip read as another tag."""
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        return None
    try:
        n = int(value)
    except (ValueError, OverflowError):
        return None
    return None if isinstance(value, float) and value != n else n


def load_tagmap(path: Path | str) -> TagMap:
    path = Path(path)
    check_input_file(path, "tag map", TagMapError)
    data = read_yaml(path, "tag map", TagMapError)
    return tagmap_from_dict(data, str(path))


def frame_id_warning(tagmap: TagMap, source: str, *, frame_of: str = "the run's map frame"
                     ) -> str | None:
    """The one warning line for a tag map whose frame_id is not 'map' (None when it is; a file
    naming no frame_id is in it). Pure: the caller says it through its run's warnings.

    'map' whatever a nav2 file's global_frame_id says: the filter localizes in the map's frame,
    and tagloc's outputs (run.json, trajectories, evaluate) call it 'map'; replay, batch, tune and
    evaluate --tags judge a tag map alike. A warning, not a refusal: tagloc has no transform
    between frames, so the poses are used as they are, and a tag map from another tool that calls
    the map frame 'world' is right so used. ROS 1's leading '/' names the same frame (tf2 strips
    it)."""
    if tagmap.frame_id.lstrip("/") == MAP_FRAME:
        return None
    return (f"tag map {source}: frame_id {tagmap.frame_id!r} is not {frame_of} {MAP_FRAME!r}; "
            f"its poses are used as {MAP_FRAME!r} poses")


#: How far outside the map's grid a tag may hang before it is warned of (a tag on the outer
#: wall of a map cropped at that wall is just outside it).
OUTSIDE_MARGIN_M = 1.0


def outside_map_warning(tagmap: TagMap, source: str, extent: tuple[float, float, float, float],
                        map_source: str) -> str | None:
    """The one warning line for tags farther than :data:`OUTSIDE_MARGIN_M` outside the map's
    ``extent`` (xmin, xmax, ymin, ymax; ``OccupancyMap.world_extent``), None when every tag is
    within. Pure: the caller says it through its run's warnings. A warning, not a refusal: such
    a tag is never seen from inside the map, so it costs nothing but is a likely wrong map (or
    a tag map of another map, or of another frame)."""
    xmin, xmax, ymin, ymax = extent
    m = OUTSIDE_MARGIN_M
    out = [t for t in (tagmap.tags[i] for i in tagmap.ids())
           if not (xmin - m <= t.position_m[0] <= xmax + m and ymin - m <= t.position_m[1] <= ymax + m)]
    if not out:
        return None
    listed = ", ".join(f"{t.id} at ({t.position_m[0]:.2f}, {t.position_m[1]:.2f})" for t in out[:4])
    more = f" and {len(out) - 4} more" if len(out) > 4 else ""
    return (f"tag map {source}: tag{'s' if len(out) > 1 else ''} {listed}{more} "
            f"{'are' if len(out) > 1 else 'is'} outside map {map_source} (x {xmin:.2f}..{xmax:.2f}, "
            f"y {ymin:.2f}..{ymax:.2f} m) by more than {m:g} m; a tag map of another map?")


def save_tagmap(tagmap: TagMap, path: Path | str) -> None:
    text = "# tagloc tag map: official AprilTag frames (x right, y down, z into the tag)\n"
    text += yaml.safe_dump(tagmap.to_dict(), sort_keys=False, default_flow_style=None)
    write_text_atomic(path, text)


def wall_tag_orientation(normal_yaw_rad: float) -> np.ndarray:
    """Orientation of an upright tag on a vertical wall whose surface faces ``normal_yaw_rad``.

    The wall's outward normal points along ``normal_yaw_rad`` in the map plane; the tag's z axis
    (into the tag) points the opposite way, its y axis (down) along map -z, and x = y × z.
    """
    n = np.array([np.cos(normal_yaw_rad), np.sin(normal_yaw_rad), 0.0])
    z_axis = -n
    y_axis = np.array([0.0, 0.0, -1.0])
    x_axis = np.cross(y_axis, z_axis)
    r = np.stack([x_axis, y_axis, z_axis], axis=1)
    return geo.matrix_to_quat(r)
