"""Baxter's left arm: URDF description, batched kinematics on pytorch-kinematics and the
differentiable FK pose losses."""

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

__all__ = [
    "BASE_HEIGHT",
    "END_LINK",
    "JOINT_LOWER",
    "JOINT_NAMES",
    "JOINT_UPPER",
    "URDF_PATH",
    "VELOCITY_LIMITS",
    "BaxterLeftArm",
    "IKResult",
    "LimitReport",
    "Pose",
    "PoseErrors",
    "pose_errors",
    "pose_loss",
    "robot_pose_loss",
]
