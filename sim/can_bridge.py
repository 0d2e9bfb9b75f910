"""The plant node's python-can-remote bridge, for clients that may vanish.

python-can-remote 0.3.0 ends a session cleanly only when its client closes the websocket,
or dies with nothing unread in its socket (the kernel then sends a FIN). A client that dies
with frames still unread (killed while stalled or suspended, or while writing into a full
pipe) makes the kernel reset the connection, and then upstream's session send thread dies
on ``sendall`` with a BrokenPipeError (a "Exception in thread" traceback) before it shuts
down the session's bus (a ``virtual`` bus with an unbounded queue that then takes every
frame for the life of the node), and the handler's attempt to send the gone client a close
frame raises again (BrokenPipeError, then ENOTCONN from ``socket.shutdown``) before the
session is dropped from ``server.clients``; socketserver prints that traceback.

``BridgeServer`` is upstream's public ``can_remote.RemoteServer`` with two of the standard
library's documented ``socketserver`` hooks: ``get_request`` hands each session a
``ClientSocket``, on which an error meaning the peer is gone (reset, broken pipe, not
connected) reads as the end of the stream and makes later sends and the shutdown no-ops, so
upstream's own code ends the session the way it ends a clean close (its bus shut down, the
session dropped); ``finish_request`` logs one INFO line when a client joins and one when it
leaves, and ``handle_error`` stays quiet about a client that left before its session began.
Any other error keeps upstream's handling, traceback included. No private name of
python-can-remote is used (docs/DEPENDENCIES.md).
"""

from __future__ import annotations

import errno
import logging
import socket
from typing import Any

from can_remote import RemoteServer

log = logging.getLogger("edge.sim.can")


def client_gone(exc: BaseException) -> bool:
    """Whether ``exc``, raised on a client's socket, means the client is no longer there."""
    if isinstance(exc, ConnectionError):  # reset, broken pipe, aborted
        return True
    return isinstance(exc, OSError) and exc.errno == errno.ENOTCONN  # shutdown() after a reset


class ClientSocket:
    """One bridge client's accepted socket, as the session uses it: a vanished peer reads as
    the end of the stream (upstream's session then ends as on a clean close) and what is sent
    to it afterwards is dropped. Everything else is the socket's own."""

    def __init__(self, sock: socket.socket) -> None:
        self._sock = sock
        self.gone = False  # the peer closed or vanished

    def __getattr__(self, name: str) -> Any:
        return getattr(self._sock, name)

    def recv_into(self, buffer: Any, nbytes: int = 0, flags: int = 0) -> int:
        try:
            n = self._sock.recv_into(buffer, nbytes, flags)
        except OSError as exc:
            if not client_gone(exc):
                raise
            n = 0
        if n == 0:
            self.gone = True
        return n

    def recv(self, bufsize: int, flags: int = 0) -> bytes:
        try:
            data = self._sock.recv(bufsize, flags)
        except OSError as exc:
            if not client_gone(exc):
                raise
            data = b""
        if not data:
            self.gone = True
        return data

    def sendall(self, data: Any, flags: int = 0) -> None:
        if self.gone:
            return
        try:
            self._sock.sendall(data, flags)
        except OSError as exc:
            if not client_gone(exc):
                raise
            self.gone = True

    def send(self, data: Any, flags: int = 0) -> int:
        if self.gone:
            return len(data)
        try:
            return self._sock.send(data, flags)
        except OSError as exc:
            if not client_gone(exc):
                raise
            self.gone = True
            return len(data)

    def shutdown(self, how: int) -> None:
        try:
            self._sock.shutdown(how)
        except OSError as exc:
            if not client_gone(exc):
                raise


class BridgeServer(RemoteServer):
    """python-can-remote's server whose sessions end quietly when their client vanishes."""

    def __init__(self, host: str, port: int, **config: Any) -> None:
        super().__init__(host, port, **config)

    def get_request(self) -> tuple[Any, Any]:
        sock, address = super().get_request()
        return ClientSocket(sock), address

    def finish_request(self, request: Any, client_address: Any) -> None:
        client = f"{client_address[0]}:{client_address[1]}"
        log.info("client %s joined", client)
        try:
            super().finish_request(request, client_address)
        finally:
            log.info("client %s left", client)

    def handle_error(self, request: Any, client_address: Any) -> None:
        if isinstance(request, ClientSocket) and request.gone:
            return  # it left (before its session began, or during it): said by finish_request
        super().handle_error(request, client_address)
