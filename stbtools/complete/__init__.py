"""Completion of partial berry clouds: one module per method behind one registry.

Every method maps a partial cloud, (n, 3) float64 metres in the camera frame (camera at the
origin), to a complete one, (m, 3) float64 metres. ``make_completer(name)`` builds one;
``METHODS`` lists them, most accurate first (the first is the default).
"""

from __future__ import annotations

import importlib
from typing import Protocol

import numpy as np

from stbtools.errors import ConfigError


class Completer(Protocol):
    """What every completion method provides."""

    name: str

    def complete(self, partials: list[np.ndarray]) -> list[np.ndarray]:
        """Complete each (n_i, 3) partial into an (m_i, 3) cloud, metres, camera frame."""
        ...


# name -> (module, class); imported on demand so that torch loads only for the learned method.
METHODS: dict[str, tuple[str, str]] = {
    "learned": ("stbtools.complete.learned", "Learned"),
    "template": ("stbtools.complete.template", "TemplateFit"),
    "ellipsoid": ("stbtools.complete.geometric", "EllipsoidFit"),
    "mirror": ("stbtools.complete.geometric", "Mirror"),
    "none": ("stbtools.complete.geometric", "PartialOnly"),
}


def make_completer(name: str, **options) -> Completer:
    """The completion method ``name`` (see ``METHODS``), built with its options."""
    if name not in METHODS:
        raise ConfigError(f"unknown completion method '{name}' (known: {', '.join(METHODS)})")
    module, cls = METHODS[name]
    return getattr(importlib.import_module(module), cls)(**options)
