"""Occupancy grid maps in the ROS map_server format.

The one place the map conventions live:

- ``grid[row, col]`` with **row 0 at the bottom** (smallest y in the map's own frame) and col 0 at
  the left; image row 0 is the *top* of the picture, so images are flipped on load and save.
- Values as nav2 stores them: 0 free, 100 occupied, -1 unknown; ``scale`` mode keeps 0..100 in
  between and ``raw`` mode stores the pixel value itself when it is 0..100.
- Pixels become values by nav2's current map_io rule (inclusive thresholds, ``round(100 * ratio)``
  in scale mode, an image's alpha making any pixel that is not opaque unknown, 16-bit samples
  reduced to 8 bits); the map YAML's ``tagloc_pixel_rule: nav2-jazzy`` or ``ros1`` picks the rule
  of nav2 up to Jazzy (strict thresholds, alpha averaged in trinary mode, 16-bit precision) or of
  ROS1 map_server (strict, ``1 + 98 * ratio`` truncated) instead.
- ``origin = [x, y, yaw]`` is the pose, in the world (map) frame, of the lower-left corner of cell
  (row 0, col 0). A cell's centre is at ``(col + 0.5, row + 0.5) * resolution`` in the grid frame.
  A non-zero yaw rotates the grid about that corner (map_server accepts it; tagloc honours it).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import cv2
import numpy as np
import yaml
from numpy.typing import ArrayLike, NDArray

from tagloc_cli.errors import MapError
from tagloc_cli.io_utils import atomic_path, check_input_file, read_yaml, write_text_atomic

T = TypeVar("T")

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
    # tables derived from this map alone (distance fields, the ray caster), by key: see memo
    _memo: dict[Any, Any] = field(default_factory=dict, repr=False, compare=False)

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

    @property
    def unrotated(self) -> bool:
        """The grid's axes are the world's (origin yaw 0): :meth:`unrotated_to_grid` applies."""
        return self._cos == 1.0 and self._sin == 0.0

    def unrotated_to_grid(self, xy: NDArray[np.float64], out: NDArray[np.float64] | None = None
                          ) -> NDArray[np.float64]:
        """:meth:`world_to_grid` of an :attr:`unrotated` map, as ``(xy - origin) / resolution``
        (into ``out``, which may be ``xy``, when given).

        PERF: 2 passes instead of 10. The same cells: finite points get the same values but for a
        zero's sign (``1 dx + 0 dy`` is ``dx`` otherwise), non-finite ones an inf or NaN where
        world_to_grid gives NaN (off every grid either way). Not inside world_to_grid: for
        ``y = +-inf`` this keeps a finite column where world_to_grid's is NaN.
        """
        if not self.unrotated:
            raise ValueError(f"unrotated_to_grid on a map rotated by {self.origin[2]} rad")
        g = np.subtract(xy, self.origin[:2], out=out)
        g /= self.resolution_m
        return g

    def world_to_cell(self, xy: ArrayLike) -> NDArray[np.int64]:
        """World points ``[..., 2]`` to integer cells ``[..., 2]`` = (col, row) (floor).

        Points too far off (1e300 m, or any on a map of 1e-300 m cells) or not finite get a cell
        far outside every grid, silently: an int64 cannot hold their grid coordinates, and numpy
        would print its own warnings beside the caller's one-line error.
        """
        with np.errstate(over="ignore", invalid="ignore"):
            g = np.floor(self.world_to_grid(xy))
        g = np.nan_to_num(g, copy=False, nan=-1.0)
        return np.clip(g, -2.0**62, 2.0**62, out=g).astype(np.int64)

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
        """Centres of all free cells, ``(K, 2)``, read-only, for uniform free-space sampling:
        computed once per map object (1.5-5 ms on the corridor map), so a map cached by a worker
        keeps them for the next case."""
        return self.memo(("free_cells_world",), self._free_cells_world)

    def _free_cells_world(self) -> NDArray[np.float64]:
        rows, cols = np.nonzero(self.free)
        cells = self.cell_to_world(np.stack([cols, rows], axis=-1))
        cells.setflags(write=False)
        return cells

    # ------------------------------------------------------------------ distance field

    def distance_field_m(self, max_dist_m: float) -> NDArray[np.float32]:
        """Distance from each cell centre to the nearest occupied cell centre, metres, capped.

        Computed once per cap and cached (the likelihood-field model and the beam model's
        sphere tracing both read it). A map without obstacles is ``max_dist_m`` everywhere.
        """
        key = float(max_dist_m)
        return self.memo(("distance_field_m", key), lambda: self._distance_field(key))

    def _distance_field(self, max_dist_m: float) -> NDArray[np.float32]:
        occ = self.occupied
        d: NDArray[np.float32]
        if not occ.any():
            d = np.full(self.grid.shape, max_dist_m, dtype=np.float32)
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
            d = np.minimum(raw * np.float32(self.resolution_m), np.float32(max_dist_m)).astype(np.float32)
        d.setflags(write=False)
        return d

    def memo(self, key: Any, build: Callable[[], T]) -> T:
        """``build()``, once per ``key`` for this map object: for tables that depend on the map
        and on the parameters in ``key`` only (a map cached by a worker keeps them for the
        next case, :mod:`tagloc_cli.worker_cache`). They must be read-only."""
        if key not in self._memo:
            self._memo[key] = build()
        return self._memo[key]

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


# The pixel -> occupancy rule of three map servers; the map YAML's `tagloc_pixel_rule` key (or
# load_map's `pixel_rule`) picks one. All three read the image into the same 16-bit quanta that
# GraphicsMagick (nav2's image library, 16-bit build on Ubuntu) holds: an 8-bit sample v is
# 257 * v, a 16-bit sample is itself, a PGM with another maxval is scaled to 0..65535.
PIXEL_RULES = ("nav2", "nav2-jazzy", "ros1")
PIXEL_RULE_KEY = "tagloc_pixel_rule"
_QMAX = 65535


def _quanta(image: NDArray[Any], maxval: int | None) -> tuple[NDArray[np.int64], NDArray[np.int64] | None]:
    """Image as OpenCV reads it (grey or B, G, R[, A]; 8 / 16 bit) -> grey or R, G, B quanta, alpha."""
    img = np.asarray(image)
    if img.dtype == np.uint8:
        full = 255
    elif img.dtype == np.uint16:
        full = _QMAX
    else:
        raise MapError(f"map image has {img.dtype} samples; expected 8-bit or 16-bit")
    q = img.astype(np.int64)
    if maxval is not None and maxval != full:
        # GraphicsMagick's ScaleAnyToQuantum: (MaxRGB * v) / maxval + 0.5, truncated
        q = np.minimum((_QMAX * q * 2 + maxval) // (2 * maxval), _QMAX)
    elif full == 255:
        q = q * 257
    if q.ndim == 2:
        q = q[..., None]
    alpha = None
    if q.shape[2] in (2, 4):
        alpha = q[..., -1]
        q = q[..., :-1]
    if q.shape[2] == 3:
        q = q[..., ::-1]  # BGR -> RGB
    return q, alpha  # q: one channel (grey, R = G = B in all three servers) or R, G, B


def _rgb_sum(q: NDArray[np.int64]) -> NDArray[np.int64]:
    """R + G + B of each pixel (3 * grey for a one-channel image)."""
    return 3 * q[..., 0] if q.shape[2] == 1 else q.sum(axis=2)


def _channel_mean(q: NDArray[np.int64], alpha: NDArray[np.int64] | None) -> NDArray[np.float64]:
    """Mean of R, G, B, and of alpha too when given."""
    if alpha is None:
        return _rgb_sum(q) / 3
    return (_rgb_sum(q) + alpha) / 4


def _nav2(q: NDArray[np.int64], alpha: NDArray[np.int64] | None, mode: str, negate: bool,
          occ_t: float, free_t: float) -> NDArray[np.int8]:
    """nav2's map_io since April 2025 (Eigen loader): 8-bit grey, float32, inclusive thresholds."""
    # GraphicsMagick's Rec.601 intensity (306 R + 601 G + 117 B) >> 10, then its 8-bit export
    # (quantum / 257, truncated); exact for grey pixels.
    if q.shape[2] == 1:
        grey = q[..., 0] // 257
    else:
        grey = ((306 * q[..., 0] + 601 * q[..., 1] + 117 * q[..., 2]) >> 10) // 257
    return _nav2_grey(grey, alpha, mode, negate, occ_t, free_t)


def _nav2_grey(grey: NDArray[Any], alpha: NDArray[np.int64] | None, mode: str, negate: bool,
               occ_t: float, free_t: float) -> NDArray[np.int8]:
    """:func:`_nav2` from the 8-bit grey levels (any integer dtype) on."""
    if mode == "raw":  # the grey level itself when 0..100; negate and alpha play no part
        return np.where(grey <= 100, grey, UNKNOWN).astype(np.int8)
    f32 = np.float32
    n = grey.astype(f32) / f32(255)
    if not negate:
        n = f32(1) - n
    out = np.full(n.shape, UNKNOWN, dtype=np.int8)
    out[n >= f32(occ_t)] = OCCUPIED
    out[n <= f32(free_t)] = FREE
    if mode == "scale":
        mid = (n > f32(free_t)) & (n < f32(occ_t))
        x = ((n - f32(free_t)) / f32(occ_t - free_t)) * f32(100)
        # Eigen's round(): half away from zero (x > 0 here)
        out[mid] = np.floor(x.astype(np.float64) + 0.5)[mid].astype(np.int8)
    if alpha is not None:  # any pixel not fully opaque is unknown, in trinary and scale alike
        out[alpha // 257 < 255] = UNKNOWN
    return out


def _nav2_jazzy(q: NDArray[np.int64], alpha: NDArray[np.int64] | None, mode: str, negate: bool,
                occ_t: float, free_t: float) -> NDArray[np.int8]:
    """nav2's map_io through Jazzy (per-pixel loop): channel mean, double, strict thresholds."""
    # trinary averages the opacity in with R, G, B: an opaque 205 pixel is free
    shade = _channel_mean(q, alpha if mode == "trinary" else None) / _QMAX
    if mode == "raw":
        v = np.floor(shade * 255 + 0.5)  # std::round
        return np.where((v >= 0) & (v <= 100), v, UNKNOWN).astype(np.int8)
    occ = shade if negate else 1.0 - shade
    out = np.full(occ.shape, UNKNOWN, dtype=np.int8)
    opaque = np.ones(occ.shape, bool) if (alpha is None or mode != "scale") else alpha == _QMAX
    mid = opaque & ~(occ > occ_t) & ~(occ < free_t)
    out[opaque & (occ > occ_t)] = OCCUPIED
    out[opaque & (occ < free_t)] = FREE
    if mode == "scale":
        scaled = np.rint((occ - free_t) / (occ_t - free_t) * 100.0)  # std::rint: half to even
        out[mid] = scaled[mid].astype(np.int8)
    return out


def _ros1(q: NDArray[np.int64], alpha: NDArray[np.int64] | None, mode: str, negate: bool,
          occ_t: float, free_t: float) -> NDArray[np.int8]:
    """ROS1 map_server (noetic image_loader): 8-bit channel mean, strict, 1 + 98 * ratio."""
    v8 = q >> 8  # SDL reads 8 bits a sample: the high byte of a 16-bit one
    a8 = None if alpha is None else alpha >> 8
    avg = _channel_mean(v8, a8 if mode == "trinary" else None)  # trinary averages alpha in
    if negate:
        avg = 255 - avg
    if mode == "raw":  # the mean itself, truncated to a byte and stored as int8 (wraps)
        return np.floor(avg).astype(np.uint8).view(np.int8)
    occ = (255 - avg) / 255.0
    out = np.full(occ.shape, UNKNOWN, dtype=np.int8)
    mid = ~(occ > occ_t) & ~(occ < free_t)
    out[occ > occ_t] = OCCUPIED
    out[occ < free_t] = FREE
    if mode == "scale":
        if a8 is not None:
            mid &= a8 != 0  # `alpha < 1.0` on a 0..255 byte: only a fully transparent pixel
        ratio = (occ - free_t) / (occ_t - free_t)
        out[mid] = np.floor(1 + 98 * ratio)[mid].astype(np.int8)  # assigned to unsigned char
    return out


_RULES = {"nav2": _nav2, "nav2-jazzy": _nav2_jazzy, "ros1": _ros1}


def pixels_to_grid(
    image: NDArray[Any], *, mode: str, negate: bool, occupied_thresh: float, free_thresh: float,
    rule: str = "nav2", maxval: int | None = None,
) -> NDArray[np.int8]:
    """A map server's pixel rules on an image as OpenCV reads it (row 0 = top, B, G, R[, A]).

    ``rule``: ``nav2`` (nav2's map_io today), ``nav2-jazzy`` (nav2 up to Jazzy) or ``ros1``
    (ROS1 map_server). ``maxval``: a PGM's declared maximum, when not 255 / 65535. Returns the
    grid with row 0 at the bottom.
    """
    if rule not in _RULES:
        raise MapError(f"pixel rule {rule!r} unknown; expected one of {list(PIXEL_RULES)}")
    img = np.asarray(image)
    if rule == "nav2" and img.dtype == np.uint8 and img.ndim == 2 and maxval in (None, 255) \
            and mode != "raw":
        # PERF: an 8-bit grey image (most maps) is its own grey level in nav2's rule:
        # (257 v) // 257 = v; without the int64 quanta (the corridor map's load 12 -> 5 ms)
        out = _nav2_grey(img, None, mode, negate, occupied_thresh, free_thresh)
    else:
        q, alpha = _quanta(image, maxval)
        out = _RULES[rule](q, alpha, mode, negate, occupied_thresh, free_thresh)
    return np.ascontiguousarray(out[::-1])


def _pnm_maxval(path: Path) -> int | None:
    """The maxval of a PGM / PPM file (OpenCV leaves samples unscaled), else None."""
    with path.open("rb") as f:
        head = f.read(1024)
    if head[:2] not in (b"P2", b"P3", b"P5", b"P6"):
        return None
    tokens: list[bytes] = []
    for line in head[2:].splitlines():
        tokens += line.split(b"#", 1)[0].split()
        if len(tokens) >= 3:
            try:
                maxval = int(tokens[2])
            except ValueError:
                return None
            return maxval if 0 < maxval <= _QMAX else None
    return None


def load_map(path: Path | str, pixel_rule: str | None = None) -> OccupancyMap:
    """Load a map_server YAML and its image.

    ``pixel_rule`` (else the YAML's ``tagloc_pixel_rule``, else ``nav2``) names the map server
    whose pixel rule is followed; see ``pixels_to_grid``.
    """
    path = Path(path)
    check_input_file(path, "map YAML", MapError)
    meta = read_yaml(path, "map", MapError)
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
    rule = pixel_rule if pixel_rule is not None else str(meta.get(PIXEL_RULE_KEY, "nav2"))
    if rule not in PIXEL_RULES:
        raise MapError(f"map {str(path)!r}: {PIXEL_RULE_KEY} {rule!r} unknown; expected one of "
                       f"{list(PIXEL_RULES)}")
    image_path = Path(str(meta["image"]))
    if not image_path.is_absolute():
        image_path = path.parent / image_path
    check_input_file(image_path, f"map {str(path)!r}: image", MapError)
    image = cv2.imread(str(image_path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise MapError(f"map {str(path)!r}: image {str(image_path)!r} could not be read "
                       "(expected pgm, png or bmp)")
    if image.dtype not in (np.uint8, np.uint16):
        raise MapError(f"map {str(path)!r}: image {str(image_path)!r} has {image.dtype} samples; "
                       "expected 8-bit or 16-bit")
    grid = pixels_to_grid(image, mode=mode, negate=bool(negate_raw), occupied_thresh=occ_t,
                          free_thresh=free_t, rule=rule, maxval=_pnm_maxval(image_path))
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
