"""Atomic file writes: a reader sees the old file or the new one, never half of one. And strict
JSON values, for these files and the command socket."""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write to a temporary file beside `path`, fsync it, rename it over `path`, fsync the
    directory (so the rename itself survives a power cut)."""
    path = Path(path)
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
