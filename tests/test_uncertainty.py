"""The per-point uncertainty prototype: calibration on known distributions, and the learned
completion with sigma (same completion as the plain method, finite positive sigma, seeded)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from stbtools.complete.uncertainty import (
    LEVELS,
    Calibration,
    UncertaintyConfig,
    coverage,
    fit_calibration,
    fit_shape_prior,
    pinball_loss,
    point_errors,
    shape_prior,
    shape_prior_design,
)
from stbtools.errors import ConfigError, InputError


def _known(seed: int, pairs: int = 40, points: int = 300):
    """Errors |N(0, s)| with a per-pair s that the raw spread knows up to a floor."""
    rng = np.random.default_rng(seed)
    spread = rng.uniform(0.5, 3.0, pairs)
    raw = [np.full(points, s) for s in spread]
    errors = [np.abs(rng.normal(0, np.sqrt(0.5**2 + s**2), points)) for s in spread]
    return errors, raw


def test_calibration_covers_nominal_on_new_pairs_of_the_same_law():
    errors, raw = _known(0)
    cal = fit_calibration(errors, raw, [True] * len(errors), "known")
    assert cal.gain > 0
    new_errors, new_raw = _known(1)
    sigma = [cal.sigma(u) for u in new_raw]
    got = coverage(np.concatenate(new_errors), np.concatenate(sigma), cal)
    for level in LEVELS:
        assert got[level] == pytest.approx(level, abs=0.03)
    # sigma is an RMS error: mean(e^2 / sigma^2) = 1 on the calibration sample
    ratio = np.concatenate(errors) / np.concatenate([cal.sigma(u) for u in raw])
    assert np.mean(ratio**2) == pytest.approx(1.0, rel=1e-9)


def test_an_informative_spread_beats_a_constant_one():
    errors, raw = _known(2)
    informed = fit_calibration(errors, raw, [True] * len(errors), "known")
    flat = fit_calibration(
        errors, [np.ones_like(u) for u in raw], [True] * len(errors), "constant", form="proportional"
    )
    e = np.concatenate(errors)
    loss = lambda cal, r: np.mean([pinball_loss(e, cal.bound(cal.sigma(r), q), q) for q in LEVELS])  # noqa: E731
    assert loss(informed, np.concatenate(raw)) < 0.9 * loss(flat, np.ones_like(e))


def test_level_set_sets_the_multipliers():
    errors, raw = _known(3)
    half = [k < 20 for k in range(len(errors))]
    cal = fit_calibration(errors, raw, half, "known")
    e = np.concatenate([e for e, k in zip(errors, half) if k])
    s = np.concatenate([cal.sigma(u) for u, k in zip(raw, half) if k])
    assert np.mean(e <= cal.bound(s, 0.8)) == pytest.approx(0.8, abs=0.005)


def test_calibration_bounds_and_refuses_unknown_levels():
    cal = Calibration("residual", 0.75, 0.5, 1.4, (0.5, 0.8, 0.95), (0.9, 1.2, 1.6), "test")
    assert cal.bound(np.array([2.0]), 0.8)[0] == pytest.approx(2.4)
    with pytest.raises(KeyError):
        cal.multiplier(0.9)


def test_shape_prior_frame_turns_with_the_shape_and_its_fit_recovers_known_coefficients():
    """The prior's design is the shape's own: turning and moving the shape leaves it unchanged; errors
    made from known coefficients (each berry at its own level) give those coefficients back."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    shape = rng.normal(size=(400, 3)) * [0.012, 0.02, 0.016]
    shape[:, 1] += 0.5 * shape[:, 1] ** 2 / 0.02  # skewed along every axis that matters: one frame
    shape[:, 2] += 0.5 * shape[:, 2] ** 2 / 0.016
    shape[:, 0] += 0.5 * shape[:, 0] ** 2 / 0.012
    design = shape_prior_design(shape)
    turned = shape @ Rotation.random(random_state=4).as_matrix().T + [0.1, -0.2, 0.4]
    np.testing.assert_allclose(shape_prior_design(turned), design, atol=1e-9)
    assert design.shape == (400, 10) and np.allclose(design[:, 0], 1) and np.abs(design[:, 1:4]).max() == 1.0
    known = np.array([1.0, 0.1, -0.05, 0.2, 0.3, -0.1, 0.05, 0.2, 0.0, -0.15])
    known[0] += 1 - np.mean(design @ known)  # a relative error: mean 1 over the berry
    errors = [level * (design @ known) for level in (0.8, 1.5, 2.4)]
    np.testing.assert_allclose(fit_shape_prior([design] * 3, errors), known, atol=1e-9)
    # berries completed by networks of other canonical shapes: each error pattern on its own design
    # berries completed by networks whose canonical points come in another order: each its own design
    order = rng.permutation(400)
    mixed = [design, shape_prior_design(turned[order]), design]
    errors = [level * (d @ known) for level, d in zip((0.8, 1.5, 2.4), mixed)]
    np.testing.assert_allclose(fit_shape_prior(mixed, errors), known, atol=1e-9)
    assert np.array_equal(shape_prior(design, ()), np.ones(400))  # no prior
    assert shape_prior(design, [-1.0, *[0.0] * 9]).min() > 0  # never zero or below


def test_point_errors_are_nearest_truth_distances_in_mm():
    truth = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]])
    assert point_errors(np.array([[0.001, 0.0, 0.0], [0.01, 0.002, 0.0]]), truth) == pytest.approx([1.0, 2.0])


def test_config_is_checked():
    with pytest.raises(ConfigError):
        UncertaintyConfig(samples=1)
    with pytest.raises(ConfigError):
        UncertaintyConfig(dropout=1.0)


@pytest.fixture(scope="module")
def learned():
    pytest.importorskip("torch")
    from stbtools.complete.learned import Learned

    return Learned()


def _partial(seed: int) -> np.ndarray:
    from stbtools.types import Ellipsoid

    rng = np.random.default_rng(seed)
    berry = Ellipsoid(np.array([0.0, 0.01, 0.35]), np.array([0.016, 0.02, 0.016]), np.eye(3), "ripe")
    surface = berry.surface_points(3000)
    facing = ((surface - berry.centre_m) @ -berry.centre_m) > 0
    return surface[facing][rng.choice(int(facing.sum()), 512, replace=False)]


@pytest.mark.parametrize("method", ["constant", "residual", "residual_point", "tta", "mc_dropout", "residual_tta"])
def test_every_method_keeps_the_completion_and_gives_a_positive_spread(learned, method):
    from stbtools.complete.uncertainty import UncertainLearned

    partials = [_partial(0), _partial(1)]
    plain = learned.complete(partials)
    model = UncertainLearned(learned, UncertaintyConfig(method=method, samples=4))
    out = model.raw_spread(partials)
    again = model.raw_spread(partials)
    for (points, raw), reference, (_, raw2) in zip(out, plain, again):
        np.testing.assert_array_equal(points, reference)
        assert raw.shape == (len(points),)
        assert np.all(np.isfinite(raw)) and np.all(raw > 0)
        np.testing.assert_array_equal(raw, raw2)  # seeded
    # MC dropout works on a copy: the shipped network still completes deterministically
    np.testing.assert_array_equal(learned.complete(partials)[0], plain[0])


def test_point_sigma_is_higher_on_the_unseen_half_of_a_sphere(learned):
    """Known answer: a partial that covers the camera-facing half of a sphere. The default sigma
    is lower on the completed points over that half than on those of the hidden half, and the
    per-berry residual gives every point one value."""
    from stbtools.complete.geometric import fibonacci_sphere
    from stbtools.complete.uncertainty import UncertainLearned

    centre = np.array([0.0, 0.0, 0.35])
    surface = centre + 0.018 * fibonacci_sphere(4000)
    partial = surface[(surface - centre) @ -centre > 0][::2]
    ((points, sigma),) = UncertainLearned(learned).complete_with_sigma([partial])
    seen = (points - points.mean(axis=0)) @ -centre > 0
    assert UncertainLearned(learned).config.method == "residual_point"
    assert sigma[~seen].mean() > 1.02 * sigma[seen].mean()  # 1.04: the calibration keeps a floor
    ((_, flat),) = UncertainLearned(learned, UncertaintyConfig(method="residual")).complete_with_sigma([partial])
    assert np.ptp(flat) == 0


def test_sigma_needs_a_calibration(learned):
    from stbtools.complete.uncertainty import UncertainLearned

    model = UncertainLearned(learned, UncertaintyConfig(method="residual"), calibration=None)
    model.calibration = None
    with pytest.raises(ConfigError, match="no calibration"):
        model.complete_with_sigma([_partial(0)])
    model.calibration = Calibration("residual", 0.75, 0.5, 1.4, LEVELS, (0.9, 1.2, 1.6))
    ((points, sigma),) = model.complete_with_sigma([_partial(0)])
    assert sigma.shape == (len(points),) and np.all(sigma > 0)


def test_shipped_residual_calibration_on_published_pairs(learned, seed_data):
    """The default (residual_point) sigma on published validation pairs of the shipped split: about the
    validation berries' RMS error, and the 95 % bound covers most points."""
    from stbtools.complete.uncertainty import UncertainLearned
    from stbtools.io.clouds import read_pair

    pairs = [read_pair(seed_data / "train" / f"processed_dataset_{n}.npz") for n in (500, 1242, 1284, 1443)]
    model = UncertainLearned(learned)
    assert model.config.method == "residual_point"
    done = model.complete_with_sigma([p.partial for p in pairs])
    errors = np.concatenate([point_errors(c, p.complete) for (c, _), p in zip(done, pairs)])
    sigma = np.concatenate([s for _, s in done])
    assert 0.8 < sigma.mean() < 3.0
    assert coverage(errors, sigma, model.calibration)[0.95] > 0.85


def test_sigma_is_written_and_read_back_in_every_cloud_format(tmp_path):
    from stbtools.io.clouds import read_cloud, write_npz, write_ply
    from stbtools.types import Cloud

    rng = np.random.default_rng(2)
    cloud = Cloud(rng.normal(size=(50, 3)), sigma_mm=rng.uniform(0.5, 3.0, 50))
    write_ply(tmp_path / "c.ply", cloud)
    write_npz(tmp_path / "c.npz", {"points": cloud.points, "sigma_mm": cloud.sigma_mm})
    pcd = tmp_path / "c.pcd"
    header = "VERSION .7\nFIELDS x y z sigma_mm\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 50\nHEIGHT 1\n"
    rows = "\n".join(" ".join(f"{v:.6f}" for v in (*p, s)) for p, s in zip(cloud.points, cloud.sigma_mm))
    pcd.write_text(header + "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 50\nDATA ascii\n" + rows + "\n")
    for path in (tmp_path / "c.ply", tmp_path / "c.npz", pcd):
        back = read_cloud(path)
        np.testing.assert_allclose(back.sigma_mm, cloud.sigma_mm, rtol=1e-6, err_msg=path.name)
        np.testing.assert_allclose(back.select(np.arange(5)).sigma_mm, cloud.sigma_mm[:5], rtol=1e-6)
    assert read_cloud(tmp_path / "c.ply").colors is None  # nothing else appears


def test_a_bad_sigma_is_one_line(tmp_path):
    from stbtools.errors import InputError
    from stbtools.io.clouds import read_cloud, write_npz

    write_npz(tmp_path / "neg.npz", {"points": np.zeros((4, 3)), "sigma_mm": np.array([1.0, -1.0, 1.0, 1.0])})
    write_npz(tmp_path / "short.npz", {"points": np.zeros((4, 3)), "sigma_mm": np.ones(3)})
    for name in ("neg.npz", "short.npz"):
        with pytest.raises(InputError, match="sigma_mm"):
            read_cloud(tmp_path / name)


def test_uncertainty_is_an_option_of_the_learned_method_only():
    from stbtools.complete import CompleteConfig

    assert CompleteConfig().uncertainty_method() == "residual_point"
    assert CompleteConfig(method="template").uncertainty_method() is None  # it says so: no sigma
    assert CompleteConfig(uncertainty="none").uncertainty_method() is None
    with pytest.raises(ConfigError, match="an option of --method learned only"):
        CompleteConfig(method="ellipsoid", uncertainty="tta")
    # Weights without a stored calibration give no sigma (their own is written by stbtools train).
    assert CompleteConfig(weights="other.pt").uncertainty_method() is None


def test_a_stored_calibration_is_read_and_a_broken_one_named(tmp_path):
    from stbtools.complete.uncertainty import calibration_file, weights_calibrations
    from stbtools.data import shipped_weights
    from stbtools.io.documents import write_calibrations

    weights = tmp_path / "posenet.pt"
    assert calibration_file(weights) == tmp_path / "posenet.calibration.json" and weights_calibrations(weights) == {}
    residual = weights_calibrations(shipped_weights())["residual"]
    write_calibrations(calibration_file(weights), {"residual": residual})
    assert weights_calibrations(weights) == {"residual": residual}
    calibration_file(weights).write_text(json.dumps({"residual": {"method": "residual"}}))
    with pytest.raises(InputError, match="posenet.calibration.json: calibrations.residual has no 'floor_mm'"):
        weights_calibrations(weights)


def test_complete_writes_sigma_and_scores_its_calibration(tmp_path, seed_data):
    """The 67 published test pairs: the shipped calibration's coverage and its Spearman, as
    stbtools/data/weights/README.md gives them (fitted on out-of-fold completions only)."""
    import json

    from stbtools.complete import CompleteConfig
    from stbtools.complete.run import complete_folder
    from stbtools.io.clouds import read_cloud

    complete_folder(seed_data / "test", tmp_path / "out", CompleteConfig())
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["summary"]["cd_l1_mm"]["mean"] == pytest.approx(1.561, abs=0.001)  # completions unchanged
    unc = metrics["uncertainty"]
    assert unc["samples"] == 67 and unc["spearman_sigma_cd_l1"] == pytest.approx(0.47, abs=0.02)
    # calibrated cross-fitted on every labelled berry: within 8 points of nominal at each level
    assert [round(100 * unc[f"coverage_{q}"]) for q in (50, 80, 95)] == [44, 75, 93]
    cloud = read_cloud(tmp_path / "out" / "processed_dataset_757.ply")
    row = json.loads((tmp_path / "out" / "processed_dataset_757.metrics.json").read_text())
    assert cloud.sigma_mm is not None and np.ptp(cloud.sigma_mm) > 0.05 * cloud.sigma_mm.mean()  # per point
    assert row["sigma_mean_mm"] == pytest.approx(cloud.sigma_mm.mean(), rel=1e-6)
    from stbtools.report.write import write_report

    report = write_report(tmp_path / "out", tmp_path / "report")
    (section,) = report["completion"]
    assert section["uncertainty"]["coverage"][80] == pytest.approx(unc["coverage_80"])
    assert section["uncertainty"]["spearman_sigma_cd_l1"] == pytest.approx(unc["spearman_sigma_cd_l1"])
    assert (tmp_path / "report" / "figures" / "calibration.png").is_file()
    assert "Spearman of sigma and CD-L1" in (tmp_path / "report" / "index.html").read_text()


def test_the_shipped_weights_named_by_path_keep_their_calibration(tmp_path):
    import shutil

    from stbtools.complete import CompleteConfig, make_completer
    from stbtools.complete.learned import DEFAULT_WEIGHTS
    from stbtools.complete.uncertainty import UncertainLearned

    assert isinstance(make_completer(CompleteConfig("learned", weights=str(DEFAULT_WEIGHTS))), UncertainLearned)
    copy = tmp_path / "copy.pt"  # a copy elsewhere is other weights: no calibration beside it
    shutil.copy(DEFAULT_WEIGHTS, copy)
    assert not isinstance(make_completer(CompleteConfig("learned", weights=str(copy))), UncertainLearned)
    with pytest.raises(ConfigError, match="no calibration"):
        make_completer(CompleteConfig("learned", weights=str(copy), uncertainty="residual"))
