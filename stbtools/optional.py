"""Optional dependencies: import them by name, and say which extra installs a missing one."""

from __future__ import annotations

import importlib
from types import ModuleType

from stbtools.errors import MissingDependencyError


def require(module: str, extra: str) -> ModuleType:
    """Import ``module`` or raise :class:`MissingDependencyError` naming ``stbtools[extra]``."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise MissingDependencyError(module, extra) from None
