"""The plant node's python-can-remote bridge, for clients that may vanish.

python-can-remote 0.3.0 (``can_remote.server``) ends a session cleanly only when its client
closes the websocket, or dies with nothing unread in its socket (the kernel then sends a
FIN). A client that dies with frames still unread (killed while stalled or suspended, or
while writing into a full pipe) makes the kernel reset the connection, and then:

* the session's send thread (``RemoteServerProtocol._send_to_client``) dies on ``sendall``
  with a BrokenPipeError, printed by ``threading.excepthook`` ("Exception in thread ...
  (_send_to_client)"), before it shuts down the session's bus: a ``virtual`` bus with an
  unbounded queue that then takes every frame for the life of the node;
* the handler thread's ``RemoteServerProtocol.run`` catches the ConnectionResetError and
  ``terminate`` sends the gone client a close frame, which raises again (BrokenPipeError,
  then ENOTCONN from ``socket.shutdown``) out of ``ClientRequestHandler.start_websocket``
  before it drops the session from ``server.clients``; socketserver's ``handle_error``
  prints that traceback.

Here the subclasses below treat a socket error that means the peer is gone as that client
leaving: one INFO line, the session's bus shut down, the session dropped. Any other error
keeps python-can-remote's handling, traceback included.
"""

from __future__ import annotations

import errno
import logging
from typing import Any

from can_remote.server import ClientRequestHandler, RemoteServer, RemoteServerProtocol
from can_remote.websocket import WebSocket, WebsocketClosed, get_accept_key

log = logging.getLogger("edge.sim.can")


def client_gone(exc: BaseException) -> bool:
    """Whether ``exc``, raised on a client's socket, means the client is no longer there."""
    if isinstance(exc, ConnectionError | WebsocketClosed):  # reset, broken pipe, aborted; EOF
        return True
    return isinstance(exc, OSError) and exc.errno == errno.ENOTCONN  # shutdown() after a reset


class BridgeSession(RemoteServerProtocol):
    """One client's session on the bridge: python-can-remote's, ended without a traceback
    and with its bus shut down when the client vanishes."""

    def _send_to_client(self) -> None:
        try:
            super()._send_to_client()
        except Exception as exc:
            if not client_gone(exc):
                raise
            self.running = False  # the receive side ends on the same reset
        finally:
            self.bus.shutdown()  # upstream's own call is skipped when its loop raises; twice is a no-op

    def terminate(self, exc: Exception) -> None:
        """Tell the client why its session ends (a 1011 close frame), unless it is gone."""
        if client_gone(exc):
            return  # nobody to tell; the handler closes the socket
        log.warning("bridge session ended: %s", exc)
        try:
            super().terminate(exc)
        except Exception as err:
            if not client_gone(err):
                raise


class BridgeHandler(ClientRequestHandler):
    """A client connection on the bridge: upstream's websocket handshake, then a
    ``BridgeSession`` that is dropped from ``server.clients`` however it ends."""

    def start_websocket(self) -> None:
        host, port = self.client_address[:2]
        client = f"{host}:{port}"
        self.close_connection = True  # the socket carries no HTTP request after the websocket
        try:
            # the handshake of ClientRequestHandler.start_websocket, which builds its own protocol class
            self.send_response(101)
            self.send_header("Upgrade", "WebSocket")
            self.send_header("Connection", "Upgrade")
            self.send_header("Sec-WebSocket-Accept", get_accept_key(self.headers["Sec-WebSocket-Key"]))
            offered = [p.strip() for p in self.headers.get("Sec-WebSocket-Protocol", "can.json.v1").split(",")]
            protocol = "can.binary+json.v1" if "can.binary+json.v1" in offered else "can.json.v1"
            self.send_header("Sec-WebSocket-Protocol", protocol)
            self.end_headers()
            session = BridgeSession(self.server.config, WebSocket(None, protocol, sock=self.request))
        except Exception as exc:
            if not client_gone(exc):
                raise
            log.info("client %s left before its session began", client)
            return
        log.info("client %s joined", client)
        self.server.clients.append(session)
        try:
            session.run()
        finally:
            self.server.clients.remove(session)
            log.info("client %s left", client)


class BridgeServer(RemoteServer):
    """python-can-remote's server with ``BridgeHandler`` for its clients."""

    def __init__(self, host: str, port: int, **config: Any) -> None:
        super().__init__(host, port, **config)
        self.RequestHandlerClass = BridgeHandler  # its __init__ names its own handler class
