"""The running daemon's command socket: wire format, server, client and the CLI verbs."""

from .server import CommandServer, CommandSocketError, Handler
from .wire import Peer, Request, RequestError

__all__ = ["CommandServer", "CommandSocketError", "Handler", "Peer", "Request", "RequestError"]
