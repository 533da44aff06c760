"""`cellguard gateway`: the controller socket and Zenoh around the pure gateway core, on one loop."""

from __future__ import annotations

import argparse
import selectors
import socket
import sys
from collections import deque

from services.common.cliargs import positive
from services.common.zenoh_io import add_zenoh_arguments
from services.gateway.controller_link import BACKOFF_MAX_S, BACKOFF_MIN_S, CONNECT_TIMEOUT_S, Backoff, ControllerLink

IDLE_WAKE_S = 0.01  # longest the loop sleeps with nothing due (deadlines, reconnects are checked then)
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


class Overrides:
    """Overrides queued by the Zenoh callback, which also wakes the loop's select() through a socket pair: the loop
    sleeps until a reply, an override or the next poll, never polls."""

    def __init__(self, sel: selectors.BaseSelector):
        self.queue: deque = deque(maxlen=OVERRIDE_QUEUE)
        self.overflow = 0  # samples the full ring dropped unread (a flood on the override keys)
        self._r, self._w = socket.socketpair()
        self._r.setblocking(False)
        self._w.setblocking(False)
        sel.register(self._r, selectors.EVENT_READ, self)

    def on_sample(self, sample) -> None:
        if len(self.queue) == OVERRIDE_QUEUE:
            self.overflow += 1
        self.queue.append((str(sample.key_expr), sample.payload.to_bytes()))
        try:
            self._w.send(b"\0")
        except (BlockingIOError, OSError):
            pass  # already awake (the pair's buffer is full of wake-ups)

    def woken(self) -> None:
        try:
            while self._r.recv(4096):
                pass
        except (BlockingIOError, OSError):
            pass


class Shell:
    """One turn of the gateway's loop: connect or reconnect, poll on the cycle's slot, read replies, pass overrides on."""

    def __init__(self, svc, core, cell, link: ControllerLink, overrides: Overrides, period_ns: int, reply_timeout_s: float):
        from protocol import keys

        self.svc, self.core, self.link, self.overrides = svc, core, link, overrides
        self.sel = link.sel
        self.period_ns = period_ns
        self.reply_timeout_s = reply_timeout_s
        self.joints_key = keys.joints(cell.name)
        self.command_keys = {r.id: keys.command(cell.name, r.id) for r in cell.robots}
        self.backoff = Backoff()
        self.next_poll = 0
        self.fresh_link = False  # no cycle yet on this connection
        self.announced = None  # last connection state logged, so each change is logged once

    def publish_commands(self, cmds) -> None:
        for c in cmds:
            self.svc.out.put(self.command_keys[c.robot], c)

    def send(self, reqs) -> str | None:
        from protocol import ascii as A

        for q in reqs:
            err = self.link.send(A.encode_request(q))
            if err:
                return err
        return None

    def drop(self, why: str, now: int) -> None:
        self.publish_commands(self.core.on_disconnected(now))
        self.link.close()
        self.svc.warn(f"gateway lost controller {self.link.name}: {why}; reconnecting")
        self.announced = "lost"
        self.backoff.failed(now)

    def failed(self, why: str, now: int) -> None:
        if self.announced != "failing":
            self.svc.warn(f"gateway cannot connect to {self.link.name}: {why}; retrying every {BACKOFF_MIN_S:g} to {BACKOFF_MAX_S:g} s")
            self.announced = "failing"
        self.backoff.failed(now)

    def connected(self, now: int) -> str | None:
        print(f"gateway connected to {self.link.name}", flush=True)
        self.announced = "up"
        self.fresh_link = True
        self.next_poll = now
        return self.send(self.core.on_connected(now))

    def turn(self) -> None:
        link, core, clock = self.link, self.core, self.svc.clock
        now = clock()
        if link.state == link.DOWN and self.backoff.due(now):
            err = link.start(now / 1e9)
            if err:
                self.failed(err, now)
        elif link.state == link.CONNECTING and now / 1e9 > link.connect_deadline:
            link.close()
            self.failed(f"no answer within {CONNECT_TIMEOUT_S:g} s", now)
        # A poll still unanswered at its slot goes out as soon as the answer is in: a slow
        # reply costs its own delay, not a whole skipped cycle.
        if link.state == link.UP and now >= self.next_poll and not core.polling:
            err = self.send((core.poll(now),))
            if err:
                self.drop(err, now)
            self.next_poll += self.period_ns
            if self.next_poll <= now:
                self.next_poll = now + self.period_ns  # slots long past are dropped, never bunched up

        if link.state == link.UP and not core.polling:
            timeout = min(max(self.next_poll - clock(), 0) / 1e9, IDLE_WAKE_S)
        else:
            timeout = IDLE_WAKE_S
        for key, mask in self.sel.select(timeout):
            self.on_event(key.data, mask, clock())
        self.pass_overrides(clock())

    def on_event(self, source, mask: int, now: int) -> None:
        link = self.link
        if source is self.overrides:
            self.overrides.woken()
            return
        if link.state == link.CONNECTING:
            err = link.finish_connect()
            if err:
                self.failed(err, now)
                return
            err = self.connected(now)
            if err:
                self.drop(err, now)
            return
        if link.state != link.UP:
            return
        if mask & selectors.EVENT_READ:
            try:
                lines = link.read()
            except ConnectionError as e:
                self.drop(str(e), now)
                return
            fault = self.on_lines(lines, now)
            if fault:
                self.drop(f"protocol error: {fault}", now)
                return
        if mask & selectors.EVENT_WRITE and link.state == link.UP:
            err = link.flush()
            if err:
                self.drop(err, now)

    def on_lines(self, lines, now: int) -> str | None:
        """Hand the controller's lines to the core; the protocol fault that ends the connection, if any."""
        for line in lines:
            res = self.core.on_line(line, now)
            if res.joints is not None:
                self.svc.out.put(self.joints_key, res.joints)  # one message a cycle, every robot's joints
            if res.joints is not None and self.fresh_link:
                self.fresh_link = False
                self.backoff.worked()
            self.publish_commands(res.commands)
            if res.note:
                self.svc.log(res.note.split(":")[0], f"gateway: {res.note}", now)
            if res.fault:
                return res.fault
        return None

    def pass_overrides(self, now: int) -> None:
        core, queue = self.core, self.overrides.queue
        while queue:
            key_expr, payload = queue.popleft()
            followed = core.decider
            rej = core.offer(key_expr, payload, now)
            if core.decider != followed:
                was = f" ({followed} went silent)" if followed is not None else ""
                self.svc.warn(f"gateway follows decider {core.decider or '(unnamed)'}{was}")
            if rej is not None:
                self.svc.log("reject-" + rej.kind, f"gateway rejected an override ({rej.kind}): {rej.message}", now)
        if self.link.state == self.link.UP:
            err = self.send(core.decide(now))
            if err:
                self.drop(err, now)
            elif core.overdue(now):
                self.drop(f"no reply within {self.reply_timeout_s:g} s", now)


def run(args: argparse.Namespace) -> int:
    from protocol import keys
    from services.common.cell import CellError, load_cell
    from services.common.loglimit import refusal_summary
    from services.common.service import Service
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

    svc = Service("gateway", args)
    svc.alive(cell.name)
    # select() takes microsecond timeouts; epoll's are milliseconds, too coarse for a 4 ms cycle.
    sel = selectors.SelectSelector()
    overrides = Overrides(sel)
    svc.hold(svc.session.declare_subscriber(keys.all_overrides(cell.name), overrides.on_sample))
    link = ControllerLink(sel, *args.controller)
    shell = Shell(svc, core, cell, link, overrides, period_ns, args.reply_timeout)

    def finish() -> None:
        link.close()
        svc.warn(f"gateway stopped: {core.summary()}")
        svc.warn(refusal_summary("gateway", {**core.rejected, "overflow": overrides.overflow}))

    svc.run(shell.turn, finish)
    return 0
