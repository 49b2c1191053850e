"""Pinhole camera: intrinsics, extrinsics, and a fast renderer of walls, floor, ceiling and tags.

Rendering (grey levels, one frame in a few milliseconds):

- The world is vertical walls on a flat floor under a flat ceiling, so what a pixel sees
  depends only on its ray's azimuth and elevation. The azimuth and elevation of every pixel in
  the base_link frame are fixed by the mount and computed once. Per frame, one horizontal ray
  per azimuth bin (about 1.5 per image column) is cast on the map grid, giving the horizontal
  distance to the wall; each pixel then looks up its bin and is wall, floor or ceiling
  depending on the height at which its ray reaches that distance. This is exact for pitched
  cameras too, unlike a per-column Wolfenstein renderer.
- Each AprilTag (official orientation, white paper margin) is drawn with
  ``cv2.warpPerspective`` through the homography of its plane, supersampled and box-filtered
  for anti-aliased edges, and hidden where a wall is nearer than the tag along the pixel's ray.
- Distortion (plumb_bob), when configured, is applied by rendering an ideal pinhole image large
  enough to cover the distorted field of view and remapping it.
- Then optional motion blur (the mean of the scenes over the exposure's poses), Gaussian blur,
  an exposure gain and Gaussian pixel noise.

Pixel convention: OpenCV's (and ROS CameraInfo's): the centre of pixel i is at i.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from tagloc_cli import geometry as geo
from tagloc_cli.sim.config import CameraConfig
from tagloc_cli.sim.raycast import GridRaycaster
from tagloc_cli.tagmap import TagMap
from tagloc_cli.tags.families import BORDER_CELLS, official_tag_image

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]

# Grey levels of the scene (before distance shading); tags are printed on white paper.
_WALL_X = 172.0  # faces of constant x
_WALL_Y = 150.0  # faces of constant y
_BASEBOARD = 95.0
_FLOOR = 105.0
_CEILING = 200.0
_PAPER = 228.0
_INK = 28.0
_BASEBOARD_M = 0.08
_SUPERSAMPLE = 3
_FAR_M = 200.0


def intrinsics(cfg: CameraConfig) -> F64:
    """K for the configured size and horizontal field of view (principal point centred)."""
    f = 0.5 * cfg.width / np.tan(np.deg2rad(cfg.hfov_deg) / 2.0)
    return np.array([[f, 0.0, (cfg.width - 1) / 2.0], [0.0, f, (cfg.height - 1) / 2.0],
                     [0.0, 0.0, 1.0]])


def base_to_link(cfg: CameraConfig) -> tuple[F64, F64]:
    """(t_xyz, q_xyzw) of camera_link in base_link (pitch positive looks down, as in ROS)."""
    q = geo.quat_from_rpy(0.0, np.deg2rad(cfg.mount_pitch_deg), np.deg2rad(cfg.mount_yaw_deg))
    return np.array([cfg.mount_x_m, cfg.mount_y_m, cfg.mount_z_m]), q


def T_base_optical(cfg: CameraConfig) -> F64:
    t, q = base_to_link(cfg)
    T_bl = geo.se3_from_tq(t, q)
    T_lo = geo.se3_from_tq(np.zeros(3), geo.OPTICAL_FROM_BODY_QUAT_XYZW)
    return T_bl @ T_lo


@dataclass
class DrawnTag:
    tag_id: int
    min_side_px: float  # shortest edge of the black square in the image
    visible_fraction: float  # of its sheet's pixels, the share not hidden by walls
    T_cam_tag: F64  # true pose of the official tag frame in the optical frame


class CameraRenderer:
    def __init__(
        self,
        cfg: CameraConfig,
        raycaster: GridRaycaster,
        tagmap: TagMap,
        wall_height_m: float,
    ) -> None:
        self.cfg = cfg
        self.raycaster = raycaster
        self.tagmap = tagmap
        self.wall_height_m = float(wall_height_m)
        self.K = intrinsics(cfg)
        self.D = np.asarray(cfg.distortion, dtype=np.float64)
        self.T_base_opt = T_base_optical(cfg)
        self.distorted = bool(np.any(self.D != 0))
        W, H = cfg.width, cfg.height
        if self.distorted:
            # Where each output (distorted) pixel's ray lands in the ideal pinhole image.
            uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
            pts = np.stack([uu.ravel(), vv.ravel()], axis=-1).reshape(-1, 1, 2)
            # Iterate to convergence (the default 5 iterations leave errors in the corners).
            ideal = cv2.undistortPoints(
                pts, self.K, self.D, None, None, self.K,
                (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-6),
            ).reshape(H, W, 2)
            lo = np.floor(ideal.reshape(-1, 2).min(axis=0)) - 2
            hi = np.ceil(ideal.reshape(-1, 2).max(axis=0)) + 2
            self.offset = -lo
            self.canvas_w = int(hi[0] - lo[0]) + 1
            self.canvas_h = int(hi[1] - lo[1]) + 1
            self.map_x = (ideal[..., 0] + self.offset[0]).astype(np.float32)
            self.map_y = (ideal[..., 1] + self.offset[1]).astype(np.float32)
        else:
            self.offset = np.zeros(2)
            self.canvas_w, self.canvas_h = W, H
        self.K_canvas = self.K.copy()
        self.K_canvas[0, 2] += self.offset[0]
        self.K_canvas[1, 2] += self.offset[1]
        # Ray of every canvas pixel in base_link, scaled to unit horizontal length.
        cu, cv_ = np.meshgrid(np.arange(self.canvas_w, dtype=np.float64),
                              np.arange(self.canvas_h, dtype=np.float64))
        xn = (cu - self.K_canvas[0, 2]) / self.K_canvas[0, 0]
        yn = (cv_ - self.K_canvas[1, 2]) / self.K_canvas[1, 1]
        d_opt = np.stack([xn, yn, np.ones_like(xn)], axis=-1)
        d_base = d_opt @ self.T_base_opt[:3, :3].T
        horiz = np.hypot(d_base[..., 0], d_base[..., 1])
        self.az = np.arctan2(d_base[..., 1], d_base[..., 0])  # (Hc, Wc)
        self.tan_el = (d_base[..., 2] / np.maximum(horiz, 1e-9)).astype(np.float32)
        # Azimuth bins: finer than the pixel pitch at the image centre.
        az_lo, az_hi = float(self.az.min()), float(self.az.max())
        n_bins = int(np.ceil((az_hi - az_lo) * self.K[0, 0] * 1.5)) + 2
        self.az_bins = np.linspace(az_lo, az_hi, n_bins)
        step = (az_hi - az_lo) / (n_bins - 1)
        self.pix_bin = np.rint((self.az - az_lo) / step).astype(np.int32)
        self.cam_z = float(self.T_base_opt[2, 3])
        # Floor / ceiling hit distances per pixel (inf where the ray never reaches them).
        with np.errstate(divide="ignore"):
            self.floor_dist = np.where(self.tan_el < 0, self.cam_z / -self.tan_el, np.inf
                                       ).astype(np.float32)
            self.ceil_dist = np.where(self.tan_el > 0, (self.wall_height_m - self.cam_z)
                                      / self.tan_el, np.inf).astype(np.float32)
            self.base_dist = np.where(self.tan_el < 0, (self.cam_z - _BASEBOARD_M)
                                      / -self.tan_el, np.inf).astype(np.float32)
        self.floor_val = (_FLOOR * _shade(self.floor_dist)).astype(np.float32)
        self.ceil_val = (_CEILING * _shade(self.ceil_dist)).astype(np.float32)
        self._textures: dict[tuple[int, int], NDArray[np.float32]] = {}
        self.max_range = _FAR_M

    # ------------------------------------------------------------------ poses

    def T_map_optical(self, base_pose: F64) -> F64:
        return geo.se3_from_se2(np.asarray(base_pose, dtype=np.float64)) @ self.T_base_opt

    # ------------------------------------------------------------------ rendering

    def render(
        self, base_pose: F64, rng: np.random.Generator | None, *,
        blur_poses: F64 | None = None, gain: float = 1.0,
    ) -> tuple[NDArray[np.uint8], list[DrawnTag]]:
        """The image seen from a base_link pose in the map, and the tags drawn in it.

        With ``rng`` None no pixel noise is added (for tests); otherwise exactly one
        ``standard_normal`` array of the image's size is drawn per frame. ``blur_poses`` (K, 3):
        the robot's other poses during the exposure; the image is the mean of the scenes seen
        from all of them (motion blur as the sensor integrates it), the tags drawn are those of
        ``base_pose``. ``gain`` scales the scene's light (an exposure error), before the noise.
        """
        cfg = self.cfg
        img, drawn = self._scene(np.asarray(base_pose, dtype=np.float64))
        if blur_poses is not None and len(blur_poses):
            acc = img.astype(np.float32, copy=True)
            for p in np.asarray(blur_poses, dtype=np.float64):
                acc += self._scene(p)[0]
            img = acc / np.float32(len(blur_poses) + 1)
        if self.distorted:
            img = cv2.remap(img, self.map_x, self.map_y, cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REPLICATE)
        if cfg.blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), cfg.blur_sigma_px)
        if gain != 1.0:
            img = img * np.float32(gain)
        if rng is not None:
            noise = rng.standard_normal(img.shape, dtype=np.float32)
            if cfg.noise_std > 0:
                img = img + noise * np.float32(cfg.noise_std)
        np.maximum(img, 0.0, out=img)
        out = cv2.convertScaleAbs(img)  # rounds and saturates to 0..255 (values are >= 0 here)
        return np.asarray(out, dtype=np.uint8), drawn

    def skip(self, rng: np.random.Generator | None) -> None:
        """A frame that is not kept (dropped): :meth:`render`'s one noise draw, nothing rendered,
        so that the frames after it get the noise they get when it is rendered."""
        if rng is not None:
            rng.standard_normal(self.pix_bin.shape, dtype=np.float32)

    def _scene(self, pose: F64) -> tuple[NDArray[Any], list[DrawnTag]]:
        """The ideal pinhole scene (float32 grey levels) from a base_link pose, and its tags."""
        T_mo = self.T_map_optical(pose)
        cam_xy = T_mo[:2, 3]
        dist64, kind = self.raycaster.cast(cam_xy, pose[2] + self.az_bins, self.max_range)
        dist = np.minimum(dist64, self.max_range).astype(np.float32)
        shade = _shade(dist)
        wall_val = np.where(kind == 0, _WALL_X, _WALL_Y).astype(np.float32) * shade
        base_val = np.float32(_BASEBOARD) * shade
        dh: F32 = dist.take(self.pix_bin)
        # Per pixel: wall, or (further than where the ray meets the floor / ceiling) floor,
        # ceiling; the distances at which a ray drops below the baseboard / floor or rises
        # above the ceiling are fixed per pixel.
        img: NDArray[Any] = np.where(dh > self.base_dist, base_val.take(self.pix_bin),
                                     wall_val.take(self.pix_bin))
        img = np.where(dh > self.floor_dist, self.floor_val, img)
        img = np.where(dh > self.ceil_dist, self.ceil_val, img)
        drawn = self._draw_tags(img, pose, T_mo, dh)
        return img, drawn

    def _texture(self, tag_id: int, px_per_cell: int) -> NDArray[np.float32]:
        """Official tag with its white margin, 0 = ink, 1 = paper, (n, n) float32."""
        key = (tag_id, px_per_cell)
        tex = self._textures.get(key)
        if tex is None:
            cells = BORDER_CELLS[self.tagmap.family]
            side = cells * px_per_cell
            margin = round(self.cfg.tag_margin_cells * px_per_cell)
            tex = np.ones((side + 2 * margin, side + 2 * margin), np.float32)
            tag = official_tag_image(self.tagmap.family, tag_id, side)
            tex[margin:margin + side, margin:margin + side] = tag.astype(np.float32) / 255.0
            self._textures[key] = tex
        return tex

    def _draw_tags(self, img: F32, pose: F64, T_mo: F64, dh: F32) -> list[DrawnTag]:
        cfg = self.cfg
        cells = BORDER_CELLS[self.tagmap.family]
        T_om = geo.se3_inverse(T_mo)
        Hc, Wc = img.shape
        drawn: list[DrawnTag] = []
        for tid in self.tagmap.ids():
            tag = self.tagmap.tags[tid]
            T_ct = T_om @ tag.T_map_tag
            s = tag.size_m
            # The camera must be in front of the printed side: tag z points into the wall.
            cam_in_tag = geo.se3_inverse(T_ct)[:3, 3]
            if cam_in_tag[2] >= 0 or np.linalg.norm(T_ct[:3, 3]) > cfg.max_tag_distance_m:
                continue
            half = 0.5 * s * (1.0 + 2.0 * cfg.tag_margin_cells / cells)
            sheet = np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0],
                              [-half, half, 0]])
            pc = sheet @ T_ct[:3, :3].T + T_ct[:3, 3]
            if np.any(pc[:, 2] < 0.05):
                continue
            uv = pc[:, :2] / pc[:, 2:3] * self.K_canvas[[0, 1], [0, 1]] + self.K_canvas[:2, 2]
            x0 = int(np.floor(uv[:, 0].min())) - 1
            y0 = int(np.floor(uv[:, 1].min())) - 1
            x1 = int(np.ceil(uv[:, 0].max())) + 2
            y1 = int(np.ceil(uv[:, 1].max())) + 2
            x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, Wc), min(y1, Hc)
            if x1 - x0 < 3 or y1 - y0 < 3:
                continue
            black = np.array([[-s / 2, -s / 2, 0], [s / 2, -s / 2, 0], [s / 2, s / 2, 0],
                              [-s / 2, s / 2, 0]]) @ T_ct[:3, :3].T + T_ct[:3, 3]
            buv = black[:, :2] / black[:, 2:3] * self.K_canvas[[0, 1], [0, 1]]
            sides = np.linalg.norm(buv - np.roll(buv, 1, axis=0), axis=1)
            if sides.min() < 2.0:  # a speck: not worth drawing, nobody could detect it
                continue
            ss = _SUPERSAMPLE
            ppc = int(np.clip(np.ceil(sides.max() * ss / cells), 2, 24))
            tex = self._texture(tid, ppc)
            n_tex = tex.shape[0]
            # texture pixel (col, row) -> tag plane (X, Y): pixel centres at i + 0.5 of n_tex.
            A = np.array([[2 * half / n_tex, 0, -half + half / n_tex],
                          [0, 2 * half / n_tex, -half + half / n_tex],
                          [0, 0, 1.0]])
            R, t = T_ct[:3, :3], T_ct[:3, 3]
            Hm = self.K_canvas @ np.column_stack([R[:, 0], R[:, 1], t]) @ A
            # canvas pixel u -> supersampled bbox pixel j = ss (u - x0) + (ss - 1) / 2
            B = np.array([[ss, 0, -ss * x0 + (ss - 1) / 2], [0, ss, -ss * y0 + (ss - 1) / 2],
                          [0, 0, 1.0]])
            M = B @ Hm
            src = np.dstack([tex, np.ones_like(tex)])
            big = cv2.warpPerspective(src, M, ((x1 - x0) * ss, (y1 - y0) * ss),
                                      flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                      borderValue=(0.0, 0.0, 0.0, 0.0))
            small = cv2.resize(big, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
            alpha = small[..., 1]
            value = small[..., 0] / np.maximum(alpha, 1e-6)
            # Occlusion: horizontal distance to the tag's plane along each pixel's ray.
            n_w = -tag.T_map_tag[:3, 2]  # wall normal, out of the wall
            az = pose[2] + self.az[y0:y1, x0:x1]
            denom = n_w[0] * np.cos(az) + n_w[1] * np.sin(az)
            numer = float(n_w[:2] @ (tag.position_m[:2] - T_mo[:2, 3]))
            with np.errstate(divide="ignore", invalid="ignore"):
                t_plane = numer / denom
            visible = (t_plane > 0) & (t_plane <= dh[y0:y1, x0:x1] + 0.06)
            a = alpha * visible
            covered = float(alpha.sum())
            if covered <= 0:
                continue
            shade = _shade(np.where(visible, t_plane, 0.0).astype(np.float32))
            tag_val = (_INK + (_PAPER - _INK) * value) * shade
            patch = img[y0:y1, x0:x1]
            patch[...] = patch * (1.0 - a) + tag_val * a
            drawn.append(DrawnTag(tid, float(sides.min()), float(a.sum() / covered), T_ct))
        return drawn


def _shade(d: NDArray[np.float32] | F64) -> NDArray[np.float32]:
    """Mild darkening with distance (lights along the ceiling, darker far away)."""
    return (0.7 + 0.3 * np.exp(-np.asarray(d, dtype=np.float32) / 12.0)).astype(np.float32)
