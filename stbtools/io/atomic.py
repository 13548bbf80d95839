"""Atomic file writes (a killed run never leaves a half-written output), and the strict JSON
reader every format of the project's own uses.

Every writer in stbtools goes through :func:`atomic_write`, which writes a temporary file in the
destination folder and renames it into place (``os.replace`` is atomic on POSIX file systems).
That protects against a killed run; against a power cut it would take an fsync per file, which
costs more than writing a synthetic scene, so it is not done. Temporary names start with
:data:`TEMP_PREFIX`, so that the leftovers of a killed run can be told from a user's own files.

Inside :func:`owned_tree` (a batch runs its samples there) a write into the output folder is
refused when it would pass through a link, replace a link, or replace a file that no stbtools
run wrote there: the folder is a tree stbtools owns, and nothing outside it is written. Each such
write is noted in the folder's :data:`JOURNAL` before it lands, so that a file whose sample was
killed before the batch log recorded it is still known as stbtools' own.
"""

from __future__ import annotations

import contextvars
import io
import json
import os
import stat
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

from stbtools.errors import InputError, OutputConflictError

TEMP_PREFIX = ".stbtools-tmp."
JOURNAL = ".stbtools-written"  # one relative path a line, appended before each write lands


def journal_files(root: str | Path) -> set[str]:
    """The files the journal of the output folder ``root`` lists (none when it has no journal)."""
    path = Path(root) / JOURNAL
    if not path.is_file() or path.is_symlink():
        return set()
    try:
        return {line for line in path.read_text(errors="replace").splitlines() if line}
    except OSError:
        return set()


class _Tree:
    """An output folder and the files (relative paths) stbtools wrote there."""

    def __init__(self, root: Path, files: Iterable[str], reserved: Iterable[str] = ()):
        self.root = Path(os.path.abspath(root))
        self.files = set(files)
        self.reserved = set(reserved)  # the folder's bookkeeping: no sample's output may take its name
        self.new: list[str] = []  # written inside the block, in order

    def relative(self, path: Path) -> str | None:
        """``path`` relative to the root, or None when it is outside."""
        try:
            return Path(os.path.abspath(path)).relative_to(self.root).as_posix()
        except ValueError:
            return None

    def check(self, path: Path) -> str | None:
        """Refuse a write to ``path`` that would leave the tree or replace what is not ours."""
        relative = self.relative(path)
        if relative is None:
            return None
        if relative in self.reserved:
            raise OutputConflictError(
                f"{relative!r} is this folder's own bookkeeping, and no sample's output may take its name; rename the"
                " sample",
                self.root,
            )
        check_no_link(self.root, relative)
        target = self.root / relative
        if os.path.lexists(target) and relative not in self.files:
            raise OutputConflictError(
                f"{relative!r} is already there and no stbtools run wrote it (it is not in the batch log); "
                "move it away",
                self.root,
            )
        return relative


_tree: contextvars.ContextVar[_Tree | None] = contextvars.ContextVar("owned_tree", default=None)


def check_no_link(root: Path, relative: str) -> None:
    """:class:`OutputConflictError` when ``root / relative``, or a folder on the way to it below
    ``root``, is a symbolic link: stbtools neither writes nor deletes through a link."""
    path = Path(root)
    for part in Path(relative).parts:
        path = path / part
        if path.is_symlink():
            raise OutputConflictError(
                f"{os.fspath(path.relative_to(root))!r} is a link; stbtools writes and deletes nothing through a "
                "link in its output folder (replace it with a folder or remove it)",
                root,
            )
        if not path.is_dir():
            return


@contextmanager
def owned_tree(root: str | Path, files: Iterable[str], reserved: Iterable[str] = ()) -> Iterator[list[str]]:
    """Inside the block every :func:`atomic_write` below ``root`` is checked (module docstring);
    ``files`` are those stbtools wrote there, and each write adds its own; ``reserved`` (the
    folder's manifest and log) are written by no one inside it. Yields the list of the
    files written inside the block (relative paths), filled as they are written."""
    tree = _Tree(Path(root), files, reserved)
    token = _tree.set(tree)
    try:
        yield tree.new
    finally:
        _tree.reset(token)


@contextmanager
def atomic_write(path: str | Path, mode: str = "wb", suffix: str = ".tmp") -> Iterator[IO[Any]]:
    """Open a temporary file next to ``path``; on success rename it to ``path``, on error delete it.

    ``suffix`` names the temporary file, for writers that pick the format by extension and write
    to the name themselves (``handle.name``).
    """
    path = Path(path)
    tree = _tree.get()
    relative = None if tree is None else tree.check(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f"{TEMP_PREFIX}{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        with open(tmp, mode) as handle:  # by name, so that handle.name is the temporary path
            yield handle
        os.chmod(tmp, 0o644)  # mkstemp makes files private; outputs are for everyone to read
        if tree is not None and relative is not None and relative not in tree.files:
            # Before the rename: a run killed after it still knows the file as its own.
            with open(tree.root / JOURNAL, "a") as journal:  # one short O_APPEND write: never torn
                journal.write(relative + "\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    if tree is not None and relative is not None and relative not in tree.new:
        tree.files.add(relative)
        tree.new.append(relative)


def write_bytes(path: str | Path, data: bytes) -> None:
    with atomic_write(path) as handle:
        handle.write(data)


def write_json(path: str | Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON with sorted keys, so equal content gives equal bytes."""
    write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


# Larger is no input of this project's (a cloud of a hundred million points is 1.2 GiB of float32).
MAX_FILE_BYTES = 4 << 30


@contextmanager
def open_regular(path: str | Path, limit: int = MAX_FILE_BYTES) -> Iterator[io.BufferedReader]:
    """``path`` opened for binary reading, which every input goes through: it must be a regular
    file (a FIFO or a device would block or never end; it is opened without blocking and judged by
    ``fstat`` of what was opened, so a swap after a check cannot slip one in) of at most ``limit``
    bytes; :class:`InputError` naming it otherwise, and when it is missing or cannot be opened."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except FileNotFoundError:
        raise InputError("no such file", path) from None
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror or exc}", path) from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise InputError("not a regular file (a folder, FIFO or device)", path)
        if info.st_size > limit:
            raise InputError(f"a file of {info.st_size} bytes is larger than any this reads (at most {limit})", path)
        os.set_blocking(fd, True)
        handle = os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise
    with handle:
        yield handle


def read_regular_file(path: str | Path, limit: int = MAX_FILE_BYTES) -> bytes:
    """The bytes of ``path``, opened by :func:`open_regular` (a regular file of at most ``limit``
    bytes); :class:`InputError` naming it otherwise or when it cannot be read."""
    path = Path(path)
    with open_regular(path, limit) as handle:
        try:
            data = handle.read(os.fstat(handle.fileno()).st_size)  # read(n) allocates n bytes up front
            grown = handle.read(1)
        except OSError as exc:
            raise InputError(f"cannot read: {exc.strerror or exc}", path) from None
    if grown:
        raise InputError("grew while it was read (another program is writing it?)", path)
    return data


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
        return json.loads(read_regular_file(path, MAX_JSON_BYTES).decode("utf-8"), parse_constant=_refuse_constant)
    except UnicodeDecodeError:
        raise InputError("not UTF-8 text", path) from None
    except json.JSONDecodeError as exc:
        raise InputError(f"malformed JSON: {exc.msg} at line {exc.lineno}", path) from None
    except ValueError as exc:
        raise InputError(f"malformed JSON: {exc}", path) from None
    except RecursionError:
        raise InputError("malformed JSON: nested too deeply", path) from None
