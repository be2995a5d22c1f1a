"""Properties that hold for every input (hypothesis): the posterior is PSD, conditioning in
steps equals conditioning at once, infinite noise leaves the prior, and predictions do not
depend on the units of the data or the order of the DoFs."""

import math

import numpy as np
import pytest
import reference as ref
import torch
from conftest import condition_number, eq14_tol, module_scope, tol
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import eaip_torch as ep
from eaip_torch.gaussian import latent_factor

F64 = torch.float64
FAST = settings(max_examples=60, deadline=None, derandomize=True)
SLOW = settings(
    max_examples=6,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


@st.composite
def problems(draw):
    """A Gaussian prior of dimension d and rank <= d (singular allowed), m linear observations
    with diagonal noise."""
    d = draw(st.integers(1, 7))
    rank = draw(st.integers(0, d))
    m = draw(st.integers(1, 6))
    seed = draw(st.integers(0, 2**31 - 1))
    log_noise = draw(st.floats(-6.0, 3.0))
    g = torch.Generator().manual_seed(seed)
    fac = torch.randn(d, rank, dtype=F64, generator=g) * torch.exp(
        torch.randn(rank, dtype=F64, generator=g)
    )
    mean = torch.randn(d, dtype=F64, generator=g)
    h = torch.randn(m, d, dtype=F64, generator=g)
    y = torch.randn(m, dtype=F64, generator=g)
    noise = math.exp(log_noise) * torch.exp(0.5 * torch.randn(m, dtype=F64, generator=g))
    return mean, fac, h, y, noise


def _scale(*ts):
    return max(1.0, *(float(t.abs().max()) for t in ts if t.numel()))


def _fit_cond(length, n_basis=20):
    """cond(Phi) of the default DMP's basis on ``length`` samples: how much a fit amplifies
    its data's rounding."""
    s = np.linspace(0.0, 1.0, length)
    return np.linalg.cond(ref.basis(np.exp(-math.log(100.0) * s), n_basis, math.log(100.0), 1.0))


@FAST
@given(problems())
def test_posterior_covariance_is_symmetric_psd(p):
    mean, fac, h, y, noise = p
    cov = fac @ fac.T
    post = ep.condition_gaussian(mean, cov, h, y, noise)
    c = post.covariance
    assert torch.equal(c, c.T)
    eig = torch.linalg.eigvalsh(c)
    # eigenvalues of a PSD matrix computed in float64: >= -eps d |C| (and eq 14's own
    # rounding of C, relative to Sigma)
    t = eq14_tol(cov, h, noise)
    assert float(eig.min()) >= -(tol(F64, size=c.shape[0]) * _scale(c) + t * _scale(cov)), eig
    # and never above the prior: C_post <= C_prior (conditioning only removes variance), to
    # eq 14's rounding
    diff = torch.linalg.eigvalsh(cov - c)
    assert float(diff.min()) >= -t * _scale(cov), diff


@FAST
@given(problems(), st.integers(1, 5))
def test_sequential_conditioning_equals_joint(p, split):
    mean, fac, h, y, noise = p
    split = min(split, h.shape[0])
    cov = fac @ fac.T
    joint = ep.condition_gaussian(mean, cov, h, y, noise)
    first = ep.condition_gaussian(mean, cov, h[:split], y[:split], noise[:split])
    if split < h.shape[0]:
        both = ep.condition_gaussian(
            first.mean, first.covariance, h[split:], y[split:], noise[split:]
        )
    else:
        both = first
    s = _scale(joint.mean, joint.covariance, mean, cov)
    # eq 14 at once or in two steps: the worse of their bounds (measured <= 4.5e-14 relative
    # over these derandomised draws: margin > 2e3)
    t = eq14_tol(cov, h, noise)
    if split < h.shape[0]:
        t = max(t, eq14_tol(first.covariance, h[split:], noise[split:]))
    torch.testing.assert_close(both.mean, joint.mean, rtol=0, atol=t * s)
    torch.testing.assert_close(both.covariance, joint.covariance, rtol=0, atol=t * s)


@FAST
@given(problems())
def test_latent_conditioning_is_eq14(p):
    """The factor form (Woodbury) and eq 14 give the same posterior, singular priors too."""
    mean, fac, h, y, noise = p
    if fac.shape[1] == 0:
        return
    z_mean, chol = ep.condition_latent(h @ fac, y - h @ mean, noise)
    f = fac @ latent_factor(chol)
    post = ep.condition_gaussian(mean, fac @ fac.T, h, y, noise)
    # eq 14 against its factor form, which solves C = I + (H F)^T R^-1 H F: the worse of
    # their conditions, relative to the values and to the products' terms |F| |z| and
    # |F'| |F'|^T (measured <= 2e-12 of those over these draws: margin 200)
    d, m = h.shape[1], h.shape[0]
    t = max(eq14_tol(fac @ fac.T, h, noise), tol(F64, size=d + m, cond=condition_number(chol) ** 2))
    s = _scale(post.mean, post.covariance, fac, fac.abs() @ z_mean.abs(), f.abs() @ f.abs().T)
    torch.testing.assert_close(mean + fac @ z_mean, post.mean, rtol=0, atol=t * s)
    torch.testing.assert_close(f @ f.T, post.covariance, rtol=0, atol=t * s)


@FAST
@given(problems())
def test_posterior_tends_to_the_prior_as_the_noise_grows(p):
    mean, fac, h, y, noise = p
    cov = fac @ fac.T
    errs = []
    for big in (1e6, 1e9):
        post = ep.condition_gaussian(mean, cov, h, y, noise * big)
        errs.append(
            max(float((post.mean - mean).abs().max()), float((post.covariance - cov).abs().max()))
        )
    # first order in 1/noise: |d mean| <= |Sigma| |H| |y - H mu| / noise and
    # |d cov| <= |Sigma|^2 |H|^2 / noise (spectral norms), so 1e3 times the noise gives 1e3
    # times less
    sn, hn = float(torch.linalg.matrix_norm(cov, 2)), float(torch.linalg.matrix_norm(h, 2))
    rn = float(torch.linalg.vector_norm(y - h @ mean))
    bound = max(sn * hn * rn, (sn * hn) ** 2) / (float(noise.min()) * 1e9)
    # on top of eq 14's rounding of values of the prior's size
    floor = eq14_tol(cov, h, noise * 1e9) * _scale(mean, cov)
    assert errs[1] <= 2 * bound + floor, (errs, bound)
    assert errs[1] <= 2e-3 * errs[0] + floor, errs


# --- the model ------------------------------------------------------------------------------


def _fit(cls, demos, env, **kw):
    m = cls([0], **kw)
    return m.fit(demos, env) if cls is ep.EnvironmentAdaptiveIP else m.fit(demos)


@pytest.fixture(scope=module_scope)
def toy_small():
    from eaip_torch.data.toy import make_toy_data

    return make_toy_data(n_train_per_object=4, n_test_per_object=2, length=120, seed=3)


@pytest.mark.parametrize("obs_space", ["position", "forcing"])
def test_infinite_noise_gives_back_the_prior(toy_small, obs_space):
    """With sigma^2 -> inf the observation says nothing: the posterior over theta is the prior
    of eq 8, i.e. the mean of the demonstrations' own DMP fits (in original units)."""
    d = toy_small
    m = ep.InteractionPrimitive([0, 1], obs_space=obs_space, noise_var=1e12, phase_refine=0)
    m.fit(d.train)
    obs, _ = d.observe(40)
    post = m.predict(obs[0]).posterior
    theta = ep.DMP().fit(d.train).reshape(d.train.shape[0], -1)  # (S, d), original units
    prior_mean = theta.mean(0)
    prior_cov = torch.cov(theta.T, correction=0)
    # the model fits standardised data, the reference the raw: fits of T samples that
    # amplify the data's rounding by cond(Phi) (596), eps T cond(Phi) (measured 2.7e-13 /
    # 4.3e-13 (position) and 5.4e-12 / 2.9e-12 (forcing) relative: margin 300)
    rel = tol(F64, size=d.length, cond=_fit_cond(d.length))
    s = float(prior_mean.abs().max())
    torch.testing.assert_close(post.mean, prior_mean, rtol=0, atol=rel * s)
    sc = float(prior_cov.abs().max())
    torch.testing.assert_close(post.covariance_matrix, prior_cov, rtol=0, atol=rel * sc)


@SLOW
@given(
    unit=st.sampled_from([1e-3, 0.01, 2.54, 1000.0]),
    shift=st.floats(-500.0, 500.0),
    env_unit=st.sampled_from([0.01, 100.0]),
    use_env=st.booleans(),
    n_obs=st.integers(12, 60),
)
def test_predictions_do_not_depend_on_units(toy_small, unit, shift, env_unit, use_env, n_obs):
    """Pixels against metres (any scale and offset of the data, any unit of e): the same
    prediction, in the new units."""
    d = toy_small
    cls = ep.EnvironmentAdaptiveIP if use_env else ep.InteractionPrimitive
    a = _fit(cls, d.train, d.train_env)
    b = _fit(cls, d.train * unit + shift, d.train_env * env_unit)
    obs, _ = d.observe(n_obs)
    obs = obs[:, :, :1]
    pa = a.predict(obs, env=d.test_env if use_env else None)
    pb = b.predict(obs * unit + shift, env=d.test_env * env_unit if use_env else None)
    assert torch.equal(pa.t_star, pb.t_star)
    s = float(pa.mean.abs().max()) * unit + abs(shift)
    # data rounded in other units: fits that amplify it by cond(Phi), solved with C = I +
    # Lambda, eps T cond(Phi) cond(C) (measured <= 2.1e-12 relative, every unit, shift 37,
    # with and without e: margin > 1e3)
    cond = _fit_cond(d.length) * float(pa.precision_condition.max())
    rel = tol(F64, size=d.length, cond=cond)
    torch.testing.assert_close(pb.mean, pa.mean * unit + shift, rtol=0, atol=rel * s)
    torch.testing.assert_close(pb.std, pa.std * unit, rtol=0, atol=rel * s)


@SLOW
@given(perm=st.permutations([0, 1, 2]), use_env=st.booleans(), n_obs=st.integers(12, 60))
def test_predictions_do_not_depend_on_the_order_of_the_dofs(toy_small, perm, use_env, n_obs):
    d = toy_small
    extra = d.train[..., :1] * 0.5 + d.train[..., 1:] ** 2 / 300  # a third DoF
    demos = torch.cat([d.train, extra], -1)
    obs_all = torch.cat([d.test, d.test[..., :1] * 0.5 + d.test[..., 1:] ** 2 / 300], -1)
    cls = ep.EnvironmentAdaptiveIP if use_env else ep.InteractionPrimitive
    kw = {"observed_dofs": [0, 2]}
    a = cls(**kw)
    a = a.fit(demos, d.train_env) if use_env else a.fit(demos)
    inv = [perm.index(i) for i in range(3)]  # new position of old DoF i
    b = cls(observed_dofs=[inv[0], inv[2]])
    b = b.fit(demos[..., perm], d.train_env) if use_env else b.fit(demos[..., perm])
    obs_a = obs_all[:, :n_obs, [0, 2]]
    # b's observed DoFs, in b's order, are old DoFs 0 and 2: the same frames
    obs_b = obs_all[:, :n_obs][..., perm][..., list(b.observed_dofs)]
    torch.testing.assert_close(obs_b, obs_a, rtol=0, atol=0)
    pa = a.predict(obs_a, env=d.test_env if use_env else None)
    pb = b.predict(obs_b, env=d.test_env if use_env else None)
    assert torch.equal(pa.t_star, pb.t_star)
    s = float(pa.mean.abs().max())
    # the same arithmetic in another order, over T' n rows, solved with C = I + Lambda
    # (measured <= 5.1e-15 relative, every order: margin > 1e3)
    rel = tol(F64, size=n_obs * 2, cond=float(pa.precision_condition.max()))
    torch.testing.assert_close(pb.mean, pa.mean[..., perm], rtol=0, atol=rel * s)
    torch.testing.assert_close(pb.std, pa.std[..., perm], rtol=0, atol=rel * s)
