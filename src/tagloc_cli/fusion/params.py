"""Tag-fusion parameters: :class:`FusionParams`, their parsing from a mapping and their checks."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

from tagloc_cli.errors import ParamError

TAG_UPDATES = ("resample", "weight", "hybrid")
TAG_FRAMES = ("latest", "window", "all")
TAG_DETECTORS = ("apriltag", "opencv")
TAG_SOURCES = ("auto", "images", "detections")
TAG_DETECT_AHEAD = ("auto", "on", "off")


@dataclass
class FusionParams:
    """Tag-fusion parameters (tagloc names; nav2 has none of these)."""

    # DEPARTURE from the paper: hybrid is the default. It beats the paper's plain resampling on
    # every measured case (benchmarks/fusion_accuracy.py) and resists wrong or moved tags;
    # --tag-update resample gives the paper's Algorithm 1 unchanged.
    tag_update: str = "hybrid"  # hybrid | weight | resample (the paper)
    tag_resample_fraction: float = 0.1  # share of particles drawn around a fix
    tag_single_inflation: float = 4.0  # covariance scale for single-tag frames (paper contrib. 2)
    # DEPARTURE (off: the paper's fixed inflation): the injected particles' scale estimated from
    # the fixes' mutual consistency, in [1, tag_single_inflation] (policy.inject_scale)
    tag_single_inflation_adaptive: bool = False
    tag_max_distance_m: float = 6.0  # farther detections are ignored
    tag_max_age_s: float = 0.5  # frames older than this at the update are ignored
    tag_min_decision_margin: float = 0.0  # detections below are ignored (nan margin: kept)
    tag_max_reprojection_px: float = 2.0  # PnP solutions worse than this are ignored
    tag_sigma_px: float = 1.0  # corner pixel noise propagated into the fix covariance
    tag_min_sigma_xy_m: float = 0.02  # floor of the fix's position std (mount, map error)
    tag_min_sigma_yaw_rad: float = 0.01  # floor of the fix's yaw std
    tag_level_sigma_rad: float = 0.03  # prior std of base roll/pitch (floor, mount); 0: no prior
    tag_ambiguity_chi2: float = 9.0  # cost gap between the two pose solutions below: ambiguous
    tag_skip_ambiguous: bool = True  # drop ambiguous tags the estimate cannot decide
    tag_yaw_prior: bool = True  # injected particles' yaw fused with the filter's (package doc)
    tag_frames: str = "latest"  # latest | window | all (detect every frame: the slow path)
    tag_gate_chi2: float = 16.27  # Mahalanobis² gate, 3 dof (99.9 %)
    tag_gate_adaptive: bool = True  # scale the gate by the accepted fixes' innovations (doc)
    tag_lost_ratio: float = 0.1  # w_fast / w_slow below this: lost (needs recovery_alpha_*)
    tag_lost_s: float = 1.0  # consistent rejected fixes for this long: lost (see package doc)
    tag_lost_fixes: int = 3  # ... and at least this many frames of them
    tag_confirm_s: float = 10.0  # one tag id overrules a filter confirmed longer ago than this
    tag_detector: str = "apriltag"  # apriltag (the official library) | opencv
    # The official library's options (tags.apriltag_lib: defaults measured there); opencv
    # ignores them. tag_min_decision_margin above applies to either (opencv reports none).
    tag_quad_decimate: float = 1.0  # 1: full resolution (2 loses the small, far tags)
    tag_refine_edges: bool = True
    tag_decode_sharpening: float = 0.25
    tag_nthreads: int = 1
    # The frames the updates will use detected on a worker thread while the filter runs (a ROS1
    # bag's images; the same outputs): auto is on with 2+ cores to use and one to spare (the load
    # average), off in a batch, experiment or tune worker of one core (fusion.detect_ahead)
    tag_detect_ahead: str = "auto"  # auto | on | off
    tag_family: str = ""  # empty: the tag map's family
    tag_source: str = "auto"  # images | detections (a recorded topic) | auto (images when both)

    @classmethod
    def from_mapping(cls, data: dict[str, Any], *,
                     sources: dict[str, str] | None = None) -> FusionParams:
        """Build from a mapping of tagloc names; unknown names and bad values raise ParamError.

        ``sources``: where each name's value came from (a file, an option), named first in the
        error when that value is the one to blame (as :meth:`AmclParams.from_mapping`)."""
        try:
            return cls._from_mapping(data)
        except ParamError as exc:
            where = (sources or {}).get(exc.param or "")
            if where is None:
                raise
            raise ParamError(f"{where}: {exc}") from None

    @classmethod
    def _from_mapping(cls, data: dict[str, Any]) -> FusionParams:
        names = {f.name: f for f in fields(cls)}
        kwargs: dict[str, Any] = {}
        for key, value in data.items():
            if key not in names:
                import difflib

                close = difflib.get_close_matches(key, list(names), n=1)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                raise ParamError(f"unknown tag-fusion parameter {key!r}{hint}")
            default = getattr(cls, key)
            try:
                if isinstance(default, bool):
                    kwargs[key] = _as_bool(value)
                elif isinstance(default, int):
                    if isinstance(value, float) and not value.is_integer():
                        raise ValueError(value)
                    kwargs[key] = int(value)
                elif isinstance(default, float):
                    kwargs[key] = float(value)
                elif key == "tag_detect_ahead" and isinstance(value, bool):
                    kwargs[key] = "on" if value else "off"  # YAML reads a bare on / off as a bool
                else:
                    kwargs[key] = str(value)
            except (TypeError, ValueError):
                raise _bad(key, f"expected {type(default).__name__}, got {value!r}",
                           "tag-fusion parameter ") from None
        p = cls(**kwargs)
        p.validate()
        return p

    def validate(self) -> None:
        if self.tag_update not in TAG_UPDATES:
            raise _bad("tag_update", f"expected one of {list(TAG_UPDATES)}, got {self.tag_update!r}")
        if self.tag_source not in TAG_SOURCES:
            raise _bad("tag_source", f"expected one of {list(TAG_SOURCES)}, got {self.tag_source!r}")
        if self.tag_frames not in TAG_FRAMES:
            raise _bad("tag_frames", f"expected one of {list(TAG_FRAMES)}, got {self.tag_frames!r}")
        if self.tag_detector not in TAG_DETECTORS:
            raise _bad("tag_detector", f"expected one of {list(TAG_DETECTORS)}, got "
                       f"{self.tag_detector!r}")
        if not (self.tag_quad_decimate >= 1.0 and math.isfinite(self.tag_quad_decimate)):
            raise _bad("tag_quad_decimate", f"expected a number >= 1, got {self.tag_quad_decimate}")
        if not 0.0 <= self.tag_decode_sharpening <= 10.0:
            raise _bad("tag_decode_sharpening", f"expected a number in [0, 10], got "
                       f"{self.tag_decode_sharpening}")
        if self.tag_detect_ahead not in TAG_DETECT_AHEAD:
            raise _bad("tag_detect_ahead", f"expected one of {list(TAG_DETECT_AHEAD)}, got "
                       f"{self.tag_detect_ahead!r}")
        if self.tag_nthreads < 1:
            raise _bad("tag_nthreads", f"expected at least 1, got {self.tag_nthreads}")
        if not 0.0 < self.tag_resample_fraction <= 1.0:
            raise _bad("tag_resample_fraction", f"expected a number in (0, 1], got "
                       f"{self.tag_resample_fraction}")
        for name in ("tag_single_inflation", "tag_max_distance_m", "tag_max_age_s", "tag_sigma_px",
                     "tag_gate_chi2", "tag_max_reprojection_px"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise _bad(name, f"expected a positive number, got {v}")
        for name in ("tag_min_sigma_xy_m", "tag_min_sigma_yaw_rad", "tag_lost_s", "tag_lost_ratio",
                     "tag_level_sigma_rad", "tag_ambiguity_chi2", "tag_confirm_s",
                     "tag_min_decision_margin"):
            v = getattr(self, name)
            if not (v >= 0 and math.isfinite(v)):
                raise _bad(name, f"expected a non-negative number, got {v}")
        if self.tag_lost_ratio > 1.0:
            raise _bad("tag_lost_ratio", f"expected a number in [0, 1], got {self.tag_lost_ratio}")
        if self.tag_lost_fixes < 1:
            raise _bad("tag_lost_fixes", f"expected at least 1, got {self.tag_lost_fixes}")

    def to_dict(self, tag_family: str | None = None) -> dict[str, Any]:
        """Every parameter by name; ``tag_family`` (the tag map's, when this one's is empty) gives
        the family the detector actually used."""
        d = asdict(self)
        if not self.tag_family and tag_family:
            d["tag_family"] = tag_family
        return d

    def detector_options(self) -> dict[str, Any]:
        """The detector backend's own options (``tags.detect.make_detector``)."""
        if self.tag_detector != "apriltag":
            return {}
        return {"quad_decimate": self.tag_quad_decimate, "refine_edges": self.tag_refine_edges,
                "decode_sharpening": self.tag_decode_sharpening, "nthreads": self.tag_nthreads}


def _bad(name: str, expected: str, prefix: str = "") -> ParamError:
    """'NAME: expected ...' for one parameter's value, which ``ParamError.param`` names for the
    caller (:meth:`FusionParams.from_mapping` adds where the value came from)."""
    return ParamError(f"{prefix}{name}: {expected}", param=name)


def _as_bool(value: Any) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, int | float):
        return bool(value)
    text = str(value).strip().lower()
    if text in ("true", "1", "yes", "on"):
        return True
    if text in ("false", "0", "no", "off"):
        return False
    raise ValueError(value)
