"""The shell around a service's pure step: session, subscriptions, publishers, liveliness, stop signal, clock, logging, teardown."""

from __future__ import annotations

import time

from services.common.loglimit import LogLimiter, Refusals
from services.common.zenoh_io import (Inbox, Outbox, instance_id, liveliness_token, open_session, shutdown_watchdog, stop_flag,
                                      undeclare, warn)


class Service:
    """One process's Zenoh side: what it listens to and publishes, declared around its step, and the bounded way out.

    :param name: the service as it names itself (liveliness key, teardown line).
    :param args: the parsed command line; its Zenoh options open the session when none is given.
    :param session: a session already open (one that fetched the cell); the service closes it.
    :param refusals: the name in refusal lines and the closing "NAME: rejected N inputs" line (default ``name``).
    """

    def __init__(self, name: str, args=None, session=None, refusals: str | None = None):
        self.name = name
        self.session = session if session is not None else open_session(args)
        self.stop = stop_flag()
        # Stamps cross processes (wall clock); they advance with the monotonic clock, so a wall-clock step never makes time jump.
        self.wall0, self.mono0 = time.time_ns(), time.monotonic_ns()
        self.inbox = Inbox(self.session)
        self.out = Outbox(self.session)
        self.limiter = LogLimiter()
        self.refusals = Refusals(refusals or name, self.limiter)
        self._handlers: dict = {}
        self._held: list = []  # tokens and Zenoh entities of the shell's own, undeclared at close, newest first

    def clock(self) -> int:
        """Wall-clock ns, advancing with the monotonic clock from the moment the service started."""
        return self.wall0 + time.monotonic_ns() - self.mono0

    def alive(self, cell: str, instance: str | None = None, service: str | None = None):
        """Declare the liveliness token ``alive/<service>/<instance>`` of ``cell`` (default: this service on this host)."""
        from protocol import keys

        return self.hold(liveliness_token(self.session, keys.alive(cell, service or self.name, instance or instance_id())))

    def subscribe(self, key: str, handler, stamp: bool = False) -> None:
        """Queue samples of ``key`` for the loop, which calls ``handler(sample)`` (``handler(sample, arrival_ns)`` with ``stamp``)."""
        tag = len(self._handlers)
        self._handlers[tag] = handler
        self.inbox.subscribe(key, tag, stamp=stamp)

    def hold(self, entity):
        """Keep a Zenoh entity (a token, a publisher, a callback or channel subscriber) until ``close``; returns it."""
        self._held.append(entity)
        return entity

    def take(self, wait_s: float, batch: int | None = None) -> int:
        """Wait up to ``wait_s`` for a sample, then hand it and every one queued behind it (at most ``batch``) to their handlers."""
        item = self.inbox.get(wait_s)
        n = 0
        while item is not None:
            self._handlers[item[0]](*item[1:])
            n += 1
            if batch is not None and n >= batch:
                break
            item = self.inbox.get_nowait()
        return n

    def warn(self, line: str) -> None:
        warn(line)

    def log(self, kind: str, line: str, now_ns: int | None = None) -> None:
        """``line`` on stderr, at most once per ``kind`` per interval (saying how many were held back)."""
        msg = self.limiter.line(kind, line, time.monotonic_ns() if now_ns is None else now_ns)
        if msg:
            warn(msg)

    def refuse(self, kind: str, where: str, problem: str, now_ns: int | None = None) -> None:
        """Count a refused sample on key ``where`` and say why, rate-limited per kind."""
        line = self.refusals.refuse(kind, where, problem, time.monotonic_ns() if now_ns is None else now_ns)
        if line:
            warn(line)

    def ready(self, line: str) -> None:
        """The line on stdout that the launcher and the tests wait for."""
        print(line, flush=True)

    def run(self, turn, finish=None) -> None:
        """Call ``turn()`` until a stop signal, then ``finish()`` (closing lines, said before the teardown that may end the process),
        then ``close()``."""
        try:
            while not self.stop.is_set():
                turn()
        finally:
            try:
                if finish is not None:
                    finish()
            finally:
                self.close()

    def undeclare(self) -> None:
        """Undeclare subscriptions, tokens and publishers, leaving the session open."""
        self.inbox.close()
        undeclare(*reversed(self._held))
        self._held.clear()
        self.out.close()

    def close(self) -> None:
        """Undeclare everything and close the session, within the shutdown bound."""
        with shutdown_watchdog(self.name):
            self.undeclare()
            self.session.close()
