"""The tag path of a log's recorded detections, tag by tag against batched, in one process.

    python benchmarks/tag_path_speed.py LOG [--tags maps/corridor_tags.yaml] [--reps 3]

For every frame of the log's detections topic (what a fused replay reads ahead), prints the CPU
time (best of ``--reps``) of:

- decoding the topic: rosbags' deserializer against the fast byte parsers (``logs.fastdet``);
- the tag path: each frame's sightings (``RecordedSource``) and their level-base refinement and
  eq. 1 one tag at a time (``tags.level.level_tag_fixes``, the reference), against the batched
  path a replay uses (``RecordedSource.frames_batch`` and ``tags.level_batch.observations``);

and the largest difference between the two paths' fix poses (metres / radians).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def best_of(fn, reps: int) -> tuple[float, object]:
    """The best CPU time of ``reps`` calls of ``fn``, and the last call's result."""
    best, out = float("inf"), None
    for _ in range(reps):
        t0 = time.process_time()
        out = fn()
        best = min(best, time.process_time() - t0)
    return best, out


def main() -> None:
    import tagloc_cli.logs.reader as reader_mod
    from tagloc_cli.diagnostics import Counters
    from tagloc_cli.fusion.params import FusionParams
    from tagloc_cli.fusion.source_detections import RecordedSource
    from tagloc_cli.logs import open_log
    from tagloc_cli.tagmap import load_tagmap
    from tagloc_cli.tags.camera import log_camera
    from tagloc_cli.tags.level import level_tag_fixes
    from tagloc_cli.tags.level_batch import LevelItem, observations

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", type=Path)
    ap.add_argument("--tags", type=Path, default=Path("maps/corridor_tags.yaml"))
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()
    tagmap = load_tagmap(args.tags)
    p = FusionParams()
    with open_log(args.log) as r:
        tf = r.tf_buffer()
        camera = log_camera(r)
        t_fast, events = best_of(lambda: list(r.events(roles={"detections"})), args.reps)
        parser = reader_mod.detections_parser
        reader_mod.detections_parser = lambda *a: None  # type: ignore[assignment]
        try:
            t_slow, _ = best_of(lambda: list(r.events(roles={"detections"})), args.reps)
        finally:
            reader_mod.detections_parser = parser
        topic = r.roles["detections"]
    assert isinstance(events, list)
    T_bc = np.asarray(tf.lookup("base_link", events[0].frame_id, int(events[0].stamp_ns)))
    poses = {tid: t.T_map_tag for tid, t in tagmap.tags.items()}

    def one_by_one() -> list:
        src = RecordedSource(p, tagmap, camera, Counters(), topic)
        return [level_tag_fixes(s.est, s.det, src.camera, poses[s.det.id], T_bc, p.tag_sigma_px,
                                p.tag_level_sigma_rad, p.tag_ambiguity_chi2, int(ev.stamp_ns))
                for ev in events for s in src.read(ev) or []]

    def batched() -> list:
        src = RecordedSource(p, tagmap, camera, Counters(), topic)
        items = [LevelItem(s.est, s.det, src.camera, poses[s.det.id], T_bc, int(ev.stamp_ns))
                 for ev, frame in zip(events, src.frames_batch(events), strict=True)
                 for _ops, s in frame if s is not None]
        return observations(items, p.tag_sigma_px, p.tag_level_sigma_rad, p.tag_ambiguity_chi2)

    t_ref, ref = best_of(one_by_one, args.reps)
    t_bat, bat = best_of(batched, args.reps)
    assert isinstance(ref, list) and isinstance(bat, list)
    worst = max((float(np.abs(a.pose - b.pose).max()) for o, q in zip(ref, bat, strict=True)
                 for a, b in zip(o.candidates, q.candidates, strict=True)), default=0.0)
    n_tags = len(ref)
    print(f"# {args.log}: {len(events)} detection frames, {n_tags} tags refined (CPU s, best of {args.reps})")
    print(f"decode the topic   rosbags {t_slow:.4f}   fast parser {t_fast:.4f}   x{t_slow / t_fast:.1f}")
    print(f"tag path           tag by tag {t_ref:.4f}   batched {t_bat:.4f}   x{t_ref / t_bat:.1f}")
    print(f"largest fix difference between the two: {worst:.2e}")


if __name__ == "__main__":
    main()
