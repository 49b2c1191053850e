"""What a fix does to the filter (step 4 of the package doc): ``tag_update`` resample / weight /
hybrid, the gate with its adaptive scale, injection (with the yaw prior) and re-initialisation.

:class:`UpdatePolicy` applies the fixes of one update in order; the gate's "lost" verdict comes
from :class:`~tagloc_cli.fusion.lost.LostTest`. It also keeps the fix log and the time of the last
used tag that the run outputs report.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli.diagnostics import Counters
from tagloc_cli.fusion.fixes import fix_cov, is_single
from tagloc_cli.fusion.gaussian import (
    chi2_3_quantile,
    fix_log_likelihood,
    fuse_yaw_prior,
    mahalanobis2,
    sample_around,
)
from tagloc_cli.fusion.lost import KeptFix, LostTest
from tagloc_cli.fusion.params import FusionParams

F64 = NDArray[np.float64]

# Adaptive gate: innovations of this many recent accepted fixes, once at least _NIS_MIN of them.
_NIS_WINDOW = 32
_NIS_MIN = 8
_NIS_MIN_SCALE = 1e-3  # only against degenerate data; real scales here are 0.01-1

# Adaptive injection width (tag_single_inflation_adaptive, UpdatePolicy.inject_scale): pairs of
# fixes of disjoint tag sets at most _PAIR_HORIZON_NS apart, the last _PAIR_WINDOW of them, once
# at least _PAIR_MIN; each new fix is paired with the last _RECENT fixes.
_PAIR_HORIZON_NS = 3_000_000_000
_PAIR_WINDOW = 32
_PAIR_MIN = 8
_RECENT = 8
# ... and per tag id: the last _PAIR_WINDOW pairs the tag was in, once at least _TAG_PAIR_MIN
_TAG_PAIR_MIN = 2


class LazyEstimate:
    """``amcl.estimate()``, computed at most once until :meth:`clear`.

    The clustering costs; only frames with tags need it (an ambiguous tag's tie-break, the gate).
    """

    def __init__(self, amcl: Any) -> None:
        self.amcl = amcl
        self._cache: list[Any] = []

    def __call__(self) -> Any:
        if not self._cache:
            self._cache.append(self.amcl.estimate())
        return self._cache[0]

    def clear(self) -> None:
        self._cache.clear()


class UpdatePolicy:
    """Applies fixes to the filter by ``tag_update``; gates them (weight / hybrid).

    ``fixes_log``: one entry per fix; with ``tag_single_inflation_adaptive``, an entry whose fix
    was injected (resample; hybrid when lost) has ``inject_scale``, the scale that injection used
    (:meth:`fix_scale`; weight mode injects nothing and does not pair its fixes)."""

    def __init__(self, params: FusionParams, counters: Counters, global_start: bool = False) -> None:
        self.p = params
        self.counters = counters
        self.lost = LostTest(params, global_start)
        self._nis: deque[float] = deque(maxlen=_NIS_WINDOW)
        # the recent fixes at their updates, with their un-inflated floored covariances
        self._recent: deque[KeptFix] = deque(maxlen=_RECENT)
        self._pairs: deque[float] = deque(maxlen=_PAIR_WINDOW)
        self._tag_pairs: dict[int, deque[float]] = {}
        self._last_tag_ns: int | None = None
        self.fixes_log: list[dict[str, Any]] = []
        self.n_lost = 0

    def apply(self, amcl: Any, stamp_ns: int, odom_now: np.ndarray, fixes: list[tuple[Any, F64, F64]],
              estimate: LazyEstimate) -> list[int]:
        """Apply the fixes ``(fix, pose, cov)`` of this update in order; returns the tag ids used."""
        used: list[int] = []
        mode = self.p.tag_update
        odom_now = np.asarray(odom_now, dtype=np.float64)
        for fix, pose, cov in fixes:
            ids = frozenset(int(t) for t in fix.tag_ids)
            action = "inject"
            scale: float | None = None  # the adaptive scale of an injection (logged)
            if self.p.tag_single_inflation_adaptive and mode != "weight":  # weight never injects
                self._observe_pairs(int(stamp_ns), ids, fix, pose, odom_now)
            if mode == "resample":
                scale = self._inject_fix(amcl, fix, pose, cov, estimate)
                accepted = True
            else:
                action = self.decide(amcl, stamp_ns, ids, pose, cov, odom_now, estimate())
                accepted = action != "reject"
                if action == "lost":
                    self.n_lost += 1
                    if mode == "hybrid":
                        scale = self._inject_fix(amcl, fix, pose, cov, estimate)
                    else:
                        self.reinit(amcl, pose, cov)
                if accepted:
                    amcl.correct(fix_log_likelihood(amcl.filter.poses, pose, cov))
                    self.counters.add("fixes_weighted")
                    estimate.clear()  # the next fix of this update gates against the new estimate
            entry = {"stamp_ns": int(stamp_ns), "tags": sorted(ids),
                     "pose": [round(float(v), 4) for v in pose],
                     "accepted": bool(accepted), "action": action}
            if scale is not None:
                entry["inject_scale"] = round(scale, 4)
            self.fixes_log.append(entry)
            if accepted:
                used.extend(ids)
                self._last_tag_ns = stamp_ns
        return sorted(set(used))

    # ------------------------------------------------------------------ injection width

    def inject_scale(self, tag_id: int | None = None) -> float:
        """The covariance scale of a single-tag fix's injected particles (``tag_single_inflation``
        unless ``tag_single_inflation_adaptive`` and enough fix pairs were seen); ``tag_id``: the
        fix's tag, whose own pairs can only widen it.

        DEPARTURE from the paper (and from a fixed inflation): the scale is estimated from the
        fixes' own consistency (covariance matching). Two fixes of disjoint tag sets, the older
        carried by odometry to the newer one's update, differ by both fixes' errors: with a right
        tag map that difference is distributed as s · χ²(3) in the metric of their un-inflated
        covariances Σ_a + Σ_b, s the factor by which the covariances understate the errors. A
        wrong tag map (a survey 0.16 m off) makes every pair of tags disagree by the map's
        errors; a right one leaves only the pixel noise (corridor_low, over the run: the window's
        median normalized difference² 0.13-0.54 with the true tag map, s 0.06-0.23, so 1; 4.4-460
        with the README's surveyed one, 0.16 m off, so the inflation). s is the pairs' median over
        χ²(3)'s median (robust to a few ambiguous flips), clipped to [1, tag_single_inflation]:
        never narrower than the propagated covariance, never wider than the fixed inflation
        (a ``tag_single_inflation`` <= 1 leaves no range: that factor as it is).
        Fewer than 8 pairs: the fixed inflation. The odometry between the two fixes is not
        subtracted (it only widens, the safe side), and only the injection uses it: the gate and
        the weighting keep the fixed inflation, which is also their tempering (fixes.py).
        The global median would not see one wrong tag in a right map, so a fix of tag k takes
        the larger of the global s and the s of the pairs tag k was in (from 2 of them): a tag
        that disagrees with its neighbours keeps the inflation from its first fix on, when the
        neighbours' fixes are still recent (corridor_low, a tag moved 1 m: ``benchmarks/
        fusion_accuracy.py`` case 5; the gate of ``weight`` / ``hybrid`` stops such a tag anyway).
        """
        infl = float(self.p.tag_single_inflation)
        # infl <= 1 (a narrowing, not an inflation): no range to adapt in, the fixed factor
        if not self.p.tag_single_inflation_adaptive or len(self._pairs) < _PAIR_MIN or infl <= 1.0:
            return infl
        ref = chi2_3_quantile(0.5)
        s = float(np.median(np.asarray(self._pairs))) / ref
        own = self._tag_pairs.get(int(tag_id)) if tag_id is not None else None
        if own is not None and len(own) >= _TAG_PAIR_MIN:
            s = max(s, float(np.median(np.asarray(own))) / ref)
        return min(infl, max(1.0, s))

    def fix_scale(self, fix: Any) -> float:
        """The factor on ``fix``'s propagated covariance its injection uses: a single-tag fix's
        :meth:`inject_scale`, 1 for a multi-tag frame (never inflated)."""
        return self.inject_scale(int(fix.tag_ids[0])) if is_single(fix) else 1.0

    def injection_cov(self, fix: Any, cov: F64, scale: float | None = None) -> F64:
        """The covariance injected particles are drawn from: ``cov`` (the fix's, as fixes.py made
        it for the gate and the weighting), or the fix's with the adaptive ``scale`` (default:
        :meth:`fix_scale`) for a single-tag frame."""
        if not self.p.tag_single_inflation_adaptive or not is_single(fix):
            return cov
        if scale is None:
            scale = self.fix_scale(fix)
        if scale == self.p.tag_single_inflation:
            return cov  # fixes.py's own: fix_cov(fix, tag_single_inflation)
        return fix_cov(fix, scale, self.p)

    def _inject_fix(self, amcl: Any, fix: Any, pose: F64, cov: F64,
                    estimate: LazyEstimate) -> float | None:
        """Inject around one fix; returns the adaptive scale used (None: the option is off)."""
        scale = self.fix_scale(fix) if self.p.tag_single_inflation_adaptive else None
        self.inject(amcl, pose, self.injection_cov(fix, cov, scale), estimate)
        return scale

    def _observe_pairs(self, stamp_ns: int, ids: frozenset[int], fix: Any, pose: F64,
                       odom_now: F64) -> None:
        """Pair this fix with the recent fixes of disjoint tag sets (:meth:`inject_scale`)."""
        this = KeptFix.kept(stamp_ns, ids, pose, fix_cov(fix, 1.0, self.p), odom_now)
        for kept in self._recent:
            if kept.tag_ids & ids or stamp_ns - kept.stamp_ns > _PAIR_HORIZON_NS:
                continue
            d2 = kept.d2(this.pose, this.cov, this.odom)
            if d2 is None:
                continue  # a singular metric: no pair
            self._pairs.append(d2)
            for t_id in ids | kept.tag_ids:
                own = self._tag_pairs.get(t_id)
                if own is None:
                    own = self._tag_pairs[t_id] = deque(maxlen=_PAIR_WINDOW)
                own.append(d2)
        self._recent.append(this)

    # ------------------------------------------------------------------ actions

    def _proposal(self, amcl: Any, pose: F64, cov: F64, estimate: LazyEstimate | None = None
                  ) -> tuple[F64, F64]:
        """Where injected particles are drawn: the fix, fused with the filter's yaw (package doc).

        ``estimate``: the update's own (PERF: the gate of this fix computed it already, and the
        particles have not moved since; the estimate is a clustering)."""
        if not self.p.tag_yaw_prior or amcl.filter.n == 0:
            return pose, cov
        est = estimate() if estimate is not None else amcl.estimate()
        out, c, used = fuse_yaw_prior(pose, cov, float(est.pose[2]), float(est.cov[2, 2]))
        if used:
            self.counters.add("fixes_yaw_prior")
        return out, c

    def inject(self, amcl: Any, pose: F64, cov: F64, estimate: LazyEstimate | None = None) -> None:
        """The paper's partial resampling: ``tag_resample_fraction`` of the particles drawn
        around the fix (with the filter's yaw when they agree), w_slow / w_fast reset.
        ``estimate``: the update's lazy estimate, cleared here (the particles move)."""
        n = max(1, round(self.p.tag_resample_fraction * amcl.filter.n))
        mean, c = self._proposal(amcl, pose, cov, estimate)
        if estimate is not None:
            estimate.clear()
        amcl.filter.inject(sample_around(mean, c, n, amcl.rng))
        amcl.filter.reset_recovery()
        self.counters.add("fixes_injected")

    def reinit(self, amcl: Any, pose: F64, cov: F64) -> None:
        """Start the filter again at the fix, as a new initial pose would (weight mode, lost).

        The fix alone: when the filter is lost its yaw is no prior worth having."""
        amcl.filter.init_gaussian(pose, cov)
        self.counters.add("fixes_reinit")

    # ------------------------------------------------------------------ gating

    def gate_scale(self) -> float:
        """Scale of the innovation covariance the gate uses (1 until enough fixes were seen).

        nav2's default motion noise (alpha1..4 = 0.2) and a pessimistic corner noise make the
        predicted innovation covariance Σ_est + Σ_fix much larger than the innovations really
        are (normalized innovation² of accepted fixes on corridor_low: mean 0.12, 99th
        percentile 0.7, against 3 and 11.3 for a calibrated filter), so a 1 m survey error
        (normalized innovation² about 20) would pass the 99.9 % gate. If the innovations are
        c·χ²(3), the largest of the last n is about c·F⁻¹(n / (n + 1)) (its order statistic);
        that estimates c (innovation-based adaptive estimation). The largest, not the mean,
        because the real innovations are heavier-tailed than χ²: the gate then sits at least
        16.27 / 8.9 = 1.8 times above every recent accepted innovation. It only ever tightens
        the gate (scale <= 1).
        """
        n = len(self._nis)
        if not self.p.tag_gate_adaptive or n < _NIS_MIN:
            return 1.0
        ref = chi2_3_quantile(n / (n + 1.0))
        return float(min(1.0, max(_NIS_MIN_SCALE, max(self._nis) / ref)))

    def decide(self, amcl: Any, stamp_ns: int, tag_ids: frozenset[int], pose: F64, cov: F64,
               odom_now: F64, est: Any | None = None) -> str:
        """Gate one fix (weight / hybrid): 'accept', 'lost' (accept and relocalise) or 'reject'.

        ``pose`` / ``cov``: the fix at ``stamp_ns``; ``odom_now``: the odometry pose then (to
        carry earlier rejected fixes to this time); ``est``: ``amcl.estimate()`` if at hand.
        Only the bookkeeping changes (rejected fixes, innovations); the filter is untouched.
        """
        ids = frozenset(int(t) for t in tag_ids)
        pose = np.asarray(pose, dtype=np.float64)
        cov = np.asarray(cov, dtype=np.float64)
        odom_now = np.asarray(odom_now, dtype=np.float64)
        if est is None:
            est = amcl.estimate()
        action = self._decide(amcl, est, int(stamp_ns), ids, pose, cov, odom_now)
        if action != "reject":
            self.lost.confirm(int(stamp_ns))
        return action

    def _decide(self, amcl: Any, est: Any, stamp_ns: int, ids: frozenset[int], pose: F64,
                cov: F64, odom_now: F64) -> str:
        p = self.p
        if self.lost.confirmed_ns is None:
            # a global start (or nothing accepted since): no estimate to gate against
            self.counters.add("lost_unconfirmed")
            return "lost"
        d2 = mahalanobis2(pose, est.pose, np.asarray(est.cluster_cov) + cov)
        if d2 <= p.tag_gate_chi2 * self.gate_scale():
            self._nis.append(d2)
            return "accept"
        if self.lost.by_recovery(amcl):
            self.counters.add("lost_by_recovery")
            return "lost"
        if self.lost.by_tags(stamp_ns, ids, pose, cov, odom_now):
            self.counters.add("lost_by_tags")
            return "lost"
        self.counters.add("fixes_rejected")
        return "reject"

    # ------------------------------------------------------------------ outputs

    def segment(self, stamp_ns: int) -> str:
        if self._last_tag_ns is not None and stamp_ns - self._last_tag_ns <= 3_000_000_000:
            return "tags"
        return "no_tags"
