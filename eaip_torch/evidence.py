"""Evidence terms: what each source of information says about theta, in one currency.

The prior of a fitted model is theta = mu + F z with z ~ N(0, I_r) (eq 8, see
[`FittedPrior`][eaip_torch.engine.FittedPrior]). Every source of information about theta is a set of
rows resid = B z + eps, eps ~ N(0, diag(R)), with B = H F (H: how theta produces the
observation). What such rows say about z is an [`Information`][eaip_torch.evidence.Information]:

    Lambda = B^T R^-1 B (r x r),  eta = B^T R^-1 resid (r),
    quad = resid^T R^-1 resid,     logdet = log det R,     m rows.

Independent terms add (the information of stacked rows is the sum of theirs). The posterior
(eq 14 in information form) and the log evidence log p(resid) used to choose t* come from
the sum through `condition` and `log_evidence`, the only two places in the
package where those formulas are written.

The terms (each a function of the fitted prior; see [`eaip_torch.engine`][eaip_torch.engine]):

* `position_frames` -- the partner's observed frames in position space (the DMP
  rollout is linear in theta given the start state);
* `forcing_frames` -- the same frames in the paper's forcing space (eqs 10-12);
* `environment` -- e* (eqs 15-19), from a linear likelihood or one linearised at a
  given estimate of theta;
* [`via_points`][eaip_torch.evidence.via_points] -- positions that the movement passes through at
  given steps of the predicted trajectory (via-points, a goal, the robot's own measured joint
  state): position rows at those steps, from the same rollout tables as `position_frames`
  ([`positions_at_steps`][eaip_torch.evidence.positions_at_steps]).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .present import rows_at as continued_rows


def ar1_rho(kappa) -> float:
    """The lag-one correlation rho = (kappa - 1) / (kappa + 1) of an AR(1) residual across
    frames whose steady part kappa consecutive frames inform as one independent frame would
    (the effective sample size of a mean: n (1 - rho) / (1 + rho) = n / kappa)."""
    k = float(kappa)
    return (k - 1.0) / (k + 1.0)


def ar1_logdet(rho: float, n_obs: int, n: int) -> float:
    """log det of the AR(1) correlation (rho^|i - j|) of ``n_obs`` frames of ``n`` independent
    DoFs: (n_obs - 1) n log(1 - rho^2), which `whiten_frames`'s unit-variance rows leave out."""
    if rho == 0.0 or n_obs < 2:
        return 0.0
    return (n_obs - 1) * n * math.log1p(-rho * rho)


def whiten_frames(x: torch.Tensor, rho: float, dim: int) -> torch.Tensor:
    """The frames' residual as AR(1) innovations, along the frames axis ``dim`` of ``x``:
    out_0 = x_0, out_k = (x_k - rho x_(k-1)) / sqrt(1 - rho^2). For a residual e that is
    AR(1) with lag-one correlation rho and stationary variance sigma^2, W e has independent
    entries of variance sigma^2: rows and residuals whitened alike give eq 10's information
    under that correlation. rho = 0 returns ``x`` itself."""
    n = x.shape[dim]
    if rho == 0.0 or n < 2:
        return x
    s = 1.0 / math.sqrt(1.0 - rho * rho)
    head = x.narrow(dim, 0, 1)
    tail = (x.narrow(dim, 1, n - 1) - rho * x.narrow(dim, 0, n - 1)) * s
    return torch.cat([head, tail], dim)


def whiten_next(prev: torch.Tensor, x: torch.Tensor, rho: float) -> torch.Tensor:
    """The innovation (x - rho prev) / sqrt(1 - rho^2) of a frame's rows or residual ``x`` on
    the previous frame's ``prev``: the last row of `whiten_frames` of the frames so far, which
    a stream adds one frame at a time. rho = 0 returns ``x`` itself."""
    if rho == 0.0:
        return x
    return (x - rho * prev) * (1.0 / math.sqrt(1.0 - rho * rho))


def whiten_frames_adjoint(x: torch.Tensor, rho: float, dim: int) -> torch.Tensor:
    """W^T x for the W of `whiten_frames` along ``dim``: (W^T x)_j = c_j x_j - rho s x_(j+1),
    c_0 = 1, c_j = s = 1 / sqrt(1 - rho^2) for j > 0 (no second term for the last j)."""
    n = x.shape[dim]
    if rho == 0.0 or n < 2:
        return x
    s = 1.0 / math.sqrt(1.0 - rho * rho)
    scaled = torch.cat([x.narrow(dim, 0, 1), x.narrow(dim, 1, n - 1) * s], dim)
    nxt = torch.cat(
        [x.narrow(dim, 1, n - 1) * (rho * s), torch.zeros_like(x.narrow(dim, 0, 1))], dim
    )
    return scaled - nxt


def _latent_precision_cholesky(lam: torch.Tensor, base: torch.Tensor | None = None) -> torch.Tensor:
    """Cholesky factor of the posterior precision C = base + Lambda, symmetrised: ``base`` I by
    default (C >= I, so always PD), or a prediction's own precision that a further term adds
    to (`Prediction.condition_on`), where a C that is not PD in floating point raises
    ``torch.linalg.LinAlgError``. A Lambda that is not finite, where the factorisation fails
    on it, raises a ValueError that says so (a factor that comes out non-finite instead gives
    a posterior mean that `check_posterior` refuses)."""
    if base is None:
        base = torch.eye(lam.shape[-1], dtype=lam.dtype, device=lam.device)
    prec = base + lam
    try:
        return torch.linalg.cholesky(0.5 * (prec + prec.transpose(-1, -2)))
    except torch.linalg.LinAlgError:
        if bool(torch.isfinite(lam).all()):
            raise  # a base that a further term makes not PD (see above)
        raise ValueError(
            "the information conditioned on holds NaN or inf, so the posterior precision has "
            "no Cholesky factor: a likelihood or a buffer of the fitted state was edited after "
            "the fit to a non-finite value (fit or load the model again), or a term passed to "
            "condition_on is not finite"
        ) from None


@dataclass(frozen=True)
class Information:
    """What m observation rows say about the latent z ~ N(0, I_r): see the module docstring.

    Shapes: lam (..., r, r), eta (..., r), quad (...), logdet (...) or a number. ``lam`` is
    None where a prediction strategy keeps the Cholesky factor of I + Lambda in its place
    (see `eaip_torch.strategy`); such information still adds, its lam stays None."""

    lam: torch.Tensor | None
    eta: torch.Tensor
    quad: torch.Tensor
    logdet: torch.Tensor | float
    m: int

    def __add__(self, other: Information) -> Information:
        if other is None:
            return self
        lam = None if self.lam is None or other.lam is None else self.lam + other.lam
        return Information(
            lam,
            self.eta + other.eta,
            self.quad + other.quad,
            self.logdet + other.logdet,
            self.m + other.m,
        )

    __radd__ = __add__

    def expand_candidates(self) -> Information:
        """The information of one set of rows per item (B, ...) seen by every candidate
        t* of a search (B, 1, ...): it broadcasts against (B, kk, ...)."""
        lam = None if self.lam is None else self.lam.unsqueeze(1)
        logdet = self.logdet.unsqueeze(-1) if torch.is_tensor(self.logdet) else self.logdet
        return Information(lam, self.eta.unsqueeze(1), self.quad.unsqueeze(-1), logdet, self.m)

    def select(self, index) -> Information:
        """The items ``index`` of a batch (a slice or index tensor on the first dim)."""
        lam = None if self.lam is None else self.lam[index]
        logdet = (
            self.logdet[index]
            if torch.is_tensor(self.logdet) and self.logdet.dim()
            else (self.logdet)
        )
        return Information(lam, self.eta[index], self.quad[index], logdet, self.m)


def information(rows: torch.Tensor, resid: torch.Tensor, noise_var: torch.Tensor) -> Information:
    """The [`Information`][eaip_torch.evidence.Information] of rows B (..., m, r), residuals (...,
    m) and noise variances
    (m,) or one shared 0-dim variance (which saves scaling the rows)."""
    m = rows.shape[-2]
    if noise_var.dim() == 0:
        bt = rows.transpose(-1, -2)
        lam = (bt @ rows) / noise_var
        eta = (bt @ resid.unsqueeze(-1)).squeeze(-1) / noise_var
        quad = resid.square().sum(-1) / noise_var
        logdet = m * torch.log(noise_var)
    else:
        isd = noise_var.rsqrt()
        w = rows * isd.unsqueeze(-1)  # whitened rows
        wr = resid * isd
        wt = w.transpose(-1, -2)
        lam = wt @ w
        eta = (wt @ wr.unsqueeze(-1)).squeeze(-1)
        quad = wr.square().sum(-1)
        logdet = torch.log(noise_var).expand(*resid.shape[:-1], m).sum(-1)
    return Information(lam, eta, quad, logdet, m)


def add_rows(
    lam: torch.Tensor, eta: torch.Tensor, rows: torch.Tensor, resid: torch.Tensor, inv_noise: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """(lam + B^T B / sigma^2, eta + B^T resid / sigma^2): the Lambda and eta of
    `information` of rows B (m, r) and residuals (m,) with one shared noise variance sigma^2
    (``inv_noise`` = 1 / sigma^2; 1 for rows already whitened by their noise), added to a
    running sum (r, r), (r,) in two fused steps. A stream adds each frame's rows so; it needs
    neither quad nor the log determinant. New tensors: ``lam`` and ``eta`` are not changed."""
    bt = rows.transpose(-1, -2)
    return (
        torch.addmm(lam, bt, rows, alpha=inv_noise),
        torch.addmv(eta, bt, resid, alpha=inv_noise),
    )


def condition(info: Information, chol: torch.Tensor | None = None, base=None):
    """Eq 14 in information form: (z_mean (..., r), chol (..., r, r)) of z given the
    information, C = I + Lambda = L L^T and z_mean = C^-1 eta. ``chol``: L where it is
    already known (a kept factor, or one formed by `log_evidence`). ``base``: a precision in
    place of I (a posterior that ``info`` adds to; its eta then includes base z_mean)."""
    if chol is None:
        chol = _latent_precision_cholesky(info.lam, base)
    return torch.cholesky_solve(info.eta.unsqueeze(-1), chol).squeeze(-1), chol


def log_evidence(
    info: Information,
    chol: torch.Tensor | None = None,
    logdet_chol: torch.Tensor | None = None,
    eta_cinv_eta: torch.Tensor | None = None,
):
    """(log N(resid; 0, B B^T + R) (...), chol (..., r, r)) of the rows behind ``info``.

    By the matrix determinant lemma and Woodbury, with C = I + Lambda = L L^T:
    log det(B B^T + R) = log det C + log det R and
    resid^T (B B^T + R)^-1 resid = quad - eta^T C^-1 eta.

    A strategy that keeps L (and log det C) passes them; one that keeps C^-1 may pass
    eta^T C^-1 eta itself (``eta_cinv_eta``), the same number formed another way."""
    if chol is None and (logdet_chol is None or eta_cinv_eta is None):
        chol = _latent_precision_cholesky(info.lam)
    if logdet_chol is None:
        logdet_chol = 2 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
    if eta_cinv_eta is None:
        u = torch.linalg.solve_triangular(chol, info.eta.unsqueeze(-1), upper=False)
        eta_cinv_eta = u.squeeze(-1).square().sum(-1)
    quad = info.quad - eta_cinv_eta
    return -0.5 * (quad + logdet_chol + info.logdet + info.m * math.log(2 * math.pi)), chol


def candidates_log_evidence(
    frames: Information,
    env: Information | None = None,
    chol: torch.Tensor | None = None,
    logdet_chol: torch.Tensor | None = None,
    eta_cinv_eta: torch.Tensor | None = None,
    cinv: torch.Tensor | None = None,
    factors: list | None = None,
):
    """`log_evidence` (B, kk) of a phase search's candidates: the frames' Information at
    each candidate t* (B, kk, ...) plus ``env``, the e* term of each item (B, ...), which
    every candidate of the item sees. What a strategy keeps of C = I + the summed Lambda
    stands for it where given: its factor ``chol`` (B, kk, r, r) and log det ``logdet_chol``
    (B, kk), or with the log det either eta^T C^-1 eta itself (``eta_cinv_eta`` (B, kk)),
    C^-1 (``cinv`` (B, kk, r, r)), or one item's ``factors``, a (factor, log det) pair per
    candidate, each read in place. Returns (ll, chol) as `log_evidence` does."""
    total = frames if env is None else frames + env.expand_candidates()
    if cinv is not None:  # eta^T C^-1 eta as one batched product
        r = cinv.shape[-1]
        eta = total.eta.reshape(-1, 1, r)
        eta_cinv_eta = torch.linalg.vecdot(torch.bmm(eta, cinv.reshape(-1, r, r)), eta)
        eta_cinv_eta = eta_cinv_eta.reshape(total.eta.shape[:-1])
    elif factors is not None:
        eta_cinv_eta = torch.stack(
            [
                torch.linalg.solve_triangular(ch, total.eta[0, i, :, None], upper=False)
                .square()
                .sum()
                for i, (ch, _) in enumerate(factors)
            ]
        )[None]
        logdet_chol = torch.stack([ld for _, ld in factors])[None]
    return log_evidence(total, chol, logdet_chol, eta_cinv_eta)


# --- the terms ---------------------------------------------------------------------------


def frames_logdet(noise, rho: float, n_obs: int, n: int):
    """log det R of the T' n rows of T' = ``n_obs`` frames of n DoFs, whitened by
    `whiten_frames`: the rows' variances (``noise``: one shared variance, a number or 0-dim,
    or (..., T' n)) plus the AR(1) correlation's `ar1_logdet` (0 for independent frames)."""
    extra = ar1_logdet(rho, n_obs, n)
    if isinstance(noise, float):
        return n_obs * n * math.log(noise) + extra
    if noise.dim() == 0:
        return n_obs * n * torch.log(noise) + extra
    return torch.log(noise).sum(-1) + extra


def frames_information(rows, resid, noise, n_obs: int, n: int, rho: float) -> Information:
    """The Information of T' = ``n_obs`` frames' rows whitened with lag-one correlation ``rho``
    (`FittedPrior.position_rows`, `FittedPrior.forcing_rows`): `information` of the rows with
    the log determinant of the AR(1) correlation across frames (`frames_logdet`)."""
    info = information(rows, resid, noise)
    extra = ar1_logdet(rho, n_obs, n)
    if extra == 0.0:
        return info
    return Information(info.lam, info.eta, info.quad, info.logdet + extra, info.m)


def position_frames(prior, observed: torch.Tensor, t_star: torch.Tensor) -> Information:
    """Standardised frames (B, T', n) of the observed DoFs, placed on reference frames
    1 ... t* (B,) as `FittedPrior.placement_indices` places them, as
    position-space rows (the rollout from the first frame is linear in theta)."""
    idx = prior.placement_indices(observed.shape[-2], t_star)
    rows, resid, noise = prior.position_rows(observed, idx, observed[..., 0, :])
    return frames_information(rows, resid, noise, *observed.shape[-2:], prior.frame_rho)


def forcing_frames(prior, observed: torch.Tensor, t_star: torch.Tensor) -> Information:
    """The same frames as forcing values (eq 11), linear in theta through Phi~ (eq 12)."""
    rows, resid, noise = prior.forcing_rows(observed, t_star)
    return frames_information(rows, resid, noise, *observed.shape[-2:], prior.frame_rho)


def frames(prior, observed: torch.Tensor, t_star: torch.Tensor) -> Information:
    """The partner's frames in the prior's observation space."""
    term = position_frames if prior.obs_space == "position" else forcing_frames
    return term(prior, observed, t_star)


def shared_rows(rows: torch.Tensor, noise: torch.Tensor):
    """What rows B (m, r) that every item of a batch shares, with noise variances (m,), say
    whatever the residuals: (w = B / sd (m, r), 1/sd (m,), Lambda = w^T w (r, r), log det R).
    Formed once per call, or kept where a strategy keeps the e* rows at the prior mean."""
    isd = noise.rsqrt()
    w = rows * isd.unsqueeze(-1)
    return w, isd, w.T @ w, torch.log(noise).sum()


def shared_information(shared, resid: torch.Tensor) -> Information:
    """The [`Information`][eaip_torch.evidence.Information] (B, ...) of residuals (B, m)
    against rows of `shared_rows` ``shared``: `information` of the rows expanded over the
    batch, with Lambda and log det R formed once."""
    w, isd, lam, logdet = shared
    b, r = resid.shape[0], lam.shape[-1]
    wr = resid * isd
    return Information(
        lam.expand(b, r, r), wr @ w, wr.square().sum(-1), logdet.expand(b), int(w.shape[0])
    )


def environment(prior, ez: torch.Tensor, theta0: torch.Tensor | None = None) -> Information:
    """Standardised e* (B, k) (see ``FittedPrior.check_env``) as rows of p(e | theta)
    (eq 16), linearised at theta0 (B, d) (standardised theta) or, by default, at the prior
    mean (exact for a linear h), where the rows are every item's (`shared_rows`)."""
    if theta0 is None:
        h0, rows = prior.env_prior_memo()
        return shared_information(shared_rows(rows, prior.env_noise()), ez - h0)
    rows, resid, noise = prior.env_rows(ez, theta0)
    return information(rows, resid, noise)


def positions_at_steps(prior, steps: torch.Tensor, dofs, y0: torch.Tensor, present=None):
    """The standardised positions of DoFs ``dofs`` (n,) at steps ``steps`` (K,) (0 ... T-1) of
    the predicted trajectory, as an affine map of the latent z: (rows (K, n, r), offset
    (B, K, n)) with position = offset + rows @ z, for a movement that started at the
    standardised positions ``y0`` (B, N) with the demonstrations' mean start velocity.

    The same DMP rollout tables as the partner's frames (`position_frames`; there at
    fractional reference indices, here at whole steps): rows = (H F) at those steps and
    offset = H mu + p1 v0 + p0 y0 there."""
    dofs = torch.as_tensor(dofs, dtype=torch.long, device=steps.device)
    at = (steps.unsqueeze(-1), dofs)  # (K, 1), (n,): one gather of the K n rows
    rows = prior.position_factor.transpose(0, 1)[at]  # (K, n, r)
    mu = prior.position_mean.T[at]  # (K, n)
    p0, p1 = prior.p0[steps].unsqueeze(-1), prior.p1[steps].unsqueeze(-1)  # (K, 1)
    offset = mu + p1 * prior.start_vel_mean[dofs] + p0 * y0[:, dofs].unsqueeze(-2)
    if present is not None:  # the continued rollout (eaip_torch.present): rows (B, K, n, r)
        return continued_rows(prior, present, steps, dofs.tolist(), rows, offset)
    return rows, offset


def via_points(
    prior,
    steps: torch.Tensor,
    dofs,
    values: torch.Tensor,
    y0: torch.Tensor,
    noise_var,
    present=None,
) -> Information:
    """Standardised positions ``values`` (B, K, n) of DoFs ``dofs`` (n,) at steps ``steps``
    (K,) as position rows ([`positions_at_steps`][eaip_torch.evidence.positions_at_steps]), for
    movements that started at ``y0`` (B, N): value = offset + rows z + eps, eps ~ N(0, noise_var),
    with ``noise_var`` relative to each DoF's variance (a number, or (K, n) for one per point), like
    the model's own ``noise_var``. Rows are step-major, DoFs inner. ``present``: the prediction's
    continuation from the present state (`eaip_torch.present`), whose rows then hold."""
    rows, offset = positions_at_steps(prior, steps, dofs, y0, present)
    k, n, r = rows.shape[-3:]
    b = values.shape[0]
    resid = (values - offset).reshape(b, k * n)
    noise = torch.as_tensor(noise_var, dtype=rows.dtype, device=rows.device)
    if noise.dim():
        noise = noise.expand(k, n).reshape(k * n)
    return information(rows.reshape(-1, k * n, r).expand(b, k * n, r), resid, noise)
