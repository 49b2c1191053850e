"""What a :class:`~tagloc_cli.logs.reader.LogReader` met while reading: anomalies per topic, and
one warning line for each kind (the replay's run.json and inspect report them)."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class ReaderStats:
    """Counts per topic of the anomalies met while reading; ``warnings`` holds one line each."""

    messages: dict[str, int] = field(default_factory=dict)
    stamp_mismatch: dict[str, int] = field(default_factory=dict)
    backwards: dict[str, int] = field(default_factory=dict)
    late_dropped: dict[str, int] = field(default_factory=dict)
    zero_stamp: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    _warned: set[tuple[str, str]] = field(default_factory=set, repr=False)

    def count(self, kind: dict[str, int], topic: str) -> int:
        kind[topic] = kind.get(topic, 0) + 1
        return kind[topic]

    def warn_once(self, key: str, topic: str, text: str) -> None:
        if (key, topic) not in self._warned:
            self._warned.add((key, topic))
            self.warnings.append(text)
