"""Ensembles of the learned completion: one weights file of several pose networks sharing a
canonical shape, their batched forward, their consensus and the per-point sigma of their
disagreement."""

from __future__ import annotations

import numpy as np
import pytest

from stbtools.complete.geometric import fibonacci_sphere
from stbtools.errors import ConfigError, InputError

torch = pytest.importorskip("torch")

from stbtools.complete.learned import (
    ENSEMBLE_FORMAT,
    UNIT_M,
    Learned,
    NetConfig,
    build_network,
    consensus_pose,
    is_ensemble,
    load_weights,
    save_ensemble,
    save_weights,
)
from stbtools.complete.uncertainty import UncertainLearned, UncertaintyConfig, calibrate

NET = NetConfig(width=32, shape_points=256, refine_steps=2)


def _members(count: int, spread: float = 0.05) -> list:
    """``count`` small pose networks with one shape, each of its own random weights (seeded)."""
    torch.manual_seed(0)
    first = build_network(NET)
    members = []
    for k in range(count):
        torch.manual_seed(k + 1)
        member = build_network(NET)
        member.load_state_dict(first.state_dict())
        with torch.no_grad():
            for name, value in member.named_parameters():
                if name != "shape":
                    value.add_(torch.randn_like(value) * spread)
        members.append(member.eval())
    return members


def _partial(seed: int) -> np.ndarray:
    """A camera-facing cap of a 36 x 40 x 36 mm ellipsoid at 0.35 m (metres)."""
    centre = np.array([0.002 * seed, 0.0, 0.35])
    surface = centre + fibonacci_sphere(3000) * np.array([0.018, 0.02, 0.018])
    return surface[(surface - centre) @ -centre > 0][::3]


def test_an_ensemble_file_loads_as_one_network_whose_batched_forward_is_each_members(tmp_path):
    members = _members(3)
    save_ensemble(tmp_path / "e.pt", members, NET, {"note": "test"})
    network, config = load_weights(tmp_path / "e.pt")
    assert config == NET and is_ensemble(network) and not is_ensemble(members[0])
    x = torch.tensor(np.random.default_rng(0).normal(size=(5, 64, 3)), dtype=torch.float32)
    with torch.no_grad():
        rotations, offsets = network.member_poses(x)
        assert rotations.shape == (3, 5, 3, 3) and offsets.shape == (3, 5, 3)
        for k, member in enumerate(members):  # one batched call is every member's own forward
            rotation, offset = member.poses(x)[-1]
            torch.testing.assert_close(rotations[k], rotation, atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(offsets[k], offset, atol=1e-5, rtol=1e-5)
        # members that differ this much disagree: the consensus is none of them
        assert (rotations[0] - rotations[1]).abs().max() > 1e-2
        rotation, offset = network.poses(x)[-1]
        assert torch.allclose(rotation @ rotation.transpose(1, 2), torch.eye(3).expand(5, 3, 3), atol=1e-5)
        assert torch.allclose(torch.linalg.det(rotation), torch.ones(5), atol=1e-5)
        torch.testing.assert_close(offset, offsets.mean(dim=0))
        torch.testing.assert_close(network(x), network.shape @ rotation.transpose(1, 2) + offset[:, None])


def test_the_consensus_of_identical_members_is_the_single_network(tmp_path):
    (member,) = _members(1)
    save_weights(tmp_path / "one.pt", member, NET, {})
    save_ensemble(tmp_path / "same.pt", [member] * 4, NET, {})
    partials = [_partial(0), _partial(1)]
    one, same = Learned(tmp_path / "one.pt").complete(partials), Learned(tmp_path / "same.pt").complete(partials)
    for a, b in zip(one, same):
        np.testing.assert_allclose(a, b, atol=1e-6)


def test_the_chordal_mean_of_rotations_about_one_axis_is_their_mean_angle():
    from scipy.spatial.transform import Rotation

    angles = np.array([-0.3, 0.1, 0.5])
    rotations = torch.tensor(Rotation.from_rotvec(np.outer(angles, [0, 0, 1])).as_matrix(), dtype=torch.float32)
    rotation, offset = consensus_pose(rotations[:, None], torch.arange(9.0).reshape(3, 1, 3), torch)
    expected = Rotation.from_rotvec([0, 0, angles.mean()]).as_matrix()
    np.testing.assert_allclose(rotation[0].numpy(), expected, atol=1e-6)
    np.testing.assert_allclose(offset[0].numpy(), [3.0, 4.0, 5.0])


def test_bad_ensemble_files_are_refused_in_one_line(tmp_path):
    members = _members(2)
    blob = {
        "format": ENSEMBLE_FORMAT,
        "version": 1,
        "config": vars(NET),
        "members": [m.state_dict() for m in members],
        "log": {},
    }
    cases = {
        "version": (
            {**blob, "version": 2},
            "stbtools-posenet-ensemble weights of version 2; this stbtools reads version 1",
        ),
        "empty": ({**blob, "members": []}, "an ensemble without members"),
        "not a list": ({**blob, "members": "x"}, "an ensemble without members"),
        "cut": ({**blob, "members": [{"shape": members[0].shape}]}, "weights do not fit the network: "),
    }
    single = {"format": "stbtools-posenet", "version": 1, "config": vars(NET), "log": {}}
    cases["one network, old"] = ({**single, "version": 0}, "stbtools-posenet weights of version 0; this stbtools")
    cases["one network, no state"] = (single, "weights do not fit the network: ")
    cases["other format"] = ({**blob, "format": "posenet"}, "not stbtools-posenet weights")
    other = build_network(NET)  # a member with a shape of its own: its points are not the others'
    with torch.no_grad():
        other.shape.mul_(1.1)
    cases["shapes"] = ({**blob, "members": [members[0].state_dict(), other.state_dict()]}, "do not share one")
    for name, (content, message) in cases.items():
        path = tmp_path / f"{name}.pt"
        torch.save(content, path)
        with pytest.raises(InputError, match=message) as caught:
            load_weights(path)
        assert "\n" not in str(caught.value) and caught.value.path == path
    with pytest.raises(InputError, match="do not share one canonical shape"):
        save_ensemble(tmp_path / "x.pt", [members[0], other], NET, {})


def test_ensemble_sigma_is_the_members_disagreement_along_the_normal_and_needs_an_ensemble(tmp_path):
    """Known answer: two members that differ only by +-1 mm in their last pass's offset. Their
    consensus is the network between them, and each point's disagreement is 1 mm times the part of
    its normal along that offset: from 0 where the surface runs along it to 1 mm where it faces
    it, within one berry."""
    import copy

    from scipy.spatial.transform import Rotation

    (base,) = _members(1)
    members = [copy.deepcopy(base), copy.deepcopy(base)]
    with torch.no_grad():
        for member, sign in zip(members, (1, -1)):
            member.refine_heads[-1][-1].bias[6] += sign * 0.001 / UNIT_M
    save_ensemble(tmp_path / "e.pt", members, NET, {})
    save_weights(tmp_path / "one.pt", base, NET, {})
    ensemble, one = Learned(tmp_path / "e.pt"), Learned(tmp_path / "one.pt")
    partials = [_partial(0), _partial(1), _partial(2)]
    for a, b in zip(ensemble.complete(partials), one.complete(partials)):
        np.testing.assert_allclose(a, b, atol=1e-6)
    model = UncertainLearned(ensemble, UncertaintyConfig(method="ensemble"))
    save_weights(tmp_path / "a.pt", members[0], NET, {})
    shape = base.shape.detach().numpy().astype(np.float64)
    for (points, raw), moved in zip(model.raw_spread(partials), Learned(tmp_path / "a.pt").complete(partials)):
        shift = (moved - points).mean(axis=0) * 1e3  # mm, the same for every point
        np.testing.assert_allclose(moved - points, np.tile(shift / 1e3, (len(points), 1)), atol=1e-6)
        assert np.linalg.norm(shift) == pytest.approx(1.0, abs=1e-3)
        turn = Rotation.align_vectors(points - points.mean(axis=0), shape - shape.mean(axis=0))[0].as_matrix()
        np.testing.assert_allclose(raw, np.abs((model._normals @ turn.T) @ shift), atol=1e-3)
        assert raw.min() < 0.05 and raw.max() > 0.95
    combined = UncertainLearned(ensemble, UncertaintyConfig(method="ensemble_point"))
    point = UncertainLearned(ensemble, UncertaintyConfig(method="residual_point"))
    for (_, both), (_, alone), (_, spread) in zip(
        combined.raw_spread(partials, ()), point.raw_spread(partials, ()), model.raw_spread(partials)
    ):
        np.testing.assert_allclose(both, np.hypot(alone, spread), rtol=1e-6)
    # calibrated on validation pairs: here the partials' whole ellipsoids as truths
    truths = [
        np.array([0.002 * s, 0.0, 0.35]) + fibonacci_sphere(893) * np.array([0.018, 0.02, 0.018]) for s in range(3)
    ]
    fitted = calibrate([(ensemble, partials, truths)], fitted_on="test")
    assert set(fitted) == {"residual_point", "residual", "ensemble", "ensemble_point"}
    assert fitted["ensemble_point"].shape_prior == fitted["residual_point"].shape_prior != ()
    alone = calibrate([(one, partials, truths)], fitted_on="test")
    assert set(alone) == {"residual_point", "residual", "residual_tta", "tta", "mc_dropout", "constant"}
    with pytest.raises(ValueError, match="all ensembles or none"):
        calibrate([(one, partials, truths), (ensemble, partials, truths)], fitted_on="test")
    with pytest.raises(ConfigError, match="--uncertainty ensemble needs ensemble weights"):
        UncertainLearned(one, UncertaintyConfig(method="ensemble"))
    with pytest.raises(ConfigError, match="mc_dropout needs the weights of one network"):
        UncertainLearned(ensemble, UncertaintyConfig(method="mc_dropout"))
