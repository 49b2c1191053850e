"""Evaluate replay runs against ground truth: the library entry points behind ``tagloc evaluate``.

``evaluate_runs(run_dirs, ground_truth=None, align="none", ...)`` reads each run folder (see the
run folder spec: ``trajectory.csv`` / ``trajectory.tum``, ``odometry.tum``, ``run.json``), finds its
ground truth, associates, aligns and computes the metrics, and returns an
:class:`EvaluationResult`; :func:`tagloc_cli.evaluation.report.write_report` turns it into files.

Ground truth (``ground_truth``):

- ``None``: the ground-truth role of the log named in each run's ``run.json`` (topic from
  ``run.json`` ``topics.ground_truth``, else the log reader's role detection);
- ``"LOG:/topic"``: that topic of that log (``"LOG"`` alone: the log's ground-truth role);
- a TUM file path, or a :class:`~tagloc_cli.trajectory.Trajectory`.

Alignment (``align``): ``"none"`` (default: localization in a known map is judged in the map
frame), ``"origin"`` (the first matched estimate moved onto the ground truth there) or ``"se2"``
(least-squares rotation + translation, no scale; equals evo ``-a`` on planar trajectories). See
:mod:`tagloc_cli.evaluation.alignment`.

A run argument may also be a TUM file (the estimate alone; then ``ground_truth`` is required).
The estimate's poses are read from ``trajectory.tum`` (full precision, what evo reads), the
segment and tag columns from ``trajectory.csv`` (see :mod:`~tagloc_cli.evaluation.run_folder`).

The pieces these entry points put together have modules of their own, their names importable from
here as before: the result types (:mod:`~tagloc_cli.evaluation.results`), the ground-truth sources
(:mod:`~tagloc_cli.evaluation.ground_truth`) and run folders (:mod:`~tagloc_cli.evaluation.run_folder`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from tagloc_cli import geometry
from tagloc_cli.errors import EvaluationError
from tagloc_cli.evaluation.alignment import (
    ALIGN_MODES,
    alignment_transform,
    apply_transform,
    extents_apart,
)
from tagloc_cli.evaluation.association import associate, auto_max_gap_s, interpolate_poses
from tagloc_cli.evaluation.ground_truth import (
    GroundTruthSource,
    log_has_ground_truth,
    other_logs,
    parse_ground_truth,
    read_log_ground_truth,
    run_log_path,
    run_log_source,
)
from tagloc_cli.evaluation.metrics import RPE_PAIR_MODES, compute_metrics, position_errors, yaw_errors
from tagloc_cli.evaluation.onboard import OnboardReferences, check_reference
from tagloc_cli.evaluation.results import (
    LOW_RANGE_MAX_M,
    EvaluationResult,
    RunEvaluation,
    TrajectoryEvaluation,
    laser_range_label,
    technique_label,
)
from tagloc_cli.evaluation.run_folder import RunData, load_run, resolve_near
from tagloc_cli.trajectory.stamps import NS_PER_S
from tagloc_cli.trajectory.tum import read_tum
from tagloc_cli.trajectory.types import Trajectory

#: progress(stage, done, total)
ProgressFn = Callable[[str, int, int], None]


# --------------------------------------------------------------------------- one trajectory


def evaluate_trajectory(
    ground_truth: Trajectory,
    estimate: Trajectory,
    *,
    align: str = "none",
    max_gap_s: float | None = None,
    delta_m: float = 1.0,
    converge_threshold_m: float = 0.3,
    converge_hold_s: float = 2.0,
    lost_threshold_m: float = 1.0,
    segments: Sequence[str] | None = None,
    rpe_pairs: str = "consecutive",
) -> TrajectoryEvaluation:
    """Associate, align and measure one estimate (``segments``: one label per estimate).

    ``max_gap_s`` None: from the ground truth's own rate (:func:`auto_max_gap_s`).
    ``rpe_pairs``: ``consecutive`` (evo_rpe's default) or ``all`` (evo's ``--all_pairs``); see
    :mod:`tagloc_cli.evaluation.metrics`."""
    _check_settings(align, max_gap_s, delta_m, converge_threshold_m, converge_hold_s,
                    lost_threshold_m, rpe_pairs)
    if len(estimate) == 0:
        raise EvaluationError(f"estimate {estimate.source!r} has no poses")
    if max_gap_s is None:
        max_gap_s = auto_max_gap_s(ground_truth)
    assoc = associate(ground_truth, estimate, max_gap_ns=round(max_gap_s * NS_PER_S))
    idx = assoc.est_index
    raw = estimate.poses[idx]
    transform = alignment_transform(align, raw, assoc.gt_poses)
    # "none" keeps the poses bit for bit (no round trip through the identity).
    est_all = estimate.poses if align == "none" else apply_transform(transform, estimate.poses)
    matched = est_all[idx]
    # RPE pairs follow the path of the aligned matched estimate, as evo's do (z as read: a
    # planar alignment leaves it alone).
    path = np.column_stack([matched[:, :2], estimate.full_positions()[idx, 2]])
    segs = [""] * len(idx)
    if segments is not None:
        if len(segments) != len(estimate):
            raise EvaluationError(
                f"{len(segments)} segment labels for {len(estimate)} estimates in "
                f"{estimate.source!r}"
            )
        segs = [segments[k] for k in idx.tolist()]
    metrics = compute_metrics(
        assoc.stamps_ns, matched, assoc.gt_poses,
        n_estimates=len(estimate), start_ns=int(estimate.stamps_ns[0]), delta_m=delta_m,
        rpe_pair_mode=rpe_pairs, pair_positions=path,
        converge_threshold_m=converge_threshold_m, converge_hold_s=converge_hold_s,
        lost_threshold_m=lost_threshold_m, segments=segs if segments is not None else None,
    )
    return TrajectoryEvaluation(
        association=assoc,
        align=align,
        transform=np.asarray(transform, dtype=np.float64),
        est_aligned=est_all,
        matched_est=matched,
        position_error_m=position_errors(matched, assoc.gt_poses),
        yaw_error_rad=yaw_errors(matched, assoc.gt_poses),
        segments=segs,
        metrics=metrics,
        start_ns=int(estimate.stamps_ns[0]),
        max_gap_s=float(max_gap_s),
    )


def _check_settings(
    align: str, max_gap_s: float | None, delta_m: float, converge_threshold_m: float,
    converge_hold_s: float, lost_threshold_m: float, rpe_pairs: str = "consecutive",
) -> None:
    if align not in ALIGN_MODES:
        raise EvaluationError(f"--align {align!r} unknown; expected one of {list(ALIGN_MODES)}")
    if rpe_pairs not in RPE_PAIR_MODES:
        raise EvaluationError(
            f"--rpe-pairs {rpe_pairs!r} unknown; expected one of {list(RPE_PAIR_MODES)}"
        )
    checks = [
        ("--max-gap", max_gap_s, True), ("--delta", delta_m, False),
        ("--converge-threshold", converge_threshold_m, False),
        ("--converge-hold", converge_hold_s, True), ("--lost-threshold", lost_threshold_m, False),
    ]
    for name, value, zero_ok in checks:
        if value is None:  # --max-gap: automatic
            continue
        ok = math.isfinite(value) and (value >= 0 if zero_ok else value > 0)
        if not ok:
            want = ">= 0" if zero_ok else "> 0"
            raise EvaluationError(f"{name} {value!r} is not a number {want}")


# --------------------------------------------------------------------------- many runs


def evaluate_runs(
    run_dirs: Sequence[str | Path],
    ground_truth: str | Path | Trajectory | None = None,
    align: str = "none",
    max_gap_s: float | None = None,
    delta_m: float = 1.0,
    converge_threshold_m: float = 0.3,
    converge_hold_s: float = 2.0,
    lost_threshold_m: float = 1.0,
    time_offset_s: float = 0.0,
    progress: ProgressFn | None = None,
    rpe_pairs: str = "consecutive",
    reference: str | None = None,
    reference_topic: str | None = None,
    base_frame: str | None = None,
    reference_align: str | None = None,
    map_path: str | Path | None = None,
    log_path: str | Path | None = None,
    agreement_dist_m: float = 0.10,
    min_suspect_s: float = 2.0,
    tags_path: str | Path | None = None,
) -> EvaluationResult:
    """Evaluate each run against its ground truth. See the module docstring.

    ``reference="log"`` (or a ``reference_topic``) also compares each run with the onboard
    localizer recorded in its log (:mod:`~tagloc_cli.evaluation.onboard`; ``base_frame``: the
    robot's base in the log's TF, for a map -> odom reference; ``reference_align``: its alignment,
    default ``align``): agreement, not accuracy.

    Map agreement (:mod:`~tagloc_cli.evaluation.judge`): with ``map_path`` (a map YAML, or
    ``"run"`` for each run's own map) every run is also judged by its scans at its poses; a run
    whose log has no ground truth (and ``ground_truth`` None) is judged that way alone, with
    its own map unless ``map_path`` says otherwise. ``log_path``: the runs' log, when it has moved
    from where run.json says it was. ``tags_path``: a tag map; the tags the log's camera saw are
    then checked against each judged run's poses (a signal of its own for suspect segments).

    ``time_offset_s`` is added to the ground truth's stamps before matching: a ground truth
    recorded on another clock (motion capture on its own machine) whose stamps run ahead of the
    log's by 0.2 s needs -0.2. ``max_gap_s`` None (the default) takes each ground truth's own
    rate (:func:`~tagloc_cli.evaluation.association.auto_max_gap_s`)."""
    if not run_dirs:
        raise EvaluationError("no run folders given")
    _check_settings(align, max_gap_s, delta_m, converge_threshold_m, converge_hold_s,
                    lost_threshold_m, rpe_pairs)
    if not math.isfinite(time_offset_s):
        raise EvaluationError(f"--time-offset {time_offset_s!r} is not a finite number of seconds")
    if not (math.isfinite(agreement_dist_m) and agreement_dist_m > 0):
        raise EvaluationError(f"--agreement-dist {agreement_dist_m!r} is not a number > 0 (m)")
    if not (math.isfinite(min_suspect_s) and min_suspect_s >= 0):
        raise EvaluationError(f"--min-suspect-s {min_suspect_s!r} is not a number >= 0 (s)")
    if map_path is not None and str(map_path) != "run" and not Path(map_path).is_file():
        raise EvaluationError(f"--map {str(map_path)!r} does not exist; expected a map YAML or 'run'")
    if tags_path is not None and not Path(tags_path).is_file():
        raise EvaluationError(f"--tags {str(tags_path)!r} does not exist; expected a tag map YAML")
    offset_ns = round(time_offset_s * NS_PER_S)
    source = parse_ground_truth(ground_truth)
    ref_kind = check_reference(reference, reference_topic)
    ref_align = align if reference_align is None else reference_align
    if ref_align not in ALIGN_MODES:
        raise EvaluationError(f"--reference-align {ref_align!r} unknown; expected one of "
                              f"{list(ALIGN_MODES)}")
    refs = OnboardReferences(reference_topic, base_frame) if ref_kind else None
    cache: dict[tuple[str, str | None], Trajectory] = {}
    has_gt: dict[tuple[str, str | None], bool] = {}  # several runs of one log: opened once to ask
    maps: dict[str, Any] = {}  # map file -> OccupancyMap: its distance field computed once
    sizes: dict[Path, int] = {}  # log -> its size for the other-log check: measured once

    def gt_for(run: RunData) -> tuple[Trajectory, str]:
        if source.kind == "trajectory":
            assert source.trajectory is not None
            return source.trajectory, source.describe()
        if source.kind == "tum":
            key: tuple[str, str | None] = ("tum", source.path)
            if key not in cache:
                assert source.path is not None
                cache[key] = read_tum(source.path)
            return cache[key], str(source.path)
        if source.kind == "log":
            path, topic = str(source.path), source.topic
        else:
            if run.run_json is None and run.path.is_file():
                raise EvaluationError(
                    f"estimate {str(run.path)!r} is a bare TUM file; pass --ground-truth"
                )
            path, topic = run_log_source(run, log_path)
        key = (path, topic)
        if key not in cache:
            cache[key] = read_log_ground_truth(path, topic)
        return cache[key], cache[key].source

    runs: list[RunEvaluation] = []
    names: set[str] = set()
    loaded: list[RunData] = []
    total = len(run_dirs)
    for k, rd in enumerate(run_dirs):
        if progress is not None:
            progress("evaluate", k, total)
        run = load_run(rd)
        loaded.append(run)
        run.warnings.extend(other_logs(run, source, log_path,
                                        map_path is not None or refs is not None, sizes))
        if source.kind == "run_log" and run.run_json is not None:
            path, topic = run_log_source(run, log_path)
            if (path, topic) not in has_gt:
                has_gt[(path, topic)] = log_has_ground_truth(path, topic)
            if not has_gt[(path, topic)]:
                one = _judged_only(run, _unique(run.name, names))
                _judge(one, run, map_path, log_path, agreement_dist_m, min_suspect_s, tags_path, maps)
                runs.append(one)
                continue
        gt, gt_desc = gt_for(run)
        if offset_ns:
            gt = replace(gt, stamps_ns=gt.stamps_ns + offset_ns)
            gt_desc = f"{gt_desc} shifted by {time_offset_s:+g} s"
        segments = run.table.segment if run.table is not None else None
        try:
            ev = evaluate_trajectory(
                gt, run.estimate, align=align, max_gap_s=max_gap_s, delta_m=delta_m,
                converge_threshold_m=converge_threshold_m, converge_hold_s=converge_hold_s,
                lost_threshold_m=lost_threshold_m, segments=segments, rpe_pairs=rpe_pairs,
            )
        except EvaluationError as exc:
            raise EvaluationError(f"run {str(rd)!r}: {exc}") from None
        one = _run_evaluation(run, _unique(run.name, names), gt, gt_desc, ev)
        if map_path is not None:
            _judge(one, run, map_path, log_path, agreement_dist_m, min_suspect_s, tags_path, maps)
        runs.append(one)
    if refs is not None:
        for one, run in zip(runs, loaded, strict=True):
            ob = refs.agreement(run, _run_log(run, log_path), align=ref_align, delta_m=delta_m,
                                rpe_pairs=rpe_pairs)
            one.onboard = ob
            one.warnings.extend(ob.warnings)
    if progress is not None:
        progress("evaluate", total, total)
    settings = {
        "ground_truth": source.describe(), "align": align,
        "max_gap_s": "auto" if max_gap_s is None else max_gap_s,
        "delta_m": delta_m, "rpe_pairs": rpe_pairs, "converge_threshold_m": converge_threshold_m,
        "converge_hold_s": converge_hold_s, "lost_threshold_m": lost_threshold_m,
        "time_offset_s": time_offset_s,
    }
    if ref_kind:
        settings["reference"] = ref_kind
        settings["reference_topic"] = reference_topic or "best candidate"
        settings["reference_align"] = ref_align
    if any(r.judgement is not None for r in runs):
        settings.update({"map": "each run's own" if map_path in (None, "run") else str(map_path),
                         "agreement_dist_m": agreement_dist_m, "min_suspect_s": min_suspect_s,
                         "tags_checked": "no" if tags_path is None else str(tags_path)})
    warnings = [f"{r.name}: {w}" for r in runs for w in r.warnings]
    return EvaluationResult(runs=runs, settings=settings, warnings=warnings)


def _run_log(run: RunData, log_path: str | Path | None = None) -> str:
    if run.run_json is None:
        raise EvaluationError(f"estimate {str(run.path)!r} is a bare TUM file: it names no log for "
                              "--reference log")
    return run_log_path(run, log_path, purpose="--reference log")


def _unique(name: str, names: set[str]) -> str:
    out, n = name, 2
    while out in names:
        out = f"{name}-{n}"
        n += 1
    names.add(out)
    return out


def _judge(one: RunEvaluation, run: RunData, map_spec: str | Path | None,
           log_path: str | Path | None, agreement_dist_m: float, min_suspect_s: float,
           tags_path: str | Path | None = None, maps: dict[str, Any] | None = None) -> None:
    """Map agreement and suspects of ``run`` into ``one`` (its map: ``map_spec``, or the run's;
    ``maps``: the maps already loaded, by file, filled in here)."""
    from tagloc_cli.evaluation.judge import judge_run
    from tagloc_cli.maps import load_map

    if map_spec is None or str(map_spec) == "run":
        rj = run.run_json or {}
        found = resolve_near(run.path, rj.get("map"))
        if found is None:
            what = f"its map {rj.get('map')!r} (run.json) does not exist" if rj.get("map") else \
                "run.json names no map"
            raise EvaluationError(f"run {str(run.path)!r}: {what}; pass --map MAP.yaml for map agreement")
        map_file = str(found)
    else:
        map_file = str(map_spec)
    log = run_log_path(run, log_path, purpose="map agreement (the run's scans)")
    maps = {} if maps is None else maps
    try:
        if map_file not in maps:
            maps[map_file] = load_map(map_file)
        j = judge_run(run, log, map_file, agreement_dist_m=agreement_dist_m,
                      min_suspect_s=min_suspect_s, tags_path=tags_path, occ=maps[map_file])
    except EvaluationError as exc:
        msg = str(exc)
        raise EvaluationError(msg if msg.startswith("run ") else f"run {str(run.path)!r}: {msg}") from None
    one.judgement = j
    one.warnings.extend(j.warnings)
    if one.map_path is None or map_spec not in (None, "run"):
        one.map_path = map_file


def _run_facts(run: RunData) -> dict[str, Any]:
    """What run.json and trajectory.csv say of a run, as :class:`RunEvaluation`'s fields (the
    same for a run with ground truth and one judged without)."""
    rj = run.run_json or {}
    mode = rj.get("mode") if isinstance(rj.get("mode"), str) else None
    return {
        "path": str(run.path), "mode": mode,
        "technique": technique_label(mode, (rj.get("fusion") or {}).get("tag_update")),
        "laser_range_m": _finite(rj.get("laser_range_m")),
        "laser_max_reading_m": _finite(rj.get("laser_max_reading_m")),
        "n_tags": run.table.n_tags if run.table is not None else None,
        "estimate": run.estimate,
    }


def _finite(v: Any) -> float | None:
    return float(v) if isinstance(v, int | float) and math.isfinite(v) else None


def _named_file(run: RunData, key: str) -> tuple[Any, str | None]:
    """run.json's ``key`` (a file it names) and where it is now (None: named but not found, or
    not named)."""
    named = (run.run_json or {}).get(key)
    found = resolve_near(run.path, named) if named else None
    return named, None if found is None else str(found)


def _judged_only(run: RunData, name: str) -> RunEvaluation:
    """A run whose log has no ground truth (the caller judges it by map agreement alone)."""
    return RunEvaluation(
        name=name, **_run_facts(run),
        ground_truth="none (the log has no ground-truth topic)", evaluation=None,
        ground_truth_traj=None, warnings=list(run.warnings), tags_path=_named_file(run, "tags")[1],
    )


def _run_evaluation(
    run: RunData, name: str, gt: Trajectory, gt_desc: str, ev: TrajectoryEvaluation,
) -> RunEvaluation:
    max_gap_s = ev.max_gap_s
    warnings = list(run.warnings)
    a = ev.association
    if a.n_unmatched:
        warnings.append(
            f"{a.n_unmatched} of {a.n_estimates} estimates not matched to ground truth "
            f"({a.n_before} before it, {a.n_after} after it, {a.n_in_gaps} in gaps over "
            f"{max_gap_s:g} s)"
        )
    m = ev.metrics
    if m.n_matched and m.rpe.n_pairs == 0:
        # evo stops with an error here; the other metrics still mean something.
        path_m = float(np.sum(np.hypot(*np.diff(ev.matched_est[:, :2], axis=0).T)))
        warnings.append(
            f"no RPE pairs over {m.rpe.delta_m:g} m ({m.rpe.pairs} pairs; the matched estimate "
            f"travels {path_m:.3g} m); a smaller --delta gives some"
        )
    # (the matched, aligned estimates: what the metrics compare; the metrics are unchanged)
    apart = extents_apart(ev.matched_est[:, :2], a.gt_poses[:, :2])
    if apart is not None:
        warnings.append(
            f"ground truth {gt_desc!r} and estimates {run.estimate.source or str(run.path)!r} do "
            f"not overlap: {apart[0]:.3g} m apart, more than either spans ({apart[2]:.3g} m, "
            f"{apart[1]:.3g} m); a ground truth in another frame (odom for map?) or of another "
            f"run? the errors measure that offset"
        )
    # The ground truth drawn in the figures: the part the estimate spans.
    t0, t1 = int(run.estimate.stamps_ns[0]), int(run.estimate.stamps_ns[-1])
    lo = max(int(np.searchsorted(gt.stamps_ns, t0, side="left")) - 1, 0)
    hi = int(np.searchsorted(gt.stamps_ns, t1, side="right")) + 1
    gt_part = Trajectory(gt.stamps_ns[lo:hi], gt.poses[lo:hi], source=gt.source)
    odo_aligned = None
    if run.odometry is not None and len(run.odometry):
        odo = run.odometry
        idx, at = interpolate_poses(gt, odo.stamps_ns[:1], max_gap_ns=round(max_gap_s * NS_PER_S))
        anchor = at[0] if idx.size else ev.est_aligned[0]
        t = geometry.se2_ominus(anchor, odo.poses[0])
        odo_aligned = apply_transform(t, odo.poses)
    map_named, map_path = _named_file(run, "map")
    if map_named and map_path is None:
        warnings.append(f"map {map_named!r} from run.json not found; drawn without it")
    tags_named, tags_path = _named_file(run, "tags")
    if tags_named and tags_path is None:
        warnings.append(f"tag map {tags_named!r} from run.json not found")
    return RunEvaluation(
        name=name,
        **_run_facts(run),
        ground_truth=gt_desc,
        evaluation=ev,
        ground_truth_traj=gt_part,
        odometry_aligned=odo_aligned,
        map_path=map_path,
        tags_path=tags_path,
        warnings=warnings,
    )


__all__ = [
    "LOW_RANGE_MAX_M", "EvaluationResult", "GroundTruthSource", "RunData", "RunEvaluation",
    "TrajectoryEvaluation", "evaluate_runs", "evaluate_trajectory", "laser_range_label", "load_run",
    "parse_ground_truth", "read_log_ground_truth", "technique_label",
]
