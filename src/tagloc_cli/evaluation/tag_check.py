"""The tags a run's camera saw, against the run's poses (``evaluate --tags``): the one signal that
tells apart two places the laser cannot (a symmetric building), for any run, laser-only too.

Each image of the log is read as a fused replay would read it (fusion's detector, the camera's
TF mount, the tag map, eq. 1, the level-base prior; :meth:`tagloc_cli.fusion.fixes.FrameFixes.
frame_fix`, fusion's default parameters), at its own stamp. The run's pose is interpolated there
(not across gaps over 2 s). A fix *disagrees* when its Mahalanobis distance to the run's pose,
with the run's covariance plus the fix's, is beyond fusion's gate (``tag_gate_chi2``, 3 dof 99.9 %)
and it is more than 0.3 m or 0.15 rad away (a cloud far tighter than the tag map's accuracy must
not make every fix disagree). What the tags last said holds until they say something again: a
run the tags contradicted stays suspect until a fix agrees. And backwards: the time between the
last agreeing fix and a disagreeing one is suspect too, since the run went wrong somewhere in it
and nothing in between confirmed it (a kidnap in a symmetric building is invisible to the laser
until the camera sees a tag again; the suspect segment then spans the whole unconfirmed stretch,
not only the time after the first contradiction).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli import geometry
from tagloc_cli.diagnostics import Counters
from tagloc_cli.errors import EvaluationError, TaglocError
from tagloc_cli.evaluation.scan_source import run_log, run_topics
from tagloc_cli.trajectory.interpolation import bracket_stamps

if TYPE_CHECKING:
    from tagloc_cli.logs import LogReader

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

#: The roles run.json's ``topics`` may choose that the tag check needs.
TAG_ROLES = ("image", "camera_info", "odom", "tf", "tf_static")
MIN_OFF_M = 0.3
MIN_OFF_RAD = 0.15
MAX_POSE_GAP_NS = 2_000_000_000


@dataclass(frozen=True)
class TagCheck:
    stamps_ns: I64  # one per frame that gave a fix
    offset_m: F64
    offset_yaw_rad: F64
    disagree: NDArray[np.bool_]
    tags_path: str
    warnings: list[str] = field(default_factory=list)  # the tag map's frame_id, if not the map's

    def held(self, stamps_ns: I64) -> NDArray[np.bool_]:
        """Per update: suspect by the tags, i.e. the last fix at or before it disagreed, or the
        next fix after it does (the stretch since the last agreeing fix was never confirmed;
        before the first fix, a disagreeing first fix counts back to the start)."""
        st = np.asarray(stamps_ns, dtype=np.int64)
        n = self.stamps_ns.size
        if n == 0:
            return np.zeros(st.size, dtype=bool)
        k = np.searchsorted(self.stamps_ns, st, side="right") - 1
        before = np.where(k >= 0, self.disagree[np.maximum(k, 0)], False)
        after = np.where(k + 1 < n, self.disagree[np.minimum(k + 1, n - 1)], False)
        kk = np.maximum(k, 0)
        confirmed_now = (k >= 0) & (self.stamps_ns[kk] == st) & ~self.disagree[kk]
        return before | (after & ~confirmed_now)

    def counts(self) -> dict[str, int]:
        return {"fixes": int(self.stamps_ns.size), "disagree": int(self.disagree.sum())}


def _const(value: Any) -> Any:
    def get() -> Any:
        return value
    return get


def check_tags(log_path: str | Path, tags_path: str | Path, stamps_ns: I64, poses: F64, cov: F64, *,
               topics: dict[str, Any] | None = None, base_frame: str = "base_link",
               reader: LogReader | None = None) -> TagCheck:
    """The log's tag fixes against the run (``cov``: (K, 4) cov_xx, cov_xy, cov_yy, cov_yawyaw;
    ``reader``: the log already open with :func:`~.scan_source.run_topics` for (at least)
    :data:`TAG_ROLES`)."""
    from tagloc_cli.fusion import FusionParams
    from tagloc_cli.fusion.fixes import FrameFixes
    from tagloc_cli.fusion.gaussian import mahalanobis2
    from tagloc_cli.fusion.source import ImageSource, image_camera
    from tagloc_cli.tagmap import frame_id_warning, load_tagmap

    st = np.asarray(stamps_ns, dtype=np.int64)
    tagmap = load_tagmap(tags_path)
    # the fixes take its poses as the run's map poses, whatever frame it names: said, not refused
    note = frame_id_warning(tagmap, str(tags_path))
    fp = FusionParams.from_mapping({})
    counters = Counters()
    out_t: list[int] = []
    off_m: list[float] = []
    off_a: list[float] = []
    dis: list[bool] = []
    with run_log(log_path, reader, run_topics(topics, TAG_ROLES)) as reader:
        if "image" not in reader.roles:
            raise EvaluationError(f"--tags: log {str(log_path)!r} has no image topic to see tags in")
        tf = reader.tf_buffer()
        cfg = SimpleNamespace(camera_info_path=None, camera_frame=None, base_frame=base_frame)
        try:
            camera = image_camera(cfg, reader, tf, str(log_path))
        except TaglocError as exc:
            raise EvaluationError(str(exc).replace("--mode fused", "--tags")) from None
        source = ImageSource(fp, tagmap, camera, counters, reader.roles["image"])
        fixes = FrameFixes(fp, tagmap, camera, tf, None, counters, source)
        fixes.bind(None, base_frame)
        for ev in reader.events(roles={"image"}, start_ns=int(st[0]), end_ns=int(st[-1]) + 1):
            if not source.is_frame(ev):
                continue
            t = int(ev.stamp_ns)
            b = bracket_stamps(st, [t], MAX_POSE_GAP_NS)  # the one interpolation rule
            if not b.valid[0]:
                continue
            i0 = int(b.lo[0])
            i1 = i0 if b.exact[0] else int(b.hi[0])
            pose = geometry.se2_interpolate(poses[i0], poses[i1], float(b.frac[0]))
            c = cov[i0]
            run_cov = np.array([[c[0], c[1], 0.0], [c[1], c[2], 0.0], [0.0, 0.0, c[3]]])
            run_cov = np.where(np.isfinite(run_cov), run_cov, 0.0)
            est = SimpleNamespace(pose=pose, cluster_cov=run_cov)
            res = fixes.frame_fix(ev, _const(est))
            if res is None:
                continue
            fix, fcov = res
            d = np.asarray(fix.pose, dtype=np.float64) - pose
            dm, da = float(np.hypot(d[0], d[1])), float(abs(geometry.wrap_angle(d[2])))
            d2 = float(mahalanobis2(np.asarray(fix.pose), pose, run_cov + fcov))
            out_t.append(t)
            off_m.append(dm)
            off_a.append(da)
            dis.append(d2 > fp.tag_gate_chi2 and (dm > MIN_OFF_M or da > MIN_OFF_RAD))
    return TagCheck(np.array(out_t, dtype=np.int64), np.array(off_m), np.array(off_a),
                    np.array(dis, dtype=bool), str(tags_path), [] if note is None else [note])
