"""Non-blocking TCP line server: one reply line per request line, bounded per client, never blocking the tick."""

from __future__ import annotations

import selectors
import socket
import time
from collections.abc import Callable

from protocol import ascii as A

# Bytes read from one client per select pass: bounds the work a flooding client adds to one
# pass, so the simulation tick stays on time; the rest waits in the kernel (TCP back-pressure).
READ_CHUNK = 4096
MAX_BACKLOG = 256 * 1024  # unsent reply bytes before a client that does not read is dropped
MAX_ERRORS = 64  # consecutive invalid lines before a client is dropped
MAX_CLIENTS = 32
# After closing a client, its further input is read and discarded for this long: closing a socket
# with unread input sends RST, which can destroy the replies (and the final ERR) still in flight.
LINGER_S = 1.0
ACCEPT_PAUSE_S = 0.1

Handler = Callable[[bytes | A.AsciiError], tuple[bytes, bool]]
Log = Callable[[str], None]


class _Client:
    __slots__ = ("sock", "name", "lines", "out", "errors", "closing", "eof", "linger_until", "events")

    def __init__(self, sock: socket.socket, name: str):
        self.sock = sock
        self.name = name
        self.lines = A.LineBuffer()
        self.out = bytearray()
        self.errors = 0
        self.closing = False  # no more requests: flush what is owed, then close
        self.eof = False  # the peer closed its side
        self.linger_until: float | None = None  # our side shut, discarding input until then
        self.events = selectors.EVENT_READ


class LineServer:
    """Serves ``handler`` to any number of clients on one selector; a bad client only hurts itself."""

    def __init__(
        self,
        sel: selectors.BaseSelector,
        handler: Handler,
        log: Log,
        *,
        max_clients: int = MAX_CLIENTS,
        max_backlog: int = MAX_BACKLOG,
        max_errors: int = MAX_ERRORS,
    ):
        self.sel = sel
        self.handler = handler
        self.log = log
        self.max_clients = max_clients
        self.max_backlog = max_backlog
        self.max_errors = max_errors
        self.clients: dict[int, _Client] = {}
        self.listener: socket.socket | None = None
        self.address: tuple[str, int] | None = None
        self._accept_resume: float | None = None  # accepting paused until then

    def listen(self, host: str, port: int) -> tuple[str, int]:
        """Bind and listen; OSError (port in use, bad host) propagates for the caller to report."""
        ls = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
        try:
            # A restarted simulator must get its port back while old connections sit in TIME_WAIT.
            ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            ls.bind((host, port))
            ls.listen(64)
            ls.setblocking(False)
        except OSError:
            ls.close()
            raise
        self.listener = ls
        self.address = ls.getsockname()[:2]
        self.sel.register(ls, selectors.EVENT_READ, self)
        return self.address

    def on_event(self, key: selectors.SelectorKey, mask: int) -> None:
        if key.fileobj is self.listener:
            self._accept()
            return
        c = self.clients.get(key.fd)
        if c is None:
            return
        if c.linger_until is not None:
            self._discard(c)
            return
        if mask & selectors.EVENT_READ and not c.closing:
            self._read(c)
        if c.sock.fileno() >= 0 and (mask & selectors.EVENT_WRITE or c.out or c.closing):
            self._flush(c)

    def expire(self, now_s: float) -> None:
        """Close lingering clients whose time is up, resume a paused listener (call now and then)."""
        if self._accept_resume is not None and now_s >= self._accept_resume and self.listener is not None:
            self._accept_resume = None
            self.sel.register(self.listener, selectors.EVENT_READ, self)
        for c in list(self.clients.values()):
            if c.linger_until is not None and now_s >= c.linger_until:
                self._drop(c, None)

    def close(self) -> None:
        for c in list(self.clients.values()):
            self._drop(c, None)
        if self.listener is not None:
            try:
                self.sel.unregister(self.listener)
            except (KeyError, ValueError):
                pass
            self.listener.close()
            self.listener = None

    # --- internals -------------------------------------------------------------

    def _accept(self) -> None:
        # Accept everything pending so a burst of connections does not wait a pass each.
        while True:
            try:
                sock, addr = self.listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:
                # Out of descriptors or memory: the listener stays readable, so stop watching it
                # for a moment instead of spinning on it.
                self.log(f"sim cannot accept clients for {ACCEPT_PAUSE_S:g} s: {e.strerror or e}")
                self.sel.unregister(self.listener)
                self._accept_resume = time.monotonic() + ACCEPT_PAUSE_S
                return
            name = f"{addr[0]}:{addr[1]}"
            if len(self.clients) >= self.max_clients:
                try:
                    sock.send(A.encode_reply(A.ErrorReply(None, A.BUSY, f"too many clients ({self.max_clients})")))
                except OSError:
                    pass
                sock.close()
                self.log(f"sim refused client {name}: {self.max_clients} clients already connected")
                continue
            sock.setblocking(False)
            # Replies are single small lines that the client waits for: never delay them.
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            c = _Client(sock, name)
            self.clients[sock.fileno()] = c
            self.sel.register(sock, selectors.EVENT_READ, self)
            self.log(f"sim client {name} connected")

    def _read(self, c: _Client) -> None:
        try:
            data = c.sock.recv(READ_CHUNK)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as e:
            self._drop(c, f"receive failed: {e.strerror or e}")
            return
        if not data:
            # The peer closed its side; a partial line still gets its one reply.
            if c.lines.buffered:
                msg = f"connection closed inside a line ({c.lines.buffered} bytes without a newline)"
                c.out += A.encode_reply(A.ErrorReply(None, A.BADLINE, msg))
            c.closing = c.eof = True
            return
        for item in c.lines.feed(data):
            try:
                reply, ok = self.handler(item)
            except Exception as e:  # a bug answering one line must not take the controller down
                seq = item.seq if isinstance(item, A.AsciiError) else A.try_seq(item)
                reply, ok = A.encode_reply(A.ErrorReply(seq, A.INTERNAL, f"internal error: {type(e).__name__}")), False
                self.log(f"sim internal error answering {bytes(item)[:80]!r}: {e!r}" if isinstance(item, bytes) else f"sim internal error: {e!r}")
            c.out += reply
            c.errors = 0 if ok else c.errors + 1
            if c.errors >= self.max_errors:
                c.out += A.encode_reply(
                    A.ErrorReply(None, A.BADLINE, f"{c.errors} invalid lines in a row, closing the connection")
                )
                c.closing = True
                self.log(f"sim closing client {c.name}: {c.errors} invalid lines in a row")
                break

    def _flush(self, c: _Client) -> None:
        while c.out:
            try:
                n = c.sock.send(c.out)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as e:
                self._drop(c, None if c.closing else f"send failed: {e.strerror or e}")
                return
            del c.out[:n]
        if len(c.out) > self.max_backlog:
            self._drop(c, f"{len(c.out)} reply bytes unsent (client does not read)")
            return
        if c.closing and not c.out:
            if c.eof:
                self._drop(c, None)
            else:
                self._linger(c)
            return
        want = (0 if c.closing else selectors.EVENT_READ) | (selectors.EVENT_WRITE if c.out else 0)
        if want != c.events:
            c.events = want
            self.sel.modify(c.sock, want, self)

    def _linger(self, c: _Client) -> None:
        try:
            c.sock.shutdown(socket.SHUT_WR)
        except OSError:
            self._drop(c, None)
            return
        c.linger_until = time.monotonic() + LINGER_S
        if c.events != selectors.EVENT_READ:
            c.events = selectors.EVENT_READ
            self.sel.modify(c.sock, c.events, self)

    def _discard(self, c: _Client) -> None:
        try:
            data = c.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._drop(c, None)

    def _drop(self, c: _Client, why: str | None) -> None:
        fd = c.sock.fileno()
        self.clients.pop(fd, None)
        try:
            self.sel.unregister(c.sock)
        except (KeyError, ValueError):
            pass
        c.sock.close()
        self.log(f"sim dropped client {c.name}: {why}" if why else f"sim client {c.name} disconnected")
