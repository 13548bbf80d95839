"""Atomic file writes: a killed run never leaves a half-written output.

Every writer in stbtools goes through :func:`atomic_write`, which writes a temporary file in the
destination folder and renames it into place (``os.replace`` is atomic on POSIX file systems).
That protects against a killed run; against a power cut it would take an fsync per file, which
costs more than writing a synthetic scene, so it is not done.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any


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
