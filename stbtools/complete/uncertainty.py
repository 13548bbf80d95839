"""Per-point uncertainty of the learned completion (research prototype; docs/uncertainty-research.md).

Every completed point gets ``sigma`` in millimetres: a calibrated scale of its error ``e``, the
distance from the point to the nearest ground-truth point (the error that CD-L1's completion side
averages). ``sigma`` is normalised as an RMS error (``mean(e**2 / sigma**2) = 1`` on the real
validation berries it was calibrated on), and the bound of each reported level is a multiple of it:
``e <= calibration.multiplier(level) * sigma`` for that share of points.

A raw spread comes first, then a calibration fitted on validation pairs only maps it to ``sigma``:

- ``constant``: no information (every point alike); the baseline every other method must beat.
- ``mc_dropout``: the authors' way (Malak-Mansour/Uncertainty_aware_grasping, ``test_pcn_MC.py``):
  dropout kept on at test time, ``samples`` passes, per point the norm of the per-axis standard
  deviation. The shipped network was trained without dropout, so it is inserted after every ReLU of
  its pose heads (post hoc); the shape's points correspond across passes, so no nearest-neighbour
  re-ordering is needed.
- ``tta``: the spread over test-time poses: ``samples`` passes of the partial bootstrapped (512 of
  its points drawn with replacement), cut by a view-consistent disc of up to ``occlude_max`` of its
  points and turned by up to ``turn_deg``; per point the standard deviation along the completion's
  surface normal (the part of a displacement that changes ``e``).
- ``residual``: how far the partial lies from the completed surface: the mean of the closest
  ``trim`` share of the partial's nearest distances to the completion, the same for every point.
- ``residual_tta``: ``sqrt(residual**2 + tta**2)``.
- ``ensemble`` (ensemble weights only, :func:`stbtools.complete.learned.build_ensemble`): the
  members' disagreement at each point, the RMS over members of the distance, along the consensus
  completion's surface normal, of the member's point from the consensus point (the members share
  their canonical shape, so point i is the same point of the berry in every member).
- ``ensemble_point``: ``sqrt(residual_point**2 + ensemble**2)``.
- ``residual_point`` (the default): the ``residual`` level times a per-point factor
  ``sqrt(1 + min(d / see_mm, 1) + (1 - (n . u)**2)) * prior``: ``d`` the point's distance to the
  nearest partial point (the seen cap low, the guessed rest high), ``n`` its outward normal and
  ``u`` the direction from the completion's centre to the partial's (the silhouette as seen from
  the cap high: the pose errs mostly across the line of sight, docs/complete.md, and such an error
  moves the points whose normal lies across it off the surface); ``prior`` says where on the berry
  points err more (shoulders, tip): a quadratic in the canonical shape's principal coordinates
  fitted to the validation berries' point errors, each relative to its berry's mean
  (:func:`fit_shape_prior`). Chosen on the real validation berries of the shipped split and on
  exact-truth pairs of ``synth partials`` (docs/uncertainty-research.md).

The calibration: ``sigma = scale * sqrt(floor**2 + (gain * raw)**2)``; :func:`calibrate` chooses
``floor`` and ``gain`` on a grid by the quantile (pinball) loss at the reported levels, then
``scale`` and the per-level multipliers, on pairs the completing network never saw: a validation
split, or the out-of-fold completions of ``stbtools train --calibrate-folds`` (how the shipped
weights' ``posenet.calibration.json`` was fitted, on every labelled berry).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated, Literal

import numpy as np

from stbtools.complete.learned import UNIT_M, Learned, consensus_pose, is_ensemble, resample
from stbtools.config import FRACTION, POSITIVE, Range, check_config
from stbtools.errors import ConfigError
from stbtools.geometry import check_berry_cloud
from stbtools.io import documents
from stbtools.io.documents import CalibrationRecord
from stbtools.metrics import spearman
from stbtools.optional import require
from stbtools.synth.occlude import occluded

LEVELS = (0.5, 0.8, 0.95)
UNCERTAINTY_DEFINITIONS = {
    "sigma_mean_mm": "mean over the completed points of their sigma (mm): the completion's calibrated "
    "uncertainty, an RMS error scale of each point's distance to the nearest ground-truth point",
    **{
        f"coverage_{round(100 * q)}": f"share of completed points whose distance to the nearest ground-truth "
        f"point is within the {round(100 * q)} % bound (a calibrated multiple of sigma); {q} if calibrated"
        for q in LEVELS
    },
    "spearman_sigma_cd_l1": "Spearman rank correlation, across berries, of mean sigma and CD-L1 (1: the "
    "spread orders the berries by their error)",
}
UncertaintyMethod = Literal[
    "residual_point", "ensemble", "ensemble_point", "residual_tta", "residual", "tta", "mc_dropout", "constant"
]
ENSEMBLE_METHODS = ("ensemble", "ensemble_point")
"""The methods that need ensemble weights (``stbtools train --ensemble``)."""
SINGLE_NETWORK_METHODS = ("residual_tta", "tta", "mc_dropout", "constant")
"""The methods besides ``residual_point`` and ``residual`` that :func:`calibrate` fits for one network."""


@dataclass(frozen=True)
class UncertaintyConfig:
    """How the raw per-point spread is made."""

    method: UncertaintyMethod = "residual_point"
    """Raw spread (module docstring); ``residual_point`` is the recommended default
    (docs/uncertainty-research.md)."""
    samples: Annotated[int, Range(2, 10_000)] = 16
    """Network passes of ``tta`` and ``mc_dropout``, count."""
    dropout: Annotated[float, Range(0, 1, open_low=True, open_high=True)] = 0.1
    """Dropout probability of ``mc_dropout`` (the authors': 0.1), fraction."""
    occlude_max: Annotated[float, Range(0, 1, open_high=True)] = 0.3
    """Largest share of the partial a ``tta`` pass hides behind an image-plane disc, fraction."""
    turn_deg: Annotated[float, Range(0, 180)] = 10.0
    """Largest turn of the partial in a ``tta`` pass, degrees (undone on the output)."""
    trim: Annotated[float, FRACTION] = 0.9
    """Share of the partial's nearest distances the ``residual`` averages (the closest), fraction."""
    see_mm: Annotated[float, POSITIVE] = 4.0
    """``residual_point``: distance from the partial beyond which a completed point counts as
    wholly unseen, mm."""
    seed: int = 0
    """Seeds the passes: the same seed gives the same sigma."""

    def __post_init__(self) -> None:
        check_config(self)


@dataclass(frozen=True)
class Calibration(CalibrationRecord):
    """Maps a raw spread (mm) to ``sigma`` (mm) and ``sigma`` to the bound of each level (the
    fields: :class:`~stbtools.io.documents.CalibrationRecord`, as stored beside the weights)."""

    def sigma(self, raw_mm: np.ndarray) -> np.ndarray:
        """Calibrated sigma (mm) of raw spreads (mm)."""
        raw = np.asarray(raw_mm, dtype=np.float64)
        return self.scale * np.sqrt(self.floor_mm**2 + (self.gain * raw) ** 2)

    def multiplier(self, level: float) -> float:
        """The bound of ``level`` in units of sigma (KeyError for a level not calibrated)."""
        for q, m in zip(self.levels, self.multipliers):
            if np.isclose(q, level):
                return m
        raise KeyError(f"no calibrated level {level} (have {self.levels})")

    def bound(self, sigma_mm: np.ndarray, level: float) -> np.ndarray:
        """The distance (mm) within which ``level`` of the points' errors are expected."""
        return self.multiplier(level) * np.asarray(sigma_mm, dtype=np.float64)


PRIOR_MIN = 0.3
"""The lowest value of ``residual_point``'s prior (a fitted quadratic could reach zero or below
on a new shape)."""


def shape_prior_design(shape: np.ndarray) -> np.ndarray:
    """(m, 10): the monomials of degree 0 to 2 of each canonical point's coordinates in the
    shape's principal frame (axes by increasing extent, each turned so that the shape's third
    moment along it is positive, so that the frame is the same on every machine; each coordinate
    scaled to at most 1 in size)."""
    local = np.asarray(shape, dtype=np.float64) - np.mean(shape, axis=0)
    coords = local @ np.linalg.eigh(local.T @ local)[1]
    coords *= np.where(np.sum(coords**3, axis=0) < 0, -1.0, 1.0)
    coords /= np.abs(coords).max(axis=0)
    pairs = [(i, j) for i in range(3) for j in range(i, 3)]
    return np.column_stack([np.ones(len(coords)), coords, *[coords[:, i] * coords[:, j] for i, j in pairs]])


def shape_prior(design: np.ndarray, coefficients: Sequence[float]) -> np.ndarray:
    """(m,) ``residual_point``'s prior of each canonical point (its row of ``design``), at least
    ``PRIOR_MIN``; ones without coefficients."""
    if not len(coefficients):
        return np.ones(len(design))
    return np.maximum(design @ np.asarray(coefficients, dtype=np.float64), PRIOR_MIN)


def fit_shape_prior(designs: Sequence[np.ndarray], errors_mm: Sequence[np.ndarray]) -> tuple[float, ...]:
    """Least-squares coefficients of the prior: each berry's point errors (mm, one per canonical
    point, in the order of its network's ``design``) relative to that berry's mean, against the
    design (one per berry: networks' canonical shapes differ, their principal frames agree). With
    one network this is the fit to the berries' mean relative error."""
    target = np.concatenate([np.asarray(e) / np.mean(e) for e in errors_mm])
    return tuple(float(c) for c in np.linalg.lstsq(np.vstack(designs), target, rcond=None)[0])


def calibration_file(weights: str | Path) -> Path:
    """Where the calibration of a weights file lives: beside it, ``<weights stem>.calibration.json``
    (``stbtools train`` writes it when it validates)."""
    return Path(weights).with_suffix(".calibration.json")


def weights_calibrations(weights: str | Path) -> dict[str, Calibration]:
    """The calibrations stored beside ``weights``, by uncertainty method ({} when there is no file)."""
    path = calibration_file(weights)
    if not path.exists():
        return {}
    return {method: Calibration(**vars(record)) for method, record in documents.read_calibrations(path).items()}


def calibrate(
    held_out: Sequence[tuple[Learned, Sequence[np.ndarray], Sequence[np.ndarray]]], fitted_on: str
) -> dict[str, Calibration]:
    """Fit the default uncertainty (``residual_point``), its per-berry level (``residual``) and, for
    one network, the others but the ensemble's (``tta``, ``mc_dropout``, ...), for ensembles
    ``ensemble`` and ``ensemble_point``, on pairs (metres) held out from
    training: per network its partials and truths, one network (validation pairs) or several
    trained alike (the folds of a cross-fitted calibration), pooled. Every pair sets the scale
    and the multipliers. The prior of ``residual_point`` is fitted first and shapes
    ``ensemble_point`` too."""
    out: dict[str, Calibration] = {}
    ensembles = {is_ensemble(learned.network) for learned, _, _ in held_out}
    if len(ensembles) != 1:
        raise ValueError("calibrate networks of one kind: all ensembles or none")
    methods = ("residual_point", "residual", *(ENSEMBLE_METHODS if ensembles.pop() else SINGLE_NETWORK_METHODS))
    prior: tuple[float, ...] = ()
    for method in methods:
        models = [UncertainLearned(learned, UncertaintyConfig(method=method)) for learned, _, _ in held_out]  # type: ignore[arg-type]
        spread = [
            s for model, (_, p, _) in zip(models, held_out) for s in model.raw_spread(list(p), prior_coefficients=())
        ]
        truths = [t for _, _, group in held_out for t in group]
        errors = [point_errors(completed, truth) for (completed, _), truth in zip(spread, truths)]
        if method == "residual_point":  # the prior first, then the calibration of the spread it shapes
            designs = [model.prior_design for model, (_, p, _) in zip(models, held_out) for _ in p]
            prior = fit_shape_prior(designs, errors)
        uses_prior = method in ("residual_point", "ensemble_point")
        if uses_prior:
            spread = [
                s
                for model, (_, p, _) in zip(models, held_out)
                for s in model.raw_spread(list(p), prior_coefficients=prior)
            ]
        fitted = fit_calibration(errors, [u for _, u in spread], [True] * len(errors), method, fitted_on=fitted_on)
        out[method] = replace(fitted, shape_prior=prior if uses_prior else ())
    return out


def point_errors(completed: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(m,) mm: each completed point's distance to the nearest ground-truth point."""
    from scipy.spatial import cKDTree  # here: importing the CLI stays free of scipy

    return cKDTree(np.asarray(truth, dtype=np.float64)).query(np.asarray(completed, dtype=np.float64))[0] * 1e3


def coverage(errors_mm: np.ndarray, sigma_mm: np.ndarray, calibration: Calibration) -> dict[float, float]:
    """Share of points whose error is within each level's bound."""
    e = np.asarray(errors_mm, dtype=np.float64)
    return {q: float(np.mean(e <= calibration.bound(sigma_mm, q))) for q in calibration.levels}


def sigma_scores(completed: np.ndarray, sigma_mm: np.ndarray, truth: np.ndarray, calibration: Calibration) -> dict:
    """A completion's uncertainty against its truth: the mean sigma (mm) and the share of points
    whose error lies within each level's bound (``coverage_50`` ... ``coverage_95``)."""
    shares = coverage(point_errors(completed, truth), sigma_mm, calibration)
    return {"sigma_mean_mm": float(np.mean(sigma_mm)), **{f"coverage_{round(100 * q)}": v for q, v in shares.items()}}


def calibration_summary(rows: Sequence[dict]) -> dict | None:
    """Over samples scored by :func:`sigma_scores` (and with ``cd_l1_mm``): the coverage of each
    level, pooled over samples (each weighs alike), and the Spearman rank correlation between a
    berry's mean sigma and its CD-L1 (does the spread know which berries are worse?)."""
    rows = [r for r in rows if "sigma_mean_mm" in r]
    if not rows:
        return None
    levels = [k for k in rows[0] if k.startswith("coverage_")]
    summary: dict = {"samples": len(rows), **{k: float(np.mean([r[k] for r in rows])) for k in levels}}
    if len(rows) >= 3:
        summary["spearman_sigma_cd_l1"] = spearman([r["sigma_mean_mm"] for r in rows], [r["cd_l1_mm"] for r in rows])
    return summary


def pinball_loss(errors_mm: np.ndarray, bound_mm: np.ndarray, level: float) -> float:
    """The quantile (pinball) loss of ``bound_mm`` as the ``level`` quantile of the errors (mm)."""
    d = np.asarray(errors_mm, dtype=np.float64) - np.asarray(bound_mm, dtype=np.float64)
    return float(np.mean(np.maximum(level * d, (level - 1) * d)))


FLOOR_GRID_MM = (0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5)
GAIN_GRID = (0.0, 0.125, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0)


def fit_calibration(
    errors_mm: Sequence[np.ndarray],
    raw_mm: Sequence[np.ndarray],
    level_set: Sequence[bool],
    method: str,
    levels: tuple[float, ...] = LEVELS,
    fitted_on: str = "",
    form: Literal["floor_gain", "proportional"] = "floor_gain",
) -> Calibration:
    """Fit a :class:`Calibration` on validation pairs: per pair its points' errors and raw spreads
    (mm); ``level_set`` marks the pairs (the real berries) that set the scale and the multipliers.
    ``floor`` and ``gain`` minimise the summed pinball loss of all pairs at ``levels``, with the
    multipliers at each grid point set to the empirical quantiles of ``e / sigma``. ``form``
    "proportional" fixes ``floor = 0, gain = 1``: sigma is the raw spread times one scale, and
    each level its own multiple of it (the per-level scale of the raw spread alone)."""
    e_all = np.concatenate([np.ravel(e) for e in errors_mm])
    u_all = np.concatenate([np.ravel(u) for u in raw_mm])
    in_level = np.concatenate([np.full(np.size(e), bool(k)) for e, k in zip(errors_mm, level_set)])
    if not in_level.any():
        raise ValueError("no pair in the level set")
    best: tuple[float, float, float] | None = None
    grid = [(f, g) for f in FLOOR_GRID_MM for g in GAIN_GRID] if form == "floor_gain" else [(0.0, 1.0)]
    for floor, gain in grid:
        sigma = np.sqrt(floor**2 + (gain * u_all) ** 2)
        if not np.all(sigma > 0):
            continue
        ratio = e_all / sigma
        loss = sum(pinball_loss(e_all, np.quantile(ratio, q) * sigma, q) for q in levels)
        if best is None or loss < best[0]:
            best = (loss, floor, gain)
    if best is None:
        raise ValueError("every grid point gives a zero sigma (all raw spreads are 0)")
    _, floor, gain = best
    sigma = np.sqrt(floor**2 + (gain * u_all[in_level]) ** 2)
    ratio = e_all[in_level] / sigma
    scale = float(np.sqrt(np.mean(ratio**2)))  # sigma as an RMS error on the level set
    multipliers = tuple(float(np.quantile(ratio / scale, q)) for q in levels)
    return Calibration(method, float(floor), float(gain), scale, tuple(levels), multipliers, fitted_on)


def check_network(network, method: str) -> None:
    """Raise ConfigError when ``method`` cannot run on ``network``: the ensemble methods need an
    ensemble, MC dropout one network (its dropout goes into that network's heads)."""
    if method in ENSEMBLE_METHODS and not is_ensemble(network):
        raise ConfigError(
            f"--uncertainty {method} needs ensemble weights (stbtools train --ensemble K), not one network"
        )
    if method == "mc_dropout" and is_ensemble(network):
        raise ConfigError("--uncertainty mc_dropout needs the weights of one network, not an ensemble")


def _rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    axis = rng.normal(size=3)
    return Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(max_deg) * rng.random()).as_matrix()


def _with_dropout(network, p: float):
    """A copy of the pose network with dropout (active) after every ReLU of its heads."""
    torch = require("torch", "learn")
    nn = torch.nn
    copied = copy.deepcopy(network)
    for head in [copied.head, *copied.refine_heads]:
        layers: list = []
        for layer in list(head):
            layers.append(layer)
            if isinstance(layer, nn.ReLU):
                layers.append(nn.Dropout(p))
        nn.Module.__init__(head)  # empty the Sequential, then refill it in order
        for index, layer in enumerate(layers):
            head.add_module(str(index), layer)
    copied.eval()
    for module in copied.modules():
        if isinstance(module, nn.Dropout):
            module.train()
    return copied


class UncertainLearned:
    """The learned completion with a per-point sigma. ``complete`` returns exactly what
    :class:`stbtools.complete.learned.Learned` returns; ``complete_with_sigma`` adds sigma (mm)
    and ``raw_spread`` the uncalibrated spread."""

    name = "learned"

    def __init__(
        self,
        learned: Learned | None = None,
        config: UncertaintyConfig = UncertaintyConfig(),
        calibration: Calibration | None = None,
    ):
        self.learned = learned if learned is not None else Learned()
        self.config = config
        check_network(self.learned.network, config.method)
        self.calibration = (
            calibration if calibration is not None else weights_calibrations(self.learned.weights).get(config.method)
        )
        from stbtools.align import make_template

        shape = self.learned.network.shape.detach().numpy().astype(np.float64)
        self._normals = make_template(shape * UNIT_M).normals  # canonical shape's outward normals
        self.prior_design = shape_prior_design(shape)
        self._mc_network = (
            _with_dropout(self.learned.network, config.dropout) if config.method == "mc_dropout" else None
        )

    def _forward(self, network, inputs: np.ndarray):
        torch = require("torch", "learn")
        size = self.learned.batch_size
        points, rotations = [], []
        with torch.no_grad():
            for start in range(0, len(inputs), size):
                batch = torch.tensor(inputs[start : start + size], dtype=torch.float32)
                rotation, offset = network.poses(batch)[-1]
                points.append((network.shape @ rotation.transpose(1, 2) + offset[:, None]).numpy())
                rotations.append(rotation.numpy())
        return np.concatenate(points).astype(np.float64), np.concatenate(rotations).astype(np.float64)

    def provenance(self) -> dict[str, str]:
        return self.learned.provenance()

    def complete(self, partials: list[np.ndarray]) -> list[np.ndarray]:
        return self.learned.complete(partials)

    def complete_with_sigma(self, partials: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per partial: the completion ((m, 3) metres) and its points' sigma ((m,) mm)."""
        if self.calibration is None:
            raise ConfigError(f"no calibration for uncertainty method {self.config.method!r}")
        return [(c, self.calibration.sigma(u)) for c, u in self.raw_spread(partials)]

    def raw_spread(
        self, partials: list[np.ndarray], prior_coefficients: Sequence[float] | None = None
    ) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per partial: the completion ((m, 3) metres) and its raw spread ((m,) mm).
        ``prior_coefficients``: of ``residual_point``'s prior (None: the calibration's; () none,
        as while it is being fitted)."""
        method, cfg = self.config.method, self.config
        if prior_coefficients is None:
            prior_coefficients = self.calibration.shape_prior if self.calibration is not None else ()
        prior = shape_prior(self.prior_design, prior_coefficients)
        if method in ("residual", "constant"):  # the learned completion itself, as without sigma
            completed = self.learned.complete(partials)
            points = [check_berry_cloud(p) for p in partials]
            return [
                (c, self._residual(p, c) if method == "residual" else np.ones(len(c)))
                for p, c in zip(points, completed)
            ]
        points = [check_berry_cloud(p) for p in partials]
        centres = [p.mean(axis=0) for p in points]
        n_in = self.learned.config.input_points
        inputs = np.stack([(resample(p, n_in) - c) / UNIT_M for p, c in zip(points, centres)])
        if method in ENSEMBLE_METHODS:
            shapes, rotations, disagreement = self._ensemble_forward(inputs)
        else:
            shapes, rotations = self._forward(self.learned.network, inputs)
        completed = [s * UNIT_M + c for s, c in zip(shapes, centres)]
        out = []
        for k, (partial, complete, rotation) in enumerate(zip(points, completed, rotations)):
            rng = np.random.default_rng([cfg.seed, k])
            parts = []
            if method in ("residual_point", "ensemble_point"):
                parts.append(self._residual(partial, complete) * self._seen_factor(partial, complete, rotation) * prior)
            if method == "residual_tta":
                parts.append(self._residual(partial, complete))
            if method in ("tta", "residual_tta"):
                parts.append(self._tta(partial, complete, rotation, rng))
            if method == "mc_dropout":
                parts.append(self._mc(inputs[k], centres[k], k))
            if method in ENSEMBLE_METHODS:
                parts.append(disagreement[k])
            out.append((complete, np.sqrt(np.sum(np.square(parts), axis=0))))
        return out

    def _residual(self, partial: np.ndarray, complete: np.ndarray) -> np.ndarray:
        """(m,) mm: the mean of the closest ``trim`` share of the partial's distances to the
        completed surface, the same for every completed point."""
        from scipy.spatial import cKDTree

        d = np.sort(cKDTree(complete).query(partial)[0])
        return np.full(len(complete), d[: max(1, int(self.config.trim * len(d)))].mean() * 1e3)

    def _seen_factor(self, partial: np.ndarray, complete: np.ndarray, rotation: np.ndarray) -> np.ndarray:
        """(m,) from 1 to sqrt(3): ``residual_point``'s per-point factor of what the view shows
        (module docstring)."""
        from scipy.spatial import cKDTree

        unseen = np.minimum(cKDTree(partial).query(complete)[0] * 1e3 / self.config.see_mm, 1.0)
        towards = partial.mean(axis=0) - complete.mean(axis=0)
        facing = (self._normals @ rotation.T) @ (towards / max(float(np.linalg.norm(towards)), 1e-12))
        return np.sqrt(1.0 + unseen + (1.0 - facing**2))

    def _ensemble_forward(self, inputs: np.ndarray):
        """The consensus completions ((b, m, 3) in units of UNIT_M about each centre), their
        rotations (b, 3, 3) and each point's disagreement ((b, m) mm): the RMS over members of
        its displacement from the consensus along the consensus surface's normal."""
        torch = require("torch", "learn")
        network, size = self.learned.network, self.learned.batch_size
        shapes, rotations, spreads = [], [], []
        with torch.no_grad():
            for start in range(0, len(inputs), size):
                batch = torch.tensor(inputs[start : start + size], dtype=torch.float32)
                member_rotations, member_offsets = network.member_poses(batch)
                rotation, offset = consensus_pose(member_rotations, member_offsets, torch)
                points = network.shape @ rotation.transpose(1, 2) + offset[:, None]
                members = network.shape @ member_rotations.transpose(2, 3) + member_offsets[:, :, None]
                normals = torch.as_tensor(self._normals, dtype=torch.float32) @ rotation.transpose(1, 2)
                along = ((members - points) * normals).sum(dim=3)  # (k, b, m)
                spreads.append(along.square().mean(dim=0).sqrt().numpy() * UNIT_M * 1e3)
                shapes.append(points.numpy())
                rotations.append(rotation.numpy())
        return (
            np.concatenate(shapes).astype(np.float64),
            np.concatenate(rotations).astype(np.float64),
            np.concatenate(spreads).astype(np.float64),
        )

    def _tta(self, partial: np.ndarray, complete: np.ndarray, rotation: np.ndarray, rng: np.random.Generator):
        cfg, n_in = self.config, self.learned.config.input_points
        inputs, undo = [], []
        for _ in range(cfg.samples):
            cut = partial
            if cfg.occlude_max > 0:
                keep = occluded(partial, rng.uniform(0, cfg.occlude_max), rng)
                cut = partial[keep] if keep.sum() >= 10 else partial
            centre = cut.mean(axis=0)
            turn = _rotation(rng, cfg.turn_deg) if cfg.turn_deg > 0 else np.eye(3)
            drawn = cut[rng.integers(0, len(cut), n_in)]
            inputs.append(((drawn - centre) @ turn.T) / UNIT_M)
            undo.append((turn, centre))
        shapes, _ = self._forward(self.learned.network, np.stack(inputs))
        samples = np.stack([(s * UNIT_M) @ turn + centre for s, (turn, centre) in zip(shapes, undo)])
        normals = self._normals @ rotation.T  # the completion's normals (its rotation of the shape)
        along = np.einsum("tmi,mi->tm", samples - samples.mean(axis=0), normals)
        return np.sqrt(np.mean(along**2, axis=0)) * 1e3

    def _mc(self, network_input: np.ndarray, centre: np.ndarray, index: int):
        torch = require("torch", "learn")
        torch.manual_seed(self.config.seed * 1_000_003 + index)
        batch = np.repeat(network_input[None], self.config.samples, axis=0)
        shapes, _ = self._forward(self._mc_network, batch)
        samples = shapes * UNIT_M + centre
        return np.linalg.norm(samples.std(axis=0), axis=1) * 1e3  # the authors' norm of per-axis stds
