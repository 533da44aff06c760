"""`cellguard gateway`: the controller socket and Zenoh around the pure gateway core, on one loop."""

from __future__ import annotations

import argparse
import errno
import selectors
import signal
import socket
import sys
import time

from services.common.cliargs import positive
from services.common.zenoh_io import add_zenoh_arguments

IDLE_WAKE_S = 0.01  # longest the loop sleeps with nothing due (deadlines, reconnects are checked then)
BACKOFF_MIN_S = 0.05
BACKOFF_MAX_S = 1.0
CONNECT_TIMEOUT_S = 1.0
MAX_UNSENT = 64 * 1024  # bytes to the controller not yet taken by its socket: it is not reading
OVERRIDE_QUEUE = 256  # Zenoh ring: when full the oldest override goes, and only the newest matters


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("cell", metavar="CELL", help="cell file (YAML)")
    p.add_argument("--controller", required=True, type=_hostport, metavar="HOST:PORT", help="controller (or `cellguard sim`) address")
    p.add_argument("--rate", type=positive, metavar="HZ", help="poll rate (default: the cell's rate_hz)")
    p.add_argument("--deadline-cycles", type=_cycles, default=5, metavar="N",
                   help="hold a robot when no override for one of the last N cycles arrived within N cycles (default 5)")
    p.add_argument("--reply-timeout", type=positive, default=0.25, metavar="S",
                   help="a controller reply later than this drops the connection and reconnects (default 0.25)")
    add_zenoh_arguments(p)


def _hostport(s: str) -> tuple[str, int]:
    host, sep, port = s.rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {s!r}")
    return host, int(port)


def _cycles(s: str) -> int:
    if not s.isdigit() or int(s) < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number of cycles >= 1, got {s!r}")
    return int(s)


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


class ControllerLink:
    """The TCP connection to the controller: non-blocking connect, line framing, buffered writes."""

    DOWN, CONNECTING, UP = "down", "connecting", "up"

    def __init__(self, sel: selectors.BaseSelector, host: str, port: int):
        from protocol.ascii import LineBuffer

        self._LineBuffer = LineBuffer
        self.sel = sel
        self.host, self.port = host, port
        self.name = f"{host}:{port}"
        self.state = self.DOWN
        self.sock: socket.socket | None = None
        self.lines = LineBuffer()
        self.out = bytearray()
        self.connect_deadline = 0.0
        self._events = 0

    def start(self, now_s: float) -> str | None:
        """Begin connecting; returns an error text when it failed at once."""
        try:
            infos = socket.getaddrinfo(self.host, self.port, type=socket.SOCK_STREAM)
        except OSError as e:
            return f"cannot resolve {self.host}: {e}"
        family, kind, proto, _, addr = infos[0]
        s = socket.socket(family, kind, proto)
        s.setblocking(False)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        err = s.connect_ex(addr)
        if err not in (0, errno.EINPROGRESS, errno.EWOULDBLOCK):
            s.close()
            return errno.errorcode.get(err, str(err)) + f" ({_strerror(err)})"
        self.sock = s
        self.state = self.CONNECTING
        self.connect_deadline = now_s + CONNECT_TIMEOUT_S
        self._events = selectors.EVENT_WRITE
        self.sel.register(s, self._events, self)
        return None

    def finish_connect(self) -> str | None:
        err = self.sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
        if err:
            self.close()
            return _strerror(err)
        self.state = self.UP
        self.lines = self._LineBuffer()
        self.out.clear()
        self._want()
        return None

    def send(self, data: bytes) -> str | None:
        self.out += data
        return self.flush()

    def flush(self) -> str | None:
        while self.out:
            try:
                n = self.sock.send(self.out)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as e:
                return f"send failed: {e.strerror or e}"
            del self.out[:n]
        if len(self.out) > MAX_UNSENT:
            return f"{len(self.out)} bytes unsent: the controller does not read"
        self._want()
        return None

    def read(self):
        """Complete lines (or framing errors) received; raises ConnectionError when the peer is gone."""
        try:
            data = self.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return []
        except OSError as e:
            raise ConnectionError(f"receive failed: {e.strerror or e}") from None
        if not data:
            raise ConnectionError("controller closed the connection")
        return self.lines.feed(data)

    def close(self) -> None:
        if self.sock is not None:
            try:
                self.sel.unregister(self.sock)
            except (KeyError, ValueError):
                pass
            self.sock.close()
        self.sock = None
        self.state = self.DOWN
        self.out.clear()

    def _want(self) -> None:
        ev = selectors.EVENT_READ | (selectors.EVENT_WRITE if self.out else 0)
        if ev != self._events:
            self._events = ev
            self.sel.modify(self.sock, ev, self)


def _strerror(err: int) -> str:
    import os

    return os.strerror(err)


def run(args: argparse.Namespace) -> int:
    from protocol import ascii as A
    from protocol import keys
    from services.common.cell import CellError, load_cell
    from services.common.zenoh_io import Outbox, instance_id, open_session
    from services.common.loglimit import LogLimiter, refusal_summary
    from services.gateway.core import Gateway

    try:
        cell = load_cell(args.cell)
    except CellError as exc:
        print(f"error: {exc}", file=sys.stderr, flush=True)
        return 2
    rate = args.rate or cell.rate_hz
    period_ns = int(round(1e9 / rate))
    core = Gateway(cell, period_ns=period_ns, deadline_cycles=args.deadline_cycles,
                   reply_timeout_ns=int(args.reply_timeout * 1e9))

    session = open_session(args)
    out = Outbox(session)
    token = session.liveliness().declare_token(keys.alive(cell.name, "gateway", instance_id()))
    # Overrides are queued by the Zenoh callback, which also wakes the select() below through a
    # socket pair: the loop sleeps until a reply, an override or the next poll, never polls.
    from collections import deque

    inbox: deque = deque(maxlen=OVERRIDE_QUEUE)
    overflow = [0]  # samples the full ring dropped unread (a flood on the override keys)
    wake_r, wake_w = socket.socketpair()
    wake_r.setblocking(False)
    wake_w.setblocking(False)

    def on_override(sample) -> None:
        if len(inbox) == OVERRIDE_QUEUE:
            overflow[0] += 1
        inbox.append((str(sample.key_expr), sample.payload.to_bytes()))
        try:
            wake_w.send(b"\0")
        except (BlockingIOError, OSError):
            pass  # already awake (the pair's buffer is full of wake-ups)

    sub = session.declare_subscriber(keys.all_overrides(cell.name), on_override)
    joint_keys = {r.id: keys.joints(cell.name, r.id) for r in cell.robots}
    command_keys = {r.id: keys.command(cell.name, r.id) for r in cell.robots}

    # Stamps cross processes (wall clock); scheduling follows the monotonic clock.
    wall0, mono0 = time.time_ns(), time.monotonic_ns()

    def clock() -> int:
        return wall0 + time.monotonic_ns() - mono0

    stop = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.append(True))

    # select() takes microsecond timeouts; epoll's are milliseconds, too coarse for a 4 ms cycle.
    sel = selectors.SelectSelector()
    sel.register(wake_r, selectors.EVENT_READ, "wake")
    link = ControllerLink(sel, *args.controller)
    limiter = LogLimiter()
    backoff = BACKOFF_MIN_S
    retry_at = 0
    next_poll = 0
    fresh_link = False  # no cycle yet on this connection
    announced = None  # last connection state logged, so each change is logged once

    def publish_commands(cmds) -> None:
        for c in cmds:
            out.put(command_keys[c.robot], c)

    def send(reqs) -> str | None:
        for q in reqs:
            err = link.send(A.encode_request(q))
            if err:
                return err
        return None

    def drop(why: str, now: int) -> None:
        nonlocal backoff, retry_at, announced
        publish_commands(core.on_disconnected(now))
        link.close()
        _log(f"gateway lost controller {link.name}: {why}; reconnecting")
        announced = "lost"
        retry_at = now + int(backoff * 1e9)
        backoff = min(backoff * 2, BACKOFF_MAX_S)

    def failed(why: str, now: int) -> None:
        nonlocal backoff, retry_at, announced
        if announced != "failing":
            _log(f"gateway cannot connect to {link.name}: {why}; retrying every {BACKOFF_MIN_S:g} to {BACKOFF_MAX_S:g} s")
            announced = "failing"
        retry_at = now + int(backoff * 1e9)
        backoff = min(backoff * 2, BACKOFF_MAX_S)

    def connected(now: int) -> str | None:
        nonlocal next_poll, fresh_link, announced
        print(f"gateway connected to {link.name}", flush=True)
        announced = "up"
        fresh_link = True
        next_poll = now
        return send(core.on_connected(now))

    try:
        while not stop:
            now = clock()
            if link.state == link.DOWN and now >= retry_at:
                err = link.start(now / 1e9)
                if err:
                    failed(err, now)
            elif link.state == link.CONNECTING and now / 1e9 > link.connect_deadline:
                link.close()
                failed(f"no answer within {CONNECT_TIMEOUT_S:g} s", now)
            # A poll still unanswered at its slot goes out as soon as the answer is in: a slow
            # reply costs its own delay, not a whole skipped cycle.
            if link.state == link.UP and now >= next_poll and not core.polling:
                err = send((core.poll(now),))
                if err:
                    drop(err, now)
                next_poll += period_ns
                if next_poll <= now:
                    next_poll = now + period_ns  # slots long past are dropped, never bunched up

            if link.state == link.UP and not core.polling:
                timeout = min(max(next_poll - clock(), 0) / 1e9, IDLE_WAKE_S)
            else:
                timeout = IDLE_WAKE_S
            for key, mask in sel.select(timeout):
                now = clock()
                if key.data == "wake":
                    try:
                        while wake_r.recv(4096):
                            pass
                    except (BlockingIOError, OSError):
                        pass
                    continue
                if link.state == link.CONNECTING:
                    err = link.finish_connect()
                    if err:
                        failed(err, now)
                        continue
                    err = connected(now)
                    if err:
                        drop(err, now)
                    continue
                if link.state != link.UP:
                    continue
                if mask & selectors.EVENT_READ:
                    try:
                        lines = link.read()
                    except ConnectionError as e:
                        drop(str(e), now)
                        continue
                    fault = None
                    for line in lines:
                        res = core.on_line(line, now)
                        for js in res.joints:
                            out.put(joint_keys[js.robot], js)
                        if res.joints and fresh_link:
                            fresh_link = False
                            backoff = BACKOFF_MIN_S
                        publish_commands(res.commands)
                        if res.note:
                            msg = limiter.line(res.note.split(":")[0], f"gateway: {res.note}", now)
                            if msg:
                                _log(msg)
                        if res.fault:
                            fault = res.fault
                            break
                    if fault:
                        drop(f"protocol error: {fault}", now)
                        continue
                if mask & selectors.EVENT_WRITE and link.state == link.UP:
                    err = link.flush()
                    if err:
                        drop(err, now)

            now = clock()
            while inbox:
                key_expr, payload = inbox.popleft()
                followed = core.decider
                rej = core.offer(key_expr, payload, now)
                if core.decider != followed:
                    _log(f"gateway follows decider {core.decider or '(unnamed)'}" + (f" ({followed} went silent)" if followed is not None else ""))
                if rej is not None:
                    msg = limiter.line("reject-" + rej.kind, f"gateway rejected an override ({rej.kind}): {rej.message}", now)
                    if msg:
                        _log(msg)
            if link.state == link.UP:
                err = send(core.decide(now))
                if err:
                    drop(err, now)
                elif core.overdue(now):
                    drop(f"no reply within {args.reply_timeout:g} s", now)
    finally:
        from services.common.zenoh_io import shutdown_watchdog

        with shutdown_watchdog("gateway"):
            link.close()
            _log(f"gateway stopped: {core.summary()}")
            _log(refusal_summary("gateway", {**core.rejected, "overflow": overflow[0]}))
            try:
                token.undeclare()
                sub.undeclare()
            except Exception:
                pass
            out.close()
            session.close()
    return 0
