"""The CLI's end of the command socket: one blocking request, one reply."""

from __future__ import annotations

import grp
import itertools
import os
import socket
import time
from pathlib import Path
from typing import Any

from sdc_hil.errors import SdcError

from .wire import ReplyError, encode_request, parse_reply

MAX_REPLY = 1024 * 1024
_ids = itertools.count(1)


class ClientError(SdcError):
    """The daemon could not be asked, or its answer could not be read."""


class DaemonUnavailable(ClientError, ConnectionError):
    pass


class SocketPermissionError(ClientError, PermissionError):
    pass


class DaemonTimeout(ClientError, TimeoutError):
    pass


class BadReply(ClientError, ValueError):
    pass


def _group_hint(path: Path) -> str:
    """Who may connect: the socket's group, or its directory's when the file cannot be seen."""
    for p in (path, path.parent):
        try:
            gid = os.stat(p).st_gid
        except OSError:
            continue
        try:
            name = grp.getgrgid(gid).gr_name
        except KeyError:
            name = str(gid)
        return f"add yourself to group {name} (the group of {p}) or use sudo"
    return "use sudo"


def _connect_error(path: Path, exc: OSError, timeout_s: float) -> ClientError:
    if isinstance(exc, FileNotFoundError | ConnectionRefusedError):
        what = "no sdc-hil daemon at" if isinstance(exc, FileNotFoundError) else \
            "no sdc-hil daemon answers on"
        return DaemonUnavailable(f"{what} {path}: is the service running? "
                                 "(systemctl status sdc-hil)")
    if isinstance(exc, PermissionError):
        return SocketPermissionError(f"permission denied on {path}: {_group_hint(path)}")
    if isinstance(exc, TimeoutError):
        return DaemonTimeout(f"sdc-hil daemon at {path} did not accept the connection within "
                             f"{timeout_s:g} s")
    return DaemonUnavailable(f"cannot connect to {path}: {exc}")


def _connect(path: Path, timeout_s: float) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(timeout_s)
    try:
        sock.connect(str(path))
    except OSError as exc:
        sock.close()
        raise _connect_error(path, exc, timeout_s) from exc
    return sock


def _read_line(sock: socket.socket, path: Path, deadline: float) -> bytes:
    data = bytearray()
    while not data.endswith(b"\n"):
        left = deadline - time.monotonic()
        if left <= 0:
            raise DaemonTimeout(f"sdc-hil daemon at {path} did not reply in time")
        sock.settimeout(left)
        try:
            chunk = sock.recv(65536)
        except TimeoutError:
            raise DaemonTimeout(f"sdc-hil daemon at {path} did not reply in time") from None
        except OSError as exc:
            raise DaemonUnavailable(f"connection to {path} failed: {exc}") from exc
        if not chunk:
            raise DaemonUnavailable(f"sdc-hil daemon at {path} closed the connection "
                                    "without a reply")
        data += chunk
        if len(data) > MAX_REPLY:
            raise BadReply(f"reply from {path} larger than {MAX_REPLY} bytes")
    return bytes(data)


def request(path: str | Path, verb: str, /, timeout_s: float = 2.0,
            **args: Any) -> dict[str, Any]:
    """Send one request and return the daemon's reply, {"ok": false, ...} included.

    Raises RequestError (from encode_request) for arguments the daemon would refuse by their
    form, and a ClientError when the daemon cannot be reached or its reply is unreadable."""
    path = Path(path)
    rid = f"{os.getpid()}-{next(_ids)}"
    line = encode_request(verb, id=rid, **args)
    deadline = time.monotonic() + timeout_s
    with _connect(path, timeout_s) as sock:
        try:
            sock.sendall(line)
        except TimeoutError:
            raise DaemonTimeout(f"sdc-hil daemon at {path} did not take the request in "
                                "time") from None
        except OSError as exc:
            raise DaemonUnavailable(f"connection to {path} failed: {exc}") from exc
        raw = _read_line(sock, path, deadline)
    try:
        reply = parse_reply(raw)
    except ReplyError as exc:
        raise BadReply(f"{path}: {exc}") from exc
    if reply.get("id") not in (rid, None):  # None: refused before its id could be read
        raise BadReply(f"{path}: reply to request {reply.get('id')!r}, expected {rid!r}")
    return reply
