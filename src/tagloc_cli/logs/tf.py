"""A TF buffer: a tree of frames, static and time-stamped dynamic transforms, lookups.

``lookup(target, source, stamp_ns)`` returns ``T_target_source``: the pose of ``source`` in
``target`` (it maps points given in ``source`` into ``target``), through the tree in any
direction. Dynamic edges are interpolated between their two neighbouring samples (linear
translation, slerp rotation). Outside an edge's samples the nearest sample is used when the
gap is within ``tolerance_ns``; further out is a :class:`TfError` (tf2 refuses to extrapolate
too; the tolerance covers logs whose TF starts or ends a little after / before the sensors).

Each child frame has one parent (a tree, as in tf2). A transform that gives a known child a
new parent replaces the old edge; ``reparented`` counts such events.
"""

from __future__ import annotations

import bisect
import itertools
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli import geometry
from tagloc_cli.errors import LogError

F64 = NDArray[np.float64]

__all__ = ["TfBuffer", "TfError", "edge_backwards"]


class TfError(LogError):
    """A TF lookup that cannot be answered (no path between frames, out of time range)."""


@dataclass
class _Edge:
    parent: str
    static: bool
    stamps: list[int] = field(default_factory=list)
    mats: list[F64] = field(default_factory=list)
    _sorted: bool = True
    _t: F64 | None = None
    _q: F64 | None = None
    _st: NDArray[np.int64] | None = None

    def add(self, stamp_ns: int, T: F64) -> None:
        if self.static:
            self.stamps = [stamp_ns]
            self.mats = [T]
            return
        if self.stamps and stamp_ns < self.stamps[-1]:
            self._sorted = False
        self.stamps.append(stamp_ns)
        self.mats.append(T)
        self._st = None

    def extend(self, stamps_ns: list[int], mats: F64) -> None:
        """:meth:`add` of each dynamic sample, in order (``mats (N, 4, 4)``)."""
        st = self.stamps[-1:] + stamps_ns
        if any(b < a for a, b in itertools.pairwise(st)):
            self._sorted = False
        self.stamps.extend(stamps_ns)
        self.mats.extend(np.asarray(mats, dtype=np.float64))
        self._st = None

    def _arrays(self) -> tuple[NDArray[np.int64], F64, F64]:
        if self._st is None:
            st = np.asarray(self.stamps, dtype=np.int64)
            mats = np.asarray(self.mats, dtype=np.float64)
            if not self._sorted:
                order = np.argsort(st, kind="stable")
                st, mats = st[order], mats[order]
                self.stamps = st.tolist()
                self.mats = list(mats)
                self._sorted = True
            t, q = geometry.se3_to_tq(mats)
            self._st, self._t, self._q = st, t, q
        assert self._t is not None and self._q is not None
        return self._st, self._t, self._q

    def at(self, stamp_ns: int | None, tolerance_ns: int, child: str) -> F64:
        if self.static:
            return self.mats[-1]
        st, t, q = self._arrays()
        if stamp_ns is None:
            return self.mats[-1]
        i = bisect.bisect_left(self.stamps, stamp_ns)
        if i < len(self.stamps) and self.stamps[i] == stamp_ns:
            return self.mats[i]
        if i == 0 or i == len(self.stamps):
            j = 0 if i == 0 else len(self.stamps) - 1
            gap = abs(int(st[j]) - stamp_ns)
            if gap <= tolerance_ns:
                return self.mats[j]
            side = "before the first" if i == 0 else "after the last"
            raise TfError(
                f"TF {self.parent!r} -> {child!r} at stamp {stamp_ns} ns is {gap / 1e6:.1f} ms "
                f"{side} sample ({int(st[0])}..{int(st[-1])} ns, tolerance "
                f"{tolerance_ns / 1e6:.1f} ms)"
            )
        s0, s1 = int(st[i - 1]), int(st[i])
        f = (stamp_ns - s0) / (s1 - s0)
        tr = t[i - 1] + f * (t[i] - t[i - 1])
        rot = geometry.quat_slerp(q[i - 1], q[i], f)
        return geometry.se3_from_tq(tr, rot)


class TfBuffer:
    """Frames and transforms from /tf and /tf_static; see the module docstring."""

    def __init__(self, tolerance_ns: int = 100_000_000) -> None:
        self.tolerance_ns = int(tolerance_ns)
        self._edges: dict[str, _Edge] = {}  # child -> edge to its parent
        self.reparented = 0

    def _edge_for(self, parent: str, child: str, static: bool) -> _Edge:
        """The edge a transform ``parent -> child`` goes on: a new one when the child had none,
        had another parent (counted) or was static and this is dynamic."""
        if parent == child:
            raise TfError(f"TF transform from frame {parent!r} to itself")
        edge = self._edges.get(child)
        if edge is None or edge.parent != parent or (edge.static and not static):
            if edge is not None and edge.parent != parent:
                self.reparented += 1
            edge = _Edge(parent, static)
            self._edges[child] = edge
        return edge

    def add(self, parent: str, child: str, stamp_ns: int, T: F64, static: bool) -> None:
        """Add ``T_parent_child`` (4x4) at ``stamp_ns``."""
        edge = self._edge_for(parent.lstrip("/"), child.lstrip("/"), static)
        edge.add(int(stamp_ns), np.asarray(T, dtype=np.float64))

    def add_samples(self, parent: str, child: str, stamps_ns: list[int], mats: F64) -> None:
        """:meth:`add` of each dynamic sample of one edge, in order (``mats (N, 4, 4)``)."""
        self._edge_for(parent.lstrip("/"), child.lstrip("/"), False).extend(stamps_ns, mats)

    def add_transforms(self, transforms: list[tuple[int, str, str, F64]], static: bool) -> None:
        for stamp_ns, parent, child, T in transforms:
            self.add(parent, child, stamp_ns, T, static)

    def frames(self) -> list[str]:
        names = set(self._edges)
        names.update(e.parent for e in self._edges.values())
        return sorted(names)

    def edges(self) -> list[tuple[str, str, bool]]:
        """``(parent, child, static)`` for every edge, sorted."""
        return sorted((e.parent, c, e.static) for c, e in self._edges.items())

    def samples(self, parent: str, child: str) -> int:
        edge = self._edges.get(child)
        return len(edge.stamps) if edge is not None and edge.parent == parent else 0

    def edge_samples(self, parent: str, child: str) -> tuple[NDArray[np.int64], F64]:
        """Stamps (sorted) and ``T_parent_child`` ``(N, 4, 4)`` of a dynamic edge; empty arrays
        when it is static or absent."""
        edge = self._edges.get(child)
        if edge is None or edge.parent != parent or edge.static or not edge.stamps:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 4, 4))
        st, _, _ = edge._arrays()
        return st, np.asarray(edge.mats, dtype=np.float64)

    def time_range(self, parent: str, child: str) -> tuple[int, int] | None:
        """First and last stamp of a dynamic edge (None for static or absent)."""
        edge = self._edges.get(child)
        if edge is None or edge.parent != parent or edge.static or not edge.stamps:
            return None
        st, _, _ = edge._arrays()
        return int(st[0]), int(st[-1])

    def _chain(self, frame: str) -> list[str]:
        chain = [frame]
        seen = {frame}
        while (edge := self._edges.get(chain[-1])) is not None:
            if edge.parent in seen:
                raise TfError(f"TF tree has a loop through frame {edge.parent!r}")
            chain.append(edge.parent)
            seen.add(edge.parent)
        return chain

    def can_transform(self, target: str, source: str) -> bool:
        target, source = target.lstrip("/"), source.lstrip("/")
        known = set(self.frames())
        if target == source:
            return True
        if target not in known or source not in known:
            return False
        return bool(set(self._chain(target)) & set(self._chain(source)))

    def is_ancestor(self, ancestor: str, frame: str) -> bool:
        """True when ``frame`` hangs below ``ancestor`` in the tree (or is it)."""
        ancestor, frame = ancestor.lstrip("/"), frame.lstrip("/")
        return ancestor in self._chain(frame)

    def _path(self, target: str, source: str) -> tuple[list[str], list[str], str] | None:
        """Chains up from source and target to their lowest common ancestor (None: no path)."""
        up_s = self._chain(source)
        up_t = self._chain(target)
        in_t = set(up_t)
        common = next((f for f in up_s if f in in_t), None)
        return None if common is None else (up_s, up_t, common)

    def is_static_chain(self, target: str, source: str) -> bool:
        """True when a path joins the frames and every edge on it is static."""
        target, source = target.lstrip("/"), source.lstrip("/")
        if target == source:
            return True
        path = self._path(target, source)
        if path is None:
            return False
        up_s, up_t, common = path
        edges = up_s[: up_s.index(common)] + up_t[: up_t.index(common)]
        return all(self._edges[c].static for c in edges)

    def lookup(self, target: str, source: str, stamp_ns: int | None, tolerance_ns: int | None = None) -> F64:
        """``T_target_source`` (4x4) at ``stamp_ns`` (``None``: latest sample of each edge)."""
        target, source = target.lstrip("/"), source.lstrip("/")
        tol = self.tolerance_ns if tolerance_ns is None else int(tolerance_ns)
        if target == source:
            return np.eye(4)
        known = self.frames()
        for name in (target, source):
            if name not in known:
                raise TfError(f"TF frame {name!r} unknown; frames: {known}")
        path = self._path(target, source)
        if path is None:
            up_s, up_t = self._chain(source), self._chain(target)
            raise TfError(
                f"no TF path from {source!r} to {target!r} (roots {up_s[-1]!r} and "
                f"{up_t[-1]!r}); edges: {[f'{p}->{c}' for p, c, _ in self.edges()]}"
            )
        up_s, up_t, common = path
        # T_common_source and T_common_target by composing parent<-child edges upwards.
        return geometry.se3_compose(
            geometry.se3_inverse(self._up(up_t, common, stamp_ns, tol)),
            self._up(up_s, common, stamp_ns, tol),
        )

    def _up(self, chain: list[str], common: str, stamp_ns: int | None, tol: int) -> F64:
        m = np.eye(4)
        for child in chain:
            if child == common:
                break
            m = self._edges[child].at(stamp_ns, tol, child) @ m
        return m


def edge_backwards(prev: dict[tuple[str, str, str], int], topic: str,
                   tfs: list[tuple[int, str, str, Any]]) -> tuple[str, int, int] | None:
    """The first TF edge of a message whose stamp is older than that edge's previous one on the
    same topic (``"parent -> child"``, previous, now), updating ``prev``; None when in order.

    TF from several publishers (odometry at 50 Hz, a localizer at 8 Hz, a driver's mount)
    interleaves on one topic with stamps that jump back and forth; only an edge going back in time
    is a problem."""
    found = None
    for s, parent, child, _m in tfs:
        key = (topic, parent, child)
        p = prev.get(key)
        if p is not None and s < p and found is None:
            found = (f"{parent} -> {child}", p, s)
        prev[key] = s
    return found
