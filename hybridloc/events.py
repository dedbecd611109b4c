"""What happened out of the ordinary at a frame: one small value type for every stage.

An :class:`Event` is a kind (:class:`EventKind`) with an optional count. Its text form
(``str(event)``: ``"underflow"``, ``"inject:12"``) is what ``metrics.json`` records, a stable
format for users' scripts; :meth:`Event.parse` reads it back.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import Enum


class EventKind(str, Enum):
    """The kinds of event (their values are the text of ``metrics.json``)."""

    UNDERFLOW = "underflow"              # every particle's likelihood is 0 in float64
    REINIT = "reinit"                    # re-initialized around the measurement after that
    INJECT = "inject"                    # augmented MCL injects ``count`` particles next frame
    PROGRESSIVE = "progressive"          # progressive correction took ``count`` stages
    PRIOR_PROPOSAL = "proposal:prior"    # the optimal proposal fell back to the prior (outlier)
    RECOVER = "recover"                  # recovery: re-initialized after gated-out measurements
    NO_MEASUREMENT = "no-measurement"    # predict only
    NO_MOTION = "no-motion"              # no motion input into a frame that has a predecessor
    BEFORE_FIRST = "before-first-measurement"   # took the segment's first estimate
    REANCHORED = "re-anchored"           # a smoother's frame had no prior and no motion factor
    PRIOR_GATED = "prior-gated"          # a raw measurement the filter's estimate ruled out
    PRIOR_CONSENSUS = "prior-consensus"  # ruled out by the filter, let in by the recent ones
    PRIOR_READMITTED = "prior-readmitted"  # ruled out, let in later with a consensus it agrees with


@dataclass(frozen=True)
class Event:
    """One event: its kind and, for ``inject`` and ``progressive``, a count."""

    kind: EventKind
    count: int | None = None

    def __str__(self) -> str:
        return self.kind.value if self.count is None else f"{self.kind.value}:{self.count}"

    @classmethod
    def parse(cls, text: str) -> "Event":
        """The event of a ``metrics.json`` text (``"inject:12"`` -> ``Event(INJECT, 12)``)."""
        try:
            return cls(EventKind(text))
        except ValueError:
            kind, _, count = text.rpartition(":")
            return cls(EventKind(kind), int(count))


def has(events: list[Event], *kinds: EventKind) -> bool:
    """Whether any of ``events`` is of one of ``kinds``."""
    return any(e.kind in kinds for e in events)


def as_text(events: list[Event]) -> list[str]:
    """The text form of each event (what ``metrics.json`` records)."""
    return [str(e) for e in events]
