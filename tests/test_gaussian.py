import numpy as np
import pytest
import torch
from conftest import eq14_tol, random_psd, tol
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
    # eq 14 in two forms: eps (d + m) cond(A) of the mean's and Sigma's size (measured
    # <= 3.7e-12 absolute on values ~200: margin > 1e3)
    t = eq14_tol(cov, h, noise)
    sm, sc = np.abs(ref_mean).max(), float(cov.abs().max())
    np.testing.assert_allclose(post.mean.numpy(), ref_mean, rtol=0, atol=t * sm)
    np.testing.assert_allclose(post.covariance.numpy(), ref_cov, rtol=0, atol=t * sc)


def test_noise_as_scalar_vector_or_matrix_agree():
    mu, cov, h, y = _problem(8, 5, 3, seed=1)
    v = torch.full((5,), 0.2, dtype=torch.float64)
    a = ep.condition_gaussian(mu, cov, h, y, 0.2)
    b = ep.condition_gaussian(mu, cov, h, y, v)
    c = ep.condition_gaussian(mu, cov, h, y, torch.diag(v))
    t = eq14_tol(cov, h, 0.2)  # the same eq 14 (measured 0)
    sm, sc = float(a.mean.abs().max()), float(cov.abs().max())
    torch.testing.assert_close(b.mean, a.mean, rtol=0, atol=t * sm)
    torch.testing.assert_close(c.mean, a.mean, rtol=0, atol=t * sm)
    torch.testing.assert_close(c.covariance, a.covariance, rtol=0, atol=t * sc)


def test_condition_gaussian_is_batched():
    mu, cov, h, y = _problem(7, 4, 3, seed=2)
    ys = torch.stack([y, 2 * y, -y])
    batched = ep.condition_gaussian(mu, cov, h, ys, 0.5)
    for i in range(3):
        single = ep.condition_gaussian(mu, cov, h, ys[i], 0.5)
        t = eq14_tol(cov, h, 0.5) * float(single.mean.abs().max())  # (measured 0)
        torch.testing.assert_close(batched.mean[i], single.mean, rtol=0, atol=t)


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
    # the latent and the dense eq 14 (measured 4e-12 absolute on values ~3, 1.4e-15 on the
    # covariance: margin > 1e3)
    t = eq14_tol(f @ f.T, h, noise)
    sm, sc = float(dense.mean.abs().max()), float((f @ f.T).abs().max())
    torch.testing.assert_close(mu + f @ z_mean, dense.mean, rtol=0, atol=t * sm)
    torch.testing.assert_close(fac @ fac.T, dense.covariance, rtol=0, atol=t * sc)


def test_posterior_tends_to_prior_as_noise_grows():
    mu, cov, h, y = _problem(10, 6, 4, seed=4)
    post = ep.condition_gaussian(mu, cov, h, y, 1e12)
    # the update is Sigma H^T A^-1 (y - H mu) and Sigma H^T A^-1 H Sigma, A ~ 1e12 I: its
    # size, with a margin, plus eq 14's rounding (measured 1.7e-9 on the covariance: margin
    # 115 over the update, which is not rounding but the exact posterior)
    upd = float(
        (cov @ h.T @ h @ cov).abs().max() + (cov @ h.T).abs().max() * (y - h @ mu).abs().max()
    )
    atol = 100 * upd / 1e12 + eq14_tol(cov, h, 1e12) * float(cov.abs().max())
    torch.testing.assert_close(post.mean, mu, rtol=0, atol=atol)
    torch.testing.assert_close(post.covariance, cov, rtol=0, atol=atol)


def test_sequential_conditioning_equals_joint():
    mu, cov, h, y = _problem(12, 10, 5, seed=5)
    joint = ep.condition_gaussian(mu, cov, h, y, 0.25)
    first = ep.condition_gaussian(mu, cov, h[:4], y[:4], 0.25)
    second = ep.condition_gaussian(first.mean, first.covariance, h[4:], y[4:], 0.25)
    # eq 14 in one step or two: the worse of their bounds (measured 7.9e-14 absolute on
    # values ~2.5: margin > 1e3)
    t = max(eq14_tol(cov, h, 0.25), eq14_tol(first.covariance, h[4:], 0.25))
    sm, sc = float(joint.mean.abs().max()), float(cov.abs().max())
    torch.testing.assert_close(second.mean, joint.mean, rtol=0, atol=t * sm)
    torch.testing.assert_close(second.covariance, joint.covariance, rtol=0, atol=t * sc)


def test_marginal_likelihood_matches_dense_gaussian():
    g = torch.Generator().manual_seed(6)
    b = torch.randn(9, 3, dtype=torch.float64, generator=g)
    r = torch.rand(9, dtype=torch.float64, generator=g) + 0.1
    x = torch.randn(9, dtype=torch.float64, generator=g)
    dense = torch.distributions.MultivariateNormal(
        torch.zeros(9, dtype=torch.float64), b @ b.T + torch.diag(r)
    )
    # a solve and a log det of order 9 (measured 2e-16 relative: margin > 1e4)
    rel = tol(torch.float64, size=9, cond=b @ b.T + torch.diag(r))
    assert float(ep.log_marginal_likelihood(b, x, r)) == pytest.approx(
        float(dense.log_prob(x)), rel=rel
    )


def test_posterior_object_samples_match_its_covariance():
    g = torch.Generator().manual_seed(7)
    f = torch.randn(5, 2, dtype=torch.float64, generator=g)
    post = ep.GaussianPosterior(torch.zeros(5, dtype=torch.float64), f)
    n = 20000
    draws = post.sample(n, generator=g)
    emp = torch.cov(draws.T)
    # Monte Carlo: a sample covariance's entry has the standard error
    # sqrt((S_ii S_jj + S_ij^2) / n); every entry within six of them (measured 0.87)
    cov = post.covariance_matrix
    se = ((cov.diagonal()[:, None] * cov.diagonal()[None, :] + cov.square()) / n).sqrt()
    assert bool(((emp - cov).abs() <= 6 * se).all())
    mvn = post.to_distribution()
    # the documented jitter, 1e-9 of the mean variance on the diagonal; F F^T and L L^T of
    # order 5 round to eps 5 of the values (measured 0)
    cov = post.covariance_matrix
    want = cov + 1e-9 * post.variance.mean() * torch.eye(5, dtype=torch.float64)
    atol = tol(torch.float64, size=5) * float(cov.abs().max())
    torch.testing.assert_close(mvn.covariance_matrix, want, rtol=0, atol=atol)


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
    # PSD within eq 14's rounding: eps (d + m) cond(A) of the prior's scale (measured at most
    # 7.6e-15 of it over 6000 draws, against a bound of at least 7e-14)
    bound = eq14_tol(cov, h, 10.0**log_noise) * max(float(cov.diagonal().max()), 1e-300)
    assert float(eig.min()) >= -bound
