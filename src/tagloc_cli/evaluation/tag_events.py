"""A fused run's tag fixes as events on its timeline: what each fix did and how far it was from
the filter (its innovation), from run.json's ``fusion_stats.fix_log`` (pure numpy).

What a fix did, from the fusion's own ``action``: ``accept`` -> accepted (weighted),
``reject`` -> rejected (gated out), ``inject`` (the paper's resampling update) and ``lost`` (a
relocalisation: particles injected, or the filter restarted at the fix) -> injected.

The innovation is the fix against the filter's prediction at that update, which the run folder
does not store: it is rebuilt as the previous update's estimate carried by the odometry increment
between the two updates (what the motion model's mean predicts). The first update has no
previous one; its own estimate stands in.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli import geometry

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

_KIND = {"accept": "accepted", "reject": "rejected", "inject": "injected", "lost": "injected"}
KINDS = ("accepted", "rejected", "injected")


@dataclass(frozen=True)
class TagEvents:
    stamps_ns: I64
    kind: list[str]  # accepted / rejected / injected
    tags: list[tuple[int, ...]]
    innovation_m: F64
    innovation_yaw_rad: F64

    def __len__(self) -> int:
        return int(self.stamps_ns.size)

    def counts(self) -> dict[str, int]:
        return {k: sum(1 for x in self.kind if x == k) for k in KINDS}


def tag_events(fix_log: list[dict[str, Any]], stamps_ns: I64, poses: F64,
               odom_poses: F64 | None) -> TagEvents:
    """The fixes of ``fix_log`` with their innovation against the rebuilt prediction."""
    st = np.asarray(stamps_ns, dtype=np.int64)
    fixes = [f for f in fix_log if isinstance(f, dict) and "stamp_ns" in f and "pose" in f]
    if not fixes or st.size == 0:
        return TagEvents(np.zeros(0, np.int64), [], [], np.zeros(0), np.zeros(0))
    fst = np.array([int(f["stamp_ns"]) for f in fixes], dtype=np.int64)
    fpose = np.array([[float(v) for v in f["pose"]][:3] for f in fixes], dtype=np.float64)
    k = np.clip(np.searchsorted(st, fst, side="left"), 0, st.size - 1)
    prior = poses[k].copy()
    has_prev = k > 0
    if odom_poses is not None and odom_poses.shape == poses.shape and has_prev.any():
        kp = k[has_prev]
        inc = geometry.se2_between(odom_poses[kp - 1], odom_poses[kp])
        prior[has_prev] = geometry.se2_compose(poses[kp - 1], inc)
    d = fpose - prior
    return TagEvents(
        stamps_ns=fst,
        kind=[_KIND.get(str(f.get("action")), "accepted" if f.get("accepted") else "rejected")
              for f in fixes],
        tags=[tuple(int(t) for t in f.get("tags", ())) for f in fixes],
        innovation_m=np.hypot(d[:, 0], d[:, 1]),
        innovation_yaw_rad=np.abs(geometry.wrap_angle(d[:, 2])),
    )
