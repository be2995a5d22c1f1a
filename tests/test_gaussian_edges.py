"""eaip_torch.gaussian's other paths against numpy: batches, the forms of the noise (scalar,
vector, matrix, one shared 0-dim variance), the posterior object's sample, variance and
distribution. Written to kill the mutants that survived the reference tests (see
`make mutation`)."""

import numpy as np
import pytest
import reference as ref
import torch

import eaip_torch as ep
from eaip_torch.gaussian import GaussianPosterior, latent_factor

F64 = torch.float64


def _rand(*shape, seed):
    return torch.randn(*shape, dtype=F64, generator=torch.Generator().manual_seed(seed))


def test_condition_gaussian_batches_and_noise_forms():
    b, d, m = 3, 4, 2
    fac = _rand(b, d, 2, seed=1)
    cov = fac @ fac.transpose(-1, -2)
    mean, h, y = _rand(b, d, seed=2), _rand(b, m, d, seed=3), _rand(b, m, seed=4)
    noise = _rand(b, m, seed=5).abs() + 0.2
    out = ep.condition_gaussian(mean, cov, h, y, noise)
    for i in range(b):
        want_m, want_c = ref.condition(
            mean[i].numpy(), cov[i].numpy(), h[i].numpy(), y[i].numpy(), np.diag(noise[i].numpy())
        )
        # measured <= 1.1e-15 absolute on values ~1
        np.testing.assert_allclose(out.mean[i].numpy(), want_m, rtol=0, atol=1e-14)
        np.testing.assert_allclose(out.covariance[i].numpy(), want_c, rtol=0, atol=1e-14)
    # a scalar, a vector and the diagonal matrix of one variance: the same posterior
    forms = [
        torch.tensor(0.3, dtype=F64),
        torch.full((m,), 0.3, dtype=F64),
        0.3 * torch.eye(m, dtype=F64),
    ]
    outs = [ep.condition_gaussian(mean[0], cov[0], h[0], y[0], r) for r in forms]
    for o in outs[1:]:
        torch.testing.assert_close(o.mean, outs[0].mean, rtol=0, atol=1e-15)
        torch.testing.assert_close(o.covariance, outs[0].covariance, rtol=0, atol=1e-15)
    # a full (correlated) noise matrix against numpy
    a = _rand(m, m, seed=6)
    r = a @ a.T + 0.1 * torch.eye(m, dtype=F64)
    o = ep.condition_gaussian(mean[0], cov[0], h[0], y[0], r)
    wm, wc = ref.condition(mean[0].numpy(), cov[0].numpy(), h[0].numpy(), y[0].numpy(), r.numpy())
    np.testing.assert_allclose(o.mean.numpy(), wm, rtol=0, atol=1e-14)
    np.testing.assert_allclose(o.covariance.numpy(), wc, rtol=0, atol=1e-14)
    # inputs given as lists are taken in the mean's dtype
    o = ep.condition_gaussian(mean[0], cov[0].tolist(), h[0].tolist(), y[0].tolist(), 0.3)
    torch.testing.assert_close(o.mean, outs[0].mean, rtol=0, atol=1e-15)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        ((np.zeros(3), np.zeros((2, 2)), np.zeros((1, 3)), np.zeros(1), 1.0), "cov"),
        ((np.zeros(3), np.eye(3), np.zeros((1, 2)), np.zeros(1), 1.0), "obs_matrix"),
        ((np.zeros(3), np.eye(3), np.zeros((2, 3)), np.zeros(3), 1.0), "obs must"),
        ((np.zeros(3), np.eye(3), np.zeros((2, 3)), np.zeros(2), np.ones(3)), "noise_cov"),
        ((np.zeros(3), np.zeros((3, 3)), np.zeros((2, 3)), np.zeros(2), 0.0), "positive"),
    ],
)
def test_condition_gaussian_rejects(args, match):
    with pytest.raises(ValueError, match=match):
        ep.condition_gaussian(*(torch.tensor(a, dtype=F64) for a in args))


def test_a_shared_scalar_noise_is_the_vector_of_it():
    """The 0-dim noise_var path (one variance for every row) against the per-row path."""
    rows, resid = _rand(2, 7, 3, seed=7), _rand(2, 7, seed=8)
    scalar, vector = torch.tensor(0.4, dtype=F64), torch.full((7,), 0.4, dtype=F64)
    zs, cs = ep.condition_latent(rows, resid, scalar)
    zv, cv = ep.condition_latent(rows, resid, vector)
    # measured <= 9e-16
    torch.testing.assert_close(zs, zv, rtol=0, atol=1e-14)
    torch.testing.assert_close(cs, cv, rtol=0, atol=1e-14)
    ls = ep.log_marginal_likelihood(rows, resid, scalar)
    lv = ep.log_marginal_likelihood(rows, resid, vector)
    torch.testing.assert_close(ls, lv, rtol=0, atol=1e-13)
    for i in range(2):
        want = ref.gaussian_logpdf(
            resid[i].numpy(), np.zeros(7), rows[i].numpy() @ rows[i].numpy().T + 0.4 * np.eye(7)
        )
        assert float(ls[i]) == pytest.approx(want, rel=1e-14)
    # the posterior of z is eq 14 on the prior N(0, I)
    for i in range(2):
        wm, wc = ref.condition(
            np.zeros(3), np.eye(3), rows[i].numpy(), resid[i].numpy(), 0.4 * np.eye(7)
        )
        f = latent_factor(cs[i])
        np.testing.assert_allclose(zs[i].numpy(), wm, rtol=0, atol=1e-14)
        np.testing.assert_allclose((f @ f.T).numpy(), wc, rtol=0, atol=1e-14)


def test_posterior_object_moments_samples_and_distribution():
    mean = _rand(2, 4, seed=9)
    factor = _rand(2, 4, 2, seed=10)  # rank 2 of 4: singular
    post = GaussianPosterior(mean, factor)
    cov = factor @ factor.transpose(-1, -2)
    torch.testing.assert_close(post.covariance_matrix, cov, rtol=0, atol=1e-15)
    torch.testing.assert_close(
        post.variance, torch.diagonal(cov, dim1=-2, dim2=-1), rtol=0, atol=1e-15
    )
    torch.testing.assert_close(post.stddev, post.variance.sqrt(), rtol=0, atol=0)
    g = torch.Generator().manual_seed(0)
    draws = post.sample(20000, generator=g)
    assert draws.shape == (20000, 2, 4)
    # Monte Carlo: the error of the mean is ~ sd / sqrt(20000) ~ 0.007 sd; 5 sigma allowed
    sd = post.stddev
    assert float(((draws.mean(0) - mean).abs() / sd).max()) < 5 / np.sqrt(20000)
    emp = torch.einsum("kbi,kbj->bij", draws - mean, draws - mean) / 20000
    assert float((emp - cov).abs().max()) < 0.05 * float(cov.abs().max())
    # draws lie in the span of the factor (the covariance is singular)
    resid = draws - mean
    proj = factor @ torch.linalg.pinv(factor)
    torch.testing.assert_close(torch.einsum("bij,kbj->kbi", proj, resid), resid, rtol=0, atol=1e-10)
    again = post.sample(20000, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(again, draws, rtol=0, atol=0)  # a seed reproduces the draws
    dist = post.to_distribution(jitter=1e-6)
    torch.testing.assert_close(dist.mean, mean, rtol=0, atol=0)
    jit = 1e-6 * post.variance.mean(-1)[:, None, None] * torch.eye(4, dtype=F64)
    torch.testing.assert_close(dist.covariance_matrix, cov + jit, rtol=1e-12, atol=1e-15)
