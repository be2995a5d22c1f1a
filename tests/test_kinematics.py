"""Tests for eaip_torch.kinematics: Baxter left-arm FK, Jacobian, IK, limits and pose losses."""

from __future__ import annotations

import math

import numpy as np
import pytest
import pytorch_kinematics as pk
import torch
from conftest import fd_tol, tol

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

# The rounding of forward kinematics: the gripper pose is a chain of about 20 products of 4 x 4
# matrices (the mount, 7 joint origins and rotations, each origin itself rz ry rx, hand and
# endpoint), each entry a sum of 4 terms, so an entry rounds by eps x FK_SIZE relative to the
# chain's scale: 1 for the rotation, the arm's reach (|position| < 1.6 m, see
# test_gripper_reach_matches_baxter_workspace) for the position.
FK_SIZE = 4 * 20
REACH = 1.6


def fk_atol(dtype=F64) -> float:
    """Absolute tolerance of two computations of a pose's entries (m or unitless)."""
    return tol(dtype, size=FK_SIZE) * REACH


def angle_atol() -> float:
    """Absolute tolerance of ``angle_between``: arccos of a trace that rounds by eps x
    (FK_SIZE + 9) loses half the digits near 0, an angle error of sqrt(2 x that)."""
    return math.sqrt(2 * tol(F64, size=FK_SIZE + 9))


# inverse_kinematics' documented convergence radius and angle (its signature's defaults,
# position_tolerance=1e-4 m and orientation_tolerance=1e-3 rad, in its docstring): a converged
# result promises these, in physical units; they are not rounding
IK_POSITION_TOLERANCE = 1e-4
IK_ORIENTATION_TOLERANCE = 1e-3

# pose_loss of a pose with itself: |p - p|^2 is exactly 0, and 3 - tr(R^T R) rounds by
# 3 eps (2 FK_SIZE + 9) (R is orthonormal up to FK's rounding, its 9 squares are summed),
# times the default orientation_weight 0.01
ZERO_LOSS = 0.01 * 3 * tol(F64, size=2 * FK_SIZE + 9)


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
        # the same decimal literals parse to the same doubles: exact
        torch.testing.assert_close(const, torch.tensor(expected, dtype=F64), rtol=0, atol=0)
    assert BASE_HEIGHT == 0.93


def test_urdf_parses_silently_with_limits(capfd):
    chain = pk.build_serial_chain_from_urdf(URDF_PATH.read_text(), "left_gripper")
    out, err = capfd.readouterr()
    assert out == "" and err == ""
    assert chain.get_joint_parameter_names() == list(JOINT_NAMES)
    low, high = chain.get_joint_limits()
    vlow, vhigh = chain.get_joint_velocity_limits()
    # the URDF's decimal text parsed to the nearest double, as the literals are: one rounding
    # each, relative (measured 0: equal)
    rel = tol(F64)
    np.testing.assert_allclose(low, LOWER, rtol=rel, atol=0)
    np.testing.assert_allclose(high, UPPER, rtol=rel, atol=0)
    np.testing.assert_allclose(vhigh, VMAX, rtol=rel, atol=0)
    np.testing.assert_allclose(vlow, [-v for v in VMAX], rtol=rel, atol=0)


# -- forward kinematics ---------------------------------------------------------------------


@pytest.mark.numeric
def test_fk_matches_independent_matrix_products(arm):
    q = sample((4, 25), seed=0)
    pose = arm.forward_kinematics(q)
    expected = reference_fk(q)
    assert pose.matrix.shape == (4, 25, 4, 4) and pose.matrix.dtype == F64
    # two chains of FK_SIZE rounded terms (measured 3.3e-16 against fk_atol() = 2.8e-12)
    assert (pose.matrix - expected).abs().max().item() <= fk_atol()
    torch.testing.assert_close(pose.position, expected[..., :3, 3], rtol=0, atol=fk_atol())


@pytest.mark.numeric
def test_fk_zero_configuration_points_the_arm_out_at_45_degrees(arm):
    pose = arm.forward_kinematics(torch.zeros(7, dtype=F64))
    assert pose.matrix.shape == (4, 4)
    # straight arm along the mount's yaw of 0.7854 rad: x and y grow together
    x, y, z = pose.position.tolist()
    # exactly the mount's yaw but for FK's rounding over the horizontal distance (measured 0)
    dist = math.hypot(y - 0.219645, x - 0.024645)
    assert math.atan2(y - 0.219645, x - 0.024645) == pytest.approx(0.7854, abs=fk_atol() / dist)
    # Baxter's straight-arm gripper height and reach, quoted to the centimetre (the exact pose
    # is test_fk_matches_independent_matrix_products'): 0.01 m is the quote's precision
    assert z + BASE_HEIGHT == pytest.approx(1.25, abs=0.01)
    assert math.hypot(x, y) == pytest.approx(1.30, abs=0.01)


@pytest.mark.numeric
def test_quaternion_is_unit_positive_w_and_matches_matrix(arm):
    pose = arm.forward_kinematics(sample((200,), seed=1))
    quat = pose.quaternion
    assert quat.shape == (200, 4)
    # normalised by its norm, then its norm again: 4 squares summed twice (measured 2.2e-16)
    ones = torch.ones(200, dtype=F64)
    torch.testing.assert_close(quat.norm(dim=-1), ones, rtol=0, atol=tol(F64, size=8))
    assert bool((quat[:, 0] >= 0).all())
    # the rotation's rounding carried to the quaternion and back: pk takes each quaternion from
    # its largest component (a denominator >= 1: conditioning <= 2), and the matrix sums 3
    # terms of it per entry (measured 6.7e-16 against 3.9e-12)
    back = quaternion_to_matrix(quat)
    torch.testing.assert_close(back, pose.rotation, rtol=0, atol=tol(F64, size=FK_SIZE + 8, cond=2))


@pytest.mark.numeric
def test_fk_follows_input_dtype_and_accepts_numpy(arm):
    q = sample((10,), seed=2)
    pose32 = arm.forward_kinematics(q.float())
    assert pose32.matrix.dtype == torch.float32
    # FK rounded in float32 (measured 1.1e-7 m against fk_atol(float32) = 1.5e-3 m; a wrong link
    # or axis errs by centimetres)
    err32 = (pose32.position.double() - reference_fk(q)[..., :3, 3]).abs().max().item()
    assert err32 <= fk_atol(torch.float32)
    pose_np = arm.forward_kinematics(q.numpy())
    assert pose_np.matrix.dtype == F64
    torch.testing.assert_close(pose_np.matrix, reference_fk(q), rtol=0, atol=fk_atol())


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
    h = 1e-5

    def central(j, step):
        dq = torch.zeros(7, dtype=F64)
        dq[j] = step
        plus, minus = reference_fk(q + dq), reference_fk(q - dq)
        velocity = (plus[..., :3, 3] - minus[..., :3, 3]) / (2 * step)
        # dR/dq_j Rᵀ is the skew matrix of the angular velocity
        skew = (
            (plus[..., :3, :3] - minus[..., :3, :3]) / (2 * step) @ reference_fk(q)[..., :3, :3].mT
        )
        return velocity, torch.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], -1)

    for j in range(7):
        velocity, omega = central(j, h)
        v2, o2 = central(j, 2 * h)
        # each FK evaluation rounds by eps FK_SIZE x its scale (REACH m for the position, 1 for
        # the rotation), divided by h; plus the O(h^2) truncation, from the step doubled; deriv
        # 1: absolute (measured 2.4e-11 and 2.7e-11 against 2.8e-7 and 1.8e-7)
        tv = fd_tol(h, FK_SIZE * REACH, 1.0, trunc=float((v2 - velocity).abs().max()) / 3)
        to = fd_tol(h, FK_SIZE, 1.0, trunc=float((o2 - omega).abs().max()) / 3)
        torch.testing.assert_close(jac[:, :3, j], velocity, rtol=0, atol=tv)
        torch.testing.assert_close(jac[:, 3:, j], omega, rtol=0, atol=to)


@pytest.mark.numeric
def test_jacobian_batch_dims(arm):
    q = sample((2, 3), seed=6)
    # one computation batched and not: the Jacobian's entries are of the pose's scale, FK's
    # rounding (measured 0)
    torch.testing.assert_close(arm.jacobian(q)[1, 2], arm.jacobian(q[1, 2]), rtol=0, atol=fk_atol())
    assert arm.jacobian(q[0, 0]).shape == (6, 7)


# -- inverse kinematics ---------------------------------------------------------------------


@pytest.mark.numeric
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
    # converged promises the documented radius and angle; the independent FK differs from the
    # package's by its rounding
    assert distance.max().item() < IK_POSITION_TOLERANCE + fk_atol()
    angle = angle_between(reached[..., :3, :3], target.rotation).max().item()
    assert angle < IK_ORIENTATION_TOLERANCE + angle_atol()
    # the reported error is this distance but for FK's rounding
    torch.testing.assert_close(result.position_error, distance, rtol=0, atol=fk_atol())
    assert result.orientation_error.max().item() < IK_ORIENTATION_TOLERANCE
    assert bool((result.q >= JOINT_LOWER).all() and (result.q <= JOINT_UPPER).all())


def test_ik_position_only_from_random_starts(arm):
    q_true = sample((40,), seed=8)
    target = arm.forward_kinematics(q_true).position
    result = arm.inverse_kinematics(target, generator=torch.Generator().manual_seed(1))
    assert result.orientation_error is None
    assert bool(result.converged.all())
    distance = (reference_fk(result.q)[..., :3, 3] - target).norm(dim=-1)
    assert distance.max().item() < IK_POSITION_TOLERANCE + fk_atol()  # the documented radius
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
    # the last waypoint converged: within the documented radius and angle (each coordinate
    # within the distance), up to FK's rounding of path[-1]
    atol = IK_POSITION_TOLERANCE + fk_atol()
    torch.testing.assert_close(pose.position, path[-1], rtol=0, atol=atol)
    angle = angle_between(pose.rotation, start.rotation).max().item()
    assert angle < IK_ORIENTATION_TOLERANCE + angle_atol()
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


@pytest.mark.numeric
def test_check_limits_flags_position_and_velocity_violations(arm):
    dt = 0.1
    q = torch.zeros(2, 5, 7, dtype=F64) + (JOINT_LOWER + JOINT_UPPER) / 2
    q[0, 3, 1] = JOINT_UPPER[1] + 0.05  # over the s1 limit, and a jump of > 1.5 rad/s
    q[1, 2:, 4] += 0.8  # a w0 step of 8 rad/s = 2x its limit, inside position limits
    report = arm.check_limits(q, dt)
    assert report.ok.tolist() == [False, False]
    assert report.position_violation.nonzero().tolist() == [[0, 3, 1]]
    # (UPPER + 0.05) - UPPER: two roundings of the joint angle's size (measured 4e-17)
    excess_tol = tol(F64, size=2) * (UPPER[1] + 0.05)
    assert report.max_position_excess[0].item() == pytest.approx(0.05, abs=excess_tol)
    assert report.max_position_excess[1].item() == 0.0
    assert report.velocity_violation[1].nonzero().tolist() == [[1, 4]]
    # a sum, a difference, / dt and / the limit: 4 roundings, relative (measured 0)
    assert report.max_velocity_ratio[1].item() == pytest.approx(2.0, rel=tol(F64, size=4))
    assert report.velocity_violation[0].nonzero().tolist() == [[2, 1], [3, 1]]
    jump = (UPPER[1] + 0.05 - q[0, 0, 1].item()) / dt
    assert report.max_velocity_ratio[0].item() == pytest.approx(jump / 1.5, rel=tol(F64, size=4))


def test_clamp_to_limits(arm):
    q = torch.stack([JOINT_LOWER - 1.0, JOINT_UPPER + 1.0, (JOINT_LOWER + JOINT_UPPER) / 2])
    clamped = arm.clamp_to_limits(q)
    # clamping copies a limit or the value: exact
    torch.testing.assert_close(clamped[0], JOINT_LOWER, rtol=0, atol=0)
    torch.testing.assert_close(clamped[1], JOINT_UPPER, rtol=0, atol=0)
    torch.testing.assert_close(clamped[2], q[2], rtol=0, atol=0)


# -- pose loss and errors -------------------------------------------------------------------


@pytest.mark.numeric
def test_pose_loss_zero_for_identical_positive_otherwise():
    q = sample((4, 20), seed=11)
    assert pose_loss(q, q).item() <= ZERO_LOSS  # measured 2.3e-18 against 1.1e-14
    per_traj = pose_loss(q, q + 0.01, reduction="none")
    # 0.01 rad on every joint moves the gripper by millimetres: a loss above (1 mm)^2, far
    # above ZERO_LOSS (measured 2e-4 m^2)
    assert per_traj.shape == (4,) and bool((per_traj > 1e-6).all())
    # the mean of 4 trajectories' means, one way or the other: 4 roundings (measured 0)
    torch.testing.assert_close(
        pose_loss(q, q + 0.01), per_traj.mean(), rtol=tol(F64, size=4), atol=0
    )


@pytest.mark.numeric
def test_pose_loss_terms_are_the_documented_ones():
    # turning w2 spins the gripper about its own axis: no position error, angle exactly delta
    q = sample((3, 10), seed=12, margin=0.5)
    delta = 0.3
    turned = q.clone()
    turned[..., 6] += delta
    errors = pose_errors(turned, q)
    # the endpoint lies on w2's axis: its distance is FK's rounding of two positions, 3
    # coordinates each (measured 8.8e-18)
    assert errors.position_rmse.max().item() <= 2 * math.sqrt(3) * fk_atol()
    # the angle from a trace of FK_SIZE + 9 rounded terms; atan2's conditioning 1 (measured
    # 5.6e-17)
    rot_tol = tol(F64, size=FK_SIZE + 9)
    angle = torch.full((3,), delta, dtype=F64)
    torch.testing.assert_close(errors.orientation_error, angle, rtol=0, atol=rot_tol)
    loss = pose_loss(turned, q, orientation_weight=0.5, reduction="none")
    chordal = torch.full((3,), 0.5 * 2 * (1 - math.cos(delta)), dtype=F64)
    torch.testing.assert_close(loss, chordal, rtol=0, atol=0.5 * 3 * rot_tol)
    # and with the orientation weight at zero only the squared distance is left
    shifted = q + 0.05
    dist_sq = (reference_fk(shifted)[..., :3, 3] - reference_fk(q)[..., :3, 3]).square().sum(-1)
    loss = pose_loss(shifted, q, orientation_weight=0.0, reduction="none")
    # two FKs' positions, each coordinate within fk_atol(): a distance within 2 sqrt(3)
    # fk_atol(), relative to the RMS one (Cauchy-Schwarz over the steps), plus the sums of 3
    # coordinates and 10 steps; its square twice that (measured 1e-16 relative)
    dist = dist_sq.mean(-1).sqrt()
    rel = 2 * math.sqrt(3) * fk_atol() / float(dist.min()) + tol(F64, size=30)
    torch.testing.assert_close(loss, dist_sq.mean(-1), rtol=2 * rel, atol=0)
    torch.testing.assert_close(pose_errors(shifted, q).position_rmse, dist, rtol=rel, atol=0)


@pytest.mark.numeric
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
    # exactly 0 but for rounding: the position term's is 0, the orientation's sums 9 products
    # of |dR/dq| <= 1 with R that round by eps (FK_SIZE + 9), times the weight 0.01 (measured
    # 6.4e-20 against 1.8e-15)
    assert grad.abs().max().item() <= 0.01 * 9 * tol(F64, size=FK_SIZE + 9)


@pytest.mark.numeric
def test_pose_loss_broadcasts_one_truth_over_samples():
    q_true = sample((20,), seed=14)
    q_pred = q_true + torch.tensor([0.0, 0.02, 0.05], dtype=F64)[:, None, None]
    loss = pose_loss(q_pred, q_true, reduction="none")
    assert loss.shape == (3,)
    assert loss[0].item() <= ZERO_LOSS < loss[1].item() < loss[2].item()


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
    # n uniform draws leave a gap > g to a limit with probability (1 - g / range)^n, about
    # exp(-n g / range): g = range ln(1e6) / n is passed once in a million per joint and side
    # (a sampling bound, not rounding; measured gaps <= 0.0058 rad against 0.011-0.017)
    gap = (JOINT_UPPER - JOINT_LOWER) * math.log(1e6) / q.shape[0]
    assert bool((q.min(0).values.double() - JOINT_LOWER <= gap).all())
    assert bool((JOINT_UPPER - q.max(0).values.double() <= gap).all())
    assert arm32.forward_kinematics(np.zeros(7)).matrix.dtype == torch.float32


def test_ik_accepts_an_unbatched_target():
    arm = BaxterLeftArm()
    q = torch.zeros(7, dtype=torch.float64)
    q[1] = -0.5
    q[3] = 1.0
    target = arm.forward_kinematics(q).position  # shape (3,)
    res = arm.inverse_kinematics(target, q0=q + 0.05)
    assert res.q.shape == (7,) and bool(res.converged)
    # the documented convergence radius, and FK's rounding of the target
    reached = arm.forward_kinematics(res.q).position
    assert float((reached - target).norm()) < IK_POSITION_TOLERANCE + fk_atol()
