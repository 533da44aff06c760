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


class Refusals:
    """Bad inputs a service refused, counted by kind, each kind with its own rate-limited stderr line."""

    def __init__(self, name: str, limiter: LogLimiter | None = None):
        self.name = name
        self.limiter = limiter or LogLimiter()
        self.counts: dict[str, int] = {}

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def refuse(self, kind: str, where: str, problem: str, now_ns: int) -> str | None:
        """Count one refusal of ``kind`` of a sample on key ``where``; returns the line to print, or None while this kind is rate-limited."""
        self.counts[kind] = self.counts.get(kind, 0) + 1
        if len(problem) > 300:
            problem = problem[:300] + f"... ({len(problem)} characters)"  # a stranger's field can be 64 KiB
        return self.limiter.line("refused-" + kind, f"{self.name} rejected a sample on {where} ({kind}): {problem}", now_ns)

    def summary(self) -> str:
        return refusal_summary(self.name, self.counts)


def refusal_summary(name: str, counts: dict[str, int]) -> str:
    """A service's refusals at the end of a run, in the one line that tests and bench/fuzz_services.py read:
    "NAME: rejected N inputs (kind n, ...)"."""
    counts = {k: n for k, n in counts.items() if n}
    kinds = ", ".join(f"{k} {n}" for k, n in sorted(counts.items()))
    return f"{name}: rejected {sum(counts.values())} inputs" + (f" ({kinds})" if kinds else "")
