"""Conditioning a prediction on more evidence: via-points, a goal, joint limits.

A [`Prediction`][eaip_torch.primitives.Prediction] holds the latent posterior z | data ~
N(C^-1 eta, C^-1) of the prior theta = mu + F z, by its mean and the Cholesky factor of C.
Any further evidence term ([`eaip_torch.evidence`][eaip_torch.evidence]) about z adds to it in
information form:

    C' = C + Lambda,   eta' = C z_mean + eta,   z_mean' = C'^-1 eta',

which is exactly conditioning on the union of the old and the new rows (eq 14 for the
stacked rows): conditioning twice equals conditioning once on both, to rounding.

This module holds the argument checks and the algorithms behind ``Prediction.condition``,
``Prediction.condition_on``, ``Prediction.positions_affine`` and
``Prediction.within_limits``; the methods are the public entry points.
"""

from __future__ import annotations

import math
import numbers
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from . import evidence as ev
from ._checks import as_tensor, check_posterior
from .present import apply_mean as apply_present


# --- argument checks ---------------------------------------------------------------------------
def check_steps(
    steps, length: int, name: str = "steps", allow_start: bool = False
) -> tuple[torch.Tensor, bool]:
    """(steps as a long tensor (K,) in 0 ... T-1, scalar): an int or a sequence of K ints in
    -T ... T-1; negative ones count from the end (-1 is the goal). Step 0, the fixed start,
    is refused unless ``allow_start``."""
    scalar = isinstance(steps, int | np.integer) and not isinstance(steps, bool)
    if isinstance(steps, torch.Tensor):
        if steps.is_floating_point() or steps.is_complex() or steps.dtype == torch.bool:
            raise TypeError(f"{name} must hold ints, got a tensor of dtype {steps.dtype}")
        scalar = steps.dim() == 0
        t = steps.reshape(-1).long()
    elif scalar:
        t = torch.tensor([int(steps)])
    elif isinstance(steps, list | tuple) and all(
        isinstance(s, int) and not isinstance(s, bool) for s in steps
    ):
        t = torch.tensor(list(steps), dtype=torch.long)
    elif isinstance(steps, Sequence | np.ndarray) and not isinstance(steps, str):
        arr = np.asarray(steps)
        if (arr.size and not np.issubdtype(arr.dtype, np.integer)) or arr.dtype == bool:
            raise TypeError(f"{name} must be an int or a sequence of ints, got {steps!r}")
        if arr.ndim > 1:
            raise ValueError(f"{name} must be an int or a 1-D sequence (K,), got shape {arr.shape}")
        t = torch.as_tensor(arr.reshape(-1).astype(np.int64))
    else:
        raise TypeError(f"{name} must be an int or a sequence of ints, got {type(steps).__name__}")
    if t.numel() == 0:
        raise ValueError(f"{name} must name at least one step (K >= 1), got an empty sequence")
    bad = (t < -length) | (t >= length)
    if bool(bad.any()):
        raise ValueError(
            f"{name} must lie in -{length} ... {length - 1} (steps 0 ... {length - 1} of the "
            f"predicted trajectory, negative from the end), got {t[bad].tolist()}"
        )
    t = torch.where(t < 0, t + length, t)
    if not allow_start and bool((t == 0).any()):
        raise ValueError(
            f"{name} includes step 0, the start state, which the prediction fixes (the "
            "observed DoFs' first frame, the others' mean start or predict(start=...)); "
            "set the start with predict(..., start=...) and condition on steps 1 ... "
            f"{length - 1}"
        )
    return t, scalar


def check_dofs(dofs, n_dofs: int, observed: Sequence[int], name: str = "dofs") -> list[int]:
    """The DoF indices (n,) as a list: by default every DoF that is not observed."""
    if dofs is None:
        out = [d for d in range(n_dofs) if d not in set(observed)]
        if not out:
            raise ValueError(
                f"{name}: every DoF ({n_dofs}) is observed, so there is no default; name the "
                f"DoFs to condition, a sequence of indices in 0 ... {n_dofs - 1}"
            )
        return out
    if isinstance(dofs, int | np.integer) and not isinstance(dofs, bool):
        dofs = [int(dofs)]
    if isinstance(dofs, torch.Tensor):
        dofs = dofs.reshape(-1).tolist()
    if isinstance(dofs, str) or not isinstance(dofs, Sequence | np.ndarray):
        raise TypeError(f"{name} must be a sequence of DoF indices (n,), got {dofs!r}")
    out = []
    for d in list(dofs):
        if isinstance(d, bool) or not isinstance(d, int | np.integer):
            raise TypeError(f"{name} must hold int DoF indices, got {d!r}")
        out.append(int(d))
    if not out or len(set(out)) != len(out):
        raise ValueError(
            f"{name} must be a non-empty sequence (n,) of unique indices, got {dofs!r}"
        )
    bad = [d for d in out if not 0 <= d < n_dofs]
    if bad:
        raise ValueError(
            f"{name} must lie in 0 ... {n_dofs - 1} (the model's {n_dofs} DoFs), got {bad}"
        )
    return out


def check_noise(noise_var, name: str = "noise_var") -> float:
    """A relative via-point noise variance > 0 (see ``Prediction.condition`` for why not 0)."""
    if isinstance(noise_var, str | bool) or not isinstance(noise_var, int | float | np.floating):
        raise TypeError(
            f"{name} must be a number > 0, got {type(noise_var).__name__} {noise_var!r}"
        )
    v = float(noise_var)
    if not np.isfinite(v) or v <= 0:
        raise ValueError(
            f"{name} must be a finite number > 0 (relative to each DoF's variance), got "
            f"{noise_var!r}; 0 would be a hard constraint, which has no precision factor: use "
            "a small value such as 1e-9 for a practically exact via-point"
        )
    return v


def check_values(values, batch: int | None, k: int, n: int, scalar_step: bool, dtype):
    """``values`` as (B, K, n): (K, n) for a single prediction, (B, K, n) for a batch of B;
    with an int step also (n,) or (B, n)."""
    v = as_tensor(values, "values", dtype=dtype)
    given = tuple(v.shape)  # the messages name the shape given, not one formed from it
    single = batch is None
    if single and scalar_step and n == 1 and v.dim() == 0:
        v = v.reshape(1)  # one value of one DoF at an int step, given as a number
    if scalar_step and v.dim() == (1 if single else 2):
        v = v.unsqueeze(-2)  # (n,) -> (1, n), (B, n) -> (B, 1, n)
    want = f"({k}, {n})" if single else f"({batch}, {k}, {n})"
    extra = f" (or ({n},) for the int step)" if single else f" (or ({batch}, {n}))"
    extra = extra if scalar_step else ""
    if single and v.dim() == 3:
        raise ValueError(
            f"values must have shape {want}{extra} for a single prediction (K steps, n DoFs), "
            f"got {given}"
        )
    if not single and v.dim() == 2:
        raise ValueError(
            f"values must have shape {want}{extra} for a batched prediction of {batch} items "
            f"(one set of values per item), got unbatched values of shape {given}"
        )
    expect = (k, n) if single else (batch, k, n)
    if tuple(v.shape) != expect:
        raise ValueError(
            f"values must have shape {want}{extra} for {k} step(s) and {n} DoF(s), got {given}"
        )
    if not bool(torch.isfinite(v).all()):
        n_bad = int((~torch.isfinite(v)).sum())
        raise ValueError(
            f"values contains {n_bad} NaN or inf value(s); shape {given} (expected finite {want})"
        )
    return v.unsqueeze(0) if single else v


# --- the maths ---------------------------------------------------------------------------------
def _batched(pred, t: torch.Tensor) -> torch.Tensor:
    return t.unsqueeze(0) if pred._squeeze else t


def start_positions(pred) -> torch.Tensor:
    """The standardised start state y0 (B, N) of a prediction: the one it was rolled out from
    (its own copy), or for a Prediction built without one its mean at step 0 (the DMP
    rollout starts there exactly)."""
    y0 = pred._y0
    if isinstance(y0, tuple):  # as predict left it: the frames and start
        frames, start = y0
        return pred.prior.start_positions(frames[:, 0], start)
    if y0 is not None:
        return y0
    p = pred.prior
    return (_batched(pred, pred.mean)[:, 0] - p.loc) / p.scale


def own_mean(pred) -> torch.Tensor:
    """The mean (B, T, N) of a prediction from what it owns (its latent posterior mean and
    start), whatever the caller did to ``pred.mean``."""
    if pred._y0 is None:
        return _batched(pred, pred.mean)
    mean = pred.prior.mean_trajectory(start_positions(pred), pred._z_mean)
    return apply_present(pred.prior, pred._present, mean, pred._z_mean)


# the via-points' noise floor, in units of eps r |w|^2 (see via_noise_floor)
_FLOOR_MARGIN = 100.0


def via_noise_floor(prior, steps: torch.Tensor, dofs) -> float:
    """The smallest relative noise variance of via-points at ``steps`` of ``dofs`` whose
    posterior precision float64 can still factor: C + W^T W / noise_var with C = I + ... (its
    eigenvalues >= 1) is factored by Cholesky within rounding of about eps r |W^T W| /
    noise_var, which must stay below those eigenvalues; with |W^T W| bounded by the rows'
    largest squared norm |w|^2 times their number in the worst case, measured failures start
    at noise_var ~ eps |w|^2 / 10 (one via-point on the toy data); the floor is 100 times
    eps r |w|^2, at least 1000 times above them."""
    # the steps first: a (N, K, r) gather, not a copy of every step of the DoFs
    rows = prior.position_factor[:, steps][list(dofs)]  # (n, K, r), standardised
    w2 = float(rows.detach().square().sum(-1).max()) if rows.numel() else 0.0
    return _FLOOR_MARGIN * float(torch.finfo(rows.dtype).eps) * prior.rank * w2


def check_via_noise(prior, steps, dofs, noise_var: float, name: str = "noise_var") -> float:
    floor = via_noise_floor(prior, steps, dofs)
    if noise_var < floor:
        dt = str(prior.position_factor.dtype).removeprefix("torch.")
        hint = " (a float64 model's floor is 2^29 times lower)" if dt == "float32" else ""
        raise ValueError(
            f"{name}={noise_var!r} is below {floor:.3g}, the smallest relative noise variance "
            f"whose via-point precision {dt} can factor alongside the prediction's own (100 "
            "eps r |w|^2, |w|^2 the largest squared row of the via-points); a via-point held "
            f"practically exactly needs no less: use {name} >= {floor:.3g}{hint}"
        )
    return noise_var


def _check_contradictions(steps: torch.Tensor, dofs, values: torch.Tensor, scale, noise_var):
    """Refuse two via-points at one step and DoF whose values differ by more than their
    noise allows: the posterior would average them to a point neither asked for.

    ``values`` (B, K, n) in original units; ``scale`` (n,) the DoFs' spreads. Values within
    4 standard deviations of the two points' noise together (sqrt(2 noise_var) scale) are
    one point said twice (the chance that two draws of one point differ by more is 5e-5)."""
    uniq, inverse = torch.unique(steps, return_inverse=True)
    if uniq.numel() == steps.numel():
        return
    tol = 4.0 * math.sqrt(2.0 * noise_var) * scale  # (n,)
    for u in range(uniq.numel()):
        at = torch.nonzero(inverse == u).reshape(-1)
        if at.numel() < 2:
            continue
        v = values[:, at]  # (B, m, n)
        gap = v.amax(1) - v.amin(1)  # (B, n)
        bad = gap > tol
        if bool(bad.any()):
            b, j = (int(i) for i in torch.nonzero(bad)[0])
            got = v[b, :, j].tolist()
            item = f" (item {b})" if values.shape[0] > 1 else ""
            raise ValueError(
                f"values: the via-points at step {int(uniq[u])} of DoF {dofs[j]}{item} "
                f"contradict each other: {got} differ by {float(gap[b, j]):.4g}, more than "
                f"their noise allows ({float(tol[j]):.3g}); give one value per step and DoF"
            )


def condition_on(pred, info: ev.Information, name: str = "info", ref=None, unit=None):
    """``Prediction.condition_on``: see there. ``name`` names the argument the information
    came from in the messages (``ref``: that argument, standardised, or in ``unit``, for the
    message of an overflowing posterior)."""
    if not isinstance(info, ev.Information):
        raise TypeError(
            f"info must be an eaip_torch.evidence.Information, got {type(info).__name__}"
        )
    z, chol = pred._z_mean, pred._chol
    b, r = z.shape
    if info.lam is None:
        raise ValueError(
            "info.lam is None (a strategy's kept factor stands in its place); form the term's "
            "information with eaip_torch.evidence.information(rows, resid, noise)"
        )
    lam = torch.as_tensor(info.lam, dtype=z.dtype)
    eta = torch.as_tensor(info.eta, dtype=z.dtype)
    if lam.shape not in ((r, r), (b, r, r)) or eta.shape not in ((r,), (b, r)):
        raise ValueError(
            f"info must carry lam of shape ({r}, {r}) or ({b}, {r}, {r}) and eta of shape "
            f"({r},) or ({b}, {r}) for this prediction (latent dimension {r}, batch {b}), got "
            f"{tuple(lam.shape)} and {tuple(eta.shape)}"
        )
    if not (bool(torch.isfinite(lam).all()) and bool(torch.isfinite(eta).all())):
        if name == "info":
            raise ValueError("info contains NaN or inf in lam or eta")
        raise ValueError(
            f"{name}: the information it gives overflows float64 (NaN or inf); check {name}"
        )
    if name == "info":
        # a caller's term must be an information matrix, B^T R^-1 B (the package's own are by
        # construction), symmetric PSD within rounding, 100 r eps of its largest entry, so
        # that one formed in float64 always passes: a term that lowered the precision would
        # claim to make the prediction less certain than its prior allows
        tol = 100 * r * torch.finfo(lam.dtype).eps * max(float(lam.abs().amax()), 1e-300)
        asym = float((lam - lam.transpose(-1, -2)).abs().amax())
        low = float(torch.linalg.eigvalsh(0.5 * (lam + lam.transpose(-1, -2))).amin())
        if asym > tol or low < -tol:
            raise ValueError(
                "info.lam must be symmetric positive semi-definite (B^T R^-1 B of the term's "
                f"rows); it is {asym:.3g} from its transpose and its smallest eigenvalue is "
                f"{low:.3g}"
            )
    c = chol @ chol.transpose(-1, -2)
    eta_new = (c @ z.unsqueeze(-1)).squeeze(-1) + eta
    try:  # eq 14 from the prediction's precision C and the term's: C' = C + lam
        z_new, new_chol = ev.condition(ev.Information(lam, eta_new, 0.0, 0.0, 0), base=c)
    except torch.linalg.LinAlgError:
        if name == "info":
            raise ValueError(
                "info.lam makes the posterior precision C + lam not positive definite; lam "
                "must be symmetric positive semi-definite (B^T R^-1 B of the term's rows)"
            ) from None
        raise ValueError(
            f"{name}: the posterior precision with it cannot be factored in float64; check "
            f"{name} (a noise far below the prediction's own spread)"
        ) from None
    y0 = start_positions(pred)
    if name == "info":
        check_posterior(z_new, eta, "info", "in its eta (the information about z)")
    else:
        unit = unit or "standard deviations of the demonstrated DoFs"
        check_posterior(z_new, y0 if ref is None else ref, name, unit)
    mean = pred.prior.mean_trajectory(y0, z_new)
    mean = apply_present(pred.prior, pred._present, mean, z_new)
    return type(pred)(
        mean.squeeze(0) if pred._squeeze else mean,
        pred.phase.clone(),
        pred.t_star.clone(),
        pred.prior,
        z_new,
        new_chol,
        pred._squeeze,
        None,
        pred._present,
        y0,
    )


def check_via(prior, steps, values, dofs, noise_var, batch, name="values"):
    """(steps (K,), dofs, values (B, K, n) in original units, noise_var) of via-points,
    checked: their noise above its floor, their values plausible (``plausible_range``) and
    not contradicting each other at one step and DoF."""
    t, scalar = check_steps(steps, prior.length)
    d = check_dofs(dofs, prior.n_dofs, prior.observed_dofs)
    nv = check_via_noise(prior, t, d, check_noise(noise_var))
    v = check_values(values, batch, t.numel(), len(d), scalar, prior.loc.dtype)
    if prior.input_range is not None:
        prior.input_range.check(name, v, tuple(d))
    _check_contradictions(t, d, v, prior.scale[d], nv)
    return t, d, v, nv


def via_information(pred, steps, values, dofs=None, noise_var=1e-6) -> ev.Information:
    """The via-point term of ``Prediction.condition``'s arguments, checked."""
    return _via_information(pred, steps, values, dofs, noise_var)[0]


def _via_information(pred, steps, values, dofs, noise_var):
    """(the via-points' Information, their standardised values, their noise) for ``pred``,
    the arguments checked."""
    p = pred.prior
    b = None if pred._squeeze else int(pred._z_mean.shape[0])
    t, d, v, nv = check_via(p, steps, values, dofs, noise_var, b)
    zv = (v - p.loc[d]) / p.scale[d]
    return ev.via_points(p, t, d, zv, start_positions(pred), nv, pred._present), zv, nv


def condition(pred, steps, values, dofs=None, noise_var=1e-6):
    """``Prediction.condition``: see there."""
    info, zv, nv = _via_information(pred, steps, values, dofs, noise_var)
    out = condition_on(pred, info, "values", zv)
    _warn_far(pred, info, out, nv)
    return out


def distance(pred, steps, values, dofs=None, noise_var=1e-6) -> torch.Tensor:
    """``Prediction.via_distance``: see there."""
    info, zv, _ = _via_information(pred, steps, values, dofs, noise_var)
    out = via_distance(pred, info, condition_on(pred, info, "values", zv))
    return out[0] if pred._squeeze else out


def _warn_far(pred, info: ev.Information, conditioned, noise_var) -> None:
    """Warn, once per model, where via-point values lie beyond the 1 - 1e-6 quantile of their
    distance from the prediction (`via_distance`): values the prediction cannot meet without
    bending elsewhere (more exact values than the posterior has dimensions, a value beside a
    start the prediction fixes, a target the model never saw)."""
    rng = pred.prior.input_range
    warned = set() if rng is None else rng.warned
    if "via-points" in warned:
        return
    far = via_distance(pred, info, conditioned)
    if not bool((far > _far_distance(info.m)).any()):
        return
    warned.add("via-points")
    nv = float(noise_var.max()) if torch.is_tensor(noise_var) else float(noise_var)
    warnings.warn(
        f"values: the {info.m} via-point value(s) lie far from anything this prediction allows "
        f"at noise_var={nv:.3g} (squared Mahalanobis distance {float(far.max()):.3g}, beyond "
        f"the 1 - 1e-6 quantile of its chi-squared with {info.m} degrees of freedom): meeting "
        "them bends the rest of the prediction and narrows its band below its errors; give "
        f"fewer via-points (the posterior has {pred.prior.rank} dimensions) or a larger "
        "noise_var, as noisy measurements need (warned once per model)",
        UserWarning,
        stacklevel=4,
    )


def via_distance(pred, info: ev.Information, conditioned) -> torch.Tensor:
    """(B,) the squared Mahalanobis distance of the values behind ``info`` (m rows, whitened
    by their noise) from the prediction ``pred``: r^T (G P G^T + R)^-1 r, r the values' residual
    at pred's latent mean and P its posterior covariance, by Woodbury from ``conditioned``'s
    factor of C + Lambda. Under the model it is chi-squared with m degrees of freedom."""
    z = pred._z_mean
    lam = info.lam.expand(z.shape[0], *info.lam.shape[-2:])
    lz = (lam @ z.unsqueeze(-1)).squeeze(-1)
    u = info.eta - lz  # G^T R^-1 r at the mean
    w = torch.linalg.solve_triangular(conditioned._chol, u.unsqueeze(-1), upper=False)
    resid = info.quad - 2 * torch.linalg.vecdot(z, info.eta) + torch.linalg.vecdot(z, lz)
    return (resid - w.squeeze(-1).square().sum(-1)).clamp_min(0)


def _far_distance(m: int) -> float:
    """The 1 - 1e-6 quantile of a chi-squared distance with m degrees of freedom (Wilson and
    Hilferty's cube-root normal approximation, a little above the exact value for small m):
    a distance beyond it arises by chance less than once in a million."""
    z = 4.753  # the standard normal's 1 - 1e-6 quantile
    h = 2.0 / (9.0 * m)
    return m * (1.0 - h + z * math.sqrt(h)) ** 3


def positions_affine(pred, steps):
    """``Prediction.positions_affine``: see there."""
    p = pred.prior
    t, _ = check_steps(steps, p.length, allow_start=True)  # at step 0 the rows are zero
    rows, offset = ev.positions_at_steps(
        p, t, list(range(p.n_dofs)), start_positions(pred), pred._present
    )
    b = offset.shape[0]
    rows = (rows * p.scale[:, None]).expand(b, *rows.shape[-3:])
    return offset * p.scale + p.loc, rows


# --- joint limits ----------------------------------------------------------------------------
@dataclass
class LimitReport:
    """What [`Prediction.within_limits`][eaip_torch.primitives.Prediction.within_limits] did, per
    item of the prediction (a list of one
    for a single prediction).

    * ``converged``: the mean lies within [lower, upper] at every step 1 ... T-1 of every
      limited DoF (step 0 is the fixed start: a start outside the limits is reported, never
      moved);
    * ``iterations``: rounds of conditioning (0 where nothing breached);
    * ``pinned``: (step, dof, value) of every point the mean was conditioned to, in original
      units (a limit, moved inside by the margin);
    * ``breach_before`` / ``breach_after``: the largest excursion of the mean beyond a limit
      (original units; 0 where inside), before and after;
    * ``start_outside``: DoFs whose start (step 0) lies outside their limits.
    """

    converged: list[bool]
    iterations: list[int]
    pinned: list[list[tuple[int, int, float]]] = field(default_factory=list)
    breach_before: list[float] = field(default_factory=list)
    breach_after: list[float] = field(default_factory=list)
    start_outside: list[list[int]] = field(default_factory=list)

    @property
    def all_converged(self) -> bool:
        return all(self.converged)


def _limits(value, name: str, n: int, dtype) -> torch.Tensor:
    v = as_tensor(value, name, dtype=dtype)
    if v.dim() == 0:
        v = v.expand(n)
    if v.shape != (n,):
        raise ValueError(
            f"{name} must have shape ({n},) (one limit per DoF in dofs), got {tuple(v.shape)}"
        )
    if bool(torch.isnan(v).any()):
        raise ValueError(f"{name} contains NaN; shape ({n},) (use -inf or inf for no limit)")
    return v


def _excursion(mean, lower, upper):
    """Per step and DoF, how far the mean (T, n) lies beyond a limit (>= 0)."""
    return torch.maximum(mean - upper, lower - mean).clamp_min(0)


def within_limits(pred, lower, upper, dofs=None, margin=0.01, noise_var=1e-6, max_iter=20):
    """``Prediction.within_limits``: see there."""
    p = pred.prior
    d = check_dofs(dofs, p.n_dofs, p.observed_dofs)
    lo = _limits(lower, "lower", len(d), p.loc.dtype)
    hi = _limits(upper, "upper", len(d), p.loc.dtype)
    if bool((lo >= hi).any()):
        raise ValueError(
            f"lower must lie below upper for every DoF, got lower {lo.tolist()}, "
            f"upper {hi.tolist()}"
        )
    if isinstance(margin, bool) or not isinstance(margin, numbers.Real) or not 0 <= margin < 0.5:
        raise ValueError(
            f"margin must be a number in [0, 0.5) (a fraction of each DoF's spread), got {margin!r}"
        )
    margin = float(margin)
    # every step may be pinned: the floor of the rows of all steps 1 ... T-1 of the DoFs
    nv = check_via_noise(p, torch.arange(1, p.length), d, check_noise(noise_var))
    if isinstance(max_iter, bool) or not isinstance(max_iter, numbers.Integral) or max_iter < 1:
        raise ValueError(f"max_iter must be an int >= 1, got {max_iter!r}")
    max_iter = int(max_iter)
    sc = p.scale[d]
    span = torch.where(torch.isfinite(hi - lo), hi - lo, torch.full_like(sc, float("inf")))
    inset = margin * torch.minimum(sc, span / 2)  # never past the middle of a narrow range
    z_all = pred._z_mean
    items = [pred] if pred._squeeze else [_item(pred, i) for i in range(z_all.shape[0])]
    out, report = [], LimitReport([], [], [], [], [], [])
    for item in items:
        m0 = own_mean(item)[0][:, d]
        exc0 = _excursion(m0, lo, hi)
        report.start_outside.append([d[j] for j in range(len(d)) if float(exc0[0, j]) > 0])
        report.breach_before.append(float(exc0.max()))
        pins: dict[tuple[int, int], float] = {}
        cur, it = item, 0
        while True:
            cm = own_mean(cur)[0]
            exc = _excursion(cm[:, d], lo, hi)
            exc[0] = 0  # the start is fixed
            if not bool((exc > 0).any()) or it == max_iter:
                break
            it += 1
            added = False
            for j in range(len(d)):
                for s in _segment_peaks(exc[:, j]):
                    if (s, j) in pins:
                        continue
                    above = bool(cm[s, d[j]] > hi[j])
                    pins[(s, j)] = float(hi[j] - inset[j] if above else lo[j] + inset[j])
                    added = True
            if not added:  # every breach peak is pinned already: no more progress
                break
            keys = sorted(pins)
            steps = torch.tensor([s for s, _ in keys])
            dof_j = torch.tensor([j for _, j in keys])
            # one via-point row per pin: the pins of each DoF are one term, the terms add
            y0 = start_positions(item)
            info = None
            for jj in sorted(set(dof_j.tolist())):
                sel = dof_j == jj
                vals = torch.tensor([pins[k] for k in keys if k[1] == jj], dtype=p.loc.dtype)
                zv = ((vals - p.loc[d[jj]]) / p.scale[d[jj]]).reshape(1, -1, 1)
                info = info + ev.via_points(p, steps[sel], [d[jj]], zv, y0, nv, item._present)
            cur = condition_on(item, info, "lower and upper")
        final = own_mean(cur)[0][:, d]
        exc = _excursion(final, lo, hi)
        exc[0] = 0
        report.converged.append(not bool((exc > 0).any()) and not report.start_outside[-1])
        report.iterations.append(it)
        report.pinned.append([(s, d[j], v) for (s, j), v in sorted(pins.items())])
        report.breach_after.append(float(_excursion(final, lo, hi).max()))
        out.append(cur)
    if pred._squeeze:
        return out[0], report
    res = type(pred)(
        torch.stack([o.mean for o in out]),
        pred.phase.clone(),
        pred.t_star.clone(),
        p,
        torch.cat([o._z_mean for o in out]),
        torch.cat([o._chol for o in out]),
        False,
        _present=pred._present,
        _y0=torch.cat([start_positions(o) for o in out]),
    )
    return res, report


def _item(pred, i: int):
    """Item i of a batched prediction as a single one (its mean from what it owns: the
    rollout of its latent mean, continued from its present)."""
    y0 = start_positions(pred)[i : i + 1]
    z = pred._z_mean[i : i + 1]
    present = None if pred._present is None else pred._present.select(slice(i, i + 1))
    mean = apply_present(pred.prior, present, pred.prior.mean_trajectory(y0, z), z)
    return type(pred)(
        mean[0],
        pred.phase[i].clone(),
        pred.t_star[i].clone(),
        pred.prior,
        z,
        pred._chol[i : i + 1],
        True,
        _present=present,
        _y0=y0,
    )


def _segment_peaks(exc: torch.Tensor) -> list[int]:
    """The step of largest excursion in each run of consecutive breaching steps of exc (T,)."""
    idx = torch.nonzero(exc > 0).reshape(-1).tolist()
    peaks, run = [], []
    for s in idx:
        if run and s != run[-1] + 1:
            peaks.append(max(run, key=lambda q: float(exc[q])))
            run = []
        run.append(s)
    if run:
        peaks.append(max(run, key=lambda q: float(exc[q])))
    return peaks
