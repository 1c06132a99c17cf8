"""The running daemon's command socket: wire format, server, client and the CLI verbs.

Nothing is imported here: the CLI verbs import the client alone, and must not pay for the
server's imports (the event loop, the bus, the controller) at every start."""
