"""The environment regression of eq 16 (LinearEnvironmentLikelihood) against explicit numpy
ridge solves and explicit leave-one-out refits (tests/reference.py)."""

import numpy as np
import pytest
import reference as ref
import torch
from conftest import tol

from eaip_torch import LinearEnvironmentLikelihood
from eaip_torch.environment import EnvironmentLikelihood

# (S, d, k): d > S and d < S, and S = d (the last S that takes the S x S dual form)
CASES = [(30, 42, 1), (15, 63, 2), (8, 5, 1), (40, 6, 3), (6, 6, 2)]


def _data(s, d, k, seed):
    g = np.random.default_rng(seed)
    theta = g.normal(size=(s, d)) * g.uniform(0.1, 10.0, size=d) + g.normal(size=d)
    env = theta[:, :3] @ g.normal(size=(3, k)) + 0.3 * g.normal(size=(s, k)) + 5.0
    return theta, env


def _lam(z, ridge):
    """The documented regulariser: ridge * trace(Z Z^T) / S on z-scored theta."""
    return ridge * np.trace(z @ z.T) / z.shape[0]


def _ridge_tol(z, lam):
    """The ridge solve's relative rounding, primal or dual: Grams of S + d terms, solved
    with the centred Z's normal matrix plus lam I, of condition number
    (s_max^2 + lam) / (s_min^2 + lam)."""
    sv = np.linalg.svd(z - z.mean(0), compute_uv=False)
    cond = (sv[0] ** 2 + lam) / (sv[-1] ** 2 + lam)
    return tol(torch.float64, size=sum(z.shape), cond=cond)


@pytest.mark.parametrize(("s", "d", "k"), CASES)
@pytest.mark.parametrize("ridge", [1e-2, 0.3])
def test_weights_are_ridge_on_zscored_theta(s, d, k, ridge):
    theta, env = _data(s, d, k, seed=s + d)
    lik = LinearEnvironmentLikelihood(ridge=ridge).fit(torch.tensor(theta), torch.tensor(env))
    z, mean, sd = ref.zscore_columns(theta)
    beta, b = ref.ridge_fit(z, env, _lam(z, ridge))
    weight = (beta / sd[:, None]).T  # back to theta's units: e = theta W^T + bias
    bias = b - weight @ mean
    # dual Cholesky against the primal numpy solve (measured <= 3e-14 relative: margin >
    # 500); the bias b - W mean cancels, so relative to |W| |mean| + |b|
    t = _ridge_tol(z, _lam(z, ridge))
    np.testing.assert_allclose(lik.weight.numpy(), weight, rtol=0, atol=t * abs(weight).max())
    bias_terms = abs(b) + abs(weight) @ abs(mean)
    np.testing.assert_allclose(lik.bias.numpy(), bias, rtol=0, atol=t * bias_terms.max())
    got = lik(torch.tensor(theta[:3])).numpy()
    # theta W^T + bias cancels: relative to |theta| |W|^T + |bias| (measured 1.2e-12 of
    # the result, 4.5e-16 of those)
    terms = abs(theta[:3]) @ abs(weight).T + abs(bias) + bias_terms
    np.testing.assert_allclose(got, theta[:3] @ weight.T + bias, rtol=0, atol=t * terms.max())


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
    # The closed form against S refits: a residual e - z beta rounds to the ridge solve's
    # error of |e|, and its square's mean doubles that relative to the residual's size
    # (measured <= 4e-14 relative: margin > 1e3). The mean squared training residual (no
    # leave-one-out correction) is 1.3x-280x smaller.
    z, _, _ = ref.zscore_columns(theta)
    ec2 = ((env - env.mean(0)) ** 2).mean(0)
    rel = 2 * _ridge_tol(z, _lam(z, ridge)) * float(np.sqrt(ec2 / want).max())
    np.testing.assert_allclose(lik.noise_var.numpy(), want, rtol=rel)


def test_fixed_and_floored_noise_var():
    theta, env = _data(12, 4, 1, seed=1)
    fixed = LinearEnvironmentLikelihood(noise_var=0.25).fit(torch.tensor(theta), torch.tensor(env))
    assert fixed.noise_var.tolist() == [0.25]
    # a noise-free linear relation: the LOO error is ~0 and the floor applies
    exact = theta @ np.arange(1.0, 5.0)
    floored = LinearEnvironmentLikelihood(ridge=1e-8, min_noise_var=1e-3)
    floored.fit(torch.tensor(theta), torch.tensor(exact[:, None]))
    assert floored.noise_var.tolist() == [1e-3]


def test_noise_var_none_means_the_leave_one_out_estimate():
    theta, env = _data(12, 4, 1, seed=1)
    loo = LinearEnvironmentLikelihood(noise_var="loo").fit(torch.tensor(theta), torch.tensor(env))
    none = LinearEnvironmentLikelihood(noise_var=None)
    assert none.config["noise_var"] == "loo"
    none.fit(torch.tensor(theta), torch.tensor(env))
    assert torch.equal(none.noise_var, loo.noise_var)


def test_components_that_vary_less_than_1e_12_of_their_size_count_as_constant():
    """The z-scoring's rule: a component whose spread (the population standard deviation)
    is at most 1e-12 (1 + |mean|) keeps scale 1, so it adds (almost) nothing; one just above
    is scaled to unit spread like any other and gets its full share of the weights."""
    g = np.random.default_rng(7)
    sign = np.array([1.0, -1.0, 1.0, -1.0])  # population sd of m + a * sign is a, exactly
    cols = {  # (mean, spread) -> constant?
        (0.0, 0.9e-12): True,  # the sample sd (ddof 1) would be 1.04e-12: above the bound
        (0.0, 1.0e-12): True,  # exactly at the bound
        (1.0, 1.5e-12): True,  # below 1e-12 (1 + 1)
        (0.0, 1.5e-12): False,  # above 1e-12 (1 + 0)
    }
    tiny = np.stack([m + a * sign for m, a in cols], 1)
    theta = np.concatenate([g.normal(size=(4, 3)), tiny], 1)
    env = g.normal(size=(4, 1))
    lik = LinearEnvironmentLikelihood(ridge=0.1, noise_var=0.1)
    lik.fit(torch.tensor(theta), torch.tensor(env))
    mean, sd = theta.mean(0), theta.std(0)
    const = np.array([False] * 3 + list(cols.values()))
    sd = np.where(const, 1.0, sd)
    beta, _ = ref.ridge_fit((theta - mean) / sd, env, _lam((theta - mean) / sd, 0.1))
    weight = (beta / sd[:, None]).T
    got = lik.weight.numpy()
    # the rule decides a weight's size, not rounding: a constant-treated column keeps scale
    # 1, so its weight is of the order of its spread (<= 1.5e-12) times an ordinary column's
    # (measured 0.016 of that), a scaled one's of an ordinary one's over its spread
    # (measured 0.016 of that too); each checked with 1e6 of room
    spread, ordinary = 1.5e-12, np.abs(got[0, :3]).max()
    assert np.abs(got[0, const]).max() < 1e6 * spread * ordinary
    assert abs(got[0, -1]) > ordinary / (1e6 * spread) and not const[-1]
    # the dual Cholesky against the primal solve, per column as the weights span 1e-12 to
    # 1e11 (measured 4e-14 relative: margin 165)
    z = (theta - mean) / sd
    np.testing.assert_allclose(got, weight, rtol=_ridge_tol(z, _lam(z, 0.1)))


def test_training_pairs_are_float64_and_a_vector_env_is_one_column():
    theta = np.random.default_rng(0).normal(size=(5, 3))
    env32 = torch.arange(5, dtype=torch.float32)
    th, e = EnvironmentLikelihood.check_pairs(theta.astype(np.float32), env32)
    assert th.dtype == torch.float64 and e.dtype == torch.float64
    assert e.shape == (5, 1) and e[:, 0].tolist() == [0.0, 1.0, 2.0, 3.0, 4.0]
    th, e = EnvironmentLikelihood.check_pairs(theta[:, :1], env32[:, None])  # d = 1 is fine
    assert th.shape == (5, 1) and e.shape == (5, 1)
    # a float32 env with float64 theta fits as float64 (the Cholesky solve needs one dtype)
    lik = LinearEnvironmentLikelihood(noise_var=0.1).fit(torch.tensor(theta), env32)
    want = LinearEnvironmentLikelihood(noise_var=0.1).fit(torch.tensor(theta), env32.double())
    assert torch.equal(lik.weight, want.weight) and lik.bias.dtype == torch.float64
    for bad in (theta[0], theta[:1], theta[None]):  # (d,), S = 1, (1, S, d)
        with pytest.raises(ValueError, match=r"theta must have shape \(S, d\) with S >= 2"):
            EnvironmentLikelihood.check_pairs(bad, np.zeros(len(bad)))
    with pytest.raises(ValueError, match=r"env must have shape \(5, k\)"):
        EnvironmentLikelihood.check_pairs(theta, np.zeros((1, 5)))


def test_an_unfitted_linear_likelihood_is_empty_and_reloads_a_fitted_one():
    fresh = LinearEnvironmentLikelihood()
    for name in ("weight", "bias", "noise_var"):  # empty float64 buffers, resized on load
        buf = getattr(fresh, name)
        assert buf.shape == (0,) and buf.dtype == torch.float64
    theta, env = _data(8, 5, 2, seed=3)
    lik = LinearEnvironmentLikelihood(noise_var=0.1).fit(torch.tensor(theta), torch.tensor(env))
    fresh.load_state_dict(lik.state_dict())
    assert torch.equal(fresh(torch.tensor(theta)), lik(torch.tensor(theta)))
    assert torch.equal(fresh.noise_var, lik.noise_var)
