"""Replay without a clock: which recorded messages go back out, under which encoding, and when."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable

from protocol import keys
from protocol.errors import ProtocolError
from protocol.messages import ENCODING

# --replace SERVICE leaves out what that service publishes, so a live instance can recompute it.
OUTPUTS: dict[str, tuple[str, ...]] = {
    "gateway": ("joints", "command"),
    "worker": ("distance",),
    "aggregator": ("closest",),
    "decider": ("override",),
    "sim": ("sim_truth", "obstacle_pose"),
}
# Liveliness changes are in a trace for the record (republishing them would fake live services);
# "viz" channels are derived by the recorder and are no Zenoh keys.
NEVER = frozenset({"alive", "viz"})


def parse_replace(text: str | Iterable[str] | None) -> frozenset[str]:
    """``"worker,decider"`` -> the key kinds to leave out; an unknown service name is a ValueError naming the known ones."""
    if not text:
        return frozenset()
    names = text.split(",") if isinstance(text, str) else [n for part in text for n in part.split(",")]
    kinds: set[str] = set()
    for name in (n.strip() for n in names):
        if not name:
            continue
        if name not in OUTPUTS:
            raise ValueError(f"unknown service {name!r} (known: {', '.join(OUTPUTS)})")
        kinds.update(OUTPUTS[name])
    return frozenset(kinds)


def channel_kind(topic: str, metadata: dict[str, str] | None = None) -> str:
    """The key kind of a recorded channel: the recorder's ``kind`` metadata, else parsed from the topic."""
    kind = (metadata or {}).get("kind")
    if kind:
        return kind
    try:
        return keys.parse(topic).kind
    except ProtocolError:
        return "unknown"


def channel_encoding(message_encoding: str, metadata: dict[str, str] | None = None) -> str:
    """The Zenoh encoding a channel's samples arrived with (recorded in its metadata), else its MCAP message encoding."""
    return (metadata or {}).get("zenoh_encoding") or message_encoding or ENCODING


class Selection:
    """Which topics go out: those matching any ``--only`` key expression (all when none), minus the replaced kinds.

    :param only: Zenoh key expressions, e.g. ``cellguard/two_arm/joints`` or ``cellguard/two_arm/robot/*/closest``; a topic is kept when it intersects one.
    :param drop_kinds: key kinds never republished (from ``parse_replace``).
    """

    def __init__(self, only: Iterable[str] = (), drop_kinds: Iterable[str] = ()):
        import zenoh

        self._only = [zenoh.KeyExpr(k) for k in only]
        self._KeyExpr = zenoh.KeyExpr
        self.drop_kinds = frozenset(drop_kinds) | NEVER
        self._cache: dict[tuple[str, str], bool] = {}

    def keep(self, topic: str, kind: str) -> bool:
        hit = self._cache.get((topic, kind))
        if hit is None:
            hit = kind not in self.drop_kinds
            if hit and self._only:
                try:
                    ke = self._KeyExpr(topic)
                except Exception:  # a recorded topic that is no key expression cannot be republished
                    hit = False
                else:
                    hit = any(o.intersects(ke) for o in self._only)
            self._cache[(topic, kind)] = hit
        return hit


@dataclass
class Pacer:
    """Maps log times to send times: the first message goes at once, the rest keep their log-time gaps scaled by 1/speed.

    ``speed == 0`` sends everything as fast as possible.
    """

    speed: float = 1.0
    _t0: int | None = field(default=None, repr=False)
    _w0: int = field(default=0, repr=False)

    def due_ns(self, log_ns: int, now_ns: int) -> int:
        if self.speed <= 0:
            return now_ns
        if self._t0 is None:
            self._t0, self._w0 = log_ns, now_ns
        return self._w0 + int(max(0, log_ns - self._t0) / self.speed)


@dataclass
class Tally:
    """What a replay did: messages sent, left out, and the recorded span covered."""

    sent: int = 0
    left_out: int = 0
    first_log_ns: int | None = None
    last_log_ns: int | None = None

    def add(self, log_ns: int, sent: bool) -> None:
        if sent:
            self.sent += 1
            if self.first_log_ns is None:
                self.first_log_ns = log_ns
            self.last_log_ns = log_ns
        else:
            self.left_out += 1

    @property
    def span_s(self) -> float:
        if self.first_log_ns is None:
            return 0.0
        return (self.last_log_ns - self.first_log_ns) / 1e9
