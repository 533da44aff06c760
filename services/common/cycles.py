"""Cycle numbers from the wire that no gateway can have counted yet: refused, so one bad sample cannot lock out the real ones."""

from __future__ import annotations


class AheadGuard:
    """Per stream (a robot), the newest cycle accepted and when; a cycle further ahead than the gateway can have
    counted since then is refused.

    Without it one sample with cycle 2**62 would become a service's newest, and every real cycle after it
    "old" for good. The bound is generous (SLACK cycles plus RATE_FACTOR times the cell rate over the time
    since the newest was accepted), so a gateway polling faster than the cell rate, a replay at any speed and
    a link that comes back after minutes all pass. Time is an argument (ns, any monotonic clock).
    """

    SLACK = 64
    RATE_FACTOR = 8

    def __init__(self, rate_hz: float):
        self.rate_hz = float(rate_hz)
        self._newest: dict[str, tuple[int, int]] = {}  # stream -> (cycle, now_ns when it was accepted)

    def check(self, cycles: dict[str, int], now_ns: int) -> str | None:
        """Why one of ``cycles`` (stream -> cycle) is refused, or None; only when none is, each becomes its stream's newest."""
        for stream, cycle in cycles.items():
            seen = self._newest.get(stream)
            if seen is None or cycle <= seen[0]:
                continue
            newest, at = seen
            allowed = newest + self.SLACK + int(self.RATE_FACTOR * self.rate_hz * max(now_ns - at, 0) / 1e9)
            if cycle > allowed:
                return f"cycle {cycle} of {stream} is ahead of any the gateway can have counted (newest {newest}, at most {allowed} by now)"
        for stream, cycle in cycles.items():
            seen = self._newest.get(stream)
            if seen is None or cycle > seen[0]:
                self._newest[stream] = (cycle, now_ns)
        return None

    def newest(self, stream: str) -> int | None:
        seen = self._newest.get(stream)
        return None if seen is None else seen[0]
