"""Baxter's left arm: URDF description, batched kinematics on pytorch-kinematics, the
differentiable FK pose losses and task-space (gripper) via-points on predictions."""

from eaip_torch.kinematics.baxter import (
    BASE_HEIGHT,
    END_LINK,
    JOINT_LOWER,
    JOINT_NAMES,
    JOINT_UPPER,
    URDF_PATH,
    VELOCITY_LIMITS,
    BaxterLeftArm,
    IKResult,
    LimitReport,
    Pose,
    PoseErrors,
    pose_errors,
    pose_loss,
    robot_pose_loss,
)
from eaip_torch.kinematics.taskspace import GripperViaResult, gripper_via_points

__all__ = [
    "BASE_HEIGHT",
    "END_LINK",
    "JOINT_LOWER",
    "JOINT_NAMES",
    "JOINT_UPPER",
    "URDF_PATH",
    "VELOCITY_LIMITS",
    "BaxterLeftArm",
    "GripperViaResult",
    "IKResult",
    "LimitReport",
    "Pose",
    "PoseErrors",
    "gripper_via_points",
    "pose_errors",
    "pose_loss",
    "robot_pose_loss",
]
