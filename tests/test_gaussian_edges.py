"""eaip_torch.gaussian's other paths against numpy: batches, the forms of the noise (scalar,
vector, matrix, one shared 0-dim variance), the posterior object's sample, variance and
distribution. Written to kill the mutants that survived the reference tests (see
`make mutation`)."""

import numpy as np
import pytest
import reference as ref
import torch
from conftest import eq14_tol, tol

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
        # eq 14 in two forms, relative to the mean's and to Sigma's size (measured <= 1.1e-15
        # absolute on values ~1: margin > 4e3)
        t = eq14_tol(cov[i], h[i], noise[i])
        sm, sc = np.abs(want_m).max(), float(cov[i].abs().max())
        np.testing.assert_allclose(out.mean[i].numpy(), want_m, rtol=0, atol=t * sm)
        np.testing.assert_allclose(out.covariance[i].numpy(), want_c, rtol=0, atol=t * sc)
    # a scalar, a vector and the diagonal matrix of one variance: the same posterior
    forms = [
        torch.tensor(0.3, dtype=F64),
        torch.full((m,), 0.3, dtype=F64),
        0.3 * torch.eye(m, dtype=F64),
    ]
    outs = [ep.condition_gaussian(mean[0], cov[0], h[0], y[0], r) for r in forms]
    t = eq14_tol(cov[0], h[0], 0.3)  # the same sums, maybe in another order (measured 0)
    sm, sc = float(outs[0].mean.abs().max()), float(cov[0].abs().max())
    for o in outs[1:]:
        torch.testing.assert_close(o.mean, outs[0].mean, rtol=0, atol=t * sm)
        torch.testing.assert_close(o.covariance, outs[0].covariance, rtol=0, atol=t * sc)
    # a full (correlated) noise matrix against numpy
    a = _rand(m, m, seed=6)
    r = a @ a.T + 0.1 * torch.eye(m, dtype=F64)
    o = ep.condition_gaussian(mean[0], cov[0], h[0], y[0], r)
    wm, wc = ref.condition(mean[0].numpy(), cov[0].numpy(), h[0].numpy(), y[0].numpy(), r.numpy())
    t_r = eq14_tol(cov[0], h[0], r)  # (measured 4.4e-16 absolute: margin > 2e3)
    np.testing.assert_allclose(o.mean.numpy(), wm, rtol=0, atol=t_r * np.abs(wm).max())
    np.testing.assert_allclose(o.covariance.numpy(), wc, rtol=0, atol=t_r * sc)
    # inputs given as lists are taken in the mean's dtype
    o = ep.condition_gaussian(mean[0], cov[0].tolist(), h[0].tolist(), y[0].tolist(), 0.3)
    torch.testing.assert_close(o.mean, outs[0].mean, rtol=0, atol=t * sm)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        ((np.zeros(3), np.zeros((2, 2)), np.zeros((1, 3)), np.zeros(1), 1.0), "cov"),
        ((np.zeros(3), np.eye(3), np.zeros((1, 2)), np.zeros(1), 1.0), "obs_matrix"),
        ((np.zeros(3), np.eye(3), np.zeros((2, 3)), np.zeros(3), 1.0), "obs must"),
        ((np.zeros(3), np.eye(3), np.zeros((2, 3)), np.zeros(2), np.ones(3)), "noise_cov"),
        ((np.zeros(3), np.zeros((3, 3)), np.zeros((2, 3)), np.zeros(2), 0.0), "positive"),
        # a negative variance with a prior wide enough that A is still positive definite: it
        # gave a posterior covariance with a negative variance
        ((np.zeros(1), 2.4 * np.eye(1), np.ones((1, 1)), np.ones(1), -1.0), r"noise_cov .*>= 0"),
        ((np.zeros(2), np.eye(2), np.eye(2), np.ones(2), np.array([0.1, -0.5])), "noise_cov"),
        # an indefinite noise matrix or prior covariance (eigenvalues 3 and -1)
        (
            (np.zeros(2), 9 * np.eye(2), np.eye(2), np.ones(2), np.array([[1.0, 2.0], [2.0, 1.0]])),
            r"noise_cov must be positive semi-definite .*eigenvalue -1",
        ),
        (
            (np.zeros(2), np.array([[1.0, 2.0], [2.0, 1.0]]), np.eye(2), np.ones(2), 10.0),
            r"cov must be positive semi-definite .*eigenvalue -1",
        ),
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
    # eq 14 on z ~ N(0, I_3) from 7 rows, in two forms: eps (7 + 3) cond(A) relative to the
    # values (measured <= 9e-16 absolute on values ~1: margin > 1e4)
    t = max(eq14_tol(np.eye(3), rows[i], 0.4) for i in range(2))
    torch.testing.assert_close(zs, zv, rtol=0, atol=t * float(zs.abs().max()))
    torch.testing.assert_close(cs, cv, rtol=0, atol=t * float(cs.abs().max()))
    ls = ep.log_marginal_likelihood(rows, resid, scalar)
    lv = ep.log_marginal_likelihood(rows, resid, vector)
    torch.testing.assert_close(ls, lv, rtol=0, atol=t * float(ls.abs().max()))  # (measured 0)
    for i in range(2):
        want = ref.gaussian_logpdf(
            resid[i].numpy(), np.zeros(7), rows[i].numpy() @ rows[i].numpy().T + 0.4 * np.eye(7)
        )
        # (measured 6.9e-16 relative: margin > 1e4)
        assert float(ls[i]) == pytest.approx(want, rel=t)
    # the posterior of z is eq 14 on the prior N(0, I)
    for i in range(2):
        wm, wc = ref.condition(
            np.zeros(3), np.eye(3), rows[i].numpy(), resid[i].numpy(), 0.4 * np.eye(7)
        )
        f = latent_factor(cs[i])
        # (measured <= 1.2e-15 absolute on values ~0.5 and ~1: margin > 2e3)
        np.testing.assert_allclose(zs[i].numpy(), wm, rtol=0, atol=t * np.abs(wm).max())
        np.testing.assert_allclose((f @ f.T).numpy(), wc, rtol=0, atol=t)


def test_posterior_object_moments_samples_and_distribution():
    mean = _rand(2, 4, seed=9)
    factor = _rand(2, 4, 2, seed=10)  # rank 2 of 4: singular
    post = GaussianPosterior(mean, factor)
    cov = factor @ factor.transpose(-1, -2)
    # the same sums of 2 products each, maybe in another order (measured 0)
    t = tol(F64, size=2) * float(cov.abs().max())
    torch.testing.assert_close(post.covariance_matrix, cov, rtol=0, atol=t)
    torch.testing.assert_close(post.variance, torch.diagonal(cov, dim1=-2, dim2=-1), rtol=0, atol=t)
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
    # the pseudo-inverse of a 4 x 2 factor, to eps 4 cond(F) (measured 3.6e-15 absolute on
    # values ~10: margin > 800)
    t = tol(F64, size=4, cond=factor) * float(resid.abs().max())
    torch.testing.assert_close(torch.einsum("bij,kbj->kbi", proj, resid), resid, rtol=0, atol=t)
    again = post.sample(20000, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(again, draws, rtol=0, atol=0)  # a seed reproduces the draws
    dist = post.to_distribution(jitter=1e-6)
    torch.testing.assert_close(dist.mean, mean, rtol=0, atol=0)
    jit = 1e-6 * post.variance.mean(-1)[:, None, None] * torch.eye(4, dtype=F64)
    # L L^T of its Cholesky factor: backward stable, eps 4 of the matrix's size (measured 0)
    t = tol(F64, size=4) * float(cov.abs().max())
    torch.testing.assert_close(dist.covariance_matrix, cov + jit, rtol=0, atol=t)


# --- added for the mutants that survived the tests above (issue 15, part 4) -------------------


def _sym(a):
    return 0.5 * (a + a.T)


def test_batched_noise_matrices_and_their_symmetric_part():
    """A batch of full noise matrices (..., m, m), each symmetric only to 1e-8 (as a matrix
    formed in float32 and cast is): the posterior of each item is eq 14 with the symmetric part
    of its noise (A is symmetrised before its Cholesky factor is taken), and the batched
    posterior covariance is exactly symmetric (symmetrised last)."""
    b, d, m = 3, 4, 2
    fac = _rand(b, d, 2, seed=11)
    cov = fac @ fac.transpose(-1, -2)
    mean, h, y = _rand(b, d, seed=12), _rand(b, m, d, seed=13), _rand(b, m, seed=14)
    a = _rand(b, m, m, seed=15)
    noise = a @ a.transpose(-1, -2) + 0.1 * torch.eye(m, dtype=F64) + 1e-8 * _rand(b, m, m, seed=16)
    out = ep.condition_gaussian(mean, cov, h, y, noise)
    assert out.mean.shape == (b, d) and out.covariance.shape == (b, d, d)
    assert torch.equal(out.covariance, out.covariance.transpose(-1, -2))
    for i in range(b):
        wm, wc = ref.condition(
            mean[i].numpy(), cov[i].numpy(), h[i].numpy(), y[i].numpy(), _sym(noise[i].numpy())
        )
        # (measured <= 3.1e-15 on values ~2: margin > 1e3); eq 14 with the unsymmetrised
        # noise differs by 7e-10 to 3e-9, above these bounds (<= 4e-11 here)
        t = eq14_tol(cov[i], h[i], _sym(noise[i].numpy()))
        sm, sc = np.abs(wm).max(), float(cov[i].abs().max())
        np.testing.assert_allclose(out.mean[i].numpy(), wm, rtol=0, atol=t * sm)
        np.testing.assert_allclose(out.covariance[i].numpy(), wc, rtol=0, atol=t * sc)


def test_inputs_in_float32_are_taken_in_float64():
    """cov, obs_matrix, obs and noise_cov given as float32 tensors: the float64 posterior of
    the same (exactly promoted) values, as the float64 mean sets the dtype."""
    d, m = 4, 3
    fac = _rand(d, 2, seed=17)
    mean, h, y = _rand(d, seed=18), _rand(m, d, seed=19), _rand(m, seed=20)
    cov32, h32, y32 = (fac @ fac.T).float(), h.float(), y.float()
    for noise32 in (torch.tensor(0.3).float(), torch.tensor([0.3, 0.5, 0.2]).float()):
        out = ep.condition_gaussian(mean, cov32, h32, y32, noise32)
        assert out.mean.dtype == F64 and out.covariance.dtype == F64
        r = np.diag(np.broadcast_to(noise32.double().numpy(), (m,)))
        wm, wc = ref.condition(
            mean.numpy(), cov32.double().numpy(), h32.double().numpy(), y32.double().numpy(), r
        )
        # float64 throughout (measured <= 2.7e-15 on values ~0.5: margin > 1e3); a float32
        # step would err by ~1e-7
        t = eq14_tol(cov32.double(), h32.double(), r)
        sm, sc = np.abs(wm).max(), float(cov32.abs().max())
        np.testing.assert_allclose(out.mean.numpy(), wm, rtol=0, atol=t * sm)
        np.testing.assert_allclose(out.covariance.numpy(), wc, rtol=0, atol=t * sc)


@pytest.mark.parametrize("which", range(5))
def test_a_bad_input_is_named(which):
    """NaN in one argument is a ValueError, a string a TypeError, each naming the argument."""
    names = ["mean", "cov", "obs_matrix", "obs", "noise_cov"]
    args = [np.zeros(3), np.eye(3), np.ones((2, 3)), np.zeros(2), 1.0]
    nan = list(args)
    nan[which] = np.full_like(np.asarray(args[which], dtype=float), np.nan)
    with pytest.raises(ValueError, match=rf"^{names[which]} contains \d+ NaN"):
        ep.condition_gaussian(*nan)
    bad = list(args)
    bad[which] = "abc"
    with pytest.raises(TypeError, match=rf"^{names[which]} must be a torch.Tensor"):
        ep.condition_gaussian(*bad)


def test_latent_noise_given_as_a_python_float_is_taken_in_float64():
    """noise_var as a Python float (or list) with float64 rows: float64 throughout, not
    torch's float32 default (0.4 in float32 is off by 1.5e-8)."""
    rows, resid = _rand(2, 6, 3, seed=21), _rand(2, 6, seed=22)
    for noise in (0.4, [0.4] * 6):
        z, chol = ep.condition_latent(rows, resid, noise)
        lml = ep.log_marginal_likelihood(rows, resid, noise)
        assert z.dtype == F64 and chol.dtype == F64 and lml.dtype == F64
        for i in range(2):
            b, e = rows[i].numpy(), resid[i].numpy()
            wm, wc = ref.condition(np.zeros(3), np.eye(3), b, e, 0.4 * np.eye(6))
            f = latent_factor(chol[i])
            # (measured <= 2.1e-15 on values ~1.2, log density 8e-16 relative: margin > 1e3);
            # the float32 0.4 moves z by 3e-9 to 7e-9, above this bound (<= 1e-11 here)
            t = eq14_tol(np.eye(3), b, 0.4)
            np.testing.assert_allclose(z[i].numpy(), wm, rtol=0, atol=t * np.abs(wm).max())
            np.testing.assert_allclose((f @ f.T).numpy(), wc, rtol=0, atol=t)
            want = ref.gaussian_logpdf(e, np.zeros(6), b @ b.T + 0.4 * np.eye(6))
            assert float(lml[i]) == pytest.approx(want, rel=t, abs=0)


def test_latent_factor_of_a_two_level_batch():
    """latent_factor on chol (2, 3, r, r), r = 4: each item's L^-T by numpy."""
    a = _rand(2, 3, 4, 4, seed=23)
    chol = torch.linalg.cholesky(a @ a.transpose(-1, -2) + torch.eye(4, dtype=F64))
    f = latent_factor(chol)
    assert f.shape == (2, 3, 4, 4)
    for i in range(2):
        for j in range(3):
            want = np.linalg.solve(chol[i, j].numpy().T, np.eye(4))
            # a triangular solve of order 4: eps 4 cond(L) relative (measured 0)
            t = tol(F64, size=4, cond=chol[i, j]) * np.abs(want).max()
            np.testing.assert_allclose(f[i, j].numpy(), want, rtol=0, atol=t)


def test_to_distribution_of_a_two_level_batch():
    """A posterior with batch (2, 3) and d = 4: each item's covariance F F^T plus jitter times
    its mean variance on the diagonal, by numpy."""
    mean, factor = _rand(2, 3, 4, seed=24), _rand(2, 3, 4, 2, seed=25)
    dist = GaussianPosterior(mean, factor).to_distribution(jitter=1e-3)
    assert dist.covariance_matrix.shape == (2, 3, 4, 4)
    for i in range(2):
        for j in range(3):
            fij = factor[i, j].numpy()
            cov = fij @ fij.T
            want = cov + 1e-3 * np.mean(np.diag(cov)) * np.eye(4)
            # F F^T (2 products) and its Cholesky factor's L L^T (backward stable, order 4):
            # eps 4 of the values (measured <= 4.4e-16 on values ~7: margin > 800)
            t = tol(F64, size=4) * np.abs(want).max()
            np.testing.assert_allclose(dist.covariance_matrix[i, j].numpy(), want, rtol=0, atol=t)


def test_float32_posterior_stays_float32_under_a_float64_default():
    """A user who sets torch's default dtype to float64 and holds a float32 posterior: its
    distribution is float32 (the jitter's identity takes the posterior's dtype)."""
    mean, factor = _rand(2, 3, seed=26).float(), _rand(2, 3, 3, seed=27).float()
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        dist = GaussianPosterior(mean, factor).to_distribution(jitter=1e-3)
    finally:
        torch.set_default_dtype(old)
    assert dist.covariance_matrix.dtype == torch.float32
    for i in range(2):
        fi = factor[i].double().numpy()
        want = fi @ fi.T + 1e-3 * np.mean(np.diag(fi @ fi.T)) * np.eye(3)
        # float32 F F^T and L L^T, order 3: eps32 3 of the values (measured <= 4.1e-7 on
        # values ~13: margin > 800)
        t = tol(torch.float32, size=3) * np.abs(want).max()
        np.testing.assert_allclose(dist.covariance_matrix[i].numpy(), want, rtol=0, atol=t)


def test_sample_is_mean_plus_factor_times_the_generators_normals():
    """sample() is one draw; sample(k, generator) is mean + F z with z the generator's standard
    normals in shape (k, *batch, r), one z per batch item (so two posteriors sampled with one
    seed share their z, and common random numbers work)."""
    mean, factor = _rand(2, 4, seed=28), _rand(2, 4, 3, seed=29)
    post = GaussianPosterior(mean, factor)
    assert post.sample(generator=torch.Generator().manual_seed(1)).shape == (1, 2, 4)
    draws = post.sample(5, generator=torch.Generator().manual_seed(1))
    z = torch.randn((5, 2, 3), dtype=F64, generator=torch.Generator().manual_seed(1)).numpy()
    f, mu = factor.numpy(), mean.numpy()
    for k in range(5):
        for b in range(2):
            # mean + F z, sums of 3 + 1 terms of size |mu| + |F| |z| (measured <= 4.4e-16 on
            # values ~4: margin > 700)
            want = mu[b] + f[b] @ z[k, b]
            t = tol(F64, size=4) * (
                np.abs(mu[b]).max() + np.abs(f[b]).sum(1).max() * np.abs(z[k, b]).max()
            )
            np.testing.assert_allclose(draws[k, b].numpy(), want, rtol=0, atol=t)


def test_sample_draws_each_batch_item_independently():
    """The draws of two batch items are uncorrelated: their empirical cross-covariance is
    within Monte Carlo error of 0 (the same z for both would give F0 F1^T, entries ~1)."""
    mean, factor = torch.zeros(2, 3, dtype=F64), _rand(2, 3, 2, seed=30)
    draws = GaussianPosterior(mean, factor).sample(
        20000, generator=torch.Generator().manual_seed(2)
    )
    cross = (draws[:, 0].T @ draws[:, 1] / 20000).numpy()
    sd = factor.square().sum(-1).sqrt().numpy()
    # each entry's standard error is ~ sd0 sd1 / sqrt(20000) (measured: at most 0.96 of it);
    # 5 sigma allowed, <= 0.2 here, where one shared z gives entries up to 4.8
    assert np.all(np.abs(cross) < 5 * np.outer(sd[0], sd[1]) / np.sqrt(20000))


def test_latent_information_is_the_whitened_rows_by_numpy():
    """evidence.information: (B^T R^-1 B, B^T R^-1 e, e^T R^-1 e, log det R, m)."""
    from eaip_torch.evidence import information

    rows, resid = _rand(5, 3, seed=31), _rand(5, seed=32)
    noise = _rand(5, seed=33).abs() + 0.1
    info = information(rows, resid, noise)
    lam, eta, quad, logdet = info.lam, info.eta, info.quad, info.logdet
    assert info.m == 5
    b, e, r = rows.numpy(), resid.numpy(), noise.numpy()
    rinv = np.diag(1 / r)
    # sums of 5 positive-weighted products: eps 5 of the sums of their absolute values, and
    # 5 logs (measured <= 4.4e-16 absolute, 2.7e-16 relative: margin > 800)
    t = tol(F64, size=5)
    bw = np.abs(b).T @ rinv
    np.testing.assert_allclose(lam.numpy(), b.T @ rinv @ b, rtol=0, atol=t * (bw @ np.abs(b)).max())
    np.testing.assert_allclose(eta.numpy(), b.T @ rinv @ e, rtol=0, atol=t * (bw @ np.abs(e)).max())
    assert float(quad) == pytest.approx(e @ rinv @ e, rel=t, abs=0)
    assert float(logdet) == pytest.approx(np.sum(np.log(r)), rel=0, abs=t * np.abs(np.log(r)).sum())
