"""One detected tag (:class:`Detection`) and the centre of its corner quad.

The record every detector backend (``tags.detect``) returns and the pose estimation
(``tags.pose``) reads, in a module of its own so that the two need not import each other; a source
of recorded detections builds the same record without the detectors. Corner order and pixel
convention: the OFFICIAL AprilTag ones, as the module doc of :mod:`tagloc_cli.tags.detect` states.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


@dataclass
class Detection:
    """One detected tag, corners in the official order and pixel convention (module doc)."""

    id: int
    corners_px: F64  # (4, 2)
    center_px: F64  # (2,)
    decision_margin: float = math.nan
    hamming: int = -1
    family: str = "tag36h11"


def quad_center(corners_px: F64) -> F64:
    """Intersection of the diagonals p0-p2 and p1-p3: the image of the tag centre (0, 0).

    The official library computes the centre as H·(0, 0) from the corner homography, which is
    the same point.
    """
    p0, p1, p2, p3 = np.asarray(corners_px, dtype=np.float64)
    d1 = p2 - p0
    d2 = p3 - p1
    denom = d1[0] * d2[1] - d1[1] * d2[0]
    if abs(denom) < 1e-12:
        return np.asarray(corners_px, dtype=np.float64).mean(axis=0)
    b = p1 - p0
    s = (b[0] * d2[1] - b[1] * d2[0]) / denom
    return p0 + s * d1


def quad_centers(corners_px: F64) -> F64:
    """:func:`quad_center` of many quads (B, 4, 2) at once, the same arithmetic (the same bits)."""
    c = np.asarray(corners_px, dtype=np.float64)
    p0, p1, p2, p3 = c[:, 0], c[:, 1], c[:, 2], c[:, 3]
    d1 = p2 - p0
    d2 = p3 - p1
    denom = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    b = p1 - p0
    flat = np.abs(denom) < 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (b[:, 0] * d2[:, 1] - b[:, 1] * d2[:, 0]) / denom
    out = p0 + s[:, None] * d1
    if flat.any():
        out[flat] = c[flat].mean(axis=1)
    return np.asarray(out)
