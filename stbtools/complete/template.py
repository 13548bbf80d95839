"""Completion by template fit: the annotation stage's alignment, returning the posed template."""

from __future__ import annotations

from pathlib import Path

import numpy as np

import stbtools
from stbtools.align import AlignConfig, align_template, load_template

# The procedural strawberry shipped in cad/ (see cad/README.md for the command that made it).
DEFAULT_TEMPLATE = Path(stbtools.__file__).resolve().parents[1] / "cad" / "strawberry_default.ply"


class TemplateFit:
    """Pose a template (a mesh or a point set, metres) on each partial with
    :func:`stbtools.align.align_template` and return the template's points in that pose."""

    name = "template"

    def __init__(self, template: str | Path = DEFAULT_TEMPLATE, config: AlignConfig = AlignConfig(), seed: int = 0):
        self.template = load_template(template)
        self.config = config
        self.seed = seed

    def complete(self, partials: list[np.ndarray]) -> list[np.ndarray]:
        out = []
        for partial in partials:
            pose = align_template(partial, self.template, self.config, self.seed).transform
            out.append(self.template.points @ pose[:3, :3].T + pose[:3, 3])
        return out
