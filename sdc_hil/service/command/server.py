"""The daemon's command socket: JSON lines over a Unix socket, on the control loop's event loop.

The 1 kHz loop shares this event loop, so no client may hold it: every piece of a client's
work (a request answered, a hang-up) waits for the loop's idle time (runtime/idle.py), between a
cycle's torque write and shortly before the next wake, and for enough of it to fit the longest
piece lately, so it delays no cycle. Requests are read in chunks into a buffer bounded by
max_line, one request is answered per event-loop iteration and at most rate_per_s a second per
client, a connection is closed after max_bad malformed ones, replies are written without
awaiting drain, and a client whose unread replies pass write_buffer_limit is dropped rather
than waited for. A line without its newline idle_timeout_s after its first byte is taken as
abandoned. Past max_clients a client that has sent nothing for evict_after_s is closed to
make room. Failing that, the newcomer is still read, for one request: `stop` and `disable`
(SAFETY_VERBS) are carried out, anything else is refused ("too many clients"), then it is
closed. So whatever the other clients do, an operator's stop gets through. At most another
max_clients such connections are read at a time; past that the one waiting longest for its
line is dropped, so a flood of silent connects cannot hold them either.

The socket file is chmod/chowned between bind() and listen(): until listen() every connect() is
refused, so nobody connects while the file still has the umask's mode and our group (os.umask
would do it too, but it is process-wide and would race with files the CAN and emulator
threads create).

The handler executes a valid Request and returns the reply's fields. To refuse, it returns
{"ok": False, "error": reason} or raises SdcError (logged as a warning); any other exception
is a bug: logged with its traceback and replied as an internal error, the server goes on.
"""

from __future__ import annotations

import asyncio
import contextlib
import grp
import logging
import os
import pwd
import socket
import stat
import struct
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, replace
from pathlib import Path
from types import TracebackType
from typing import Any

from sdc_hil.errors import SdcError
from sdc_hil.runtime.idle import IdleTime

from .wire import (
    MAX_LINE,
    Peer,
    Request,
    RequestError,
    decode_line,
    encode_reply,
    error_reply,
    request_from,
    request_id,
)

log = logging.getLogger(__name__)
COST_HALF_LIFE_S = 0.5  # how fast the learnt cost of a piece of work is forgotten
LISTEN_QUEUE = 128  # connections the kernel holds for us before refusing more
SAFETY_VERBS = ("stop", "disable")  # taken from a client past max_clients too
Handler = Callable[[Request], Awaitable[dict[str, Any]]]
_UCRED = struct.Struct("3i")  # struct ucred: pid, uid, gid


class CommandSocketError(SdcError, OSError):
    """The command socket cannot be set up (path, user, group, another daemon)."""


def _resolve(who: str | int | None, kind: str) -> int:
    """A uid or gid from a name or a number; -1 (leave as is) for None."""
    if who is None:
        return -1
    if isinstance(who, int):
        return who
    try:
        return pwd.getpwnam(who).pw_uid if kind == "user" else grp.getgrnam(who).gr_gid
    except KeyError:
        raise CommandSocketError(f"unknown {kind} {who!r} for the command socket") from None


def _peer(sock: socket.socket | None) -> Peer | None:
    if sock is None:
        return None
    try:
        return Peer(*_UCRED.unpack(sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED,
                                                   _UCRED.size)))
    except OSError:
        return None


@dataclass
class _Client:
    peer: Peer | None
    bad: int = 0  # malformed requests so far
    tokens: float = 0.0  # requests it may make now (a token bucket, refilled at the rate)
    stamp: float = 0.0  # when tokens was last refilled, time.monotonic()
    active: float = 0.0  # when it connected, last sent a byte or was answered (monotonic)

    @property
    def who(self) -> str:
        p = self.peer
        return f"pid {p.pid} uid {p.uid} gid {p.gid}" if p else "unknown peer"


def check_access(mode: int, owner: str | int | None) -> int:
    """Whoever may connect may move the joint: a mode that lets every local user in is
    refused, and so is an owner other than the daemon's own user (the owner may chmod the
    socket open). Access for others is the group's. The owner's uid (-1: leave) for chown."""
    if not 0 <= mode <= 0o777:
        raise CommandSocketError(f"command socket mode {mode:o} is not a permission mode")
    if mode & 0o007:
        raise CommandSocketError(
            f"command socket mode {mode:04o} lets every local user command the joint: refused "
            "(0660 with `group:` gives access to that group's members)")
    uid = _resolve(owner, "user")
    if uid not in (-1, os.geteuid()):
        raise CommandSocketError(
            f"command socket owner {owner!r} is not the daemon's user (uid {os.geteuid()}): "
            "refused, its owner could open it to everyone; give access with `group:`")
    return uid


def check_socket(path: str | Path, owner: str | int | None = None,
                 group: str | int | None = None, mode: int = 0o660) -> tuple[int, int]:
    """What start() needs before it binds, as (uid, gid) for chown (-1: leave): the directory,
    the mode, owner and group (check_access), and the path free (a stale socket removed). The
    daemon calls it before it opens anything else, so a refused start touches none of a running
    daemon's files."""
    path = Path(path)
    if not path.parent.is_dir():
        raise CommandSocketError(f"directory {path.parent} for the command socket does not "
                                 "exist (under systemd, RuntimeDirectory=sdc-hil creates it)")
    uid, gid = check_access(mode, owner), _resolve(group, "group")
    _claim(path)
    return uid, gid


def _claim(path: Path) -> None:
    """Remove a stale socket file left by a crashed daemon; refuse a live one or a non-socket."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    if not stat.S_ISSOCK(st.st_mode):
        raise CommandSocketError(f"{path} exists and is not a socket: not replacing it")
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.settimeout(1.0)
    try:
        probe.connect(str(path))
    except ConnectionRefusedError:
        log.info("removing stale command socket %s: nobody answers on it", path)
        os.unlink(path)
        return
    except OSError as exc:
        raise CommandSocketError(f"cannot tell whether {path} is in use: {exc}") from exc
    finally:
        probe.close()
    raise CommandSocketError(f"another sdc-hil daemon is listening on {path}")


class CommandServer:
    def __init__(self, path: str | Path, handler: Handler, *, mode: int = 0o660,
                 owner: str | int | None = None, group: str | int | None = None,
                 max_line: int = MAX_LINE, idle_timeout_s: float = 2.0, max_clients: int = 8,
                 write_buffer_limit: int = 64 * 1024, rate_per_s: float = 100.0,
                 burst: int = 20, max_bad: int = 10, evict_after_s: float = 10.0,
                 loop_idle: IdleTime | None = None) -> None:
        self.path = Path(path)
        self.loop_idle = loop_idle or IdleTime()  # the default: no loop to wait for
        self._cost_ns, self._cost_at = 0, 0.0  # the longest piece of work lately, and when
        self._refused, self._refused_logged = 0, 0.0  # over max_clients, and the last warning
        self.handler = handler
        self.mode, self.owner, self.group = mode, owner, group
        self.max_line = max_line
        self.idle_timeout_s = idle_timeout_s
        self.max_clients = max_clients
        self.write_buffer_limit = write_buffer_limit
        self.rate_per_s, self.burst, self.max_bad = rate_per_s, burst, max_bad
        self.evict_after_s = evict_after_s
        self._server: asyncio.Server | None = None
        self._inode: int | None = None
        self._clients: dict[asyncio.StreamWriter, tuple[asyncio.Task[Any], _Client]] = {}
        # Past max_clients: connections read for one safety request, oldest first.
        self._overflow: dict[asyncio.StreamWriter, float] = {}

    async def __aenter__(self) -> CommandServer:
        await self.start()
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None,
                        exc: BaseException | None, tb: TracebackType | None) -> None:
        await self.close()

    async def start(self) -> None:
        uid, gid = check_socket(self.path, self.owner, self.group, self.mode)
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            try:
                sock.bind(str(self.path))
                self._inode = os.stat(self.path).st_ino
                os.chmod(self.path, self.mode)  # before listen(): see the module docstring
                if uid != -1 or gid != -1:
                    os.chown(self.path, uid, gid)
                sock.listen()
                sock.setblocking(False)
                # backlog: asyncio accepts up to this many per wakeup, on the loop's time. It
                # also listen()s with it; the kernel's queue is set back to the usual length
                # after, so a connect flood does not make the operator's CLI fail at once.
                self._server = await asyncio.start_unix_server(
                    self._client, sock=sock, limit=self.max_line, backlog=self.max_clients)
                sock.listen(LISTEN_QUEUE)
            except OSError as exc:
                raise CommandSocketError(f"command socket {self.path}: {exc}") from exc
        except BaseException:
            sock.close()
            self._unlink()
            raise
        st = os.stat(self.path)
        log.info("command socket %s (mode %o, uid %d, gid %d)", self.path,
                 stat.S_IMODE(st.st_mode), st.st_uid, st.st_gid)

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
        tasks = [task for task, _ in self._clients.values()]
        for writer in list(self._clients):
            writer.transport.abort()  # its task sees end of file and returns
        if tasks:
            # A request being executed is given a moment to finish rather than cut short.
            _, stuck = await asyncio.wait(tasks, timeout=1.0)
            for task in stuck:  # in the handler still
                task.cancel()
            await asyncio.gather(*stuck, return_exceptions=True)
        if self._server is not None:
            await self._server.wait_closed()
            self._server = None
        self._unlink()

    def _unlink(self) -> None:
        """Remove our socket file, not one a newer daemon has bound at the same path since."""
        with contextlib.suppress(OSError):
            if self._inode is not None and os.stat(self.path).st_ino == self._inode:
                os.unlink(self.path)
        self._inode = None

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        now = time.monotonic()
        client = _Client(_peer(writer.get_extra_info("socket")), tokens=self.burst, stamp=now,
                         active=now)
        live = {w: c for w, (_, c) in self._clients.items()
                if not w.transport.is_closing() and w not in self._overflow}
        task = asyncio.current_task()
        assert task is not None  # start_unix_server runs us as a task
        if len(live) >= self.max_clients and not self._evict_idle(live, now):
            await self._overflowing(reader, writer, client, task)
            return
        self._clients[writer] = task, client
        log.debug("client connected: %s", client.who)
        try:
            await self._serve(reader, writer, client)
        except ConnectionError as exc:
            log.debug("client %s: %s", client.who, exc)
        except asyncio.CancelledError:
            # By close(), for a handler that would not finish. Not re-raised: 3.11's streams
            # would log the connection's cancelled task as an error.
            log.warning("%s: its request was cancelled at close", client.who)
        finally:
            del self._clients[writer]  # (an evicted one is still there until now)
            if not writer.transport.is_closing():
                self._close(writer)
            if client.bad > 1:
                log.warning("%s sent %d bad requests in all", client.who, client.bad)
            log.debug("client disconnected: %s", client.who)

    def _evict_idle(self, live: dict[asyncio.StreamWriter, _Client], now: float) -> bool:
        """Make room by closing the client idle longest, if for evict_after_s: connections
        that only sit there cannot lock the operator's `stop` out. (An evicted one stays in
        _clients until its task ends; its transport is closing meanwhile, so it is not live.)"""
        writer, client = min(live.items(), key=lambda item: item[1].active)
        if now - client.active < self.evict_after_s:
            return False
        log.warning("%s: closed after %.1f s without a request, to make room for another "
                    "client", client.who, now - client.active)
        self._hang_up(writer, error_reply(None, f"closed after {self.evict_after_s:g} s idle "
                                          f"to make room ({self.max_clients} clients at most)"))
        writer.transport.abort()  # its task sees end of file and leaves _clients
        return True

    async def _overflowing(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                           client: _Client, task: asyncio.Task[Any]) -> None:
        """Past max_clients: one request read (within idle_timeout_s of the connect) and carried
        out if it is a safety verb, else refused; then the connection is closed."""
        if len(self._overflow) >= self.max_clients:  # a flood: the longest waiting goes
            oldest = min(self._overflow, key=self._overflow.__getitem__)
            del self._overflow[oldest]
            oldest.transport.abort()
        self._overflow[writer] = time.monotonic()
        self._clients[writer] = task, client  # for close(); not live: never counted as one
        try:
            line = await self._first_line(reader)
            if writer.transport.is_closing():
                return
            if line is None or self._verb(line) not in SAFETY_VERBS:
                self._refuse_at_once(writer, client)
                return
            await self._pace(client)
            began = await self._turn()
            if not writer.transport.is_closing():
                self._send(writer, await self._answer(line, client), client)
            self._took(began)
        except ConnectionError as exc:
            log.debug("client %s: %s", client.who, exc)
        except asyncio.CancelledError:
            log.warning("%s: its request was cancelled at close", client.who)
        finally:
            self._overflow.pop(writer, None)
            self._clients.pop(writer, None)
            if not writer.transport.is_closing():
                self._close(writer)

    async def _first_line(self, reader: asyncio.StreamReader) -> bytes | None:
        """A connection's first line, None if it does not come whole within idle_timeout_s."""
        buf = bytearray()
        try:
            async with asyncio.timeout(self.idle_timeout_s):
                while b"\n" not in buf and len(buf) < self.max_line:
                    chunk = await reader.read(self.max_line)
                    if not chunk:
                        return None
                    buf += chunk
        except TimeoutError:
            return None
        end = buf.find(b"\n")
        return bytes(buf[:end + 1]) if 0 <= end < self.max_line else None

    @staticmethod
    def _verb(line: bytes) -> object:
        try:
            obj = decode_line(line)
        except RequestError:
            return None
        return obj.get("cmd") if isinstance(obj, dict) else None

    def _refuse_at_once(self, writer: asyncio.StreamWriter, client: _Client) -> None:
        """Over max_clients, not a safety verb: no waiting for idle time (a flood of connects
        would pile up), a canned reply, and one warning a second at most."""
        self._refused += 1
        now = time.monotonic()
        if now - self._refused_logged >= 1.0:
            log.warning("refused %s and %d more since the last warning: already %d clients",
                        client.who, self._refused - 1, self.max_clients)
            self._refused, self._refused_logged = 0, now
        self._hang_up(writer, error_reply(
            None, f"too many clients ({self.max_clients}): only "
            f"{' and '.join(SAFETY_VERBS)} are taken now; try again later"))

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                     client: _Client) -> None:
        loop = asyncio.get_running_loop()
        buf = bytearray()
        due: float | None = None  # when the line begun in buf must be complete (loop.time())
        while True:
            # Reading is not gated: a chunk costs little, and a flood waits in the socket
            # buffer once the stream's is full, since requests are taken at their pace.
            end = buf.find(b"\n")
            if end < 0 and len(buf) < self.max_line:
                try:
                    # Only a started line has a deadline: an idle connection may stay open.
                    async with asyncio.timeout_at(due):
                        chunk = await reader.read(self.max_line)
                except TimeoutError:
                    await self._refuse(
                        writer, client, f"left a request unfinished for {self.idle_timeout_s:g} "
                        "s", f"request not finished by a newline within "
                        f"{self.idle_timeout_s:g} s")
                    return
                if not chunk:
                    return
                client.active = time.monotonic()
                if not buf:
                    due = loop.time() + self.idle_timeout_s
                buf += chunk
                continue
            if end < 0 or end + 1 > self.max_line:
                await self._refuse(writer, client,
                                   f"sent a request larger than {self.max_line} bytes",
                                   f"request larger than {self.max_line} bytes")
                return
            line = bytes(buf[:end + 1])
            del buf[:end + 1]
            due = None
            await self._pace(client)
            began = await self._turn()
            if writer.transport.is_closing():  # gone while it waited: its request is void
                return
            sent = self._send(writer, await self._answer(line, client), client)
            self._took(began)
            if not sent:
                return
            client.active = time.monotonic()  # answered: not idle (for _evict_idle)
            if buf:  # the next line's deadline runs from now, not from before this one
                due = loop.time() + self.idle_timeout_s
            if client.bad >= self.max_bad:
                await self._refuse(writer, client, f"sent {client.bad} bad requests",
                                   f"{client.bad} bad requests: closing")
                return
            await asyncio.sleep(0)  # one request per iteration: a flood cannot hold the loop

    def _need(self) -> int:
        """The idle time a piece of work asks for: the longest piece lately, halved for every
        COST_HALF_LIFE_S since, so one slow piece (a garbage collection in it) is forgotten."""
        age = time.monotonic() - self._cost_at
        return int(self._cost_ns * 0.5 ** (age / COST_HALF_LIFE_S))

    async def _turn(self) -> tuple[int, int]:
        """Wait for idle time in the control loop that fits a piece of work (runtime/idle.py); the
        start of the piece, for _took()."""
        await self.loop_idle.wait(self._need())
        return self.loop_idle.opened, time.thread_time_ns()

    def _took(self, began: tuple[int, int]) -> None:
        """Learn a piece's cost (thread CPU time; a preemption is not the piece's). Not from a
        piece that spanned a cycle (its handler waited for the loop): that was the loop's."""
        opened, cpu = began
        took = time.thread_time_ns() - cpu
        if opened == self.loop_idle.opened and took >= self._need():
            self._cost_ns, self._cost_at = took, time.monotonic()

    async def _refuse(self, writer: asyncio.StreamWriter, client: _Client, what: str,
                      reason: str) -> None:
        """Hang up on a client that did `what`, telling it `reason`."""
        began = await self._turn()
        log.warning("%s %s: closing", client.who, what)
        self._hang_up(writer, error_reply(None, reason))
        self._took(began)

    async def _pace(self, client: _Client) -> None:
        """At most rate_per_s requests a second per client (bursts of `burst`): a flood waits
        in its own socket buffer (the stream stops reading) instead of in the loop's time."""
        now = time.monotonic()
        client.tokens = min(self.burst, client.tokens + (now - client.stamp) * self.rate_per_s)
        client.stamp = now
        if client.tokens < 1.0:
            await asyncio.sleep((1.0 - client.tokens) / self.rate_per_s)
            client.tokens, client.stamp = 1.0, time.monotonic()
        client.tokens -= 1.0

    async def _answer(self, line: bytes, client: _Client) -> bytes:
        obj: object = None
        try:
            obj = decode_line(line)
            request = replace(request_from(obj), peer=client.peer)
        except RequestError as exc:
            client.bad += 1
            # The first one in full; a flood of them is summed up at disconnect.
            log.log(logging.WARNING if client.bad == 1 else logging.DEBUG,
                    "bad request from %s: %s", client.who, exc)
            return error_reply(request_id(obj), str(exc))
        log.log(logging.DEBUG if request.verb == "status" else logging.INFO,
                "%s from %s: %s", request.verb, client.who, request.args)
        opened = self.loop_idle.opened
        outcome: dict[str, Any] | BaseException
        try:
            outcome = await self.handler(request)
        except Exception as exc:  # noqa: BLE001 - replied and logged below
            outcome = exc
        if self.loop_idle.opened != opened:  # it waited across a cycle: wait for idle again
            await self.loop_idle.wait(self._need())
        if isinstance(outcome, SdcError):
            log.warning("%s from %s refused: %s", request.verb, client.who, outcome)
            return error_reply(request.id, str(outcome))
        if isinstance(outcome, BaseException):
            log.error("%s from %s failed", request.verb, client.who, exc_info=outcome)
            return error_reply(request.id, f"internal error in {request.verb}: "
                               f"{type(outcome).__name__}: {outcome}")
        return encode_reply({"id": request.id, "ok": True, **outcome})

    def _send(self, writer: asyncio.StreamWriter, data: bytes, client: _Client) -> bool:
        """Queue a reply; drop the client instead of waiting when it does not read them."""
        transport = writer.transport
        if transport.is_closing():
            return False
        writer.write(data)
        if transport.get_write_buffer_size() > self.write_buffer_limit:
            log.warning("%s does not read its replies (%d bytes queued): dropped", client.who,
                        transport.get_write_buffer_size())
            transport.abort()
            return False
        return True

    def _hang_up(self, writer: asyncio.StreamWriter, reason: bytes) -> None:
        writer.write(reason)
        self._close(writer)

    def _close(self, writer: asyncio.StreamWriter) -> None:
        """Close after what is queued has gone; aborted if the client never takes it."""
        writer.close()
        asyncio.get_running_loop().call_later(self.idle_timeout_s, writer.transport.abort)
