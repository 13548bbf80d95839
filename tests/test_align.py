"""Template alignment: known poses on simulated D435i partials, seeds, starting poses, scale,
translated copies, bad input, and a golden score on published real pairs."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import TEMPLATE, pose_errors
from scipy.spatial.transform import Rotation

from stbtools.align import (
    AlignConfig,
    align_template,
    estimate_view_direction,
    load_template,
    make_template,
)
from stbtools.errors import ConfigError, InputError
from stbtools.io.clouds import read_pair
from stbtools.metrics import chamfer_l1
from stbtools.synth.partials import hanging_pose, seen_share, synthetic_partial

# The synthetic sensor has no subsurface bias, so it is not corrected for (see docs/annotate.md).
SYNTH = AlignConfig(depth_bias_m=0.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_known_pose_is_found_on_a_simulated_partial(seed):
    rng = np.random.default_rng(seed)
    pose = hanging_pose(rng)
    partial = synthetic_partial(TEMPLATE, pose, visible_fraction=0.35, seed=seed)
    assert 200 <= len(partial) <= 512
    alignment = align_template(partial, TEMPLATE, SYNTH, seed=seed)
    centre_m, axis_rad = pose_errors(alignment, pose)
    assert centre_m < 0.0015 and np.degrees(axis_rad) < 6
    assert alignment.view == "origin" and alignment.scale == 1.0
    assert alignment.visible_chamfer_m < 0.0015 and alignment.free_space_violation < 0.1
    assert 0 <= alignment.ambiguity_rad <= np.pi
    np.testing.assert_allclose(alignment.transform[:3, :3] @ alignment.transform[:3, :3].T, np.eye(3), atol=1e-9)


def test_the_leaf_hides_what_the_camera_sees_down_to_the_visible_fraction():
    pose = hanging_pose(np.random.default_rng(3))
    share = seen_share(TEMPLATE, pose, seed=3)
    assert 0.15 < share < 0.4  # one view sees well under half of the surface
    whole = synthetic_partial(TEMPLATE, pose, 1.0, seed=3, points=10**6)
    assert np.array_equal(synthetic_partial(TEMPLATE, pose, 1.01 * share, seed=3, points=10**6), whole)
    half = synthetic_partial(TEMPLATE, pose, 0.5 * share, seed=3, points=10**6)
    assert 0.35 < len(half) / len(whole) < 0.65


def test_same_seed_same_pose_and_starting_pose_refines():
    rng = np.random.default_rng(5)
    pose = hanging_pose(rng)
    partial = synthetic_partial(TEMPLATE, pose, 0.4, seed=5)
    first = align_template(partial, TEMPLATE, SYNTH, seed=3)
    again = align_template(partial, TEMPLATE, SYNTH, seed=3)
    np.testing.assert_array_equal(first.transform, again.transform)
    # A start 4 mm and 10 degrees off is pulled back to the true pose.
    start = pose.copy()
    start[:3, :3] = Rotation.from_rotvec([0.0, 0.0, np.radians(10)]).as_matrix() @ pose[:3, :3]
    start[:3, 3] += [0.004, 0.0, 0.0]
    refined = align_template(partial, TEMPLATE, SYNTH, init=start)
    centre_m, axis_rad = pose_errors(refined, pose)
    assert centre_m < 0.0015 and np.degrees(axis_rad) < 5
    assert refined.method.startswith("initial pose")


def test_free_scale_recovers_a_larger_berry_and_bounds_clip_it():
    rng = np.random.default_rng(11)
    pose = hanging_pose(rng)
    bigger = make_template(TEMPLATE.points * 1.12)
    partial = synthetic_partial(bigger, pose, 0.45, seed=11)
    free = align_template(partial, TEMPLATE, AlignConfig(depth_bias_m=0.0, scale_mode="free"))
    assert abs(free.scale - 1.12) < 0.04
    bounded = align_template(partial, TEMPLATE, AlignConfig(depth_bias_m=0.0, scale_mode="bounded", scale_max=1.05))
    assert bounded.scale == pytest.approx(1.05)


def test_a_translated_copy_is_aligned_with_the_view_estimated_from_its_shape():
    rng = np.random.default_rng(4)
    pose = hanging_pose(rng)
    partial = synthetic_partial(TEMPLATE, pose, 0.4, seed=4)
    shift = np.array([0.3, -0.7, -0.6])  # behind the camera, as published translated copies are
    to_camera = -partial.mean(0) / np.linalg.norm(partial.mean(0))
    assert estimate_view_direction(partial + shift) @ to_camera > 0.85
    moved = pose.copy()
    moved[:3, 3] += shift
    alignment = align_template(partial + shift, TEMPLATE, SYNTH)
    assert alignment.view == "estimated"
    centre_m, axis_rad = pose_errors(alignment, moved)
    assert centre_m < 0.002 and np.degrees(axis_rad) < 8
    with pytest.raises(InputError, match=r"behind the camera \(z <= 0\)"):
        align_template(partial + shift, TEMPLATE, AlignConfig(view="origin"), source="copy.npz")


@pytest.mark.parametrize(
    ("points", "message"),
    [
        (np.zeros((0, 3)), "has 0 points; at least 10"),
        (np.array([[0.0, 0.0, 0.3]]), "has 1 points; at least 10"),
        (np.full((50, 3), 0.3), "spans only 0 mm"),
        (np.random.default_rng(0).normal(0, 0.2, (100, 3)) + [0, 0, 1], "not one berry"),
    ],
)
def test_bad_partials_are_refused_with_the_file_named(points, message):
    with pytest.raises(InputError, match=message) as info:
        align_template(points, TEMPLATE, source="bad.ply")
    assert str(info.value).startswith("bad.ply: ")


def test_far_partial_is_refused_with_view_origin():
    partial = synthetic_partial(TEMPLATE, hanging_pose(np.random.default_rng(0)), 0.4, seed=0) + [0, 0, 4.0]
    with pytest.raises(InputError, match="m from the camera, outside 0.05-3 m"):
        align_template(partial, TEMPLATE, AlignConfig(view="origin"))


def test_templates_in_millimetres_or_too_few_points_are_refused(tmp_path):
    with pytest.raises(InputError, match="is it in millimetres"):
        make_template(TEMPLATE.points * 1000, source="t.xyz")
    with pytest.raises(InputError, match="at least 20 points"):
        make_template(TEMPLATE.points[:5])
    path = tmp_path / "mm.xyz"
    np.savetxt(path, TEMPLATE.points * 1000)
    with pytest.raises(InputError, match=f"^{path}: template extent 42"):
        load_template(path)


def test_a_mesh_template_is_sampled_with_outward_normals(tmp_path):
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.018)
    mesh.apply_scale([1.0, 1.2, 1.0])
    path = tmp_path / "berry.obj"
    mesh.export(path)
    template = load_template(path)
    assert template.points.shape == (4096, 3)
    outward = np.einsum("ij,ij->i", template.normals, template.points - template.points.mean(0))
    assert (outward > 0).all()


def test_config_values_are_checked():
    with pytest.raises(ConfigError, match="scale_mode"):
        AlignConfig(scale_mode="stretchy")
    with pytest.raises(ConfigError, match="view"):
        AlignConfig(view="behind")


# Mean CD-L1 over every 7th published test pair (10 real berries), measured when the defaults were
# set; a regression of more than 0.1 mm fails. The 67-pair evaluation is bench/bench_align.py.
GOLDEN_CD_L1_MM = 1.882


def test_golden_mean_chamfer_on_published_pairs(seed_data):
    template = load_template(seed_data / "template" / "strawberry_fruit.xyz")
    files = sorted((seed_data / "test").glob("*.npz"))[::7]
    assert len(files) == 10
    scores = []
    for path in files:
        pair = read_pair(path)
        scores.append(1e3 * chamfer_l1(align_template(pair.partial, template).apply(template), pair.complete))
    assert np.mean(scores) <= GOLDEN_CD_L1_MM + 0.1
    assert max(scores) < 3.5
