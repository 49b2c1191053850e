"""Judging a run without ground truth: its map agreement, its cloud, its tag fixes and the suspect
segments, per filter update (:func:`judge_run`; the math lives in
:mod:`~tagloc_cli.evaluation.agreement`, :mod:`~tagloc_cli.evaluation.suspects` and
:mod:`~tagloc_cli.evaluation.tag_events`; the scans come from
:mod:`~tagloc_cli.evaluation.scan_source`).

Per update, from the run folder: the cloud's spread (position ``sqrt(cov_xx + cov_yy)``, yaw
``sqrt(cov_yawyaw)``), the particle count and nav2's ``w_fast / w_slow`` (trajectory.csv's
``w_fast_w_slow`` column, written since this evaluation exists; NaN for older runs and while
nav2's averages are unset).
"""

from __future__ import annotations

import hashlib
import math
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml
from numpy.typing import NDArray

from tagloc_cli.errors import EvaluationError
from tagloc_cli.evaluation.agreement import DIST_CAP_M, scan_agreement, summary, update_durations_s
from tagloc_cli.evaluation.run_folder import RunData
from tagloc_cli.evaluation.suspects import Suspect, SuspectRule, find_suspects, suspect_mask
from tagloc_cli.evaluation.tag_events import TagEvents, tag_events

if TYPE_CHECKING:
    from tagloc_cli.maps import OccupancyMap

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


@dataclass
class RunJudgement:
    """One run's per-update signals (all (K,), one per filter update) and what they add up to."""

    stamps_ns: I64
    agreement: F64
    mean_dist_m: F64
    n_end_points: I64
    spread_m: F64
    spread_yaw_rad: F64
    n_particles: I64
    w_ratio: F64
    suspects: list[Suspect]
    rule: SuspectRule
    tags: TagEvents
    map_path: str
    log_path: str
    agreement_dist_m: float
    min_suspect_s: float
    warnings: list[str] = field(default_factory=list)
    tag_check: Any = None  # evaluation.tag_check.TagCheck with --tags
    _summary: dict[str, Any] | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def in_suspect(self) -> NDArray[np.bool_]:
        return suspect_mask(self.stamps_ns, self.suspects)

    def summary(self) -> dict[str, Any]:
        """What the signals add up to; computed once (the report, the table and metrics.json
        each ask for it; a judgement is complete when judge_run returns it)."""
        if self._summary is None:
            self._summary = self._summarize()
        return self._summary

    def _summarize(self) -> dict[str, Any]:
        w = update_durations_s(self.stamps_ns)
        total = float(w.sum())
        sus = float(w[self.in_suspect].sum())
        low = self.rule.agreement_threshold
        return {
            "agreement": summary(self.agreement, low if math.isfinite(low) else None, w),
            "mean_end_point_distance_m": summary(self.mean_dist_m),
            "spread_m": summary(self.spread_m, None),
            "spread_yaw_rad": summary(self.spread_yaw_rad, None),
            "n_particles": summary(self.n_particles.astype(np.float64)),
            "w_fast_w_slow": summary(self.w_ratio),
            "suspect_s": sus,
            "suspect_share": sus / total if total > 0 else math.nan,
            "tag_fixes": self.tags.counts(),
            "tag_innovation_m": summary(self.tags.innovation_m),
            "tag_innovation_yaw_rad": summary(self.tags.innovation_yaw_rad),
            "tags_seen": None if self.tag_check is None else {
                **self.tag_check.counts(), "offset_m": summary(self.tag_check.offset_m)},
        }

    def to_dict(self) -> dict[str, Any]:
        return {
            "map": self.map_path, "log": self.log_path,
            "agreement_dist_m": self.agreement_dist_m, "distance_cap_m": DIST_CAP_M,
            "min_suspect_s": self.min_suspect_s,
            "rule": self.rule.to_dict(),
            "summary": self.summary(),
            "suspects": [s.to_dict(self.rule) for s in self.suspects],
            "tag_events": [{"stamp_ns": int(t), "kind": k, "tags": list(ids), "innovation_m": float(m),
                            "innovation_yaw_rad": float(y)}
                           for t, k, ids, m, y in zip(self.tags.stamps_ns.tolist(), self.tags.kind,
                                                      self.tags.tags, self.tags.innovation_m.tolist(),
                                                      self.tags.innovation_yaw_rad.tolist(), strict=True)],
        }


def map_checksum(path: str | Path) -> str:
    """sha256 (first 12 hex digits) of a map YAML's bytes and its image's: two files with the
    same checksum hold the same map."""
    p = Path(path)
    h = hashlib.sha256(p.read_bytes())
    try:
        meta = yaml.safe_load(p.read_text(encoding="utf-8"))
        img = p.parent / str(meta.get("image")) if isinstance(meta, dict) else None
    except (yaml.YAMLError, UnicodeDecodeError):
        img = None
    if img is not None and img.is_file():
        h.update(img.read_bytes())
    return h.hexdigest()[:12]


def map_mismatch(run_map: str | None, used: Path) -> str | None:
    """A warning when ``used`` is not the map the run was replayed with (by content)."""
    if not run_map:
        return None
    rp = Path(run_map)
    if not rp.is_file():
        return (f"the run's map {run_map!r} no longer exists: map agreement uses {str(used)!r} "
                "without knowing whether it is the same map")
    if rp.resolve() == used.resolve():
        return None
    a, b = map_checksum(rp), map_checksum(used)
    if a == b:
        return None
    return (f"map {str(used)!r} (sha256 {b}) is not the map the run used, {run_map!r} (sha256 "
            f"{a}): its agreement judges the run against another map")


def judge_run(run: RunData, log_path: str | Path, map_path: str | Path, *,
              agreement_dist_m: float = 0.10, min_suspect_s: float = 2.0,
              tags_path: str | Path | None = None, occ: OccupancyMap | None = None) -> RunJudgement:
    """Map agreement, spread, tag events and suspect segments of one run folder (``tags_path``:
    also the tags its camera saw, :mod:`~tagloc_cli.evaluation.tag_check`; ``occ``: the map of
    ``map_path`` when the caller has it loaded, with its distance field)."""
    from tagloc_cli.evaluation.scan_source import SCAN_ROLES, read_run_scans, run_topics
    from tagloc_cli.evaluation.tag_check import TAG_ROLES, check_tags
    from tagloc_cli.logs import open_log
    from tagloc_cli.maps import load_map

    if run.table is None:
        raise EvaluationError(f"run {str(run.path)!r} has no trajectory.csv: map agreement needs "
                              "a run folder written by 'tagloc replay --out'")
    rj = run.run_json or {}
    t = run.table
    stamps = t.stamps_ns
    warnings: list[str] = []
    mm = map_mismatch(rj.get("map") if isinstance(rj.get("map"), str) else None, Path(map_path))
    if mm:
        warnings.append(mm)
    if occ is None:
        occ = load_map(map_path)
    topics = rj.get("topics") or {}
    # With --tags, one reader for the scans and the tags: one TF pass (a ROS1 bag's compressed
    # chunks decompressed once) instead of two.
    shared = (open_log(log_path, topics=run_topics(topics, SCAN_ROLES + TAG_ROLES))
              if tags_path is not None else nullcontext(None))
    with shared as reader:
        scans = read_run_scans(log_path, stamps, topics=topics, params=rj.get("params") or {},
                               reader=reader)
        warnings += scans.warnings
        if scans.n_found == 0:
            raise EvaluationError(
                f"run {str(run.path)!r}: log {str(log_path)!r} has no scan on {scans.topic!r} at any "
                f"of the run's {stamps.size} update stamps ({stamps[0]}..{stamps[-1]} ns); expected "
                "the log the run was replayed from (--log)")
        if scans.n_missing:
            warnings.append(f"{scans.n_missing} of {stamps.size} updates have no scan on "
                            f"{scans.topic!r} at their stamp in {str(log_path)!r}: no agreement there")
        check = None
        if tags_path is not None:
            check = check_tags(log_path, tags_path, stamps, t.poses, t.cov, topics=topics,
                               base_frame=scans.base_frame, reader=reader)
            warnings += check.warnings
            if len(check.stamps_ns) == 0:
                warnings.append(f"--tags: no tag of {str(tags_path)!r} was seen in {str(log_path)!r}")
    k = stamps.size
    agree = np.full(k, np.nan)
    dist = np.full(k, np.nan)
    n_pts = np.zeros(k, dtype=np.int64)
    for idx, batch in scans.groups:
        res = scan_agreement(occ, t.poses[idx], batch, agreement_dist_m=agreement_dist_m)
        agree[idx], dist[idx], n_pts[idx] = res.agreement, res.mean_dist_m, res.n_valid
    with np.errstate(invalid="ignore"):
        spread = np.sqrt(np.maximum(t.cov[:, 0] + t.cov[:, 2], 0.0))
        spread_yaw = np.sqrt(np.maximum(t.cov[:, 3], 0.0))
    spread = np.where(np.isfinite(t.cov[:, 0] + t.cov[:, 2]), spread, np.nan)
    suspects, rule = find_suspects(stamps, agree, spread, min_suspect_s=min_suspect_s,
                                   tags_disagree=None if check is None else check.held(stamps))
    fix_log = ((rj.get("fusion_stats") or {}).get("fix_log") or []) if rj.get("mode") == "fused" else []
    odo = run.odometry.poses if run.odometry is not None and len(run.odometry) == k else None
    events = tag_events(fix_log, stamps, t.poses, odo)
    return RunJudgement(
        stamps_ns=stamps, agreement=agree, mean_dist_m=dist, n_end_points=n_pts, spread_m=spread,
        spread_yaw_rad=spread_yaw, n_particles=t.n_particles, w_ratio=t.w_ratio, suspects=suspects,
        rule=rule, tags=events, map_path=str(map_path), log_path=str(log_path),
        agreement_dist_m=float(agreement_dist_m), min_suspect_s=float(min_suspect_s),
        warnings=warnings, tag_check=check,
    )
