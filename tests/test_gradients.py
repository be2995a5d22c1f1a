"""Gradients against finite differences (torch.autograd.gradcheck): of eq 14's conditioning,
of the evidence that the phase search and Lightning optimise, and of the held-out losses
Lightning learns the noise variances from.

The position and forcing rows are private to the model; they are checked here through the
public, differentiable paths that use them: the learner's held-out loss (as a function of
log sigma^2, log sigma_e^2 and log cov_reg, in position and in forcing space) and predict()
(as a function of the observed frames, of e* and of the likelihood's noise variances).
"""

import math

import numpy as np
import pytest
import reference as ref
import torch
from conftest import fd_tol, module_scope, tol
from torch.func import functional_call

import eaip_torch as ep
from eaip_torch.experiment import toy_experiment_data
from eaip_torch.gaussian import latent_factor
from eaip_torch.training import HeldOutDataModule, HyperparameterLearner

F64 = torch.float64


def _rand(*shape, seed):
    return torch.randn(*shape, dtype=F64, generator=torch.Generator().manual_seed(seed))


def test_condition_gaussian_gradcheck():
    d, m = 4, 3
    a = _rand(d, 2, seed=1)  # a rank-2 prior: singular covariance

    def f(mean, fac, h, y, noise):
        out = ep.condition_gaussian(mean, fac @ fac.T, h, y, noise.exp())
        return out.mean, out.covariance

    args = (_rand(d, seed=2), a, _rand(m, d, seed=3), _rand(m, seed=4), _rand(m, seed=5) * 0.3)
    args = tuple(x.clone().requires_grad_() for x in args)
    assert torch.autograd.gradcheck(f, args)


def test_condition_gaussian_is_eq14_by_numpy():
    d, m = 5, 3
    fac = _rand(d, 2, seed=6)
    mean, h, y, noise = _rand(d, seed=7), _rand(m, d, seed=8), _rand(m, seed=9), _rand(m, seed=10)
    noise = noise.abs() + 0.1
    out = ep.condition_gaussian(mean, fac @ fac.T, h, y, noise)
    want_m, want_c = ref.condition(
        mean.numpy(), (fac @ fac.T).numpy(), h.numpy(), y.numpy(), np.diag(noise.numpy())
    )
    # The Joseph form against the textbook form: both solve A = R + H Sigma H^T (m x m) and
    # sum d + m terms, an error of eps (d + m) cond(A) relative to the mean's and to Sigma's
    # size (cond(A) = 113; measured 2.3e-15 and 4.3e-16 relative on an AMD EPYC: margins
    # 8.8e3 and 4.6e4). A noise variance 0.1% off moves both by 2e-4.
    sigma = (fac @ fac.T).numpy()
    t = tol(F64, size=d + m, cond=np.diag(noise.numpy()) + h.numpy() @ sigma @ h.numpy().T)
    np.testing.assert_allclose(out.mean.numpy(), want_m, rtol=0, atol=t * np.abs(want_m).max())
    np.testing.assert_allclose(out.covariance.numpy(), want_c, rtol=0, atol=t * np.abs(sigma).max())


def test_condition_latent_and_evidence_gradcheck_wrt_noise():
    """The evidence log N(resid; 0, B B^T + diag(noise)) of observation rows stacked with
    environment rows (their own variance), as a function of both variances."""
    m_obs, k, r = 6, 2, 4
    rows = _rand(m_obs + k, r, seed=11)
    resid = _rand(m_obs + k, seed=12)

    def evidence(log_noise, log_env):
        noise = torch.cat([log_noise.exp().expand(m_obs), log_env.exp().expand(k)])
        return ep.log_marginal_likelihood(rows, resid, noise)

    def posterior(log_noise, log_env):
        noise = torch.cat([log_noise.exp().expand(m_obs), log_env.exp().expand(k)])
        z_mean, chol = ep.condition_latent(rows, resid, noise)
        return z_mean, latent_factor(chol)

    args = (torch.tensor(-1.2, dtype=F64), torch.tensor(0.4, dtype=F64))
    args = tuple(x.requires_grad_() for x in args)
    assert torch.autograd.gradcheck(evidence, args)
    assert torch.autograd.gradcheck(posterior, args)
    # and the value is the Gaussian density, by numpy
    noise = np.concatenate([np.full(m_obs, np.exp(-1.2)), np.full(k, np.exp(0.4))])
    want = ref.gaussian_logpdf(
        resid.numpy(), np.zeros(m_obs + k), rows.numpy() @ rows.numpy().T + np.diag(noise)
    )
    # a solve and a log det of order m + k: eps (m + k) cond relative (measured 1.3e-16)
    cov = rows.numpy() @ rows.numpy().T + np.diag(noise)
    rel = tol(F64, size=m_obs + k, cond=cov)
    assert float(evidence(*args).detach()) == pytest.approx(want, rel=rel)


@pytest.fixture(scope=module_scope)
def tiny():
    return toy_experiment_data(
        observe="full",
        noise_std=2.0,
        n_train_per_object=3,
        n_test_per_object=1,
        n_novel_per_object=1,
        length=80,
    )


class _Loss(torch.nn.Module):
    """The learner's held-out loss of a batch (what Lightning's training_step minimises, and
    validation_step returns) as a module whose parameters functional_call can replace by
    gradcheck's inputs."""

    def __init__(self, learner, items):
        super().__init__()
        self.learner, self.items = learner, items

    def forward(self):
        return self.learner.validation_step(self.items, 0)


# outside a Trainer, Lightning's self.log is a no-op that warns (so that steps can be tested)
@pytest.mark.filterwarnings("ignore:You are trying to `self.log\\(\\)`")
@pytest.mark.parametrize(
    ("cls", "obs_space", "objective"),
    [
        (ep.EnvironmentAdaptiveIP, "position", "nll"),
        (ep.EnvironmentAdaptiveIP, "forcing", "mse"),
        (ep.InteractionPrimitive, "forcing", "nll"),
    ],
)
def test_held_out_loss_gradcheck_wrt_the_learned_variances(tiny, cls, obs_space, objective):
    model = cls(observed_dofs=tiny.observed_dofs, noise_var=0.1, obs_space=obs_space, cov_reg=1e-3)
    dm = HeldOutDataModule(tiny, folds=3, min_observed=15, max_observed=40, val_items=3)
    learn = ("noise_var", "env_noise_var", "cov_reg")
    learner = HyperparameterLearner(model, tiny, dm.fold_ids, learn, objective=objective)
    items = dm.val_dataloader().dataset.items
    wrapped = _Loss(learner, items)
    names = ["learner.log_noise", "learner.log_cov_reg"]
    if model.uses_env:
        names.append("learner.log_env_noise")
    start = tuple(
        dict(wrapped.named_parameters())[n].detach().clone().requires_grad_() for n in names
    )

    def loss(*values):
        return functional_call(wrapped, dict(zip(names, values)), (), strict=False)

    # gradcheck's own test, |analytic - central difference| <= atol + rtol |difference|, with
    # its rtol 1e-3 and, for the gradients near 0 (~5e-6), atol 1e-7: a difference's rounding
    # (eps |loss| / step ~ 4e-11, |loss| < 0.5) is 2.5e3 below it, and the differences
    # measured <= 8e-3 of that bound (1.5e-9 absolute: margin 125); a wrong gradient errs
    # by its own size.
    assert torch.autograd.gradcheck(loss, start, eps=1e-6, atol=1e-7)
    # the loss does depend on the variances (gradients measured 6e-5 ... 0.19 in size; their
    # values move with what ran earlier in the process, see the report of issue 15)
    grads = torch.autograd.grad(loss(*start), start)
    assert max(abs(float(g)) for g in grads) > 1e-3, grads


def _directional_fd(f, x, v, eps=1e-5):
    with torch.no_grad():
        return (f(x + eps * v) - f(x - eps * v)) / (2 * eps)


@pytest.fixture(scope=module_scope)
def small_eaip(small_toy):
    # the tolerances below were measured at these noise levels (the former fixed defaults)
    m = ep.EnvironmentAdaptiveIP([0, 1], noise_var=0.01, env_noise_var="loo")
    return m.fit(small_toy.train, small_toy.train_env, lengths=small_toy.train_lengths)


def test_predict_gradients_match_finite_differences(small_toy, small_eaip):
    """d(loss)/d(observed frames), d/d(e*) and d/d(log sigma_e^2) of a prediction's mean,
    each against a central difference along a random direction (t* is held: it is an
    argmax, and the step is far too small to move it)."""
    m = small_eaip
    obs, _ = small_toy.observe(30)
    env = small_toy.test_env
    w = _rand(*m.predict(obs, env=env).mean.shape, seed=13)

    def loss_obs(o):
        return (m.predict(o, env=env).mean * w).sum()

    def loss_env(e):
        return (m.predict(obs, env=e).mean * w).sum()

    o = obs.clone().requires_grad_()
    (g_obs,) = torch.autograd.grad(loss_obs(o), o)
    v = _rand(*obs.shape, seed=14)
    fd = float(_directional_fd(loss_obs, obs, v))
    # a central difference of a function linear in o (t* fixed): its rounding only, eps
    # sum |mean w| / h (measured 1.4e-8 relative, 3e-2 of the bound: margin 3e3)
    terms = float((m.predict(obs, env=env).mean * w).abs().sum())
    assert float((g_obs * v).sum()) == pytest.approx(fd, rel=fd_tol(1e-5, terms, fd))

    e = env.clone().requires_grad_()
    (g_env,) = torch.autograd.grad(loss_env(e), e)
    v = _rand(*env.shape, seed=15)
    fd = float(_directional_fd(loss_env, env, v))
    # as for o: the mean is linear in e* (measured 1.5e-8 relative: margin 4e3)
    assert float((g_env * v).sum()) == pytest.approx(fd, rel=fd_tol(1e-5, terms, fd))

    nv0 = m.env_likelihood.noise_var.detach().clone()
    try:

        def loss_nv(log_nv):
            m.env_likelihood.noise_var = log_nv.exp()
            return (m.predict(obs[:2], env=env[:2]).mean * w[:2]).sum()

        x = nv0.log().clone().requires_grad_()
        (g_nv,) = torch.autograd.grad(loss_nv(x), x)
        ones = torch.ones_like(nv0)
        fd = float(_directional_fd(loss_nv, nv0.log(), ones))
        # smooth, not linear, in log sigma_e^2: the rounding and the h^2 truncation, that
        # from the step doubled (measured 4.1e-10 relative: margin > 100)
        trunc = abs(float(_directional_fd(loss_nv, nv0.log(), ones, eps=2e-5)) - fd) / 3
        terms = float((m.predict(obs[:2], env=env[:2]).mean * w[:2]).abs().sum())
        rel = fd_tol(1e-5, terms, fd, trunc=trunc)
        assert float(g_nv.sum()) == pytest.approx(fd, rel=rel)
    finally:
        m.env_likelihood.noise_var = nv0


def test_predict_gradient_in_the_robot_s_measured_state_matches_finite_differences(small_toy):
    """d(loss)/d(robot) of a prediction continued from the robot's measured joints (a state
    that requires grad once crashed in the continuation's in-place add), against a central
    difference: the mean is affine in the state (t* is the observation's, unmoved)."""
    m = ep.InteractionPrimitive(observed_dofs=[0], noise_var=0.01)
    m.fit(small_toy.train, lengths=small_toy.train_lengths)
    obs, _ = small_toy.observe(30)
    obs, q0 = obs[:3, :, :1], obs[:3, -1, 1:].clone()
    w = _rand(3, m.length, m.n_dofs, seed=16)

    def loss(q):
        return (m.predict(obs, robot=q).mean * w).sum()

    q = q0.clone().requires_grad_()
    (g,) = torch.autograd.grad(loss(q), q)
    assert float(g.abs().max()) > 0  # the future does continue from the robot's state
    v = _rand(*q0.shape, seed=17)
    fd = float(_directional_fd(loss, q0, v))
    terms = float((m.predict(obs, robot=q0).mean * w).abs().sum())
    assert float((g * v).sum()) == pytest.approx(fd, rel=fd_tol(1e-5, terms, fd))


@pytest.mark.parametrize("kept", [True, False])
@pytest.mark.parametrize("batch", [1, 3])
def test_a_prediction_s_gradient_in_the_noise_variance_matches_finite_differences(
    small_toy, small_eaip, kept, batch
):
    """d(mean . w)/d(log sigma^2) where sigma^2 is a tensor that needs gradients (as the
    hyperparameter learner sets it), t* held, on a prior that keeps tables and on one that
    does not, single and batched: the kept tables carry no gradient, so such a noise takes
    the route that forms every term with autograd (the kept route gave a wrong gradient for
    one item, and failed for a batch)."""
    from eaip_torch.primitives import Prediction
    from eaip_torch.strategy import KeptTables, PerCall

    m = small_eaip
    obs, _ = small_toy.observe(30)
    obs, env = obs[:batch], small_toy.test_env[:batch]
    base = m.prior.replace(strategy=KeptTables() if kept else PerCall())
    t_star = m.predict(obs, env=env).t_star.reshape(-1)
    w = _rand(batch, m.length, m.n_dofs, seed=21)

    def loss(log_nv):
        prior = base.replace(noise_var=log_nv.exp())
        return (Prediction.from_prior(prior, obs, env, t_star=t_star).mean * w).sum()

    x0 = torch.tensor(float(m.prior.noise_var), dtype=F64).log()
    x = x0.clone().requires_grad_()
    (g,) = torch.autograd.grad(loss(x), x)
    one = torch.ones((), dtype=F64)
    fd = float(_directional_fd(loss, x0, one))
    # smooth in log sigma^2: the rounding and the h^2 truncation, from the step doubled
    trunc = abs(float(_directional_fd(loss, x0, one, eps=2e-5)) - fd) / 3
    with torch.no_grad():
        terms = float((Prediction.from_prior(base, obs, env, t_star=t_star).mean * w).abs().sum())
    assert float(g) == pytest.approx(fd, rel=fd_tol(1e-5, terms, fd, trunc=trunc))


@pytest.mark.parametrize("noise", [True, False])
@pytest.mark.parametrize("kept", [True, False])
def test_a_band_s_gradient_in_the_noise_variance_matches_finite_differences(
    small_toy, small_eaip, noise, kept
):
    """d(band . w)/d(log sigma^2), t* held, for the predictive band (``std``) and the
    trajectory's own: the band is exactly 0 at the fixed start whatever sigma^2, where a
    square root's gradient is infinite; it was NaN there, and so was the whole gradient.
    Now finite, and the central difference's."""
    from eaip_torch.primitives import Prediction
    from eaip_torch.strategy import KeptTables, PerCall

    m = small_eaip
    obs, _ = small_toy.observe(30)
    obs, env = obs[:3], small_toy.test_env[:3]
    base = m.prior.replace(strategy=KeptTables() if kept else PerCall())
    t_star = m.predict(obs, env=env).t_star.reshape(-1)
    w = _rand(3, m.length, m.n_dofs, seed=22)

    def band(log_nv):
        prior = base.replace(noise_var=log_nv.exp())
        return Prediction.from_prior(prior, obs, env, t_star=t_star).band(noise=noise)

    def loss(log_nv):
        return (band(log_nv) * w).sum()

    x0 = torch.tensor(float(m.prior.noise_var), dtype=F64).log()
    if not noise:  # the case that was NaN: a band of exactly 0 at the start
        assert float(band(x0)[:, 0].abs().max()) == 0.0
    x = x0.clone().requires_grad_()
    (g,) = torch.autograd.grad(loss(x), x)
    assert torch.isfinite(g)
    one = torch.ones((), dtype=F64)
    fd = float(_directional_fd(loss, x0, one))
    # smooth in log sigma^2 (the zero band stays 0): the rounding and the h^2 truncation,
    # from the step doubled
    trunc = abs(float(_directional_fd(loss, x0, one, eps=2e-5)) - fd) / 3
    with torch.no_grad():
        terms = float((band(x0) * w).abs().sum())
    assert float(g) == pytest.approx(fd, rel=fd_tol(1e-5, terms, fd, trunc=trunc))


def test_the_posterior_stddev_gradient_is_finite_where_a_component_does_not_vary(small_toy):
    """A DoF constant over every demonstration has theta components of posterior variance
    exactly 0, whatever sigma^2: their square root's gradient is infinite, and it made
    d posterior.stddev / d log sigma^2 NaN. It is finite and the central difference's."""
    from eaip_torch.gaussian import std_from_variance
    from eaip_torch.primitives import Prediction

    y = torch.as_tensor(small_toy.train).clone()
    y[..., 1] = 3.0  # a robot DoF no demonstration moves
    m = ep.InteractionPrimitive([0], noise_var=1e-3, frame_correlation=1.0)
    m.fit(y, lengths=small_toy.train_lengths)
    obs = y[:2, :30, :1]
    t_star = m.predict(obs).t_star.reshape(-1)

    def stddev(log_nv):
        prior = m.prior.replace(noise_var=log_nv.exp())
        return Prediction.from_prior(prior, obs, None, t_star=t_star).posterior.stddev

    x0 = torch.tensor(1e-3, dtype=F64).log()
    assert int((stddev(x0) == 0).sum()) > 0  # the premise: components of no spread
    x = x0.clone().requires_grad_()
    (g,) = torch.autograd.grad(stddev(x).sum(), x)
    assert torch.isfinite(g)
    one = torch.ones((), dtype=F64)
    fd = float(_directional_fd(lambda v: stddev(v).sum(), x0, one))
    trunc = abs(float(_directional_fd(lambda v: stddev(v).sum(), x0, one, eps=2e-5)) - fd) / 3
    with torch.no_grad():
        terms = float(stddev(x0).abs().sum())
    assert float(g) == pytest.approx(fd, rel=fd_tol(1e-5, terms, fd, trunc=trunc))
    # a negative or NaN variance still says so (only an exact 0 gets the zero gradient)
    v = torch.tensor([4.0, 0.0, -1.0, math.nan], dtype=F64, requires_grad=True)
    out = std_from_variance(v)
    assert out[:2].tolist() == [2.0, 0.0] and bool(out[2:].isnan().all())
