"""Tests for eaip_torch.kinematics: Baxter left-arm FK, Jacobian, IK, limits and pose losses."""

from __future__ import annotations

import math

import numpy as np
import pytest
import pytorch_kinematics as pk
import torch

from eaip_torch.kinematics import (
    BASE_HEIGHT,
    JOINT_LOWER,
    JOINT_NAMES,
    JOINT_UPPER,
    URDF_PATH,
    VELOCITY_LIMITS,
    BaxterLeftArm,
    pose_errors,
    pose_loss,
)

F64 = torch.float64
HALF_PI = math.pi / 2

# Rethink's numbers, typed in again here so the URDF is checked against them:
# (xyz, rpy) of each joint origin, and the limits of the 7 revolute joints.
ARM_MOUNT = ((0.024645, 0.219645, 0.118588), (0.0, 0.0, 0.7854))
REVOLUTE = [
    ((0.055695, 0.0, 0.011038), (0.0, 0.0, 0.0)),
    ((0.069, 0.0, 0.27035), (-HALF_PI, 0.0, 0.0)),
    ((0.102, 0.0, 0.0), (HALF_PI, 0.0, HALF_PI)),
    ((0.069, 0.0, 0.26242), (-HALF_PI, -HALF_PI, 0.0)),
    ((0.10359, 0.0, 0.0), (HALF_PI, 0.0, HALF_PI)),
    ((0.01, 0.0, 0.2707), (-HALF_PI, -HALF_PI, 0.0)),
    ((0.115975, 0.0, 0.0), (HALF_PI, 0.0, HALF_PI)),
]
HAND = ((0.0, 0.0, 0.11355), (0.0, 0.0, 0.0))
ENDPOINT = ((0.0, 0.0, 0.025), (0.0, 0.0, 0.0))
LOWER = [-1.70168, -2.147, -3.05418, -0.05, -3.059, -1.5708, -3.059]
UPPER = [1.70168, 1.047, 3.05418, 2.618, 3.059, 2.094, 3.059]
VMAX = [1.5, 1.5, 1.5, 1.5, 4.0, 4.0, 4.0]


def rot_x(a: torch.Tensor) -> torch.Tensor:
    c, s, o, z = torch.cos(a), torch.sin(a), torch.ones_like(a), torch.zeros_like(a)
    return torch.stack([o, z, z, z, c, -s, z, s, c], -1).reshape(*a.shape, 3, 3)


def rot_y(a: torch.Tensor) -> torch.Tensor:
    c, s, o, z = torch.cos(a), torch.sin(a), torch.ones_like(a), torch.zeros_like(a)
    return torch.stack([c, z, s, z, o, z, -s, z, c], -1).reshape(*a.shape, 3, 3)


def rot_z(a: torch.Tensor) -> torch.Tensor:
    c, s, o, z = torch.cos(a), torch.sin(a), torch.ones_like(a), torch.zeros_like(a)
    return torch.stack([c, -s, z, s, c, z, z, z, o], -1).reshape(*a.shape, 3, 3)


def homogeneous(rotation: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    top = torch.cat([rotation, translation[..., None]], -1)
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=F64).expand(*rotation.shape[:-2], 1, 4)
    return torch.cat([top, bottom], -2)


def origin(xyz, rpy) -> torch.Tensor:
    roll, pitch, yaw = (torch.tensor(v, dtype=F64) for v in rpy)
    return homogeneous(rot_z(yaw) @ rot_y(pitch) @ rot_x(roll), torch.tensor(xyz, dtype=F64))


def reference_fk(q: torch.Tensor) -> torch.Tensor:
    """(..., 7) -> (..., 4, 4) by plain products of homogeneous matrices."""
    zero = torch.zeros(3, dtype=F64)
    t = origin(*ARM_MOUNT).expand(*q.shape[:-1], 4, 4)
    for i, joint in enumerate(REVOLUTE):
        t = t @ origin(*joint) @ homogeneous(rot_z(q[..., i]), zero.expand(*q.shape[:-1], 3))
    return t @ origin(*HAND) @ origin(*ENDPOINT)


def quaternion_to_matrix(quat: torch.Tensor) -> torch.Tensor:
    w, x, y, z = quat.unbind(-1)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def angle_between(r_a: torch.Tensor, r_b: torch.Tensor) -> torch.Tensor:
    cos = ((r_a.transpose(-1, -2) @ r_b).diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    return torch.arccos(cos.clamp(-1.0, 1.0))


@pytest.fixture(scope="module")
def arm() -> BaxterLeftArm:
    return BaxterLeftArm()


def sample(n, seed: int, margin: float = 0.0) -> torch.Tensor:
    """(*n, 7) uniform joint angles, ``margin`` rad inside the limits."""
    g = torch.Generator().manual_seed(seed)
    u = torch.rand((*n, 7), generator=g, dtype=F64)
    lo, hi = torch.tensor(LOWER, dtype=F64) + margin, torch.tensor(UPPER, dtype=F64) - margin
    return lo + u * (hi - lo)


# -- description ----------------------------------------------------------------------------


def test_constants_match_rethink_table():
    assert JOINT_NAMES == (
        "left_s0",
        "left_s1",
        "left_e0",
        "left_e1",
        "left_w0",
        "left_w1",
        "left_w2",
    )
    for const, expected in ((JOINT_LOWER, LOWER), (JOINT_UPPER, UPPER), (VELOCITY_LIMITS, VMAX)):
        assert const.dtype == F64 and const.shape == (7,)
        torch.testing.assert_close(const, torch.tensor(expected, dtype=F64), rtol=0, atol=0)
    assert BASE_HEIGHT == 0.93


def test_urdf_parses_silently_with_limits(capfd):
    chain = pk.build_serial_chain_from_urdf(URDF_PATH.read_text(), "left_gripper")
    out, err = capfd.readouterr()
    assert out == "" and err == ""
    assert chain.get_joint_parameter_names() == list(JOINT_NAMES)
    low, high = chain.get_joint_limits()
    vlow, vhigh = chain.get_joint_velocity_limits()
    np.testing.assert_allclose(low, LOWER, atol=1e-12)
    np.testing.assert_allclose(high, UPPER, atol=1e-12)
    np.testing.assert_allclose(vhigh, VMAX, atol=1e-12)
    np.testing.assert_allclose(vlow, [-v for v in VMAX], atol=1e-12)


# -- forward kinematics ---------------------------------------------------------------------


def test_fk_matches_independent_matrix_products(arm):
    q = sample((4, 25), seed=0)
    pose = arm.forward_kinematics(q)
    expected = reference_fk(q)
    assert pose.matrix.shape == (4, 25, 4, 4) and pose.matrix.dtype == F64
    assert (pose.matrix - expected).abs().max().item() < 1e-9
    torch.testing.assert_close(pose.position, expected[..., :3, 3], rtol=0, atol=1e-9)


def test_fk_zero_configuration_points_the_arm_out_at_45_degrees(arm):
    pose = arm.forward_kinematics(torch.zeros(7, dtype=F64))
    assert pose.matrix.shape == (4, 4)
    # straight arm along the mount's yaw of 0.7854 rad: x and y grow together
    x, y, z = pose.position.tolist()
    assert math.atan2(y - 0.219645, x - 0.024645) == pytest.approx(0.7854, abs=1e-6)
    assert z + BASE_HEIGHT == pytest.approx(1.25, abs=0.01)
    assert math.hypot(x, y) == pytest.approx(1.30, abs=0.01)


def test_quaternion_is_unit_positive_w_and_matches_matrix(arm):
    pose = arm.forward_kinematics(sample((200,), seed=1))
    quat = pose.quaternion
    assert quat.shape == (200, 4)
    torch.testing.assert_close(quat.norm(dim=-1), torch.ones(200, dtype=F64), rtol=0, atol=1e-12)
    assert bool((quat[:, 0] >= 0).all())
    torch.testing.assert_close(quaternion_to_matrix(quat), pose.rotation, rtol=0, atol=1e-10)


def test_fk_follows_input_dtype_and_accepts_numpy(arm):
    q = sample((10,), seed=2)
    pose32 = arm.forward_kinematics(q.float())
    assert pose32.matrix.dtype == torch.float32
    assert (pose32.position.double() - reference_fk(q)[..., :3, 3]).abs().max().item() < 1e-5
    pose_np = arm.forward_kinematics(q.numpy())
    assert pose_np.matrix.dtype == F64
    torch.testing.assert_close(pose_np.matrix, reference_fk(q), rtol=0, atol=1e-9)


def test_gripper_reach_matches_baxter_workspace(arm):
    position = arm.forward_kinematics(sample((5000,), seed=3)).position
    height = position[:, 2] + BASE_HEIGHT
    assert 0.3 < height.min().item() < 0.6
    assert 2.0 < height.max().item() < 2.4
    assert 1.0 < position[:, 0].max().item() < 1.25  # forward reach
    assert position.norm(dim=-1).max().item() < 1.6


def test_fk_gradient_matches_finite_differences(arm):
    q = sample((3,), seed=4).requires_grad_()
    assert torch.autograd.gradcheck(lambda x: arm.forward_kinematics(x).position, (q,))
    assert torch.autograd.gradcheck(lambda x: arm.forward_kinematics(x).quaternion, (q,))


# -- Jacobian -------------------------------------------------------------------------------


def test_jacobian_matches_central_differences(arm):
    q = sample((5,), seed=5)
    jac = arm.jacobian(q)
    assert jac.shape == (5, 6, 7)
    h = 1e-6
    for j in range(7):
        step = torch.zeros(7, dtype=F64)
        step[j] = h
        plus, minus = reference_fk(q + step), reference_fk(q - step)
        velocity = (plus[..., :3, 3] - minus[..., :3, 3]) / (2 * h)
        # dR/dq_j Rᵀ is the skew matrix of the angular velocity
        skew = (plus[..., :3, :3] - minus[..., :3, :3]) / (2 * h) @ reference_fk(q)[..., :3, :3].mT
        omega = torch.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], -1)
        torch.testing.assert_close(jac[:, :3, j], velocity, rtol=0, atol=1e-7)
        torch.testing.assert_close(jac[:, 3:, j], omega, rtol=0, atol=1e-7)


def test_jacobian_batch_dims(arm):
    q = sample((2, 3), seed=6)
    torch.testing.assert_close(arm.jacobian(q)[1, 2], arm.jacobian(q[1, 2]), rtol=0, atol=0)
    assert arm.jacobian(q[0, 0]).shape == (6, 7)


# -- inverse kinematics ---------------------------------------------------------------------


def test_ik_round_trip_with_orientation(arm):
    q_true = sample((40,), seed=7, margin=0.1)
    target = arm.forward_kinematics(q_true)
    g = torch.Generator().manual_seed(0)
    q_start = q_true + 0.2 * torch.randn(q_true.shape, generator=g, dtype=F64)
    result = arm.inverse_kinematics(
        target.position, target.quaternion, q0=q_start, num_random_starts=4, generator=g
    )
    assert result.q.shape == (40, 7) and result.converged.shape == (40,)
    assert bool(result.converged.all())
    reached = reference_fk(result.q)
    distance = (reached[..., :3, 3] - target.position).norm(dim=-1)
    assert distance.max().item() < 1e-3
    assert angle_between(reached[..., :3, :3], target.rotation).max().item() < 1e-2
    torch.testing.assert_close(result.position_error, distance, rtol=0, atol=1e-9)
    assert result.orientation_error.max().item() < 1e-3
    assert bool((result.q >= JOINT_LOWER).all() and (result.q <= JOINT_UPPER).all())


def test_ik_position_only_from_random_starts(arm):
    q_true = sample((40,), seed=8)
    target = arm.forward_kinematics(q_true).position
    result = arm.inverse_kinematics(target, generator=torch.Generator().manual_seed(1))
    assert result.orientation_error is None
    assert bool(result.converged.all())
    distance = (reference_fk(result.q)[..., :3, 3] - target).norm(dim=-1)
    assert distance.max().item() < 1e-3
    assert bool((result.q >= JOINT_LOWER).all() and (result.q <= JOINT_UPPER).all())


def test_ik_warm_started_path_stays_continuous(arm):
    # a 30 cm straight line at a fixed orientation, solved waypoint by waypoint as the
    # demonstration generator does, for 3 paths at once, starting near Baxter's neutral pose
    neutral = torch.tensor([0.0, -0.55, 0.0, 0.75, 0.0, 1.26, 0.0], dtype=F64)
    g = torch.Generator().manual_seed(3)
    q_first = neutral + 0.3 * (2 * torch.rand(3, 7, generator=g, dtype=F64) - 1)
    start = arm.forward_kinematics(q_first)
    direction = torch.tensor([-0.1, -0.1, -0.2], dtype=F64) / math.sqrt(0.06)
    path = start.position + torch.linspace(0.0, 0.3, 31, dtype=F64)[:, None, None] * direction
    q, steps = q_first, []
    for waypoint in path:
        result = arm.inverse_kinematics(waypoint, start.quaternion, q0=q)
        assert bool(result.converged.all())
        steps.append((result.q - q).abs().max().item())
        q = result.q
    pose = arm.forward_kinematics(q)
    torch.testing.assert_close(pose.position, path[-1], rtol=0, atol=1e-3)
    assert angle_between(pose.rotation, start.rotation).max().item() < 1e-2
    assert max(steps) < 0.2  # 1 cm per waypoint never needs a joint jump


def test_ik_broadcasts_batch_dims(arm):
    q_true = sample((2, 3), seed=10, margin=0.2)
    target = arm.forward_kinematics(q_true)
    result = arm.inverse_kinematics(target.position, q0=q_true[0, 0])
    assert result.q.shape == (2, 3, 7) and result.position_error.shape == (2, 3)
    empty = arm.inverse_kinematics(torch.zeros(0, 3, dtype=F64), q0=torch.zeros(7, dtype=F64))
    assert empty.q.shape == (0, 7)


def test_ik_flags_unreachable_target(arm):
    far = torch.tensor([[3.0, 0.0, 0.0], [0.8, 0.9, 0.3]], dtype=F64)
    result = arm.inverse_kinematics(far, generator=torch.Generator().manual_seed(2))
    assert result.converged.tolist() == [False, True]
    assert result.position_error[0].item() > 1.0


# -- limits ---------------------------------------------------------------------------------


def test_check_limits_passes_a_slow_trajectory_inside_limits(arm):
    dt = 0.01
    t = torch.linspace(0.0, 1.0, 101, dtype=F64)[:, None]
    centre = (JOINT_LOWER + JOINT_UPPER) / 2
    q = centre + 0.3 * torch.sin(2 * math.pi * 0.5 * t)  # peak speed 0.94 rad/s < 1.5
    report = arm.check_limits(q, dt)
    assert report.position_violation.shape == (101, 7)
    assert report.velocity_violation.shape == (100, 7)
    assert bool(report.ok) and not bool(report.position_violation.any())
    assert report.max_position_excess.item() == 0.0
    assert 0.5 < report.max_velocity_ratio.item() < 1.0


def test_check_limits_flags_position_and_velocity_violations(arm):
    dt = 0.1
    q = torch.zeros(2, 5, 7, dtype=F64) + (JOINT_LOWER + JOINT_UPPER) / 2
    q[0, 3, 1] = JOINT_UPPER[1] + 0.05  # over the s1 limit, and a jump of > 1.5 rad/s
    q[1, 2:, 4] += 0.8  # a w0 step of 8 rad/s = 2x its limit, inside position limits
    report = arm.check_limits(q, dt)
    assert report.ok.tolist() == [False, False]
    assert report.position_violation.nonzero().tolist() == [[0, 3, 1]]
    assert report.max_position_excess[0].item() == pytest.approx(0.05, abs=1e-12)
    assert report.max_position_excess[1].item() == 0.0
    assert report.velocity_violation[1].nonzero().tolist() == [[1, 4]]
    assert report.max_velocity_ratio[1].item() == pytest.approx(2.0, rel=1e-9)
    assert report.velocity_violation[0].nonzero().tolist() == [[2, 1], [3, 1]]
    jump = (UPPER[1] + 0.05 - q[0, 0, 1].item()) / dt
    assert report.max_velocity_ratio[0].item() == pytest.approx(jump / 1.5, rel=1e-9)


def test_clamp_to_limits(arm):
    q = torch.stack([JOINT_LOWER - 1.0, JOINT_UPPER + 1.0, (JOINT_LOWER + JOINT_UPPER) / 2])
    clamped = arm.clamp_to_limits(q)
    torch.testing.assert_close(clamped[0], JOINT_LOWER, rtol=0, atol=0)
    torch.testing.assert_close(clamped[1], JOINT_UPPER, rtol=0, atol=0)
    torch.testing.assert_close(clamped[2], q[2], rtol=0, atol=0)


# -- pose loss and errors -------------------------------------------------------------------


def test_pose_loss_zero_for_identical_positive_otherwise():
    q = sample((4, 20), seed=11)
    assert pose_loss(q, q).item() < 1e-12
    per_traj = pose_loss(q, q + 0.01, reduction="none")
    assert per_traj.shape == (4,) and bool((per_traj > 1e-6).all())
    torch.testing.assert_close(pose_loss(q, q + 0.01), per_traj.mean(), rtol=1e-12, atol=0)


def test_pose_loss_terms_are_the_documented_ones():
    # turning w2 spins the gripper about its own axis: no position error, angle exactly delta
    q = sample((3, 10), seed=12, margin=0.5)
    delta = 0.3
    turned = q.clone()
    turned[..., 6] += delta
    errors = pose_errors(turned, q)
    assert errors.position_rmse.max().item() < 1e-12
    torch.testing.assert_close(errors.orientation_error, torch.full((3,), delta, dtype=F64))
    loss = pose_loss(turned, q, orientation_weight=0.5, reduction="none")
    torch.testing.assert_close(loss, torch.full((3,), 0.5 * 2 * (1 - math.cos(delta)), dtype=F64))
    # and with the orientation weight at zero only the squared distance is left
    shifted = q + 0.05
    dist_sq = (reference_fk(shifted)[..., :3, 3] - reference_fk(q)[..., :3, 3]).square().sum(-1)
    loss = pose_loss(shifted, q, orientation_weight=0.0, reduction="none")
    torch.testing.assert_close(loss, dist_sq.mean(-1))
    torch.testing.assert_close(pose_errors(shifted, q).position_rmse, dist_sq.mean(-1).sqrt())


def test_pose_loss_gradient_is_finite_and_correct():
    q_true = sample((2, 5), seed=13)
    q_pred = (q_true + 0.1).requires_grad_()
    loss = pose_loss(q_pred, q_true)
    (grad,) = torch.autograd.grad(loss, q_pred)
    assert bool(torch.isfinite(grad).all()) and grad.abs().max().item() > 1e-4
    assert torch.autograd.gradcheck(lambda x: pose_loss(x, q_true), (q_pred,))
    # at the optimum the loss is flat, not undefined
    q_same = q_true.clone().requires_grad_()
    (grad,) = torch.autograd.grad(pose_loss(q_same, q_true), q_same)
    assert grad.abs().max().item() < 1e-6


def test_pose_loss_broadcasts_one_truth_over_samples():
    q_true = sample((20,), seed=14)
    q_pred = q_true + torch.tensor([0.0, 0.02, 0.05], dtype=F64)[:, None, None]
    loss = pose_loss(q_pred, q_true, reduction="none")
    assert loss.shape == (3,)
    assert loss[0].item() < 1e-12 < loss[1].item() < loss[2].item()


# -- bad input ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (
            lambda a: a.forward_kinematics(torch.zeros(3, 6)),
            r"q must have shape \(\.\.\., 7\), got \(3, 6\)",
        ),
        (lambda a: a.jacobian(torch.tensor([0.0] * 6 + [float("nan")])), r"q contains 1 NaN"),
        (
            lambda a: a.forward_kinematics(torch.full((7,), float("inf"))),
            r"q contains 7 NaN or inf",
        ),
        (
            lambda a: a.check_limits(torch.zeros(7), 0.1),
            r"q must have shape \(\.\.\., T, 7\), got \(7,\)",
        ),
        (lambda a: a.check_limits(torch.zeros(4, 7), 0.0), r"dt must be a finite number > 0"),
        (
            lambda a: a.inverse_kinematics(torch.zeros(5, 2)),
            r"target_position must have shape \(\.\.\., 3\)",
        ),
        (
            lambda a: a.inverse_kinematics(torch.zeros(3), torch.zeros(4)),
            r"target_quaternion must have non-zero norm",
        ),
        (
            lambda a: a.inverse_kinematics(torch.zeros(2, 3), q0=torch.zeros(3, 7)),
            r"batch dimensions must broadcast.*target_position \(2, 3\).*q0 \(3, 7\)",
        ),
        (
            lambda a: a.inverse_kinematics(torch.zeros(3), q0=torch.zeros(6)),
            r"q0 must have shape \(\.\.\., 7\)",
        ),
        (
            lambda a: pose_loss(torch.zeros(4, 7), torch.zeros(5, 7)),
            r"q_pred and q_true must broadcast",
        ),
        (lambda a: pose_loss(torch.zeros(4, 7), torch.zeros(4, 7), reduction="sum"), r"reduction"),
        (
            lambda a: pose_errors(torch.zeros(7), torch.zeros(7)),
            r"q_pred must have shape \(\.\.\., T, 7\)",
        ),
    ],
)
def test_bad_input_raises_value_error_naming_argument(arm, call, message):
    with pytest.raises(ValueError, match=message):
        call(arm)


def test_non_numeric_input_raises_type_error(arm):
    with pytest.raises(TypeError, match="q must be"):
        arm.forward_kinematics("zeros")
    with pytest.raises(TypeError, match="dtype must be a floating"):
        BaxterLeftArm(dtype=torch.int64)


def test_sample_configurations_and_default_dtype():
    arm32 = BaxterLeftArm().to(dtype=torch.float32)
    q = arm32.sample_configurations((5000,), generator=torch.Generator().manual_seed(15))
    assert q.shape == (5000, 7) and q.dtype == torch.float32
    assert bool((q >= JOINT_LOWER.float()).all() and (q <= JOINT_UPPER.float()).all())
    torch.testing.assert_close(q.min(0).values.double(), JOINT_LOWER, rtol=0, atol=0.01)
    torch.testing.assert_close(q.max(0).values.double(), JOINT_UPPER, rtol=0, atol=0.01)
    assert arm32.forward_kinematics(np.zeros(7)).matrix.dtype == torch.float32


def test_ik_accepts_an_unbatched_target():
    arm = BaxterLeftArm()
    q = torch.zeros(7, dtype=torch.float64)
    q[1] = -0.5
    q[3] = 1.0
    target = arm.forward_kinematics(q).position  # shape (3,)
    res = arm.inverse_kinematics(target, q0=q + 0.05)
    assert res.q.shape == (7,)
    assert float((arm.forward_kinematics(res.q).position - target).norm()) < 1e-3
