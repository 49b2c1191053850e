"""The lost test: is the filter lost, so that a fix the gate rejected should relocalise it?

Lost by recovery (nav2's w_fast / w_slow below ``tag_lost_ratio``) or by consistent tags (rejected
fixes that agree with each other for ``tag_lost_s`` and ``tag_lost_fixes`` frames, from two tag
ids, or from one id against a filter no tag confirmed for ``tag_confirm_s``; the package doc has
the whole rule). :class:`LostTest` keeps what the rule needs: the rejected fixes since the last
accepted one, and the stamp of that confirmation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli.fusion.fixes import carry
from tagloc_cli.fusion.gaussian import mahalanobis2
from tagloc_cli.fusion.params import FusionParams

F64 = NDArray[np.float64]


@dataclass
class KeptFix:
    """A fix kept for comparison with later ones: the lost test's rejected fixes, the update
    policy's recent fixes (policy.UpdatePolicy.inject_scale)."""

    stamp_ns: int
    tag_ids: frozenset[int]
    pose: F64  # the fix, at stamp_ns
    cov: F64
    odom: F64  # odometry pose at stamp_ns

    @classmethod
    def kept(cls, stamp_ns: int, tag_ids: frozenset[int], pose: Any, cov: Any, odom: Any) -> KeptFix:
        """A record holding float64 copies of the caller's arrays (the caller's are not its)."""
        return cls(int(stamp_ns), tag_ids, np.array(pose, dtype=np.float64),
                   np.array(cov, dtype=np.float64), np.array(odom, dtype=np.float64))

    def d2(self, pose: F64, cov: F64, odom_now: F64) -> float | None:
        """Mahalanobis distance² of the fix ``(pose, cov)`` at odometry ``odom_now`` from this
        one carried there by odometry, in the metric ``cov + self.cov``; None when that metric is
        singular (zero floors and a fix without yaw variance): no evidence either way."""
        try:
            return mahalanobis2(pose, carry(self.pose, self.odom, odom_now), cov + self.cov)
        except np.linalg.LinAlgError:
            return None


class LostTest:
    """The rejected fixes and the last confirmation; the two ways of being lost."""

    def __init__(self, params: FusionParams, global_start: bool = False) -> None:
        self.p = params
        self._rejected: list[KeptFix] = []
        # stamp of the last accepted fix (a given initial pose counts as one; a global start not)
        self.confirmed_ns: int | None = None
        self._global_start = bool(global_start)
        self._started = False

    def start(self, stamp_ns: int) -> None:
        """At every update; the first one confirms a given initial pose."""
        if not self._started:
            self._started = True
            if not self._global_start:
                self.confirmed_ns = int(stamp_ns)  # a given initial pose vouches for the start

    def confirm(self, stamp_ns: int) -> None:
        """A fix was accepted at ``stamp_ns``: the rejected ones before it are forgotten."""
        self.confirmed_ns = int(stamp_ns)
        self._rejected.clear()

    def by_recovery(self, amcl: Any) -> bool:
        # nav2's w_diff = max(0, 1 - w_fast / w_slow); it stays 0 unless recovery_alpha_* are set
        return bool(amcl.filter.w_diff > 1.0 - self.p.tag_lost_ratio)

    def by_tags(self, stamp_ns: int, ids: frozenset[int], pose: F64, cov: F64,
                odom_now: F64) -> bool:
        """Records the rejected fix; True when it and earlier ones make the filter lost."""
        p = self.p
        agree: list[KeptFix] = []
        contradict = False
        for r in self._rejected:
            d2 = r.d2(pose, cov, odom_now)
            if d2 is None:
                continue
            if d2 <= p.tag_gate_chi2:
                agree.append(r)
            elif not (r.tag_ids & ids):
                contradict = True  # another tag disagrees with both the filter and this one
        self._rejected.append(KeptFix.kept(stamp_ns, ids, pose, cov, odom_now))
        if len(self._rejected) > 256:
            self._rejected = self._rejected[-256:]
        first_ns = min([r.stamp_ns for r in agree], default=int(stamp_ns))
        span_s = (stamp_ns - first_ns) / 1e9
        if len(agree) + 1 < p.tag_lost_fixes or span_s < p.tag_lost_s:
            return False
        all_ids = set(ids)
        for r in agree:
            all_ids |= r.tag_ids
        if len(all_ids) >= 2:
            return True
        if contradict:
            return False
        age_s = math.inf if self.confirmed_ns is None else (stamp_ns - self.confirmed_ns) / 1e9
        return age_s >= p.tag_confirm_s
