"""Gaussian conditioning (paper eqs 13-14) and the posterior object.

Two exact algorithms, both free of explicit inverses:

* [`condition_gaussian`][eaip_torch.gaussian.condition_gaussian] is eq 14 as written, for any mean,
  covariance (PSD, possibly singular), observation matrix and noise: it factorises A = H Sigma H^T +
  R (eq 13) by Cholesky and forms the posterior covariance in Joseph form, a sum of congruences, so
  it is symmetric PSD by construction.
* [`condition_latent`][eaip_torch.gaussian.condition_latent] works on a prior given as a factor,
  theta = mu + F z with z ~ N(0, I_r). The sample covariance of S demonstrations is exactly such a
  factor with r = S (eq 8), so conditioning costs an r x r Cholesky however large dim theta is. By
  the Woodbury identity it is the same posterior as eq 14, and it stays exact when Sigma = F F^T is
  rank deficient, because the matrix it factorises, I + F^T H^T R^-1 H F, is >= I.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from . import evidence as _ev
from ._checks import as_tensor, check_finite
from .evidence import _latent_precision_cholesky  # noqa: F401 - re-exported


def std_from_variance(var: torch.Tensor) -> torch.Tensor:
    """The standard deviation sqrt(var) of variances ``var``. Where they need gradients, the
    gradient is 0 where a variance is exactly 0 (a band at the fixed start, a component
    that no demonstration varies: 0 whatever the hyperparameters), where a square root's is
    infinite and would make the whole gradient NaN. A negative or NaN variance still gives
    NaN."""
    if not var.requires_grad:
        return var.sqrt()
    zero = var == 0
    return torch.where(zero, 0.0, torch.where(zero, torch.ones_like(var), var).sqrt())


@dataclass
class GaussianPosterior:
    """N(mean, factor @ factor^T): a Gaussian held by a (possibly low-rank) factor.

    Shapes: mean (..., d), factor (..., d, r). Rank-deficient covariances are represented
    exactly, which ``torch.distributions.MultivariateNormal`` cannot do.
    """

    mean: torch.Tensor
    factor: torch.Tensor

    @property
    def covariance_matrix(self) -> torch.Tensor:
        cov = self.factor @ self.factor.transpose(-1, -2)
        return 0.5 * (cov + cov.transpose(-1, -2))

    @property
    def variance(self) -> torch.Tensor:
        return (self.factor**2).sum(-1)

    @property
    def stddev(self) -> torch.Tensor:
        return std_from_variance(self.variance)

    def sample(self, k: int = 1, generator: torch.Generator | None = None) -> torch.Tensor:
        """k draws, shape (k, ..., d)."""
        r = self.factor.shape[-1]
        eps = torch.randn(
            (k, *self.factor.shape[:-2], r),
            dtype=self.factor.dtype,
            device=self.factor.device,
            generator=generator,
        )
        return self.mean + torch.einsum("...dr,k...r->k...d", self.factor, eps)

    def to_distribution(self, jitter: float = 1e-9) -> torch.distributions.MultivariateNormal:
        """A torch MultivariateNormal, with ``jitter`` times the mean variance on the diagonal
        so that a rank-deficient covariance becomes positive definite."""
        cov = self.covariance_matrix
        scale = self.variance.mean(-1, keepdim=True).clamp_min(torch.finfo(cov.dtype).tiny)
        eye = torch.eye(cov.shape[-1], dtype=cov.dtype, device=cov.device)
        return torch.distributions.MultivariateNormal(
            self.mean, covariance_matrix=cov + jitter * scale.unsqueeze(-1) * eye
        )


@dataclass
class ConditionedGaussian:
    """Result of [`condition_gaussian`][eaip_torch.gaussian.condition_gaussian]: mean (..., d) and
    covariance (..., d, d)."""

    mean: torch.Tensor
    covariance: torch.Tensor


def _noise_matrix(noise_cov: torch.Tensor, m: int, name: str = "noise_cov") -> torch.Tensor:
    if noise_cov.dim() == 0:
        eye = torch.eye(m, dtype=noise_cov.dtype, device=noise_cov.device)
        return noise_cov * eye
    if noise_cov.shape[-1] == m and (noise_cov.dim() == 1 or noise_cov.shape[-2:] != (m, m)):
        return torch.diag_embed(noise_cov)
    if noise_cov.shape[-2:] == (m, m):
        return noise_cov
    raise ValueError(
        f"{name} must be a scalar, a vector (..., {m}) or a matrix (..., {m}, {m}), "
        f"got shape {tuple(noise_cov.shape)}"
    )


def _input_eps(value, dtype: torch.dtype) -> float:
    """The rounding unit of an input as given (a float32 array promoted to float64 keeps its
    float32 rounding), or of ``dtype`` where that is coarser or the input has none."""
    eps = float(torch.finfo(dtype).eps)
    given = getattr(value, "dtype", None)
    if isinstance(given, torch.dtype) and given.is_floating_point:
        return max(eps, float(torch.finfo(given).eps))
    if isinstance(given, np.dtype) and np.issubdtype(given, np.floating):
        return max(eps, float(np.finfo(given).eps))
    return eps


def _check_psd(x: torch.Tensor, name: str, what: str, eps: float) -> None:
    """A ValueError naming ``name`` where the symmetric parts of x (..., k, k), the matrices
    eq 14 uses, are not positive semi-definite beyond rounding: an eigenvalue below
    -1000 k eps max|x|, with eps the input's rounding unit (forming a PSD matrix of k terms
    per entry, and its eigenvalues, round by a few k eps max|x|: a wide margin)."""
    if x.numel() == 0:
        return
    x = x.detach()
    k = x.shape[-1]
    scale = float(x.abs().max())
    low = float(torch.linalg.eigvalsh(0.5 * (x + x.transpose(-1, -2))).min())
    if low < -1000.0 * k * eps * scale:
        raise ValueError(
            f"{name} must be positive semi-definite ({what}), got shape {tuple(x.shape)} with "
            f"an eigenvalue {low:.3g} (largest entry {scale:.3g})"
        )


def condition_gaussian(mean, cov, obs_matrix, obs, noise_cov) -> ConditionedGaussian:
    """Condition N(mean, cov) on obs = obs_matrix @ theta + eps, eps ~ N(0, noise_cov) (eq 14).

    Args:
        mean: (..., d); cov: (..., d, d), symmetric PSD (singular is fine).
        obs_matrix: (..., m, d); obs: (..., m).
        noise_cov: scalar, vector (..., m) of variances (>= 0), or matrix (..., m, m),
            symmetric PSD; must make A = H cov H^T + noise_cov positive definite.

    Leading batch dimensions broadcast. Returns the posterior mean and covariance. A cov or
    noise_cov whose symmetric part (the one used) is not PSD beyond rounding, or a negative
    variance, is a ValueError: it would give a posterior covariance with negative variances.
    """
    mean = check_finite(as_tensor(mean, "mean"), "mean")
    cov_arg = cov
    cov = check_finite(as_tensor(cov, "cov", dtype=mean.dtype), "cov")
    h = check_finite(as_tensor(obs_matrix, "obs_matrix", dtype=mean.dtype), "obs_matrix")
    y = check_finite(as_tensor(obs, "obs", dtype=mean.dtype), "obs")
    r = check_finite(as_tensor(noise_cov, "noise_cov", dtype=mean.dtype), "noise_cov")
    d = mean.shape[-1]
    if cov.dim() < 2 or cov.shape[-2:] != (d, d):
        raise ValueError(f"cov must have shape (..., {d}, {d}), got {tuple(cov.shape)}")
    if h.dim() < 2 or h.shape[-1] != d:
        raise ValueError(f"obs_matrix must have shape (..., m, {d}), got {tuple(h.shape)}")
    m = h.shape[-2]
    if y.shape[-1:] != (m,):
        raise ValueError(f"obs must have shape (..., {m}), got {tuple(y.shape)}")
    _check_psd(cov, "cov", "a covariance", _input_eps(cov_arg, mean.dtype))
    if r.dim() < 2 or r.shape[-2:] != (m, m):
        if bool((r < 0).any()):
            raise ValueError(
                f"noise_cov must hold variances >= 0, got shape {tuple(r.shape)} with minimum "
                f"{float(r.detach().min()):.3g}"
            )
        r = _noise_matrix(r, m)
    else:
        _check_psd(r, "noise_cov", "a noise covariance", _input_eps(noise_cov, mean.dtype))
    ht = h.transpose(-1, -2)
    cov_ht = cov @ ht  # (..., d, m)
    a = h @ cov_ht + r  # eq 13's A
    a = 0.5 * (a + a.transpose(-1, -2))
    chol, info = torch.linalg.cholesky_ex(a)
    if bool((info != 0).any()):
        raise ValueError(
            "H cov H^T + noise_cov is not positive definite; give noise_cov > 0 "
            "(a zero-noise observation of a singular prior has no unique posterior)"
        )
    resid = (y - (h @ mean.unsqueeze(-1)).squeeze(-1)).unsqueeze(-1)
    # K = cov H^T A^-1 via two triangular solves; never an explicit inverse
    gain_t = torch.cholesky_solve(cov_ht.transpose(-1, -2), chol)  # (..., m, d) = K^T
    gain = gain_t.transpose(-1, -2)
    post_mean = mean + (gain @ resid).squeeze(-1)
    eye = torch.eye(d, dtype=mean.dtype, device=mean.device)
    i_kh = eye - gain @ h
    post_cov = i_kh @ cov @ i_kh.transpose(-1, -2) + gain @ r @ gain_t  # Joseph form
    return ConditionedGaussian(post_mean, 0.5 * (post_cov + post_cov.transpose(-1, -2)))


def condition_latent(
    obs_factor: torch.Tensor, resid: torch.Tensor, noise_var: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Condition z ~ N(0, I_r) on resid = B z + eps, eps ~ N(0, diag(noise_var)).

    Args:
        obs_factor: B = H F, shape (..., m, r).
        resid: y - H mu, shape (..., m).
        noise_var: (..., m) positive variances (broadcastable), or one 0-dim variance.

    Returns (z_mean (..., r), chol (..., r, r)) with chol the Cholesky factor of the posterior
    precision C = I + B^T R^-1 B, so z | y ~ N(z_mean, C^-1). The posterior over theta is then
    N(mu + F z_mean, (F L^-T)(F L^-T)^T). The same algebra as every prediction's:
    `information` then `condition`.
    """
    noise_var = torch.as_tensor(noise_var, dtype=resid.dtype, device=resid.device)
    return _ev.condition(_ev.information(obs_factor, resid, noise_var))


def latent_factor(chol: torch.Tensor) -> torch.Tensor:
    """L^-T for a precision Cholesky factor L: the covariance factor of z | y."""
    eye = torch.eye(chol.shape[-1], dtype=chol.dtype, device=chol.device).expand_as(chol)
    return torch.linalg.solve_triangular(chol.transpose(-1, -2), eye, upper=True)


def log_marginal_likelihood(
    obs_factor: torch.Tensor, resid: torch.Tensor, noise_var: torch.Tensor
) -> torch.Tensor:
    """log N(resid; 0, B B^T + diag(noise_var)) for B (..., m, r), in O(m r^2).

    By the matrix determinant lemma and Woodbury, with C = I + B^T R^-1 B = L L^T:
    log det(B B^T + R) = log det C + sum log R, and
    resid^T (B B^T + R)^-1 resid = resid^T R^-1 resid - |L^-1 B^T R^-1 resid|^2
    (`log_evidence`, which also chooses every prediction's t*).
    """
    noise_var = torch.as_tensor(noise_var, dtype=resid.dtype, device=resid.device)
    return _ev.log_evidence(_ev.information(obs_factor, resid, noise_var))[0]
