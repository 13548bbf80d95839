"""Data shipped inside the package, found with :mod:`importlib.resources` so that a wheel installed
with pip carries it: the CAD templates (``cad/``, how each was made: ``cad/README.md``), the
Jinja templates of the report and the label review sheet (``templates/``), the learned
completion's weights (``weights/``) and the Unitree Z1 model (``z1.urdf``)."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from stbtools.errors import InputError

# Shipped CAD templates by name: `--template default` is cad/strawberry_default.ply.
CAD_TEMPLATES = {
    "default": "strawberry_default.ply",
    "calyx": "strawberry_calyx.ply",
    "seed1": "strawberry_seed1.ply",
    "seed2": "strawberry_seed2.obj",
    "long_lean": "strawberry_long_lean.ply",
}


def data_path(*parts: str) -> Path:
    """The path of a shipped file, e.g. ``data_path("weights", "posenet.pt")``."""
    path = resources.files(__name__).joinpath(*parts)
    if not isinstance(path, Path):  # pip installs packages unzipped; a zipapp would not have paths
        raise InputError(f"stbtools' data is not on the file system ({path}); install stbtools unzipped")
    return path


def shipped_weights() -> Path:
    """The learned completion's shipped weights file."""
    return data_path("weights", "posenet.pt")


def template_path(template: str | Path) -> Path:
    """A template file, or the shipped template of that name (:data:`CAD_TEMPLATES`)."""
    name = str(template)
    if name in CAD_TEMPLATES and not Path(name).exists():
        return data_path("cad", CAD_TEMPLATES[name])
    path = Path(template)
    if not path.is_file():
        raise InputError(f"no such template file (the shipped ones are named {', '.join(CAD_TEMPLATES)})", path)
    return path
