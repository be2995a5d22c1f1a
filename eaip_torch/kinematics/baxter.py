"""Baxter's left arm: joint limits, forward kinematics, Jacobian and inverse kinematics.

The arm's numbers are written down once, in ``baxter_left_arm.urdf`` next to this file; the
constants and the pytorch-kinematics chain below are both read from it. Poses are those of the
``left_gripper`` frame in Baxter's ``base`` frame, whose origin is about ``BASE_HEIGHT`` m above
the floor.

Every function takes leading batch dimensions: joint angles are ``(..., 7)`` in the order of
``JOINT_NAMES`` (s0, s1, e0, e1, w0, w1, w2), trajectories ``(..., T, 7)``.

Tensors are computed in their own dtype and device, so a float32 CUDA batch gets a float32 CUDA
chain (built once per dtype and device and cached). Numpy arrays and lists use the arm's default
dtype and device, float64 on the CPU unless changed with ``BaxterLeftArm.to``.
"""

from __future__ import annotations

import functools
import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import pytorch_kinematics as pk
import torch

from eaip_torch._checks import as_tensor, check_finite, check_int, check_positive

URDF_PATH = Path(__file__).with_name("baxter_left_arm.urdf")
END_LINK = "left_gripper"
BASE_HEIGHT = 0.93
"""Height of Baxter's ``base`` frame above the floor, in metres."""

N_JOINTS = 7


def _origin_matrix(xyz: list[float], rpy: list[float]) -> torch.Tensor:
    """URDF ``<origin>`` as a float64 (4, 4) transform, R = Rz(yaw) Ry(pitch) Rx(roll)."""
    roll, pitch, yaw = rpy
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return torch.tensor(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr, xyz[0]],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr, xyz[1]],
            [-sp, cp * sr, cp * cr, xyz[2]],
            [0.0, 0.0, 0.0, 1.0],
        ],
        dtype=torch.float64,
    )


def _floats(text: str | None, default: str) -> list[float]:
    return [float(v) for v in (text or default).split()]


@dataclass(frozen=True)
class _Description:
    text: str
    origins: dict[str, torch.Tensor]  # joint name -> (4, 4) float64 origin
    joint_names: tuple[str, ...]  # movable joints, base to tip
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    velocity: tuple[float, ...]


def _read_urdf(path: Path) -> _Description:
    text = path.read_text()
    joints = ET.fromstring(text).findall("joint")
    origins, names, lower, upper, velocity = {}, [], [], [], []
    for joint in joints:
        origin = joint.find("origin")
        attrs = origin.attrib if origin is not None else {}
        origins[joint.get("name")] = _origin_matrix(
            _floats(attrs.get("xyz"), "0 0 0"), _floats(attrs.get("rpy"), "0 0 0")
        )
        if joint.get("type") != "fixed":
            limit = joint.find("limit")
            names.append(joint.get("name"))
            lower.append(float(limit.get("lower")))
            upper.append(float(limit.get("upper")))
            velocity.append(float(limit.get("velocity")))
    if len(names) != N_JOINTS:
        raise ValueError(f"{path} must describe {N_JOINTS} movable joints, found {len(names)}")
    return _Description(text, origins, tuple(names), tuple(lower), tuple(upper), tuple(velocity))


_URDF = _read_urdf(URDF_PATH)

JOINT_NAMES: tuple[str, ...] = _URDF.joint_names
"""The 7 joints in the order of the last axis of every joint tensor."""
JOINT_LOWER = torch.tensor(_URDF.lower, dtype=torch.float64)
"""(7,) lower position limits, rad."""
JOINT_UPPER = torch.tensor(_URDF.upper, dtype=torch.float64)
"""(7,) upper position limits, rad."""
VELOCITY_LIMITS = torch.tensor(_URDF.velocity, dtype=torch.float64)
"""(7,) joint speed limits, rad/s (symmetric)."""


@functools.cache
def _chain(dtype: torch.dtype, device: torch.device) -> pk.SerialChain:
    """The serial chain base -> left_gripper for one dtype and device.

    ``pk.build_serial_chain_from_urdf`` parses joint origins in float32 (errors of ~1e-8 m and
    rad per joint), so the chain is built in two steps and the origins are replaced in between
    by float64 ones computed from the same URDF text.
    """
    tree = pk.build_chain_from_urdf(_URDF.text).to(dtype=torch.float64)
    for name in tree.get_frame_names(exclude_fixed=False):
        frame = tree.find_frame(name)
        frame.link.offset = None  # our links carry no <origin>; None means identity
        if frame.joint.name in _URDF.origins:
            frame.joint.offset = pk.Transform3d(matrix=_URDF.origins[frame.joint.name])
    chain = pk.SerialChain(tree, END_LINK, dtype=torch.float64)
    if tuple(chain.get_joint_parameter_names()) != JOINT_NAMES:
        raise RuntimeError(f"chain joints {chain.get_joint_parameter_names()} != {JOINT_NAMES}")
    return chain.to(dtype=dtype, device=device)


def _matrix_to_quaternion(rotation: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotations -> (..., 4) unit quaternions (w, x, y, z) with w >= 0."""
    quat = pk.matrix_to_quaternion(rotation)
    quat = quat / quat.norm(dim=-1, keepdim=True)
    return torch.where(quat[..., :1] < 0, -quat, quat)


def _rotation_angle(r_a: torch.Tensor, r_b: torch.Tensor) -> torch.Tensor:
    """Geodesic angle (rad, in [0, pi]) between rotations (..., 3, 3)."""
    rel = r_a.transpose(-1, -2) @ r_b
    cos = (rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0
    axial = torch.stack(
        [
            rel[..., 2, 1] - rel[..., 1, 2],
            rel[..., 0, 2] - rel[..., 2, 0],
            rel[..., 1, 0] - rel[..., 0, 1],
        ],
        dim=-1,
    )
    # atan2 stays accurate near 0 and pi, where acos of the trace loses half the digits
    return torch.atan2(axial.norm(dim=-1) / 2.0, cos)


@dataclass(frozen=True)
class Pose:
    """Gripper pose in the base frame.

    Attributes:
        matrix: (..., 4, 4) homogeneous transform base <- left_gripper.
    """

    matrix: torch.Tensor

    @property
    def position(self) -> torch.Tensor:
        """(..., 3) gripper position, m."""
        return self.matrix[..., :3, 3]

    @property
    def rotation(self) -> torch.Tensor:
        """(..., 3, 3) gripper orientation as a rotation matrix."""
        return self.matrix[..., :3, :3]

    @property
    def quaternion(self) -> torch.Tensor:
        """(..., 4) unit quaternion (w, x, y, z), sign chosen so that w >= 0."""
        return _matrix_to_quaternion(self.rotation)


@dataclass(frozen=True)
class IKResult:
    """Outcome of ``BaxterLeftArm.inverse_kinematics`` for a batch ``(...)`` of targets.

    Attributes:
        q: (..., 7) joint angles, always within the joint limits.
        converged: (...,) whether ``q`` reaches the target within both tolerances.
        position_error: (...,) distance from the gripper at ``q`` to the target, m.
        orientation_error: (...,) geodesic angle to the target orientation, rad; ``None`` for
            position-only targets.
        iterations: solver iterations run (the batch stops when all targets converged).
    """

    q: torch.Tensor
    converged: torch.Tensor
    position_error: torch.Tensor
    orientation_error: torch.Tensor | None
    iterations: int


@dataclass(frozen=True)
class LimitReport:
    """Joint-limit violations of a trajectory batch ``(..., T, 7)``.

    Attributes:
        position_violation: (..., T, 7) True where q is outside [JOINT_LOWER, JOINT_UPPER].
        velocity_violation: (..., T-1, 7) True where the finite-difference speed
            |q[t+1] - q[t]| / dt exceeds VELOCITY_LIMITS.
        max_position_excess: (...,) largest distance beyond a position limit, rad (0 if none).
        max_velocity_ratio: (...,) largest |velocity| / limit over steps and joints; above 1 is
            a violation, and slowing the trajectory down by this factor removes it.
    """

    position_violation: torch.Tensor
    velocity_violation: torch.Tensor
    max_position_excess: torch.Tensor
    max_velocity_ratio: torch.Tensor

    @property
    def ok(self) -> torch.Tensor:
        """(...,) True where the trajectory violates no limit."""
        return ~(
            self.position_violation.flatten(-2).any(-1)
            | self.velocity_violation.flatten(-2).any(-1)
        )


def _uniform_configurations(batch_shape: tuple[int, ...], generator) -> torch.Tensor:
    """(*batch_shape, 7) float64 CPU joint angles, uniform within the limits."""
    u = torch.rand((*batch_shape, N_JOINTS), generator=generator, dtype=torch.float64)
    return JOINT_LOWER + u * (JOINT_UPPER - JOINT_LOWER)


def _amax_or_zero(x: torch.Tensor) -> torch.Tensor:
    """Max over the last two dims, 0 when they are empty (a trajectory of one step)."""
    flat = x.flatten(-2)
    return torch.cat([flat.new_zeros(*flat.shape[:-1], 1), flat], dim=-1).amax(-1)


class BaxterLeftArm:
    """Kinematics of Baxter's left arm, base frame -> ``left_gripper``.

    A thin, stateless wrapper around a pytorch-kinematics ``SerialChain``. Arguments that are
    tensors are computed in their own dtype and device; numpy arrays and lists use ``dtype``
    and ``device`` given here (or set later with ``to``).
    """

    def __init__(self, dtype: torch.dtype = torch.float64, device: torch.device | str = "cpu"):
        self.dtype: torch.dtype = torch.float64
        self.device: torch.device = torch.device("cpu")
        self.to(dtype=dtype, device=device)

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None):
        """Set the default dtype and device for non-tensor inputs; returns ``self``."""
        if dtype is not None:
            if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
                raise TypeError(f"dtype must be a floating torch.dtype, got {dtype!r}")
            self.dtype = dtype
        if device is not None:
            self.device = torch.device(device)
        return self

    def __repr__(self) -> str:
        return f"BaxterLeftArm(dtype={self.dtype}, device={self.device})"

    @property
    def chain(self) -> pk.SerialChain:
        """The pytorch-kinematics chain for the default dtype and device.

        Cached and shared by every ``BaxterLeftArm``: read it, do not modify it.
        """
        return _chain(self.dtype, self.device)

    # -- input handling ---------------------------------------------------------------------

    def _tensor(self, value, name: str, size: int, layout: str, *, min_rank: int = 1, like=None):
        """Validate a (..., size) argument; ``like`` fixes dtype and device when given."""
        if like is not None:
            t = as_tensor(value, name, dtype=like.dtype, device=like.device)
        elif isinstance(value, torch.Tensor):
            t = as_tensor(value, name, dtype=None if value.is_floating_point() else self.dtype)
        else:
            t = as_tensor(value, name, dtype=self.dtype, device=self.device)
        if t.dim() < min_rank or t.shape[-1] != size:
            raise ValueError(f"{name} must have shape {layout}, got {tuple(t.shape)}")
        return check_finite(t, name)

    def _joints(self, q, name: str = "q", like=None) -> torch.Tensor:
        return self._tensor(q, name, N_JOINTS, "(..., 7)", like=like)

    def _trajectory(self, q, name: str, like=None) -> torch.Tensor:
        return self._tensor(q, name, N_JOINTS, "(..., T, 7)", min_rank=2, like=like)

    # -- kinematics -------------------------------------------------------------------------

    def forward_kinematics(self, q) -> Pose:
        """Gripper pose for joint angles ``q`` of shape (..., 7); differentiable w.r.t. ``q``."""
        q = self._joints(q)
        matrix = _chain(q.dtype, q.device).forward_kinematics(q.reshape(-1, N_JOINTS)).get_matrix()
        return Pose(matrix.reshape(*q.shape[:-1], 4, 4))

    def jacobian(self, q) -> torch.Tensor:
        """Geometric Jacobian (..., 6, 7) of the gripper at joint angles ``q`` (..., 7).

        Rows 0-2 map joint velocities to the gripper's linear velocity, rows 3-5 to its
        angular velocity, both expressed in the base frame.
        """
        q = self._joints(q)
        jac = _chain(q.dtype, q.device).jacobian(q.reshape(-1, N_JOINTS))
        return jac.reshape(*q.shape[:-1], 6, N_JOINTS)

    def position_jacobian(self, q) -> tuple[torch.Tensor, torch.Tensor]:
        """Gripper position (..., 3) and its Jacobian (..., 3, 7) w.r.t. the joint angles
        ``q`` (..., 7), from one pass of the chain (base frame, m and m/rad).

        The Jacobian is the linear-velocity part of
        [`jacobian`][eaip_torch.kinematics.baxter.BaxterLeftArm.jacobian]: d position / d q."""
        q = self._joints(q)
        jac, pose = _chain(q.dtype, q.device).jacobian(q.reshape(-1, N_JOINTS), ret_eef_pose=True)
        batch = q.shape[:-1]
        return pose[:, :3, 3].reshape(*batch, 3), jac[:, :3].reshape(*batch, 3, N_JOINTS)

    def sample_configurations(self, batch_shape=(), generator: torch.Generator | None = None):
        """Joint angles (*batch_shape, 7) drawn uniformly within the joint limits.

        ``generator`` must live on the CPU; the samples are moved to the default device.
        """
        q = _uniform_configurations(tuple(batch_shape), generator)
        return q.to(dtype=self.dtype, device=self.device)

    @torch.no_grad()
    def inverse_kinematics(
        self,
        target_position,
        target_quaternion=None,
        q0=None,
        *,
        num_random_starts: int | None = None,
        position_tolerance: float = 1e-4,
        orientation_tolerance: float = 1e-3,
        max_iterations: int = 100,
        generator: torch.Generator | None = None,
    ) -> IKResult:
        """Joint angles that put the gripper at the target poses, for a batch ``(...)``.

        Damped least squares (``pk.PseudoInverseIK``), projected onto the joint limits after
        every step. Each target is solved from the warm start ``q0`` (if given) and from
        ``num_random_starts`` configurations drawn uniformly within the limits, all in one
        batch; the first start that converges is returned (so a warm start wins ties and a
        path solved waypoint by waypoint stays on one branch), else the closest one.
        Not differentiable: it runs under ``torch.no_grad``.

        Args:
            target_position: (..., 3) gripper positions in the base frame, m.
            target_quaternion: (..., 4) gripper orientations (w, x, y, z), normalised here;
                ``None`` for position-only targets (the orientation is left free).
            q0: (..., 7) or (7,) warm start, e.g. the previous waypoint's solution.
            num_random_starts: random starts per target; default 0 with ``q0``, 16 without.
            position_tolerance: convergence radius, m.
            orientation_tolerance: convergence angle, rad (ignored for position-only targets).
            max_iterations: solver iterations per call.
            generator: CPU random generator for the random starts.

        Returns:
            ``IKResult`` with ``q`` (..., 7), ``converged`` and the residual errors (...,).
        """
        position = self._tensor(target_position, "target_position", 3, "(..., 3)")
        shapes = [position.shape[:-1]]
        quat = None
        if target_quaternion is not None:
            quat = self._tensor(
                target_quaternion, "target_quaternion", 4, "(..., 4)", like=position
            )
            norm = quat.norm(dim=-1, keepdim=True)
            if bool((norm < 1e-9).any()):
                raise ValueError("target_quaternion must have non-zero norm")
            quat = quat / norm
            shapes.append(quat.shape[:-1])
        if q0 is not None:
            q0 = self._joints(q0, "q0", like=position)
            shapes.append(q0.shape[:-1])
        try:
            batch = torch.broadcast_shapes(*shapes)
        except RuntimeError:
            args = {"target_position": position, "target_quaternion": quat, "q0": q0}
            given = ", ".join(f"{k} {tuple(v.shape)}" for k, v in args.items() if v is not None)
            raise ValueError(f"batch dimensions must broadcast, got {given}") from None
        if num_random_starts is None:
            num_random_starts = 0 if q0 is not None else 16
        check_int(num_random_starts, "num_random_starts", minimum=0 if q0 is not None else 1)
        check_positive(position_tolerance, "position_tolerance")
        check_positive(orientation_tolerance, "orientation_tolerance")
        check_int(max_iterations, "max_iterations", minimum=1)

        dtype, device = position.dtype, position.device
        chain = _chain(dtype, device)
        n = math.prod(batch)
        lower, upper = (
            JOINT_LOWER.to(dtype=dtype, device=device),
            JOINT_UPPER.to(dtype=dtype, device=device),
        )

        starts = []
        if q0 is not None:
            starts.append(
                torch.clamp(q0.expand(*batch, N_JOINTS).reshape(n, N_JOINTS), lower, upper)
            )
        if num_random_starts:
            random = _uniform_configurations((n, num_random_starts), generator)
            starts.extend(random.to(dtype=dtype, device=device).unbind(1))
        starts = torch.stack(starts, dim=1)  # (n, R, 7)
        num_starts = starts.shape[1]

        target = torch.eye(4, dtype=dtype, device=device).repeat(n, 1, 1)
        target[:, :3, 3] = position.expand(*batch, 3).reshape(n, 3)
        if quat is not None:
            target[:, :3, :3] = pk.quaternion_to_matrix(quat.expand(*batch, 4).reshape(n, 4))

        if n == 0:
            empty = position.new_zeros(*batch)
            return IKResult(
                position.new_zeros(*batch, N_JOINTS),
                torch.zeros(batch, dtype=torch.bool, device=device),
                empty,
                None if quat is None else empty,
                0,
            )

        solver = pk.PseudoInverseIK(
            chain,
            retry_configs=starts[0],
            pos_tolerance=position_tolerance,
            # a position-only target drops the rotation rows (weight 0) and never fails on them
            rot_tolerance=orientation_tolerance if quat is not None else math.inf,
            orientation_weight=1.0 if quat is not None else 0.0,
            max_iterations=max_iterations,
            early_stopping_any_converged=True,
            # pk measures "no improvement" on the unweighted 6-D error, which a free
            # orientation may grow while the position converges
            early_stopping_no_improvement="any" if quat is not None else None,
            clamp_to_limits=True,
            enforce_joint_limits=True,
        )
        # pk takes per-target starts (n, R, 7) in solve() but only (R, 7) in its constructor
        solver.initial_config = starts
        solution = solver.solve(pk.Transform3d(matrix=target))

        q_all = torch.clamp(solution.solutions, lower, upper)  # (n, R, 7)
        reached = chain.forward_kinematics(q_all.reshape(-1, N_JOINTS)).get_matrix()
        reached = reached.reshape(n, num_starts, 4, 4)
        pos_err = (reached[..., :3, 3] - target[:, None, :3, 3]).norm(dim=-1)
        score = pos_err / position_tolerance
        rot_err = None
        if quat is not None:
            rot_err = _rotation_angle(reached[..., :3, :3], target[:, None, :3, :3])
            score = torch.maximum(score, rot_err / orientation_tolerance)
        ok = score < 1.0
        # first converged start (argmax returns the first True), else the smallest scaled error
        best = torch.where(ok.any(1), ok.to(torch.uint8).argmax(1), score.argmin(1))
        rows = torch.arange(n, device=device)

        def pick(x):
            return x[rows, best].reshape((*batch, *x.shape[2:]))

        return IKResult(
            q=pick(q_all),
            converged=pick(ok),
            position_error=pick(pos_err),
            orientation_error=None if rot_err is None else pick(rot_err),
            iterations=solution.iterations,
        )

    # -- joint limits -----------------------------------------------------------------------

    def check_limits(self, q, dt: float) -> LimitReport:
        """Position and velocity limit violations of joint trajectories ``q`` (..., T, 7).

        Velocities are forward differences (q[t+1] - q[t]) / dt, so a trajectory of T steps
        has T-1 of them.
        """
        q = self._trajectory(q, "q")
        dt = check_positive(dt, "dt")
        lower, upper, vmax = (
            x.to(dtype=q.dtype, device=q.device)
            for x in (JOINT_LOWER, JOINT_UPPER, VELOCITY_LIMITS)
        )
        excess = torch.maximum(lower - q, q - upper).clamp(min=0.0)
        speed = (q[..., 1:, :] - q[..., :-1, :]).abs() / dt
        return LimitReport(
            position_violation=excess > 0,
            velocity_violation=speed > vmax,
            max_position_excess=_amax_or_zero(excess),
            max_velocity_ratio=_amax_or_zero(speed / vmax),
        )

    def clamp_to_limits(self, q) -> torch.Tensor:
        """Joint angles ``q`` (..., 7) clamped into [JOINT_LOWER, JOINT_UPPER]."""
        q = self._joints(q)
        return torch.clamp(q, JOINT_LOWER.to(q), JOINT_UPPER.to(q))


@functools.lru_cache(maxsize=1)
def _default_arm() -> BaxterLeftArm:
    return BaxterLeftArm()


def _trajectory_poses(q_pred, q_true, arm: BaxterLeftArm | None) -> tuple[Pose, Pose]:
    arm = arm or _default_arm()
    q_pred = arm._trajectory(q_pred, "q_pred")
    q_true = arm._trajectory(q_true, "q_true", like=q_pred)
    try:
        shape = torch.broadcast_shapes(q_pred.shape, q_true.shape)
    except RuntimeError:
        raise ValueError(
            f"q_pred and q_true must broadcast, got {tuple(q_pred.shape)} and {tuple(q_true.shape)}"
        ) from None
    fk = arm.forward_kinematics
    return fk(q_pred.expand(shape)), fk(q_true.expand(shape))


def pose_loss(
    q_pred,
    q_true,
    *,
    orientation_weight: float = 0.01,
    reduction: str = "mean",
    arm: BaxterLeftArm | None = None,
) -> torch.Tensor:
    """Task-space loss between joint trajectories ``q_pred`` and ``q_true`` (..., T, 7).

    Per trajectory, the mean over T of

        |p_pred - p_true|^2 + orientation_weight * (3 - tr(R_predᵀ R_true))

    where p is the gripper position (m) and R its orientation. The orientation term is the
    chordal distance ½|R_pred - R_true|_F² = 2(1 - cos θ) ≈ θ² for an angle θ between the
    two; unlike θ itself it is smooth at θ = 0. So ``orientation_weight`` is a squared lever
    arm (m²): the default 0.01 weighs an orientation error θ like a 0.1·θ m position error.
    Differentiable w.r.t. both inputs.

    Args:
        reduction: "mean" for a scalar (mean over the batch), "none" for shape (...,).
    """
    orientation_weight = check_positive(orientation_weight, "orientation_weight", allow_zero=True)
    if reduction not in ("mean", "none"):
        raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")
    pred, true = _trajectory_poses(q_pred, q_true, arm)
    position = (pred.position - true.position).square().sum(-1)
    trace = (pred.rotation * true.rotation).sum((-1, -2))  # tr(Aᵀ B) without the matmul
    loss = (position + orientation_weight * (3.0 - trace)).mean(-1)
    return loss.mean() if reduction == "mean" else loss


@dataclass(frozen=True)
class PoseErrors:
    """Task-space errors per trajectory, shape (...,).

    Attributes:
        position_rmse: root mean square over time of the gripper distance, m.
        orientation_error: mean over time of the geodesic angle between the orientations, rad.
    """

    position_rmse: torch.Tensor
    orientation_error: torch.Tensor


def pose_errors(q_pred, q_true, *, arm: BaxterLeftArm | None = None) -> PoseErrors:
    """Gripper position RMSE and mean orientation angle between trajectories (..., T, 7).

    Meant for reporting; train on ``pose_loss``, which stays smooth where the errors are 0.
    """
    pred, true = _trajectory_poses(q_pred, q_true, arm)
    distance_sq = (pred.position - true.position).square().sum(-1)
    return PoseErrors(
        position_rmse=distance_sq.mean(-1).sqrt(),
        orientation_error=_rotation_angle(pred.rotation, true.rotation).mean(-1),
    )


# The Baxter task's DoF layout: the partner's two hands (6 coordinates), then the 7 joints.
N_HUMAN = 6


def robot_pose_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    *,
    robot_dofs: Sequence[int] | slice = slice(N_HUMAN, N_HUMAN + 7),
    orientation_weight: float = 0.01,
    reduction: str = "mean",
) -> torch.Tensor:
    """Differentiable FK pose loss of trajectories in the model's DoF layout (..., T, N).

    The robot's joint angles are ``pred[..., robot_dofs]`` (default: DoFs 6-12, after the six
    hand coordinates); the loss is [`pose_loss`][eaip_torch.kinematics.baxter.pose_loss] of them:
    per trajectory, the mean over T of |p_pred - p_true|^2 + orientation_weight (3 - tr(R_pred^T
    R_true)). Gradients flow to ``pred`` (and ``target``)."""
    pred = torch.as_tensor(pred)
    target = torch.as_tensor(target)
    if pred.shape[-1] != target.shape[-1]:
        raise ValueError(
            f"pred and target must share the DoF layout, got {tuple(pred.shape)} and "
            f"{tuple(target.shape)}"
        )
    q_pred, q_true = pred[..., robot_dofs], target[..., robot_dofs]
    if q_pred.shape[-1] != 7:
        raise ValueError(f"robot_dofs must pick the 7 joint angles, got {q_pred.shape[-1]} DoFs")
    return pose_loss(q_pred, q_true, orientation_weight=orientation_weight, reduction=reduction)
