"""``plan_tags``: route + map -> laser information, blind stretches, the tags that fix them."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from tagloc_cli.errors import PlanError
from tagloc_cli.maps import OccupancyMap
from tagloc_cli.planning.candidates import (
    Candidates,
    camera_poses,
    fix_sigma_m,
    visibility,
    wall_candidates,
)
from tagloc_cli.planning.cover import greedy_cover, stretches
from tagloc_cli.planning.information import (
    DriftModel,
    position_information,
    predict_drift,
    scan_information,
    weakest,
)
from tagloc_cli.planning.sensors import CameraGeometry, LaserGeometry, TagSpec
from tagloc_cli.sim.raycast import GridRaycaster
from tagloc_cli.tagmap import TagMap, TagPose, wall_tag_orientation
from tagloc_cli.tags.families import FAMILY_SIZES

F64 = NDArray[np.float64]
Progress = Callable[[str], None]


#: The family of the planned tags (the tag map's), whose ids the plan numbers.
PLAN_FAMILY = "tag36h11"


@dataclass(frozen=True)
class PlanOptions:
    max_drift_m: float = 0.4
    step_m: float = 0.1
    spacing_m: float = 0.5  # between candidates along a wall
    max_tags: int = 100
    first_id: int = 0
    camera_rate_hz: float = 5.0
    speed_mps: float = 0.5

    def check(self) -> None:
        for name, value in (("--max-drift-m", self.max_drift_m), ("--step-m", self.step_m),
                            ("--spacing-m", self.spacing_m), ("--speed-mps", self.speed_mps)):
            if not value > 0:
                raise PlanError(f"{name} must be > 0, got {value:g}")
        if self.camera_rate_hz < 0:
            raise PlanError(f"--camera-rate-hz must be >= 0, got {self.camera_rate_hz:g}")
        if self.max_tags < 0 or self.first_id < 0:
            raise PlanError("--max-tags and --first-id must be >= 0")
        if self.first_id >= FAMILY_SIZES[PLAN_FAMILY]:
            raise PlanError(f"--first-id {self.first_id} is not a {PLAN_FAMILY} id; expected 0 .. "
                            f"{FAMILY_SIZES[PLAN_FAMILY] - 1}")


@dataclass(frozen=True)
class Stretch:
    start_m: float
    end_m: float
    peak_before_m: float
    peak_after_m: float
    tags_seen: list[int] = field(default_factory=list)  # ids of the chosen tags seen in it


@dataclass(frozen=True)
class PlanResult:
    poses: F64  # (N, 3) route poses at equal arc length
    s_m: F64  # (N,) their arc lengths
    weakest_info: F64  # (N,) smallest eigenvalue of one scan's position information, 1/m^2
    weakest_dir_rad: F64  # (N,) its direction (map frame, folded into (-pi/2, pi/2])
    yaw_info: F64  # (N,) one scan's information about yaw alone, 1/rad^2
    std_along_before_m: F64  # (N,) predicted std along the weakest direction, no tags
    drift_before_m: F64  # (N,) predicted worst-direction std, no tags
    drift_after_m: F64  # (N,) with the chosen tags
    candidates: Candidates
    chosen: list[int]  # candidate indices, in tag id order (route order)
    visible: NDArray[np.bool_]  # (N, C)
    stretches: list[Stretch]
    reached: bool
    tagmap: TagMap
    max_detect_m: float

    def ids_by_candidate(self) -> dict[int, int]:
        """Candidate index -> tag id (ids were given in the order of ``chosen``)."""
        return dict(zip(self.chosen, sorted(self.tagmap.tags), strict=True))


def _why_no_candidate(occ: OccupancyMap, poses: F64, cands: Candidates, camera: CameraGeometry,
                      tag: TagSpec, d_max: float) -> str:
    if len(cands.xy) == 0:
        return (f"no wall face within reach: a {tag.size_m:g} m tag is {tag.min_px:g} px across "
                f"only up to {d_max:.2f} m (f = {camera.f_px:.0f} px), and no flat wall "
                f"{tag.size_m:g} m wide faces free space that close to the route")
    cam = camera_poses(poses, camera)
    near = min(float(np.hypot(*(cands.xy - c[:2]).T).min()) for c in cam[:: max(len(cam) // 200, 1)])
    dz = tag.height_m - camera.mount_z_m
    pitch = np.deg2rad(camera.mount_pitch_deg)
    d = np.linspace(max(near, 1e-3), max(d_max, near), 50)
    elev = np.degrees(np.abs(np.arctan2(dz, d) + pitch))
    half_v = np.degrees(camera.vfov_rad / 2)
    if elev.min() > half_v:
        return (f"a tag at height {tag.height_m:g} m is {elev.min():.0f} deg or more off the optical "
                f"axis at every distance from {near:.2f} to {d_max:.2f} m (camera at "
                f"{camera.mount_z_m:g} m, pitch {camera.mount_pitch_deg:g} deg); the vertical field "
                f"of view is +-{half_v:.0f} deg")
    return (f"no wall within {d_max:.2f} m of the route is inside the camera's horizontal field "
            f"of view ({camera.hfov_deg:g} deg, yaw {camera.mount_yaw_deg:g} deg) facing it within "
            f"{tag.max_incidence_deg:g} deg and unoccluded")


def plan_tags(occ: OccupancyMap, route_poses: F64, laser: LaserGeometry, camera: CameraGeometry,
              tag: TagSpec, model: DriftModel = DriftModel(), options: PlanOptions = PlanOptions(),
              progress: Progress | None = None) -> PlanResult:
    """The plan for ``route_poses`` (already checked against the map, see ``route.check_route``)."""
    from tagloc_cli.planning.route import resample

    for part in (laser, camera, tag, options):
        part.check()
    say = progress or (lambda _msg: None)
    poses, s = resample(route_poses, options.step_m)
    rc = GridRaycaster(occ)
    say(f"laser information at {len(poses)} poses")
    fisher = scan_information(occ, poses, laser, rc)
    info_pos = position_information(fisher)
    lam, direction = weakest(info_pos)
    before, along = predict_drift(poses[:, :2], info_pos, model, directions=direction)
    d_max = tag.max_distance_m(camera)
    reach = d_max + float(np.hypot(camera.mount_x_m, camera.mount_y_m))
    cands = wall_candidates(occ, tag, options.spacing_m, poses[:, :2], reach)
    say(f"visibility of {len(cands.xy)} wall candidates")
    vis, rng = visibility(occ, poses, cands, camera, tag, rc)
    blind_before = stretches(before, options.max_drift_m)
    if blind_before and not vis.any():
        why = _why_no_candidate(occ, poses, cands, camera, tag, d_max)
        raise PlanError(f"no tag can be seen from the route: {why}")
    # One camera frame per step at most: consecutive frames of one tag share its placement error.
    frames = min(options.camera_rate_hz * options.step_m / options.speed_mps, 1.0)
    fix_info = np.where(vis, frames / np.square(fix_sigma_m(np.where(vis, rng, 1.0), camera, tag)), 0.0)
    say("choosing tags")
    cover = greedy_cover(poses[:, :2], info_pos, fix_info, model, options.max_drift_m,
                         options.max_tags, lambda n, worst: say(f"{n} tags, worst drift {worst:.3f} m"),
                         before=before)
    # Ids in route order (the first pose that sees each tag), as whoever hangs them walks it.
    chosen = sorted(cover.chosen, key=lambda c: (int(np.argmax(vis[:, c])), c))
    ids = {c: options.first_id + k for k, c in enumerate(chosen)}
    n_ids = FAMILY_SIZES[PLAN_FAMILY]
    if options.first_id + len(chosen) > n_ids:  # no such tags to print; replay refuses the map
        raise PlanError(f"{len(chosen)} tags from --first-id {options.first_id} need ids up to "
                        f"{options.first_id + len(chosen) - 1}; {PLAN_FAMILY} has 0 .. {n_ids - 1}: "
                        f"expected --first-id <= {n_ids - len(chosen)}")
    tags = {
        ids[c]: TagPose(id=ids[c], size_m=tag.size_m,
                        position_m=np.array([cands.xy[c, 0], cands.xy[c, 1], tag.height_m]),
                        orientation_xyzw=wall_tag_orientation(float(cands.normal_yaw_rad[c])))
        for c in chosen
    }
    tagmap = TagMap(family=PLAN_FAMILY, default_size_m=tag.size_m, frame_id="map", tags=tags)
    rows = []
    for i0, i1 in blind_before:
        seen = sorted({ids[c] for c in chosen if vis[i0:i1 + 1, c].any()})
        rows.append(Stretch(float(s[i0]), float(s[i1]), float(before[i0:i1 + 1].max()),
                            float(cover.drift_after_m[i0:i1 + 1].max()), seen))
    return PlanResult(
        poses=poses, s_m=s, weakest_info=lam, weakest_dir_rad=direction,
        yaw_info=fisher[:, 2, 2], std_along_before_m=along, drift_before_m=before,
        drift_after_m=cover.drift_after_m, candidates=cands, chosen=chosen, visible=vis,
        stretches=rows, reached=cover.reached, tagmap=tagmap, max_detect_m=d_max,
    )


__all__ = ["PlanOptions", "PlanResult", "Stretch", "plan_tags"]
