"""Frames -> robot-pose fixes with covariance at the scan's stamp (steps 1-3 of the package doc).

:class:`FrameFixes` keeps the frames of a :class:`~tagloc_cli.fusion.source.DetectionSource` seen
since the last filter update and, at the update, makes one fix per frame it needs
(``tag_frames``): places the camera on the robot (the log's TF, base_link -> camera optical
frame), refines each sighting with the level-base prior and turns it into fix candidates by eq. 1
(:func:`tagloc_cli.tags.level.level_tag_fixes`), resolves ambiguous tags against the filter's
estimate, fuses the tags of the frame (information-weighted), inflates a single-tag frame's
covariance, floors it, and carries the fix from the frame's stamp to the scan's by odometry.

A recorded detections topic is read ahead (:meth:`FrameFixes.preload`): its frames' sightings,
refinement and eq. 1 are computed in batches (:mod:`tagloc_cli.tags.level_batch`), the same
fixes and counters as frame by frame.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli.diagnostics import Counters
from tagloc_cli.errors import LogError
from tagloc_cli.fusion.gaussian import floor_cov, mahalanobis2
from tagloc_cli.fusion.params import FusionParams
from tagloc_cli.fusion.source import DetectionSource
from tagloc_cli.geometry import wrap_scalar
from tagloc_cli.tags.level import TagObservation, level_tag_fixes

F64 = NDArray[np.float64]

#: Frames read ahead whose observations are computed in one batch (bounds the batch's arrays and
#: the observations kept: a chunk's, not a whole log's).
AHEAD_CHUNK = 2048
#: The most updates one forecast foresees (each uses one frame at most): a forecast the replay
#: departs from is made again from there, so its walk over the log's scans stays short.
FORECAST_UPDATES = 256


@dataclass
class _Frame:
    event: Any
    detected: list[TagObservation] | None = None  # once detected (tag_frames == "all")


class FrameFixes:
    """The frames since the last update, and the fixes they give at the update."""

    def __init__(self, params: FusionParams, tagmap: Any, camera: Any | None, tf: Any,
                 camera_frame: str | None, counters: Counters, source: DetectionSource) -> None:
        self.p = params
        self.camera = camera
        self.tf = tf
        self.camera_frame = camera_frame
        self.counters = counters
        self.source = source
        self.tag_poses = {tid: t.T_map_tag for tid, t in tagmap.tags.items()}
        self.frames: deque[_Frame] = deque(maxlen=64)
        # the replay's odometry history (``at(stamp_ns, max_gap_ns)``); typed loosely so that
        # fusion does not import the replay
        self.odom: Any = None
        self.base_frame = "base_link"
        self._T_base_cam: dict[str, np.ndarray] = {}
        # Frames read ahead (preload) and their observations, computed at first use
        self._ahead_events: list[Any] | None = None
        # fingerprint -> (stamp, T_base_cam, per tag (counter ops, observation), an image's pixels)
        self._ahead: dict[Any, tuple[int, np.ndarray, list[tuple[list[Any], TagObservation | None]], Any]] \
            | None = None
        self._ahead_pos = 0
        self._ahead_base = ""
        # the updates foreseen (fusion.ahead): only the frames they use are computed ahead
        self._forecast: Callable[[int, Any, int], np.ndarray] | None = None
        self._frame_ns = np.zeros(0, dtype=np.int64)
        self._built = np.zeros(0, dtype=bool)
        self._at_update: tuple[int, Any] | None = None  # this update's stamp and odometry pose
        # ``tag_detect_ahead`` (fusion.detect_ahead): a source's per-frame work to run on a worker
        # thread for the foreseen frames (set by fusion._preload_images); None: in the batch
        self.detect_ahead: Callable[[Any], Any] | None = None
        self._pipe: Any = None  # the running DetectAhead (its events; ``taken``: where the replay is)
        self._pipe_ix: list[int] = []  # its events' indices in the frames read ahead, but the first's
        self._pipe_keys: dict[Any, int] = {}  # fingerprint -> its event's position; {}: no worker
        self._pipe_chunk = 1

    def roles(self) -> set[str]:
        return {self.source.role}

    def bind(self, odom_history: Any, base_frame: str) -> None:
        self.odom = odom_history
        self.base_frame = base_frame

    # ------------------------------------------------------------------ events

    def on_event(self, ev: Any) -> None:
        if not self.source.is_frame(ev):
            return
        self.counters.add(self.source.frame_counter)
        frame = _Frame(ev)
        if self.p.tag_frames == "all":
            frame.detected = self._observe(ev)
        self.frames.append(frame)

    def _camera_T(self, ev: Any) -> np.ndarray | None:
        """The frame's ``T_base_cam``; None (warned, or an error after many) when TF has none."""
        T = self._find_camera_T(ev)
        if not isinstance(T, Exception):
            return T
        cam_frame = self.camera_frame or ev.frame_id
        if not self._T_base_cam and self.counters.counts.get("image_no_tf", 0) > 20:
            raise LogError(f"--mode fused: no TF from {self.base_frame!r} to the camera frame "
                           f"{cam_frame!r} ({T}); give --camera-frame") from None
        self.counters.warn_once("image_no_tf", f"no TF from {self.base_frame!r} to camera frame "
                                f"{cam_frame!r} for some images; skipped")
        return None

    def _find_camera_T(self, ev: Any) -> np.ndarray | Exception:
        """The frame's ``T_base_cam`` (kept when its chain is static), or TF's error, unsaid."""
        from tagloc_cli.logs.tf import TfError

        cam_frame = self.camera_frame or ev.frame_id
        if cam_frame in self._T_base_cam:
            return self._T_base_cam[cam_frame]
        try:
            T = self.tf.lookup(self.base_frame, cam_frame, int(ev.stamp_ns))
        except TfError as exc:
            return exc
        if self.tf.is_static_chain(self.base_frame, cam_frame):
            self._T_base_cam[cam_frame] = T
        return np.asarray(T)

    # ------------------------------------------------------------------ frames read ahead

    def preload(self, events: list[Any], forecast: Callable[[int, Any, int], np.ndarray] | None = None) -> None:
        """Every frame of the source, read ahead (a recorded detections topic: its frames do not
        depend on the filter), so that their observations are computed many at a time, a chunk
        of ``AHEAD_CHUNK`` frames at the first update that needs one of them.

        PERF: the level-base refinement and eq. 1 of a chunk's tags in one batch
        (:func:`tagloc_cli.tags.level_batch.observations`) instead of one tag at a time; the
        counters are the ones reading each frame at its update gives (replayed then, in order).
        For a :class:`~tagloc_cli.fusion.source_detections.RecordedSource`, and for an
        :class:`~tagloc_cli.fusion.source.ImageSource` when the updates can be foreseen
        (``fusion.fusion._preload_images``: each image a foreseen update uses is detected
        once, ahead of its update, and a batch's tags are refined together) (``frames_batch``).

        ``forecast`` (:func:`tagloc_cli.fusion.ahead.update_forecast`, ``tag_frames latest`` only):
        the updates foreseen after one, so that only the frames they use are computed, each batch
        from the update that asked for a frame not computed yet (the same observations: a frame's
        do not depend on its batch).
        """
        self._ahead_events = events
        self._ahead = {}
        self._ahead_pos = 0
        self._ahead_base = ""
        self._forecast = forecast if self.p.tag_frames == "latest" else None
        self._frame_ns = np.array([int(e.stamp_ns) for e in events], dtype=np.int64)
        self._built = np.zeros(len(events), dtype=bool)

    def _build_chunk(self) -> None:
        """The observations of the next ``AHEAD_CHUNK`` frames read ahead."""
        assert self._ahead_events is not None
        chunk = self._ahead_events[self._ahead_pos:self._ahead_pos + AHEAD_CHUNK]
        self._ahead_pos += len(chunk)
        self._build(chunk)

    def _build_foreseen(self, ev: Any) -> None:
        """The observations of ``ev`` and of the frames the updates foreseen from this one use."""
        from tagloc_cli.fusion.ahead import used_frames

        assert self._ahead_events is not None and self._forecast is not None and self._at_update
        self._stop_pipe()  # (its frames not handed over are foreseen again)
        stamp_ns, odom_pose = self._at_update
        ups = self._forecast(stamp_ns, odom_pose, FORECAST_UPDATES)
        ix = [i for i in used_frames(self._frame_ns, stamp_ns, ups, int(self.p.tag_max_age_s * 1e9))
              if not self._built[i]][:AHEAD_CHUNK]
        self._built[ix] = True
        chunk = [ev] + [self._ahead_events[i] for i in ix]
        if self.detect_ahead is None or len(chunk) == 1:
            self._build(chunk)
            return
        from tagloc_cli.fusion.detect_ahead import DetectAhead

        self._pipe = DetectAhead(self.detect_ahead, chunk)
        self._pipe_ix = ix
        self._pipe_keys = {_fingerprint(e): j for j, e in enumerate(chunk)}
        self._pipe_chunk = 1
        self._pull_pipe(_fingerprint(ev))

    def _pull_pipe(self, key: Any) -> bool:
        """Take the frames detected ahead up to the one of ``key`` and refine them, a chunk at a
        time (False: that frame is not among those still to come)."""
        from tagloc_cli.fusion.detect_ahead import MAX_CHUNK

        j = self._pipe_keys.get(key, -1)  # (-1 also with no worker: _stop_pipe empties the keys)
        pipe = self._pipe
        if j < 0 or j < pipe.taken:
            return False
        events = pipe.events
        try:
            while pipe.taken <= j:
                pos = pipe.taken
                n = min(self._pipe_chunk, len(events) - pos)
                self._build(events[pos:pos + n], pipe.take(n))
                self._pipe_chunk = min(2 * self._pipe_chunk, MAX_CHUNK)
        except BaseException:  # the worker's error or the batch's: no pipe left half taken
            self._stop_pipe()
            raise
        if pipe.taken == len(events):
            self._stop_pipe()
        return True

    def _stop_pipe(self) -> None:
        """Stop and join the worker; the frames it had not handed over are to be built again."""
        if self._pipe is None:
            return
        pipe, self._pipe = self._pipe, None
        pipe.close()
        # its event j is frame _pipe_ix[j - 1] (the first, the frame asked for, is not foreseen)
        self._built[self._pipe_ix[max(0, pipe.taken - 1):]] = False
        self._pipe_ix, self._pipe_keys = [], {}

    def close(self) -> None:
        """Release what the replay holds: the worker thread of ``tag_detect_ahead``, joined."""
        self._stop_pipe()

    def _build(self, chunk: list[Any], detected: list[Any] | None = None) -> None:
        """The observations of the frames ``chunk`` (read ahead), in one batch; ``detected``: what
        the worker of detect_ahead found in each frame of ``chunk`` (``frames_batch`` takes it)."""
        from tagloc_cli.logs.tf import TfError
        from tagloc_cli.tags.level_batch import LevelItem, observations

        assert self._ahead is not None
        mounts: dict[str, np.ndarray] = dict(self._T_base_cam)
        evs, Ts, kept = [], [], []
        for j, ev in enumerate(chunk):
            cam_frame = self.camera_frame or ev.frame_id
            T = mounts.get(cam_frame)
            if T is None:
                try:
                    T = np.asarray(self.tf.lookup(self.base_frame, cam_frame, int(ev.stamp_ns)))
                except TfError:
                    continue  # read at its update instead, where the TF rules say what to do
                if self.tf.is_static_chain(self.base_frame, cam_frame):
                    mounts[cam_frame] = T
            evs.append(ev)
            Ts.append(T)
            kept.append(j)
        if detected is None:
            frames = self.source.frames_batch(evs)  # type: ignore[attr-defined]
        else:
            frames = self.source.frames_batch(evs, [detected[j] for j in kept])  # type: ignore[attr-defined]
        items, where = [], []
        for f, (ev, T, frame) in enumerate(zip(evs, Ts, frames, strict=True)):
            for k, (_ops, s) in enumerate(frame):
                if s is not None:
                    items.append(LevelItem(s.est, s.det, self.camera, self.tag_poses[s.det.id], T,
                                           int(ev.stamp_ns)))
                    where.append((f, k))
        p = self.p
        obs = observations(items, p.tag_sigma_px, p.tag_level_sigma_rad, p.tag_ambiguity_chi2)
        done: list[list[tuple[list[Any], TagObservation | None]]] = [
            [(ops, None) for ops, _s in frame] for frame in frames]
        for (f, k), o in zip(where, obs, strict=True):
            done[f][k] = (done[f][k][0], o)
        for ev, T, d in zip(evs, Ts, done, strict=True):
            self._ahead[_fingerprint(ev)] = (int(ev.stamp_ns), T, d, getattr(ev, "data", None))

    def _observe_ahead(self, ev: Any) -> list[TagObservation] | None:
        """The frame's observations from the frames read ahead (None: not read ahead)."""
        if self._ahead_events is None or self._ahead is None:
            return None
        if self.odom is None:
            # not bound yet: a frame before the first update (``tag_frames all``) is read as at
            # its update, and the batches, made from the next frame on, are for the base frame
            # the replay binds (a miss either way would only cost time: read as at its update)
            events = self._ahead_events
            if self._ahead_pos < len(events) and events[self._ahead_pos].stamp_ns == ev.stamp_ns:
                self._ahead_pos += 1
            return None
        if self._ahead_base != self.base_frame:
            if self._ahead_base:  # the base frame changed under the frames computed: read them
                self._stop_pipe()
                self._ahead_events = self._ahead = None
                return None
            self._ahead_base = self.base_frame
        T_base_cam = self._find_camera_T(ev)
        if isinstance(T_base_cam, Exception):
            # read as at its update (None): there the frame is decoded before its TF is asked
            # for, so a frame both corrupt and without TF counts as corrupt, not as read
            return None
        self.source.n_frames += 1  # what source.read() counts
        stamp = int(ev.stamp_ns)
        key = _fingerprint(ev)
        events = self._ahead_events
        foresee = self._forecast is not None and self._at_update is not None
        if foresee and key not in self._ahead:
            self._ahead = {k: v for k, v in self._ahead.items() if v[0] >= stamp}
            if not self._pull_pipe(key):  # not among the frames detected ahead: foresee anew
                self._build_foreseen(ev)
        while not foresee and key not in self._ahead and self._ahead_pos < len(events) \
                and int(events[self._ahead_pos].stamp_ns) <= stamp:
            # frames are asked for in stamp order: the ones before this one are done with
            self._ahead = {k: v for k, v in self._ahead.items() if v[0] >= stamp}
            self._build_chunk()
        entry = self._ahead.pop(key, None)
        # (an image's key leaves out its pixels: compared here, not copied into every key)
        if entry is None or not np.array_equal(entry[1], T_base_cam) or \
                (entry[3] is not None and not np.array_equal(entry[3], ev.data)):
            return self._refine(ev, self.source._sightings(ev), T_base_cam)  # type: ignore[attr-defined]
        out: list[TagObservation] = []
        for ops, o in entry[2]:
            self.source.replay_ops(ops)  # type: ignore[attr-defined]
            if o is not None:
                if o.ambiguous:
                    self.counters.add("detections_ambiguous")
                out.append(o)
        return out

    def _observe(self, ev: Any) -> list[TagObservation]:
        """One frame's usable tag observations (fix candidates at the frame's stamp)."""
        ahead = self._observe_ahead(ev)
        if ahead is not None:
            return ahead
        sightings = self.source.read(ev)
        if sightings is None:
            return []
        T_base_cam = self._camera_T(ev)
        if T_base_cam is None:
            return []
        return self._refine(ev, sightings, T_base_cam)

    def _refine(self, ev: Any, sightings: Any, T_base_cam: np.ndarray) -> list[TagObservation]:
        # Tag by tag (the reference): a batch of one frame's few tags runs as many LM passes as
        # its slowest tag and costs as much as this loop; only a whole log's batch pays
        # (measured on corridor_low's images: 0.32 s either way, 0.02 s for all frames at once).
        out: list[TagObservation] = []
        p = self.p
        for s in sightings:
            det, est = s.det, s.est
            obs = level_tag_fixes(est, det, self.camera, self.tag_poses[det.id], T_base_cam,
                                  p.tag_sigma_px, p.tag_level_sigma_rad, p.tag_ambiguity_chi2,
                                  int(ev.stamp_ns))
            if obs.ambiguous:
                self.counters.add("detections_ambiguous")
            out.append(obs)
        return out

    # ------------------------------------------------------------------ per update

    def _frame_fix(self, observations: list[TagObservation], estimate: Any) -> tuple[Any, F64] | None:
        """One fix and its covariance from a frame's tags; ambiguous tags resolved or dropped.

        The covariance of a single-tag frame is inflated by ``tag_single_inflation`` (the
        paper's contribution 2) for every use: injection spread (unless
        ``tag_single_inflation_adaptive``: policy.UpdatePolicy.inject_scale), gate and weighting. For the
        weighting it is also a tempering: the fix is far narrower than nav2's particle cloud
        (yaw 0.03 rad against 0.2 rad with the default alphas), and a likelihood that narrow
        leaves few particles (measured on corridor_low, weight mode, 6 seeds: no inflation
        0.030 m / 0.0093 rad, inflated 0.027 m / 0.0081 rad).
        """
        from tagloc_cli.tags.fix import combine_fixes

        p = self.p
        chosen = []
        for obs in observations:
            if not obs.ambiguous:
                chosen.append(obs.candidates[0])
                continue
            if not p.tag_skip_ambiguous:
                chosen.append(obs.candidates[0])
                continue
            # For fusion the natural tie-break is the filter: take the solution that agrees
            # with the estimate when exactly one does.
            est = estimate()
            agree = [f for f in obs.candidates
                     if mahalanobis2(f.pose, est.pose, np.asarray(est.cluster_cov) + fix_cov(f, 1.0, p))
                     <= p.tag_gate_chi2]
            if len(agree) == 1:
                self.counters.add("detections_ambiguous_resolved")
                chosen.append(agree[0])
            else:
                self.counters.add("detections_ambiguous_dropped")
        if not chosen:
            return None
        fix = combine_fixes(chosen)
        return fix, fix_cov(fix, p.tag_single_inflation if is_single(fix) else 1.0, p)

    def frame_fix(self, ev: Any, estimate: Callable[[], Any]) -> tuple[Any, F64] | None:
        """One frame's fix at its own stamp and its covariance (None: no usable tag), ambiguous
        tags resolved against ``estimate``: the fix as the update would make it, without carrying
        it by odometry (for judging a run's poses by the tags it saw: evaluation.tag_check)."""
        observations = self._observe(ev)
        return self._frame_fix(observations, estimate) if observations else None

    def for_update(self, stamp_ns: int, odom_now: np.ndarray,
                   estimate: Callable[[], Any]) -> list[tuple[Any, F64, F64]]:
        """Fixes from the frames since the last update, carried to ``stamp_ns``."""
        self._at_update = (int(stamp_ns), odom_now)
        max_age_ns = int(self.p.tag_max_age_s * 1e9)
        frames = [f for f in self.frames if 0 <= stamp_ns - int(f.event.stamp_ns) <= max_age_ns]
        later = [f for f in self.frames if int(f.event.stamp_ns) > stamp_ns]
        self.counters.add("images_too_old", len(self.frames) - len(frames) - len(later))
        self.frames = deque(later, maxlen=64)
        if self.p.tag_frames == "latest" and frames:
            frames = frames[-1:]
        out = []
        for f in frames:
            observations = f.detected if f.detected is not None else self._observe(f.event)
            if not observations:
                continue
            res = self._frame_fix(observations, estimate)
            if res is None:
                continue
            fix, cov = res
            # The replay's odometry gap limit (the history's own), as for the scans.
            odom_then = self.odom.at(int(f.event.stamp_ns)) if self.odom is not None else None
            if odom_then is None:
                self.counters.add("fixes_no_odom")
                continue
            out.append((fix, carry(fix.pose, odom_then, odom_now), cov))
        return out


def is_single(fix: Any) -> bool:
    """A single-tag fix (one sighting: the inflation's case; two sightings of one id are two)."""
    return len(fix.tag_ids) == 1


def fix_cov(fix: Any, scale: float, p: FusionParams) -> F64:
    """The fix's propagated covariance times ``scale``, floored (a new array; ``scale`` 1.0 gives
    the bits of the unscaled one)."""
    return floor_cov(np.asarray(fix.cov, dtype=np.float64) * scale, p.tag_min_sigma_xy_m,
                     p.tag_min_sigma_yaw_rad)


def carry(pose: Any, odom_then: Any, odom_now: Any) -> F64:
    """``se2_compose(pose, se2_between(odom_then, odom_now))``: a fix carried by the odometry from
    its frame's stamp to the update's, on Python floats.

    PERF (every fix): the same operations in the same order as geometry's on (3,) arrays (numpy's
    cos and sin of the same doubles; ``wrap_scalar`` gives ``wrap_angle``'s bits), without six
    small arrays per call (tests compare both)."""
    from tagloc_cli.replay.odometry import pose_floats

    ax, ay, ayaw = pose_floats(odom_then)
    bx, by, byaw = pose_floats(odom_now)
    px, py, pyaw = pose_floats(pose)
    c, s = float(np.cos(ayaw)), float(np.sin(ayaw))
    ix, iy, iyaw = -c * ax - s * ay, s * ax - c * ay, wrap_scalar(-ayaw)  # se2_inverse(odom_then)
    c, s = float(np.cos(iyaw)), float(np.sin(iyaw))
    dx, dy, dyaw = ix + c * bx - s * by, iy + s * bx + c * by, wrap_scalar(iyaw + byaw)  # the motion
    c, s = float(np.cos(pyaw)), float(np.sin(pyaw))
    return np.array([px + c * dx - s * dy, py + s * dx + c * dy, wrap_scalar(pyaw + dyaw)])


def _fingerprint(ev: Any) -> tuple[Any, ...]:
    """What a frame's observations depend on: stamp, frame and every tag's content, or an
    image's header and size (two frames alike in all of it, and, for an image, in its pixels,
    which the lookup compares, have the same observations)."""
    if not hasattr(ev, "tags"):  # an image
        return (int(ev.stamp_ns), ev.frame_id, ev.encoding, ev.width, ev.height, ev.step,
                ev.is_bigendian, np.asarray(ev.data).nbytes)
    return (int(ev.stamp_ns), ev.frame_id, tuple(
        (t.id, t.ids, repr(t.size_m), repr(t.decision_margin), t.hamming,  # repr: NaN equal to NaN
         None if t.T_cam_tag is None else t.T_cam_tag.tobytes(),
         None if t.cov is None else t.cov.tobytes(),
         None if t.corners_px is None else t.corners_px.tobytes()) for t in ev.tags))
