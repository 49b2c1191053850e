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

    def add(self, key: str, n: int = 1) -> None:
        self.counts[key] = self.counts.get(key, 0) + n

    def warn_once(self, key: str, message: str) -> None:
        self.add(key)
        if key not in self._warned:
            self._warned.add(key)
            self.warnings.append(message)
