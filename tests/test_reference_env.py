"""The environment regression of eq 16 (LinearEnvironmentLikelihood) against explicit numpy
ridge solves and explicit leave-one-out refits (tests/reference.py)."""

import numpy as np
import pytest
import reference as ref
import torch

from eaip_torch import LinearEnvironmentLikelihood

CASES = [(30, 42, 1), (15, 63, 2), (8, 5, 1), (40, 6, 3)]  # (S, d, k): d > S and d < S


def _data(s, d, k, seed):
    g = np.random.default_rng(seed)
    theta = g.normal(size=(s, d)) * g.uniform(0.1, 10.0, size=d) + g.normal(size=d)
    env = theta[:, :3] @ g.normal(size=(3, k)) + 0.3 * g.normal(size=(s, k)) + 5.0
    return theta, env


def _lam(z, ridge):
    """The documented regulariser: ridge * trace(Z Z^T) / S on z-scored theta."""
    return ridge * np.trace(z @ z.T) / z.shape[0]


@pytest.mark.parametrize(("s", "d", "k"), CASES)
@pytest.mark.parametrize("ridge", [1e-2, 0.3])
def test_weights_are_ridge_on_zscored_theta(s, d, k, ridge):
    theta, env = _data(s, d, k, seed=s + d)
    lik = LinearEnvironmentLikelihood(ridge=ridge).fit(torch.tensor(theta), torch.tensor(env))
    z, mean, sd = ref.zscore_columns(theta)
    beta, b = ref.ridge_fit(z, env, _lam(z, ridge))
    weight = (beta / sd[:, None]).T  # back to theta's units: e = theta W^T + bias
    bias = b - weight @ mean
    # measured <= 3e-14 relative (dual Cholesky against the primal numpy solve)
    np.testing.assert_allclose(lik.weight.numpy(), weight, rtol=0, atol=3e-13 * abs(weight).max())
    np.testing.assert_allclose(lik.bias.numpy(), bias, rtol=0, atol=3e-13 * abs(bias).max())
    got = lik(torch.tensor(theta[:3])).numpy()
    # measured 1.2e-12 relative (cancellation in theta W^T + bias)
    np.testing.assert_allclose(got, theta[:3] @ weight.T + bias, rtol=1e-11)


def _explicit_loo(theta, env, ridge):
    """Mean squared residual of S explicit refits, each leaving one demonstration out and
    solving the ridge normal equations again on the other S - 1.

    The convention is the package's: the z-scoring, lambda and the intercept (the mean of
    all S environments) are those of the full set; only the slope is refitted. Refitting
    the intercept as well gives 1.2x-5x larger errors on these data (0.042 -> 0.048 on the
    toy study): reported to the lead, not changed here."""
    z, _, _ = ref.zscore_columns(theta)
    lam = _lam(z, ridge)
    ec = env - env.mean(0)
    res = []
    for i in range(len(z)):
        keep = np.arange(len(z)) != i
        zk = z[keep]
        beta = np.linalg.solve(zk.T @ zk + lam * np.eye(z.shape[1]), zk.T @ ec[keep])
        res.append(ec[i] - z[i] @ beta)
    return (np.array(res) ** 2).mean(0)


@pytest.mark.parametrize(("s", "d", "k"), CASES)
@pytest.mark.parametrize("ridge", [1e-2, 0.3])
def test_noise_var_is_the_leave_one_out_error(s, d, k, ridge):
    theta, env = _data(s, d, k, seed=s + d)
    lik = LinearEnvironmentLikelihood(ridge=ridge, min_noise_var=1e-12)
    lik.fit(torch.tensor(theta), torch.tensor(env))
    want = _explicit_loo(theta, env, ridge)
    # measured <= 4e-14 relative (the closed form against S refits). The mean squared
    # training residual (no leave-one-out correction) is 1.3x-280x smaller.
    np.testing.assert_allclose(lik.noise_var.numpy(), want, rtol=4e-13)


def test_fixed_and_floored_noise_var():
    theta, env = _data(12, 4, 1, seed=1)
    fixed = LinearEnvironmentLikelihood(noise_var=0.25).fit(torch.tensor(theta), torch.tensor(env))
    assert fixed.noise_var.tolist() == [0.25]
    # a noise-free linear relation: the LOO error is ~0 and the floor applies
    exact = theta @ np.arange(1.0, 5.0)
    floored = LinearEnvironmentLikelihood(ridge=1e-8, min_noise_var=1e-3)
    floored.fit(torch.tensor(theta), torch.tensor(exact[:, None]))
    assert floored.noise_var.tolist() == [1e-3]
