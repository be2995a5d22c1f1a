"""Environment likelihoods p(e | theta) (paper eq 16): the EaIP's extension point.

An environment likelihood is a torch module that models environment parameters e (k values,
e.g. the height of the object to cover) given the DMP parameters theta of a demonstration:

    e = h(theta) + eps,   eps ~ N(0, diag(noise_var)).

The model conditions on an observed e* as extra observation rows of eq 18-19. For a
nonlinear h it linearises, h(theta) ~ h(theta0) + J (theta - theta0); for a linear h that is
exact. Subclasses implement:

* :meth:`EnvironmentLikelihood.fit` ``(theta (S, d), env (S, k)) -> self``;
* :meth:`EnvironmentLikelihood.forward` ``theta (..., d) -> h(theta) (..., k)``;
* a ``noise_var`` tensor (k,) of variances;

and may override :meth:`EnvironmentLikelihood.linearize` (the default differentiates
``forward`` with ``torch.func.jacrev``).

All quantities are in the model's standardised coordinates: theta of per-DoF standardised
trajectories, e standardised per dimension over the training demonstrations, so the same
defaults work for pixels, metres or radians.
"""

from __future__ import annotations

import torch

from ._buffers import ResizableBuffers
from ._checks import check_positive


class EnvironmentLikelihood(ResizableBuffers):
    """Interface of p(e | theta) = N(e | h(theta), diag(noise_var))."""

    noise_var: torch.Tensor

    @property
    def config(self) -> dict:
        """Constructor arguments, so a saved model can rebuild its likelihood."""
        return {}

    def fit(self, theta: torch.Tensor, env: torch.Tensor) -> EnvironmentLikelihood:
        raise NotImplementedError

    def forward(self, theta: torch.Tensor) -> torch.Tensor:  # h(theta)
        raise NotImplementedError

    def linearize(self, theta0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(h(theta0) (..., k), J (..., k, d)) at linearisation points theta0 (..., d)."""
        flat = theta0.reshape(-1, theta0.shape[-1])
        jac = torch.func.vmap(torch.func.jacrev(lambda t: self(t.unsqueeze(0)).squeeze(0)))(flat)
        h0 = self(flat)
        return h0.reshape(*theta0.shape[:-1], -1), jac.reshape(*theta0.shape[:-1], *jac.shape[1:])


def _zscore(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    mean = x.mean(0)
    sd = x.std(0, unbiased=False)
    # components that never vary carry no information; a unit scale keeps them harmless
    sd = torch.where(sd > 1e-12 * (1 + mean.abs()), sd, torch.ones_like(sd))
    return mean, sd


class LinearEnvironmentLikelihood(EnvironmentLikelihood):
    """The paper's least-squares regression e = theta^T w_e + b (eq 16), made well posed.

    With S demonstrations and dim theta >> S, a raw pseudo-inverse interpolates the training
    environments exactly with huge weights and gives an inconsistent prior. Instead the fit is
    ridge regression on z-scored theta components (each parameter scaled by its spread across
    demonstrations), solved in its S x S dual form by Cholesky:

        beta = Z^T (Z Z^T + lambda I)^-1 e,   lambda = ridge * trace(Z Z^T) / S.

    ``noise_var`` (sigma_e^2 of eq 16) defaults to the mean squared leave-one-out residual of
    that regression, which is available in closed form; a fixed value may be given instead.
    """

    def __init__(
        self, ridge: float = 1e-2, noise_var: float | None = None, min_noise_var: float = 1e-4
    ) -> None:
        super().__init__()
        self.ridge = check_positive(ridge, "ridge")
        self.fixed_noise_var = None if noise_var is None else check_positive(noise_var, "noise_var")
        self.min_noise_var = check_positive(min_noise_var, "min_noise_var")
        for name in ("weight", "bias", "noise_var"):
            self.register_buffer(name, torch.empty(0, dtype=torch.float64))

    @property
    def config(self) -> dict:
        return {
            "ridge": self.ridge,
            "noise_var": self.fixed_noise_var,
            "min_noise_var": self.min_noise_var,
        }

    def fit(self, theta: torch.Tensor, env: torch.Tensor) -> LinearEnvironmentLikelihood:
        s = theta.shape[0]
        mu, sd = _zscore(theta)
        z = (theta - mu) / sd
        gram = z @ z.T  # (S, S)
        lam = self.ridge * torch.diagonal(gram).sum() / s + torch.finfo(theta.dtype).eps
        e_mean = env.mean(0)
        ec = env - e_mean
        chol = torch.linalg.cholesky(gram + lam * torch.eye(s, dtype=theta.dtype))
        alpha = torch.cholesky_solve(ec, chol)  # (S, k)
        beta = z.T @ alpha  # (d, k)
        weight = (beta / sd.unsqueeze(-1)).T  # (k, d) in theta coordinates
        self.weight = weight
        self.bias = e_mean - weight @ mu
        if self.fixed_noise_var is not None:
            nv = torch.full_like(e_mean, self.fixed_noise_var)
        else:
            # LOO residual of ridge: r_i / (1 - H_ii), H = G (G + lam I)^-1 = I - lam (G+lam I)^-1
            inv_diag = torch.cholesky_solve(torch.eye(s, dtype=theta.dtype), chol).diagonal()
            loo = (ec - gram @ alpha) / (lam * inv_diag).unsqueeze(-1)
            nv = (loo**2).mean(0)
        self.noise_var = nv.clamp_min(self.min_noise_var)
        return self

    def forward(self, theta: torch.Tensor) -> torch.Tensor:
        return theta @ self.weight.T + self.bias

    def linearize(self, theta0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        jac = self.weight.expand(*theta0.shape[:-1], *self.weight.shape)
        return self(theta0), jac
