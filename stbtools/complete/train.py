"""Training the pose network on published-format completion pairs, on the CPU.

Validation is on a split by berry (:func:`stbtools.pairs.split_by_group`), never by file, and
recipes are compared by cross-validation over folds of berries (:func:`cross_validate`).
"""

from __future__ import annotations

import functools
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from stbtools import metrics
from stbtools.complete.learned import (
    UNIT_M,
    Learned,
    NetConfig,
    build_network,
    load_weights,
    resample,
    save_ensemble,
    save_weights,
    weights_digest,
)
from stbtools.config import FRACTION, POSITIVE, Range, check_config
from stbtools.errors import ConfigError, InputError
from stbtools.io.documents import (
    TRAIN_LOG_FILE,
    CrossValidation,
    EpochRecord,
    FoldScore,
    PairedDifference,
    RecipeScores,
    TrainLog,
    WeightsRecord,
    read_train_log,
    write_calibrations,
    write_train_log,
)
from stbtools.optional import require
from stbtools.pairs import Pairs, folds_by_group, joined, split_by_group, subset
from stbtools.synth.occlude import occluded


@dataclass(frozen=True)
class TrainConfig:
    """Training of the pose network."""

    epochs: Annotated[int, Range(1, 100_000)] = 400
    """Passes over the training pairs."""
    batch_size: Annotated[int, Range(1, 100_000)] = 32
    """Pairs per optimisation step."""
    learning_rate: Annotated[float, POSITIVE] = 1e-3
    """AdamW's initial step size; it decays to zero on a cosine."""
    weight_decay: float = 0.0
    """AdamW's decoupled weight decay (0: plain Adam's updates)."""
    val_fraction: Annotated[float, Range(0, 1, open_high=True)] = 0.15
    """Share of berries (not files) held out for validation. 0: every berry trains and the last
    epoch's weights are kept (docs/complete.md: for a final model once a recipe is chosen)."""
    rotate_deg: Annotated[float, Range(0, 180)] = 30.0
    """Augmentation: each pair turns rigidly by up to this angle about a random axis, degrees."""
    jitter_m: float = 0.0005
    """Augmentation: Gaussian noise added to the partial's points, metres."""
    occlude_share: Annotated[float, FRACTION] = 0.8
    """Augmentation: share of training pairs whose partial loses a further view-consistent region
    (an image-plane disc, as ``synth occlude`` removes), fraction; it makes the network robust to
    heavier occlusion (docs/complete.md)."""
    occlude_max: Annotated[float, Range(0, 1, open_high=True)] = 0.5
    """Augmentation: largest share of a partial's points such a region covers (drawn uniformly
    from 0 to this), fraction."""
    threads: Annotated[int, Range(1, 1024)] = 2
    """CPU threads torch may use."""
    loss_points: Annotated[int, Range(1, 1_000_000)] = 384
    """Points of each ground truth, and as many per 1024 points of the predicted shape, drawn
    afresh at each step for the training loss. Each is matched to its nearest neighbour in the
    whole other cloud, so that the loss is an unbiased estimate of the whole clouds' CD-L1 (and
    rewards a dense shape) without the cost of the full distance matrix of every pair."""
    max_label_gap_m: float = 0.004
    """Pairs whose partial lies farther than this from its own ground truth (mean nearest
    distance, metres) are plainly mislabelled and left out; the log names them."""

    def __post_init__(self) -> None:
        check_config(self)


def random_turn(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    """(3, 3): a rotation by a uniform angle of up to ``max_deg`` about a uniformly random axis."""
    axis = rng.normal(size=3)
    return Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(max_deg) * rng.random()).as_matrix()


def train(
    pairs: Pairs,
    out_dir: str | Path,
    config: TrainConfig = TrainConfig(),
    net: NetConfig = NetConfig(),
    seed: int = 0,
    on_epoch: Callable[[EpochRecord], None] = lambda record: None,
    val_pairs: Pairs | None = None,
    init_weights: str | Path | None = None,
    freeze_shape: bool = False,
    calibrate_sigma: bool = True,
) -> TrainLog:
    """Train, keep the weights of the best validation epoch in ``out_dir/posenet.pt``, and write
    ``out_dir/train-log.json`` (config, split, per-epoch losses) and ``curve.png``.

    With ``init_weights`` the network starts from that weights file (and takes its shape from it,
    not from ``net``): fine-tuning, e.g. the shipped weights on a lab's own berries.

    Validation is on a split of ``pairs`` by berry, or, given ``val_pairs``, on all of those pairs (none
    left out) while every pair of ``pairs`` trains. Choosing the epoch on the pairs that are then
    reported flatters them: the published PointAttN training does so with its test pairs. With
    ``config.val_fraction`` 0 and no ``val_pairs`` there is no validation: every pair trains and
    the last epoch is kept.

    ``freeze_shape`` keeps the canonical shape as it starts (an ensemble's members share it);
    ``calibrate_sigma`` False skips the calibration of sigma (an ensemble calibrates as one)."""
    torch = require("torch", "learn")
    torch.manual_seed(seed)
    torch.set_num_threads(config.threads)
    out_dir = Path(out_dir)
    rng = np.random.default_rng(seed)
    gaps = label_gaps(pairs)
    mislabelled = [pairs.stems[i] for i, g in enumerate(gaps) if g > config.max_label_gap_m]
    if val_pairs is None and config.val_fraction == 0:
        train_idx, val_idx, val_pairs = np.arange(len(pairs.stems)), np.array([], int), pairs
    elif val_pairs is None:
        train_idx, val_idx = split_by_group(pairs.groups, config.val_fraction, seed)
        val_idx = np.array([i for i in val_idx if gaps[i] <= config.max_label_gap_m])
        val_pairs = pairs
    else:
        train_idx, val_idx = np.arange(len(pairs.stems)), np.arange(len(val_pairs.stems))
    train_idx = np.array([i for i in train_idx if gaps[i] <= config.max_label_gap_m])
    if not len(train_idx):
        raise InputError(
            f"no pair left to train on: of {len(pairs.stems)} pairs ({len(set(pairs.groups))} distinct berries),"
            f" {len(mislabelled)} are mislabelled and the validation split holds the rest's berries;"
            " give more pairs, --val-fraction 0 or a --val folder"
        )
    if init_weights is None:
        network = build_network(net)
    else:
        network, net = load_weights(init_weights)
    network.shape.requires_grad_(not freeze_shape)
    trained = [p for p in network.parameters() if p.requires_grad]
    optimiser = torch.optim.AdamW(trained, lr=config.learning_rate, weight_decay=config.weight_decay)
    steps = config.epochs * int(np.ceil(len(train_idx) / config.batch_size))
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, steps)
    val_inputs, val_targets = _batch(val_pairs, val_idx, net, None, config) if len(val_idx) else (None, None)
    history, kept, start = [], None, time.perf_counter()
    best: float | None = np.inf  # None without validation
    for epoch in range(1, config.epochs + 1):
        network.train()
        losses = []
        for chunk in np.array_split(rng.permutation(train_idx), int(np.ceil(len(train_idx) / config.batch_size))):
            loss = train_step(network, optimiser, pairs, chunk, net, config, rng)
            schedule.step()
            losses.append(loss / (net.refine_steps + 1) * len(chunk))
        network.eval()
        with torch.no_grad():
            val = None if val_inputs is None else _mean_chamfer_l1(network, val_inputs, val_targets) * UNIT_M * 1000
        record = EpochRecord(epoch, sum(losses) / len(train_idx) * UNIT_M * 1000, val, time.perf_counter() - start)
        history.append(record)
        # Without validation: the last epoch (best is None only then).
        keep = epoch == config.epochs if val is None else best is not None and val < best
        if keep:
            best, kept = val, epoch
            save_weights(out_dir / "posenet.pt", network, net, {"best_epoch": kept, "best_val_cd_l1_mm": val})
        on_epoch(record)
    log = TrainLog(
        config=asdict(config),
        net=asdict(net),
        seed=seed,
        init_weights=None
        if init_weights is None
        else WeightsRecord(str(init_weights), weights_digest(Path(init_weights))),
        kept_epoch=kept,
        best_val_cd_l1_mm=best,
        train_pairs=len(train_idx),
        val_pairs=len(val_idx),
        left_out_mislabelled=mislabelled,
        val_samples=[val_pairs.stems[i] for i in val_idx],
        history=history,
    )
    # The log and curve first: a failure of the calibration below must not lose the run's record.
    write_train_log(out_dir / TRAIN_LOG_FILE, log)
    _plot(history, out_dir / "curve.png")
    if len(val_idx) and calibrate_sigma:
        # Sigma of the new weights, fitted on the same validation pairs that chose the epoch.
        log = _calibrated(log, out_dir, [(out_dir / "posenet.pt", subset(val_pairs, val_idx))])
    return log


def _calibrated(log: TrainLog, out_dir: Path, held_out: Sequence[tuple[Path, Pairs]], fitted_on: str = "") -> TrainLog:
    """Fit sigma of ``out_dir/posenet.pt`` on each weights file's completions of the pairs it did
    not see (the weights themselves and their validation pairs, or the folds of a cross-fitted
    calibration), store it beside the weights and in the log (rewritten)."""
    from stbtools.complete.uncertainty import calibrate, calibration_file

    weights = out_dir / "posenet.pt"
    held = sum(len(p.stems) for _, p in held_out)
    calibrations = calibrate(
        [(Learned(w), p.partials, p.completes) for w, p in held_out],
        fitted_on=fitted_on or f"validation pairs of {weights} ({held})",
    )
    write_calibrations(calibration_file(weights), calibrations)
    log = replace(log, calibration=calibrations["residual_point"])
    write_train_log(out_dir / TRAIN_LOG_FILE, log)
    return log


CALIBRATION_FOLDS_DIR = "calibration-folds"


def train_cross_fitted(
    pairs: Pairs,
    out_dir: str | Path,
    folds: int,
    config: TrainConfig = TrainConfig(val_fraction=0.0),
    net: NetConfig = NetConfig(),
    seed: int = 0,
    on_epoch: Callable[[str, EpochRecord], None] = lambda network, record: None,
) -> TrainLog:
    """Train a final model on every pair (``config.val_fraction`` must be 0, so nothing is left to
    calibrate on) and calibrate its sigma cross-fitted: ``folds`` more networks train as it does
    (same settings, seed ``seed + 1 + k``), network k on all berries but fold k of a berry-grouped
    split, and complete fold k; their pooled out-of-fold errors and spreads fit the calibration
    (as split conformal calibration, but on every labelled berry). The fold networks have seen a
    share ``1/folds`` fewer berries than the final model, so the sigma is, if anything, wide.

    The final network lives in ``out_dir``, fold k's in ``out_dir/calibration-folds/<k>/``; a
    network that a stopped run into the same ``out_dir`` finished with the same settings is kept."""
    if config.val_fraction != 0:
        raise ConfigError("cross-fitted calibration trains on every berry: give --val-fraction 0")
    out_dir = Path(out_dir)
    gaps = label_gaps(pairs)
    kept = np.array([i for i, g in enumerate(gaps) if g <= config.max_label_gap_m], dtype=np.intp)
    log = _finished_run(out_dir, config, seed, None, len(kept), [], functools.partial(on_epoch, "final")) or train(
        pairs, out_dir, config, net, seed, functools.partial(on_epoch, "final"), calibrate_sigma=False
    )
    index = [kept[held] for held in folds_by_group([pairs.groups[i] for i in kept], folds, seed)]
    held_out = []
    for k, held in enumerate(index):
        rest = np.concatenate([index[j] for j in range(folds) if j != k])
        train_fold_network(pairs, out_dir, k, rest, held, config, net, seed + 1 + k, on_epoch)
        held_out.append((out_dir / CALIBRATION_FOLDS_DIR / str(k) / "posenet.pt", subset(pairs, held)))
    fitted_on = (
        f"out-of-fold completions of {len(kept)} pairs ({len(set(pairs.groups[i] for i in kept))} berries) by"
        f" {folds} networks trained as the final model was, each on the other folds"
    )
    return _calibrated(log, out_dir, held_out, fitted_on)


def train_fold_network(
    pairs: Pairs,
    out_dir: Path,
    k: int,
    rest: np.ndarray,
    held: np.ndarray,
    config: TrainConfig,
    net: NetConfig,
    seed: int,
    on_epoch: Callable[[str, EpochRecord], None] = lambda network, record: None,
) -> TrainLog:
    """Fold ``k``'s network of :func:`train_cross_fitted` (trained on ``rest``, blind to ``held``),
    or the one a stopped run finished with the same settings. Its log names the held-out pairs."""
    fold_dir = out_dir / CALIBRATION_FOLDS_DIR / str(k)
    held_stems = [pairs.stems[i] for i in held]
    done = _finished_run(fold_dir, config, seed, None, len(rest), held_stems, functools.partial(on_epoch, f"fold {k}"))
    if done:
        return done
    log = train(subset(pairs, rest), fold_dir, config, net, seed, functools.partial(on_epoch, f"fold {k}"))
    log = replace(log, val_samples=held_stems)
    write_train_log(fold_dir / TRAIN_LOG_FILE, log)
    return log


def calibration_fold_networks(out_dir: str | Path) -> list[tuple[Path, TrainLog]]:
    """The fold networks that a :func:`train_cross_fitted` run in ``out_dir`` finished (a network
    still training has no log yet), in fold order: each weights file (``.../<k>/posenet.pt``) with
    its log, whose ``val_samples`` are the stems of the pairs it never trained on."""
    folds = Path(out_dir) / CALIBRATION_FOLDS_DIR
    if not folds.is_dir():
        raise InputError(f"no {CALIBRATION_FOLDS_DIR}/: not a run of train --calibrate-folds", out_dir)
    runs = sorted(
        (d for d in folds.iterdir() if d.name.isdigit() and (d / TRAIN_LOG_FILE).is_file()), key=lambda d: int(d.name)
    )
    return [(d / "posenet.pt", read_train_log(d / TRAIN_LOG_FILE)) for d in runs]


ENSEMBLE_MEMBERS_DIR = "members"


def train_ensemble(
    pairs: Pairs,
    out_dir: str | Path,
    members: int,
    init_weights: str | Path,
    config: TrainConfig = TrainConfig(),
    seed: int = 0,
    on_epoch: Callable[[int, EpochRecord], None] = lambda member, record: None,
    val_pairs: Pairs | None = None,
) -> TrainLog:
    """Fine-tune ``members`` networks from ``init_weights`` with its canonical shape frozen and
    shared, and write them as one ensemble file ``out_dir/posenet.pt`` (with ``train-log.json``,
    and each member's own run under ``out_dir/members/<k>/``).

    The validation berries (a split of ``pairs`` by berry as :func:`train` makes it, or all of
    ``val_pairs``) are seen by no member: they calibrate the ensemble's sigma. The training
    berries are dealt into ``members`` berry-grouped folds; member k trains on all but fold k
    with seed ``seed + k``, and fold k chooses its epoch. A member that a stopped run into the same
    ``out_dir`` finished with the same settings is kept, not trained again."""
    out_dir = Path(out_dir)
    gaps = label_gaps(pairs)
    mislabelled = [pairs.stems[i] for i, g in enumerate(gaps) if g > config.max_label_gap_m]
    if val_pairs is None:
        if config.val_fraction == 0:
            raise ConfigError("an ensemble needs validation berries to calibrate on: give --val-fraction > 0 or --val")
        train_idx, val_idx = split_by_group(pairs.groups, config.val_fraction, seed)
        val_idx = np.array([i for i in val_idx if gaps[i] <= config.max_label_gap_m], dtype=np.intp)
        val_pairs = subset(pairs, val_idx)
    else:
        train_idx = np.arange(len(pairs.stems))
    train_idx = np.array([i for i in train_idx if gaps[i] <= config.max_label_gap_m], dtype=np.intp)
    groups = [pairs.groups[i] for i in train_idx]
    folds = folds_by_group(groups, members, seed)
    networks, logs = [], []
    for k, held in enumerate(folds):
        rest = np.concatenate([folds[j] for j in range(members) if j != k])
        member_dir = out_dir / ENSEMBLE_MEMBERS_DIR / str(k)
        member_pairs, fold = subset(pairs, train_idx[rest]), subset(pairs, train_idx[held])
        done = _finished_run(
            member_dir,
            config,
            seed + k,
            init_weights,
            len(member_pairs.stems),
            fold.stems,
            functools.partial(on_epoch, k),
        )
        logs.append(
            done
            or train(
                member_pairs,
                member_dir,
                config,
                seed=seed + k,
                on_epoch=functools.partial(on_epoch, k),
                val_pairs=fold,
                init_weights=init_weights,
                freeze_shape=True,
                calibrate_sigma=False,
            )
        )
        networks.append(load_weights(member_dir / "posenet.pt")[0])
    net = load_weights(init_weights)[1]
    weights = out_dir / "posenet.pt"
    save_ensemble(weights, networks, net, {"members": [asdict(log) for log in logs]})
    ensemble = Learned(weights)
    completed = ensemble.complete(val_pairs.partials)
    val = float(np.mean([metrics.score_completion(c, t).cd_l1_fps_mm for c, t in zip(completed, val_pairs.completes)]))
    log = TrainLog(
        config=asdict(config),
        net=asdict(net),
        seed=seed,
        init_weights=WeightsRecord(str(init_weights), weights_digest(Path(init_weights))),
        kept_epoch=None,
        best_val_cd_l1_mm=val,
        train_pairs=len(train_idx),
        val_pairs=len(val_pairs.stems),
        left_out_mislabelled=mislabelled,
        val_samples=val_pairs.stems,
        history=[],
        members=[f"{ENSEMBLE_MEMBERS_DIR}/{k}" for k in range(members)],
    )
    write_train_log(out_dir / TRAIN_LOG_FILE, log)
    return _calibrated(log, out_dir, [(weights, val_pairs)])


def _finished_run(
    run_dir: Path,
    config: TrainConfig,
    seed: int,
    init_weights: str | Path | None,
    train_pairs: int,
    val_stems: list[str],
    on_epoch: Callable[[EpochRecord], None] = lambda record: None,
) -> TrainLog | None:
    """The log of a network (an ensemble member, a fold network) that a stopped run already
    trained as this one would (same config, seed, starting weights, number of training pairs and
    validation or held-out pairs), so that running the command again goes on where it stopped;
    None otherwise. ``on_epoch`` sees the kept run's epochs again (a progress bar counts them)."""
    path = run_dir / TRAIN_LOG_FILE
    if not path.is_file() or not (run_dir / "posenet.pt").is_file():
        return None
    log = read_train_log(path)
    start = None if init_weights is None else WeightsRecord(str(init_weights), weights_digest(Path(init_weights)))
    same = (
        log.config == asdict(config)
        and log.seed == seed
        and log.init_weights == start
        and log.val_samples == val_stems
        and log.train_pairs == train_pairs
    )
    if not same:
        return None
    for record in log.history:
        on_epoch(record)
    return log


def label_gaps(pairs: Pairs) -> list[float]:
    """Each pair's mean distance from its partial to its own ground truth (metres): far beyond the
    labels' usual 1 to 2 mm, the pair is mislabelled (``TrainConfig.max_label_gap_m``)."""
    return [float(metrics.nearest_distances(p, c)[0].mean()) for p, c in zip(pairs.partials, pairs.completes)]


@dataclass(frozen=True)
class Recipe:
    """A way to train: its name and configs (what cross-validation compares)."""

    name: str
    config: TrainConfig
    net: NetConfig
    extra: Pairs | None = None
    """Pairs this recipe also trains on in every fold and that are never scored (exact-truth
    synthetic pairs, for example), so that every recipe is scored on the same held-out berries."""
    equal_steps: bool = False
    """Train as many optimiser steps as the reference recipe on each fold (with extra pairs, fewer
    epochs: :func:`matched_epochs`), so that a difference is the pairs' and not a longer training's:
    at 30 epochs, more steps alone lower CD-L1 (docs/complete.md)."""


def matched_epochs(reference: TrainConfig, reference_pairs: int, config: TrainConfig, pairs: int) -> int:
    """Epochs of ``config`` over ``pairs`` training pairs that take as many optimiser steps as
    ``reference``'s epochs over ``reference_pairs`` do (to the nearest epoch, at least one)."""
    steps = reference.epochs * int(np.ceil(reference_pairs / reference.batch_size))
    return max(1, round(steps / int(np.ceil(pairs / config.batch_size))))


def cross_validate(
    pairs: Pairs,
    recipes: Sequence[Recipe],
    folds: int = 5,
    seeds: Sequence[int] = (0,),
    fold_seed: int = 0,
    on_network: Callable[[str, FoldScore], None] = lambda name, score: None,
    earlier: CrossValidation | None = None,
) -> CrossValidation:
    """Berry-grouped k-fold cross-validation of each recipe on ``pairs``, the first recipe being
    the reference (the shipped one) the others are compared with on the same folds and seeds.

    For every fold and seed, a network trains on the other folds for the recipe's epochs and its
    last epoch is scored (nothing is chosen on the held-out fold, which would flatter it): mean
    CD-L1 at the truth's size over the fold's pairs. Pairs whose partial lies farther than the
    first recipe's ``max_label_gap_m`` from their label are neither trained nor scored.

    The recipes take turns within each fold and seed, so that the networks done when a run is
    stopped are paired (``on_network`` sees each as it is scored).

    ``earlier``: a report of this function on the same pairs, folds and seeds whose first recipe
    has the configs of ``recipes[0]``; its scores are taken instead of training those networks
    again (training is seeded: they would score the same), so that a sweep of recipes trains the
    reference once. Anything else is refused (:class:`ConfigError`)."""
    gap = recipes[0].config.max_label_gap_m
    gaps = label_gaps(pairs)
    index = folds_by_group(pairs.groups, folds, fold_seed)
    scored = [np.array([i for i in held if gaps[i] <= gap], dtype=np.intp) for held in index]
    left_out = [pairs.stems[i] for i, g in enumerate(gaps) if g > gap]
    known = {} if earlier is None else _earlier_scores(earlier, recipes[0], folds, fold_seed, seeds, scored, left_out)
    scores: list[list[FoldScore]] = [[] for _ in recipes]
    # The extra pairs' label gaps, for matching steps only (train() finds its own mislabelled pairs).
    matching = any(r.equal_steps for r in recipes)
    extra_gaps = [label_gaps(r.extra) if matching and r.extra is not None else [] for r in recipes]

    def kept(config: TrainConfig, rest_index: np.ndarray, n: int) -> int:
        """Pairs that ``train`` keeps (not mislabelled) of the fold's and recipe ``n``'s extra ones."""
        threshold = config.max_label_gap_m
        return sum(gaps[i] <= threshold for i in rest_index) + sum(g <= threshold for g in extra_gaps[n])

    for k, held in enumerate(scored):
        rest_index = np.concatenate([index[j] for j in range(folds) if j != k])
        rest = subset(pairs, rest_index)
        for seed in seeds:
            for n, (recipe, done) in enumerate(zip(recipes, scores)):
                if n == 0 and (k, seed) in known:
                    done.append(known[k, seed])
                    on_network(recipe.name, done[-1])
                    continue
                trained = rest if recipe.extra is None else joined(rest, recipe.extra)
                config = replace(recipe.config, val_fraction=0.0)
                if recipe.equal_steps:
                    reference = recipes[0].config
                    epochs = matched_epochs(
                        reference, kept(reference, rest_index, 0), config, kept(config, rest_index, n)
                    )
                    config = replace(config, epochs=epochs)
                with tempfile.TemporaryDirectory() as tmp:
                    train(trained, tmp, config, recipe.net, seed)
                    completed = Learned(Path(tmp) / "posenet.pt").complete([pairs.partials[i] for i in held])
                cd = [metrics.score_completion(c, pairs.completes[i]).cd_l1_fps_mm for c, i in zip(completed, held)]
                done.append(FoldScore(k, seed, len(held), float(np.mean(cd))))
                on_network(recipe.name, done[-1])
    results = [
        _recipe_scores(recipe, done, folds, seeds, None if n == 0 else scores[0])
        for n, (recipe, done) in enumerate(zip(recipes, scores))
    ]
    return CrossValidation(
        folds=folds,
        fold_seed=fold_seed,
        seeds=list(seeds),
        fold_berries=[len({pairs.groups[i] for i in held}) for held in index],
        fold_pairs=[len(held) for held in scored],
        left_out_mislabelled=left_out,
        recipes=results,
    )


def _earlier_scores(
    earlier: CrossValidation,
    reference: Recipe,
    folds: int,
    fold_seed: int,
    seeds: Sequence[int],
    scored: list[np.ndarray],
    left_out: list[str],
) -> dict[tuple[int, int], FoldScore]:
    """The reference recipe's scores by (fold, seed) in ``earlier``, which must have been made on
    the same folds of the same pairs with the same configs."""
    first = earlier.recipes[0]
    differences = [
        name
        for name, same in (
            ("folds", earlier.folds == folds),
            ("fold seed", earlier.fold_seed == fold_seed),
            ("training seeds", set(seeds) <= set(earlier.seeds)),
            (
                "pairs",
                earlier.fold_pairs == [len(held) for held in scored] and earlier.left_out_mislabelled == left_out,
            ),
            ("training settings", first.config == asdict(reference.config) and first.net == asdict(reference.net)),
            ("training pairs", first.extra_pairs == (0 if reference.extra is None else len(reference.extra.stems))),
        )
        if not same
    ]
    if differences:
        raise ConfigError(
            f"the earlier cross-validation's {first.name!r} differs from {reference.name!r} in its "
            + ", ".join(differences)
        )
    return {(score.fold, score.seed): score for score in first.scores if score.seed in seeds}


def _recipe_scores(
    recipe: Recipe, scores: list[FoldScore], folds: int, seeds: Sequence[int], shipped: list[FoldScore] | None
) -> RecipeScores:
    table = np.array([s.cd_l1_mm for s in scores]).reshape(folds, len(seeds))  # scores run fold by fold

    def std(values: np.ndarray) -> float | None:
        return float(np.std(values, ddof=1)) if len(values) > 1 else None

    return RecipeScores(
        recipe.name,
        asdict(recipe.config),
        asdict(recipe.net),
        scores,
        float(table.mean()),
        std(table.mean(axis=1)),
        std(table.mean(axis=0)),
        None if shipped is None else paired_difference(scores, shipped),
        0 if recipe.extra is None else len(recipe.extra.stems),
        recipe.equal_steps,
    )


def paired_difference(scores: Sequence[FoldScore], reference: Sequence[FoldScore]) -> PairedDifference:
    """``scores`` minus ``reference`` network by network (the same fold and seed of the same folds;
    the two in the same order): mean, standard error, networks and how many are lower. Networks of
    several runs (other fold seeds) pool by concatenating each run's lists."""
    if [(s.fold, s.seed) for s in scores] != [(s.fold, s.seed) for s in reference]:
        raise ValueError("paired scores need the same folds and seeds in the same order")
    diff = np.array([s.cd_l1_mm for s in scores]) - np.array([s.cd_l1_mm for s in reference])
    error = float(np.std(diff, ddof=1) / np.sqrt(len(diff))) if len(diff) > 1 else None
    return PairedDifference(float(diff.mean()), error, len(diff), int((diff < 0).sum()))


def train_step(network, optimiser, pairs: Pairs, chunk: np.ndarray, net: NetConfig, config: TrainConfig, rng) -> float:
    """One optimiser step on the pairs ``chunk`` (augmented with ``rng``); returns the summed loss
    of every pose pass."""
    torch = require("torch", "learn")
    inputs, targets = _batch(pairs, chunk, net, rng, config)
    trees, shape_tree = [cKDTree(t) for t in targets.numpy()], cKDTree(network.shape.detach().numpy())
    counts = (config.loss_points * net.shape_points // 1024, config.loss_points)
    # Every pass is scored, so that each one learns to correct the one before it.
    loss: Any = sum(  # a tensor: sum() starts from 0
        sampled_chamfer_l1(network.shape, shape_tree, rotation, offset, targets, trees, counts, rng, torch)
        for rotation, offset in network.poses(inputs)
    )
    optimiser.zero_grad()
    loss.backward()
    optimiser.step()
    return loss.item()


def sampled_chamfer_l1(
    shape, shape_tree, rotation, offset, targets, target_trees, counts: tuple[int, int], rng: np.random.Generator, torch
):
    """An unbiased estimate of the mean CD-L1 between ``shape`` (m, 3) posed by ``rotation``
    (b, 3, 3) and ``offset`` (b, 3) and ``targets`` (b, k, 3): ``counts`` points of the shape and
    of each target, each matched to its nearest neighbour in the whole other cloud. KD-trees find
    the matches, without gradient (``shape_tree``, of the canonical shape, serves the whole batch
    and every pass: the targets are brought into its frame; ``target_trees`` one per target); the
    distances to them carry the gradient, as the minimum of the full distance matrices would, at
    a fraction of their cost."""
    posed = shape @ rotation.transpose(1, 2) + offset[:, None]

    def distances(points, cloud, nearest):
        matched = torch.gather(cloud, 1, torch.from_numpy(nearest)[..., None].expand(-1, -1, 3))
        return (points - matched).norm(dim=2).mean(dim=1)

    points = posed[:, rng.choice(len(shape), min(counts[0], len(shape)), replace=False)]
    found = points.detach().numpy()
    to_target = distances(points, targets, np.stack([t.query(f)[1] for t, f in zip(target_trees, found)]))
    truths = targets[:, rng.choice(targets.shape[1], min(counts[1], targets.shape[1]), replace=False)]
    local = ((truths - offset[:, None]) @ rotation).detach().numpy()
    nearest = shape_tree.query(local.reshape(-1, 3))[1].reshape(local.shape[:2])
    return (to_target + distances(truths, posed, nearest)).mean() / 2


def _mean_chamfer_l1(network, inputs, targets) -> float:
    """Mean CD-L1 (:func:`stbtools.metrics.chamfer_l1`, the judged one) of the network's
    completions of a batch, in the units of the inputs."""
    completed, truths = network(inputs).numpy().astype(np.float64), targets.numpy().astype(np.float64)
    return float(np.mean([metrics.chamfer_l1(c, t) for c, t in zip(completed, truths)]))


def _batch(pairs: Pairs, index: np.ndarray, net: NetConfig, rng: np.random.Generator | None, config: TrainConfig):
    """Inputs (b, n, 3) and targets (b, k, 3), centred on each partial's centroid, in UNIT_M; with
    ``rng`` also augmented (rigid turn, jitter, a fresh subsample)."""
    torch = require("torch", "learn")
    inputs, targets = [], []
    # Targets are stacked, so every one is drawn to the size of the smallest (published: all 893).
    size = min(len(c) for c in pairs.completes)
    for i in index:
        partial, complete = pairs.partials[i], pairs.completes[i]
        if rng is not None and config.occlude_share > 0 and rng.random() < config.occlude_share:
            partial = partial[occluded(partial, rng.uniform(0, config.occlude_max), rng)]
        centre = partial.mean(axis=0)
        partial, complete = partial - centre, complete - centre
        if rng is None:
            partial = resample(partial, net.input_points)
        else:
            turn = random_turn(rng, config.rotate_deg)
            partial = resample(partial @ turn.T, net.input_points, int(rng.integers(1 << 31)))
            partial = partial + rng.normal(0.0, config.jitter_m, partial.shape)
            complete = complete @ turn.T
        inputs.append(partial / UNIT_M)
        if len(complete) != size:
            complete = complete[
                np.sort((rng or np.random.default_rng(0)).choice(len(complete), size, replace=len(complete) < size))
            ]
        targets.append(complete / UNIT_M)
    return (torch.tensor(np.stack(inputs), dtype=torch.float32), torch.tensor(np.stack(targets), dtype=torch.float32))


def _plot(history: list[EpochRecord], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    epochs = [h.epoch for h in history]
    ax.plot(epochs, [h.train_cd_l1_mm for h in history], label="train")
    if history[0].val_cd_l1_mm is not None:
        ax.plot(epochs, np.array([h.val_cd_l1_mm for h in history], float), label="validation")
    ax.set_xlabel("epoch")
    ax.set_ylabel("CD-L1 (mm)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
