"""The gateway's TCP connection to the controller (non-blocking connect, line framing, buffered writes) and its reconnect backoff."""

from __future__ import annotations

import errno
import os
import selectors
import socket

BACKOFF_MIN_S = 0.05
BACKOFF_MAX_S = 1.0
CONNECT_TIMEOUT_S = 1.0
MAX_UNSENT = 64 * 1024  # bytes to the controller not yet taken by its socket: it is not reading


class Backoff:
    """When to try the controller again: the wait doubles from BACKOFF_MIN_S to BACKOFF_MAX_S with each failure and
    starts over once a connection has worked. Time is an argument (ns)."""

    def __init__(self, least_s: float = BACKOFF_MIN_S, most_s: float = BACKOFF_MAX_S):
        self.least_s, self.most_s = least_s, most_s
        self.wait_s = least_s
        self.retry_at = 0

    def due(self, now_ns: int) -> bool:
        return now_ns >= self.retry_at

    def failed(self, now_ns: int) -> None:
        self.retry_at = now_ns + int(self.wait_s * 1e9)
        self.wait_s = min(self.wait_s * 2, self.most_s)

    def worked(self) -> None:
        self.wait_s = self.least_s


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
            return errno.errorcode.get(err, str(err)) + f" ({os.strerror(err)})"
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
            return os.strerror(err)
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
