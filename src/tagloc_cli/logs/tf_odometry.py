"""Odometry from TF, for logs that have ``odom -> base`` on ``/tf`` but no Odometry topic.

nav2's AMCL itself reads odometry from TF (odom_frame_id -> base_frame_id), so a log recorded for
it needs no ``nav_msgs/Odometry`` topic. :func:`find_tf_odometry` picks the dynamic edge from the
odom frame to the robot's base, and :func:`odometry_from_tf` turns a stream's TF events into
:class:`OdomEvent` s of that edge, so that every consumer of the ``odom`` role works unchanged.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli import geometry
from tagloc_cli.errors import LogError
from tagloc_cli.logs.events import Event, OdomEvent, TfEvent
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
    children = [c for p, c, static in tf.edges() if p == odom_frame and not static]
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


def odometry_from_tf(events: Iterable[Event], source: TfOdometry, *, keep_tf: bool = False) -> Iterator[Event]:
    """``events`` with each transform of the odometry edge also yielded as an :class:`OdomEvent`
    (before its TF event; TF events themselves only with ``keep_tf``). Twist and covariance are
    zero: TF has neither."""
    parent, child, T_cb = source.odom_frame, source.edge_child, source.T_child_base
    for ev in events:
        if isinstance(ev, TfEvent):
            if not ev.static:
                for stamp, p, c, T in ev.transforms:
                    if p == parent and c == child:
                        T_ob = T if T_cb is None else T @ T_cb
                        yield OdomEvent(stamp_ns=int(stamp), topic=ev.topic, frame_id=parent,
                                        child_frame_id=source.base_frame, pose=geometry.se3_to_se2(T_ob),
                                        pose_se3=T_ob, twist=_ZERO_TWIST, pose_cov=_ZERO_COV)
            if keep_tf:
                yield ev
        else:
            yield ev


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


def odometry_events(reader: Any, roles: Iterable[str], source: TfOdometry | None, **kwargs: Any) -> Iterator[Event]:
    """``reader.events(roles)``, with the ``odom`` role made from TF when ``source`` says so."""
    wanted = set(roles)
    if source is None or "odom" not in wanted:
        return reader.events(roles=wanted, **kwargs)
    stream = reader.events(roles=(wanted - {"odom"}) | {"tf"}, **kwargs)
    return odometry_from_tf(stream, source, keep_tf="tf" in wanted)
