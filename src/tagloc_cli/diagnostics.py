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
