"""Exact-truth completion benchmark: synthetic pairs of the published template, every method beside
the floor (a refinement of the true shape started at the true pose against the same partial).

    .venv/bin/python bench/bench_floor.py [--pairs 64] [--seed 7] [--spin hanging|label] [--real]

Pairs: ``stbtools.synth.partials.exact_truth_pair`` (what ``stbtools synth partials`` writes) of
the published template (``template/strawberry_fruit.xyz``) at ``hanging_pose(rng)``, behind a leaf
hiding a share ``c ~ U(0, 0.4)`` of what the camera sees. The truth is the template at that pose
(893 points); everything is scored at the truth's size (``cd_l1_fps_mm``).

Rows: the floor (``align_template(partial, template, AlignConfig(depth_bias_m=0), init=pose)``: the
synthetic sensor has no translucency bias; also with the 1 mm that template completion assumes);
``learned``; the learned shape at the pose that fits the truth best (what no estimate from the
partial can beat); refinements of the learned pose against the partial with ``align_template``
(the learned canonical shape as the template, started at the network's pose, optionally at 4 spins
of it about the shape's long axis, the best scored kept); ``template`` (``TemplateFit`` with the
published template); ``annotate align`` (``align_template`` with its defaults). ``--spin label``
turns every pose by +-90 degrees (sd 15) about the template's long axis, the spin every real label
of ``train/`` has (hanging_pose's is 90 degrees from all of them); ``--spin mixed`` alternates.
``--real`` runs the learned variants on the validation split of the weights (``--weights``, default
the shipped ones; real and simulated berries) and on the 67 test pairs: what each costs there.

Target (issue): the default (learned) and ``annotate align`` (``align_template`` with its defaults
and the published template) within 0.15 mm of the floor, mean over at least 60 pairs.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import single_core

SEED_DATA = Path(__file__).resolve().parents[2] / "shared" / "seed-data"


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, default=SEED_DATA, help="the published seed data folder")
    p.add_argument("--pairs", type=int, default=64, help="synthetic pairs (at least 60 for the target)")
    p.add_argument("--seed", type=int, default=7, help="seeds poses, leaves and sensor noise")
    p.add_argument("--spin", choices=("hanging", "label", "mixed"), default="hanging")
    p.add_argument("--real", action="store_true", help="also score the learned variants on validation and test")
    p.add_argument("--weights", type=Path, help="the learned method's weights (default: the shipped ones)")
    p.add_argument("--json", type=Path, help="write the numbers here")
    p.add_argument("--no-pin", action="store_true")
    return p.parse_args()


ARGS = parse_args() if __name__ == "__main__" else None
if ARGS is not None:
    single_core(pin=not ARGS.no_pin)

import numpy as np
from scipy.spatial.transform import Rotation

from stbtools.align import AlignConfig, Template, align_template, make_template
from stbtools.geometry import transform_points
from stbtools.synth.partials import exact_truth_pair

LEAF_MAX = 0.4


def published_template(data: Path = SEED_DATA) -> Template:
    return make_template(np.loadtxt(data / "template" / "strawberry_fruit.xyz"))


def synthetic_pairs(template: Template, count: int, seed: int, spin: str = "hanging") -> list[dict]:
    """``count`` exact-truth pairs: pose, leaf coverage, partial (n, 3) and truth (893, 3), metres."""
    pairs = []
    for k in range(count):
        pair, cover = exact_truth_pair(template, seed, k, spin, LEAF_MAX)
        pairs.append({"pose": pair.transform, "coverage": cover, "partial": pair.partial, "truth": pair.complete})
    return pairs


class LearnedVariants:
    """The shipped network's pose, and refinements of it against the partial."""

    def __init__(self, weights: Path | None = None):
        import torch

        from stbtools.complete.learned import DEFAULT_WEIGHTS, UNIT_M, Learned, resample

        torch.set_num_threads(1)
        self.torch, self.unit, self.resample = torch, UNIT_M, resample
        self.weights = weights or DEFAULT_WEIGHTS
        self.learned = Learned(self.weights)
        self.shape = self.learned.network.shape.detach().numpy().astype(np.float64) * UNIT_M
        self.shape_template = make_template(self.shape)
        local = self.shape - self.shape.mean(0)
        self.axis = np.linalg.eigh(local.T @ local)[1][:, -1]  # the shape's long axis

    def poses(self, partials: list[np.ndarray]) -> np.ndarray:
        """(b, 4, 4): the network's shape-to-camera pose of each partial (its completion is
        ``transform_points(pose, self.shape)``, exactly ``Learned.complete``'s)."""
        centres = np.array([p.mean(0) for p in partials])
        x = np.stack(
            [(self.resample(p, self.learned.config.input_points) - c) / self.unit for p, c in zip(partials, centres)]
        )
        out = np.tile(np.eye(4), (len(partials), 1, 1))
        with self.torch.no_grad():
            for s in range(0, len(x), 8):
                r, t = self.learned.network.poses(self.torch.tensor(x[s : s + 8], dtype=self.torch.float32))[-1]
                out[s : s + 8, :3, :3] = r.numpy()
                out[s : s + 8, :3, 3] = t.numpy() * self.unit + centres[s : s + 8]
        return out

    def best_fit(self, truth: np.ndarray, pose: np.ndarray, spins: int = 8) -> float:
        """CD-L1 at the truth's size (mm) of the shape at the pose that fits the truth itself best:
        point-to-point ICP against the truth from ``pose`` turned to each of ``spins`` spins about
        the long axis (the network's spin can be far off), the best kept. No estimate from the
        partial can place this shape better."""
        from stbtools.metrics import score_completion

        return min(
            score_completion(
                transform_points(self.best_pose(truth, self.spun(pose, 360.0 * k / spins)), self.shape), truth
            ).cd_l1_fps_mm
            for k in range(spins)
        )

    def best_pose(self, truth: np.ndarray, pose: np.ndarray, iterations: int = 60) -> np.ndarray:
        """The shape's pose nearest ``pose`` that fits the truth itself best (point-to-point ICP,
        matched both ways)."""
        from scipy.spatial import cKDTree

        from stbtools.geometry import pose_from_pairs

        truth_tree, shape_tree = cKDTree(truth), cKDTree(self.shape)
        for _ in range(iterations):
            posed = transform_points(pose, self.shape)
            to_truth = truth_tree.query(posed)[1]
            to_shape = shape_tree.query(transform_points(np.linalg.inv(pose), truth))[1]
            pose = pose_from_pairs(
                np.concatenate([self.shape, self.shape[to_shape]]), np.concatenate([truth[to_truth], truth])
            )
        return pose

    def spun(self, pose: np.ndarray, degrees: float) -> np.ndarray:
        c = self.shape.mean(0)
        turn = np.eye(4)
        turn[:3, :3] = Rotation.from_rotvec(self.axis * np.radians(degrees)).as_matrix()
        turn[:3, 3] = c - turn[:3, :3] @ c
        return pose @ turn

    def refined(self, partial: np.ndarray, pose: np.ndarray, iterations: int, spins: int) -> np.ndarray:
        """The shape refined against the partial by trimmed two-way point-to-plane ICP
        (``align_template`` with ``init``), from the network's pose turned to each of ``spins``
        spins about the long axis; the best by the aligner's own score (visible Chamfer plus the
        free-space penalty)."""
        config = AlignConfig(refine_iterations=iterations, depth_bias_m=0.0)
        best, best_score = None, np.inf
        for k in range(spins):
            fit = align_template(partial, self.shape_template, config, init=self.spun(pose, 360.0 * k / spins))
            score = fit.visible_chamfer_m + config.free_space_weight_m * fit.free_space_violation
            if score < best_score:
                best, best_score = fit, score
        return best.apply(self.shape_template)


REFINEMENTS = {  # name -> (ICP iterations, spins)
    "learned + ICP 1 iteration": (1, 1),
    "learned + ICP 5 iterations": (5, 1),
    "learned + 4 spins + ICP 3": (3, 4),
    "learned + 4 spins + ICP 5": (5, 4),
}


def score_rows(
    variants: LearnedVariants, partials, truths, extra: dict | None = None
) -> dict[str, tuple[float, float]]:
    """{row: (mean CD-L1 at the truth's size mm, ms per berry)} for the learned variants (and
    ``extra``: name -> callable(partial) -> completion)."""
    from stbtools.metrics import score_completion

    rows: dict[str, tuple[float, float]] = {}
    start = time.perf_counter()
    poses = variants.poses(partials)
    base_ms = (time.perf_counter() - start) / len(partials) * 1e3
    rows["learned (default)"] = (
        float(
            np.mean(
                [score_completion(transform_points(p, variants.shape), t).cd_l1_fps_mm for p, t in zip(poses, truths)]
            )
        ),
        base_ms,
    )
    rows["learned shape at its best pose against the truth (no estimate can beat it)"] = (
        float(np.mean([variants.best_fit(t, p) for p, t in zip(poses, truths)])),
        float("nan"),
    )
    for name, (iterations, spins) in REFINEMENTS.items():
        start = time.perf_counter()
        done = [variants.refined(q, p, iterations, spins) for q, p in zip(partials, poses)]
        ms = (time.perf_counter() - start) / len(partials) * 1e3 + base_ms
        rows[name] = (float(np.mean([score_completion(c, t).cd_l1_fps_mm for c, t in zip(done, truths)])), ms)
    for name, fn in (extra or {}).items():
        start = time.perf_counter()
        done = [fn(q) for q in partials]
        ms = (time.perf_counter() - start) / len(partials) * 1e3
        rows[name] = (float(np.mean([score_completion(c, t).cd_l1_fps_mm for c, t in zip(done, truths)])), ms)
    return rows


def floor_rows(pairs: list[dict], template: Template) -> dict[str, tuple[float, float]]:
    from stbtools.metrics import score_completion

    rows = {}
    for name, config in (
        ("floor: true shape from the true pose, ICP (no depth bias)", AlignConfig(depth_bias_m=0.0)),
        ("floor with a 1 mm depth bias (as template completion assumes)", AlignConfig(depth_bias_m=0.001)),
    ):
        start = time.perf_counter()
        cds = [
            score_completion(
                align_template(p["partial"], template, config, init=p["pose"]).apply(template), p["truth"]
            ).cd_l1_fps_mm
            for p in pairs
        ]
        rows[name] = (float(np.mean(cds)), (time.perf_counter() - start) / len(pairs) * 1e3)
    return rows


def validation_and_test(data: Path, weights: Path) -> dict[str, tuple[list, list]]:
    """The validation pairs of the weights' own split (the published real and simulated berries,
    and any exact-truth pairs trained beside them) and the test pairs: (partials, truths)."""
    from stbtools.io.clouds import read_pair

    log = json.loads((Path(weights).parent / "train-log.json").read_text())
    sets: dict[str, tuple[list, list]] = {"validation, real": ([], []), "validation, simulated": ([], [])}
    for sample in log["val_samples"]:
        folder, stem = sample.rsplit("/", 1)
        if folder != "train":
            continue  # another folder trained beside train/ (its pairs are not here to read)
        pair = read_pair(data / "train" / f"{stem}.npz")
        key = "validation, real" if int(stem.rsplit("_", 1)[1]) >= 500 else "validation, simulated"
        sets[key][0].append(pair.partial)
        sets[key][1].append(pair.complete)
    test = [read_pair(f) for f in sorted((data / "test").glob("*.npz"))]
    sets["test"] = ([p.partial for p in test], [p.complete for p in test])
    return sets


def main() -> None:
    from stbtools.complete.template import TemplateFit

    if not (ARGS.data / "template" / "strawberry_fruit.xyz").is_file():
        sys.exit(f"no published template under {ARGS.data}")
    template = published_template(ARGS.data)
    start = time.perf_counter()
    pairs = synthetic_pairs(template, ARGS.pairs, ARGS.seed, ARGS.spin)
    print(
        f"exact-truth pairs: {len(pairs)} (spin {ARGS.spin}, seed {ARGS.seed}), leaf coverage 0 to {LEAF_MAX}, "
        f"partials of {min(len(p['partial']) for p in pairs)} to {max(len(p['partial']) for p in pairs)} points "
        f"({time.perf_counter() - start:.1f} s)"
    )
    variants = LearnedVariants(ARGS.weights)
    fit = TemplateFit(ARGS.data / "template" / "strawberry_fruit.xyz")
    partials, truths = [p["partial"] for p in pairs], [p["truth"] for p in pairs]
    rows = floor_rows(pairs, template)
    rows |= score_rows(
        variants,
        partials,
        truths,
        {
            "template (TemplateFit, published template)": lambda q: fit.complete([q])[0],
            "annotate align (align_template defaults, published template)": lambda q: align_template(q, template).apply(
                template
            ),
        },
    )
    floor = next(iter(rows.values()))[0]
    print(f"\n{'method':<62}{'CD-L1 mm':>10}{'- floor':>9}{'ms/berry':>10}")
    for name, (cd, ms) in rows.items():
        print(f"{name:<62}{cd:>10.3f}{cd - floor:>+9.3f}{ms:>10.1f}")
    print()
    for name in ("learned (default)", "annotate align (align_template defaults, published template)"):
        cd = rows[name][0]
        verdict = "PASS" if cd - floor <= 0.15 else "FAIL"
        print(f"target: {name} within 0.15 mm of the floor: {cd:.3f} - {floor:.3f} = {cd - floor:+.3f}  {verdict}")
    report = {"synthetic": {"pairs": len(pairs), "spin": ARGS.spin, "seed": ARGS.seed, "rows": rows}}
    if ARGS.real:
        print("\nthe learned variants on real data (mean CD-L1 at the truth's size, mm; ms per berry)")
        report["real"] = {}
        for name, (ps, ts) in validation_and_test(ARGS.data, variants.weights).items():
            real_rows = score_rows(variants, ps, ts)
            report["real"][name] = real_rows
            print(
                f"  {name} ({len(ps)} pairs): "
                + "; ".join(f"{k} {cd:.3f} ({ms:.0f} ms)" for k, (cd, ms) in real_rows.items())
            )
    if ARGS.json:
        ARGS.json.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
