"""A small test-only renderer: official AprilTags seen by a pinhole camera, exact ground truth.

Conventions (the ones tagloc uses):

- ``K`` is in the OpenCV pixel convention (centre of pixel i at i); the ground-truth corners
  returned are in the OFFICIAL AprilTag convention (centre of pixel i at i + 0.5) and order
  (p0..p3 = tag points (-1, +1), (+1, +1), (+1, -1), (-1, -1)).
- ``T_cam_tag`` is the official tag frame (x right, y down, z into the tag) in the camera
  optical frame; the tag is drawn in the official orientation (``families.official_tag_image``).

Anti-aliasing: the scene is drawn ``supersample`` times larger and box-averaged down
(``INTER_AREA`` at an integer factor), so edges carry sub-pixel information as in a real photo.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from tagloc_cli.tags.families import BORDER_CELLS, official_tag_image
from tagloc_cli.tags.pose import tag_object_points


@dataclass
class TagSpec:
    tag_id: int
    size_m: float
    T_cam_tag: np.ndarray
    family: str = "tag36h11"
    margin_cells: float = 1.5  # white paper around the black border, in cells


def default_K(width: int = 640, height: int = 480, f: float = 500.0) -> np.ndarray:
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0, 0, 1.0]])


def look_at_tag(distance_m: float, yaw_rad: float = 0.0, pitch_rad: float = 0.0,
                roll_rad: float = 0.0, offset_xy_m: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """T_cam_tag of an upright tag ``distance_m`` ahead, turned by ``yaw_rad`` about its own
    vertical (y) axis, ``pitch_rad`` about its x axis and ``roll_rad`` in its plane."""
    def rot(axis: int, a: float) -> np.ndarray:
        c, s = np.cos(a), np.sin(a)
        i, j = [(1, 2), (2, 0), (0, 1)][axis]
        r = np.eye(3)
        r[i, i] = c
        r[j, j] = c
        r[i, j] = -s
        r[j, i] = s
        return r

    T = np.eye(4)
    # Upright tag facing the camera: tag x = camera x, tag y = camera y, tag z = camera z
    # (z into the tag, away from the camera).
    T[:3, :3] = rot(1, yaw_rad) @ rot(0, pitch_rad) @ rot(2, roll_rad)
    T[:3, 3] = [offset_xy_m[0], offset_xy_m[1], distance_m]
    return T


def project_official(K: np.ndarray, T_cam_tag: np.ndarray, size_m: float) -> np.ndarray:
    """Ground-truth corners (4, 2) in the official order and pixel convention."""
    obj = tag_object_points(size_m)
    pc = obj @ T_cam_tag[:3, :3].T + T_cam_tag[:3, 3]
    uv = pc[:, :2] / pc[:, 2:3]
    px = uv * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    return px + 0.5


def _tag_source(spec: TagSpec, target_px: float) -> tuple[np.ndarray, float, float]:
    """White-margined official tag bitmap; returns (image, tag side px, margin px)."""
    cells = BORDER_CELLS[spec.family]
    ppc = int(np.clip(np.ceil(target_px / cells), 4, 64))
    side = cells * ppc
    margin = round(spec.margin_cells * ppc)
    src = np.full((side + 2 * margin, side + 2 * margin), 255, np.uint8)
    src[margin:margin + side, margin:margin + side] = official_tag_image(
        spec.family, spec.tag_id, side)
    return src, float(side), float(margin)


def render(
    width: int,
    height: int,
    K: np.ndarray,
    tags: list[TagSpec],
    *,
    background: np.ndarray | int = 128,
    supersample: int = 4,
    blur_sigma_px: float = 0.0,
    noise_sigma: float = 0.0,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """Render ``tags`` into a ``height x width`` uint8 image; returns (image, {id: corners})."""
    k = int(supersample)
    if isinstance(background, np.ndarray):
        big = cv2.resize(background.astype(np.uint8), (width * k, height * k),
                         interpolation=cv2.INTER_LINEAR)
    else:
        big = np.full((height * k, width * k), int(background), np.uint8)
    B = np.array([[k, 0, (k - 1) / 2.0], [0, k, (k - 1) / 2.0], [0, 0, 1.0]])
    truth: dict[int, np.ndarray] = {}
    # Far tags first so that nearer ones cover them.
    for spec in sorted(tags, key=lambda s: -s.T_cam_tag[2, 3]):
        gt = project_official(K, spec.T_cam_tag, spec.size_m)
        edge = max(np.linalg.norm(gt[i] - gt[(i + 1) % 4]) for i in range(4))
        src, side, margin = _tag_source(spec, edge * k)
        s = spec.size_m
        # source centre-based (c, r) -> tag plane (X, Y) metres
        A = np.array([
            [s / side, 0, (0.5 - margin) * s / side - s / 2],
            [0, s / side, (0.5 - margin) * s / side - s / 2],
            [0, 0, 1.0],
        ])
        R, t = spec.T_cam_tag[:3, :3], spec.T_cam_tag[:3, 3]
        H = K @ np.column_stack([R[:, 0], R[:, 1], t])
        M = B @ H @ A
        cv2.warpPerspective(src, M, (width * k, height * k), dst=big,
                            flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_TRANSPARENT)
        truth[spec.tag_id] = gt
    img = cv2.resize(big, (width, height), interpolation=cv2.INTER_AREA).astype(np.float64)
    if blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma_px)
    if noise_sigma > 0:
        if rng is None:
            raise ValueError("noise needs an explicit numpy Generator")
        img = img + rng.normal(0.0, noise_sigma, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), truth


def texture(rng: np.random.Generator, width: int, height: int, cell_px: int = 40) -> np.ndarray:
    """A smooth random grey background (no tag-like squares)."""
    small = rng.uniform(60, 200, (max(2, height // cell_px), max(2, width // cell_px)))
    return cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC).clip(0, 255).astype(
        np.uint8)
