"""Synthetic demonstrations of the Baxter covering task (paper Section V).

Baxter holds one corner of a large plastic bag still with its right gripper (not modelled: it
never moves, so it carries no DoF) and sweeps the other corner with its left gripper over an
object, in tandem with a partner who stands across the object and moves both hands. The
environment parameter e is the object's height above the floor (m): a 0.75 m stool, a 0.80 m
chair and a 0.90 m cabinet in training, the cabinet raised to 1.00 m as a novel object.

Geometry (Baxter's ``base`` frame: x forward, y to the robot's left, z up; the floor is at
z = -``BASE_HEIGHT`` = -0.93 m). Heights below are above the floor.

* The object is a box centred at (0.75, 0.28) with a footprint of 0.40 m (x) by 0.40 m (y),
  i.e. y in [0.08, 0.48]. The sweep runs along +y, from the robot's right to its left.
* The left gripper moves on the line x ~= 0.68 (over the object), from y ~= near edge - 0.24
  at about 0.72 m (below every top) to y ~= far edge + 0.13. Its height is a function of y:
  it rises to top + clearance (8-15 cm) before it reaches the near edge, holds over the whole
  footprint (plus 3 cm each side) and comes down past the far edge to 5-10 cm below the top,
  so the bag drapes over the far side. Its orientation points down, tilted 45 degrees
  forward (this keeps the low, far waypoints inside the arm's workspace), and yaws smoothly
  from -30 to +30 degrees along the sweep (this sign keeps the wrist away from its
  singularity over the tall objects).
* The partner stands across the object and holds the far edge of the bag with both hands at
  x ~= 1.1, 0.25-0.35 m apart along y. The hands start at inconsistent positions, settle at
  a low pre-sweep pose (~0.70 m, independent of the object) during the first 24-30% of the
  movement, then rise over the top (clearance 10-20 cm) and come down on the far side, in
  tandem with the gripper (the partner leads or trails by up to 3% of the movement).

Timing: a demonstration lasts 4-6 s at 30 Hz (120-180 raw frames) with a smooth monotone time
warp; the gripper follows the partner's progress, timed by arc length along its path with a
smooth speed plateau, so the joint speeds stay below their limits. The first 50 frames
(1.5 s) hold the settling phase and at most the start of the rise: they say little about the
height, as in the paper. Kinect-like i.i.d. tracking noise (``noise_std``, default 1.5 cm) is
added to the hands only; ``BaxterData.clean_human`` keeps them without it.

The joint trajectories come from inverse kinematics of the gripper path (`solve_path_ik`),
solved frame by frame for all demonstrations in one batch, each frame warm-started from the
previous one (the start configuration is refined once from a fixed elbow-up posture and
cached). Every waypoint must converge and every trajectory must stay within the joint
position and velocity limits, or generation fails with a RuntimeError. As in the paper the
demonstrations are then time-scaled to a common length ``length``; the raw sequences and
lengths are kept (the run-time observation is the first 50 raw frames of the partner).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import pytorch_kinematics as pk
import torch

from .._threads import one_thread
from ..dmp import resample
from ..kinematics import BASE_HEIGHT, JOINT_LOWER, JOINT_UPPER, BaxterLeftArm
from .recordings import HUMAN_NAMES, ROBOT_NAMES, Recording

__all__ = [
    "FRAME_RATE",
    "NOVEL_OBJECTS",
    "OBJECT_CENTER",
    "OBJECT_SIZE",
    "POSE_NAMES",
    "ROBOT_SPACES",
    "TRAIN_OBJECTS",
    "BaxterData",
    "ObjectGeometry",
    "baxter_experiment_data",
    "gripper_pose_features",
    "make_baxter_data",
    "pose_features_to_rotation",
    "reference_rotation",
    "solve_path_ik",
    "to_experiment_data",
]

TRAIN_OBJECTS: dict[str, float] = {"stool": 0.75, "chair": 0.80, "cabinet": 0.90}
NOVEL_OBJECTS: dict[str, float] = {"raised_cabinet": 1.00}
OBJECT_CENTER = (0.75, 0.28)  # (x, y) of the footprint's centre in the base frame, m
OBJECT_SIZE = (0.40, 0.40)  # footprint extent along x and along the sweep (y), m
FRAME_RATE = 30.0  # Kinect and logging rate, Hz
ROBOT_SPACES = ("joints", "pose")
# gripper position, then the imaginary quaternion part relative to reference_rotation()
POSE_NAMES = ("gripper_x", "gripper_y", "gripper_z", "gripper_qx", "gripper_qy", "gripper_qz")

# Workspace of the gripper path (base frame); see the module doc.
_PATH_X = 0.68
_START_HEIGHT = 0.72  # above the floor; below every object top
_PITCH = math.radians(45.0)  # forward tilt of the down-pointing gripper
# yaw about the base z axis, from _YAW at the start to -_YAW at the end of the sweep; this
# sign keeps the wrist (w1) away from its singularity at 0 over the tall objects
_YAW = math.radians(-30.0)
_START_OFFSET = 0.24  # the path starts this far before the near edge, m
_EDGE_MARGIN = 0.03  # the path is at its peak height from this far before/after the footprint
_PERSON_HAND_X = 1.10
# heights (above the floor) the gripper can reach on the path line with its orientation
_MIN_HEIGHT, _MAX_HEIGHT = 0.62, 1.20


@dataclass(frozen=True)
class ObjectGeometry:
    """A box-shaped object: ``height`` of its top above the floor and its footprint (base
    frame, m): ``x_range`` across the sweep and ``y_range`` along it (near edge, far edge)."""

    name: str
    height: float
    x_range: tuple[float, float]
    y_range: tuple[float, float]

    @property
    def top_z(self) -> float:
        """The top's z in the base frame, m."""
        return self.height - BASE_HEIGHT


def _geometry(name: str, height: float) -> ObjectGeometry:
    (cx, cy), (sx, sy) = OBJECT_CENTER, OBJECT_SIZE
    return ObjectGeometry(name, height, (cx - sx / 2, cx + sx / 2), (cy - sy / 2, cy + sy / 2))


@dataclass
class BaxterData:
    """Demonstrations of the covering task (see the module doc).

    Attributes:
        train, test, novel: [`Recording`][eaip_torch.data.recordings.Recording] s time-scaled to
            ``length`` frames: human (S, T, 6) hands, robot (S, T, 7) joint angles or (S, T, 6)
            gripper pose features (``robot_space``), env (S, 1) object height. ``test`` may be empty
            (None).
        raw_train, raw_test, raw_novel: the same demonstrations at their raw 30 Hz length,
            each (R_i, 6 + n_r): human DoFs then robot DoFs.
        lengths_train, lengths_test, lengths_novel: (S,) raw frame counts R_i.
        joints_train, joints_test, joints_novel: (S, T, 7) joint trajectories (time-scaled),
            whatever ``robot_space`` is (the pose-space evaluation scores against them).
        labels_*: the object of each demonstration.
        objects: every object's `ObjectGeometry`, by name.
        robot_space: "joints" or "pose".
        clean_human_*: (S, T, 6) the hands without tracking noise (time-scaled).
    """

    train: Recording
    raw_train: list[torch.Tensor]
    lengths_train: torch.Tensor
    joints_train: torch.Tensor
    labels_train: list[str]
    novel: Recording | None
    raw_novel: list[torch.Tensor]
    lengths_novel: torch.Tensor
    joints_novel: torch.Tensor
    labels_novel: list[str]
    test: Recording | None = None
    raw_test: list[torch.Tensor] = field(default_factory=list)
    lengths_test: torch.Tensor | None = None
    joints_test: torch.Tensor | None = None
    labels_test: list[str] = field(default_factory=list)
    objects: dict[str, ObjectGeometry] = field(default_factory=dict)
    robot_space: str = "joints"
    noise_std: float = 0.0
    clean_human: dict[str, torch.Tensor] = field(default_factory=dict)

    @property
    def length(self) -> int:
        return int(self.train.human.shape[1])

    @property
    def dt_raw(self) -> float:
        return 1.0 / FRAME_RATE


# --- the motion model ---------------------------------------------------------------------------
def _min_jerk(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u**3 * (10 - 15 * u + 6 * u**2)


def _plateau(u: np.ndarray, ramp: float = 0.3) -> np.ndarray:
    """A smooth 0 -> 1 progress over u in [0, 1]: its speed rises over the first ``ramp``,
    holds and falls over the last ``ramp`` (quintic ramps: zero speed and acceleration at
    both ends). Its peak speed is ~1.4x its mean, against 1.9x for a min-jerk profile, which
    keeps the fast demonstrations within the joint speed limits."""
    grid = np.linspace(0.0, 1.0, 1001)
    speed = _min_jerk(grid / ramp) * _min_jerk((1.0 - grid) / ramp)
    cum = np.concatenate([[0.0], np.cumsum((speed[1:] + speed[:-1]) / 2)])
    return np.interp(np.clip(u, 0.0, 1.0), grid, cum / cum[-1])


def _height_profile(y, y_start, y_rise, y_fall, y_end, z_start, z_peak, z_end):
    """Height as a function of the position y along the sweep: z_start before y_start, a
    min-jerk rise to z_peak reached at y_rise, z_peak up to y_fall, down to z_end at y_end."""
    up = _min_jerk((y - y_start) / (y_rise - y_start))
    down = _min_jerk((y - y_fall) / (y_end - y_fall))
    return z_start + (z_peak - z_start) * up + (z_end - z_peak) * down


def _sweep(progress, y_start, y_rise, y_fall, y_end, z_start, z_peak, z_end):
    """Positions (y, z) along the sweep at ``progress`` in [0, 1], the fraction of the
    path's arc length covered, so that the speed along the path does not peak where it rises
    or comes down (a profile timed by y alone would rush the rise)."""
    grid = np.linspace(y_start, y_end, 801)
    zg = _height_profile(grid, y_start, y_rise, y_fall, y_end, z_start, z_peak, z_end)
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(grid), np.diff(zg)))])
    y = np.interp(progress * arc[-1], arc, grid)
    return y, _height_profile(y, y_start, y_rise, y_fall, y_end, z_start, z_peak, z_end)


@dataclass
class _Demo:
    label: str
    height: float
    human: np.ndarray  # (R, 6) noise-free hands
    gripper: np.ndarray  # (R, 3) gripper positions
    quat: np.ndarray  # (R, 4) gripper orientations (w, x, y, z)


def _gripper_quaternion(yaw: np.ndarray) -> np.ndarray:
    """(R,) yaw angles -> (R, 4) orientations: pointing down, tilted forward by _PITCH, then
    yawed about the base z axis."""
    down = torch.tensor([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]], dtype=torch.float64)
    c, s = math.cos(-_PITCH), math.sin(-_PITCH)
    tilt = torch.tensor([[c, 0, s], [0, 1.0, 0], [-s, 0, c]], dtype=torch.float64)
    yaw = torch.as_tensor(yaw, dtype=torch.float64)
    cz, sz = yaw.cos(), yaw.sin()
    zero, one = torch.zeros_like(yaw), torch.ones_like(yaw)
    rz = torch.stack(
        [
            torch.stack([cz, -sz, zero], -1),
            torch.stack([sz, cz, zero], -1),
            torch.stack([zero, zero, one], -1),
        ],
        dim=-2,
    )
    quat = pk.matrix_to_quaternion(rz @ tilt @ down)
    quat = torch.where(quat[..., :1] < 0, -quat, quat)
    return quat.numpy()


def _nominal_start() -> list[float]:
    near = OBJECT_CENTER[1] - OBJECT_SIZE[1] / 2
    return [_PATH_X, near - _START_OFFSET, _START_HEIGHT - BASE_HEIGHT]


def _demo(label: str, geom: ObjectGeometry, rng: np.random.Generator, duration_range) -> _Demo:
    """One demonstration at its raw frame rate, noise-free."""
    n = int(
        rng.integers(
            round(duration_range[0] * FRAME_RATE), round(duration_range[1] * FRAME_RATE) + 1
        )
    )
    u = np.linspace(0.0, 1.0, n)
    warp = rng.uniform(-0.12, 0.12)
    s = u + warp * np.sin(np.pi * u) / np.pi  # monotone: ds/du = 1 + warp cos(pi u) > 0
    settle = rng.uniform(0.24, 0.30)  # fraction of the movement before the sweep starts
    progress = _plateau((s - settle) / (1.0 - settle))
    near, far = geom.y_range

    # the left gripper: path along y, height a function of y
    y0 = near - _START_OFFSET + rng.uniform(-0.02, 0.02)
    y1 = far + 0.13 + rng.uniform(-0.02, 0.02)
    z_start = _START_HEIGHT + rng.uniform(-0.02, 0.02)
    z_peak = geom.height + rng.uniform(0.08, 0.15)
    z_end = geom.height - rng.uniform(0.05, 0.10)
    y, z = _sweep(progress, y0, near - _EDGE_MARGIN, far + _EDGE_MARGIN, y1, z_start, z_peak, z_end)
    x = _PATH_X + rng.uniform(-0.015, 0.015) + 0.01 * np.sin(np.pi * progress)
    gripper = np.stack([x, y, z - BASE_HEIGHT], axis=-1)
    quat = _gripper_quaternion(_YAW * (1.0 - 2.0 * progress))

    # the partner: both hands hold the bag's far edge; centre path along y in tandem
    spread = rng.uniform(0.25, 0.35)
    hy0 = near - 0.12 + rng.uniform(-0.03, 0.03)
    hy1 = far + 0.12 + rng.uniform(-0.03, 0.03)
    lag = rng.uniform(-0.03, 0.03)  # the partner leads or trails the robot slightly
    hp = _plateau((s - settle - lag) / (1.0 - settle - lag))
    h_start = 0.70 + rng.uniform(-0.04, 0.04)
    h_peak = geom.height + rng.uniform(0.10, 0.20)
    h_end = geom.height - rng.uniform(0.05, 0.12)
    hy, hz = _sweep(hp, hy0, near - _EDGE_MARGIN, far + _EDGE_MARGIN, hy1, h_start, h_peak, h_end)
    hx = _PERSON_HAND_X + rng.uniform(-0.04, 0.04)
    # the person's left hand is on the -y side (they face the robot); inconsistent starts
    # settle onto the pre-sweep pose during the first `settle` of the movement
    hands = []
    for side in (-1.0, 1.0):
        pos = np.stack(
            [
                np.full(n, hx + rng.uniform(-0.02, 0.02)),
                hy + side * spread / 2,
                hz + rng.uniform(-0.02, 0.02) - BASE_HEIGHT,
            ],
            axis=-1,
        )
        offset = rng.uniform([-0.10, -0.10, -0.08], [0.10, 0.10, 0.08])
        fade = 1.0 - _min_jerk(s / settle)
        hands.append(pos + fade[:, None] * offset)
    return _Demo(label, geom.height, np.concatenate(hands, axis=-1), gripper, quat)


# --- inverse kinematics ---------------------------------------------------------------------------
# An elbow-up posture near the path start, picked among random-restart IK solutions as one
# from which warm-started IK tracks the paths over every object height from 0.72 to 1.05 m
# (most other solutions run the wrist w1 or the shoulder s1 into a limit on the way up). The
# tracker also pulls towards it in the arm's null space, so every demonstration keeps one
# posture family.
_SEED_POSTURE = (-1.10, 0.26, -0.72, 0.94, -0.95, -0.89, -2.11)
_POSITION_TOL = 1e-4  # m, as BaxterLeftArm.inverse_kinematics
_ORIENTATION_TOL = 1e-3  # rad
_DAMPING = 1e-2  # damped least squares, lambda (m or rad)
_POSTURE_GAIN = 0.05  # fraction of the distance to _SEED_POSTURE moved per step, null space


@functools.cache
def _start_configuration() -> tuple[float, ...]:
    """Joint angles of the nominal path start, refined once from ``_SEED_POSTURE`` (the warm
    start of every demonstration's first waypoint)."""
    arm = BaxterLeftArm()
    pos = torch.tensor([_nominal_start()], dtype=torch.float64)
    quat = torch.as_tensor(_gripper_quaternion(np.array([_YAW])))
    seed = torch.tensor([_SEED_POSTURE], dtype=torch.float64)
    res = arm.inverse_kinematics(pos, quat, q0=seed, max_iterations=300)
    if not bool(res.converged.all()):
        raise RuntimeError("no IK solution for the nominal start of the Baxter gripper path")
    return tuple(res.q[0].tolist())


def _rotation_error(target: torch.Tensor, current: torch.Tensor) -> torch.Tensor:
    """(..., 3) rotation vector taking ``current`` to ``target`` (both (..., 3, 3)), in the
    base frame, the frame of the Jacobian's angular rows."""
    return pk.matrix_to_axis_angle(target @ current.transpose(-1, -2))


def _track(arm: BaxterLeftArm, pos, rot, q, max_iterations: int = 30):
    """One IK waypoint for a batch: damped least squares from the warm start ``q`` (S, 7)
    towards positions (S, 3) and orientations (S, 3, 3), with a null-space pull towards
    ``_SEED_POSTURE``. Returns (q, converged, position error, orientation error)."""
    lower, upper = JOINT_LOWER.to(q), JOINT_UPPER.to(q)
    posture = torch.tensor(_SEED_POSTURE, dtype=q.dtype)
    eye6 = torch.eye(6, dtype=q.dtype)
    eye7 = torch.eye(7, dtype=q.dtype)
    for _ in range(max_iterations):
        pose = arm.forward_kinematics(q)
        e_pos = pos - pose.position
        e_rot = _rotation_error(rot, pose.rotation)
        p_err, r_err = e_pos.norm(dim=-1), e_rot.norm(dim=-1)
        ok = (p_err < _POSITION_TOL) & (r_err < _ORIENTATION_TOL)
        if bool(ok.all()):
            break
        jac = arm.jacobian(q)  # (S, 6, 7)
        jt = jac.transpose(-1, -2)
        pinv = jt @ torch.linalg.inv(jac @ jt + _DAMPING**2 * eye6)  # (S, 7, 6)
        err = torch.cat([e_pos, e_rot], dim=-1).unsqueeze(-1)
        null = eye7 - pinv @ jac
        dq = (pinv @ err).squeeze(-1) + (null @ (_POSTURE_GAIN * (posture - q)).unsqueeze(-1))[
            ..., 0
        ]
        # a converged waypoint stays put, so the posture pull never drifts it off the path
        q = torch.where(ok.unsqueeze(-1), q, torch.clamp(q + dq, lower, upper))
    return q, ok, p_err, r_err


def solve_path_ik(
    positions, quaternions, q0=None, *, progress_bar: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """Joint trajectories that follow gripper paths, waypoint by waypoint.

    Frame k of every path is one batch, warm-started from frame k-1 (the first from ``q0``,
    by default the cached start configuration of the covering path). A waypoint must reach
    the tolerances of ``BaxterLeftArm.inverse_kinematics`` (1e-4 m, 1e-3 rad); one that the
    tracker misses is retried with that solver.

    Args:
        positions: (S, R, 3) gripper positions in the base frame, m.
        quaternions: (S, R, 4) orientations (w, x, y, z).
        q0: optional (S, 7) or (7,) joint angles of the first waypoint's warm start.

    Returns:
        (q (S, R, 7), converged (S, R)); a waypoint that did not converge keeps the best
        joint angles found, within the joint limits.
    """
    from tqdm import tqdm

    pos = torch.as_tensor(positions, dtype=torch.float64)
    quat = torch.as_tensor(quaternions, dtype=torch.float64)
    if pos.dim() != 3 or pos.shape[-1] != 3 or quat.shape != (*pos.shape[:2], 4):
        raise ValueError(
            "positions must be (S, R, 3) and quaternions (S, R, 4), got "
            f"{tuple(pos.shape)} and {tuple(quat.shape)}"
        )
    quat = quat / quat.norm(dim=-1, keepdim=True)
    n, r_max = pos.shape[:2]
    arm = BaxterLeftArm()
    rot = pk.quaternion_to_matrix(quat)
    if q0 is None:
        q0 = _start_configuration()
    q = torch.as_tensor(q0, dtype=torch.float64).expand(n, 7)
    out = torch.empty(n, r_max, 7, dtype=torch.float64)
    converged = torch.empty(n, r_max, dtype=torch.bool)
    frames = tqdm(range(r_max), desc="Baxter IK", leave=False, disable=not progress_bar)
    with one_thread():
        for k in frames:
            q, ok, _, _ = _track(arm, pos[:, k], rot[:, k], q, 100 if k == 0 else 30)
            if not bool(ok.all()):
                res = arm.inverse_kinematics(pos[:, k], quat[:, k], q0=q, max_iterations=200)
                better = ~ok & (res.converged | (k == 0))
                q = torch.where(better.unsqueeze(-1), res.q, q)
                ok = ok | res.converged
            out[:, k], converged[:, k] = q, ok
    return out, converged


def _solve_joints(demos: list[_Demo], progress_bar: bool) -> list[np.ndarray]:
    """Joint trajectories (R_i, 7) of every demonstration's gripper path; a demonstration
    that has ended repeats its last waypoint while the longer ones finish. Raises a
    RuntimeError if any waypoint does not converge."""
    r_max = max(len(d.gripper) for d in demos)
    idx = [np.minimum(np.arange(r_max), len(d.gripper) - 1) for d in demos]
    pos = np.stack([d.gripper[i] for d, i in zip(demos, idx)])
    quat = np.stack([d.quat[i] for d, i in zip(demos, idx)])
    q, ok = solve_path_ik(pos, quat, progress_bar=progress_bar)
    if not bool(ok.all()):
        s, k = (int(v) for v in torch.nonzero(~ok)[0])
        raise RuntimeError(
            f"IK did not converge at raw frame {k} of a demonstration over {demos[s].label}: "
            "the gripper path leaves the workspace"
        )
    return [q[i, : len(d.gripper)].numpy() for i, d in enumerate(demos)]


def reference_rotation() -> torch.Tensor:
    """(3, 3) the nominal gripper orientation (pointing down, tilted forward, no yaw): the
    frame the pose features' quaternions are expressed in."""
    return pk.quaternion_to_matrix(torch.as_tensor(_gripper_quaternion(np.array([0.0]))[0]))


def gripper_pose_features(position: torch.Tensor, rotation: torch.Tensor) -> torch.Tensor:
    """(..., 3) positions and (..., 3, 3) rotations -> (..., 6) pose features: the position,
    then the imaginary part (x, y, z) of the orientation's unit quaternion.

    The paper learned "the imaginary axes of gripper orientation Quaternions" (Section V);
    that needs the real part w to keep one sign. A down-pointing gripper has w ~ 0 in the base
    frame, where q and -q swap and the imaginary part jumps, so the quaternion here is that of
    the orientation relative to `reference_rotation`, R = R_ref R_rel, with w >= 0:
    the sweep's orientations lie within ~40 degrees of it, far from the flip."""
    rel = reference_rotation().to(rotation).transpose(-1, -2) @ rotation
    quat = pk.matrix_to_quaternion(rel)
    quat = torch.where(quat[..., :1] < 0, -quat, quat)
    return torch.cat([position, quat[..., 1:]], dim=-1)


def pose_features_to_rotation(features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Inverse of `gripper_pose_features`: (..., 6) -> positions (..., 3) and rotations
    (..., 3, 3). A predicted imaginary part need not have norm <= 1; it is projected back
    onto the unit quaternions with w >= 0."""
    vec = features[..., 3:]
    w = (1.0 - vec.square().sum(-1, keepdim=True)).clamp_min(0.0).sqrt()
    quat = torch.cat([w, vec], dim=-1)
    quat = quat / quat.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    rot = reference_rotation().to(features) @ pk.quaternion_to_matrix(quat)
    return features[..., :3], rot


# --- the data set ---------------------------------------------------------------------------------
def _check_objects(objects, name: str, allow_empty: bool) -> dict[str, float]:
    if not isinstance(objects, Mapping):
        raise ValueError(f"{name} must map object names to heights in m, got {objects!r}")
    out = {}
    for k, v in objects.items():
        try:
            h = float(v)
        except (TypeError, ValueError):
            raise ValueError(f"{name}[{k!r}] must be a height in m, got {v!r}") from None
        if not (_MIN_HEIGHT + 0.10 <= h <= _MAX_HEIGHT - 0.15):
            raise ValueError(
                f"{name}[{k!r}] = {v!r} m is outside the heights the arm can cover on this "
                f"geometry, [{_MIN_HEIGHT + 0.10:.2f}, {_MAX_HEIGHT - 0.15:.2f}] m"
            )
        out[str(k)] = h
    if not out and not allow_empty:
        raise ValueError(f"{name} must hold at least one object, got {objects!r}")
    return out


def _check_count(value, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
    return int(value)


def make_baxter_data(
    n_per_object: int = 5,
    objects: Mapping[str, float] | None = None,
    novel: Mapping[str, float] | None = None,
    length: int = 200,
    noise_std: float = 0.015,
    seed: int = 0,
    *,
    n_novel_per_object: int = 5,
    n_test_per_object: int = 0,
    duration: tuple[float, float] = (4.0, 6.0),
    robot_space: str = "joints",
    progress: bool = True,
) -> BaxterData:
    """Generate the covering task's demonstrations deterministically from ``seed``.

    Args:
        n_per_object: training demonstrations per object (the paper: 5).
        objects: training objects, name -> height above the floor (m).
        novel: objects never trained on (default: the cabinet raised to 1.00 m).
        length: common length T the demonstrations are time-scaled to.
        noise_std: std of the partner's i.i.d. tracking noise per coordinate, m.
        seed: random seed; the same seed gives the same data.
        n_novel_per_object: demonstrations per novel object.
        n_test_per_object: extra held-out demonstrations per training object ("a new
            interaction partner"); 0 for none.
        duration: (min, max) raw duration of a demonstration, s (at 30 Hz).
        robot_space: "joints" (7 joint angles, rad) or "pose" (gripper position, m, and the
            imaginary quaternion part: 6 DoFs, as the paper learned).
        progress: show a tqdm bar for the IK.
    """
    n_per_object = _check_count(n_per_object, "n_per_object", 1)
    n_novel_per_object = _check_count(n_novel_per_object, "n_novel_per_object", 0)
    n_test_per_object = _check_count(n_test_per_object, "n_test_per_object", 0)
    objects = _check_objects(TRAIN_OBJECTS if objects is None else objects, "objects", False)
    novel = _check_objects(NOVEL_OBJECTS if novel is None else novel, "novel", True)
    if len(objects) * n_per_object < 2:
        raise ValueError(
            f"n_per_object={n_per_object} over {len(objects)} object(s) gives fewer than 2 "
            "training demonstrations"
        )
    if isinstance(length, bool) or not isinstance(length, int) or length < 10:
        raise ValueError(f"length must be an int >= 10, got {length!r}")
    if not (isinstance(noise_std, int | float) and math.isfinite(noise_std) and noise_std >= 0):
        raise ValueError(f"noise_std must be a finite number >= 0 (m), got {noise_std!r}")
    try:
        d_lo, d_hi = (float(v) for v in duration)
    except (TypeError, ValueError):
        raise ValueError(f"duration must be (min, max) seconds, got {duration!r}") from None
    if not (2.0 <= d_lo <= d_hi <= 20.0):
        raise ValueError(f"duration must satisfy 2 <= min <= max <= 20 s, got {duration!r}")
    if robot_space not in ROBOT_SPACES:
        raise ValueError(f"robot_space must be one of {ROBOT_SPACES}, got {robot_space!r}")
    if set(objects) & set(novel):
        raise ValueError(f"novel objects {sorted(novel)} repeat training objects {sorted(objects)}")

    geoms = {k: _geometry(k, h) for k, h in {**objects, **novel}.items()}
    rng = np.random.default_rng(seed)
    plan = (
        [("train", k) for k in objects for _ in range(n_per_object)]
        + [("test", k) for k in objects for _ in range(n_test_per_object)]
        + [("novel", k) for k in novel for _ in range(n_novel_per_object)]
    )
    demos = [_demo(k, geoms[k], rng, (d_lo, d_hi)) for _, k in plan]
    noise_rng = np.random.default_rng([seed, 1])
    noisy = [
        d.human + (noise_rng.normal(0.0, noise_std, d.human.shape) if noise_std > 0 else 0.0)
        for d in demos
    ]
    joints = _solve_joints(demos, progress)
    arm = BaxterLeftArm()
    dt = 1.0 / FRAME_RATE
    for d, q in zip(demos, joints):
        report = arm.check_limits(torch.as_tensor(q), dt)
        if not bool(report.ok):
            raise RuntimeError(
                f"a demonstration over {d.label} violates the joint limits (position excess "
                f"{float(report.max_position_excess):.3g} rad, velocity ratio "
                f"{float(report.max_velocity_ratio):.3g})"
            )

    def robot_dofs(d: _Demo, q: np.ndarray) -> np.ndarray:
        if robot_space == "joints":
            return q
        pose = arm.forward_kinematics(torch.as_tensor(q))
        return gripper_pose_features(pose.position, pose.rotation).numpy()

    parts: dict[str, dict] = {}
    for split in ("train", "test", "novel"):
        ids = [i for i, (p, _) in enumerate(plan) if p == split]
        raw = [
            torch.as_tensor(np.concatenate([noisy[i], robot_dofs(demos[i], joints[i])], -1))
            for i in ids
        ]
        lengths = torch.tensor([len(demos[i].gripper) for i in ids], dtype=torch.float64)
        scaled = [resample(r, length) for r in raw]
        parts[split] = {
            "raw": raw,
            "lengths": lengths,
            "labels": [plan[i][1] for i in ids],
            "joints": _stack(
                [resample(torch.as_tensor(joints[i]), length) for i in ids], 7, length
            ),
            "clean": _stack(
                [resample(torch.as_tensor(demos[i].human), length) for i in ids], 6, length
            ),
            "recording": None
            if not ids
            else Recording(
                human=torch.stack([s[:, :6] for s in scaled]),
                robot=torch.stack([s[:, 6:] for s in scaled]),
                env=torch.tensor([[demos[i].height] for i in ids], dtype=torch.float64),
                dt=float(lengths.mean() - 1) * dt / (length - 1),
                human_names=list(HUMAN_NAMES),
                robot_names=list(ROBOT_NAMES if robot_space == "joints" else POSE_NAMES),
                env_names=["object_height"],
                durations=(lengths - 1) * dt,
            ),
        }
    tr, te, nv = parts["train"], parts["test"], parts["novel"]
    return BaxterData(
        train=tr["recording"],
        raw_train=tr["raw"],
        lengths_train=tr["lengths"],
        joints_train=tr["joints"],
        labels_train=tr["labels"],
        novel=nv["recording"],
        raw_novel=nv["raw"],
        lengths_novel=nv["lengths"],
        joints_novel=nv["joints"],
        labels_novel=nv["labels"],
        test=te["recording"],
        raw_test=te["raw"],
        lengths_test=te["lengths"],
        joints_test=te["joints"],
        labels_test=te["labels"],
        objects=geoms,
        robot_space=robot_space,
        noise_std=float(noise_std),
        clean_human={k: parts[k]["clean"] for k in parts},
    )


def _stack(items: list[torch.Tensor], n: int, length: int) -> torch.Tensor:
    if not items:
        return torch.empty(0, length, n, dtype=torch.float64)
    return torch.stack(items)


def to_experiment_data(data: BaxterData):
    """The lead harness's [`ExperimentData`][eaip_torch.experiment.ExperimentData] of a data set.

    DoFs: the 6 hand coordinates (observed), then the robot's 7 joint angles or 6 pose
    features. ``test`` holds the extra held-out demonstrations (``n_test_per_object``), or the
    training ones (in-sample) when there are none; ``extras["baxter"]`` is the
    `BaxterData` (the task's own evaluation, `eaip_torch.baxter.task`, needs its
    geometry and joint trajectories), ``extras["clean_<split>"]`` the demonstrations
    without tracking noise, the truth to score against, and in joint space
    ``extras["pose_loss"]`` the differentiable FK loss
    [`robot_pose_loss`][eaip_torch.kinematics.baxter.robot_pose_loss]."""
    from ..experiment import ExperimentData, Split

    def split(rec, raw, lengths, labels):
        if rec is None:
            return None
        return Split(rec.demos(), rec.env, lengths, raw, list(labels))

    train = split(data.train, data.raw_train, data.lengths_train, data.labels_train)
    test = split(data.test, data.raw_test, data.lengths_test, data.labels_test)
    novel = split(data.novel, data.raw_novel, data.lengths_novel, data.labels_novel)
    extras = {"baxter": data, "noise_std": data.noise_std, "test_is_train": test is None}
    if data.robot_space == "joints":
        # the differentiable FK loss for learner.objective=pose: pose_loss(pred, true) of
        # trajectories (B, T, 13) in original units
        from ..kinematics import robot_pose_loss

        extras["pose_loss"] = robot_pose_loss
    for name, rec in (("test", data.test), ("novel", data.novel)):
        if rec is not None and data.noise_std > 0:
            extras[f"clean_{name}"] = torch.cat([data.clean_human[name], rec.robot], dim=-1)
    if test is None:
        test = train
        if data.noise_std > 0:
            extras["clean_test"] = torch.cat([data.clean_human["train"], data.train.robot], -1)
    names = data.train.human_names + data.train.robot_names
    novel_names = set(data.labels_novel)
    return ExperimentData(
        name="baxter",
        train=train,
        test=test,
        dof_names=names,
        observed_dofs=list(range(len(data.train.human_names))),
        objects={k: g.height for k, g in data.objects.items() if k not in novel_names},
        novel=novel,
        # the gripper height is a DoF only in pose space; in joint space it needs FK
        peak_dof=names.index("gripper_z") if data.robot_space == "pose" else None,
        extras=extras,
    )


def baxter_experiment_data(
    n_per_object: int = 5,
    objects: Mapping[str, float] | None = None,
    novel: Mapping[str, float] | None = None,
    length: int = 200,
    noise_std: float = 0.015,
    seed: int = 0,
    n_novel_per_object: int = 5,
    n_test_per_object: int = 1,
    duration: tuple[float, float] | list[float] = (4.0, 6.0),
    robot_space: str = "joints",
    progress: bool = True,
):
    """`make_baxter_data` as [`ExperimentData`][eaip_torch.experiment.ExperimentData] (the Hydra
    ``data=baxter`` target). Hydra passes DictConfig / ListConfig; they are read as plain
    mappings and sequences."""
    data = make_baxter_data(
        n_per_object,
        None if objects is None else {str(k): v for k, v in dict(objects).items()},
        None if novel is None else {str(k): v for k, v in dict(novel).items()},
        length,
        noise_std,
        seed,
        n_novel_per_object=n_novel_per_object,
        n_test_per_object=n_test_per_object,
        duration=tuple(duration),
        robot_space=robot_space,
        progress=progress,
    )
    return to_experiment_data(data)
