"""The Baxter covering task (paper Section V): evaluation, the FK pose loss and figures.

The protocol: the robot sees the first ``n_observed`` = 50 raw frames (1.5 s at 30 Hz) of the
partner's hands and predicts its own full left-arm trajectory. Leave-one-out over the training
demonstrations (fit on the other S - 1, predict the held-out one), plus every novel-object
demonstration predicted by a model fitted on all S; an IP and an EaIP side by side.

Predicted robot DoFs become gripper poses: joint angles by forward kinematics
(pytorch-kinematics, float64), pose features (position + imaginary quaternion part) directly.
Metrics per prediction, against the held-out demonstration:

* ``position_rmse`` (m) and ``orientation_error`` (rad, mean geodesic angle), time-aligned;
* ``peak_height``: the predicted gripper's highest point above the floor, beside the object's
  height and the demonstration's own peak;
* covering success, `covering_success`;
* joint limits: position excess and speed ratio of the joint trajectory, executed over the
  duration implied by the estimated phase (``t*``). Pose-space predictions are first solved
  for joint angles by IK (an unreachable waypoint fails the limits check). Violations are
  flagged in the rows and warned about; ``clamp=True`` clamps positions into the limits (with
  a warning) before the remaining metrics are computed.
* a gripper via-point (``gripper_via``, `GripperVia`): each joint-space prediction is
  also conditioned so that the gripper passes a point (by default 5 cm further along the sweep
  than where it ends), by
  [`gripper_via_points`][eaip_torch.kinematics.taskspace.gripper_via_points]; the ``via_*`` columns
  give the remaining distance, whether it converged and whether the conditioned motion still covers
  the object.

Importing this module loads neither Hydra nor Lightning; matplotlib is imported by the figure
functions only.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..data.baxter import (
    FRAME_RATE,
    BaxterData,
    ObjectGeometry,
    pose_features_to_rotation,
    solve_path_ik,
)
from ..kinematics import BASE_HEIGHT, BaxterLeftArm, gripper_via_points, robot_pose_loss
from ..kinematics.baxter import N_HUMAN, _rotation_angle
from ..primitives import EnvironmentAdaptiveIP, InteractionPrimitive

__all__ = [
    "CoveringResult",
    "GripperVia",
    "PredictionRecord",
    "TaskResults",
    "covering_success",
    "evaluate_task",
    "fig6_training_data",
    "fig7_predictions",
    "fig_gripper_via",
    "gripper_via_table",
    "paired_models",
    "peak_table",
    "robot_pose_loss",
    "robot_poses",
    "run_baxter_task",
]


_MODEL_NAMES = {"ip": "IP", "eaip": "EaIP"}


def _check_space(robot_space: str) -> str:
    if robot_space not in ("joints", "pose"):
        raise ValueError(f"robot_space must be 'joints' or 'pose', got {robot_space!r}")
    return robot_space


# --- poses -------------------------------------------------------------------------------------
def robot_poses(robot: torch.Tensor, robot_space: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Gripper positions (..., T, 3) (base frame, m) and rotations (..., T, 3, 3) of robot
    DoFs (..., T, 7) joint angles or (..., T, 6) pose features."""
    _check_space(robot_space)
    robot = torch.as_tensor(robot, dtype=torch.float64)
    if robot_space == "joints":
        if robot.shape[-1] != 7:
            raise ValueError(f"joint trajectories must be (..., T, 7), got {tuple(robot.shape)}")
        pose = BaxterLeftArm().forward_kinematics(robot)
        return pose.position, pose.rotation
    if robot.shape[-1] != 6:
        raise ValueError(f"pose trajectories must be (..., T, 6), got {tuple(robot.shape)}")
    return pose_features_to_rotation(robot)


# --- covering success --------------------------------------------------------------------------
@dataclass(frozen=True)
class CoveringResult:
    """`covering_success` of one gripper trajectory.

    Attributes:
        success: all three conditions hold.
        clears: the gripper stays ``min_clearance`` above the top over the whole footprint.
        ends_past: the final position is past the far edge.
        ends_low: the final height is at most ``end_tolerance`` above the top.
        min_clearance: lowest height above the top (m) while over the footprint (``inf``
            if the path never passes over it).
        peak_height: highest point above the floor, m.
        end_height: final height above the floor, m.
    """

    success: bool
    clears: bool
    ends_past: bool
    ends_low: bool
    min_clearance: float
    peak_height: float
    end_height: float


def covering_success(
    positions: torch.Tensor,
    geometry: ObjectGeometry,
    *,
    min_clearance: float = 0.02,
    end_tolerance: float = 0.02,
    samples: int = 201,
) -> CoveringResult:
    """Whether a gripper path (T, 3) (base frame, m) covers the object.

    Success means all of:

    1. *clears*: along the sweep (y) the path starts before the near edge, and at every point
       of the footprint [near, far] (sampled at ``samples`` points, the path's height
       linearly interpolated between frames, at every pass over that point) the gripper is at
       least ``min_clearance`` above the top;
    2. *ends past*: the final y lies beyond the far edge;
    3. *ends low*: the final height is at most ``end_tolerance`` above the top, low enough
       for the bag to drape over the far side.
    """
    if min_clearance < 0 or end_tolerance < 0 or not math.isfinite(min_clearance + end_tolerance):
        raise ValueError(
            f"min_clearance and end_tolerance must be finite and >= 0, got {min_clearance!r} "
            f"and {end_tolerance!r}"
        )
    p = torch.as_tensor(positions, dtype=torch.float64)
    if p.dim() != 2 or p.shape[-1] != 3 or p.shape[0] < 2:
        raise ValueError(f"positions must have shape (T, 3) with T >= 2, got {tuple(p.shape)}")
    y, z = p[:, 1], p[:, 2]
    near, far = geometry.y_range
    top = geometry.top_z
    # height of every segment that crosses each sampled footprint point
    grid = torch.linspace(near, far, samples, dtype=torch.float64)
    y0, y1, z0, z1 = y[:-1, None], y[1:, None], z[:-1, None], z[1:, None]
    lo, hi = torch.minimum(y0, y1), torch.maximum(y0, y1)
    inside = (grid >= lo) & (grid <= hi)
    frac = ((grid - y0) / (y1 - y0).where((y1 - y0).abs() > 1e-12, torch.ones_like(y0))).clamp(0, 1)
    zz = torch.where(inside, z0 + frac * (z1 - z0), torch.full_like(frac, math.inf))
    over_every_point = bool(inside.any(0).all())
    clearance = float(zz.min()) - top if over_every_point else -math.inf
    clears = bool(y[0] < near) and over_every_point and clearance >= min_clearance
    ends_past = bool(y[-1] > far)
    ends_low = bool(z[-1] <= top + end_tolerance)
    return CoveringResult(
        success=clears and ends_past and ends_low,
        clears=clears,
        ends_past=ends_past,
        ends_low=ends_low,
        min_clearance=clearance,
        peak_height=float(z.max()) + BASE_HEIGHT,
        end_height=float(z[-1]) + BASE_HEIGHT,
    )


# --- gripper via-points ------------------------------------------------------------------------
@dataclass(frozen=True)
class GripperVia:
    """A task-space via-point for every prediction of the protocol (config key
    ``task.gripper_via``): the left gripper is made to pass a point at ``step`` of the
    predicted joint trajectory by
    [`gripper_via_points`][eaip_torch.kinematics.taskspace.gripper_via_points].

    Attributes:
        step: step of the predicted trajectory (T steps; negative counts from the end, so -1
            is the goal).
        offset: (x, y, z) m in the base frame, added to the unconditioned prediction's own
            gripper position at ``step``: the default (0, 0.05, 0) is 5 cm further along the
            sweep (+y), i.e. further past the object's far edge at the end of the motion.
        position: an absolute target (x, y, z) in the base frame, m, for every prediction,
            instead of ``offset``; ``None`` to use ``offset``.
        noise_std: how tightly the target is held, m (see ``gripper_via_points``).
        tolerance: distance within which the target counts as hit, m.
        max_iterations: most linearise-and-condition rounds.
    """

    step: int = -1
    offset: tuple[float, float, float] = (0.0, 0.05, 0.0)
    position: tuple[float, float, float] | None = None
    noise_std: float = 1e-5
    tolerance: float = 0.01
    max_iterations: int = 20

    @classmethod
    def from_config(cls, cfg) -> GripperVia | None:
        """A ``GripperVia`` from a mapping (a Hydra node) of its fields; ``None`` stays None."""
        if cfg is None or isinstance(cfg, GripperVia):
            return cfg
        if not isinstance(cfg, Mapping):
            raise ValueError(
                f"gripper_via must be a mapping of {list(cls.__dataclass_fields__)} or null, "
                f"got {cfg!r}"
            )
        unknown = sorted(set(cfg) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(
                f"gripper_via has unknown keys {unknown}; expected some of "
                f"{list(cls.__dataclass_fields__)}"
            )
        fields = dict(cfg)
        for key in ("offset", "position"):
            value = fields.get(key)
            if value is None:
                continue
            try:
                vec = tuple(float(v) for v in value)
            except (TypeError, ValueError):
                vec = ()
            if len(vec) != 3 or not all(math.isfinite(v) for v in vec):
                raise ValueError(
                    f"gripper_via.{key} must be 3 finite numbers (x, y, z in m), got {value!r}"
                )
            fields[key] = vec
        step = fields.get("step", -1)
        if isinstance(step, bool) or not isinstance(step, int):
            raise ValueError(f"gripper_via.step must be an int, got {step!r}")
        return cls(**fields)

    def apply(self, prediction, geometry: ObjectGeometry, cover: dict, robot_space="joints"):
        """(target (3,), conditioned gripper path (T, 3), the ``via_*`` row entries) for one
        prediction of the task.

        Joint-space predictions go through
        [`gripper_via_points`][eaip_torch.kinematics.taskspace.gripper_via_points]. In pose space
        the gripper position is itself three DoFs (6-8), linear in theta, so the via-point is one
        exact conditioning (``Prediction.condition``, with the noise ``noise_std`` in every
        coordinate): 1 iteration, and no joint-limit excess (``via_limit_excess`` NaN: the joints
        come from IK only when scored)."""
        _check_space(robot_space)
        if robot_space == "joints":
            arm = BaxterLeftArm()
            before = arm.forward_kinematics(prediction.mean[self.step, N_HUMAN:]).position
        else:
            before = prediction.mean[self.step, N_HUMAN : N_HUMAN + 3]
        if self.position is not None:
            target = torch.tensor(self.position, dtype=torch.float64)
        else:
            target = before + torch.tensor(self.offset, dtype=torch.float64)
        if robot_space == "joints":
            res = gripper_via_points(
                prediction,
                self.step,
                target,
                joint_dofs=range(N_HUMAN, N_HUMAN + 7),
                noise_std=self.noise_std,
                tolerance=self.tolerance,
                max_iterations=self.max_iterations,
                arm=arm,
            )
            path = arm.forward_kinematics(res.prediction.mean[:, N_HUMAN:]).position
            error, settled = float(res.error[0]), bool(res.settled)
            iterations, excess = int(res.iterations), float(res.limit_excess)
        else:
            dofs = list(range(N_HUMAN, N_HUMAN + 3))
            spread = float(prediction.prior.scale[dofs].max())
            conditioned = prediction.condition(
                self.step, target, dofs=dofs, noise_var=(self.noise_std / spread) ** 2
            )
            path = conditioned.mean[:, N_HUMAN : N_HUMAN + 3]
            error, settled, iterations, excess = (
                float((path[self.step] - target).norm()),
                True,
                1,
                math.nan,
            )
        result = covering_success(path, geometry, **cover)
        row = {
            "via_error_before": float((before - target).norm()),
            "via_error": error,
            "via_converged": settled and error <= self.tolerance,
            "via_settled": settled,
            "via_iterations": iterations,
            "via_limit_excess": excess,
            "via_success": result.success,
            "via_min_clearance": result.min_clearance,
            "via_end_height": result.end_height,
        }
        return target, path, row


def gripper_via_table(results: TaskResults) -> str:
    """Per model and object: how the gripper via-point went (``via_*`` rows): the share of
    predictions that converged, the distance to the target without the via-point (cm), the
    mean and largest distance that remains with it (mm), the mean iterations, and covering
    success without and with the via-point."""
    rows = [r for r in results.rows if "via_error" in r]
    if not rows:
        return "no gripper via-point results"
    keys = sorted({(r["model"], r["object_height"], r["object"]) for r in rows})
    head = (
        f"{'model':<6}{'object':<17}{'n':>3}{'conv':>6}{'before cm':>10}{'hit mm':>8}"
        f"{'max mm':>8}{'iters':>6}{'succ':>6}{'succ via':>9}"
    )
    lines = [head, "-" * len(head)]
    for model, _, obj in sorted(keys, key=lambda k: (k[0] != "ip", k[1])):
        rs = [r for r in rows if r["model"] == model and r["object"] == obj]
        split = " *" if rs[0]["split"] == "novel" else ""
        n = len(rs)
        lines.append(
            f"{model:<6}{obj + split:<17}{n:>3}"
            f"{sum(r['via_converged'] for r in rs) / n:>6.0%}"
            f"{100 * sum(r['via_error_before'] for r in rs) / n:>10.2f}"
            f"{1000 * sum(r['via_error'] for r in rs) / n:>8.3f}"
            f"{1000 * max(r['via_error'] for r in rs):>8.3f}"
            f"{sum(r['via_iterations'] for r in rs) / n:>6.1f}"
            f"{sum(r['success'] for r in rs) / n:>6.0%}"
            f"{sum(r['via_success'] for r in rs) / n:>9.0%}"
        )
    lines.append(
        "conv: converged (settled, within tolerance); before/hit: distance from the target "
        "without/with the via-point; succ: covering success. * novel object."
    )
    return "\n".join(lines)


# --- evaluation --------------------------------------------------------------------------------
def paired_models(model: InteractionPrimitive) -> dict[str, InteractionPrimitive]:
    """An unfitted IP and EaIP sharing ``model``'s DMP, phase and observation settings."""
    cfg = model.config
    ip_cfg = {k: v for k, v in cfg.items() if not k.startswith("env_")}
    eaip = (
        type(model).from_config(cfg)
        if isinstance(model, EnvironmentAdaptiveIP)
        else EnvironmentAdaptiveIP(**ip_cfg)
    )
    return {"ip": InteractionPrimitive(**ip_cfg), "eaip": eaip}


@dataclass
class PredictionRecord:
    """One prediction of the protocol: the sample, the predicted and true robot DoFs (T, n_r)
    and gripper positions (T, 3), and its metrics row."""

    model: str
    split: str
    index: int
    label: str
    robot_pred: torch.Tensor
    robot_true: torch.Tensor
    gripper_pred: torch.Tensor
    gripper_true: torch.Tensor
    row: dict
    via_target: torch.Tensor | None = None
    gripper_via: torch.Tensor | None = None


@dataclass
class TaskResults:
    rows: list[dict]
    records: list[PredictionRecord] = field(default_factory=list)

    def summary(self) -> list[dict]:
        """Rows averaged per (model, object), then per (model, split)."""
        out = []
        keys = sorted({(r["model"], r["split"], r["object"]) for r in self.rows})
        for model, split, obj in keys + sorted(
            {(r["model"], r["split"], "all") for r in self.rows}
        ):
            rs = [
                r
                for r in self.rows
                if r["model"] == model and r["split"] == split and obj in ("all", r["object"])
            ]
            agg = {"model": model, "split": split, "object": obj, "n": len(rs)}
            for k, v in rs[0].items():
                if isinstance(v, bool):
                    agg[k] = sum(r[k] for r in rs) / len(rs)
                elif isinstance(v, float) and k not in ("index",):
                    agg[k] = sum(r[k] for r in rs) / len(rs)
            out.append(agg)
        return out


def _clone(model: InteractionPrimitive) -> InteractionPrimitive:
    return type(model).from_config(model.config)


def _execution_dt(t_star: torch.Tensor, n_observed: int, length: int) -> torch.Tensor:
    """Seconds per predicted frame when the prediction is executed at the partner's pace,
    as estimated by the phase: n_observed raw frames matched t* of T reference frames."""
    raw_total = (n_observed - 1) * (length - 1) / (t_star.to(torch.float64) - 1).clamp_min(1)
    return raw_total / FRAME_RATE / (length - 1)


def _bar(iterable, progress: bool, desc: str, total: int | None = None):
    """``iterable`` behind a tqdm bar like the data's "Baxter IK" one (cleared when done), or
    as it is without ``progress``."""
    if not progress:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, desc=desc, total=total, leave=False)


def _joint_trajectories(
    robot: torch.Tensor, robot_space: str, progress: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """Joint angles (B, T, 7) the robot would execute for predictions (B, T, n_r), and (B,)
    whether every waypoint is reachable: pose-space predictions are solved by IK, in one
    batch."""
    if robot_space == "joints":
        return robot, torch.ones(robot.shape[0], dtype=torch.bool)
    import pytorch_kinematics as pk

    pos, rot = robot_poses(robot, "pose")
    q, ok = solve_path_ik(pos, pk.matrix_to_quaternion(rot), progress_bar=progress)
    return q, ok.all(-1)


def _score(
    robot_pred,
    robot_true,
    q,
    reachable,
    env_height,
    geometry,
    robot_space,
    dt,
    clamp,
    min_clearance,
    end_tolerance,
    which: str = "",
) -> tuple[dict, torch.Tensor, torch.Tensor]:
    arm = BaxterLeftArm()
    report = arm.check_limits(q, float(dt))
    pos_bad = bool(report.position_violation.any())
    vel_bad = bool(report.velocity_violation.any())
    if pos_bad or vel_bad or not reachable:
        msg = (
            f"predicted trajectory over {geometry.name}{which} violates the arm's limits: "
            f"position excess {float(report.max_position_excess):.3g} rad, peak joint speed "
            f"{float(report.max_velocity_ratio):.3g} x its limit"
            + ("" if reachable else ", unreachable pose waypoints")
        )
        if clamp and pos_bad and robot_space == "joints":
            warnings.warn(msg + "; joint positions clamped into the limits", stacklevel=3)
            robot_pred = arm.clamp_to_limits(robot_pred)
        else:
            warnings.warn(msg, stacklevel=3)
    pos_p, rot_p = robot_poses(robot_pred, robot_space)
    pos_t, rot_t = robot_poses(robot_true, robot_space)
    cover = covering_success(
        pos_p, geometry, min_clearance=min_clearance, end_tolerance=end_tolerance
    )
    row = {
        "object_height": float(env_height),
        "position_rmse": float((pos_p - pos_t).square().sum(-1).mean().sqrt()),
        "orientation_error": float(_rotation_angle(rot_p, rot_t).mean()),
        "success": cover.success,
        "clears": cover.clears,
        "ends_past": cover.ends_past,
        "ends_low": cover.ends_low,
        "min_clearance": cover.min_clearance,
        "peak_height": cover.peak_height,
        "true_peak_height": float(pos_t[:, 2].max()) + BASE_HEIGHT,
        "end_height": cover.end_height,
        "position_limit_violation": pos_bad,
        "velocity_limit_violation": vel_bad,
        "reachable": reachable,
        "max_position_excess": float(report.max_position_excess),
        "max_velocity_ratio": float(report.max_velocity_ratio),
        "clamped": bool(clamp and pos_bad and robot_space == "joints"),
    }
    return row, pos_p, pos_t


def evaluate_task(
    model: InteractionPrimitive,
    data: BaxterData,
    *,
    n_observed: int = 50,
    models: Sequence[str] = ("ip", "eaip"),
    clamp: bool = False,
    min_clearance: float = 0.02,
    end_tolerance: float = 0.02,
    leave_one_out: bool = True,
    gripper_via: Mapping | None = None,
    progress: bool = False,
) -> TaskResults:
    """The Section V protocol (module doc) for an IP and an EaIP built like ``model``.

    Args:
        model: a model whose settings both models share (`paired_models`); it is not
            modified.
        data: the covering task's `BaxterData`.
        n_observed: raw partner frames observed before predicting (the paper: 50 = 1.5 s).
        models: which of "ip" and "eaip" to run.
        clamp: clamp predicted joint positions into the limits (with a warning).
        leave_one_out: also run the leave-one-out over the training demonstrations.
        gripper_via: a task-space via-point (`GripperVia`'s fields as a mapping, e.g.
            ``{"step": -1, "offset": [0, 0.05, 0]}``) every joint-space prediction is also
            conditioned on
            ([`gripper_via_points`][eaip_torch.kinematics.taskspace.gripper_via_points]); its hit
            error, convergence and the conditioned motion's covering success go into the rows as
            ``via_*``. ``None``: none. In pose space it is one exact conditioning of the position
            DoFs (`GripperVia.apply`).
        progress: show tqdm bars (the fits and predictions, the scoring; in pose space the
            IK) on stderr.
    """
    if isinstance(n_observed, bool) or not isinstance(n_observed, int) or n_observed < 3:
        raise ValueError(f"n_observed must be an int >= 3, got {n_observed!r}")
    shortest = int(data.lengths_train.min())
    if data.novel is not None:
        shortest = min(shortest, int(data.lengths_novel.min()))
    if n_observed > shortest:
        raise ValueError(
            f"n_observed={n_observed} exceeds the shortest demonstration ({shortest} frames)"
        )
    unknown = [m for m in models if m not in ("ip", "eaip")]
    if unknown or not models:
        raise ValueError(f"models must be a non-empty subset of ('ip', 'eaip'), got {models!r}")
    space = data.robot_space
    via = GripperVia.from_config(gripper_via)
    train = data.train
    demos = train.demos()
    s, t = demos.shape[:2]
    base = paired_models(model)

    pending = []  # (name, split, index, label, env, robot_pred, robot_true, t_star)
    predictions = []  # the Prediction behind each pending entry
    true_t = []  # the true t* of each pending entry

    def run(name, fitted, split, index, raw, label, env, robot_true):
        obs = raw[:n_observed, :N_HUMAN]
        env_t = torch.as_tensor([env], dtype=torch.float64)
        pred = fitted.predict(obs, env=env_t if fitted.uses_env else None)
        pending.append(
            (name, split, index, label, env, pred.mean[:, N_HUMAN:], robot_true, pred.t_star)
        )
        predictions.append(pred)
        # the true phase: n_observed of the demonstration's raw frames, time-scaled to T
        true_t.append(1.0 + (n_observed - 1) * (t - 1) / (raw.shape[0] - 1))

    # one fit per entry: (model, "loo", the held-out demonstration) or (model, "novel", None)
    fits = []
    for name in models:
        if leave_one_out:
            fits += [(name, "loo", i) for i in range(s)]
        if data.novel is not None:
            fits.append((name, "novel", None))
    for name, split, i in _bar(fits, progress, "Baxter task: fit and predict"):
        if split == "loo":
            keep = [j for j in range(s) if j != i]
            fitted = _clone(base[name]).fit(
                demos[keep], train.env[keep], lengths=data.lengths_train[keep]
            )
            env_i = float(train.env[i, 0])
            run(
                name,
                fitted,
                "loo",
                i,
                data.raw_train[i],
                data.labels_train[i],
                env_i,
                train.robot[i],
            )
        else:
            fitted = _clone(base[name]).fit(demos, train.env, lengths=data.lengths_train)
            for j, raw in enumerate(data.raw_novel):
                env_j = float(data.novel.env[j, 0])
                run(name, fitted, "novel", j, raw, data.labels_novel[j], env_j, data.novel.robot[j])

    joints, reachable = _joint_trajectories(torch.stack([p[5] for p in pending]), space, progress)
    rows, records = [], []
    scoring = _bar(enumerate(pending), progress, "Baxter task: score", total=len(pending))
    for k, (name, split, index, label, env, robot_pred, robot_true, t_star) in scoring:
        row, pos_p, pos_t = _score(
            robot_pred,
            robot_true,
            joints[k],
            bool(reachable[k]),
            env,
            data.objects[label],
            space,
            _execution_dt(t_star, n_observed, t),
            clamp,
            min_clearance,
            end_tolerance,
            f" ({_MODEL_NAMES[name]}, "
            + (f"leave-one-out demonstration {index}" if split == "loo" else f"novel {index}")
            + ")",
        )
        row = {"model": name, "split": split, "index": index, "object": label, **row}
        row["t_star"] = float(t_star)
        row["t_star_true"] = true_t[k]
        row["phase_error"] = abs(float(t_star) - true_t[k])  # reference frames of T
        record = PredictionRecord(
            name, split, index, label, robot_pred, robot_true, pos_p, pos_t, row
        )
        if via is not None:
            geom = data.objects[label]
            cover = dict(min_clearance=min_clearance, end_tolerance=end_tolerance)
            record.via_target, record.gripper_via, via_row = via.apply(
                predictions[k], geom, cover, space
            )
            row.update(via_row)
        rows.append(row)
        records.append(record)
    return TaskResults(rows, records)


def peak_table(results: TaskResults) -> str:
    """The headline table: per object, its height, the demonstrations' mean peak and each
    model's mean predicted peak (m above the floor), covering success, position RMSE."""
    summary = [r for r in results.summary() if r["object"] != "all"]
    objects = sorted({(r["object_height"], r["object"]) for r in summary})
    names = sorted({r["model"] for r in summary}, key=lambda m: m != "ip")
    head = f"{'object':<16}{'height':>7}{'demo peak':>10}"
    for m in names:
        head += f"{m + ' peak':>11}{m + ' succ':>10}{m + ' rmse':>10}"
    lines = [head, "-" * len(head)]
    for h, obj in objects:
        rs = {r["model"]: r for r in summary if r["object"] == obj}
        first = next(iter(rs.values()))
        split = "" if first["split"] == "loo" else " *"
        line = f"{obj + split:<16}{h:>7.2f}{first['true_peak_height']:>10.3f}"
        for m in names:
            r = rs.get(m)
            line += (
                f"{r['peak_height']:>11.3f}{r['success']:>10.0%}{r['position_rmse']:>10.3f}"
                if r
                else " " * 31
            )
        lines.append(line)
    lines.append(
        "* novel object (never trained on); others: leave-one-out. Heights in m above "
        "the floor, RMSE in m."
    )
    errs = {}
    for r in results.rows:
        if "phase_error" in r:
            errs.setdefault(r["model"], []).append(r["phase_error"])
    if errs:
        parts = [
            f"{m} {sum(v) / len(v):.1f} (max {max(v):.1f})"
            for m, v in sorted(errs.items(), key=lambda kv: kv[0] != "ip")
        ]
        lines.append(f"Phase error, |t* - true t*| in frames of T = {_length_of(results)}: ")
        lines[-1] += ", ".join(parts) + "."
    return "\n".join(lines)


def _length_of(results: TaskResults) -> int:
    """T, the predicted trajectories' length."""
    return int(results.records[0].robot_pred.shape[0]) if results.records else 0


# --- figures -----------------------------------------------------------------------------------
def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _draw_box(ax, geom: ObjectGeometry, color, alpha=0.15):
    """The object as a box, heights above the floor (as every 3-D plot here)."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    (x0, x1), (y0, y1) = geom.x_range, geom.y_range
    zb, zt = 0.0, geom.height
    v = [
        [(x0, y0, zt), (x1, y0, zt), (x1, y1, zt), (x0, y1, zt)],
        [(x0, y0, zb), (x1, y0, zb), (x1, y0, zt), (x0, y0, zt)],
        [(x0, y1, zb), (x1, y1, zb), (x1, y1, zt), (x0, y1, zt)],
        [(x0, y0, zb), (x0, y1, zb), (x0, y1, zt), (x0, y0, zt)],
        [(x1, y0, zb), (x1, y1, zb), (x1, y1, zt), (x1, y0, zt)],
    ]
    ax.add_collection3d(Poly3DCollection(v, facecolor=color, edgecolor=color, alpha=alpha))


def _floor(z: torch.Tensor) -> torch.Tensor:
    return z + BASE_HEIGHT


def _axes_3d(ax, z_max: float, elev: float, azim: float) -> None:
    """Labels (m, base frame; height above the floor) and at most 5 ticks a side in a small
    font, so that the tick labels of the foreshortened x and y axes do not run together."""
    from matplotlib.ticker import MaxNLocator

    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_locator(MaxNLocator(nbins=5))
    ax.tick_params(labelsize=7, pad=1)
    ax.set_xlabel("x (m)", fontsize=8, labelpad=2)
    ax.set_ylabel("y (m)", fontsize=8, labelpad=2)
    ax.set_zlabel("height above the floor (m)", fontsize=8, labelpad=2)
    ax.set_zlim(0.0, z_max)
    ax.view_init(elev=elev, azim=azim)


def fig6_training_data(data: BaxterData, out_dir) -> Path:
    """Fig 6 style: the training demonstrations in 3-D, one panel per object: both hands and
    the left gripper (FK), in the base frame with z above the floor. Returns the PNG path."""
    plt = _pyplot()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    labels = list(dict.fromkeys(data.labels_train))
    pos, _ = robot_poses(data.train.robot, data.robot_space)
    fig = plt.figure(figsize=(5 * len(labels), 5))
    for k, label in enumerate(labels):
        ax = fig.add_subplot(1, len(labels), k + 1, projection="3d")
        geom = data.objects[label]
        _draw_box(ax, geom, "tab:gray")
        for i in [i for i, lab in enumerate(data.labels_train) if lab == label]:
            h = data.train.human[i]
            first = i == data.labels_train.index(label)
            for j, (c, name) in enumerate((("tab:blue", "left hand"), ("tab:green", "right hand"))):
                ax.plot(
                    h[:, 3 * j],
                    h[:, 3 * j + 1],
                    _floor(h[:, 3 * j + 2]),
                    color=c,
                    lw=0.8,
                    alpha=0.7,
                    label=name if first else None,
                )
            g = pos[i]
            ax.plot(
                g[:, 0],
                g[:, 1],
                _floor(g[:, 2]),
                color="tab:red",
                lw=1.5,
                label="left gripper" if first else None,
            )
        ax.set_title(f"{label} ({geom.height:.2f} m high)")
        _axes_3d(ax, 1.4, elev=20, azim=-130)
        if k == 0:
            ax.legend(loc="upper left", fontsize=8)
    fig.suptitle("Training demonstrations: partner's hands and Baxter's left gripper")
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    path = out / "fig6_training_data.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _representatives(results: TaskResults, model: str) -> list[PredictionRecord]:
    """One prediction per object: the first held-out demonstration of each."""
    seen, out = set(), []
    for r in results.records:
        if r.model == model and r.label not in seen:
            seen.add(r.label)
            out.append(r)
    return sorted(out, key=lambda r: r.row["object_height"])


def fig7_predictions(results: TaskResults, data: BaxterData, out_dir) -> Path:
    """Fig 7 style: the predicted left-gripper trajectory for each object (novel included),
    in 3-D and as height over normalised time with the object tops drawn; EaIP solid, IP
    dashed, the held-out demonstration dotted. Returns the PNG path."""
    plt = _pyplot()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    colors = plt.get_cmap("viridis")
    eaip = _representatives(results, "eaip")
    ip = {r.label: r for r in _representatives(results, "ip")}
    main = eaip or list(ip.values())
    fig = plt.figure(figsize=(13, 5.5))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)
    n = max(len(main) - 1, 1)
    for k, rec in enumerate(main):
        c = colors(0.85 * k / n)
        geom = data.objects[rec.label]
        _draw_box(ax3, geom, c, alpha=0.08)
        g, gt = rec.gripper_pred, rec.gripper_true
        tag = f"{rec.label} ({geom.height:.2f} m)" + (" novel" if rec.split == "novel" else "")
        ax3.plot(g[:, 0], g[:, 1], _floor(g[:, 2]), color=c, lw=2, label=tag)
        u = torch.linspace(0, 1, g.shape[0])
        ax2.plot(u, _floor(g[:, 2]), color=c, lw=2, label=f"{_MODEL_NAMES[rec.model]} {tag}")
        ax2.plot(u, _floor(gt[:, 2]), color=c, lw=1, ls=":")
        if rec.label in ip and rec is not ip[rec.label]:
            gi = ip[rec.label].gripper_pred
            ax2.plot(u, _floor(gi[:, 2]), color=c, lw=1.2, ls="--")
        # the top, over the part of the movement during which the gripper is above it
        over = (g[:, 1] >= geom.y_range[0]) & (g[:, 1] <= geom.y_range[1])
        if bool(over.any()):
            idx = torch.nonzero(over).flatten()
            ax2.hlines(geom.height, float(u[idx[0]]), float(u[idx[-1]]), color=c, lw=4, alpha=0.5)
        ax2.axhline(geom.height, color=c, lw=0.6, alpha=0.4)
    _axes_3d(ax3, 1.3, elev=15, azim=-120)
    ax3.legend(loc="upper left", fontsize=8)
    shown = _MODEL_NAMES[main[0].model]
    ax3.set_title(f"Predicted left-gripper paths ({shown})")
    ax2.set_xlabel("normalised time (0: start, 1: end of the movement)")
    ax2.set_ylabel("gripper height above the floor (m)")
    dashed = ", IP dashed" if eaip and ip else ""
    ax2.set_title(f"Height: {shown} solid{dashed}, demonstration dotted;\nthick bar: object top")
    ax2.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    path = out / "fig7_predictions.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def fig_gripper_via(results: TaskResults, data: BaxterData, out_dir, model: str = "eaip"):
    """The gripper via-point beside the unconditioned motion, one prediction per object
    (``model``'s, else the other model's): in 3-D, and from the side as height over the sweep
    coordinate y with each object's profile drawn. Dashed: the prediction; solid: conditioned
    on the via-point (star). Returns the PNG path, or None without via-point results."""
    recs = [r for r in _representatives(results, model) if r.gripper_via is not None]
    if not recs:
        other = "ip" if model == "eaip" else "eaip"
        recs = [r for r in _representatives(results, other) if r.gripper_via is not None]
    if not recs:
        return None
    plt = _pyplot()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    colors = plt.get_cmap("viridis")
    fig = plt.figure(figsize=(13, 5.5))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)
    n = max(len(recs) - 1, 1)
    for k, rec in enumerate(recs):
        c = colors(0.85 * k / n)
        geom = data.objects[rec.label]
        g, gv, tgt = rec.gripper_pred, rec.gripper_via, rec.via_target
        tag = f"{rec.label} ({geom.height:.2f} m)" + (" novel" if rec.split == "novel" else "")
        ok = "hit" if rec.row["via_converged"] else "NOT converged"
        err = 1000 * rec.row["via_error"]
        _draw_box(ax3, geom, c, alpha=0.08)
        ax3.plot(g[:, 0], g[:, 1], _floor(g[:, 2]), color=c, lw=1.2, ls="--")
        ax3.plot(gv[:, 0], gv[:, 1], _floor(gv[:, 2]), color=c, lw=2, label=tag)
        ax3.scatter([tgt[0]], [tgt[1]], [_floor(tgt[2])], color=c, marker="*", s=120)
        (y0, y1) = geom.y_range
        ax2.fill_between([y0, y1], [0, 0], [geom.height] * 2, color=c, alpha=0.12)
        ax2.plot(g[:, 1], _floor(g[:, 2]), color=c, lw=1.2, ls="--")
        ax2.plot(
            gv[:, 1],
            _floor(gv[:, 2]),
            color=c,
            lw=2,
            label=f"{_MODEL_NAMES[rec.model]} {tag}: {ok}, {err:.3f} mm off, "
            f"covering {'yes' if rec.row['via_success'] else 'NO'}",
        )
        ax2.scatter([tgt[1]], [_floor(tgt[2])], color=c, marker="*", s=140, zorder=5)
    _axes_3d(ax3, 1.3, elev=15, azim=-120)
    ax3.legend(loc="upper left", fontsize=8)
    ax3.set_title(
        f"{_MODEL_NAMES[recs[0].model]} left-gripper paths: predicted (dashed),\n"
        "with the via-point (solid, star)"
    )
    ax2.set_xlabel("y along the sweep (m)")
    ax2.set_ylabel("gripper height above the floor (m)")
    ax2.set_ylim(0.0, 1.3)
    ax2.set_title("Side view; shaded: object profile; star: gripper target")
    ax2.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    path = out / "fig_gripper_via.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# --- harness entry point -----------------------------------------------------------------------
def run_baxter_task(model: InteractionPrimitive, data, out_dir, **kwargs) -> TaskResults:
    """Evaluate (`evaluate_task`), print the peak table and write ``task_rows.csv``,
    ``task_summary.json``, ``peak_table.txt`` and the Fig 6/7 PNGs into ``out_dir``; with a
    ``gripper_via`` also print and write ``gripper_via.txt`` (`gripper_via_table`) and
    ``fig_gripper_via.png``.

    ``data`` is a `BaxterData` or an ``ExperimentData`` holding one in
    ``extras["baxter"]``; ``kwargs`` go to `evaluate_task` (``figures=False`` skips
    the PNGs; ``progress=False`` the progress bars, shown by default)."""
    import csv
    import io
    import json

    from ..atomic import write_atomic

    figures = kwargs.pop("figures", True)
    progress = kwargs.setdefault("progress", True)
    if not isinstance(data, BaxterData):
        extras = getattr(data, "extras", {})
        if "baxter" not in extras:
            raise ValueError("run_baxter_task needs BaxterData or ExperimentData of the task")
        data = extras["baxter"]
    out = Path(out_dir)
    results = evaluate_task(model, data, **kwargs)
    table = peak_table(results)
    print(table)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(results.rows[0]))
    writer.writeheader()
    writer.writerows(results.rows)
    write_atomic(out / "task_rows.csv", buf.getvalue())
    write_atomic(out / "task_summary.json", json.dumps(results.summary(), indent=2))
    write_atomic(out / "peak_table.txt", table + "\n")
    if any("via_error" in r for r in results.rows):
        via = gripper_via_table(results)
        print(via)
        write_atomic(out / "gripper_via.txt", via + "\n")
    if figures:
        drawn = (
            lambda: fig6_training_data(data, out),
            lambda: fig7_predictions(results, data, out),
            lambda: fig_gripper_via(results, data, out),
        )
        for draw in _bar(drawn, progress, "Baxter task: figures"):
            draw()
    return results
