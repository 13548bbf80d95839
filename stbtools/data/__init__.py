"""Data shipped with the package, found with :mod:`importlib.resources` so that a wheel installed
with pip carries it: the CAD templates (``cad/``, how each was made: ``cad/README.md``), the
Jinja templates of the report and the label review sheet (``templates/``), the learned
completion's weights (``weights/``) and the Unitree Z1 model (``z1.urdf``).

``cad/`` and ``templates/`` live at the top of the source tree; pyproject.toml maps them into this
package, so a wheel holds them here and a source checkout (an editable install, or the tree on
``PYTHONPATH``) reads them from the top level."""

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


# Folders a wheel holds in this package and a source checkout at its top level.
_TOP_LEVEL = ("cad", "templates")


def data_path(*parts: str) -> Path:
    """The path of a shipped file, e.g. ``data_path("weights", "posenet.pt")``."""
    root = resources.files(__name__)
    path = root.joinpath(*parts)
    if parts and parts[0] in _TOP_LEVEL and not root.joinpath(parts[0]).is_dir():
        home = Path(__file__).resolve().parents[2] / parts[0]  # not installed from a wheel: the checkout's
        if not home.is_dir():
            raise InputError(f"stbtools' shipped {parts[0]}/ folder is missing (reinstall stbtools)", home)
        path = home.joinpath(*parts[1:])
    if not isinstance(path, Path):  # pip installs packages unzipped; a zipapp would not have paths
        raise InputError(f"stbtools' data is not on the file system ({path}); install stbtools unzipped")
    return path


def shipped_weights() -> Path:
    """The learned completion's shipped weights file."""
    return data_path("weights", "posenet.pt")


def labelling_prior_weights() -> Path:
    """The weights ``annotate align --prior learned`` completes with: trained on the published
    labels alone, whose canonical shape the labellers' template fits best (weights/README.md)."""
    return data_path("weights", "labels", "posenet.pt")


def template_path(template: str | Path) -> Path:
    """A template file, or the shipped template of that name (:data:`CAD_TEMPLATES`)."""
    name = str(template)
    if name in CAD_TEMPLATES and not Path(name).exists():
        return data_path("cad", CAD_TEMPLATES[name])
    path = Path(template)
    if not path.is_file():
        raise InputError(f"no such template file (the shipped ones are named {', '.join(CAD_TEMPLATES)})", path)
    return path
