"""Typed errors of stbtools.

The library raises these; only the CLI turns them into messages and exit codes. Every error that
concerns a file carries that file's path, so the user sees one line naming the file and the problem.
"""

from __future__ import annotations

from pathlib import Path


class StbError(Exception):
    """Base class of every error stbtools raises on purpose."""

    exit_code = 2

    def __init__(self, message: str, path: str | Path | None = None):
        super().__init__(message)
        self.message = message
        self.path = None if path is None else Path(path)

    def __str__(self) -> str:
        return f"{self.path}: {self.message}" if self.path is not None else self.message


class InputError(StbError):
    """An input file or array is missing, unreadable, malformed or physically implausible."""


class ConfigError(StbError):
    """A configuration value or option is invalid."""


class OutputConflictError(StbError):
    """An output folder holds results made from other inputs or another configuration."""


class BatchIncompleteError(StbError):
    """A batch ended with samples not done (its Dask cluster lost every worker): what was done is
    recorded, and running the same command again resumes."""

    exit_code = 1


class MissingDependencyError(StbError):
    """An optional dependency is not installed; the message names the extra to install."""

    def __init__(self, module: str, extra: str):
        super().__init__(f"this needs the optional package '{module}': pip install 'stbtools[{extra}]'")
        self.module = module
        self.extra = extra
