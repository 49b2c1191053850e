"""AprilTag families and the official tag orientation.

OpenCV's ``DICT_APRILTAG_*`` bitmaps are the official AprilTag bitmaps turned by 180°
(``generateImageMarker`` equals the official image rotated twice by 90°). tagloc uses the
official convention everywhere (tag maps from apriltag_ros and printed tags use it), so
images drawn here are turned back into the official orientation.

Official tag frame: x right, y down, z into the tag (away from a viewer who faces it).
Corners p0..p3 are the tag points (-1, +1), (+1, +1), (+1, -1), (-1, -1) in units of half the
tag's black-border width: bottom-left, bottom-right, top-right, top-left of an upright tag.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from tagloc_cli.errors import ParamError

# family name (as the official library spells it) -> OpenCV predefined dictionary
FAMILIES: dict[str, int] = {
    "tag36h11": cv2.aruco.DICT_APRILTAG_36h11,
    "tag25h9": cv2.aruco.DICT_APRILTAG_25h9,
    "tag36h10": cv2.aruco.DICT_APRILTAG_36h10,
    "tag16h5": cv2.aruco.DICT_APRILTAG_16h5,
}

# How many codes (ids 0 .. n-1) each family has: the official library's and OpenCV's lists.
FAMILY_SIZES: dict[str, int] = {"tag36h11": 587, "tag25h9": 35, "tag36h10": 2320, "tag16h5": 30}

# Bits across the black border (data bits + 2 border cells) per family.
BORDER_CELLS: dict[str, int] = {"tag36h11": 8, "tag25h9": 7, "tag36h10": 8, "tag16h5": 6}


def tagloc_family(name: str) -> str:
    """A recorded detection's family as tagloc names it (apriltag_msgs says '36h11' or
    'tag36h11'): recorded detections and the fused replay's detection source compare by it."""
    return name if name.startswith("tag") else f"tag{name}"


def dictionary(family: str) -> cv2.aruco.Dictionary:
    if family not in FAMILIES:
        raise ParamError(f"unknown tag family {family!r}; known: {sorted(FAMILIES)}")
    return cv2.aruco.getPredefinedDictionary(FAMILIES[family])


def official_tag_image(family: str, tag_id: int, size_px: int) -> NDArray[np.uint8]:
    """The tag's black-bordered square (no white margin) in the official orientation.

    ``size_px`` spans the black border, i.e. the tag size that PnP uses.
    """
    d = dictionary(family)
    n_ids = d.bytesList.shape[0]
    if not 0 <= tag_id < n_ids:
        raise ParamError(f"tag id {tag_id} out of range for {family} (0..{n_ids - 1})")
    img = cv2.aruco.generateImageMarker(d, int(tag_id), int(size_px))
    return np.ascontiguousarray(np.rot90(img, 2))
