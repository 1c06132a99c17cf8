"""Every file sdc-hil reads or writes goes through here. Reads are bounded: regular files only
(a FIFO, a device like /dev/zero or a directory is refused, and the open never blocks), at most
a given size. Writes are atomic: a reader sees the old file or the new one, never half of one,
and only a regular file is ever replaced. And strict JSON values, for these files and the
command socket."""

from __future__ import annotations

import contextlib
import json
import math
import os
import stat
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from .errors import ConfigError, FileError

MAX_TEXT_BYTES = 1024 * 1024  # a configuration, scenario, rig, limits or calibration file
_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"),
          (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
          (stat.S_ISSOCK, "a socket"))


def _kind(mode: int) -> str:
    return next((name for test, name in _KINDS if test(mode)), "not a regular file")


def read_bytes_bounded(path: str | Path, max_bytes: int = MAX_TEXT_BYTES,
                       opened: Callable[[int], None] | None = None) -> bytes:
    """The whole of the regular file `path`, at most `max_bytes`; else ConfigError(path, "",
    reason). The reason never echoes the file's contents (the daemon reads paths its clients
    name). `opened(fd)`, if given, checks what was opened before it is read (and raises)."""
    source = str(path)
    try:
        # O_NONBLOCK: opening a FIFO must not wait for a writer (it is refused just below).
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    except FileNotFoundError:
        raise ConfigError(source, "", "file not found") from None
    except OSError as exc:
        raise ConfigError(source, "", f"cannot open: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(source, "", f"not a regular file ({_kind(st.st_mode)})")
        if opened is not None:
            opened(fd)
        if st.st_size > max_bytes:
            raise ConfigError(source, "", f"larger than {max_bytes} bytes")
        chunks, size = [], 0
        while chunk := os.read(fd, min(max_bytes + 1 - size, 1 << 20)):
            chunks.append(chunk)
            size += len(chunk)
            if size > max_bytes:  # grown since the fstat, or a /proc file that never ends
                raise ConfigError(source, "", f"larger than {max_bytes} bytes")
        return b"".join(chunks)
    except OSError as exc:
        raise ConfigError(source, "", f"cannot read: {exc.strerror or exc}") from None
    finally:
        os.close(fd)


def read_text_bounded(path: str | Path, max_bytes: int = MAX_TEXT_BYTES,
                      opened: Callable[[int], None] | None = None) -> str:
    """read_bytes_bounded as UTF-8 text; a leading byte-order mark (Excel's "CSV UTF-8",
    Notepad) is dropped."""
    data = read_bytes_bounded(path, max_bytes, opened)
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ConfigError(str(path), "", f"not UTF-8 text (at byte {exc.start})") from None


def check_output_path(path: str | Path) -> Path:
    """`path`, if a file may be written there: nothing there yet, or a regular file (followed
    through a symlink). A FIFO, a device or a directory is refused with FileError."""
    path = Path(path)
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return path
    except OSError as exc:
        raise FileError(f"{path}: cannot write: {exc.strerror or exc}") from None
    if not stat.S_ISREG(mode):
        raise FileError(f"{path}: {_kind(mode)}, not a regular file: refusing to write it")
    return path


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write to a temporary file beside `path`, fsync it, rename it over `path`, fsync the
    directory (so the rename itself survives a power cut). FileError (an OSError too) when
    `path` is not a regular file or cannot be written."""
    path = check_output_path(path)
    try:
        return _write(path, data)
    except FileError:
        raise
    except OSError as exc:
        raise FileError(f"{path}: cannot write: {exc.strerror or exc}") from None


def _write(path: Path, data: bytes) -> Path:
    import tempfile  # here: with shutil, bz2, lzma and random, a fifth of a CLI verb's imports

    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    with contextlib.suppress(OSError):  # not every filesystem lets a directory be fsynced
        dirfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dirfd)
        finally:
            os.close(dirfd)
    return path


def write_text_atomic(path: str | Path, text: str) -> Path:
    return write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path: str | Path, data: Any) -> Path:
    return write_text_atomic(path, json.dumps(data, indent=2, allow_nan=False) + "\n")


def finite_or_null(value: Any) -> Any:
    """`value` with NaN and infinities as None (strict JSON has neither), numpy as Python."""
    # Concrete types before the Mapping ABC and hasattr: every command-socket reply comes
    # through here on the control loop's thread, and those checks on every leaf were most of a
    # status reply's cost.
    if value is None or isinstance(value, (str, int)):
        return value
    if isinstance(value, float):  # numpy's float64 too, made a Python float
        return float(value) if math.isfinite(value) else None
    if isinstance(value, (list, tuple)):
        return [finite_or_null(v) for v in value]
    if isinstance(value, (dict, Mapping)):
        return {k: finite_or_null(v) for k, v in value.items()}
    if hasattr(value, "tolist"):  # numpy scalars and arrays
        return finite_or_null(value.tolist())
    return value
