"""Non-blocking TCP line server: one reply line per request line, bounded per client, never blocking the tick."""

from __future__ import annotations

import errno
import selectors
import socket
from collections.abc import Callable

from protocol import ascii as A

# Bytes read from one client per select pass: bounds the work a flooding client adds to one
# pass, so the simulation tick stays on time; the rest waits in the kernel (TCP back-pressure).
READ_CHUNK = 4096
MAX_BACKLOG = 256 * 1024  # unsent reply bytes before a client that does not read is dropped
MAX_ERRORS = 64  # consecutive invalid lines before a client is dropped
MAX_CLIENTS = 32

Handler = Callable[[bytes | A.AsciiError], tuple[bytes, bool]]
Log = Callable[[str], None]


class _Client:
    __slots__ = ("sock", "name", "lines", "out", "errors", "closing", "events")

    def __init__(self, sock: socket.socket, name: str):
        self.sock = sock
        self.name = name
        self.lines = A.LineBuffer()
        self.out = bytearray()
        self.errors = 0
        self.closing = False  # no more reading: flush what is owed, then close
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
        if mask & selectors.EVENT_READ and not c.closing:
            self._read(c)
        if c.sock.fileno() >= 0 and (mask & selectors.EVENT_WRITE or c.out or c.closing):
            self._flush(c)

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
                if e.errno in (errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM):
                    self.log(f"sim cannot accept a client: {e}")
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
            c.closing = True
            return
        for item in c.lines.feed(data):
            reply, ok = self.handler(item)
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
            self._drop(c, None)
            return
        want = (0 if c.closing else selectors.EVENT_READ) | (selectors.EVENT_WRITE if c.out else 0)
        if want != c.events:
            c.events = want
            self.sel.modify(c.sock, want, self)

    def _drop(self, c: _Client, why: str | None) -> None:
        fd = c.sock.fileno()
        self.clients.pop(fd, None)
        try:
            self.sel.unregister(c.sock)
        except (KeyError, ValueError):
            pass
        c.sock.close()
        self.log(f"sim dropped client {c.name}: {why}" if why else f"sim client {c.name} disconnected")
