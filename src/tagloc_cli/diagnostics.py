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
    _counted: dict[str, tuple[int, str]] = field(default_factory=dict)  # warn_counted's: index, text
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
            self._counted[key] = (len(self.warnings), message)
            self.warnings.append(message)
        at, text = self._counted[key]
        self.warnings[at] = text.replace("{n}", str(self.counts[key]))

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

