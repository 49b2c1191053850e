"""Replay-time degradations of the tag pipeline: what a real deployment does to the tags, without
a new log (issue 19's sensitivity study).

:class:`Degradation` (checked values, by name) says how large each error is; :func:`degrade`
applies them to what :class:`~.fusion.TagFusion` is built from:

- ``tag_map_m`` / ``tag_map_yaw_deg``: every tag of the map moved by exactly this distance in a
  random horizontal direction and turned about the vertical by +-this angle (a random sign per
  tag): a tag map surveyed to a few centimetres;
- ``focal_pct`` / ``principal_px``: the intrinsics the replay uses are off by this (fx and fy
  scaled by 1 +- focal_pct / 100, one sign per run; cx and cy each moved by +-principal_px);
- ``mount_yaw_deg`` / ``mount_m``: the camera mount the TF says is off by this (turned about the
  base's vertical by +-the angle; moved by the distance in a random horizontal direction);
- ``detection_dropout``: each detection lost with this probability (occlusion, glare);
- ``false_id_rate``: each detection read as another tag of the map with this probability (a
  mis-decode of a small or blurred tag);
- ``false_random_rate``: per frame, the probability of a false detection of a random known tag at
  a random image position (a detection of a pattern that is not a tag).

Every draw comes from the Generators of :func:`degradation_rngs` (seeded from the run's seed and
the degradation's own ``seed``): the same seed gives the same errors, bit for bit. The errors of
the map and of the calibration are drawn once per run (systematic, as a real survey's or
calibration's are); detections are drawn frame by frame.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from tagloc_cli import geometry as geo
from tagloc_cli.diagnostics import Counters
from tagloc_cli.errors import ParamError
from tagloc_cli.fusion.source import DetectionSource, Sighting

# name -> (what it is, unit, lowest, highest): the checks and `tagloc experiment --sweep`'s list
REPLAY_DEGRADATIONS: dict[str, tuple[str, str, float, float]] = {
    "tag_map_m": ("each tag moved this far in a random horizontal direction", "m", 0.0, 2.0),
    "tag_map_yaw_deg": ("each tag turned about the vertical by +-this", "deg", 0.0, 45.0),
    "focal_pct": ("camera fx, fy off by +-this percentage", "%", 0.0, 50.0),
    "principal_px": ("camera cx, cy each off by +-this", "px", 0.0, 200.0),
    "mount_yaw_deg": ("camera mount turned about the vertical by +-this", "deg", 0.0, 45.0),
    "mount_m": ("camera mount moved this far in a random horizontal direction", "m", 0.0, 1.0),
    "detection_dropout": ("probability that a detection is lost", "", 0.0, 1.0),
    "false_id_rate": ("probability that a detection is read as another tag", "", 0.0, 1.0),
    "false_random_rate": ("probability per frame of a false detection at a random position", "",
                          0.0, 1.0),
}


@dataclass(frozen=True)
class Degradation:
    tag_map_m: float = 0.0
    tag_map_yaw_deg: float = 0.0
    focal_pct: float = 0.0
    principal_px: float = 0.0
    mount_yaw_deg: float = 0.0
    mount_m: float = 0.0
    detection_dropout: float = 0.0
    false_id_rate: float = 0.0
    false_random_rate: float = 0.0
    seed: int = 0  # mixed with the run's seed: the same run seed can see other errors

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], where: str = "degradation") -> Degradation:
        """Checked values by name; an unknown name is refused with the list of known ones."""
        out: dict[str, Any] = {}
        for name, raw in values.items():
            if name == "seed":
                if isinstance(raw, bool) or not isinstance(raw, int) or raw < 0:
                    raise ParamError(f"{where} seed: expected an integer >= 0, got {raw!r}")
                out["seed"] = raw
                continue
            out[name] = check_value(name, raw, where)
        return cls(**out)

    @property
    def active(self) -> bool:
        return any(getattr(self, n) != 0 for n in REPLAY_DEGRADATIONS)

    def to_dict(self) -> dict[str, float]:
        return {n: getattr(self, n) for n in (*REPLAY_DEGRADATIONS, "seed") if getattr(self, n) != 0}


def check_value(name: str, raw: Any, where: str = "degradation") -> float:
    """``raw`` as the float ``name`` takes, in its range; ParamError naming both otherwise."""
    if name not in REPLAY_DEGRADATIONS:
        close = difflib.get_close_matches(name, list(REPLAY_DEGRADATIONS), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ParamError(f"{where}: unknown degradation {name!r}{hint}; known: "
                         f"{sorted(REPLAY_DEGRADATIONS)}")
    _, unit, lo, hi = REPLAY_DEGRADATIONS[name]
    return check_number(name, raw, unit, lo, hi, where)


def check_number(name: str, raw: Any, unit: str, lo: float, hi: float, where: str) -> float:
    """``raw`` as a float in ``[lo, hi]``; a ParamError naming ``where``, ``name`` and the range
    otherwise (a degradation's size, at replay or at simulate time)."""
    try:
        v = float(raw)
    except (TypeError, ValueError):
        raise ParamError(f"{where} {name}: expected a number, got {raw!r}") from None
    if not (math.isfinite(v) and lo <= v <= hi):
        raise ParamError(f"{where} {name}: {raw!r} is out of range; expected {lo:g}..{hi:g}"
                         f"{' ' + unit if unit else ''}")
    return v


def degradation_rngs(d: Degradation, run_seed: int) -> tuple[np.random.Generator, ...]:
    """Three independent Generators (tag map, calibration, detections) for one run."""
    root = np.random.default_rng(np.random.SeedSequence([int(run_seed), int(d.seed), 19]))
    return tuple(root.spawn(3))


# ------------------------------------------------------------------------ systematic errors


def degrade_tagmap(tagmap: Any, d: Degradation, rng: np.random.Generator) -> Any:
    """A copy of ``tagmap`` with each tag moved by ``tag_map_m`` and turned by +-``tag_map_yaw_deg``.

    Draws two uniforms per tag (in id order) whatever the sizes, so the direction of a tag's move
    does not depend on the yaw's size."""
    out = dataclasses.replace(tagmap, tags=dict(tagmap.tags))
    yaw = math.radians(d.tag_map_yaw_deg)
    for tid in sorted(tagmap.tags):
        t = tagmap.tags[tid]
        u = rng.random(2)
        direction = 2.0 * math.pi * u[0]
        shift = np.array([math.cos(direction), math.sin(direction), 0.0]) * d.tag_map_m
        turn = yaw if u[1] < 0.5 else -yaw
        R = geo.quat_to_matrix(geo.quat_from_yaw(turn)) @ geo.quat_to_matrix(t.orientation_xyzw)
        out.tags[tid] = dataclasses.replace(
            t, position_m=np.asarray(t.position_m, dtype=np.float64) + shift,
            orientation_xyzw=geo.matrix_to_quat(R))
    return out


def degrade_camera(camera: Any, d: Degradation, rng: np.random.Generator) -> Any:
    """The intrinsics the replay will believe: fx, fy scaled by 1 +- focal_pct / 100, the
    principal point moved by +-principal_px per axis (three signs drawn, always)."""
    signs = np.where(rng.random(3) < 0.5, -1.0, 1.0)
    K = np.array(camera.K, dtype=np.float64, copy=True)
    scale = 1.0 + signs[0] * d.focal_pct / 100.0
    K[0, 0] *= scale
    K[1, 1] *= scale
    K[0, 2] += signs[1] * d.principal_px
    K[1, 2] += signs[2] * d.principal_px
    return dataclasses.replace(camera, K=K)


def mount_error(d: Degradation, rng: np.random.Generator) -> np.ndarray:
    """The 4x4 error E: the replay places the camera at E @ T_base_cam (the TF's mount).

    Draws two uniforms (sign of the turn, direction of the shift), always."""
    u = rng.random(2)
    yaw = math.radians(d.mount_yaw_deg) * (1.0 if u[0] < 0.5 else -1.0)
    direction = 2.0 * math.pi * u[1]
    E = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    E[:2, :2] = [[c, -s], [s, c]]
    E[:2, 3] = [d.mount_m * math.cos(direction), d.mount_m * math.sin(direction)]
    return E


class MountErrorTF:
    """The log's TF for the camera placement, with every looked-up transform put through E.

    Only :class:`~.fixes.FrameFixes` gets it (it looks up base -> camera alone): the laser and
    the odometry keep the log's own TF."""

    def __init__(self, tf: Any, E: np.ndarray) -> None:
        self._tf = tf
        self._E = E

    def lookup(self, target: str, source: str, stamp_ns: int) -> np.ndarray:
        return self._E @ np.asarray(self._tf.lookup(target, source, stamp_ns))

    def __getattr__(self, name: str) -> Any:  # can_transform, is_static_chain, frames
        return getattr(self._tf, name)


# ------------------------------------------------------------------------ detections


class DegradedSource:
    """A :class:`~.source.DetectionSource` whose sightings are lost, mis-read or made up.

    Wrong-id and random-position detections go through the same pose estimate and distance
    gate as the images' real ones; they reach the fixes as a real detector's would."""

    def __init__(self, inner: DetectionSource, d: Degradation, tagmap: Any, camera: Any,
                 params: Any, counters: Counters, rng: np.random.Generator) -> None:
        self.inner = inner
        self.d = d
        self.tagmap = tagmap
        self.camera = camera
        self.p = params
        self.counters = counters
        self.rng = rng
        self.ids = np.array(sorted(tagmap.tags), dtype=np.int64)
        self.role, self.topic, self.family = inner.role, inner.topic, inner.family
        self.frame_counter = inner.frame_counter

    # The inner source counts the frames and the unknown ids; these pass its counts through.
    @property
    def n_frames(self) -> int:
        return self.inner.n_frames

    @n_frames.setter
    def n_frames(self, value: int) -> None:
        self.inner.n_frames = value

    @property
    def unknown_ids(self) -> dict[int, int]:
        return self.inner.unknown_ids

    @unknown_ids.setter
    def unknown_ids(self, value: dict[int, int]) -> None:
        self.inner.unknown_ids = value

    def is_frame(self, ev: Any) -> bool:
        return self.inner.is_frame(ev)

    def read(self, ev: Any) -> Iterable[Sighting] | None:
        sightings = self.inner.read(ev)
        if sightings is None:
            return None
        return self._degraded(sightings)

    def _degraded(self, sightings: Iterable[Sighting]) -> Iterator[Sighting]:
        d, rng = self.d, self.rng
        for s in sightings:
            u = rng.random(2)  # always two per detection: lost?, mis-read?
            if u[0] < d.detection_dropout:
                self.counters.add("degrade_dropped")
                continue
            if u[1] < d.false_id_rate and self.ids.size > 1:
                others = self.ids[self.ids != s.det.id]
                wrong = int(others[rng.integers(others.size)])
                s2 = self._relabel(s, wrong)
                if s2 is not None:
                    self.counters.add("degrade_false_id")
                    yield s2
                continue
            yield s
        if rng.random() < d.false_random_rate and self.ids.size and self.camera is not None:
            made = self._random_sighting()
            if made is not None:
                self.counters.add("degrade_false_random")
                yield made

    def _relabel(self, s: Sighting, tag_id: int) -> Sighting | None:
        det = dataclasses.replace(s.det, id=tag_id)
        if self.camera is None or not np.all(np.isfinite(det.corners_px)):
            return Sighting(det, dataclasses.replace(s.est, tag_id=tag_id))  # a pose-only record
        return self._estimate(det)

    def _random_sighting(self) -> Sighting | None:
        """A false tag: a known id seen at a random place in the image, 1-6 m away, tilted."""
        from tagloc_cli.tags.detection import Detection, quad_center
        from tagloc_cli.tags.pose import tag_object_points

        rng, cam = self.rng, self.camera
        tag_id = int(self.ids[rng.integers(self.ids.size)])
        size = self.tagmap.size_of(tag_id)
        u = rng.random(5)
        px = np.array([0.15 + 0.7 * u[0], 0.15 + 0.7 * u[1]]) * [cam.width, cam.height]
        dist = 1.0 + 5.0 * u[2]
        ray = np.linalg.solve(cam.K, np.array([px[0], px[1], 1.0]))
        t = ray / np.linalg.norm(ray) * dist
        # Facing the camera (tag z towards it), turned in-plane and tilted about its y axis.
        R_front = np.diag([1.0, -1.0, -1.0])
        roll, tilt = math.pi * (2 * u[3] - 1), math.radians(50) * (2 * u[4] - 1)
        Rz = np.array([[math.cos(roll), -math.sin(roll), 0], [math.sin(roll), math.cos(roll), 0],
                       [0, 0, 1]])
        Ry = np.array([[math.cos(tilt), 0, math.sin(tilt)], [0, 1, 0],
                       [-math.sin(tilt), 0, math.cos(tilt)]])
        pts = tag_object_points(size) @ (R_front @ Rz @ Ry).T + t
        corners = cam.project(pts) + 0.5  # the official pixel convention (tags.detect)
        det = Detection(tag_id, corners, quad_center(corners), family=self.family)
        return self._estimate(det)

    def _estimate(self, det: Any) -> Sighting | None:
        from tagloc_cli.tags.pose import DegenerateTagError, estimate_tag_pose

        try:
            # as ImageSource: no pixel-noise covariance, the level-base refinement makes its own
            est = estimate_tag_pose(det, self.camera, self.tagmap.size_of(det.id),
                                    sigma_px=self.p.tag_sigma_px, covariance=False)
        except DegenerateTagError:
            return None
        if est.distance_m > self.p.tag_max_distance_m:
            return None
        return Sighting(det, est)


def degrade_inputs(d: Degradation, run_seed: int, tagmap: Any, camera: Any, tf: Any,
                   counters: Counters) -> tuple[Any, Any, Any, np.random.Generator]:
    """(tag map, camera, TF) with the systematic errors of ``d`` applied, and the Generator the
    detections' errors draw from (:class:`DegradedSource`); build the source with the camera
    and map returned, so that its pose estimates use the wrong intrinsics too."""
    map_rng, calib_rng, det_rng = degradation_rngs(d, run_seed)
    tagmap = degrade_tagmap(tagmap, d, map_rng)
    if camera is not None:
        camera = degrade_camera(camera, d, calib_rng)
    tf = MountErrorTF(tf, mount_error(d, calib_rng))
    counters.warn_once("degradation", f"replay-time degradation applied: {d.to_dict()}")
    return tagmap, camera, tf, det_rng
