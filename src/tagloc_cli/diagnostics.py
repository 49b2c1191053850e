"""What a run met on the way: counts per kind, and each kind of warning said once.

Shared by the replay loop, the tag fusion and anything else that reads a log, so that every
count lands in one ``run.json`` field and every warning is said once.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class Counters:
    """Counts of what replay met, and each kind of warning said once."""

    counts: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    _warned: set[str] = field(default_factory=set)
    _counted_at: dict[str, int] = field(default_factory=dict)  # warn_counted's: index in warnings
    _counted_text: dict[str, str] = field(default_factory=dict)
    _streak_now: dict[str, int] = field(default_factory=dict)  # streak: the current run's start
    _streak_best: dict[str, tuple[int, int]] = field(default_factory=dict)

    def add(self, key: str, n: int = 1) -> None:
        self.counts[key] = self.counts.get(key, 0) + n

    def warn_once(self, key: str, message: str) -> None:
        self.add(key)
        if key not in self._warned:
            self._warned.add(key)
            self.warnings.append(message)

    def warn_counted(self, key: str, message: str) -> None:
        """As :meth:`warn_once`, the one warning saying how many so far: ``{n}`` in ``message``
        is replaced by the count (kept up to date in place, so the count is the run's at its end)."""
        self.add(key)
        if key not in self._warned:
            self._warned.add(key)
            self._counted_at[key] = len(self.warnings)
            self.warnings.append(message)
            self._counted_text[key] = message
        self.warnings[self._counted_at[key]] = self._counted_text[key].replace("{n}", str(self.counts[key]))

    def streak(self, key: str, stamp_ns: int, hit: bool) -> None:
        """Track the longest run of consecutive hits (its first and last stamp) of ``key``."""
        if not hit:
            self._streak_now.pop(key, None)
            return
        start = self._streak_now.setdefault(key, stamp_ns)
        best = self._streak_best.get(key)
        if best is None or stamp_ns - start > best[1] - best[0]:
            self._streak_best[key] = (start, stamp_ns)

    def longest_streak(self, key: str) -> tuple[int, int] | None:
        """(first, last) stamp of the longest run of hits of ``key``; None without any."""
        return self._streak_best.get(key)


# A laser blackout this long (first to last unweighted update) is worth its own words: nav2's
# filter runs on odometry alone meanwhile (about 0.4 m of travel at a walking pace).
LONG_BLACKOUT_NS = 1_000_000_000


def warn_unweighted_scans(counters: Counters, topic: str, log_start_ns: int) -> None:
    """One warning for the updates whose scan gave the laser model nothing to weigh (no return
    within range: a blackout, an open space beyond range_max), with the longest stretch when long."""
    n = counters.counts.get("scans_unweighted", 0)
    if n == 0:
        return
    msg = (f"{n} scans on {topic!r} had no return within range: the laser weighed nothing at "
           "those updates (the filter moved on odometry alone)")
    best = counters.longest_streak("scans_unweighted")
    if best is not None and best[1] - best[0] > LONG_BLACKOUT_NS:
        msg += (f"; the longest stretch {(best[1] - best[0]) / 1e9:.1f} s, from "
                f"{(best[0] - log_start_ns) / 1e9:.1f} s into the log")
    counters.warnings.append(msg)
