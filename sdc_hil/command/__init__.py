"""The running daemon's command socket: wire format, server, client and the CLI verbs."""

from .protocol import Peer, Request, RequestError
from .server import CommandServer, CommandSocketError, Handler

__all__ = ["CommandServer", "CommandSocketError", "Handler", "Peer", "Request", "RequestError"]
