"""Robust aggregation of one tag's sightings into one map pose (rotations on SO(3)).

Sightings with a large PnP reprojection error are dropped; the planar-ambiguous ones take
whichever of their two PnP solutions agrees with the others (the medoid rotation of the clear
ones); sightings far from the median position or rotation are dropped; positions are averaged
and rotations take their chordal L2 mean (SVD projection of the summed matrices onto SO(3)),
both weighted by the inverse of each sighting's PnP variance (a tag's depth error grows with
the square of its distance). :class:`TagEstimate` carries the result and its spreads.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli import geometry as geo
from tagloc_cli.tags.survey.sightings import Sighting

F64 = NDArray[np.float64]


def chordal_mean_rotation(rotations: F64, weights: F64 | None = None) -> F64:
    """The rotation closest (Frobenius) to the (weighted) mean of rotation matrices (N, 3, 3).

    The chordal L2 mean: project ``sum w_i R_i`` onto SO(3) with an SVD (det fixed to +1).
    """
    r = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    w = np.ones(r.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64)
    m = np.einsum("n,nij->ij", w, r)
    u, _s, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    return np.asarray(u @ np.diag([1.0, 1.0, d]) @ vt, dtype=np.float64)


def facing_yaw(R_map_tag: F64) -> F64:
    """Yaw of the direction the tag's face looks at (−z of the tag frame) in the map plane."""
    r = np.asarray(R_map_tag, dtype=np.float64)
    return np.asarray(np.arctan2(-r[..., 1, 2], -r[..., 0, 2]), dtype=np.float64)


def _angles_to(rotations: F64, ref: F64) -> F64:
    return geo.rotation_angle(np.swapaxes(rotations, -1, -2) @ ref)


def _medoid_rotation(rotations: F64) -> F64:
    """The sample rotation with the smallest summed angle to all others (robust start)."""
    r = rotations
    if r.shape[0] > 400:
        # O(n²) pairs: a strided subset is enough for a starting point.
        r = r[:: math.ceil(r.shape[0] / 400)]
    pair = geo.rotation_angle(np.swapaxes(r[:, None], -1, -2) @ r[None, :])
    return np.asarray(r[int(np.argmin(pair.sum(axis=1)))], dtype=np.float64)


@dataclass
class TagEstimate:
    """The surveyed pose of one tag and how it was obtained."""

    tag_id: int
    size_m: float
    T_map_tag: F64  # (4, 4) final (after refinement and snapping, where done)
    n_sightings: int  # detections with a pose
    n_used: int  # kept after outlier rejection
    n_rejected_reprojection: int
    n_rejected_outlier: int
    n_ambiguous_flipped: int  # ambiguous sightings whose other PnP solution was taken
    # Spreads of the kept sightings about the mean, weighted like the mean (inverse PnP
    # variance), so that they say whether the precise sightings agree:
    std_position_m: float  # weighted RMS 3D distance from the mean
    std_xyz_m: F64  # (3,) weighted per-axis std
    std_yaw_rad: float  # weighted std of the facing yaw
    mean_distance_m: float  # mean camera-to-tag distance of the kept sightings
    mean_reprojection_px: float  # mean PnP RMS error of the kept sightings
    T_map_tag_mean: F64  # (4, 4) the robust mean, before refinement / snapping
    std_position_unweighted_m: float = math.nan  # plain RMS distance from the mean
    std_yaw_unweighted_rad: float = math.nan
    refined: bool = False
    refine_rms_before_px: float = math.nan  # joint corner RMS at the mean
    refine_rms_px: float = math.nan  # joint corner RMS after refinement
    refine_shift_m: float = math.nan
    snap_correction_m: float | None = None  # signed move along the tag normal (+: into wall)
    snap_angle_rad: float | None = None
    wall_offset_m: float | None = None  # distance to the map's wall along the normal
    warnings: list[str] = field(default_factory=list)
    flags: list[str] = field(default_factory=list)  # short forms of the warnings, for tables

    @property
    def position_m(self) -> F64:
        return self.T_map_tag[:3, 3].copy()

    @property
    def yaw_rad(self) -> float:
        return float(facing_yaw(self.T_map_tag[:3, :3]))

    def extra(self) -> dict[str, Any]:
        """Statistics for the tag map's per-tag extra keys (plain YAML types)."""

        def f(v: float | None, nd: int = 6) -> float | None:
            return None if v is None or not math.isfinite(v) else round(float(v), nd)

        d: dict[str, Any] = {
            "sightings": int(self.n_sightings),
            "sightings_used": int(self.n_used),
            "rejected_reprojection": int(self.n_rejected_reprojection),
            "rejected_outlier": int(self.n_rejected_outlier),
            "std_position_m": f(self.std_position_m),
            "std_xyz_m": [f(v) for v in self.std_xyz_m],
            "std_yaw_rad": f(self.std_yaw_rad),
            "std_position_unweighted_m": f(self.std_position_unweighted_m),
            "std_yaw_unweighted_rad": f(self.std_yaw_unweighted_rad),
            "yaw_rad": f(self.yaw_rad),
            "mean_distance_m": f(self.mean_distance_m, 4),
            "mean_reprojection_px": f(self.mean_reprojection_px, 4),
            "refined": bool(self.refined),
        }
        if self.refined:
            d["refine_rms_px"] = f(self.refine_rms_px, 4)
            d["refine_shift_m"] = f(self.refine_shift_m)
        if self.snap_correction_m is not None:
            d["snap_correction_m"] = f(self.snap_correction_m)
            d["snap_angle_rad"] = f(self.snap_angle_rad)
        if self.wall_offset_m is not None:
            d["wall_offset_m"] = f(self.wall_offset_m)
        if self.warnings:
            d["warnings"] = list(self.warnings)
        return d


@dataclass
class AggregateOptions:
    max_reprojection_px: float = 2.0
    outlier_factor: float = 3.0  # x the median distance / angle from the median
    min_outlier_m: float = 0.03  # never reject closer than this to the median position
    min_outlier_rad: float = math.radians(3.0)


def _resolve_ambiguous(sightings: list[Sighting], ref_R: F64) -> tuple[F64, int]:
    """Each sighting's T_map_tag; ambiguous ones take the IPPE solution closer to ``ref_R``."""
    T = np.stack([s.T_map_tag for s in sightings])
    flipped = 0
    for k, s in enumerate(sightings):
        if not s.ambiguous:
            continue
        a = float(geo.rotation_angle(s.T_map_tag[:3, :3].T @ ref_R))
        b = float(geo.rotation_angle(s.alt_T_map_tag[:3, :3].T @ ref_R))
        if b < a:
            T[k] = s.alt_T_map_tag
            flipped += 1
    return T, flipped


def aggregate_sightings(
    sightings: list[Sighting], options: AggregateOptions | None = None
) -> tuple[TagEstimate, list[Sighting]]:
    """Robust aggregate of one tag's sightings (module docstring); needs at least one.

    Returns the estimate and the sightings it kept.
    """
    opt = options or AggregateOptions()
    if not sightings:
        raise ValueError("aggregate_sightings needs at least one sighting")
    tid, size = sightings[0].tag_id, sightings[0].size_m
    n_all = len(sightings)
    reproj = np.array([s.reprojection_error_px for s in sightings])
    good = [s for s, e in zip(sightings, reproj, strict=True) if e <= opt.max_reprojection_px]
    rej_reproj = n_all - len(good)
    warnings: list[str] = []
    flags: list[str] = []
    if not good:
        # Keep the best one rather than nothing: a visible warning beats a missing tag.
        good = [sightings[int(np.argmin(reproj))]]
        rej_reproj = n_all - 1
        warnings.append(f"every sighting had reprojection error > {opt.max_reprojection_px:g} "
                        "px; the best one was used")
        flags.append("reprojection")
    clear = [s for s in good if not s.ambiguous] or good
    ref_R = _medoid_rotation(np.stack([s.T_map_tag[:3, :3] for s in clear]))
    T, flipped = _resolve_ambiguous(good, ref_R)
    pos = T[:, :3, 3]
    rot = T[:, :3, :3]
    med = np.median(pos, axis=0)
    d = np.linalg.norm(pos - med, axis=1)
    ref_R = _medoid_rotation(rot)
    ang = _angles_to(rot, ref_R)
    keep = (d <= max(opt.outlier_factor * float(np.median(d)), opt.min_outlier_m)) & \
        (ang <= max(opt.outlier_factor * float(np.median(ang)), opt.min_outlier_rad))
    if not keep.any():
        keep = d == d.min()
    T, pos, rot = T[keep], pos[keep], rot[keep]
    kept = [s for s, k in zip(good, keep, strict=True) if k]
    # Inverse-variance weights from each sighting's PnP covariance: the depth error of a tag
    # grows with the square of its distance, so one far sighting must not count as much as a
    # close one (the variances are relative: 1 px corner noise for all).
    wp = 1.0 / np.maximum([s.var_position_m2 for s in kept], 1e-18)
    wr = 1.0 / np.maximum([s.var_rotation_rad2 for s in kept], 1e-18)
    wp, wr = wp / wp.sum(), wr / wr.sum()
    mean_p = wp @ pos
    mean_R = chordal_mean_rotation(rot, wr)
    T_mean = geo.se3_from_rt(mean_R, mean_p)
    dev = pos - mean_p
    yaw_dev = geo.wrap_angle(facing_yaw(rot) - float(facing_yaw(mean_R)))
    est = TagEstimate(
        tag_id=tid, size_m=size, T_map_tag=T_mean.copy(), n_sightings=n_all, n_used=len(kept),
        n_rejected_reprojection=rej_reproj, n_rejected_outlier=int((~keep).sum()),
        n_ambiguous_flipped=flipped,
        std_position_m=float(np.sqrt(wp @ np.sum(dev**2, axis=1))),
        std_xyz_m=np.sqrt(wp @ dev**2),
        std_yaw_rad=float(np.sqrt(wr @ yaw_dev**2)),
        std_position_unweighted_m=float(np.sqrt(np.mean(np.sum(dev**2, axis=1)))),
        std_yaw_unweighted_rad=float(np.sqrt(np.mean(yaw_dev**2))),
        mean_distance_m=float(np.mean([s.distance_m for s in kept])),
        mean_reprojection_px=float(np.mean([s.reprojection_error_px for s in kept])),
        T_map_tag_mean=T_mean, warnings=warnings, flags=flags,
    )
    return est, kept
