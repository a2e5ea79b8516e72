"""What the fuzzing scripts share: the time-limit exception and the per-kind tally."""

from __future__ import annotations

from dataclasses import dataclass, field


class Hang(Exception):
    """Raised by the alarm when one input runs past its time limit."""


@dataclass
class Tally:
    """Outcomes for one kind of input."""

    tried: int = 0
    ok: int = 0
    refused: int = 0
    failures: list[str] = field(default_factory=list)
    peak: int = 0  # largest tracemalloc peak of one input, bytes
    slowest: float = 0.0  # seconds
