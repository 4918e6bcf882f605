"""Run a starlette app on uvicorn with the limits a public-facing server needs.

uvicorn holds a connection until it has sent a whole request, however long that
takes; :class:`WebServer` adds a deadline for every request's head (an idle or
half-sent connection is closed after ``request_timeout`` seconds), keeps
uvicorn's keep-alive timeout, listens with a full backlog, and binds the socket
itself so that a port in use is one clear error instead of an exit from deep
inside uvicorn.
"""

from __future__ import annotations

import asyncio
import logging
import socket
import threading
import time

import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from hierface.errors import HierfaceError

log = logging.getLogger(__name__)

#: seconds a connection may take to send a request's head (line and headers)
REQUEST_TIMEOUT_S = 10.0
#: seconds an idle keep-alive connection is kept between requests
KEEP_ALIVE_S = 5
#: queued connections the kernel keeps for accept()
BACKLOG = 2048


class TimedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with a deadline for each request's head.

    The deadline is armed when the connection opens and whenever data arrives
    between requests; it is cleared when a request starts (its body is then read
    by the app, which bounds it) or the connection becomes a WebSocket.
    """

    request_timeout: float = REQUEST_TIMEOUT_S

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        self._head_deadline: asyncio.TimerHandle | None = None
        super().connection_made(transport)
        self._arm()

    def _arm(self) -> None:
        if self._head_deadline is None:
            self._head_deadline = self.loop.call_later(self.request_timeout, self._expire)

    def _disarm(self) -> None:
        if self._head_deadline is not None:
            self._head_deadline.cancel()
            self._head_deadline = None

    def _expire(self) -> None:
        self._head_deadline = None
        if self.cycle is None or self.cycle.response_complete:
            log.debug("closing a connection that sent no complete request in %.0f s", self.request_timeout)
            self.transport.close()

    def data_received(self, data: bytes) -> None:
        before = self.cycle
        if before is None or before.response_complete:
            self._arm()
        super().data_received(data)
        if self.cycle is not before:  # a request has started
            self._disarm()

    def handle_websocket_upgrade(self, event) -> None:  # noqa: ANN001 - uvicorn's h11 event
        self._disarm()
        super().handle_websocket_upgrade(event)

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)


def bind_socket(host: str, port: int) -> socket.socket:
    """A listening TCP socket on ``host:port`` (``port=0``: any free port).

    Raises
    ------
    HierfaceError
        ``cannot listen on port N`` when the address is in use or not allowed.
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, int(port)))
        sock.listen(BACKLOG)
    except OSError as exc:
        sock.close()
        raise HierfaceError(f"cannot listen on port {port} of {host} ({exc.strerror or exc}); "
                            "choose another --port") from None
    sock.set_inheritable(True)
    return sock


class WebServer:
    """An ASGI app served by uvicorn on a socket bound at construction.

    Parameters
    ----------
    app : ASGI application
    host, port : address to bind (``port=0``: any free port)
    request_timeout : seconds allowed for a request's head (idle and half-sent connections are closed)
    keep_alive : seconds an idle keep-alive connection is kept
    ws_max_size : largest WebSocket message accepted, bytes (larger: the socket is closed, code 1009)
    on_close : called once by :meth:`server_close` (e.g. to close a database)
    sock : a socket already bound by :func:`bind_socket` (then ``host`` and ``port`` are ignored)

    ``serve_forever()`` blocks (in any thread); ``shutdown()`` from another
    thread stops it; ``server_close()`` releases the socket.
    """

    def __init__(self, app, *, host: str = "127.0.0.1", port: int = 8000, request_timeout: float = REQUEST_TIMEOUT_S,
                 keep_alive: int = KEEP_ALIVE_S, ws_max_size: int = 1 << 20, on_close=None,
                 sock: socket.socket | None = None) -> None:
        self.sock = sock if sock is not None else bind_socket(host, port)
        protocol = type("HierfaceH11Protocol", (TimedH11Protocol,), {"request_timeout": float(request_timeout)})
        self.config = uvicorn.Config(app, http=protocol, ws="websockets-sansio", lifespan="off", log_level="warning",
                                     timeout_keep_alive=int(keep_alive), backlog=BACKLOG, ws_max_size=int(ws_max_size),
                                     ws_ping_interval=20.0, ws_ping_timeout=20.0, access_log=False,
                                     timeout_graceful_shutdown=3)
        self.server = uvicorn.Server(self.config)
        self._on_close = on_close
        self._closed = False
        self._running = threading.Event()
        self._done = threading.Event()
        self._done.set()

    @property
    def server_address(self) -> tuple[str, int]:
        return self.sock.getsockname()[:2]

    @property
    def url(self) -> str:
        host, port = self.server_address
        host = f"[{host}]" if ":" in str(host) else host
        return f"http://{host}:{port}/"

    def serve_forever(self) -> None:
        """Serve until :meth:`shutdown` (or Ctrl-C when run in the main thread)."""
        self._done.clear()
        self.server.should_exit = False
        self._running.set()
        try:
            self.server.run(sockets=[self.sock])
        finally:
            self._running.clear()
            self._done.set()

    def run(self) -> None:
        """Serve in the foreground until Ctrl-C (or SIGTERM), then release the socket."""
        try:
            self.serve_forever()
        except KeyboardInterrupt:
            pass
        finally:
            self.server_close()

    def wait_started(self, timeout: float = 10.0) -> bool:
        """Wait until the server accepts connections; True if it does."""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if self.server.started:
                return True
            time.sleep(0.01)
        return False

    def start_thread(self) -> threading.Thread:
        """Serve in a daemon thread; returns once the server accepts connections."""
        th = threading.Thread(target=self.serve_forever, name="hierface-web", daemon=True)
        th.start()
        if not self.wait_started():
            raise HierfaceError("the web server did not start within 10 s")
        return th

    def shutdown(self, timeout: float = 10.0) -> None:
        """Ask :meth:`serve_forever` to stop and wait for it."""
        self.server.should_exit = True
        self._done.wait(timeout)

    def server_close(self) -> None:
        """Close the listening socket (and call ``on_close`` once)."""
        if self._closed:
            return
        self._closed = True
        try:
            self.sock.close()
        finally:
            if self._on_close is not None:
                self._on_close()
