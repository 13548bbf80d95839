"""The Z1 model: forward kinematics against positions computed by hand from the design's joint
table, IK on poses reachable by construction, and the collision checker."""

from __future__ import annotations

import numpy as np
import pytest

coal = pytest.importorskip("coal")
pytest.importorskip("pinocchio")

from stbtools.errors import InputError
from stbtools.geometry import check_rigid
from stbtools.plan.collision import CollisionChecker, Obstacle
from stbtools.plan.ik import solve_ik
from stbtools.plan.robot import READY_Q, Z1, Gripper

H = np.pi / 2
# Joint origins (design section 6): joint1 z 0.0585, joint2 z 0.045, joint3 x -0.35,
# joint4 x 0.218 z 0.057, joint5 x 0.07, joint6 x 0.0492; mount 0.051 and pivot 0.049 along x.
WRIST_TO_PIVOT = 0.07 + 0.0492 + 0.051 + 0.049  # 0.2192


@pytest.fixture(scope="module")
def robot():
    return Z1(Gripper(finger_length_m=0.05))


@pytest.mark.parametrize(
    ("q", "frame", "expected"),
    [
        # All zero: upper arm lies backwards along -x, forearm forward along +x.
        ((0, 0, 0, 0, 0, 0), "joint3", (-0.35, 0.0, 0.1035)),
        ((0, 0, 0, 0, 0, 0), "joint4", (-0.132, 0.0, 0.1605)),
        ((0, 0, 0, 0, 0, 0), "jaw_pivot", (-0.132 + WRIST_TO_PIVOT, 0.0, 0.1605)),
        # joint2 = pi/2 turns -x into +z: upper arm straight up; joint3 = -pi/2 levels the forearm;
        # joint1 = pi/2 turns the whole arm to face +y.
        ((H, H, -H, 0, 0, 0), "joint3", (0.0, 0.0, 0.4535)),
        ((H, H, -H, 0, 0, 0), "joint4", (0.0, 0.218, 0.5105)),
        ((H, H, -H, 0, 0, 0), "jaw_pivot", (0.0, 0.218 + WRIST_TO_PIVOT, 0.5105)),
        # joint4 = pi/2 points the wrist straight down.
        ((0, H, -H, H, 0, 0), "jaw_pivot", (0.218, 0.0, 0.5105 - WRIST_TO_PIVOT)),
        # joint5 = pi/2 (about the wrist's z) turns the last 0.1492 m to face +y.
        ((0, H, -H, 0, H, 0), "jaw_pivot", (0.218 + 0.07, 0.1492, 0.5105)),
    ],
)
def test_forward_kinematics_matches_hand_computation(robot, q, frame, expected):
    assert np.allclose(robot.frame_position(np.array(q, float), frame), expected, atol=1e-6)


def test_tcp_is_half_a_finger_beyond_the_pivot(robot):
    q = np.array([H, H, -H, 0, 0, 0])
    pose = robot.tcp_pose(q)
    assert np.allclose(pose[:3, 3], (0.0, 0.218 + WRIST_TO_PIVOT + 0.025, 0.5105), atol=1e-6)
    assert np.allclose(pose[:3, 0], (0, 1, 0), atol=1e-9)  # approach axis = wrist's x


def test_ik_solves_poses_reachable_by_construction(robot):
    rng = np.random.default_rng(3)
    solved = 0
    for _ in range(10):
        truth = rng.uniform(robot.lower * 0.8, robot.upper * 0.8)
        target = robot.tcp_pose(truth).copy()
        result = solve_ik(robot, target, np.array(READY_Q), rng, restarts=30, time_limit_s=2.0)
        assert result.q is not None, result.reason
        reached = robot.tcp_pose(result.q)
        position = np.linalg.norm(reached[:3, 3] - target[:3, 3])
        angle = np.arccos(np.clip((np.trace(reached[:3, :3].T @ target[:3, :3]) - 1) / 2, -1, 1))
        assert position <= 1e-3 and angle <= 0.01
        assert robot.within_limits(result.q)
        solved += 1
    assert solved == 10


def test_ik_reports_an_unreachable_pose(robot):
    target = np.eye(4)
    target[:3, 3] = (2.0, 0.0, 0.3)
    result = solve_ik(robot, target, np.array(READY_Q), np.random.default_rng(0), restarts=3)
    assert result.q is None and "reach" in result.reason and result.position_error_m > 1.0


def test_collision_checker_sees_obstacles_and_the_arm_itself(robot):
    box = np.eye(4)
    tcp = robot.tcp_pose(np.array(READY_Q))
    box[:3, 3] = tcp[:3, 3] - 0.045 * tcp[:3, 0]  # inside the palm (the jaws' gap is empty)
    checker = CollisionChecker(robot, [Obstacle("box", coal.Box(0.02, 0.02, 0.02), box)])
    assert not checker.is_valid(np.array(READY_Q))
    assert any("vs box" in pair for pair in checker.collisions(np.array(READY_Q)))
    free = CollisionChecker(robot, [])
    assert free.is_valid(np.array(READY_Q))
    # Folded flat (all zero), the wrist roll motor rests on the shoulder motor.
    assert free.collisions(np.zeros(6)) == ["link02_0 vs link06_0"]  # shoulder motor vs wrist roll motor
    assert free.checks == 1


def test_finger_opening_changes_what_collides(robot):
    # A 4 mm cube 24 to 28 mm to the side of the TCP.
    pose = robot.tcp_pose(np.array(READY_Q))
    post = np.eye(4)
    post[:3, 3] = pose[:3, 3] + pose[:3, 1] * 0.026
    checker = CollisionChecker(robot, [Obstacle("post", coal.Box(0.004, 0.004, 0.004), post)])
    checker.set_opening(0.03)  # finger from 15 to 23 mm: clear
    assert checker.is_valid(np.array(READY_Q))
    checker.set_opening(0.04)  # finger from 20 to 28 mm: touches
    assert not checker.is_valid(np.array(READY_Q))


def test_camera_to_base_must_be_rigid():
    with pytest.raises(InputError, match="rigid"):
        check_rigid(np.diag([2.0, 1.0, 1.0, 1.0]), "camera_to_base", "scene.json")
    with pytest.raises(InputError, match="4x4"):
        check_rigid(np.eye(3), "camera_to_base", "scene.json")


def test_batched_chain_matches_pinocchio_and_solves_many_poses_at_once(robot):
    from stbtools.plan.ik import solve_batch

    rng = np.random.default_rng(4)
    q = rng.uniform(robot.lower, robot.upper, (50, 6))
    poses = robot.chain.poses(q)
    assert max(np.abs(poses[i] - robot.tcp_pose(q[i])).max() for i in range(50)) < 1e-12
    rotation, position, origins, axes = robot.chain.forward(q[:1])
    jacobian = robot.pin.computeFrameJacobian(
        robot.model, robot.data, q[0], robot.tcp_frame, robot.pin.LOCAL_WORLD_ALIGNED
    )
    assert np.allclose(jacobian[:3], np.cross(axes[0], position[0] - origins[0]).T)
    assert np.allclose(jacobian[3:], axes[0].T)
    # Poses reachable by construction, from the ready pose: most converge, and each that does is the pose.
    truth = robot.chain.poses(rng.uniform(robot.lower * 0.8, robot.upper * 0.8, (40, 6)))
    solved, converged = solve_batch(robot.chain, np.tile(READY_Q, (40, 1)), truth[:, :3, 3], truth[:, :3, :3])
    assert converged.mean() > 0.6
    reached = robot.chain.poses(solved[converged])
    assert np.abs(reached[:, :3, 3] - truth[converged, :3, 3]).max() < 5e-4
    assert all(robot.within_limits(s) for s in solved)
    # Position only: the TCP at a point, any orientation.
    point = robot.tcp_pose(np.array(READY_Q))[:3, 3] + [0.05, 0.02, -0.03]
    at, ok = solve_batch(robot.chain, rng.uniform(robot.lower, robot.upper, (30, 6)), np.tile(point, (30, 1)))
    assert ok.sum() > 5 and np.abs(robot.chain.poses(at[ok])[:, :3, 3] - point).max() < 5e-4
