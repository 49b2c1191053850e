"""Odometry from TF, for logs that have ``odom -> base`` on ``/tf`` but no Odometry topic.

nav2's AMCL itself reads odometry from TF (odom_frame_id -> base_frame_id), so a log recorded for
it needs no ``nav_msgs/Odometry`` topic. :func:`find_tf_odometry` picks the dynamic edge from the
odom frame to the robot's base, and :func:`odometry_events` merges that edge's samples, as
:class:`OdomEvent` s, into a reader's event stream, so that every consumer of the ``odom`` role
works unchanged.
"""

from __future__ import annotations

import heapq
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli import geometry
from tagloc_cli.errors import LogError
from tagloc_cli.logs.events import Event, OdomEvent
from tagloc_cli.logs.tf import TfBuffer

F64 = NDArray[np.float64]

_ZERO_TWIST = np.zeros(3)
_ZERO_TWIST.setflags(write=False)
_ZERO_COV = np.zeros((6, 6))
_ZERO_COV.setflags(write=False)


@dataclass(frozen=True)
class TfOdometry:
    """Where odometry comes from: the dynamic edge ``odom_frame -> edge_child`` and, when the
    base frame hangs below that child, the static ``T_child_base`` after it."""

    odom_frame: str
    edge_child: str
    base_frame: str
    T_child_base: F64 | None = None

    def describe(self) -> str:
        tail = f" (+ static {self.edge_child} -> {self.base_frame})" if self.T_child_base is not None else ""
        return f"TF {self.odom_frame} -> {self.edge_child}{tail}"


def find_tf_odometry(tf: TfBuffer, odom_frame: str = "odom", base_frame: str | None = None) -> TfOdometry | None:
    """The TF odometry of a log, or None when it has none.

    Without ``base_frame``: the only dynamic child of ``odom_frame``. With it: the dynamic edge
    ``odom_frame -> base_frame``, else the dynamic child of ``odom_frame`` from which a static
    chain leads to ``base_frame`` (``odom -> base_footprint -> base_link``)."""
    children = dynamic_children(tf, odom_frame)
    if base_frame is None:
        return TfOdometry(odom_frame, children[0], children[0]) if len(children) == 1 else None
    if base_frame in children:
        return TfOdometry(odom_frame, base_frame, base_frame)
    for child in children:
        if tf.can_transform(child, base_frame) and tf.is_static_chain(child, base_frame):
            return TfOdometry(odom_frame, child, base_frame, tf.lookup(child, base_frame, None))
    return None


def dynamic_children(tf: TfBuffer, odom_frame: str) -> list[str]:
    """The frames a dynamic TF edge leads to from ``odom_frame`` (for error messages)."""
    return sorted(c for p, c, static in tf.edges() if p == odom_frame and not static)


def tf_odometry_events(tf: TfBuffer, source: TfOdometry, topic: str) -> Iterator[OdomEvent]:
    """The odometry edge's samples as :class:`OdomEvent` s in stamp order. Taken from the TF
    buffer, which holds every transform of the log, rather than from the event stream, so that TF
    arriving in late bursts (as it does in real logs) is not lost to the reader's reorder window.
    Twist and covariance are zero: TF has neither."""
    stamps, mats = tf.edge_samples(source.odom_frame, source.edge_child)
    if source.T_child_base is not None:
        mats = mats @ source.T_child_base
    poses = geometry.se3_to_se2(mats)
    for k in range(stamps.size):
        yield OdomEvent(stamp_ns=int(stamps[k]), topic=topic, frame_id=source.odom_frame,
                        child_frame_id=source.base_frame, pose=poses[k], pose_se3=mats[k],
                        twist=_ZERO_TWIST, pose_cov=_ZERO_COV)


def resolve_odometry(reader: Any, odom_frame: str = "odom", base_frame: str | None = None) -> TfOdometry | None:
    """None when ``reader``'s log has an odom topic; else its TF odometry. A log with neither is
    a :class:`LogError` naming what was looked for."""
    if "odom" in reader.roles:
        return None
    tf = reader.tf_buffer()
    found = find_tf_odometry(tf, odom_frame, base_frame)
    if found is None:
        dyn = dynamic_children(tf, odom_frame)
        target = repr(base_frame) if base_frame else "a single base frame"
        seen = f" (dynamic children of {odom_frame!r}: {dyn})" if dyn else ""
        raise LogError(f"log {str(reader.path)!r} has no odom topic (nav_msgs/Odometry) and no dynamic TF from "
                       f"{odom_frame!r} to {target}{seen}; topics: {sorted(reader.topics)}; choose one with "
                       "--odom-topic, or --odom-frame / --base-frame")
    return found


def odometry_events(reader: Any, roles: Iterable[str], source: TfOdometry | None) -> Iterator[Event]:
    """``reader.events(roles)``, with the ``odom`` role made from TF when ``source`` says so (merged
    in stamp order; at equal stamps odometry first, as the reader orders them)."""
    wanted = set(roles)
    if source is None or "odom" not in wanted:
        return reader.events(roles=wanted)
    rest = wanted - {"odom"}
    stream: Iterator[Event] = reader.events(roles=rest) if rest else iter(())
    odo = tf_odometry_events(reader.tf_buffer(), source, reader.roles.get("tf", "/tf"))
    return heapq.merge(odo, stream, key=lambda e: e.stamp_ns)
