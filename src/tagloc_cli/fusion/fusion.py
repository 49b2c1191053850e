""":class:`TagFusion`, the one object the replay loop drives: the fusion pieces composed.

Built by :meth:`TagFusion.from_config` from the replay's configuration and log; the loop hands it
every event of :meth:`TagFusion.roles` (:meth:`on_event`), binds the odometry history
(:meth:`bind`), calls :meth:`before_laser` at each filter update (before the laser's
correction) and reads :meth:`segment` and :meth:`stats` for the outputs. The work is done by the
source of sightings (:mod:`.source`), the fixes (:mod:`.fixes`) and the update policy
(:mod:`.policy`, with :mod:`.lost`); the package doc describes the whole.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli.diagnostics import Counters
from tagloc_cli.errors import ParamError
from tagloc_cli.fusion.fixes import FrameFixes
from tagloc_cli.fusion.params import FusionParams
from tagloc_cli.fusion.policy import LazyEstimate, UpdatePolicy
from tagloc_cli.fusion.source import DetectionSource, ImageSource, image_camera

if TYPE_CHECKING:
    from tagloc_cli.mcl.amcl import UpdateGate

F64 = NDArray[np.float64]


class TagFusion:
    """Turns image events into tag fixes and applies them to the filter at each update."""

    def __init__(self, params: FusionParams, tagmap: Any, camera: Any | None, tf: Any,
                 camera_frame: str | None, counters: Counters, image_topic: str,
                 global_start: bool = False, source: DetectionSource | None = None,
                 tags_path: str = "the tag map") -> None:
        self.p = params
        self.counters = counters
        self.source = source or ImageSource(params, tagmap, camera, counters, image_topic)
        self.fixes = FrameFixes(params, tagmap, camera, tf, camera_frame, counters, self.source)
        self.policy = UpdatePolicy(params, counters, global_start)
        # for the run's laser-only warning: the tag map's file and how many tags it has
        self.tags_path = tags_path
        self.tag_count = len(tagmap.tags)

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_config(cls, config: Any, reader: Any, tf: Any, occ_map: Any, counters: Counters,
                    gate: UpdateGate | None = None) -> TagFusion:
        """``gate``: the filter's update gate, to foresee which recorded frames its updates use."""
        from tagloc_cli.tagmap import frame_id_warning, load_tagmap, outside_map_warning

        params = FusionParams.from_mapping(config.fusion)
        if config.tags_path is None:
            raise ParamError("--mode fused needs --tags TAGMAP.yaml")
        tagmap = load_tagmap(config.tags_path)
        # Used as map poses whatever frame it names (no transform between frames): said once.
        note = frame_id_warning(tagmap, str(config.tags_path))
        if note is not None:
            counters.warn_once("tag_map_frame", note)
        outside = outside_map_warning(tagmap, str(config.tags_path), occ_map.world_extent(),
                                      repr(str(config.map_path)))
        if outside is not None:
            counters.warn_once("tag_map_outside", outside)
        from tagloc_cli.fusion.usage import empty_tagmap_warning

        empty = empty_tagmap_warning(len(tagmap.tags), str(config.tags_path))
        if empty is not None:
            counters.warn_once("tag_map_empty", empty)
        log = str(config.log_path)
        initial = getattr(config, "initial", None)
        global_start = getattr(initial, "kind", "") == "global"
        recorded = choose_tag_source(params.tag_source, reader, log, counters) == "detections"
        if recorded:
            from tagloc_cli.fusion.source_detections import RecordedSource, detections_camera

            camera = detections_camera(config, reader, tf, log)
        else:
            camera = image_camera(config, reader, tf, log)
        degradation = getattr(config, "degradation", None)
        det_rng = None
        if degradation is not None and degradation.active:
            from tagloc_cli.fusion.degrade import degrade_inputs

            # the wrong map, intrinsics and mount are built into the source and the fixes alike
            tagmap, camera, tf, det_rng = degrade_inputs(degradation, int(config.seed), tagmap,
                                                         camera, tf, counters)
        source: DetectionSource
        if recorded:
            source = RecordedSource(params, tagmap, camera, counters, reader.roles["detections"])
            camera, topic = source.camera, ""
        else:
            topic = reader.roles["image"]
            source = ImageSource(params, tagmap, camera, counters, topic)
        if det_rng is not None:
            from tagloc_cli.fusion.degrade import DegradedSource

            assert degradation is not None

            source = DegradedSource(source, degradation, tagmap, camera, params, counters, det_rng)
        fusion = cls(params, tagmap, camera, tf, config.camera_frame, counters, topic,
                     global_start=global_start, source=source, tags_path=str(config.tags_path))
        if recorded and det_rng is None:
            ahead = read_ahead(reader)
            if ahead is not None:
                fusion.fixes.preload(ahead, _update_forecast(reader, gate, params, config))
        elif det_rng is None:
            _preload_images(fusion, config, reader, tf, params, gate, log)
        return fusion

    def roles(self) -> set[str]:
        return self.fixes.roles()

    def close(self) -> None:
        """Stop and join the thread of ``tag_detect_ahead`` (the replay calls it on every exit)."""
        self.fixes.close()

    def bind(self, odom_history: Any, base_frame: str) -> None:
        self.fixes.bind(odom_history, base_frame)

    # ------------------------------------------------------------------ events

    def on_event(self, ev: Any) -> None:
        self.fixes.on_event(ev)

    # ------------------------------------------------------------------ per update

    def before_laser(self, amcl: Any, stamp_ns: int, odom_now: np.ndarray) -> list[int]:
        """Apply the fixes of this update; returns the tag ids used."""
        self.policy.lost.start(stamp_ns)
        if not self.fixes.frames:
            return []
        estimate = LazyEstimate(amcl)
        fixes = self.fixes.for_update(stamp_ns, odom_now, estimate)
        if not fixes:
            return []
        return self.policy.apply(amcl, stamp_ns, odom_now, fixes, estimate)

    def inject(self, amcl: Any, pose: F64, cov: F64) -> None:
        """:meth:`UpdatePolicy.inject <tagloc_cli.fusion.policy.UpdatePolicy.inject>`."""
        self.policy.inject(amcl, pose, cov)

    def reinit(self, amcl: Any, pose: F64, cov: F64) -> None:
        """:meth:`UpdatePolicy.reinit <tagloc_cli.fusion.policy.UpdatePolicy.reinit>`."""
        self.policy.reinit(amcl, pose, cov)

    def gate_scale(self) -> float:
        """:meth:`UpdatePolicy.gate_scale <tagloc_cli.fusion.policy.UpdatePolicy.gate_scale>`."""
        return self.policy.gate_scale()

    def decide(self, amcl: Any, stamp_ns: int, tag_ids: frozenset[int], pose: F64, cov: F64,
               odom_now: F64, est: Any | None = None) -> str:
        """:meth:`UpdatePolicy.decide <tagloc_cli.fusion.policy.UpdatePolicy.decide>`."""
        return self.policy.decide(amcl, stamp_ns, tag_ids, pose, cov, odom_now, est)

    # ------------------------------------------------------------------ outputs

    def segment(self, stamp_ns: int) -> str:
        return self.policy.segment(stamp_ns)

    def finish(self) -> dict[str, Any]:
        """:meth:`stats` at the end of the run, after saying once (the run's warnings) when the
        tags were in effect unused (:func:`tagloc_cli.fusion.usage.laser_only_warning`)."""
        from tagloc_cli.fusion.usage import laser_only_warning

        stats = self.stats()
        note = laser_only_warning(stats, self.counters.counts, self.tags_path, self.source.family,
                                  self.tag_count)
        if note is not None:
            self.counters.warn_once("fusion_laser_only", note)
        return stats

    def stats(self) -> dict[str, Any]:
        return {
            "params": self.p.to_dict(self.source.family),
            "tag_source": "detections" if self.source.role == "detections" else "images",
            "tag_topic": self.source.topic,
            "frames_detected": self.source.n_frames,
            "unknown_tag_ids": {str(k): v for k, v in sorted(self.source.unknown_ids.items())},
            "fixes": len(self.policy.fixes_log),
            "fixes_accepted": sum(1 for f in self.policy.fixes_log if f["accepted"]),
            "lost": self.policy.n_lost,
            "fix_log": self.policy.fixes_log,
            **({"degradation": self.source.d.to_dict()} if hasattr(self.source, "d") else {}),
        }


#: The most detection frames read ahead (about 1 KB each kept); a longer topic is read frame by
#: frame at the updates, as from images.
READ_AHEAD_MAX = 100_000


def read_ahead(reader: Any, role: str = "detections") -> list[Any] | None:
    """The log's detections (or ``role``'s) frames, read before the replay
    (``FrameFixes.preload``); None when there are more than :data:`READ_AHEAD_MAX`.

    A ROS1 bag's detections were kept by the TF pass (no second read); the reader's stats are
    left as they were, so that the replay's own pass reports what it meets as without this one."""
    import copy

    stats = copy.deepcopy(reader.stats)
    out: list[Any] = []
    try:
        for ev in reader.events(roles={role}):
            out.append(ev)
            if len(out) > READ_AHEAD_MAX:
                return None
        return out
    finally:
        reader.stats = stats


def _update_forecast(reader: Any, gate: UpdateGate | None, params: FusionParams, config: Any) -> Any:
    """The updates foreseen from the log (:func:`tagloc_cli.fusion.ahead.update_forecast`) for
    ``tag_frames latest``; None without a gate, with ``all`` (every frame is used) or when they
    cannot be foreseen."""
    if gate is None or params.tag_frames != "latest":
        return None
    from tagloc_cli.fusion.ahead import update_forecast

    return update_forecast(reader, gate, int(config.odom_max_gap_s * 1e9))


def _preload_images(fusion: TagFusion, config: Any, reader: Any, tf: Any, params: FusionParams,
                    gate: UpdateGate | None, log: str) -> None:
    """The images read ahead, so that the frames the updates will use are detected and refined
    many at a time (``FrameFixes.preload``).

    PERF: the level-base refinement of every foreseen frame's tags in one batch
    (:mod:`tagloc_cli.tags.level_batch`), not tag by tag at each update: on corridor_low's
    images 0.79 s of a 3.2 s replay was that refinement. Each image is detected exactly when
    the per-frame path would detect it (a frame the updates use), only earlier, so
    ``tag_frames latest`` reads ahead only when the updates can be foreseen (a ROS1 bag:
    :func:`tagloc_cli.fusion.ahead.update_forecast`), and ``all`` then too. Only when the TF
    pass kept the images (a ROS1 bag within ``tf_pass.KEEP_BUDGET_BYTES``: the frames read
    ahead are views of the kept messages, and nothing is read twice) and the camera is on a
    static TF chain (a frame the TF cannot place is counted as at its update).
    """
    from tagloc_cli.fusion.source import camera_and_base_frames

    if reader.kept_raw(reader.roles["image"]) is None:
        return

    cam_frame, base = camera_and_base_frames(config, reader, "image", "images", log)
    if not tf.is_static_chain(base, cam_frame):
        return
    forecast = _update_forecast(reader, gate, params, config)
    if forecast is None and params.tag_frames == "latest":
        return
    ahead = read_ahead(reader, "image")
    if ahead is not None:
        fusion.fixes.preload(ahead, forecast)
        from tagloc_cli.fusion.detect_ahead import wanted

        if forecast is not None and wanted(params.tag_detect_ahead) \
                and isinstance(fusion.source, ImageSource):
            # the foreseen frames detected on a worker thread (fusion.detect_ahead)
            fusion.fixes.detect_ahead = fusion.source.detect_frame


def choose_tag_source(wanted: str, reader: Any, log: str, counters: Counters | None = None) -> str:
    """``images`` or ``detections`` for ``tag_source`` (``auto``: images when the log has both).

    ``auto`` says which it used (a note in ``counters``) when the log has detections; a source
    asked for and absent is refused here, naming what the log has.
    """
    from tagloc_cli.errors import LogError

    has_images, has_dets = "image" in reader.roles, "detections" in reader.roles
    if wanted == "auto":
        choice = "detections" if has_dets and not has_images else "images"
        if has_dets and counters is not None:
            topic = reader.roles["image" if choice == "images" else "detections"]
            why = "the log has both; images preferred" if has_images else "the log has no images"
            counters.warn_once("tag_source", f"tag source: {choice} on {topic!r} (auto: {why}; "
                               "--tag-source chooses)")
        return choice
    if wanted == "detections" and not has_dets:
        from tagloc_cli.fusion.source_detections import detections_topic

        detections_topic(reader, log)  # raises, naming the supported types
    if wanted == "images" and not has_images and has_dets:
        raise LogError(f"--tag-source images: log {log!r} has no image topic, but detections on "
                       f"{reader.roles['detections']!r}; use --tag-source detections")
    return wanted
