"""Rate-limited problem lines: what every service prints about bad input, once per kind per interval."""

from __future__ import annotations


class LogLimiter:
    """At most one line per kind per interval, saying how many were held back. Clock-free: time is an argument."""

    def __init__(self, interval_ns: int = 5_000_000_000):
        self.interval_ns = interval_ns
        self._last: dict[str, int] = {}
        self._held: dict[str, int] = {}

    def line(self, kind: str, message: str, now_ns: int) -> str | None:
        last = self._last.get(kind)
        if last is not None and now_ns - last < self.interval_ns:
            self._held[kind] = self._held.get(kind, 0) + 1
            return None
        self._last[kind] = now_ns
        held = self._held.pop(kind, 0)
        return message + (f" (and {held} more since the last report)" if held else "")
