import numpy as np
import pytest
import torch
from conftest import random_psd
from hypothesis import given, settings
from hypothesis import strategies as st

import eaip_torch as ep
from eaip_torch.gaussian import latent_factor


def numpy_eq14(mu, cov, h, y, r):
    """Eq 14 as printed, in float64 numpy, with a linear solve for A^-1."""
    a = h @ cov @ h.T + r
    k = cov @ h.T @ np.linalg.solve(a, np.eye(len(a)))
    return mu + k @ (y - h @ mu), cov - k @ h @ cov


def _problem(d, m, rank, seed):
    g = torch.Generator().manual_seed(seed)
    mu = torch.randn(d, dtype=torch.float64, generator=g)
    cov = random_psd(d, rank, g)
    h = torch.randn(m, d, dtype=torch.float64, generator=g)
    y = torch.randn(m, dtype=torch.float64, generator=g)
    return mu, cov, h, y


@pytest.mark.parametrize(("d", "m", "rank"), [(6, 3, 6), (20, 8, 4), (30, 40, 5)])
def test_condition_gaussian_matches_dense_reference(d, m, rank):
    mu, cov, h, y = _problem(d, m, rank, seed=d + m)
    noise = 0.3
    post = ep.condition_gaussian(mu, cov, h, y, noise)
    ref_mean, ref_cov = numpy_eq14(mu.numpy(), cov.numpy(), h.numpy(), y.numpy(), noise * np.eye(m))
    assert np.allclose(post.mean.numpy(), ref_mean, atol=1e-9)
    assert np.allclose(post.covariance.numpy(), ref_cov, atol=1e-9)


def test_noise_as_scalar_vector_or_matrix_agree():
    mu, cov, h, y = _problem(8, 5, 3, seed=1)
    v = torch.full((5,), 0.2, dtype=torch.float64)
    a = ep.condition_gaussian(mu, cov, h, y, 0.2)
    b = ep.condition_gaussian(mu, cov, h, y, v)
    c = ep.condition_gaussian(mu, cov, h, y, torch.diag(v))
    assert torch.allclose(a.mean, b.mean) and torch.allclose(a.mean, c.mean)
    assert torch.allclose(a.covariance, c.covariance)


def test_condition_gaussian_is_batched():
    mu, cov, h, y = _problem(7, 4, 3, seed=2)
    ys = torch.stack([y, 2 * y, -y])
    batched = ep.condition_gaussian(mu, cov, h, ys, 0.5)
    for i in range(3):
        single = ep.condition_gaussian(mu, cov, h, ys[i], 0.5)
        assert torch.allclose(batched.mean[i], single.mean)


def test_latent_form_equals_eq14_for_rank_deficient_prior():
    d, s, m = 40, 6, 25
    g = torch.Generator().manual_seed(3)
    f = torch.randn(d, s, dtype=torch.float64, generator=g)
    mu = torch.randn(d, dtype=torch.float64, generator=g)
    h = torch.randn(m, d, dtype=torch.float64, generator=g)
    y = torch.randn(m, dtype=torch.float64, generator=g)
    noise = torch.full((m,), 0.1, dtype=torch.float64)
    z_mean, chol = ep.condition_latent(h @ f, y - h @ mu, noise)
    fac = f @ latent_factor(chol)
    dense = ep.condition_gaussian(mu, f @ f.T, h, y, noise)
    assert torch.allclose(mu + f @ z_mean, dense.mean, atol=1e-10)
    assert torch.allclose(fac @ fac.T, dense.covariance, atol=1e-10)


def test_posterior_tends_to_prior_as_noise_grows():
    mu, cov, h, y = _problem(10, 6, 4, seed=4)
    post = ep.condition_gaussian(mu, cov, h, y, 1e12)
    assert torch.allclose(post.mean, mu, atol=1e-8)
    assert torch.allclose(post.covariance, cov, atol=1e-8)


def test_sequential_conditioning_equals_joint():
    mu, cov, h, y = _problem(12, 10, 5, seed=5)
    joint = ep.condition_gaussian(mu, cov, h, y, 0.25)
    first = ep.condition_gaussian(mu, cov, h[:4], y[:4], 0.25)
    second = ep.condition_gaussian(first.mean, first.covariance, h[4:], y[4:], 0.25)
    assert torch.allclose(second.mean, joint.mean, atol=1e-10)
    assert torch.allclose(second.covariance, joint.covariance, atol=1e-10)


def test_marginal_likelihood_matches_dense_gaussian():
    g = torch.Generator().manual_seed(6)
    b = torch.randn(9, 3, dtype=torch.float64, generator=g)
    r = torch.rand(9, dtype=torch.float64, generator=g) + 0.1
    x = torch.randn(9, dtype=torch.float64, generator=g)
    dense = torch.distributions.MultivariateNormal(
        torch.zeros(9, dtype=torch.float64), b @ b.T + torch.diag(r)
    )
    assert float(ep.log_marginal_likelihood(b, x, r)) == pytest.approx(float(dense.log_prob(x)))


def test_posterior_object_samples_match_its_covariance():
    g = torch.Generator().manual_seed(7)
    f = torch.randn(5, 2, dtype=torch.float64, generator=g)
    post = ep.GaussianPosterior(torch.zeros(5, dtype=torch.float64), f)
    draws = post.sample(20000, generator=g)
    emp = torch.cov(draws.T)
    assert torch.allclose(emp, post.covariance_matrix, atol=0.1 * post.variance.max())
    mvn = post.to_distribution()
    assert torch.allclose(mvn.covariance_matrix, post.covariance_matrix, atol=1e-6)


def test_bad_inputs_are_named():
    mu, cov, h, y = _problem(4, 2, 2, seed=8)
    with pytest.raises(ValueError, match="cov must have shape"):
        ep.condition_gaussian(mu, cov[:3], h, y, 1.0)
    with pytest.raises(ValueError, match="obs_matrix must have shape"):
        ep.condition_gaussian(mu, cov, h[:, :3], y, 1.0)
    with pytest.raises(ValueError, match="obs must have shape"):
        ep.condition_gaussian(mu, cov, h, y[:1], 1.0)
    with pytest.raises(ValueError, match="noise_cov must be"):
        ep.condition_gaussian(mu, cov, h, y, torch.ones(3))
    with pytest.raises(ValueError, match="NaN"):
        ep.condition_gaussian(mu, cov, h, y * float("nan"), 1.0)
    with pytest.raises(ValueError, match="positive definite"):
        ep.condition_gaussian(mu, torch.zeros(4, 4), h, y, 0.0)


@settings(max_examples=40, deadline=None)
@given(
    d=st.integers(2, 12),
    m=st.integers(1, 10),
    rank=st.integers(1, 12),
    log_noise=st.floats(-6, 3),
    seed=st.integers(0, 10_000),
)
def test_posterior_covariance_is_symmetric_psd(d, m, rank, log_noise, seed):
    mu, cov, h, y = _problem(d, m, min(rank, d), seed)
    cov = cov * 10 ** (seed % 7 - 3)  # any scale
    post = ep.condition_gaussian(mu, cov, h, y, 10.0**log_noise)
    c = post.covariance
    assert torch.equal(c, c.T)
    eig = torch.linalg.eigvalsh(c)
    assert float(eig.min()) >= -1e-9 * max(float(cov.diagonal().max()), 1e-300)
