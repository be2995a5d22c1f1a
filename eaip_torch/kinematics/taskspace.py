"""Task-space via-points: make Baxter's gripper pass given points at given steps of a
predicted joint trajectory.

A prediction's joint angles at a step are affine in its latent z (theta = mu + F z, and a DMP
rollout is linear in theta), but the gripper position is a nonlinear function of them, the
forward kinematics p = FK(q). So the target is a nonlinear observation of z,

    target = FK(q(z)) + eps,  q(z) = offset + R z,  eps ~ N(0, noise_std^2 I),

and, as the EaIP treats a nonlinear environment likelihood (eqs 17-19 with a linearised
p(e | theta)), it is conditioned on by iterated linearisation (the iterated EKF, i.e.
Gauss-Newton on the MAP objective): at the current linearisation point q_i,

    FK(q(z)) ~= FK(q_i) + J(q_i) (offset + R z - q_i),

an evidence term with rows J R and residual target - FK(q_i) + J (q_i - offset); the ORIGINAL
prediction (partner frames and e*) is conditioned on it again, and the new posterior mean at
the steps is the next linearisation point. The fixed point is the MAP estimate (the
gradient of the objective, prior plus target misfit, vanishes there). In each direction the
mean moves the fraction s^2 / (s^2 + noise_std^2) of the way to the target, s being the
prediction's own spread of the gripper position there: the default noise_std of 1e-5 m holds
a target practically exactly wherever the prediction leaves the gripper 0.1 mm or more of
spread.

A target the arm cannot reach (outside its workspace, or one that fights the partner's
evidence harder than the noise allows) is never silently accepted: the result says it did not
converge and gives the distance that remains
([`GripperViaResult`][eaip_torch.kinematics.taskspace.GripperViaResult]).
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from .._checks import InputRange, as_tensor, check_finite, check_int, check_positive
from ..conditioning import check_steps, condition_on, own_mean
from ..evidence import information
from ..primitives import Prediction
from .baxter import JOINT_LOWER, JOINT_UPPER, N_JOINTS, BaxterLeftArm, _default_arm

__all__ = ["GripperViaResult", "gripper_via_points"]

_LINE_SEARCH = 20  # step lengths tried per round: 1, 1/2, ..., 2^-19


@dataclass(frozen=True)
class GripperViaResult:
    """The outcome of [`gripper_via_points`][eaip_torch.kinematics.taskspace.gripper_via_points] for
    a prediction of batch shape (...)
    (empty for an unbatched one) and K targets.

    Attributes:
        prediction: the conditioned [`Prediction`][eaip_torch.primitives.Prediction] (the original
            one's partner frames and e*, plus the linearised targets at the last
            linearisation point).
        converged: (...,) the iteration settled and every target is within ``tolerance``.
        settled: (...,) the linearisation point stopped moving (its largest joint change in
            the last iteration was below ``step_tolerance``); settled but not converged means
            the target is out of reach.
        error: (..., K) distance from the gripper at the conditioned mean to each target, m.
        error_before: (..., K) the same distance for the original prediction, m.
        iterations: (...,) linearise-and-condition rounds until each item settled (at most
            ``max_iterations``; a settled item keeps its linearisation point while the rest of
            the batch goes on, so a batch gives each item's single result).
        limit_excess: (...,) how far the conditioned mean's joint trajectory goes beyond the
            joint position limits, rad (0 inside them).
    """

    prediction: Prediction
    converged: torch.Tensor
    settled: torch.Tensor
    error: torch.Tensor
    error_before: torch.Tensor
    iterations: torch.Tensor
    limit_excess: torch.Tensor


def _check_targets(targets, batch: tuple[int, ...], k: int, single: bool, dtype) -> torch.Tensor:
    """targets as (B, K, 3) for a prediction of batch shape ``batch`` (() or (B,))."""
    t = as_tensor(targets, "targets", dtype=dtype)
    want = [(*batch, k, 3)] + ([(*batch, 3)] if single else [])
    if tuple(t.shape) not in want:
        shapes = " or ".join(str(w) for w in want)
        what = f"a batched prediction of B={batch[0]}" if batch else "an unbatched prediction"
        raise ValueError(
            f"targets must have shape {shapes} (K={k} steps, x y z in m) for {what}, "
            f"got {tuple(t.shape)}"
        )
    t = check_finite(t, "targets")
    if single and tuple(t.shape) == (*batch, 3):
        t = t.unsqueeze(-2)
    return t if batch else t.unsqueeze(0)


def _check_dofs(joint_dofs, prior) -> list[int]:
    n = prior.n_dofs
    if joint_dofs is None:
        free = [d for d in range(n) if d not in set(prior.observed_dofs)]
        if len(free) != N_JOINTS:
            raise ValueError(
                f"joint_dofs must be given: the prediction has {len(free)} unobserved DoFs, "
                f"not the arm's {N_JOINTS} joint angles"
            )
        return free
    try:
        dofs = joint_dofs.tolist() if isinstance(joint_dofs, torch.Tensor) else list(joint_dofs)
    except TypeError:
        dofs = [None]  # not a sequence: reported below
    bad = [d for d in dofs if isinstance(d, bool) or not isinstance(d, int) or not 0 <= d < n]
    if len(dofs) != N_JOINTS or bad or len(set(dofs)) != N_JOINTS:
        raise ValueError(
            f"joint_dofs must be {N_JOINTS} distinct DoF indices in [0, {n}) (s0, s1, e0, e1, "
            f"w0, w1, w2), got {joint_dofs!r}"
        )
    observed = sorted(set(dofs) & set(prior.observed_dofs))
    if observed:
        # the partner's DoFs are observed, not the arm's: conditioning them moves nothing
        # the robot executes, and a "converged" result would be about the wrong trajectory
        raise ValueError(
            f"joint_dofs must be the robot arm's DoFs, not observed ones: {observed} are among "
            f"observed_dofs {list(prior.observed_dofs)} (the partner's), got {joint_dofs!r}"
        )
    return dofs


_AXES = ("coordinate x", "coordinate y", "coordinate z")


def _gripper_range(prior, dofs: list[int], arm, cached: bool) -> InputRange | None:
    """The demonstrations' range of the gripper position (x y z, m): over the mean
    demonstration's path and the corners of the box of the joints' demonstrated ranges (the
    FK of a box is not a box; its corners and the path bound what the demonstrations reach
    closely enough to tell a target metres away). None where the prior has no range."""
    rng = prior.input_range
    if rng is None:
        return None
    key = ("gripper", tuple(dofs))
    if cached and key in rng._kept:
        return rng._kept[key]
    lo, hi = rng.low[dofs], rng.high[dofs]
    corners = torch.tensor(list(itertools.product(*zip(lo, hi, strict=True))), dtype=torch.float64)
    path = (prior.reference * prior.scale + prior.loc)[:, dofs].detach().cpu().double()
    pos = arm.forward_kinematics(torch.cat([corners, path])).position.detach()
    out = InputRange(
        pos.amin(0).numpy(),
        pos.amax(0).numpy(),
        margin=rng.margin,
        strict=rng.strict,
        warned=rng.warned,
        labels=_AXES,
        unit="m from the base frame's origin",
    )
    if cached:
        rng._kept[key] = out
    return out


def _affine(prediction, steps: list[int], dofs: list[int]):
    """(offset (B, K, 7), rows (B, K, 7, r)): the joint angles at the steps are
    offset + rows @ z."""
    offset, rows = prediction.positions_affine(steps)  # the batch dim is always there
    return offset[..., dofs], rows[..., dofs, :]


def _joints_at(prediction, steps: list[int], dofs: list[int]) -> torch.Tensor:
    """(B, K, 7) joint angles of the prediction's mean at the steps."""
    mean = prediction.mean
    mean = mean if mean.dim() == 3 else mean.unsqueeze(0)
    return mean[:, steps][..., dofs]


def gripper_via_points(
    prediction,
    steps,
    targets,
    *,
    joint_dofs: Sequence[int] | None = None,
    noise_std: float = 1e-5,
    tolerance: float = 0.01,
    max_iterations: int = 20,
    step_tolerance: float = 1e-6,
    arm: BaxterLeftArm | None = None,
) -> GripperViaResult:
    """Condition a predicted Baxter joint trajectory so that the left gripper passes
    ``targets`` at ``steps`` (iterated linearisation of the FK; see the module doc).

    Args:
        prediction: a [`Prediction`][eaip_torch.primitives.Prediction] (unbatched, or batched over
            B) whose ``joint_dofs`` are the arm's joint angles (rad).
        steps: an int or K step indices of the predicted trajectory (1 ... T - 1; negative
            ones count from the end, so -1 is the goal). Step 0 is refused: the prediction
            fixes its start state.
        targets: (K, 3) gripper positions in Baxter's base frame (m), or (B, K, 3) for a
            batched prediction; (3,) or (B, 3) where ``steps`` is an int.
        joint_dofs: the 7 DoF indices of s0, s1, e0, e1, w0, w1, w2; by default the
            prediction's unobserved DoFs (the robot's), which must be 7. Observed DoFs (the
            partner's) are refused.
        noise_std: standard deviation of each target coordinate, m: how tightly it is held
            (see the module doc; > 0, as a hard constraint has no precision).
        tolerance: distance within which a target counts as hit, m.
        max_iterations: most linearise-and-condition rounds.
        step_tolerance: the iteration has settled once no joint angle at the steps moves by
            more than this (rad) in a round.
        arm: the kinematics (default: a float64
            [`BaxterLeftArm`][eaip_torch.kinematics.baxter.BaxterLeftArm]).

    Returns:
        [`GripperViaResult`][eaip_torch.kinematics.taskspace.GripperViaResult]: the conditioned
            prediction, whether it converged and the
        distance that remains at each target.

    Targets far outside the gripper's positions over the demonstrations (its path along the
    mean demonstration and at the corners of the joints' demonstrated ranges) warn or are
    refused, as the model's ``plausible_range`` and ``strict_inputs`` say. The prediction's
    own latent posterior and start are used, whatever was done to its ``mean``.
    """
    if not isinstance(prediction, Prediction):
        raise TypeError(
            f"prediction must be an eaip_torch Prediction (from model.predict), got "
            f"{type(prediction).__name__}"
        )
    default_arm = arm is None
    arm = arm or _default_arm()
    prior = prediction.prior
    length = prediction.mean.shape[-2]
    steps_t, single = check_steps(steps, length)  # 1 ... T-1: step 0 is the fixed start
    steps_i = steps_t.tolist()
    batch = tuple(prediction.phase.shape)
    dofs = _check_dofs(joint_dofs, prior)
    dtype = prediction.mean.dtype
    target = _check_targets(targets, batch, len(steps_i), single, dtype)  # (B, K, 3)
    noise_std = check_positive(noise_std, "noise_std")
    tolerance = check_positive(tolerance, "tolerance")
    max_iterations = check_int(max_iterations, "max_iterations", minimum=1)
    step_tolerance = check_positive(step_tolerance, "step_tolerance")
    reach = _gripper_range(prior, dofs, arm, cached=default_arm)
    if reach is not None:  # far outside what the demonstrations reach: warn, or refuse
        reach.check("targets", target)

    b, k = target.shape[:2]
    offset, rows = _affine(prediction, steps_i, dofs)  # (B, K, 7), (B, K, 7, r)
    noise_var = torch.tensor(noise_std**2, dtype=dtype)
    z0 = prediction._z_mean  # (B, r): the original posterior, C0 = L0 L0^T
    chol0 = prediction._chol
    alphas = 0.5 ** torch.arange(_LINE_SEARCH, dtype=dtype)  # step lengths 1, 1/2, ...

    def cost(z):  # the MAP objective (..., B): prior part + target misfit / noise_var
        u = ((z - z0).unsqueeze(-2) @ chol0).squeeze(-2)
        q = offset + (rows @ z.unsqueeze(-2).unsqueeze(-1)).squeeze(-1)
        misfit = arm.forward_kinematics(q).position - target
        return 0.5 * u.square().sum(-1) + 0.5 * misfit.square().sum((-1, -2)) / noise_var

    z_lin = z0
    q_lin = own_mean(prediction)[:, steps_i][..., dofs]  # the prediction's own, (B, K, 7)
    error_before = (arm.forward_kinematics(q_lin).position - target).norm(dim=-1)
    j_lin = cost(z_lin)
    current = prediction
    settled = torch.zeros(b, dtype=torch.bool)
    rounds = torch.zeros(b, dtype=torch.long)
    for _ in range(max_iterations):
        rounds += (~settled).long()
        p, jac = arm.position_jacobian(q_lin)  # (B, K, 3), (B, K, 3, 7)
        b_rows = (jac @ rows).reshape(b, 3 * k, -1)  # (B, 3K, r)
        resid = target - p + (jac @ (q_lin - offset).unsqueeze(-1)).squeeze(-1)
        info = information(b_rows, resid.reshape(b, 3 * k), noise_var)
        current = condition_on(prediction, info, "targets", target, "m")
        step = current._z_mean - z_lin  # the Gauss-Newton step (B, r)
        # damping: the longest of the steps 1, 1/2, ... that lowers the objective (a full
        # step near the solution, so the fixed point is the undamped one)
        j_try = cost(z_lin + alphas[:, None, None] * step)  # (A, B)
        better = j_try < j_lin
        pick = torch.where(better.any(0), better.to(torch.uint8).argmax(0), len(alphas) - 1)
        alpha = torch.where(better.any(0), alphas[pick], 0.0)
        move = alpha[:, None, None] * (rows @ step[:, None, :, None]).squeeze(-1)  # (B, K, 7)
        # settled: the point stopped moving, or no step along the direction lowers the
        # objective (a stationary point, to rounding). A settled item keeps its point, so its
        # result is the one it settled on whatever the rest of the batch does.
        settled = settled | (move.abs().flatten(1).amax(1) < step_tolerance)
        if bool(settled.all()):
            break
        keep = settled[:, None]
        z_lin = torch.where(keep, z_lin, z_lin + alpha[:, None] * step)
        q_lin = torch.where(keep[..., None], q_lin, q_lin + move)
        j_lin = torch.where(settled, j_lin, j_try[pick, torch.arange(b)])

    # the result is the accepted point z_lin (the objective never above the prediction's
    # own), not the last Gauss-Newton step, which the line search may have shortened or
    # refused; its band is that of the last linearisation
    accepted = dataclasses.replace(current, _z_mean=z_lin)
    whole = own_mean(accepted)
    current = dataclasses.replace(accepted, mean=whole.squeeze(0) if current._squeeze else whole)
    q_final = _joints_at(current, steps_i, dofs)
    error = (arm.forward_kinematics(q_final).position - target).norm(dim=-1)  # (B, K)
    mean = current.mean if current.mean.dim() == 3 else current.mean.unsqueeze(0)
    q_all = mean[..., dofs]
    lower, upper = JOINT_LOWER.to(q_all), JOINT_UPPER.to(q_all)
    excess = torch.maximum(lower - q_all, q_all - upper).clamp(min=0.0).flatten(1).amax(1)
    converged = settled & (error <= tolerance).all(-1)

    def out(t):
        return t if batch else t.squeeze(0)

    return GripperViaResult(
        prediction=current,
        converged=out(converged),
        settled=out(settled),
        error=out(error),
        error_before=out(error_before),
        iterations=out(rounds),
        limit_excess=out(excess),
    )
