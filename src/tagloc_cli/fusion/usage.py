"""What a fused run's tags did for it: the one warning line for a run that used (almost) none.

A fused replay whose tag map is of another place, of another family than the printed tags, or
empty runs to the end as AMCL alone, and its run folder still says "fused": the user learns it
only from ``run.json``'s ``fusion_stats``. :func:`laser_only_warning` reads those counts at the
end of the run and says, once, how many fixes were used and the likely reason.

The rule (where the issue was silent, chosen here): warn when fewer than one fix in ten was
accepted (none at all included: no fix, no detection, no frame), or when most detections were
of ids the tag map lacks. The sample logs' own fused runs accept 96-100 % of their fixes and meet
no unknown id; a partial tag map (a few tags unsurveyed) stays quiet until its unknown ids
outnumber the known ones.
"""

from __future__ import annotations

from typing import Any

#: Fewer accepted fixes than this share of all fixes: the run is in effect laser-only.
MIN_ACCEPTED_SHARE = 0.1
#: The unknown ids listed at most (the rest counted).
MAX_IDS_LISTED = 6


def laser_only_warning(stats: dict[str, Any], counts: dict[str, int], tags_path: str,
                       family: str, n_tags: int) -> str | None:
    """The warning line for a fused run's ``stats`` (``TagFusion.stats``) and run ``counts``,
    None when its tags were used. An empty tag map is said when loaded (:func:`empty_tagmap_warning`),
    not again here."""
    if n_tags == 0:
        return None
    n_fix, acc = int(stats.get("fixes", 0)), int(stats.get("fixes_accepted", 0))
    frames = int(stats.get("frames_detected", 0))
    dets = int(counts.get("detections", 0))
    unknown_ids = {int(k): int(v) for k, v in stats.get("unknown_tag_ids", {}).items()}
    unknown = sum(unknown_ids.values())
    few = n_fix == 0 or acc < MIN_ACCEPTED_SHARE * n_fix
    mostly_unknown = unknown * 2 > dets > 0
    foreign = int(counts.get("detections_other_family", 0))  # recorded detections name theirs
    mostly_foreign = foreign * 2 > dets
    if not few and not mostly_unknown and not mostly_foreign:
        return None
    topic = stats.get("tag_topic", "")
    why: list[str] = []
    hint = ""
    if frames == 0:
        why.append(f"no frame of {topic!r} reached an update")
    elif mostly_foreign:
        why.append(f"{foreign} of {dets} detections were of another family than the tag map's "
                   f"{family!r}")
        hint = "a tag map of the printed tags' family?"
    elif dets == 0:
        why.append(f"no {family} tag (the tag map's family) was detected in {frames} frames of "
                   f"{topic!r}")
        hint = "are the printed tags of another family?"
    if unknown:
        ids = sorted(unknown_ids, key=lambda i: (-unknown_ids[i], i))
        listed = ", ".join(str(i) for i in sorted(ids[:MAX_IDS_LISTED]))
        more = f", and {len(ids) - MAX_IDS_LISTED} more" if len(ids) > MAX_IDS_LISTED else ""
        why.append(f"{unknown} of {dets} detections were of {len(ids)} ids not in {tags_path} "
                   f"(ids {listed}{more})")
        if mostly_unknown:
            hint = "a tag map of another map?" if few else "a tag map of another map, or one missing tags?"
    if n_fix > acc and not mostly_unknown:
        why.append(f"{n_fix - acc} fixes disagreed with the filter and were rejected")
        hint = "check the tag map's poses, the camera's TF and calibration"
    head = f"fused run: {acc} of {n_fix} tag fixes accepted" + (" (laser-only in effect)" if few else "")
    return "; ".join([head, *why, *([hint] if hint else [])])


def empty_tagmap_warning(n_tags: int, tags_path: str) -> str | None:
    """The warning for a fused run given a tag map without tags (a plan-tags output of none)."""
    if n_tags:
        return None
    return (f"tag map {tags_path} has no tags: every detection is of an unknown id and the fused "
            "run is laser-only")
