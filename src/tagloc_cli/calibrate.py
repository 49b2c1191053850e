"""Calibrate the motion model's alphas from a log's odometry and ground truth.

nav2's alphas (0.2 by default) are placeholders: they are the variance of the odometry's error per
unit of motion, a property of the robot (wheels, floor, encoder resolution), and AMCL's accuracy
depends on them (on tagloc's simulated office, nav2's defaults give 0.031 rad of mean yaw error,
alphas calibrated on another log of the same robot 0.008 rad; see benchmarks/replay_accuracy.py).
:func:`calibrate_odometry` measures them on a log that has ground truth (motion capture, a
simulator, a survey-grade localizer):

1. odometry and ground truth are read in one pass (``odom`` and ``ground_truth`` roles), or the
   ground truth from a TUM file (``ground_truth=``: a survey-grade localizer's poses moved into
   the map frame, stamps on the log's clock; ``time_offset_s`` shifts them as ``tagloc evaluate
   --time-offset`` does); odometry from TF ``odom_frame -> base_frame`` when the log has no
   odometry topic, as the replay reads it;
2. the odometry is cut into the increments the filter would see: a new increment starts when
   nav2's gate opens (|dx| or |dy| > update_min_d, or |dyaw| > update_min_a, odom frame). The
   replay gates at scan stamps, this at odometry stamps: an increment may end up to one
   odometry period earlier than the replay's;
3. the ground truth is interpolated at both ends of each increment; an increment with an
   odometry jump inside (the replay's reset rule) or an end outside the ground truth (a gap
   longer than ``max_gap_s``) is left out and counted;
4. ``mcl.motion_fit`` fits the alphas by maximum likelihood.

``start_s`` / ``end_s`` (seconds from the log's first odometry message) restrict the fit to the
odometry inside that window, so that the rest of the log is held out for a replay that checks the
alphas; only increments with both ends inside are used.

The ground truth's frame does not matter (each increment is compared in the robot's frame), its
clock does: a ground truth 0.09 s late moves every increment's ends along a turn.

Because nav2's noise is proportional to the motion while real errors are not exactly, the alphas
hold for the gate they were fitted with: calibrate with the update_min_d / update_min_a you
replay with.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli import __version__
from tagloc_cli.errors import LogError, ParamError
from tagloc_cli.mcl.amcl import UpdateGate
from tagloc_cli.mcl.motion_fit import COMPONENTS, AlphaFit, DriftCheck, drift_check, fit_alphas, increment_errors
from tagloc_cli.mcl.params import MOTION_MODELS, AmclParams
from tagloc_cli.replay.odometry import odometry_resets  # the replay's reset rule, the same here
from tagloc_cli.trajectory import NS_PER_S, interpolate_planar, sort_by_stamp

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

# Fewer increments than this cannot pin down four variances.
MIN_INCREMENTS = 10
# nav2 Humble+'s plugin name of each model, what the written file says whatever alias was given.
NAV2_PLUGIN = {"differential": "nav2_amcl::DifferentialMotionModel", "omnidirectional": "nav2_amcl::OmniMotionModel"}

# The drift check's window: consecutive increments (2.5 m at nav2's gate), about the stretch a
# laser may see nothing new along a corridor.
DRIFT_WINDOW = 10

ProgressFn = Callable[[float, float], None]  # (log seconds read, log seconds in total)


@dataclass(frozen=True)
class OdometryCalibration:
    """What :func:`calibrate_odometry` measured; :meth:`params` is what a replay would use."""

    log: str
    odom_topic: str
    ground_truth_topic: str  # the topic, or the TUM file's path (ground_truth_kind)
    model: str  # 'differential' or 'omnidirectional'
    robot_model_type: str  # the nav2 plugin name written to the file
    update_min_d: float
    update_min_a: float
    inflate: float
    fit: AlphaFit
    n_odometry: int
    n_ground_truth: int
    n_left_out_gaps: int  # increments with an end outside the ground truth
    n_left_out_jumps: int  # increments with an odometry jump inside
    distance_m: float  # odometry path length over the fitted increments
    rotation_rad: float  # odometry |yaw| change over the fitted increments
    drift: DriftCheck | None = None  # drift over DRIFT_WINDOW increments vs the fit's prediction
    warnings: list[str] = field(default_factory=list)
    ground_truth_kind: str = "topic"  # 'topic' (ground_truth_topic names it) or 'tum' (a file path)
    time_offset_s: float = 0.0  # added to the ground truth's stamps
    start_s: float | None = None  # the window fitted, seconds from the first odometry message
    end_s: float | None = None

    @property
    def suggested_inflate(self) -> float | None:
        """The drift check's factor (what ``inflate="auto"`` uses), or None without a check."""
        return None if self.drift is None else self.drift.covering_factor

    def params(self) -> dict[str, Any]:
        """AMCL parameters (nav2 names): the fitted alphas times ``inflate``, the motion model and
        the gate they hold for. Alphas the log did not excite are left out."""
        out: dict[str, Any] = {"robot_model_type": self.robot_model_type}
        for k, value in enumerate(self.fit.alphas, start=1):
            if self.fit.observed[k - 1]:
                out[f"alpha{k}"] = float(f"{value * self.inflate:.6g}")
        out["update_min_d"] = self.update_min_d
        out["update_min_a"] = self.update_min_a
        return out

    def window_text(self) -> str:
        """The fitted window in words ('the whole' when none was given)."""
        if self.start_s is None and self.end_s is None:
            return "the whole"
        end = "the end" if self.end_s is None else f"{self.end_s:g} s"
        return f"{0.0 if self.start_s is None else self.start_s:g} s to {end}"

    def to_dict(self) -> dict[str, Any]:
        f = self.fit
        names = COMPONENTS[self.model]
        return {
            "tagloc_version": __version__,
            "log": self.log,
            "odom_topic": self.odom_topic,
            "ground_truth_topic": self.ground_truth_topic if self.ground_truth_kind == "topic" else None,
            "ground_truth_file": self.ground_truth_topic if self.ground_truth_kind == "tum" else None,
            "time_offset_s": self.time_offset_s,
            "window_s": {"start": self.start_s, "end": self.end_s},
            "motion_model": self.model,
            "params": self.params(),
            "alphas_fitted": {f"alpha{k}": (float(a) if f.observed[k - 1] else None)
                              for k, a in enumerate(f.alphas, start=1)},
            "inflate": self.inflate,
            "increments": f.n_increments,
            "outliers": f.n_outliers,
            "left_out_ground_truth_gaps": self.n_left_out_gaps,
            "left_out_odometry_jumps": self.n_left_out_jumps,
            "odometry_messages": self.n_odometry,
            "ground_truth_messages": self.n_ground_truth,
            "distance_m": self.distance_m,
            "rotation_rad": self.rotation_rad,
            "mean_error": {n: float(v) for n, v in zip(names, f.mean_error, strict=True)},
            "rms_error": {n: float(v) for n, v in zip(names, f.rms_error, strict=True)},
            "within_2sigma": f.within_2sigma,
            "drift_check": None if self.drift is None else {
                "window_increments": self.drift.window, "windows": self.drift.n_windows,
                "yaw_ratio": self.drift.yaw_ratio, "distance_ratio": self.drift.distance_ratio,
                "suggested_inflate": self.suggested_inflate},
            "log_likelihood": f.log_likelihood,
            "warnings": list(self.warnings),
        }

    def to_yaml(self) -> str:
        """A nav2 parameters file (``amcl: ros__parameters:``) that ``tagloc replay --params``
        and nav2 itself read."""
        import yaml

        head = [
            f"# AMCL motion noise calibrated by tagloc {__version__} (tagloc calibrate-odometry)",
            f"# log: {self.log}",
            f"# odometry {self.odom_topic!r} vs ground truth {self.ground_truth_topic!r}: "
            f"{self.fit.n_increments} increments, {self.distance_m:.1f} m, "
            f"{math.degrees(self.rotation_rad):.0f} deg; {self.fit.n_outliers} outliers left out",
        ]
        if self.time_offset_s:
            head.append(f"# ground-truth stamps shifted by {self.time_offset_s:+g} s")
        if self.start_s is not None or self.end_s is not None:
            head.append(f"# fitted on {self.window_text()} of the log")
        if self.inflate != 1.0:
            why = ""
            if self.drift is not None and self.inflate == self.drift.covering_factor:
                why = (f" (drift check over {self.drift.window} increments in a row, observed / predicted "
                       f"variance: yaw {self.drift.yaw_ratio:.2f}, distance {self.drift.distance_ratio:.2f})")
            head.append(f"# alphas are the fitted values x {self.inflate:.3g}{why}")
        body = yaml.safe_dump({"amcl": {"ros__parameters": self.params()}}, sort_keys=False)
        return "\n".join(head) + "\n" + body


def calibrate_odometry(
    log: Path | str,
    *,
    robot_model_type: str = "nav2_amcl::DifferentialMotionModel",
    update_min_d: float = 0.25,
    update_min_a: float = 0.2,
    odom_topic: str | None = None,
    ground_truth_topic: str | None = None,
    ground_truth: Path | str | None = None,
    odom_frame: str = "odom",
    base_frame: str | None = None,
    time_offset_s: float = 0.0,
    start_s: float | None = None,
    end_s: float | None = None,
    max_gap_s: float = 0.2,
    inflate: float | str = "auto",
    outlier_sigmas: float = 6.0,
    progress: ProgressFn | None = None,
) -> OdometryCalibration:
    """Fit the alphas of ``robot_model_type`` to ``log`` (see the module docstring).

    ``ground_truth``: a TUM file instead of the log's ground-truth topic (not both).
    ``odom_frame`` / ``base_frame``: the TF edge odometry is read from when the log has no
    odometry topic (as ``tagloc replay``). ``time_offset_s`` is added to the ground truth's
    stamps. ``start_s`` / ``end_s``: fit only the odometry inside this window (seconds from the
    log's first odometry message).

    ``inflate``: the factor the written alphas are the fitted ones times; ``"auto"`` (default)
    takes the drift check's: the fitted, independent-increment noise scaled until it covers the
    drift observed over ``DRIFT_WINDOW`` increments in a row (1 when the log is too short to
    check, with a warning)."""
    if ground_truth is not None and ground_truth_topic:
        raise ParamError(f"--ground-truth {str(ground_truth)!r} and --ground-truth-topic {ground_truth_topic!r}: "
                         "expected one of them (a TUM file, or a topic of the log)")
    if not (isinstance(time_offset_s, (int, float)) and math.isfinite(time_offset_s)):
        raise ParamError(f"--time-offset {time_offset_s!r}: expected a finite number of seconds")
    if start_s is not None and not (math.isfinite(start_s) and start_s >= 0.0):
        raise ParamError(f"--start {start_s!r}: expected seconds >= 0 from the log's first odometry message")
    if end_s is not None and not (math.isfinite(end_s) and end_s > (start_s or 0.0)):
        after = f"--start {start_s:g}" if start_s is not None else "0"
        raise ParamError(f"--end {end_s!r}: expected seconds after {after} (from the log's first odometry "
                         "message)")
    if robot_model_type not in MOTION_MODELS:
        raise ParamError(f"robot_model_type {robot_model_type!r}; expected one of {sorted(MOTION_MODELS)}")
    # The gate's ranges are AMCL's; one validation for both.
    AmclParams(update_min_d=update_min_d, update_min_a=update_min_a).validate()
    if not (update_min_d > 0.0 or update_min_a > 0.0):
        raise ParamError("update_min_d and update_min_a are both 0: every odometry message would be "
                         "an increment; expected the gate the replay uses (nav2: 0.25 m, 0.2 rad)")
    auto = inflate == "auto"
    if not auto and not isinstance(inflate, (int, float)):
        raise ParamError(f"inflate = {inflate!r}; expected a number > 0 or 'auto'")
    factor = 1.0 if auto else float(inflate)
    for name, value, ok in (("max_gap_s", max_gap_s, max_gap_s > 0), ("inflate", factor, factor > 0),
                            ("outlier_sigmas", outlier_sigmas, outlier_sigmas >= 3)):
        if not (ok and math.isfinite(value)):
            raise ParamError(f"{name} = {value!r}; expected a number > 0"
                             + (" and >= 3" if name == "outlier_sigmas" else ""))
    model = MOTION_MODELS[robot_model_type]
    # The file is for nav2 too, whose Humble+ loads the model as a plugin: an alias ('omni',
    # 'diff', ...) is written as the plugin's name.
    plugin = NAV2_PLUGIN[model]
    path = Path(log)
    warnings: list[str] = []
    o_st, o_ps, g_st, g_ps, o_name, g_name = _read(path, odom_topic, ground_truth_topic, ground_truth,
                                                   odom_frame, base_frame, progress, warnings)
    offset_ns = round(time_offset_s * NS_PER_S)
    g_st = g_st + offset_ns
    shifted = f" shifted by {time_offset_s:+g} s" if offset_ns else ""
    if g_st[-1] < o_st[0] or g_st[0] > o_st[-1]:
        # Not one increment can be compared: a ground truth of another log, or on another clock.
        raise LogError(
            f"ground truth {g_name!r}{shifted} spans {g_st[0] / NS_PER_S:.3f}-{g_st[-1] / NS_PER_S:.3f} s, "
            f"the odometry {o_name!r} of {str(path)!r} {o_st[0] / NS_PER_S:.3f}-{o_st[-1] / NS_PER_S:.3f} s; "
            "expected them to overlap (the ground truth of this log, on its clock: --time-offset)")
    if start_s is not None or end_s is not None:
        duration_s = (o_st[-1] - o_st[0]) / NS_PER_S
        if start_s is not None and start_s >= duration_s:
            raise LogError(f"--start {start_s:g}: the odometry {o_name!r} of {str(path)!r} lasts "
                           f"{duration_s:.3f} s from its first message; expected a start before that")
        rel = o_st - o_st[0]
        inside = rel >= (0 if start_s is None else round(start_s * NS_PER_S))
        if end_s is not None:
            inside &= rel <= round(end_s * NS_PER_S)
        o_st, o_ps = o_st[inside], o_ps[inside]
    window = "" if start_s is None and end_s is None else (
        f" between {start_s or 0.0:g} s and " + ("the end" if end_s is None else f"{end_s:g} s"))

    # Increments as the gate cuts them; a reset (jump) ends one and starts the next after it.
    gate = UpdateGate(update_min_d, update_min_a)
    jump = odometry_resets(o_st, o_ps) != 0
    starts: list[int] = []
    ends: list[int] = []
    start = 0
    for i in range(1, o_st.size):
        if jump[i - 1]:
            start = i
            continue
        if gate.should_update(o_ps[start], o_ps[i]):
            starts.append(start)
            ends.append(i)
            start = i
    n_jumps = int(jump.sum())
    s_idx = np.asarray(starts, dtype=np.int64)
    e_idx = np.asarray(ends, dtype=np.int64)
    max_gap_ns = round(max_gap_s * NS_PER_S)
    ok0, g0 = interpolate_planar(g_st, g_ps, o_st[s_idx], max_gap_ns)
    ok1, g1 = interpolate_planar(g_st, g_ps, o_st[e_idx], max_gap_ns)
    covered = ok0 & ok1
    n_gaps = int((~covered).sum())
    # Of those, the ones with an end before or after the ground truth; the others fall in one of
    # its gaps longer than max_gap_s (a user's --max-gap below the ground truth's period, or a
    # dropout): told apart, as the fix for each differs.
    out_of_range = ((o_st[s_idx] < g_st[0]) | (o_st[s_idx] > g_st[-1]) | (o_st[e_idx] < g_st[0])
                    | (o_st[e_idx] > g_st[-1]))
    n_outside = int((~covered & out_of_range).sum())
    s_idx, e_idx, g0, g1 = s_idx[covered], e_idx[covered], g0[covered], g1[covered]
    if s_idx.size < MIN_INCREMENTS:
        raise LogError(
            f"{str(path)!r}: {s_idx.size} odometry increments{window} with ground truth at both ends "
            f"(gate {update_min_d:g} m / {update_min_a:g} rad; {n_outside} outside the ground truth's time range "
            f"and {n_gaps - n_outside} in gaps of the ground truth longer than --max-gap {max_gap_s:g} s, of "
            f"{g_name!r}; {n_jumps} odometry jumps); expected at least {MIN_INCREMENTS}: a longer "
            f"{'window' if window else 'log'}, or one where the robot moves")
    inc = increment_errors(model, o_ps[s_idx], o_ps[e_idx], g0, g1)
    fit = fit_alphas(inc, outlier_sigmas=outlier_sigmas)
    drift = drift_check(inc, fit, s_idx[1:] == e_idx[:-1], window=DRIFT_WINDOW)
    warnings += [f"alpha{k} is not excited by this log (no such motion); left out of the parameters"
                for k in range(1, 6) if not fit.observed[k - 1] and k <= (5 if model == "omnidirectional" else 4)]
    if auto:
        if drift is None:
            warnings.append(f"too few runs of {DRIFT_WINDOW} consecutive increments for the drift check; "
                            "the alphas are written as fitted (--inflate 1)")
        else:
            factor = drift.covering_factor
    if fit.n_outliers > 0.05 * (fit.n_increments + fit.n_outliers):
        warnings.append(f"{fit.n_outliers} of {fit.n_increments + fit.n_outliers} increments are beyond "
                        f"{outlier_sigmas:g} sigma of the fit (ground-truth glitches, slips or a "
                        "kidnap?); they were left out")
    return OdometryCalibration(
        log=str(path), odom_topic=o_name, ground_truth_topic=g_name, model=model,
        robot_model_type=plugin, update_min_d=float(update_min_d),
        update_min_a=float(update_min_a), inflate=factor, fit=fit,
        n_odometry=int(o_st.size), n_ground_truth=int(g_st.size), n_left_out_gaps=n_gaps,
        n_left_out_jumps=n_jumps,
        distance_m=float(inc.trans_m.sum()), rotation_rad=float(inc.rot_rad.sum()),
        drift=drift, warnings=warnings, ground_truth_kind="topic" if ground_truth is None else "tum",
        time_offset_s=float(time_offset_s), start_s=None if start_s is None else float(start_s),
        end_s=None if end_s is None else float(end_s),
    )


def _read(path: Path, odom_topic: str | None, gt_topic: str | None, gt_file: Path | str | None,
          odom_frame: str, base_frame: str | None, progress: ProgressFn | None,
          warnings: list[str]) -> tuple[I64, F64, I64, F64, str, str]:
    from tagloc_cli.logs import GroundTruthEvent, OdomEvent, open_log
    from tagloc_cli.logs.tf_odometry import odometry_events, resolve_odometry

    g_st: list[int] = []
    g_ps: list[F64] = []
    g_name = ""
    if gt_file is not None:
        from tagloc_cli.errors import EvaluationError
        from tagloc_cli.trajectory import read_tum

        try:
            traj = read_tum(gt_file)
        except EvaluationError as exc:
            raise EvaluationError(f"--ground-truth: {exc}") from None
        g_st = [int(t) for t in traj.stamps_ns]
        g_ps = list(traj.poses)
        g_name = str(gt_file)
    topics = {k: v for k, v in (("odom", odom_topic), ("ground_truth", gt_topic)) if v}
    roles = {"odom"} if gt_file is not None else {"odom", "ground_truth"}
    o_st: list[int] = []
    o_ps: list[F64] = []
    with open_log(path, topics=topics) as reader:
        if odom_topic:
            reader.topic_for("odom")  # an explicit topic must exist: its error names the choices
        if gt_file is None:
            try:
                g_name = reader.topic_for("ground_truth")
            except LogError as exc:
                raise LogError(f"{exc}; calibration needs ground truth (--ground-truth-topic, or "
                               "--ground-truth FILE.tum)") from None
        # No odom topic: odometry from TF odom -> base, as the replay (and nav2) would use.
        tf_odom = resolve_odometry(reader, odom_frame, base_frame)
        o_name = reader.roles["odom"] if tf_odom is None else tf_odom.describe()
        read_topics = [t for t in (reader.roles.get("odom"), reader.roles.get("tf"),
                                   g_name if gt_file is None else None) if t]
        firsts = [v for t in read_topics if (v := reader.topics[t].first_record_ns) is not None]
        lasts = [v for t in read_topics if (v := reader.topics[t].last_record_ns) is not None]
        first = min(firsts) if firsts else None
        total_s = (max(lasts) - min(firsts)) / NS_PER_S if firsts and lasts else 0.0
        for i, ev in enumerate(odometry_events(reader, roles, tf_odom)):
            if isinstance(ev, OdomEvent):
                o_st.append(int(ev.stamp_ns))
                o_ps.append(np.asarray(ev.pose, dtype=np.float64))
            elif isinstance(ev, GroundTruthEvent):
                g_st.append(int(ev.stamp_ns))
                g_ps.append(np.asarray(ev.pose, dtype=np.float64))
            if progress is not None and first is not None and i % 500 == 0:
                progress((int(ev.stamp_ns) - first) / NS_PER_S, total_s)
        if progress is not None:
            progress(total_s, total_s)
    if gt_file is not None and len(g_st) < 2:
        raise LogError(f"--ground-truth {g_name!r} has {len(g_st)} poses; expected at least 2")
    for name, st in ((o_name, o_st), (g_name, g_st)):
        if len(st) < 2:
            raise LogError(f"topic {name!r} in {str(path)!r} has {len(st)} messages; expected at least 2")
    series = []
    for name, st, ps in ((o_name, o_st, o_ps), (g_name, g_st, g_ps)):
        s_arr, p_arr = sort_by_stamp(st, np.stack(ps))
        finite = np.all(np.isfinite(p_arr), axis=1)
        if not finite.all():
            # Dropped like missing messages: increments ending there fall in a gap (max_gap_s)
            # or, for odometry, span the neighbours.
            warnings.append(f"topic {name!r}: {int((~finite).sum())} poses with NaN/inf were left out")
            s_arr, p_arr = s_arr[finite], p_arr[finite]
        if s_arr.size < 2:
            raise LogError(f"topic {name!r} in {str(path)!r} has {s_arr.size} finite poses; expected at "
                           "least 2")
        series.append((s_arr, p_arr))
    (os_, op), (gs, gp) = series
    return os_, op, gs, gp, o_name, g_name
