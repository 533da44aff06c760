"""The thin Zenoh layer every service shares: the same -c/--connect/--listen options, one way to open a session."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import socket
import sys

from protocol.errors import ProtocolError
from protocol.messages import ENCODING, Message, encode

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

# Every publisher numbers its samples and keeps the newest (Zenoh's advanced publisher): a subscriber that asks for
# it (the recorder) sees a gap in the numbers, or asks the cache for what is newer than it has, and gets what it
# missed from there. Loss on the way (a sample dropped under congestion, while a subscriber stalls) is then
# recovered in the trace; plain subscribers get the same samples as from a plain publisher.
RECOVERY_SAMPLES = 256  # per key: about a second at 250 Hz


def add_zenoh_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("zenoh")
    g.add_argument("-c", "--config", metavar="CONFIG.json5", help="Zenoh configuration file (read first; flags override it)")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="endpoint to connect to (repeatable), e.g. tcp/10.0.0.2:7447")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="endpoint to listen on (repeatable)")
    g.add_argument("--mode", choices=("peer", "client", "router"), help="Zenoh mode (default: peer, or the config file's)")


def make_config(config: str | None = None, connect=(), listen=(), mode: str | None = None):
    """File, then flags. Multicast scouting stays off unless the file turns it on; gossip on so peers behind one router find each other."""
    import zenoh

    if config:
        try:
            conf = zenoh.Config.from_file(config)
        except Exception as exc:
            raise SystemExit(f"error: cannot read Zenoh config {config}: {exc}") from None
    else:
        conf = zenoh.Config()
    if mode or not config:
        conf.insert_json5("mode", json.dumps(mode or "peer"))
    if json.loads(conf.get_json("scouting/multicast/enabled")) is None:
        conf.insert_json5("scouting/multicast/enabled", "false")
    if json.loads(conf.get_json("scouting/gossip/enabled")) is None:
        conf.insert_json5("scouting/gossip/enabled", "true")
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return conf


def open_session(args: argparse.Namespace):
    import zenoh

    conf = make_config(args.config, args.connect, args.listen, args.mode)
    try:
        return zenoh.open(conf)
    except Exception as exc:
        raise SystemExit(f"error: cannot open Zenoh session ({exc})") from None


def zenoh_encoding():
    import zenoh

    return zenoh.Encoding(ENCODING)


class Outbox:
    """Publishers by key, declared on first use; publishes encoded messages with the contract's encoding."""

    def __init__(self, session):
        self.session = session
        self._pubs = {}
        self._enc = zenoh_encoding()
        self.unsent = 0  # messages that broke the contract (a non-finite number) and were not published
        self._limiter = None

    def declare(self, keys, block: bool = False) -> None:
        """Declare the publishers of ``keys`` now, at start-up: a service's first output (the decider's start-up HOLD
        one deadline after it starts) then goes out on routes that had that long to settle, not on a publisher
        declared in the same instant."""
        for key in keys:
            self._publisher(key, block)

    def _publisher(self, key: str, block: bool):
        pub = self._pubs.get(key)
        if pub is None:
            import zenoh
            import zenoh.ext as zext

            cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
            pub = zext.declare_advanced_publisher(
                self.session, key, encoding=self._enc, congestion_control=cc, cache=zext.CacheConfig(RECOVERY_SAMPLES),
                sample_miss_detection=zext.MissDetectionConfig())
            self._pubs[key] = pub
        return pub

    def put(self, key: str, msg: Message, block: bool = False) -> None:
        """``block``: this key's samples are never dropped under congestion (the publisher waits instead), for
        data whose every sample counts (the simulator's ground truth that judges a run)."""
        pub = self._publisher(key, block)
        try:
            data = encode(msg)
        except ProtocolError as exc:
            # Never sent, and never the end of the service: whoever waits for it holds the robot at its deadline.
            self.unsent += 1
            if self._limiter is None:
                from services.common.loglimit import LogLimiter

                self._limiter = LogLimiter()
            import time

            line = self._limiter.line(key, f"not published on {key}: {exc}", time.monotonic_ns())
            if line:
                warn(line)
            return
        pub.put(data)

    def close(self):
        undeclare(*self._pubs.values())
        self._pubs.clear()


def instance_id() -> str:
    return f"{socket.gethostname().split('.')[0][:40]}-{os.getpid()}".replace("/", "_")


def warn(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


class Inbox:
    """Samples of several subscriptions, tagged, in arrival order, for one loop to take.

    The Zenoh callbacks only append to a queue (cheap under the GIL); all work happens in the
    loop's thread, which waits with a timeout so signals are handled.
    """

    def __init__(self, session):
        import queue

        self.session = session
        self._q = queue.SimpleQueue()
        self._subs = []
        self._Empty = queue.Empty

    def subscribe(self, key: str, tag, stamp: bool = False) -> None:
        """Queue samples of ``key`` as (tag, sample), or with ``stamp`` as (tag, sample, wall-clock ns at arrival)."""
        put = self._q.put
        if stamp:
            import time

            now = time.time_ns
            cb = lambda s, tag=tag: put((tag, s, now()))  # noqa: E731
        else:
            cb = lambda s, tag=tag: put((tag, s))  # noqa: E731
        # (Zenoh runs a Python callback on a thread of its own; calling it on Zenoh's network thread
        # instead measured 20 us more CPU per sample here, for no lower latency.)
        self._subs.append(self.session.declare_subscriber(key, cb))

    def get(self, timeout: float):
        """(tag, sample) or None after ``timeout`` seconds."""
        try:
            return self._q.get(timeout=timeout)
        except self._Empty:
            return None

    def get_nowait(self):
        try:
            return self._q.get_nowait()
        except self._Empty:
            return None

    def close(self):
        undeclare(*self._subs)
        self._subs.clear()


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def block_stop_signals() -> None:
    """Block SIGINT and SIGTERM in the calling thread and in every thread started after it, so that a stop signal
    stays pending for ``stop_flag``'s thread to collect. Called first thing in a service's (or the launcher's) process,
    before Zenoh starts its threads (a thread keeps the mask it was started with).

    A Python-level handler runs only when the main thread's eval loop notices the signal; with the binding's threads
    taking the GIL in between, that was seen to miss a SIGTERM for good under load (a service that did not stop in 15 s
    and was killed, waiting in its inbox all the while). ``sigwait`` hands the signal to a thread from the kernel.
    """
    signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)


def stop_flag():
    """A flag set by SIGTERM/SIGINT, for a loop to end cleanly: collected by a thread in ``sigwait`` where
    ``block_stop_signals`` ran, else by Python signal handlers (a service run inside a test process)."""
    import threading

    ev = threading.Event()
    if set(STOP_SIGNALS) <= signal.pthread_sigmask(signal.SIG_BLOCK, []):
        def collect():
            while True:
                signal.sigwait(STOP_SIGNALS)
                ev.set()

        threading.Thread(target=collect, name="stop-signals", daemon=True).start()
    else:
        for sig in STOP_SIGNALS:
            signal.signal(sig, lambda *_: ev.set())
    return ev


def liveliness_token(session, key: str):
    return session.liveliness().declare_token(key)


def undeclare(*entities) -> None:
    """Undeclare each Zenoh entity; one that fails (its peer gone, already undeclared) does not keep the rest."""
    for e in entities:
        try:
            e.undeclare()
        except Exception:
            pass


SHUTDOWN_S = 8.0  # below the launcher's stop timeout (10 s)


@contextlib.contextmanager
def shutdown_watchdog(name: str, seconds: float = SHUTDOWN_S):
    """Bound the Zenoh teardown run inside: still running after ``seconds``, the process says so and exits 0.

    Undeclaring and closing can block while Zenoh keeps retrying peers that go away at the same
    moment (every service of a cell stopped together); the service's own work is done by then.
    The timer is a Python thread: should the teardown block while holding the GIL, it never runs, and
    faulthandler's own (C) thread ends the process one second later instead, with status 1 and every
    thread's Python stack on stderr, so the hang says where it was and a stop never waits for SIGKILL.
    """
    import faulthandler
    import threading

    def fire():
        warn(f"{name}: Zenoh teardown still running after {seconds:g} s; exiting without waiting for it")
        sys.stdout.flush()
        os._exit(0)

    t = threading.Timer(seconds, fire)
    t.daemon = True
    t.start()
    try:
        faulthandler.dump_traceback_later(seconds + 1.0, exit=True)
    except (OSError, ValueError):  # a stderr with no file descriptor (called inside a test's capture): the timer alone
        pass
    try:
        yield
    finally:
        t.cancel()
        faulthandler.cancel_dump_traceback_later()
