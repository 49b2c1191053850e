"""Suspect segments: where a run without ground truth most likely went wrong (pure numpy).

Two signals, each judged against the run's own typical level (a run in a cluttered building never
reaches the agreement of a simulated corridor, so fixed thresholds would not travel):

- **agreement**: ``typical`` is the 75th percentile of the agreement of the updates whose cloud
  is tight (spread under its own median: a global start must not drag the reference down); the
  75th percentile, not the median, so that a run lost for up to three quarters of its time still
  has its good level as the reference. ``σ`` is 1.4826 x the median absolute deviation of the
  upper half of those values (the normal-equivalent scale of the good level's jitter; the lower
  half may be the lost part). An update is suspect
  when its agreement is below ``typical - max(k_mad σ, rel_drop typical)``: at least
  ``rel_drop`` (a third) of the run's typical share of end points off the walls, and beyond its
  usual jitter. The MAD alone would flag a 2 % dip in a simulated run whose agreement is always
  0.99; and a correct run on a real log dips by a quarter where the map is thin (aces: 9.6 % of
  its time below a 15 % drop, 2.2 % below a third), while a run 0.3 m / 5 deg off loses three
  quarters of its agreement (benchmarks/agreement_validation.py).
- **spread**: the cloud's position standard deviation ``sqrt(cov_xx + cov_yy)`` above
  ``max(k_spread x its median, spread_min_m)``: the cloud exploded (a global start, a filter
  that lost track and spread out).

- **tags** (with ``evaluate --tags``, :mod:`~tagloc_cli.evaluation.tag_check`): the last tag fix
  the camera gave disagreed with the run's pose.

Flagged updates hold until the next update; flagged stretches closer than ``merge_gap_s`` are
joined; a segment is kept when it lasts at least ``min_suspect_s``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

K_MAD = 4.0
REL_DROP = 1.0 / 3.0
K_SPREAD = 4.0
SPREAD_MIN_M = 0.5
MERGE_GAP_S = 1.0


@dataclass(frozen=True)
class SuspectRule:
    typical_agreement: float
    agreement_sigma: float
    agreement_threshold: float
    typical_spread_m: float
    spread_threshold_m: float

    def to_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class Suspect:
    start_s: float  # since the run's first update
    end_s: float
    start_ns: int
    end_ns: int
    signals: tuple[str, ...]  # "agreement", "spread", "tags"
    min_agreement: float
    max_spread_m: float

    @property
    def duration_s(self) -> float:
        return self.end_s - self.start_s

    def evidence(self, rule: SuspectRule) -> str:
        parts = []
        if "agreement" in self.signals:
            parts.append(f"agreement down to {self.min_agreement:.2f} (typical "
                         f"{rule.typical_agreement:.2f}, threshold {rule.agreement_threshold:.2f})")
        if "tags" in self.signals:
            parts.append("the tags seen disagree with the pose")
        if "spread" in self.signals:
            parts.append(f"spread up to {self.max_spread_m:.2f} m (typical "
                         f"{rule.typical_spread_m:.2f} m, threshold {rule.spread_threshold_m:.2f} m)")
        return "; ".join(parts)

    def to_dict(self, rule: SuspectRule) -> dict[str, Any]:
        return {"start_s": self.start_s, "end_s": self.end_s, "start_ns": self.start_ns,
                "end_ns": self.end_ns, "duration_s": self.duration_s,
                "signals": list(self.signals), "min_agreement": self.min_agreement,
                "max_spread_m": self.max_spread_m, "evidence": self.evidence(rule)}


def suspect_rule(agreement: F64, spread_m: F64) -> SuspectRule:
    """The thresholds of this run (see the module docstring)."""
    a = np.asarray(agreement, dtype=np.float64)
    s = np.asarray(spread_m, dtype=np.float64)
    s_ok = np.isfinite(s)
    typ_s = float(np.median(s[s_ok])) if s_ok.any() else np.nan
    tight = np.isfinite(a)
    if np.isfinite(typ_s):
        tight &= ~s_ok | (s <= typ_s)
    ref = a[tight] if tight.sum() >= 5 else a[np.isfinite(a)]
    if ref.size:
        typ_a = float(np.percentile(ref, 75))
        upper = ref[ref >= np.median(ref)]
        sigma = 1.4826 * float(np.median(np.abs(upper - np.median(upper))))
        thr_a = typ_a - max(K_MAD * sigma, REL_DROP * typ_a)
    else:
        typ_a = sigma = thr_a = np.nan
    thr_s = max(K_SPREAD * typ_s, SPREAD_MIN_M) if np.isfinite(typ_s) else SPREAD_MIN_M
    return SuspectRule(typ_a, sigma, thr_a, typ_s, thr_s)


def flagged(agreement: F64, spread_m: F64, rule: SuspectRule) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Per update: (agreement suspect, spread suspect)."""
    a = np.asarray(agreement, dtype=np.float64)
    s = np.asarray(spread_m, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        low = np.isfinite(a) & (a < rule.agreement_threshold)
        wide = np.isfinite(s) & (s > rule.spread_threshold_m)
    return low, wide


def find_suspects(stamps_ns: I64, agreement: F64, spread_m: F64, *, min_suspect_s: float = 2.0,
                  rule: SuspectRule | None = None,
                  merge_gap_s: float = MERGE_GAP_S,
                  tags_disagree: NDArray[np.bool_] | None = None) -> tuple[list[Suspect], SuspectRule]:
    """Suspect segments of one run, and the rule that found them."""
    st = np.asarray(stamps_ns, dtype=np.int64)
    a = np.asarray(agreement, dtype=np.float64)
    s = np.asarray(spread_m, dtype=np.float64)
    rule = rule or suspect_rule(a, s)
    if st.size == 0:
        return [], rule
    low, wide = flagged(a, s, rule)
    tags = np.zeros(st.size, dtype=bool) if tags_disagree is None else np.asarray(tags_disagree, dtype=bool)
    mask = low | wide | tags
    t = (st - st[0]).astype(np.float64) / 1e9
    step = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    t_end = np.append(t[1:], t[-1] + step)  # each update holds until the next
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1) - 1  # last flagged update of each run
    spans: list[list[int]] = []
    for i0, i1 in zip(starts.tolist(), ends.tolist(), strict=True):
        if spans and t[i0] - t_end[spans[-1][1]] < merge_gap_s:
            spans[-1][1] = i1
        else:
            spans.append([i0, i1])
    out: list[Suspect] = []
    for i0, i1 in spans:
        t0, t1 = float(t[i0]), float(t_end[i1])
        if t1 - t0 < min_suspect_s:
            continue
        sl = slice(i0, i1 + 1)
        sig = tuple(n for n, m in (("agreement", low[sl]), ("spread", wide[sl]), ("tags", tags[sl]))
                    if m.any())
        aa = a[sl][np.isfinite(a[sl])]
        ss = s[sl][np.isfinite(s[sl])]
        end_ns = int(st[i1 + 1]) if i1 + 1 < st.size else int(st[-1] + round(step * 1e9))
        out.append(Suspect(t0, t1, int(st[i0]), end_ns, sig,
                           float(aa.min()) if aa.size else np.nan,
                           float(ss.max()) if ss.size else np.nan))
    return out, rule


def suspect_mask(stamps_ns: I64, suspects: list[Suspect]) -> NDArray[np.bool_]:
    """Which updates fall inside a suspect segment."""
    st = np.asarray(stamps_ns, dtype=np.int64)
    m = np.zeros(st.size, dtype=bool)
    for sp in suspects:
        m |= (st >= sp.start_ns) & (st < sp.end_ns)
    return m
