"""Completion of partial berry clouds: one module per method behind one registry.

Every method maps a partial cloud, (n, 3) float64 metres in the camera frame (camera at the
origin), to a complete one, (m, 3) float64 metres. ``make_completer(CompleteConfig(method))`` builds one;
``METHODS`` lists them, most accurate first (the first is the default).
"""

from __future__ import annotations

import importlib
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Protocol

import numpy as np

from stbtools.config import check_config
from stbtools.errors import ConfigError, StbError
from stbtools.optional import require


class Completer(Protocol):
    """What every completion method provides. One that knows how sure it is also has
    ``complete_with_sigma`` (:func:`complete_with_sigma`)."""

    name: str

    def complete(self, partials: list[np.ndarray]) -> list[np.ndarray]:
        """Complete each (n_i, 3) partial into an (m_i, 3) cloud, metres, camera frame."""
        ...

    def provenance(self) -> dict[str, str]:
        """What the method was built from beyond its config, recorded with its output (the
        learned method: ``weights_sha256``, its weights file's digest); empty for most."""
        ...


def complete_with_sigma(completer: Completer, partials: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray | None]]:
    """Each partial's completion ((m, 3) metres) and its points' calibrated sigma ((m,) mm), or
    None for a method that has no calibrated spread (it says so rather than invent one)."""
    with_sigma = getattr(completer, "complete_with_sigma", None)
    if with_sigma is not None:
        return with_sigma(partials)
    return [(completed, None) for completed in completer.complete(partials)]


Method = Literal["learned", "template", "ellipsoid", "mirror", "none"]
Uncertainty = Literal[
    "auto", "residual_point", "ensemble", "ensemble_point", "residual", "residual_tta", "tta", "mc_dropout", "none"
]


@dataclass(frozen=True)
class MethodSpec:
    """What the registry knows of a method before building it: its class (imported on demand, so
    that torch loads only for the learned method), the :class:`CompleteConfig` file option its
    class takes as a keyword, whether it gives a calibrated per-point sigma (``--uncertainty``),
    and the module it needs with the extra that installs it."""

    module: str
    cls: str
    option: str = ""
    settings: tuple[str, ...] = ()
    """Other :class:`CompleteConfig` fields its class takes as keywords of the same names."""
    sigma: bool = False
    needs: tuple[str, str] | None = None  # (module, extra) for :func:`stbtools.optional.require`


METHODS: dict[Method, MethodSpec] = {
    "learned": MethodSpec("stbtools.complete.learned", "Learned", "weights", sigma=True, needs=("torch", "learn")),
    "template": MethodSpec("stbtools.complete.template", "TemplateFit", "template", settings=("template_scale",)),
    "ellipsoid": MethodSpec("stbtools.complete.geometric", "EllipsoidFit"),
    "mirror": MethodSpec("stbtools.complete.geometric", "Mirror"),
    "none": MethodSpec("stbtools.complete.geometric", "PartialOnly"),
}
assert tuple(METHODS) == typing.get_args(Method)


@dataclass(frozen=True)
class CompleteConfig:
    """The complete stage: the method and what it is built from."""

    method: Method = "learned"
    """Completion method: learned (the default), template, ellipsoid, mirror, or none (the
    partial itself, the floor every method is judged against)."""
    template: str = ""
    """Template of --method template: a shipped one by name (default, calyx, seed1, seed2,
    long_lean) or a mesh or point file in metres; empty: default."""
    template_scale: Literal["fixed", "bounded"] = "fixed"
    """--method template: fixed keeps the template's size (the published labels have no scale);
    bounded lets the fit scale it by 0.85 to 1.15, the berry's size then coming from its points,
    which several fused views pin down: with 3 views bounded scores 1.77 mm CD-L1 at the truth's
    size against 2.43 fixed and 2.51 learned (docs/complete.md, several views)."""
    weights: str = ""
    """Weights file of --method learned (made by `stbtools train`); empty: the shipped weights."""
    gt: str = ""
    """Folder of ground truth for partials that carry none (PLY): <stem>.ply or .npz, to score
    the completions; empty: score only the published-format pairs that carry their own."""
    uncertainty: Uncertainty = "auto"
    """Each completed point's sigma (mm) of --method learned: residual_point (residual, varied
    per point: low on the seen cap, higher on the guessed rest, the silhouette and where on a berry
    points err more), residual
    (how far the partial lies from the completion, one value per berry), tta (the spread over test-time poses),
    residual_tta, mc_dropout (the authors' Monte-Carlo dropout), ensemble (ensemble weights of
    `stbtools train --ensemble`: the members' disagreement at each point), ensemble_point (that with
    residual_point) or none; auto: residual_point for the
    learned method where a calibration exists (the shipped weights', or the one `stbtools train`
    stores beside new weights; residual for weights calibrated before residual_point), none for the others, which have no calibrated spread."""

    def __post_init__(self) -> None:
        check_config(self)
        for method, spec in METHODS.items():
            if spec.option and getattr(self, spec.option) and self.method != method:
                raise ConfigError(f"--{spec.option} is an option of --method {method}, not of --method {self.method}")
            for name in spec.settings:
                if self.method != method and getattr(self, name) != type(self).__dataclass_fields__[name].default:
                    option = name.replace("_", "-")
                    raise ConfigError(f"--{option} is an option of --method {method}, not of --method {self.method}")
        if self.uncertainty not in ("auto", "none") and not METHODS[self.method].sigma:
            takes = ", ".join(m for m, spec in METHODS.items() if spec.sigma)
            raise ConfigError(f"--uncertainty {self.uncertainty} is an option of --method {takes} only")

    def uncertainty_method(self) -> str | None:
        """The uncertainty this completion gives (None: no sigma). ``auto`` gives one where a
        calibration exists: the shipped weights', or one stored beside ``weights``."""
        if self.uncertainty == "auto":
            if not METHODS[self.method].sigma:
                return None
            from stbtools.complete.uncertainty import weights_calibrations

            # Weights calibrated before residual_point existed keep the per-berry residual. An
            # ensemble's too is residual_point: its members' disagreement added nothing on the
            # shipped split's validation berries (docs/uncertainty-research.md, "Ensemble").
            stored = weights_calibrations(self.weights_file())
            return next((m for m in ("residual_point", "residual") if m in stored), None)
        return None if self.uncertainty == "none" else self.uncertainty

    def weights_file(self) -> Path:
        """The learned method's weights: ``weights``, or the shipped file (whose calibration ships beside it)."""
        from stbtools.data import shipped_weights

        return Path(self.weights) if self.weights else shipped_weights()

    def options(self) -> dict[str, str]:
        """The keyword arguments of the method's class (its file, when one is given)."""
        option = METHODS[self.method].option
        return {option: getattr(self, option)} if option and getattr(self, option) else {}

    def check_installed(self) -> None:
        """Raise :class:`stbtools.errors.MissingDependencyError`, naming the extra to install,
        when the method needs a package that is missing (before any work starts)."""
        needs = METHODS[self.method].needs
        if needs is not None:
            require(*needs)

    def sources(self) -> list[Path]:
        """The files and folders the completion reads besides its partials (for provenance and
        the output folder's input check)."""
        return [Path(v) for v in (*self.options().values(), self.gt) if v]


def make_completer(config: CompleteConfig) -> Completer:
    """The completion method of ``config``, built (weights and templates load here, once), with
    its uncertainty when it gives one."""
    spec = METHODS[config.method]
    settings = {name: getattr(config, name) for name in spec.settings}
    completer = getattr(importlib.import_module(spec.module), spec.cls)(**config.options(), **settings)
    if (uncertainty := config.uncertainty_method()) is None:
        return completer
    from stbtools.complete.uncertainty import (
        UncertainLearned,
        UncertaintyConfig,
        calibration_file,
        check_network,
        weights_calibrations,
    )

    check_network(completer.network, uncertainty)
    calibrations = weights_calibrations(config.weights_file())
    if uncertainty not in calibrations:
        raise ConfigError(
            f"--uncertainty {uncertainty}: no calibration for it in {calibration_file(config.weights_file())}"
        )
    return UncertainLearned(completer, UncertaintyConfig(method=uncertainty), calibrations[uncertainty])  # type: ignore[arg-type]


def available_methods() -> list[Method]:
    """The methods that can be built here (the learned one needs torch and its weights), in
    :data:`METHODS` order: the first is the most accurate available."""
    names = []
    for name in METHODS:
        try:
            make_completer(CompleteConfig(name))
        except (StbError, ImportError):
            continue
        names.append(name)
    return names
