"""Demonstration data: the toy study's generator, the
[`Recording`][eaip_torch.data.recordings.Recording] schema and its NPZ,
CSV and ROS bag files."""

from .recordings import (
    ENV_TOPICS,
    HAND_TOPICS,
    HUMAN_NAMES,
    JOINT_TOPIC,
    ROBOT_NAMES,
    Recording,
    load_csv,
    load_npz,
    read_rosbag,
    save_csv,
    save_npz,
    write_rosbag,
)
from .toy import (
    NOVEL_OBJECTS,
    OBJECT_X,
    TRAIN_OBJECTS,
    ToyData,
    make_novel_trajectories,
    make_toy_data,
)

__all__ = [
    "ENV_TOPICS",
    "HAND_TOPICS",
    "HUMAN_NAMES",
    "JOINT_TOPIC",
    "NOVEL_OBJECTS",
    "OBJECT_X",
    "ROBOT_NAMES",
    "TRAIN_OBJECTS",
    "Recording",
    "ToyData",
    "load_csv",
    "load_npz",
    "make_novel_trajectories",
    "make_toy_data",
    "read_rosbag",
    "save_csv",
    "save_npz",
    "write_rosbag",
]
