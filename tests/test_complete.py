"""Completion methods, the folder runner and its metrics, on clouds with known answers."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from stbtools.cli.main import app
from stbtools.complete import CompleteConfig, make_completer
from stbtools.complete.geometric import fit_sphere
from stbtools.errors import ConfigError, InputError
from stbtools.io.clouds import CompletionPair, write_pair
from stbtools.metrics import chamfer_l1
from stbtools.types import Ellipsoid


def _berry_pair(seed: int, centre=(0.01, 0.02, 0.4)) -> tuple[np.ndarray, np.ndarray]:
    """The camera-facing half of a known spheroid (partial) and its whole surface (truth)."""
    rng = np.random.default_rng(seed)
    berry = Ellipsoid(np.array(centre), np.array([0.016, 0.02, 0.016]) * rng.uniform(0.9, 1.1), np.eye(3), "ripe")
    surface = berry.surface_points(2000)
    facing = ((surface - berry.centre_m) @ -berry.centre_m) > 0
    return surface[facing][::2], surface


def test_sphere_fit_recovers_a_known_sphere():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(500, 3))
    points = 0.015 * d / np.linalg.norm(d, axis=1, keepdims=True) + [0.0, 0.01, 0.3]
    centre, radius = fit_sphere(points)
    np.testing.assert_allclose(centre, [0.0, 0.01, 0.3], atol=1e-9)
    assert radius == pytest.approx(0.015, abs=1e-9)


@pytest.mark.parametrize("method,limit_mm", [("none", 6.0), ("mirror", 2.0), ("ellipsoid", 1.0)])
def test_methods_complete_a_known_berry(method, limit_mm):
    partial, truth = _berry_pair(1)
    (completed,) = make_completer(CompleteConfig(method)).complete([partial])
    error = chamfer_l1(completed, truth) * 1000
    assert error < limit_mm
    if method != "none":  # better than the partial itself
        assert error < chamfer_l1(partial, truth) * 1000 / 2


@pytest.mark.parametrize(
    "partial,message",
    [
        (np.zeros((3, 3)), "at least 10"),
        (np.full((50, 3), np.nan), "NaN"),
        (np.random.default_rng(0).normal(0, 20, (50, 3)) + 400, "millimetres"),
    ],
)
def test_bad_partials(partial, message):
    with pytest.raises(InputError, match=message):
        make_completer(CompleteConfig("ellipsoid")).complete([partial])


def test_unknown_method_and_options_of_another_method_are_refused():
    with pytest.raises(ConfigError, match="method must be one of 'learned', 'template'"):
        CompleteConfig("pointr")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="--template is an option of --method template, not of --method learned"):
        CompleteConfig("learned", template="default")
    with pytest.raises(ConfigError, match="--weights is an option of --method learned, not of --method mirror"):
        CompleteConfig("mirror", weights="w.pt")
    with pytest.raises(
        ConfigError, match="--template-scale is an option of --method template, not of --method learned"
    ):
        CompleteConfig("learned", template_scale="bounded")


def test_uncertainty_is_refused_for_a_method_without_sigma():
    with pytest.raises(ConfigError, match="--uncertainty tta is an option of --method learned only"):
        CompleteConfig("template", uncertainty="tta")
    assert CompleteConfig("ellipsoid").uncertainty_method() is None


def test_each_method_states_its_provenance_and_the_manifest_records_it(tmp_path):
    import hashlib

    from stbtools.complete import METHODS
    from stbtools.complete.learned import DEFAULT_WEIGHTS
    from stbtools.complete.run import complete_folder

    sha = hashlib.sha256(DEFAULT_WEIGHTS.read_bytes()).hexdigest()
    assert make_completer(CompleteConfig("learned")).provenance() == {"weights_sha256": sha}
    assert make_completer(CompleteConfig("learned", uncertainty="none")).provenance() == {"weights_sha256": sha}
    for method in ("template", "ellipsoid", "mirror", "none"):
        assert make_completer(CompleteConfig(method)).provenance() == {}
    assert [m for m, spec in METHODS.items() if spec.needs] == ["learned"]
    partial, truth = _berry_pair(0)
    write_pair(tmp_path / "in" / "b.npz", CompletionPair(partial, truth))
    complete_folder(tmp_path / "in", tmp_path / "out", CompleteConfig("learned"))
    assert json.loads((tmp_path / "out" / "manifest.json").read_text())["config"]["weights_sha256"] == sha


def test_cli_completes_a_folder_and_its_metrics_match_the_samples(tmp_path):
    for k in range(3):
        partial, truth = _berry_pair(k)
        write_pair(tmp_path / "in" / f"b{k}.npz", CompletionPair(partial, truth))
    (tmp_path / "in" / "bad.npz").write_bytes(b"not a zip")
    result = CliRunner().invoke(app, ["complete", str(tmp_path / "in"), str(tmp_path / "out"), "--method", "ellipsoid"])
    assert result.exit_code == 1  # one bad sample, the others done
    assert "bad: " in result.output and "malformed .npz" in result.output
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    per = [json.loads((tmp_path / "out" / f"b{k}.metrics.json").read_text())["cd_l1_mm"] for k in range(3)]
    assert metrics["samples"] == 3
    assert metrics["summary"]["cd_l1_mm"]["mean"] == pytest.approx(np.mean(per))
    assert "CD-L1" in metrics["definitions"]["cd_l1_mm"]
    assert (tmp_path / "out" / "b0.ply").exists() and not (tmp_path / "out" / "bad.ply").exists()


def test_cli_default_is_the_learned_method_and_a_folder_keeps_its_settings(tmp_path):
    from stbtools.io.clouds import read_cloud

    partial, truth = _berry_pair(5)
    write_pair(tmp_path / "in" / "b.npz", CompletionPair(partial, truth))
    assert CliRunner().invoke(app, ["complete", str(tmp_path / "in"), str(tmp_path / "out")]).exit_code == 0
    assert read_cloud(tmp_path / "out" / "b.ply").points.shape == (893, 3)  # the learned shape's points
    result = CliRunner().invoke(app, ["complete", str(tmp_path / "in"), str(tmp_path / "out"), "--method", "mirror"])
    assert result.exit_code != 0 and "'learned' -> 'mirror'" in result.output
    args = ["complete", str(tmp_path / "in"), str(tmp_path / "out"), "--method", "mirror", "--overwrite"]
    assert CliRunner().invoke(app, args).exit_code == 0


def test_metrics_summary_keeps_samples_scored_by_an_earlier_release(tmp_path):
    from stbtools.complete.run import summarise_metrics

    (tmp_path / "a.metrics.json").write_text(
        json.dumps({"sample": "a", "cd_l1_mm": 1.0, "cd_l1_fps_mm": 1.5, "n_pred": 9})
    )
    (tmp_path / "b.metrics.json").write_text(
        json.dumps({"sample": "b", "cd_l1_mm": 3.0, "n_pred": 9})
    )  # no cd_l1_fps_mm
    metrics = summarise_metrics(tmp_path, "mirror", ["a", "b"])
    assert metrics is not None and set(metrics.summary) == {"cd_l1_mm"} and metrics.summary["cd_l1_mm"].mean == 2.0


def test_published_test_pairs_baselines(seed_data, tmp_path):
    """Golden numbers on the 67 published test pairs (partial alone: the paper's 6.43 mm)."""
    result = CliRunner().invoke(app, ["complete", str(seed_data / "test"), str(tmp_path / "none"), "--method", "none"])
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "none" / "metrics.json").read_text())["summary"]
    assert summary["cd_l1_mm"]["mean"] == pytest.approx(6.43, abs=0.01)


def test_template_method_recovers_a_posed_template():
    from stbtools.complete.template import TemplateFit
    from stbtools.synth.partials import hanging_pose, synthetic_partial

    method = TemplateFit()
    pose = hanging_pose(np.random.default_rng(4))
    truth = method.template.points @ pose[:3, :3].T + pose[:3, 3]
    partial = synthetic_partial(method.template, pose, 0.4, seed=4)
    (completed,) = method.complete([partial])
    assert chamfer_l1(completed, truth) * 1000 < 1.0  # sensor noise and the 1 mm depth bias of AlignConfig
    assert chamfer_l1(partial, truth) * 1000 > 3.0  # the partial alone is far from it


def test_template_scale_bounded_fits_a_larger_berry_seen_from_three_sides_that_the_fixed_size_cannot():
    from stbtools.align import make_template
    from stbtools.synth.partials import hanging_pose, synthetic_partial

    fixed, bounded = (make_completer(CompleteConfig("template", template_scale=s)) for s in ("fixed", "bounded"))
    larger = make_template(fixed.template.points * 1.1, fixed.template.normals)  # type: ignore[attr-defined]
    pose = hanging_pose(np.random.default_rng(4))
    truth = larger.points @ pose[:3, :3].T + pose[:3, 3]
    centre = truth.mean(axis=0)
    views = []  # seen from three sides (the berry turned about its centre), as fused views see it
    for angle in (0.0, 0.8, -0.8):
        turn = np.eye(4)
        turn[:3, :3] = Rotation.from_rotvec([0.0, angle, 0.0]).as_matrix()
        turn[:3, 3] = centre - turn[:3, :3] @ centre
        seen = synthetic_partial(larger, turn @ pose, 0.4, seed=4)
        views.append((seen - turn[:3, 3]) @ turn[:3, :3])
    partial = np.concatenate(views)
    errors = [chamfer_l1(method.complete([partial])[0], truth) * 1000 for method in (fixed, bounded)]
    assert errors[1] < 1.0 < errors[0], errors


def test_learned_weights_load_and_bad_weights_fail_clearly(tmp_path):
    import torch

    from stbtools.complete.learned import DEFAULT_WEIGHTS, Learned

    partial, truth = _berry_pair(2)
    (completed,) = Learned().complete([partial])
    assert completed.shape == (893, 3) and chamfer_l1(completed, truth) * 1000 < 3.0
    (tmp_path / "cut.pt").write_bytes(DEFAULT_WEIGHTS.read_bytes()[:5000])
    with pytest.raises(InputError, match="not a readable weights file") as err:
        Learned(tmp_path / "cut.pt")
    assert err.value.path == tmp_path / "cut.pt"
    blob = torch.load(DEFAULT_WEIGHTS, weights_only=True)
    torch.save({**blob, "version": 99}, tmp_path / "v99.pt")
    with pytest.raises(InputError, match="version 99; this stbtools reads version 1"):
        Learned(tmp_path / "v99.pt")


def test_learned_golden_number_on_published_test_pairs(seed_data):
    """Every 7th published test pair: a regression guard on the shipped weights."""
    from stbtools.complete.learned import Learned
    from stbtools.io.clouds import read_pair

    pairs = [read_pair(p) for p in sorted((seed_data / "test").glob("*.npz"))[::7]]
    completed = Learned().complete([p.partial for p in pairs])
    mean_mm = np.mean([chamfer_l1(c, p.complete) for c, p in zip(completed, pairs)]) * 1000
    assert mean_mm == pytest.approx(1.521, abs=0.02)  # measured here (on all 67: 1.561)


def test_split_keeps_copies_together_and_ignores_added_folders():
    from stbtools.pairs import split_by_group

    real = [f"real:{k // 3}" for k in range(60)]  # 20 berries, three copies each
    train, val = split_by_group(real, 0.2, seed=3)
    held = {real[i] for i in val}
    assert len(held) == 4 and not held & {real[i] for i in train}
    _, val_more = split_by_group(real + [f"synth:{k}" for k in range(50)], 0.2, seed=3)
    assert [i for i in val_more if i < 60] == list(val)  # the real split is unchanged


def test_sampled_chamfer_is_the_full_one_in_expectation():
    import torch
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    from stbtools.complete.train import sampled_chamfer_l1

    rng = np.random.default_rng(0)
    shape = torch.tensor(rng.normal(size=(300, 3)), requires_grad=True)
    rotation = torch.tensor(Rotation.random(2, random_state=1).as_matrix())
    offset = torch.tensor([[0.5, 0.0, 0.0], [0.0, -0.3, 0.2]])
    targets = torch.tensor(rng.normal(size=(2, 200, 3)))
    posed = (shape @ rotation.transpose(1, 2) + offset[:, None]).detach().numpy()
    full = np.mean([chamfer_l1(p, t) for p, t in zip(posed, targets.numpy())])
    trees, shape_tree = [cKDTree(t) for t in targets.numpy()], cKDTree(shape.detach().numpy())

    def sampled(counts):
        return sampled_chamfer_l1(shape, shape_tree, rotation, offset, targets, trees, counts, rng, torch)

    assert sampled((1000, 1000)).item() == pytest.approx(full, rel=1e-9)
    draws = [sampled((60, 40)) for _ in range(300)]
    assert np.mean([d.item() for d in draws]) == pytest.approx(full, rel=0.02)
    draws[0].backward()
    assert shape.grad.abs().sum() > 0


def _write_copied_berries(folder, berries) -> None:
    """Published-format pairs: each berry saved three times, translated, as published."""
    from scipy.spatial.transform import Rotation

    for berry in berries:
        partial, truth = _berry_pair(berry)
        turn = Rotation.random(random_state=berry).as_matrix()
        for copy in range(3):
            pose = np.eye(4)
            pose[:3, :3], pose[:3, 3] = turn, [0.01 * copy, 0.0, 0.0]
            write_pair(
                folder / f"processed_dataset_{3 * berry + copy}.npz",
                CompletionPair(partial + pose[:3, 3], truth + pose[:3, 3], pose),
            )


SMALL_TRAINING = ["--epochs", "3", "--batch-size", "4", "--width", "32", "--shape-points", "256", "--threads", "1"]


@pytest.mark.slow
def test_cli_trains_weights_that_the_learned_method_loads(tmp_path):
    """A few epochs of a small network on four berries saved three times each, as published."""
    from stbtools.complete.learned import Learned

    _write_copied_berries(tmp_path / "pairs", range(4))
    args = ["train", str(tmp_path / "pairs"), str(tmp_path / "w"), *SMALL_TRAINING, "--val-fraction", "0.25"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    log = json.loads((tmp_path / "w" / "train-log.json").read_text())
    assert len(log["history"]) == 3 and log["train_pairs"] == 9 and log["val_pairs"] == 3
    assert {s.split("_")[-1] for s in log["val_samples"]} in (
        {"0", "1", "2"},
        {"3", "4", "5"},
        {"6", "7", "8"},
        {"9", "10", "11"},
    )
    (completed,) = Learned(tmp_path / "w" / "posenet.pt").complete([_berry_pair(9)[0]])
    assert completed.shape == (256, 3) and np.isfinite(completed).all()
    assert (tmp_path / "w" / "curve.png").stat().st_size > 0
    # The new weights' sigma is calibrated on the same validation pairs and stored beside them.
    weights = str(tmp_path / "w" / "posenet.pt")
    stored = json.loads((tmp_path / "w" / "posenet.calibration.json").read_text())
    assert stored["residual_point"] == log["calibration"]
    # The per-point prior is fitted on those pairs too; the per-berry residual has none.
    assert len(stored["residual_point"]["shape_prior"]) == 10 and stored["residual"]["shape_prior"] == []
    assert CompleteConfig(weights=weights).uncertainty_method() == "residual_point"
    ((points, sigma),) = make_completer(CompleteConfig(weights=weights)).complete_with_sigma([_berry_pair(9)[0]])
    assert np.array_equal(points, completed) and sigma.shape == (256,) and (sigma > 0).all()
    # every method of one network is calibrated on them; weights calibrated before it was are named
    assert set(stored) == {"residual_point", "residual", "residual_tta", "tta", "mc_dropout", "constant"}
    ((_, tta),) = make_completer(CompleteConfig(weights=weights, uncertainty="tta")).complete_with_sigma(
        [_berry_pair(9)[0]]
    )
    assert tta.shape == (256,) and (tta > 0).all()
    del stored["tta"]
    (tmp_path / "w" / "posenet.calibration.json").write_text(json.dumps(stored))
    with pytest.raises(ConfigError, match="no calibration for it in .*posenet.calibration.json"):
        make_completer(CompleteConfig(weights=weights, uncertainty="tta"))


def test_a_failing_calibration_keeps_the_weights_log_and_curve(tmp_path, monkeypatch):
    """The calibration runs after the last epoch: whatever fails there, the run's record stays."""
    import stbtools.complete.uncertainty as uncertainty

    def broken(*args, **kwargs):
        raise RuntimeError("calibration failed")

    monkeypatch.setattr(uncertainty, "calibrate", broken)
    _write_copied_berries(tmp_path / "pairs", range(4))
    args = ["train", str(tmp_path / "pairs"), str(tmp_path / "w"), *SMALL_TRAINING, "--val-fraction", "0.25"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code != 0 and "calibration failed" in result.output
    log = json.loads((tmp_path / "w" / "train-log.json").read_text())
    assert len(log["history"]) == 3 and "calibration" not in log
    assert (tmp_path / "w" / "curve.png").stat().st_size > 0 and (tmp_path / "w" / "posenet.pt").is_file()
    assert not (tmp_path / "w" / "posenet.calibration.json").exists()


def test_fine_tuning_starts_from_the_given_weights_and_keeps_their_network(tmp_path):
    from stbtools.complete.learned import load_weights, weights_digest

    _write_copied_berries(tmp_path / "pairs", range(4))
    first = ["train", str(tmp_path / "pairs"), str(tmp_path / "a"), *SMALL_TRAINING, "--val-fraction", "0"]
    assert CliRunner().invoke(app, first).exit_code == 0
    start = tmp_path / "a" / "posenet.pt"
    args = ["train", str(tmp_path / "pairs"), str(tmp_path / "b"), "--epochs", "1", "--batch-size", "4"]
    args += ["--threads", "1", "--val-fraction", "0", "--learning-rate", "1e-12", "--init-weights", str(start)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    log = json.loads((tmp_path / "b" / "train-log.json").read_text())
    assert log["init_weights"] == {"path": str(start), "sha256": weights_digest(start)}
    (before, net_before), (after, net_after) = load_weights(start), load_weights(tmp_path / "b" / "posenet.pt")
    assert net_after == net_before and net_after.shape_points == 256  # not the default 893
    # A step of 1e-12 leaves the weights where they started: the run began from them.
    for name, value in before.state_dict().items():
        np.testing.assert_allclose(after.state_dict()[name].numpy(), value.numpy(), atol=1e-6)
    bad = CliRunner().invoke(app, [*args[:2], str(tmp_path / "c"), *args[3:-1], str(tmp_path / "none.pt")])
    assert bad.exit_code == 2 and "no such weights file" in bad.output and not (tmp_path / "c").exists()


def test_cli_trains_on_every_pair_and_validates_on_a_given_folder(tmp_path):
    _write_copied_berries(tmp_path / "pairs", range(3))
    _write_copied_berries(tmp_path / "held", [7])
    args = ["train", str(tmp_path / "pairs"), str(tmp_path / "w"), *SMALL_TRAINING, "--val", str(tmp_path / "held")]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    log = json.loads((tmp_path / "w" / "train-log.json").read_text())
    assert log["train_pairs"] == 9 and log["val_pairs"] == 3
    assert log["val_samples"] == [f"held/processed_dataset_{i}" for i in (21, 22, 23)]
    missing = CliRunner().invoke(app, [*args[:-1], str(tmp_path / "nowhere")])
    assert missing.exit_code != 0 and "nowhere" in missing.output


def test_pairs_of_folders_with_one_name_keep_apart(tmp_path):
    from stbtools.pairs import load_pairs

    _write_copied_berries(tmp_path / "a" / "train", [0])
    _write_copied_berries(tmp_path / "b" / "train", [1])
    alone = load_pairs([tmp_path / "a" / "train"])
    both = load_pairs([tmp_path / "a" / "train", tmp_path / "b" / "train"])
    assert alone.stems[0] == "train/processed_dataset_0"
    assert both.stems[:3] == [f"a/train/processed_dataset_{i}" for i in range(3)]
    assert len(set(both.stems)) == 6 and len({g.split(":")[0] for g in both.groups}) == 2


def test_weight_decay_reaches_the_optimiser(tmp_path):
    import torch

    from stbtools.complete.learned import NetConfig
    from stbtools.complete.train import TrainConfig, train
    from stbtools.pairs import load_pairs

    _write_copied_berries(tmp_path / "pairs", range(3))
    pairs, net = load_pairs([tmp_path / "pairs"]), NetConfig(width=32, shape_points=256)
    shapes = []
    for decay in (0.0, 0.5):
        config = TrainConfig(epochs=2, batch_size=4, threads=1, val_fraction=0.34, weight_decay=decay)
        train(pairs, tmp_path / str(decay), config, net)
        shapes.append(torch.load(tmp_path / str(decay) / "posenet.pt", weights_only=True)["state_dict"]["shape"])
    assert not torch.equal(*shapes)


def test_cli_trains_on_every_berry_without_validation_and_keeps_the_last_epoch(tmp_path):
    import torch

    _write_copied_berries(tmp_path / "pairs", range(3))
    args = ["train", str(tmp_path / "pairs"), str(tmp_path / "w"), *SMALL_TRAINING, "--val-fraction", "0"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "no validation: weights of the last epoch (3)" in " ".join(result.output.split())
    log = json.loads((tmp_path / "w" / "train-log.json").read_text())
    assert log["train_pairs"] == 9 and log["val_pairs"] == 0 and log["val_samples"] == []
    assert log["kept_epoch"] == 3 and log["best_val_cd_l1_mm"] is None
    assert all(h["val_cd_l1_mm"] is None for h in log["history"])
    assert torch.load(tmp_path / "w" / "posenet.pt", weights_only=True)["log"]["best_epoch"] == 3
    assert not (tmp_path / "w" / "posenet.calibration.json").exists()  # nothing to calibrate on
    bad = CliRunner().invoke(app, [*args[:-1], "1"])
    assert bad.exit_code != 0 and "val_fraction" in bad.output


def test_folds_keep_every_berry_in_one_fold_and_share_out_each_folder():
    from stbtools.pairs import folds_by_group

    groups = [f"real:{k // 3}" for k in range(30)] + [f"synth:{k}" for k in range(7)]  # 10 + 7 berries
    folds = folds_by_group(groups, 4, seed=1)
    assert sorted(np.concatenate(folds)) == list(range(len(groups)))  # every pair in exactly one fold
    where = {}
    for k, fold in enumerate(folds):
        for i in fold:
            assert where.setdefault(groups[i], k) == k  # no berry straddles two folds
    berries = [{groups[i] for i in fold} for fold in folds]
    assert sorted(len(b) for b in berries) == [4, 4, 4, 5]
    assert all(2 <= sum(g.startswith("real") for g in b) <= 3 for b in berries)
    assert [list(f) for f in folds_by_group(groups, 4, seed=1)] == [list(f) for f in folds]  # seeded
    with pytest.raises(ConfigError, match="at most one per berry"):
        folds_by_group(groups, 18, seed=1)


def test_paired_difference_of_recipes_on_the_same_folds():
    """Known scores in: the spread over folds and seeds and the paired difference out."""
    from stbtools.complete.learned import NetConfig
    from stbtools.complete.train import Recipe, TrainConfig, _recipe_scores
    from stbtools.io.documents import FoldScore

    shipped = [FoldScore(k, s, 3, 1.0 + k + 0.1 * s) for k in range(3) for s in range(2)]
    better = [FoldScore(k, s, 3, 0.8 + k + 0.1 * s + (0.02 if k == 1 else 0.0)) for k in range(3) for s in range(2)]
    scores = _recipe_scores(Recipe("given", TrainConfig(), NetConfig()), better, 3, (0, 1), shipped)
    assert scores.mean_cd_l1_mm == pytest.approx(np.mean([b.cd_l1_mm for b in better]))
    assert scores.fold_std_mm == pytest.approx(np.std([0.85, 1.87, 2.85], ddof=1))
    assert scores.seed_std_mm == pytest.approx(np.std([1.8 + 0.02 / 3, 1.9 + 0.02 / 3], ddof=1))
    diff = np.array([-0.2, -0.2, -0.18, -0.18, -0.2, -0.2])
    assert scores.against_shipped.mean_mm == pytest.approx(diff.mean())
    assert scores.against_shipped.standard_error_mm == pytest.approx(np.std(diff, ddof=1) / np.sqrt(6))
    assert (scores.against_shipped.networks, scores.against_shipped.lower) == (6, 6)
    # Runs on other partitions pool by concatenation; networks that do not pair are refused.
    from stbtools.complete.train import paired_difference

    pooled = paired_difference(better + better[:2], shipped + [FoldScore(0, 0, 3, 0.7), FoldScore(0, 1, 3, 0.9)])
    assert (pooled.networks, pooled.lower) == (8, 6) and pooled.mean_mm == pytest.approx((diff.sum() + 0.1 - 0.0) / 8)
    with pytest.raises(ValueError, match="same folds and seeds"):
        paired_difference(better[::-1], shipped)


@pytest.mark.slow
def test_cli_cross_validates_a_recipe_against_the_shipped_one(tmp_path, monkeypatch):
    from stbtools.io.documents import read_cross_validation

    _write_copied_berries(tmp_path / "pairs", range(4))
    _write_copied_berries(tmp_path / "extra", range(10, 12))  # trained by the compared recipe only
    args = ["train", str(tmp_path / "pairs"), str(tmp_path / "cv"), "--epochs", "1", "--threads", "1"]
    compared = ["--width", "32", "--extra", str(tmp_path / "extra")]
    result = CliRunner().invoke(app, [*args, "--folds", "2", "--seeds", "2", *compared])
    assert result.exit_code == 0, result.output
    report = read_cross_validation(tmp_path / "cv" / "cross-validation.json")
    # The extra berries are never scored: the folds hold the dataset's berries alone.
    assert report.fold_berries == [2, 2] and report.fold_pairs == [6, 6] and report.seeds == [0, 1]
    shipped, given = report.recipes
    assert (shipped.name, shipped.net["width"], given.net["width"], given.config["epochs"]) == ("shipped", 256, 32, 1)
    assert (given.name, given.extra_pairs, shipped.extra_pairs) == ("width=32 +extra", 6, 0)
    assert len(given.scores) == 4 and given.against_shipped.networks == 4 and shipped.against_shipped is None
    assert all(s.pairs == 6 and np.isfinite(s.cd_l1_mm) for s in given.scores)
    assert "cross-validation by berry" in result.output and "- shipped" in result.output
    assert f"{given.against_shipped.mean_mm:+.3f}" in result.output
    # Each network is printed as it is scored, the recipes taking turns in each fold and seed.
    lines = [line.split(":")[0] + line.split(":")[1] for line in result.output.splitlines() if ": fold " in line]
    assert lines[:3] == ["shipped fold 0, seed 0", "width=32 +extra fold 0, seed 0", "shipped fold 0, seed 1"]
    assert len(lines) == 8
    # The shipped networks of that run, reused: the same scores, and only the compared recipe trains.
    import stbtools.complete.train as training

    trained, real_train = [], training.train
    monkeypatch.setattr(
        training, "train", lambda pairs, *a, **k: trained.append(len(pairs.stems)) or real_train(pairs, *a, **k)
    )
    earlier = ["--shipped-from", str(tmp_path / "cv" / "cross-validation.json")]
    reuse = [*args[:2], str(tmp_path / "reused"), *args[3:], "--folds", "2", "--seeds", "2", *compared, *earlier]
    result = CliRunner().invoke(app, reuse)
    assert result.exit_code == 0, result.output
    again = read_cross_validation(tmp_path / "reused" / "cross-validation.json")
    assert again.recipes == report.recipes and trained == [12] * 4  # the compared recipe's 6 + 6 extra pairs
    # --equal-steps: the compared recipe takes the shipped networks' optimiser steps, not their epochs.
    runs = []
    monkeypatch.setattr(
        training,
        "train",
        lambda pairs, out, config, *a, **k: (
            runs.append((len(pairs.stems), config.epochs, config.batch_size)) or real_train(pairs, out, config, *a, **k)
        ),
    )
    steps = ["train", str(tmp_path / "pairs"), str(tmp_path / "steps"), "--epochs", "6", "--threads", "1"]
    compared_steps = ["--folds", "2", "--batch-size", "4", "--extra", str(tmp_path / "extra"), "--equal-steps"]
    result = CliRunner().invoke(app, [*steps, *compared_steps])
    assert result.exit_code == 0, result.output
    # shipped: 6 epochs of one batch (6 pairs, batches of 32); compared: 12 pairs in 3 batches, so 2 epochs
    assert runs == [(6, 6, 32), (12, 2, 4)] * 2
    assert training.matched_epochs(training.TrainConfig(epochs=6), 6, training.TrainConfig(batch_size=4), 12) == 2
    recipe = read_cross_validation(tmp_path / "steps" / "cross-validation.json").recipes[1]
    assert recipe.equal_steps and recipe.name == "batch_size=4 +extra (equal steps)" and recipe.config["epochs"] == 6
    # Made on other folds or with other settings, it is refused in one line.
    epochs = [str(tmp_path / "pairs"), str(tmp_path / "cv2"), "--epochs", "2", "--threads", "1"]
    for bad, problem in (([*args[1:], "--folds", "2", "--seeds", "2", "--seed", "1"], "fold seed, training seeds"),
                         ([*epochs, "--folds", "2"], "training settings")):  # fmt: skip
        result = CliRunner().invoke(app, ["train", *bad, *earlier])
        assert result.exit_code != 0 and f"differs from 'shipped' in its {problem}" in result.output, result.output
    # The shipped recipe given as the compared one is trained once.
    once = ["train", str(tmp_path / "pairs"), str(tmp_path / "once"), "--epochs", "1", "--threads", "1", "--folds", "2"]
    assert CliRunner().invoke(app, once).exit_code == 0
    assert [r.name for r in read_cross_validation(tmp_path / "once" / "cross-validation.json").recipes] == ["shipped"]
    for bad, message in (
        (["--folds", "5"], "at most one per berry"),
        (["--folds", "2", "--val", str(tmp_path / "pairs")], "takes no --val"),
        (["--extra", str(tmp_path / "extra")], "--extra, --equal-steps and --shipped-from belong to a recipe"),
        (["--equal-steps"], "--extra, --equal-steps and --shipped-from belong to a recipe compared by --folds"),
        (["--folds", "2", "--extra", str(tmp_path / "none")], "no .npz completion pairs"),
    ):
        result = CliRunner().invoke(app, [*args, *bad])
        assert result.exit_code != 0 and message in result.output, result.output


def test_cli_trains_an_ensemble_that_the_learned_method_loads_with_its_sigma(tmp_path):
    """Three members fine-tuned from one small network: one weights file, calibrated on the
    validation berries that no member saw, each member's run beside it."""
    import torch

    from stbtools.complete.learned import is_ensemble, load_weights

    _write_copied_berries(tmp_path / "pairs", range(6))
    first = ["train", str(tmp_path / "pairs"), str(tmp_path / "a"), *SMALL_TRAINING, "--val-fraction", "0"]
    assert CliRunner().invoke(app, first).exit_code == 0
    start = str(tmp_path / "a" / "posenet.pt")
    args = ["train", str(tmp_path / "pairs"), str(tmp_path / "e"), "--epochs", "2", "--batch-size", "4"]
    args += ["--threads", "1", "--val-fraction", "0.2", "--init-weights", start, "--ensemble", "3"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "ensemble of 3: consensus CD-L1" in " ".join(result.output.split())
    log = json.loads((tmp_path / "e" / "train-log.json").read_text())
    assert log["members"] == ["members/0", "members/1", "members/2"] and log["val_pairs"] == 3
    validated = set(log["val_samples"])
    seen = []
    for member in log["members"]:
        own = json.loads((tmp_path / "e" / member / "train-log.json").read_text())
        held = set(own["val_samples"])  # its fold, which chose its epoch
        assert not held & validated and own["train_pairs"] + len(held) == log["train_pairs"] == 15
        seen.append(held)
    assert set().union(*seen) | validated == {f"pairs/processed_dataset_{i}" for i in range(18)}
    network, _ = load_weights(tmp_path / "e" / "posenet.pt")
    # the canonical shape stayed frozen: every member's is the starting network's
    shape = torch.load(start, weights_only=True)["state_dict"]["shape"]
    assert is_ensemble(network) and all(torch.equal(m.shape, shape) for m in network.members)
    weights = str(tmp_path / "e" / "posenet.pt")
    stored = json.loads((tmp_path / "e" / "posenet.calibration.json").read_text())
    assert set(stored) == {"residual_point", "residual", "ensemble", "ensemble_point"}
    assert CompleteConfig(weights=weights).uncertainty_method() == "residual_point"
    chosen = make_completer(CompleteConfig(weights=weights, uncertainty="ensemble"))
    ((points, sigma),) = chosen.complete_with_sigma([_berry_pair(9)[0]])
    assert points.shape == (256, 3) and sigma.shape == (256,) and (sigma > 0).all()
    ((_, raw),) = chosen.raw_spread([_berry_pair(9)[0]])
    assert np.ptp(raw) > 0  # the members' disagreement differs from point to point
    # run again into the same folder, the finished members are kept; with other settings, trained anew
    made = (tmp_path / "e" / "members" / "0" / "posenet.pt").stat().st_mtime_ns
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 0, again.output
    assert (tmp_path / "e" / "members" / "0" / "posenet.pt").stat().st_mtime_ns == made
    other = CliRunner().invoke(app, [*args, "--learning-rate", "1e-4"])
    assert other.exit_code == 0 and "member 0: 2 epochs" in other.output
    for bad, message in (
        (["--ensemble", "1"], "--ensemble K needs K >= 2"),
        (["--init-weights", str(tmp_path / "none.pt")], "no such weights file"),
        (["--val-fraction", "0"], "an ensemble needs validation berries to calibrate on"),
    ):
        broken = CliRunner().invoke(app, [*args[:2], str(tmp_path / "x"), *args[3:], *bad])
        assert broken.exit_code != 0 and message in broken.output
    without = [a for a in args if a not in ("--init-weights", start)]
    assert "needs K >= 2 and --init-weights" in CliRunner().invoke(app, without).output
    with pytest.raises(ConfigError, match="--uncertainty ensemble needs ensemble weights"):
        make_completer(CompleteConfig(weights=str(tmp_path / "a" / "posenet.pt"), uncertainty="ensemble"))


def test_cli_calibrates_a_final_model_on_every_berry_cross_fitted(tmp_path):
    """--val-fraction 0 --calibrate-folds 2: the final model is what --val-fraction 0 trains, and its
    sigma is fitted on out-of-fold completions of two networks that each never saw their fold."""
    import torch

    from stbtools.complete.learned import Learned
    from stbtools.complete.train import calibration_fold_networks
    from stbtools.complete.uncertainty import calibrate
    from stbtools.io.documents import read_train_log
    from stbtools.pairs import load_pairs

    _write_copied_berries(tmp_path / "pairs", range(5))
    args = ["train", str(tmp_path / "pairs"), str(tmp_path / "w"), *SMALL_TRAINING, "--val-fraction", "0"]
    result = CliRunner().invoke(app, [*args, "--calibrate-folds", "2"])
    assert result.exit_code == 0, result.output
    assert "sigma calibrated on 2 folds' out-of-fold completions" in " ".join(result.output.split())
    plain = CliRunner().invoke(app, [*args[:2], str(tmp_path / "plain"), *args[3:]])
    assert plain.exit_code == 0, plain.output
    final, alone = (torch.load(tmp_path / d / "posenet.pt", weights_only=True)["state_dict"] for d in ("w", "plain"))
    assert all(torch.equal(final[name], alone[name]) for name in alone)  # the same final model
    pairs = load_pairs([tmp_path / "pairs"])
    held_out, seen = [], []
    networks = calibration_fold_networks(tmp_path / "w")
    assert [w for w, _ in networks] == [tmp_path / "w" / "calibration-folds" / str(k) / "posenet.pt" for k in (0, 1)]
    (tmp_path / "w" / "calibration-folds" / "2").mkdir()  # a fold network still training: no log yet
    assert calibration_fold_networks(tmp_path / "w") == networks
    (tmp_path / "w" / "calibration-folds" / "2").rmdir()
    for k, (weights, fold) in enumerate(networks):
        assert fold == read_train_log(weights.parent / "train-log.json")
        held = [pairs.stems.index(s) for s in fold.val_samples]
        assert fold.train_pairs + len(held) == 15 and fold.seed == 1 + k
        assert len({pairs.groups[i] for i in held}) in (2, 3)  # whole berries
        seen.append(set(fold.val_samples))
        held_out.append((Learned(weights), [pairs.partials[i] for i in held], [pairs.completes[i] for i in held]))
    assert not seen[0] & seen[1] and seen[0] | seen[1] == set(pairs.stems)
    with pytest.raises(InputError, match="not a run of train --calibrate-folds"):
        calibration_fold_networks(tmp_path / "plain")
    stored = json.loads((tmp_path / "w" / "posenet.calibration.json").read_text())
    log = json.loads((tmp_path / "w" / "train-log.json").read_text())
    assert (
        stored["residual_point"] == log["calibration"]
        and "out-of-fold completions of 15 pairs" in log["calibration"]["fitted_on"]
    )
    refit = calibrate(held_out, fitted_on=log["calibration"]["fitted_on"])["residual_point"]
    assert refit.scale == pytest.approx(stored["residual_point"]["scale"], rel=1e-9)
    assert list(refit.shape_prior) == pytest.approx(stored["residual_point"]["shape_prior"], rel=1e-9)
    assert CompleteConfig(weights=str(tmp_path / "w" / "posenet.pt")).uncertainty_method() == "residual_point"
    # run again into the same folder: every network is kept, the calibration is the same
    made = [(tmp_path / "w" / d / "posenet.pt").stat().st_mtime_ns for d in ("", "calibration-folds/0")]
    again = CliRunner().invoke(app, [*args, "--calibrate-folds", "2"])
    assert again.exit_code == 0, again.output
    assert [(tmp_path / "w" / d / "posenet.pt").stat().st_mtime_ns for d in ("", "calibration-folds/0")] == made
    assert json.loads((tmp_path / "w" / "posenet.calibration.json").read_text()) == stored
    for bad in (
        [*args[:-1], "0.2", "--calibrate-folds", "2"],
        [*args, "--calibrate-folds", "1"],
        [*args, "--calibrate-folds", "2", "--folds", "2"],
    ):
        broken = CliRunner().invoke(app, [bad[0], bad[1], str(tmp_path / "x"), *bad[3:]])
        assert broken.exit_code != 0 and "--calibrate-folds K (K >= 2)" in " ".join(broken.output.split())
        assert not (tmp_path / "x").exists()
