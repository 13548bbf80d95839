"""Per-point uncertainty of the learned completion: every candidate method, calibrated on the
validation split of the shipped weights only, measured on its real berries, the 67 test pairs and
exact-truth synthetic pairs.

    .venv/bin/python bench/bench_uncertainty.py [--samples 16] [--synthetic 64] [--finetune-seconds 0]
        [--ensemble stbtools/data/weights/ensemble.pt]

For each completed point, ``e`` is its distance to the nearest ground-truth point; a method gives a
raw spread per point (``stbtools.complete.uncertainty``), the calibration maps it to sigma (mm) and
each level's bound (``multiplier * sigma``), fitted on the 63 validation pairs named in
``stbtools/data/weights/train-log.json`` (floor and gain on all of them, the scale and the
multipliers on the 39 real ones). Reported per method:

- coverage: the share of points with ``e`` within the 50, 80 and 95 % bounds, on the real
  validation berries (in the calibration's own sample, and leave-one-berry-out: each of the 13
  real berries, three translated copies each, scored by a calibration fitted without it), on the
  simulated validation pairs, on the 67 test pairs and on the synthetic pairs (bench_floor.py's);
- Spearman's rank correlation across berries of the mean sigma and the CD-L1 at the truth's size;
- the pinball (quantile) loss at the three levels, a proper score of the bounds (lower is better);
- ms per berry on one core (CPU time of the process: the machine is shared), beside the plain
  completion's in the same run.

Targets (issue): coverages within 5 points of nominal on the real validation berries and within 8
on the test pairs; Spearman at least 0.5 on the test pairs.

``--ensemble W`` also scores ensemble weights (``stbtools train --ensemble K``, validated on the
same split, which is checked): ``--ensemble-methods`` (default ``ensemble``, ``ensemble_point``
and ``residual_point``) on the ensemble's consensus completion, each calibrated here on the same
validation pairs as the rows of the shipped network (the ``ensemble_point`` and ``residual_point``
priors are the ensemble's own, fitted by ``stbtools train`` on those pairs). The within-berry
Spearman of each point's sigma against its error is reported on the real validation berries, the
test pairs and the exact-truth pairs.

``--finetune-seconds S`` also trains, for up to S seconds on one thread, a copy of the shipped
network with dropout 0.1 after every ReLU of its heads (AdamW, learning rate 1e-4, the shipped
augmentation, the shipped split's training pairs) and scores MC dropout with it: the authors'
network is trained with the dropout it samples at test time. That copy completes differently, so
its rows are scored against its own completions.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import single_core

SEED_DATA = Path(__file__).resolve().parents[2] / "shared" / "seed-data"


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, default=SEED_DATA)
    p.add_argument("--samples", type=int, default=16, help="passes of tta and mc_dropout")
    p.add_argument("--synthetic", type=int, default=64, help="exact-truth synthetic pairs")
    p.add_argument("--seed", type=int, default=7, help="seed of the synthetic pairs")
    p.add_argument("--methods", default="constant,residual,residual_point,mc_dropout,tta,residual_tta")
    p.add_argument("--finetune-seconds", type=float, default=0.0)
    p.add_argument("--weights", type=Path, help="weights to calibrate (default: the shipped ones)")
    p.add_argument(
        "--ensemble",
        type=Path,
        help="also score these ensemble weights (stbtools train --ensemble, on the same validation split): "
        "--ensemble-methods on their consensus completion",
    )
    p.add_argument("--ensemble-methods", default="ensemble,ensemble_point,residual_point")
    p.add_argument("--json", type=Path, help="write every number here")
    p.add_argument("--no-pin", action="store_true")
    return p.parse_args()


ARGS = parse_args() if __name__ == "__main__" else None
if ARGS is not None:
    single_core(pin=not ARGS.no_pin)

import numpy as np

from stbtools.complete.learned import DEFAULT_WEIGHTS, Learned
from stbtools.complete.uncertainty import (
    LEVELS,
    Calibration,
    UncertainLearned,
    UncertaintyConfig,
    fit_calibration,
    pinball_loss,
    point_errors,
    weights_calibrations,
)
from stbtools.io.clouds import read_pair
from stbtools.metrics import score_completion, spearman


def load_sets(data: Path, synthetic: int, seed: int, weights: Path = DEFAULT_WEIGHTS) -> dict[str, dict]:
    """{set: {partials, truths, real (per pair), groups (berry per pair)}}: the weights' validation
    split of the published ``train/`` (pairs of other folders trained beside it are left out), the
    test pairs and exact-truth synthetic pairs."""
    import bench_floor

    log = json.loads((Path(weights).parent / "train-log.json").read_text())
    published = [s.split("/", 1)[1] for s in log["val_samples"] if s.split("/", 1)[0] == "train"]
    sets: dict[str, dict] = {}
    for name, files in (
        ("validation", [data / "train" / f"{stem}.npz" for stem in published]),
        ("test", sorted((data / "test").glob("*.npz"))),
    ):
        pairs = [read_pair(f) for f in files]
        sets[name] = {
            "partials": [p.partial for p in pairs],
            "truths": [p.complete for p in pairs],
            "real": np.array([int(f.stem.rsplit("_", 1)[1]) >= 500 for f in files])
            if name == "validation"
            else np.ones(len(files), bool),
            # translated copies of one berry share their rotation (stbtools.pairs.load_pairs)
            "groups": np.array(
                [hashlib.sha1(np.round(p.transform[:3, :3], 6).tobytes()).hexdigest()[:12] for p in pairs]
            ),
        }
    pairs = bench_floor.synthetic_pairs(bench_floor.published_template(data), synthetic, seed)
    sets["synthetic"] = {
        "partials": [p["partial"] for p in pairs],
        "truths": [p["truth"] for p in pairs],
        "real": np.zeros(len(pairs), bool),
        "groups": np.array([f"synthetic{k}" for k in range(len(pairs))]),
    }
    return sets


def load_sets_validation(weights: Path) -> list[str]:
    """The validation samples named in the train-log.json beside ``weights``."""
    return json.loads((Path(weights).parent / "train-log.json").read_text())["val_samples"]


def finetuned_dropout(seconds: float, p: float = 0.1, seed: int = 1):
    """A copy of the shipped network with dropout after every ReLU of its heads, trained on from
    the shipped weights for up to ``seconds`` (one thread)."""
    import torch

    from stbtools.complete.train import TrainConfig, train_step
    from stbtools.complete.uncertainty import _with_dropout
    from stbtools.pairs import load_pairs

    learned = Learned()
    network = _with_dropout(learned.network, p)
    log = json.loads((Path(DEFAULT_WEIGHTS).parent / "train-log.json").read_text())
    pairs = load_pairs([ARGS.data / "train"])
    skip = set(log["val_samples"]) | set(log["left_out_mislabelled"])
    train_idx = np.array([i for i, s in enumerate(pairs.stems) if s not in skip])
    config, net = TrainConfig(), learned.config
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    optimiser = torch.optim.AdamW(network.parameters(), lr=1e-4)
    start, epochs = time.perf_counter(), 0
    while time.perf_counter() - start < seconds:
        network.train()
        for chunk in np.array_split(rng.permutation(train_idx), int(np.ceil(len(train_idx) / config.batch_size))):
            train_step(network, optimiser, pairs, chunk, net, config, rng)
        epochs += 1
    network.eval()
    learned.network = network  # dropout off (eval) for the completion; the MC copy turns it on
    print(f"fine-tuned with dropout {p}: {epochs} epochs in {time.perf_counter() - start:.0f} s")
    return learned


class Oracle:
    """Not a method: each berry's own CD-L1 at the truth's size as its raw spread (the truth is
    known only here), to show what a perfect per-berry ranking would reach after calibration."""

    def __init__(self, learned: Learned):
        self.learned = learned

    def raw_spread(self, s: dict) -> list[tuple[np.ndarray, np.ndarray]]:
        done = self.learned.complete(s["partials"])
        return [(c, np.full(len(c), score_completion(c, t).cd_l1_fps_mm)) for c, t in zip(done, s["truths"])]


def coverage_of(errors: list, sigmas: list, calibration: Calibration) -> np.ndarray:
    e, s = np.concatenate(errors), np.concatenate(sigmas)
    return np.array([np.mean(e <= calibration.bound(s, q)) for q in LEVELS]) * 100


def pinball_of(errors: list, sigmas: list, calibration: Calibration) -> float:
    e, s = np.concatenate(errors), np.concatenate(sigmas)
    return float(np.mean([pinball_loss(e, calibration.bound(s, q), q) for q in LEVELS]))


def within_spearman(sigmas: list, errors: list) -> float:
    """Mean over berries of the Spearman of each point's sigma against its error (NaN where sigma
    is one value per berry): does sigma know which points of a berry are worse?"""
    rhos = [spearman(s, e) if np.ptp(s) > 0 else None for s, e in zip(sigmas, errors)]
    return float(np.mean([r for r in rhos if r is not None])) if any(r is not None for r in rhos) else float("nan")


def sigma_spearman(sigmas: list, cds) -> float:
    """Spearman of the berries' mean sigma against their CD-L1 (NaN where it is undefined, e.g. a
    constant sigma)."""
    rho = spearman([s.mean() for s in sigmas], cds)
    return float("nan") if rho is None else rho


def evaluate(name: str, method, sets: dict, base_ms: float, form: str = "floor_gain") -> dict:
    """Raw spreads on every set, the calibration on validation, and every number of one method."""
    raw, errors, cds, ms = {}, {}, {}, 0.0
    for set_name, s in sets.items():
        start = time.process_time()
        done = method.raw_spread(s["partials"]) if not isinstance(method, Oracle) else method.raw_spread(s)
        if set_name == "test":
            ms = (time.process_time() - start) / len(s["partials"]) * 1e3
        raw[set_name] = [u for _, u in done]
        errors[set_name] = [point_errors(c, t) for (c, _), t in zip(done, s["truths"])]
        cds[set_name] = np.array([score_completion(c, t).cd_l1_fps_mm for (c, _), t in zip(done, s["truths"])])
    val = sets["validation"]
    cal = fit_calibration(
        errors["validation"],
        raw["validation"],
        val["real"],
        name,
        fitted_on="validation split of the shipped weights",
        form=form,
    )
    if isinstance(method, UncertainLearned) and method.calibration is not None:  # the prior the raw spread used
        cal = replace(cal, shape_prior=method.calibration.shape_prior)
    # leave one real validation berry out: its copies scored by a calibration fitted without them
    hits, count, lobo_loss = np.zeros(len(LEVELS)), 0, 0.0
    for group in np.unique(val["groups"][val["real"]]):
        out = val["groups"] == group
        keep = np.flatnonzero(~out)
        fold = fit_calibration(
            [errors["validation"][i] for i in keep],
            [raw["validation"][i] for i in keep],
            val["real"][keep],
            name,
            form=form,
        )
        for i in np.flatnonzero(out):
            sigma = fold.sigma(raw["validation"][i])
            hits += [np.sum(errors["validation"][i] <= fold.bound(sigma, q)) for q in LEVELS]
            count += len(sigma)
            lobo_loss += len(sigma) * np.mean(
                [pinball_loss(errors["validation"][i], fold.bound(sigma, q), q) for q in LEVELS]
            )
    row: dict = {"calibration": asdict(cal), "ms_per_berry": ms, "ms_plain_completion": base_ms}
    real_idx = np.flatnonzero(val["real"])
    sim_idx = np.flatnonzero(~val["real"])
    sig = {k: [cal.sigma(u) for u in v] for k, v in raw.items()}
    row["coverage"] = {
        "validation real (calibration sample)": coverage_of(
            [errors["validation"][i] for i in real_idx], [sig["validation"][i] for i in real_idx], cal
        ),
        "validation real (leave one berry out)": hits / count * 100,
        "validation simulated": coverage_of(
            [errors["validation"][i] for i in sim_idx], [sig["validation"][i] for i in sim_idx], cal
        ),
        "test": coverage_of(errors["test"], sig["test"], cal),
        "synthetic": coverage_of(errors["synthetic"], sig["synthetic"], cal),
    }
    row["spearman"] = {
        "validation real": sigma_spearman([sig["validation"][i] for i in real_idx], cds["validation"][real_idx]),
        "test": sigma_spearman(sig["test"], cds["test"]),
        "synthetic": sigma_spearman(sig["synthetic"], cds["synthetic"]),
    }
    row["within_berry_spearman"] = {
        "validation real": within_spearman(
            [sig["validation"][i] for i in real_idx], [errors["validation"][i] for i in real_idx]
        ),
        "test": within_spearman(sig["test"], errors["test"]),
        "synthetic": within_spearman(sig["synthetic"], errors["synthetic"]),
    }
    row["pinball_mm"] = {
        "validation real (leave one berry out)": lobo_loss / count,
        "test": pinball_of(errors["test"], sig["test"], cal),
        "synthetic": pinball_of(errors["synthetic"], sig["synthetic"], cal),
    }
    row["mean_sigma_mm"] = {k: float(np.mean(np.concatenate(v))) for k, v in sig.items()}
    row["mean_cd_l1_fps_mm"] = {k: float(v.mean()) for k, v in cds.items()}
    return row


def main() -> None:
    import torch

    torch.set_num_threads(1)
    if not (ARGS.data / "test").is_dir():
        sys.exit(f"no published pairs at {ARGS.data}")
    start = time.perf_counter()
    weights = ARGS.weights or DEFAULT_WEIGHTS
    if not load_sets_validation(weights):
        sys.exit(
            f"{weights} has no validation split to calibrate on (trained on every berry, its calibration is"
            " cross-fitted): score its stored calibrations with bench/bench_weights.py, or give --weights of a validated run"
        )
    sets = load_sets(ARGS.data, ARGS.synthetic, ARGS.seed, weights)
    print(
        "uncertainty benchmark: "
        + ", ".join(f"{k} {len(v['partials'])} pairs" for k, v in sets.items())
        + f" ({int(sets['validation']['real'].sum())} real validation pairs, "
        f"{len(np.unique(sets['validation']['groups'][sets['validation']['real']]))} berries); "
        f"{ARGS.samples} passes; loaded in {time.perf_counter() - start:.0f} s",
        flush=True,
    )
    learned = Learned(weights)
    learned.complete(sets["test"]["partials"][:8])  # warm up
    start = time.process_time()
    learned.complete(sets["test"]["partials"])
    base_ms = (time.process_time() - start) / len(sets["test"]["partials"]) * 1e3
    methods = {}
    for name in ARGS.methods.split(","):
        methods[name] = UncertainLearned(learned, UncertaintyConfig(method=name, samples=ARGS.samples))  # type: ignore[arg-type]
    if ARGS.finetune_seconds > 0:
        tuned = finetuned_dropout(ARGS.finetune_seconds)
        methods["mc_dropout, trained with dropout"] = UncertainLearned(
            tuned, UncertaintyConfig(method="mc_dropout", samples=ARGS.samples)
        )
        methods["mc_dropout, trained with dropout"]._mc_network = _dropout_on(tuned.network)
    if ARGS.ensemble:
        ensemble = Learned(ARGS.ensemble)
        stored = weights_calibrations(ARGS.ensemble)  # their priors (fitted on the same validation pairs)
        if load_sets_validation(ARGS.ensemble) != load_sets_validation(weights):
            sys.exit(f"{ARGS.ensemble} was validated on other pairs than {weights}")
        for name in ARGS.ensemble_methods.split(","):
            config = UncertaintyConfig(method=name, samples=ARGS.samples)  # type: ignore[arg-type]
            methods[f"ensemble weights: {name}"] = UncertainLearned(ensemble, config, stored[name])
    methods["oracle: each berry's true CD-L1 (diagnostic)"] = Oracle(learned)
    results = {}
    for name, method in methods.items():
        start = time.perf_counter()
        results[name] = evaluate(name, method, sets, base_ms, "proportional" if name == "constant" else "floor_gain")
        print(f"  {name}: {time.perf_counter() - start:.0f} s", flush=True)
    for name, method in methods.items():  # the raw spread with a per-level scale alone
        if name != "constant" and not isinstance(method, Oracle) and not name.startswith("ensemble weights"):
            results[f"{name}, per-level scale only"] = evaluate(name, method, sets, base_ms, form="proportional")
    report(results)
    if ARGS.json:
        ARGS.json.write_text(json.dumps(results, indent=1, default=lambda a: np.asarray(a).tolist()))


def _dropout_on(network):
    import copy

    import torch

    copied = copy.deepcopy(network)
    copied.eval()
    for module in copied.modules():
        if isinstance(module, torch.nn.Dropout):
            module.train()
    return copied


def report(results: dict) -> None:
    fmt = lambda c: "/".join(f"{x:.0f}" for x in c)  # noqa: E731
    print("\ncoverage of the 50/80/95 % bounds (% of points); calibrated on validation only")
    head = f"{'method':<46}{'val real':>11}{'val LOBO':>11}{'val sim':>11}{'test':>11}{'synthetic':>11}{'rho test':>9}{'rho val':>8}{'rho syn':>8}{'pinball LOBO':>13}{'pinball test':>13}{'ms/berry':>10}"
    print(head)
    for name, r in results.items():
        c, s = r["coverage"], r["spearman"]
        print(
            f"{name:<46}{fmt(c['validation real (calibration sample)']):>11}{fmt(c['validation real (leave one berry out)']):>11}"
            f"{fmt(c['validation simulated']):>11}{fmt(c['test']):>11}{fmt(c['synthetic']):>11}"
            f"{s['test']:>9.2f}{s['validation real']:>8.2f}{s['synthetic']:>8.2f}{r['pinball_mm']['validation real (leave one berry out)']:>13.4f}{r['pinball_mm']['test']:>13.4f}{r['ms_per_berry']:>10.1f}"
        )
    print("\nwithin-berry Spearman of each point's sigma and its error (nan: one sigma per berry)")
    print(f"{'method':<46}{'test':>9}{'val real':>10}{'synthetic':>10}")
    for name, r in results.items():
        w = r["within_berry_spearman"]
        print(f"{name:<46}{w['test']:>9.3f}{w['validation real']:>10.3f}{w['synthetic']:>10.3f}")
    print("\nmean CD-L1 at the truth's size of each method's completion (mm)")
    for name, r in results.items():
        cd = r["mean_cd_l1_fps_mm"]
        print(f"  {name:<46} " + "  ".join(f"{k} {v:.3f}" for k, v in cd.items()))
    base = next(iter(results.values()))["ms_plain_completion"]
    print(f"(the plain learned completion: {base:.1f} ms per berry in the same run, batches of 8)")
    print(
        "\ntargets: coverage within 5 points on the real validation berries (leave one berry out), within 8 on test; Spearman >= 0.5 on test"
    )
    nominal = np.array(LEVELS) * 100
    for name, r in results.items():
        val_ok = bool(np.all(np.abs(np.array(r["coverage"]["validation real (leave one berry out)"]) - nominal) <= 5))
        test_ok = bool(np.all(np.abs(np.array(r["coverage"]["test"]) - nominal) <= 8))
        rho_ok = bool(r["spearman"]["test"] >= 0.5)
        print(
            f"  {name:<46} validation {'PASS' if val_ok else 'FAIL'}  test {'PASS' if test_ok else 'FAIL'}  Spearman {'PASS' if rho_ok else 'FAIL'}"
        )
    print("\ncalibrations (stbtools.complete.uncertainty.Calibration):")
    for name, r in results.items():
        print(f"  {name}: {r['calibration']}")


if __name__ == "__main__":
    main()
