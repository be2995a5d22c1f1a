"""Writing your own environment likelihood p(e | theta) and plugging it into an EaIP.

    python examples/own_environment_likelihood.py

An environment likelihood is a torch module with ``fit(theta, env)``, ``forward(theta)`` (the
mean h(theta), batched), a ``noise_var`` buffer and a ``config`` (see
:mod:`eaip_torch.environment`). Here h is quadratic along the direction of theta that best
predicts e (found by least squares in ``fit``), on the toy study with a nonlinear relation
between the object's size and the motion (``eaip_torch.data.toy_nonlinear``). The EaIP
linearises a nonlinear h at the current posterior mean (``env_iterations`` Gauss-Newton steps).
The script prints the held-out DTW error of the linear default and of this likelihood. On this
data the quadratic one does worse (we measured 355 px against 253 px): a likelihood of your own
is worth its place only after such a comparison on held-out demonstrations.
"""

from __future__ import annotations

import torch

import eaip_torch as ep
from eaip_torch.data.toy_nonlinear import toy_nonlinear_experiment_data


@ep.register_likelihood  # so that EnvironmentAdaptiveIP.load can rebuild it from a saved model
class QuadraticLikelihood(ep.EnvironmentLikelihood):
    """e = a + b s + c s^2 + eps, s = theta . u, with u the least-squares direction for e."""

    def __init__(self, ridge: float = 1e-2, noise_var: float | None = None):
        super().__init__()
        self.ridge, self.fixed_noise_var = ridge, noise_var
        for name in ("direction", "coef", "noise_var"):  # resized when a model is loaded
            self.register_buffer(name, torch.empty(0, dtype=torch.float64))

    @property
    def config(self) -> dict:  # JSON-able constructor arguments: save/load rebuilds it
        return {"ridge": self.ridge, "noise_var": self.fixed_noise_var}

    def fit(self, theta, env):
        theta, env = self.check_pairs(theta, env)  # (S, d), (S, k), validated
        gram = theta @ theta.T + self.ridge * torch.eye(theta.shape[0], dtype=theta.dtype)
        u = theta.T @ torch.linalg.solve(gram, env[:, :1])  # (d, 1), ridge in its dual form
        self.direction = u[:, 0] / u.norm()
        basis = self._basis(theta)  # (S, 3)
        self.coef = torch.linalg.lstsq(basis, env).solution  # (3, k)
        resid = env - basis @ self.coef
        fixed = self.fixed_noise_var
        var = resid.var(0) if fixed is None else torch.full_like(env[0], fixed)
        self.noise_var = var.clamp_min(1e-6)
        return self

    def _basis(self, theta):
        s = theta @ self.direction
        return torch.stack([torch.ones_like(s), s, s * s], dim=-1)

    def forward(self, theta):  # (..., d) -> (..., k); differentiated by torch.func
        return self._basis(theta) @ self.coef


def main() -> dict:
    data = toy_nonlinear_experiment_data(observe="partial")
    obs, _ = data.test.observe(60, data.observed_dofs)
    errors = {}
    for name, kwargs in {
        "linear (default)": {},
        "quadratic (ours)": {"env_likelihood": QuadraticLikelihood(), "env_iterations": 5},
    }.items():
        model = ep.EnvironmentAdaptiveIP(observed_dofs=data.observed_dofs, **kwargs)
        model.fit(data.train.demos, data.train.env, lengths=data.train.lengths)
        pred = model.predict(obs, env=data.test.env)
        errors[name] = float(ep.dtw_distance(pred.mean, data.test.demos).mean())
    print(", ".join(f"{k}: DTW {v:.0f} px" for k, v in errors.items()))
    return errors


if __name__ == "__main__":
    main()
