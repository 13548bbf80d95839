"""Atomic file writes (a killed run never leaves a half-written output), and the strict JSON
reader every format of the project's own uses.

Every writer in stbtools goes through :func:`atomic_write`, which writes a temporary file in the
destination folder and renames it into place (``os.replace`` is atomic on POSIX file systems).
That protects against a killed run; against a power cut it would take an fsync per file, which
costs more than writing a synthetic scene, so it is not done.
"""

from __future__ import annotations

import json
import os
import stat
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

from stbtools.errors import InputError


@contextmanager
def atomic_write(path: str | Path, mode: str = "wb", suffix: str = ".tmp") -> Iterator[IO[Any]]:
    """Open a temporary file next to ``path``; on success rename it to ``path``, on error delete it.

    ``suffix`` names the temporary file, for writers that pick the format by extension and write
    to the name themselves (``handle.name``).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        with open(tmp, mode) as handle:  # by name, so that handle.name is the temporary path
            yield handle
        os.chmod(tmp, 0o644)  # mkstemp makes files private; outputs are for everyone to read
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_bytes(path: str | Path, data: bytes) -> None:
    with atomic_write(path) as handle:
        handle.write(data)


def write_json(path: str | Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON with sorted keys, so equal content gives equal bytes."""
    write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def read_regular_file(path: str | Path) -> bytes:
    """The bytes of ``path``, which must be a regular file: reading a FIFO or a device would block
    or never end, so those are refused from ``stat`` alone."""
    path = Path(path)
    try:
        if not stat.S_ISREG(path.stat().st_mode):
            raise InputError("not a regular file (a folder, FIFO or device)", path)
        return path.read_bytes()
    except FileNotFoundError:
        raise InputError("no such file", path) from None
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror or exc}", path) from None


# Larger JSON is no file of this project's (a scene, a manifest, a COCO file of a few thousand frames).
MAX_JSON_BYTES = 1 << 30


def _refuse_constant(name: str) -> float:
    raise ValueError(f"{name} is not a JSON number")


def read_json(path: str | Path) -> Any:
    """The parsed JSON of ``path``; :class:`InputError` naming it for anything else: a missing
    file, a folder, FIFO or device (never read, so never blocks), one over 1 GiB, bytes that are
    not UTF-8, malformed or too deeply nested JSON, and NaN or Infinity (not JSON numbers)."""
    path = Path(path)
    try:
        if path.is_file() and path.stat().st_size > MAX_JSON_BYTES:
            raise InputError(f"a JSON file of {path.stat().st_size} bytes is larger than any this reads", path)
        return json.loads(read_regular_file(path).decode("utf-8"), parse_constant=_refuse_constant)
    except UnicodeDecodeError:
        raise InputError("not UTF-8 text", path) from None
    except json.JSONDecodeError as exc:
        raise InputError(f"malformed JSON: {exc.msg} at line {exc.lineno}", path) from None
    except ValueError as exc:
        raise InputError(f"malformed JSON: {exc}", path) from None
    except RecursionError:
        raise InputError("malformed JSON: nested too deeply", path) from None
