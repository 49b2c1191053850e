"""Occupancy grid maps in the ROS map_server format.

The one place the map conventions live:

- ``grid[row, col]`` with **row 0 at the bottom** (smallest y in the map's own frame) and col 0 at
  the left; image row 0 is the *top* of the picture, so images are flipped on load and save.
- Values as nav2 stores them: 0 free, 100 occupied, -1 unknown; ``scale`` mode keeps 0..100 in
  between and ``raw`` mode stores the pixel value itself when it is 0..100.
- ``origin = [x, y, yaw]`` is the pose, in the world (map) frame, of the lower-left corner of cell
  (row 0, col 0). A cell's centre is at ``(col + 0.5, row + 0.5) * resolution`` in the grid frame.
  A non-zero yaw rotates the grid about that corner (map_server accepts it; tagloc honours it).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from numpy.typing import ArrayLike, NDArray

from tagloc_cli.errors import MapError
from tagloc_cli.io_utils import atomic_path, check_input_file, write_text_atomic

FREE = 0
OCCUPIED = 100
UNKNOWN = -1
MODES = ("trinary", "scale", "raw")


@dataclass
class OccupancyMap:
    grid: NDArray[np.int8]  # (rows, cols), row 0 at the bottom
    resolution_m: float
    origin: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    occupied_thresh: float = 0.65
    free_thresh: float = 0.196
    _dist_cache: dict[float, NDArray[np.float32]] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self.grid = np.ascontiguousarray(self.grid, dtype=np.int8)
        self.origin = np.asarray(self.origin, dtype=np.float64).reshape(3)
        if self.grid.ndim != 2:
            raise MapError(f"map grid must be 2-D, got shape {self.grid.shape}")
        if not self.resolution_m > 0:
            raise MapError(f"map resolution must be positive, got {self.resolution_m!r}")
        self._cos = float(np.cos(self.origin[2]))
        self._sin = float(np.sin(self.origin[2]))

    # ------------------------------------------------------------------ shape

    @property
    def rows(self) -> int:
        return int(self.grid.shape[0])

    @property
    def cols(self) -> int:
        return int(self.grid.shape[1])

    @property
    def occupied(self) -> NDArray[np.bool_]:
        """Obstacle cells. As nav2's AMCL converts a map: exactly 100 is occupied."""
        return self.grid == OCCUPIED

    @property
    def free(self) -> NDArray[np.bool_]:
        """Cells a robot can be in. As nav2's AMCL: exactly 0 is free; 1..99 count as unknown."""
        return self.grid == FREE

    # ------------------------------------------------------------------ frames

    def world_to_grid(self, xy: ArrayLike) -> NDArray[np.float64]:
        """World points ``[..., 2]`` to continuous grid coordinates ``[..., 2]`` = (col, row)."""
        p = np.asarray(xy, dtype=np.float64)
        dx = p[..., 0] - self.origin[0]
        dy = p[..., 1] - self.origin[1]
        gx = (self._cos * dx + self._sin * dy) / self.resolution_m
        gy = (-self._sin * dx + self._cos * dy) / self.resolution_m
        return np.stack([gx, gy], axis=-1)

    def world_to_cell(self, xy: ArrayLike) -> NDArray[np.int64]:
        """World points ``[..., 2]`` to integer cells ``[..., 2]`` = (col, row) (floor)."""
        return np.floor(self.world_to_grid(xy)).astype(np.int64)

    def cell_to_world(self, cells: ArrayLike) -> NDArray[np.float64]:
        """Cells ``[..., 2]`` = (col, row) to the world position of their centres."""
        c = np.asarray(cells, dtype=np.float64) + 0.5
        gx = c[..., 0] * self.resolution_m
        gy = c[..., 1] * self.resolution_m
        x = self.origin[0] + self._cos * gx - self._sin * gy
        y = self.origin[1] + self._sin * gx + self._cos * gy
        return np.stack([x, y], axis=-1)

    def in_bounds(self, cells: ArrayLike) -> NDArray[np.bool_]:
        c = np.asarray(cells)
        return (c[..., 0] >= 0) & (c[..., 0] < self.cols) & (c[..., 1] >= 0) & (c[..., 1] < self.rows)

    def world_extent(self) -> tuple[float, float, float, float]:
        """(xmin, xmax, ymin, ymax) of the grid's corners in the world frame."""
        corners = np.array([[0, 0], [self.cols, 0], [0, self.rows], [self.cols, self.rows]], float)
        w = self.cell_to_world(corners - 0.5)
        return float(w[:, 0].min()), float(w[:, 0].max()), float(w[:, 1].min()), float(w[:, 1].max())

    def free_cells_world(self) -> NDArray[np.float64]:
        """Centres of all free cells, ``(K, 2)``, for uniform free-space sampling."""
        rows, cols = np.nonzero(self.free)
        return self.cell_to_world(np.stack([cols, rows], axis=-1))

    # ------------------------------------------------------------------ distance field

    def distance_field_m(self, max_dist_m: float) -> NDArray[np.float32]:
        """Distance from each cell centre to the nearest occupied cell centre, metres, capped.

        Computed once per cap and cached (the likelihood-field model and the beam model's
        sphere tracing both read it). A map without obstacles is ``max_dist_m`` everywhere.
        """
        key = float(max_dist_m)
        cached = self._dist_cache.get(key)
        if cached is not None:
            return cached
        occ = self.occupied
        d: NDArray[np.float32]
        if not occ.any():
            d = np.full(self.grid.shape, key, dtype=np.float32)
        else:
            # DEPARTURE: the exact Euclidean distance transform (OpenCV's DIST_MASK_PRECISE, Felzenszwalb
            # and Huttenlocher's algorithm), not nav2's map_cspace brushfire, which propagates each
            # obstacle cell's distance through a queue of neighbours and over-estimates the distance
            # in 10-16 % of the cells of real maps, by up to 0.17 m (0.05 m cells). nav2's own
            # map_cspace (since April 2025) also seeds that queue with an uninitialised distance and
            # can corrupt most of the field on some runs; nothing of it is copied here.
            # distanceTransform measures to the nearest zero pixel: obstacles are the zeros.
            src = np.where(occ, 0, 255).astype(np.uint8)
            raw = np.asarray(cv2.distanceTransform(src, cv2.DIST_L2, cv2.DIST_MASK_PRECISE))
            d = np.minimum(raw * np.float32(self.resolution_m), np.float32(key)).astype(np.float32)
        d.setflags(write=False)
        self._dist_cache[key] = d
        return d

    def distance_at(self, xy: ArrayLike, max_dist_m: float) -> NDArray[np.float32]:
        """Distance field looked up at world points; points off the map get ``max_dist_m``."""
        field_m = self.distance_field_m(max_dist_m)
        c = self.world_to_cell(xy)
        inside = self.in_bounds(c)
        out = np.full(c.shape[:-1], max_dist_m, dtype=np.float32)
        out[inside] = field_m[c[..., 1][inside], c[..., 0][inside]]
        return out


# ---------------------------------------------------------------------- load / save

_REQUIRED = ("image", "resolution", "origin")


def _check_thresh(value: Any, key: str, path: Path) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise MapError(f"map {str(path)!r}: {key} must be a number in [0, 1], got {value!r}") from None
    if not 0.0 <= v <= 1.0:
        raise MapError(f"map {str(path)!r}: {key} must be in [0, 1], got {v}")
    return v


def pixels_to_grid(
    image: NDArray[Any], *, mode: str, negate: bool, occupied_thresh: float, free_thresh: float,
) -> NDArray[np.int8]:
    """map_server's pixel rules on an image as read (row 0 = top); returns row 0 = bottom."""
    img = np.asarray(image)
    alpha = None
    if img.ndim == 3:
        if img.shape[2] == 4:
            alpha = img[..., 3]
            img = img[..., :3]
        avg = img.astype(np.float64).mean(axis=2)
    else:
        avg = img.astype(np.float64)
    maxval = 65535.0 if img.dtype == np.uint16 else 255.0
    if mode == "raw":
        val = np.where(avg <= 100, np.rint(avg), -1).astype(np.int8)
        return np.ascontiguousarray(val[::-1])
    p = avg / maxval if negate else (maxval - avg) / maxval
    out = np.full(p.shape, UNKNOWN, dtype=np.int8)
    occ = p > occupied_thresh
    free = p < free_thresh
    out[occ] = OCCUPIED
    out[free] = FREE
    if mode == "scale":
        mid = ~occ & ~free
        scaled = np.rint(99.0 * (p - free_thresh) / (occupied_thresh - free_thresh))
        out[mid] = scaled[mid].astype(np.int8)
        if alpha is not None:
            out[alpha == 0] = UNKNOWN
    return np.ascontiguousarray(out[::-1])


def load_map(path: Path | str) -> OccupancyMap:
    """Load a map_server YAML and its image."""
    path = Path(path)
    check_input_file(path, "map YAML", MapError)
    try:
        meta = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError):
        raise MapError(f"map {str(path)!r} is not a valid YAML file") from None
    if not isinstance(meta, dict):
        raise MapError(f"map {str(path)!r}: expected a mapping with keys {list(_REQUIRED)}")
    missing = [k for k in _REQUIRED if k not in meta]
    if missing:
        raise MapError(f"map {str(path)!r}: missing key(s) {missing}; a map_server YAML needs "
                       f"{list(_REQUIRED)}")
    try:
        resolution = float(meta["resolution"])
    except (TypeError, ValueError):
        raise MapError(f"map {str(path)!r}: resolution must be a number, got "
                       f"{meta['resolution']!r}") from None
    if not (resolution > 0 and np.isfinite(resolution)):
        raise MapError(f"map {str(path)!r}: resolution must be a positive finite number, got "
                       f"{resolution}")
    origin_raw = meta["origin"]
    if not isinstance(origin_raw, list) or len(origin_raw) != 3:
        raise MapError(f"map {str(path)!r}: origin must be [x, y, yaw], got {origin_raw!r}")
    try:
        origin = np.array([float(v) for v in origin_raw])
    except (TypeError, ValueError):
        raise MapError(f"map {str(path)!r}: origin must be three numbers, got {origin_raw!r}") from None
    if not np.all(np.isfinite(origin)):
        # a nan or inf origin (seen in real maps) would poison every world<->cell conversion
        raise MapError(f"map {str(path)!r}: origin must be three finite numbers [x, y, yaw], got "
                       f"{origin_raw!r}")
    occ_t = _check_thresh(meta.get("occupied_thresh", 0.65), "occupied_thresh", path)
    free_t = _check_thresh(meta.get("free_thresh", 0.196), "free_thresh", path)
    if free_t >= occ_t:
        raise MapError(f"map {str(path)!r}: free_thresh ({free_t}) must be below occupied_thresh "
                       f"({occ_t})")
    mode = str(meta.get("mode", "trinary"))
    if mode not in MODES:
        raise MapError(f"map {str(path)!r}: mode {mode!r} unknown; expected one of {list(MODES)}")
    negate_raw = meta.get("negate", 0)
    if negate_raw not in (0, 1, True, False):
        raise MapError(f"map {str(path)!r}: negate must be 0 or 1, got {negate_raw!r}")
    image_path = Path(str(meta["image"]))
    if not image_path.is_absolute():
        image_path = path.parent / image_path
    check_input_file(image_path, f"map {str(path)!r}: image", MapError)
    image = cv2.imread(str(image_path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise MapError(f"map {str(path)!r}: image {str(image_path)!r} could not be read "
                       "(expected pgm, png or bmp)")
    # OpenCV reads BGR(A): the channel mean does not care about the order, alpha stays last.
    grid = pixels_to_grid(image, mode=mode, negate=bool(negate_raw), occupied_thresh=occ_t,
                          free_thresh=free_t)
    return OccupancyMap(grid=grid, resolution_m=resolution, origin=origin, occupied_thresh=occ_t,
                        free_thresh=free_t)


def grid_to_pixels(grid: NDArray[np.int8]) -> NDArray[np.uint8]:
    """map_saver's rule (trinary): 254 free, 0 occupied, 205 unknown; row 0 = top."""
    g = np.asarray(grid)
    img = np.full(g.shape, 205, dtype=np.uint8)
    img[g == FREE] = 254
    img[g == OCCUPIED] = 0
    graded = (g > 0) & (g < 100)
    img[graded] = np.rint(255.0 - g[graded] * 2.55).astype(np.uint8)
    return np.ascontiguousarray(img[::-1])


def save_map(m: OccupancyMap, yaml_path: Path | str, image_name: str | None = None) -> None:
    """Write the map as map_server YAML + PGM (trinary mode), atomically."""
    yaml_path = Path(yaml_path)
    image_name = image_name or (yaml_path.stem + ".pgm")
    pixels = grid_to_pixels(m.grid)
    with atomic_path(yaml_path.parent / image_name) as tmp:
        ok, buf = cv2.imencode(".pgm", pixels)
        if not ok:
            raise MapError(f"could not encode map image {image_name!r}")
        tmp.write_bytes(buf.tobytes())
    meta = {
        "image": image_name,
        "mode": "trinary",
        "resolution": float(m.resolution_m),
        "origin": [float(v) for v in m.origin],
        "negate": 0,
        "occupied_thresh": float(m.occupied_thresh),
        "free_thresh": float(m.free_thresh),
    }
    write_text_atomic(yaml_path, yaml.safe_dump(meta, sort_keys=False, default_flow_style=None))
