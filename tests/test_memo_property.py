"""What predictions keep between calls changes no answer: a model that keeps its tables
(``keep_tables=True``, the default) predicts what the same model forming everything per call
(``keep_tables=False``) predicts, whatever the model, the input and its memory layout, and
whatever state of the environment likelihood the prediction reads."""

import copy

import torch

import eaip_torch as ep
from eaip_torch.environment import EnvironmentLikelihood, LinearEnvironmentLikelihood


def _demos(s: int, t: int, n: int, seed: int) -> torch.Tensor:
    """S smooth random movements (S, T, N): each DoF a random mix of a sine and a ramp."""
    g = torch.Generator().manual_seed(seed)
    x = torch.linspace(0, 1, t, dtype=torch.float64)[None, :, None]
    a, b = (torch.randn(s, 1, n, generator=g, dtype=torch.float64) for _ in range(2))
    return 10 * (a * torch.sin(3 * x) + b * x) + 0.1 * torch.randn(
        s, t, n, generator=g, dtype=torch.float64
    )


class _Shifted(EnvironmentLikelihood):
    """The linear regression plus an offset held in a plain attribute (not a buffer): a
    likelihood that declares no cache_key."""

    def __init__(self):
        super().__init__()
        self.inner = LinearEnvironmentLikelihood(noise_var=0.05)
        self.offset = 0.0

    @property
    def noise_var(self):
        return self.inner.noise_var

    def fit(self, theta, env):
        self.inner.fit(theta, env)
        return self

    def forward(self, theta):
        return self.inner(theta) + self.offset


def test_a_plain_attribute_of_the_likelihood_changed_after_fit_reaches_the_prediction():
    """h reads a plain attribute that changes after fit: the kept tables answer what the
    per-call maths answers for the likelihood as it is now, never the earlier state."""
    y = _demos(8, 40, 2, seed=1)
    env = torch.linspace(-1, 1, 8, dtype=torch.float64)[:, None]
    model = ep.EnvironmentAdaptiveIP([0], env_likelihood=_Shifted(), noise_var=0.01, n_basis=5)
    model.fit(y, env)
    obs, e = y[0, :15, :1], env[0]
    before = model.predict(obs, e).mean
    model.env_likelihood.offset = 1.0  # one standard deviation of e
    kept = model.predict(obs, e)
    per_call = copy.deepcopy(model)
    per_call.keep_tables = False
    fresh = per_call.predict(obs, e)
    assert float((fresh.mean - before).abs().max()) > 1e-3  # the offset does move it
    assert torch.equal(kept.t_star, fresh.t_star)
    scale = float(fresh.mean.abs().max())
    # the kept and per-call maths on the same state: measured 1e-15 of the largest value
    torch.testing.assert_close(kept.mean, fresh.mean, rtol=0, atol=1e-12 * scale)
    torch.testing.assert_close(kept.std, fresh.std, rtol=1e-12, atol=0)
