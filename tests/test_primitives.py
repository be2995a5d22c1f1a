import copy
import math
import threading

import numpy as np
import pytest
import torch
from conftest import dense_eaip_evidence, eq14_tol, fd_tol, tol

import eaip_torch as ep
from eaip_torch.strategy import KeptTables

F64 = torch.float64


def _rel(p):
    """A prediction formed two ways, relative to its size: sums over at most T N rows solved
    with C = I + Lambda (p's factor), eps T N cond(C) with the margin."""
    return tol(
        F64, size=p.mean.shape[-2] * p.mean.shape[-1], cond=float(p.precision_condition.max())
    )


def _same(a, b):
    """Predictions a and b, formed two ways, agree to _rel(b) of their size."""
    for x, y in ((a.mean, b.mean), (a.std, b.std)):
        torch.testing.assert_close(x, y, rtol=0, atol=_rel(b) * float(y.abs().max()))


def _fit(cls, data, **kw):
    m = cls(observed_dofs=kw.pop("observed_dofs", [0, 1]), **kw)
    return m.fit(data.train, data.train_env, lengths=data.train_lengths)


def test_predict_shapes_and_batching(small_toy):
    m = _fit(ep.EnvironmentAdaptiveIP, small_toy)
    obs, _ = small_toy.observe(30)
    pred = m.predict(obs, env=small_toy.test_env)
    b, t = obs.shape[0], small_toy.length
    assert pred.mean.shape == (b, t, 2)
    assert pred.std.shape == (b, t, 2)
    assert pred.phase.shape == (b,) and pred.t_star.shape == (b,)
    assert pred.sample(3).shape == (3, b, t, 2)
    assert pred.posterior.mean.shape == (b, 2 * 21)
    one = m.predict(obs[1], env=small_toy.test_env[1])
    assert one.mean.shape == (t, 2)
    atol = _rel(pred) * float(pred.mean.abs().max())  # alone or in the batch
    torch.testing.assert_close(one.mean, pred.mean[1], rtol=0, atol=atol)
    torch.testing.assert_close(one.std, pred.std[1], rtol=0, atol=atol)


def test_posterior_mean_rollout_is_the_predicted_mean(small_toy):
    """With ``from_present=False`` (the paper's prediction) the predicted trajectory is the
    DMP rollout of the posterior mean theta (eq 1) from the start; the default continuation
    from the present is checked in test_present.py."""
    m = _fit(ep.InteractionPrimitive, small_toy, from_present=False)
    obs, _ = small_toy.observe(40)
    pred = m.predict(obs[0])
    v0 = m.start_vel_mean * m.scale
    roll = m.dmp.rollout(pred.theta, obs[0, 0], v0, length=small_toy.length)
    # the same rollout's T steps (measured 0)
    atol = tol(F64, size=small_toy.length) * float(pred.mean.abs().max())
    torch.testing.assert_close(roll, pred.mean, rtol=0, atol=atol)


def test_model_matches_dense_eq14_with_explicit_observation_matrix(small_toy):
    m = _fit(ep.EnvironmentAdaptiveIP, small_toy, phase_refine=0.0)
    obs, _ = small_toy.observe(30)
    obs, env = obs[0], small_toy.test_env[0]
    pred = m.predict(obs, env=env)
    # H densely, in standardised coordinates, from the public DMP operator
    h, y, noise = dense_eaip_evidence(m, obs, env, int(pred.t_star))
    cov = m.theta_factor @ m.theta_factor.T
    dense = ep.condition_gaussian(m.theta_mean, cov, h, y, noise)
    post = pred.posterior
    # theta = [w_1, g_1, ..., w_N, g_N] in original units: each DoF's block scales by its
    # spread, and its goal g is a position (shifted by the DoF's mean), its weights are not
    n_params = m.dmp.n_params
    s = m.scale.repeat_interleave(n_params)
    shift = torch.zeros(m.loc.numel(), n_params, dtype=F64)
    shift[:, -1] = m.loc
    # the factor form against eq 14 formed densely (eq14_tol, of the values in original
    # units)
    t = eq14_tol(cov, h, noise)
    want = dense.mean * s + shift.reshape(-1)
    torch.testing.assert_close(post.mean, want, rtol=0, atol=t * float(want.abs().max()))
    dense_cov = dense.covariance * s[:, None] * s[None, :]
    atol = t * float((cov * s[:, None] * s[None, :]).abs().max())
    torch.testing.assert_close(post.covariance_matrix, dense_cov, rtol=0, atol=atol)


def test_eaip_with_infinite_env_noise_equals_ip(small_toy):
    obs, _ = small_toy.observe(30)
    ip = _fit(ep.InteractionPrimitive, small_toy, observed_dofs=[0])
    ea = _fit(ep.EnvironmentAdaptiveIP, small_toy, observed_dofs=[0], env_noise_var=1e14)
    a = ip.predict(obs[..., :1])
    b = ea.predict(obs[..., :1], env=small_toy.test_env)
    assert torch.equal(a.t_star, b.t_star)
    # sigma_e^2 = 1e14: the e* rows' information is 1e-14 of theirs, far below rounding
    torch.testing.assert_close(a.mean, b.mean, rtol=0, atol=_rel(a) * float(a.mean.abs().max()))


def test_eaip_uses_the_environment_when_x_only_is_observed(toy):
    """Claim of Section IV: with X only, the height comes from e*; the IP cannot know it."""
    ip = _fit(ep.InteractionPrimitive, toy, observed_dofs=[0])
    ea = _fit(ep.EnvironmentAdaptiveIP, toy, observed_dofs=[0])
    obs, _ = toy.observe(100)
    peak_true = toy.test[..., 1].max(-1).values
    peak_ip = ip.predict(obs[..., :1]).mean[..., 1].max(-1).values
    peak_ea = ea.predict(obs[..., :1], env=toy.test_env).mean[..., 1].max(-1).values
    err_ip = (peak_ip - peak_true).abs().mean()
    err_ea = (peak_ea - peak_true).abs().mean()
    assert err_ea < 25.0  # px; clearance alone varies by +-15 px
    assert err_ea < 0.3 * err_ip


def test_more_observation_helps_and_bands_are_calibrated(toy):
    m = _fit(ep.InteractionPrimitive, toy)
    errs, cover = [], []
    for n in (25, 150, 300):
        obs, _ = toy.observe(n)
        pred = m.predict(obs)
        errs.append(float(ep.dtw_distance(pred.mean, toy.test).mean()))
        cover.append(float(((toy.test - pred.mean).abs() < 1.96 * pred.std).double().mean()))
    # measured DTW 861 -> 675 -> 185 px and coverage 0.992, 0.928, 0.857 (kappa "auto" has
    # the frames count as few independent ones, chosen on the first half of the movement;
    # at kappa = 1: 862 -> 460 -> 121 px and 0.994, 0.933, 0.953). The band of a long
    # observation of the toy is the one known to be narrow: 0.857 at t* = 300 of 500
    assert errs[2] < 0.3 * errs[0] and errs[1] < 0.9 * errs[0], errs
    assert all(abs(c - 0.95) < 0.05 for c in cover[:2]), cover
    assert cover[2] > 0.8, cover


def test_forcing_space_is_available_and_position_is_more_robust_to_noise():
    noisy = ep.data.make_toy_data(noise_std=3.0, n_train_per_object=6, n_test_per_object=3)
    clean = ep.data.make_toy_data(n_train_per_object=6, n_test_per_object=3)
    obs, _ = noisy.observe(100)
    errs = {}
    for space in ("position", "forcing"):
        m = _fit(ep.EnvironmentAdaptiveIP, noisy, obs_space=space)
        pred = m.predict(obs, env=noisy.test_env)
        errs[space] = float(ep.dtw_distance(pred.mean, clean.test).mean())
    # measured: 2.0x with the defaults (250 against 504 px; ~8.5x at kappa = 1, where the
    # forcing frames' correlated noise counted as independent); forcing space differentiates
    # 3 px noise twice, position space does not
    assert errs["position"] * 1.5 < errs["forcing"], errs


def test_state_dict_and_save_load_round_trip(small_toy, tmp_path):
    m = _fit(ep.EnvironmentAdaptiveIP, small_toy, n_basis=12, cov_reg=1e-3)
    obs, _ = small_toy.observe(30)
    ref = m.predict(obs, env=small_toy.test_env)
    fresh = ep.EnvironmentAdaptiveIP(observed_dofs=[0, 1], n_basis=12, cov_reg=1e-3)
    fresh.load_state_dict(m.state_dict())
    again = fresh.predict(obs, env=small_toy.test_env)
    assert torch.equal(ref.mean, again.mean) and torch.equal(ref.std, again.std)
    m.save(tmp_path / "model.pt")
    loaded = ep.EnvironmentAdaptiveIP.load(tmp_path / "model.pt")
    assert loaded.config == m.config
    assert torch.equal(loaded.predict(obs, env=small_toy.test_env).mean, ref.mean)
    assert isinstance(ep.InteractionPrimitive.load(tmp_path / "model.pt"), ep.EnvironmentAdaptiveIP)
    ip = _fit(ep.InteractionPrimitive, small_toy)
    ip.save(tmp_path / "ip.pt")
    with pytest.raises(ValueError, match="which is not a EnvironmentAdaptiveIP"):
        ep.EnvironmentAdaptiveIP.load(tmp_path / "ip.pt")


def test_tampered_file_is_refused_and_not_executed(tmp_path):
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    torch.save({"format": "eaip_torch.model/1", "x": Evil()}, tmp_path / "evil.pt")
    with pytest.raises(ValueError, match="refusing to load"):
        ep.InteractionPrimitive.load(tmp_path / "evil.pt")
    assert not marker.exists()


def test_degenerate_data_gives_no_nan():
    g = torch.Generator().manual_seed(0)
    s = torch.linspace(0, 1, 60, dtype=torch.float64)
    base = torch.stack([s * 10, torch.sin(3 * s), torch.full_like(s, 4.0)], -1)
    demos = base + 0.1 * torch.randn(5, 60, 3, dtype=torch.float64, generator=g)
    demos[..., 2] = 4.0  # a DoF constant across every demonstration
    env = torch.full((5, 1), 0.8, dtype=torch.float64)  # identical environment
    m = ep.EnvironmentAdaptiveIP(observed_dofs=[0]).fit(demos, env)
    # an e* the demonstrations never varied: a finite prediction, and the warning that says so
    with pytest.warns(UserWarning, match="the model learned nothing about this dimension"):
        pred = m.predict(demos[0, :20, :1], env=torch.tensor([0.9]))
    for t in (pred.mean, pred.std, pred.posterior.mean):
        assert torch.isfinite(t).all()
    const = torch.full((60,), 4.0, dtype=torch.float64)  # to the rollout's rounding
    torch.testing.assert_close(pred.mean[..., 2], const, rtol=0, atol=tol(F64, size=60) * 4.0)


def test_fit_and_predict_errors_name_the_argument(small_toy):
    ea = ep.EnvironmentAdaptiveIP(observed_dofs=[0, 1])
    with pytest.raises(ValueError, match=r"demos must have shape \(S, T, N\)"):
        ea.fit(small_toy.train[0], small_toy.train_env)
    with pytest.raises(ValueError, match="at least 2 demonstrations"):
        ea.fit(small_toy.train[:1], small_toy.train_env[:1])
    with pytest.raises(ValueError, match="env is required"):
        ea.fit(small_toy.train)
    with pytest.raises(ValueError, match="env must have shape"):
        ea.fit(small_toy.train, small_toy.train_env[:3])
    bad = small_toy.train.clone()
    bad[0, 3, 1] = float("inf")
    with pytest.raises(ValueError, match="demos contains 1 NaN or inf"):
        ea.fit(bad, small_toy.train_env)
    with pytest.raises(ValueError, match="observed_dofs"):
        ep.InteractionPrimitive(observed_dofs=[0, 5]).fit(small_toy.train)
    with pytest.raises(RuntimeError, match="not fitted"):
        ea.predict(small_toy.train[0, :10])
    ea.fit(small_toy.train, small_toy.train_env)
    obs = small_toy.train[0, :20]
    with pytest.raises(ValueError, match="env \\(e\\*\\) is required"):
        ea.predict(obs)
    with pytest.raises(ValueError, match=r"env must have shape \(1,\)"):
        ea.predict(obs, env=torch.ones(2))
    with pytest.raises(ValueError, match="at least 3 frames"):
        ea.predict(obs[:2], env=torch.ones(1))
    with pytest.raises(ValueError, match=r"observed must have shape \(T', 2\)"):
        ea.predict(obs[:, :1], env=torch.ones(1))
    with pytest.raises(ValueError, match="NaN"):
        ea.predict(obs * float("nan"), env=torch.ones(1))
    with pytest.raises(ValueError, match="obs_space"):
        ep.InteractionPrimitive(observed_dofs=[0], obs_space="velocity")
    with pytest.raises(TypeError, match="observed_dofs"):
        ep.InteractionPrimitive(observed_dofs=0)
    with pytest.raises(ValueError, match="noise_var"):
        ep.InteractionPrimitive(observed_dofs=[0], noise_var=-1.0)


def test_units_do_not_matter(small_toy):
    """Defaults work in any unit: metres instead of pixels give the same prediction."""
    a = _fit(ep.EnvironmentAdaptiveIP, small_toy)
    obs, _ = small_toy.observe(30)
    k = 1e-3
    b = ep.EnvironmentAdaptiveIP(observed_dofs=[0, 1]).fit(
        small_toy.train * k, small_toy.train_env * k, lengths=small_toy.train_lengths
    )
    pred = a.predict(obs, env=small_toy.test_env)
    pa = pred.mean
    pb = b.predict(obs * k, env=small_toy.test_env * k).mean
    # data rounded in other units: fits of T samples that amplify it by cond(Phi) (596 for
    # the default basis), solved with C = I + Lambda
    rel = tol(F64, size=small_toy.length, cond=596 * float(pred.precision_condition.max()))
    np.testing.assert_allclose(pa.numpy() * k, pb.numpy(), rtol=0, atol=rel * float(pb.abs().max()))


def test_samples_follow_the_predictive_band(small_toy):
    """Draws of the rollout scatter like the band without its observation-noise part."""
    m = _fit(ep.EnvironmentAdaptiveIP, small_toy)
    obs, _ = small_toy.observe(30)
    pred = m.predict(obs[0], env=small_toy.test_env[0])
    n = 4000
    draws = pred.sample(n, generator=torch.Generator().manual_seed(0))
    # Monte Carlo: a sample mean has the standard error s / sqrt(n), a sample std the relative
    # one 1 / sqrt(2 (n - 1)), s the rollout's band; every entry within six of them (measured
    # 1.8 and 1.0), plus rounding where s is 0 (the start, which every draw fixes)
    band = pred.band(noise=False)
    atol = tol(F64, size=4) * float(pred.mean.abs().max())
    err = (draws.mean(0) - pred.mean).abs()
    assert bool((err <= 6 * band / math.sqrt(n) + atol).all())
    err = (draws.std(0) - band).abs()
    assert bool((err <= 6 * band / math.sqrt(2 * (n - 1)) + atol).all())


def test_kept_tables_follow_refits_noise_changes_and_stay_bounded(small_toy, toy):
    m = _fit(ep.EnvironmentAdaptiveIP, small_toy)
    obs, _ = small_toy.observe(25)
    assert m.predict(obs, env=small_toy.test_env).std.isfinite().all()  # fills the tables
    # a refit on other data clears them: predictions equal a fresh model's
    m.fit(toy.train[:12], toy.train_env[:12], lengths=toy.train_lengths[:12])
    fresh = ep.EnvironmentAdaptiveIP([0, 1]).fit(
        toy.train[:12], toy.train_env[:12], lengths=toy.train_lengths[:12]
    )
    obs2, _ = toy.observe(25)
    a, b = m.predict(obs2, env=toy.test_env), fresh.predict(obs2, env=toy.test_env)
    assert torch.equal(a.t_star, b.t_star)
    _same(a, b)
    # a changed noise variance is a different table, not a stale one
    m.noise_var = fresh.noise_var = 0.05
    fresh.clear_cache()
    a, b = m.predict(obs2, env=toy.test_env), fresh.predict(obs2, env=toy.test_env)
    _same(a, b)
    # many observed lengths: the oldest tables go, the count stays bounded
    obs3, _ = toy.observe(60)
    for n_obs in range(5, 45, 2):
        assert m.predict(obs3[:, :n_obs], env=toy.test_env).std.isfinite().all()
    lengths = {k[1] for k in m.prior.strategy.tables}
    assert 0 < len(lengths) <= m.prior.strategy.max_lengths and max(lengths) == 43
    m.clear_cache()
    assert len(m.prior.strategy.tables) == 0
    _same(m.predict(obs2, env=toy.test_env), b)


def test_prepare_forms_every_table_a_loop_needs(small_toy):
    m = _fit(ep.EnvironmentAdaptiveIP, small_toy)
    obs, _ = small_toy.observe(20)
    expect = m.predict(obs, env=small_toy.test_env)
    m.clear_cache()
    assert m.prepare([20, 30], batch=True) is m
    kept = m.prior.strategy.tables
    kinds = {(k[0], k[1]) for k in kept}
    assert {
        (kind, n) for kind in ("place", "gram", "chol", "latent std", "maps") for n in (20, 30)
    } <= kinds

    def tensors(entry):
        return [x for x in entry if isinstance(x, torch.Tensor)]

    before = {k: [x.clone() for x in tensors(v)] for k, v in kept.items()}
    got = m.predict(obs, env=small_toy.test_env)
    assert torch.equal(got.t_star, expect.t_star)
    _same(got, expect)
    # nothing was formed on first use: every table was already whole (compared bit for bit:
    # the rows for t* < 2 are never written)
    assert m.prior.strategy.tables is kept and set(kept) == set(before)
    assert all(
        all(
            a.numpy().tobytes() == b.numpy().tobytes()
            for a, b in zip(tensors(v), before[k], strict=True)
        )
        for k, v in kept.items()
    )
    with pytest.raises(ValueError, match="n_observed"):
        m.prepare(2)
    for bad in (2.5, "50", [30, 1.5]):
        with pytest.raises(TypeError, match="n_observed must be an int"):
            m.prepare(bad)
    with pytest.raises(ValueError, match="at most 8"):
        m.prepare(list(range(3, 13)))
    assert ep.InteractionPrimitive([0], obs_space="forcing").fit(small_toy.train).prepare(20)


def test_moving_the_model_drops_the_kept_tables(small_toy):
    """.to() / .float() / .double() rebuild nothing but the buffers: the kept tables (formed on
    the old dtype or device) are dropped and formed again, so predictions still work and agree."""
    m = _fit(ep.EnvironmentAdaptiveIP, small_toy)
    obs, _ = small_toy.observe(25)
    ref = m.predict(obs, env=small_toy.test_env)
    assert ref.std.isfinite().all() and len(m.prior.strategy.tables) > 0
    m.float()
    assert len(m.prior.strategy.tables) == 0 and len(m.prior.strategy.consts) == 0
    p32 = m.predict(obs.float(), env=small_toy.test_env.float())
    assert p32.mean.dtype == torch.float32 and p32.std.dtype == torch.float32
    # the state rounded to float32 once (eps32, moved by cond(C) through the solve with
    # C = I + Lambda) and the maths' sums over T' n rows in float32 (measured 1.5e-7 of the
    # largest value: margin > 1e4)
    rel32 = tol(torch.float32, size=float(ref.precision_condition.max()) + 25 * 2)
    atol = rel32 * float(ref.mean.abs().max())
    torch.testing.assert_close(p32.mean.double(), ref.mean, rtol=0, atol=atol)
    # a start in float64 (a tensor or a list) is the float32 model's: a float32 prediction
    # that starts there (to float32 rounding of the start and of the rollout's first step)
    start = ref.mean[0, 0] + 3.0
    for given in (start, start.tolist()):
        s32 = m.predict(obs[0].float(), env=small_toy.test_env[0].float(), start=given)
        assert s32.mean.dtype == torch.float32 and s32.std.dtype == torch.float32
        bound = tol(torch.float32, size=m.n_dofs + 25 * 2) * float(start.abs().max())
        torch.testing.assert_close(s32.mean[0].double(), start, rtol=0, atol=bound)
    m.double()  # back, with the float32-rounded state: close to, not equal to, the first
    again = m.predict(obs, env=small_toy.test_env)
    assert again.std.dtype == torch.float64
    torch.testing.assert_close(again.std, ref.std, rtol=rel32, atol=0)
    assert torch.equal(again.t_star, ref.t_star)


def test_a_predictions_band_is_its_own_whatever_the_model_does_next(small_toy):
    """std is read on demand; it comes from the prediction's own factors and noise, not from
    tables kept (or re-formed) after a change to the model: a move, a cleared cache or a new
    noise variance between predict and .std leave the band as it was."""
    m = _fit(ep.EnvironmentAdaptiveIP, small_toy)
    obs, _ = small_toy.observe(25)
    env = small_toy.test_env
    preds = [m.predict(obs, env=env) for _ in range(3)]
    one = m.predict(obs[2], env=env[2])
    expect = preds[0].std.clone()  # the band before anything changes
    m.float().double()  # rounds the state, drops the tables
    # (from the tables rounded to float32 at most, eps32 of the band)
    rel = tol(torch.float32)
    torch.testing.assert_close(preds[0].std, expect, rtol=rel, atol=0)
    m.clear_cache()
    torch.testing.assert_close(preds[1].std, expect, rtol=rel, atol=0)
    m.noise_var = 0.2
    assert m.predict(obs, env=env).std.isfinite().all()  # tables for the new noise
    torch.testing.assert_close(preds[2].std, expect, rtol=rel, atol=0)
    torch.testing.assert_close(one.std, expect[2], rtol=rel, atol=0)


class _TrainableLinear(ep.EnvironmentLikelihood):
    """A linear h(theta) = W theta whose W is a trainable parameter (a plug-in under
    training), fixed noise."""

    def __init__(self):
        super().__init__()
        self.register_buffer("noise_var", torch.empty(0, dtype=torch.float64))
        self.w = None

    def fit(self, theta, env):
        theta, env = self.check_pairs(theta, env)
        self.w = torch.nn.Parameter(torch.linalg.lstsq(theta, env).solution.T.contiguous())
        self.noise_var = torch.full((env.shape[1],), 0.1, dtype=env.dtype)
        return self

    def forward(self, theta):
        return theta @ self.w.T


class _KeyedTrainableLinear(_TrainableLinear):
    """_TrainableLinear that declares h reads nothing but its parameters and buffers, so
    its rows may be kept (while it is not being trained)."""

    def cache_key(self):
        return super().cache_key()  # its tensors' identity and version


def test_kept_tables_follow_the_likelihood_and_keep_its_gradients(small_toy):
    """The e* rows at the prior mean are kept per state of the likelihood: swapping it or
    editing it in place is seen at once, and a likelihood being trained gets gradients even
    after a no_grad prediction kept rows without them: one that no key describes (formed on
    every call) and one keyed by its tensors (kept under no_grad, formed with autograd while
    a parameter requires a gradient)."""
    m = _fit(ep.EnvironmentAdaptiveIP, small_toy)
    obs, _ = small_toy.observe(25)
    env = small_toy.test_env * 1.3

    def fresh_prediction(model):
        clone = copy.deepcopy(model)
        clone.clear_cache()
        return clone.predict(obs, env=env)

    m.predict(obs, env=env).std  # noqa: B018 - fills the tables
    with torch.no_grad():
        m.env_likelihood.weight.mul_(3.0)
    a, b = m.predict(obs, env=env), fresh_prediction(m)
    _same(a, b)
    m.env_likelihood = ep.LinearEnvironmentLikelihood(ridge=10.0).fit(m.demo_theta, m.demo_env)
    a, b = m.predict(obs, env=env), fresh_prediction(m)
    _same(a, b)

    for lik in (_TrainableLinear, _KeyedTrainableLinear):  # formed on every call, or keyed
        _check_a_trained_likelihood_s_gradient(lik(), small_toy, obs, env)


def _check_a_trained_likelihood_s_gradient(lik, small_toy, obs, env):
    t = ep.EnvironmentAdaptiveIP([0, 1], env_likelihood=lik)
    t.fit(small_toy.train, small_toy.train_env, lengths=small_toy.train_lengths)
    with torch.no_grad():
        t.predict(obs, env=env)  # a validation pass keeps nothing that needs a gradient
    loss = t.predict(obs, env=env).mean.square().mean()
    (grad,) = torch.autograd.grad(loss, t.env_likelihood.w)
    # against a central difference along a random direction
    v = torch.randn(grad.shape, dtype=grad.dtype, generator=torch.Generator().manual_seed(0))
    w0 = t.env_likelihood.w.detach().clone()
    eps = 2e-5 * float(w0.abs().max())  # w is ~5e-4: a step relative to it
    with torch.no_grad():
        vals = []
        for step in (eps, 2 * eps):  # and the step doubled, for the truncation
            for sign in (1, -1):
                t.env_likelihood.w.copy_(w0 + sign * step * v)
                vals.append(t.predict(obs, env=env).mean.square().mean())
        t.env_likelihood.w.copy_(w0)
    fd = float((vals[0] - vals[1]) / (2 * eps))
    fd2 = float((vals[2] - vals[3]) / (4 * eps))
    # the difference's rounding (eps |loss| / step, a mean of squares) and its h^2
    # truncation (measured 7e-7 relative)
    rel = fd_tol(eps, float(loss.detach()), fd, trunc=abs(fd2 - fd) / 3)
    assert float((grad * v).sum()) == pytest.approx(fd, rel=rel)
    with torch.no_grad():
        before = t.predict(obs, env=env).mean
        t.env_likelihood.w.mul_(2.0)  # an optimiser step
        assert not torch.allclose(t.predict(obs, env=env).mean, before)


def test_kept_tables_under_inference_mode_threads_and_gradients(small_toy):
    m = _fit(ep.EnvironmentAdaptiveIP, small_toy)
    obs, _ = small_toy.observe(30)
    env = small_toy.test_env
    with torch.inference_mode():
        first = m.predict(obs, env=env)
        s_first = first.std
    later = m.predict(obs, env=env)  # the tables made inside inference mode can be filled
    rel = _rel(first)
    torch.testing.assert_close(later.std, s_first, rtol=0, atol=rel * float(s_first.max()))
    assert torch.equal(later.t_star, first.t_star)
    # a batch whose observation needs gradients takes the path autograd follows
    o = obs.clone().requires_grad_()
    m.predict(o, env=env).mean.sum().backward()
    v = torch.randn(obs.shape, dtype=obs.dtype, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        fd = (
            m.predict(obs + 1e-5 * v, env=env).mean.sum()
            - m.predict(obs - 1e-5 * v, env=env).mean.sum()
        ) / 2e-5
    # the mean is linear in the frames at fixed t*: the difference's rounding only, eps
    # sum |mean| / step (measured 8e-8 relative)
    terms = float(m.predict(obs, env=env).mean.abs().sum())
    assert float((o.grad * v).sum()) == pytest.approx(float(fd), rel=fd_tol(1e-5, terms, float(fd)))
    # predictions from several threads at once, more lengths than are kept: all correct
    lengths, expect = list(range(6, 31, 2)), {}
    for n in lengths:
        p = m.predict(obs[:, :n], env=env)
        expect[n] = (p.mean, p.std)
    errors = []

    def work(seed):
        g = torch.Generator().manual_seed(seed)
        try:
            for _ in range(40):
                n = lengths[int(torch.randint(len(lengths), (1,), generator=g))]
                p = m.predict(obs[:, :n], env=env)
                for x, y in zip((p.mean, p.std), expect[n], strict=True):
                    assert float((x - y).abs().max()) <= rel * float(y.abs().max())
        except Exception as err:  # reported below
            errors.append(repr(err))

    threads = [threading.Thread(target=work, args=(i,)) for i in range(3)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert errors == []
    assert m.prepare(np.int64(30)) is m


def test_kept_tables_stay_within_their_byte_budget(small_toy):
    """What is kept stays within the strategy's budget, and a table larger than half of it
    is never made: those predictions form it per call, with the same numbers."""
    m = _fit(ep.EnvironmentAdaptiveIP, small_toy)
    obs, _ = small_toy.observe(25)
    expect = m.predict(obs, env=small_toy.test_env)
    expect_std = expect.std
    m.prediction_strategy = KeptTables(max_bytes=2 * 2**20)  # a small budget, to see it hold
    for n_obs in range(5, 26, 2):  # more lengths than fit
        assert m.predict(obs[:, :n_obs], env=small_toy.test_env).std.isfinite().all()
        assert m.prior.strategy.nbytes <= 2 * 2**20
    # a budget so small that no table fits: nothing is kept, the numbers do not move
    m.prediction_strategy = KeptTables(max_bytes=4096)
    got = m.predict(obs, env=small_toy.test_env)
    assert len(m.prior.strategy.tables) == 0
    assert torch.equal(got.t_star, expect.t_star)
    rel = _rel(expect)
    torch.testing.assert_close(
        got.mean, expect.mean, rtol=0, atol=rel * float(expect.mean.abs().max())
    )
    torch.testing.assert_close(got.std, expect_std, rtol=0, atol=rel * float(expect_std.max()))


def test_the_prediction_strategy_read_back_is_the_one_in_use(small_toy):
    """model.prediction_strategy is what predictions keep now (its nbytes counts what they
    kept), not the empty template it was set from; setting it still starts empty."""
    m = _fit(ep.EnvironmentAdaptiveIP, small_toy)
    obs, _ = small_toy.observe(25)
    m.predict(obs, env=small_toy.test_env).std  # noqa: B018
    assert m.prediction_strategy is m.prior.strategy and m.prediction_strategy.nbytes > 0
    m.prediction_strategy = KeptTables(max_bytes=2**20)
    assert m.prediction_strategy.nbytes == 0 and m.prediction_strategy.max_bytes == 2**20
    m.predict(obs, env=small_toy.test_env)
    assert 0 < m.prediction_strategy.nbytes <= 2**20
    unfitted = ep.InteractionPrimitive([0, 1])
    assert isinstance(unfitted.prediction_strategy, KeptTables)


def test_gradients_reach_e_star_and_likelihood_buffers_in_a_batch(small_toy):
    m = _fit(ep.EnvironmentAdaptiveIP, small_toy)
    obs, _ = small_toy.observe(30)
    m.predict(obs, env=small_toy.test_env).std  # noqa: B018 - tables warm
    e = small_toy.test_env.clone().requires_grad_()
    m.predict(obs, env=e).mean.sum().backward()  # a batch, e* needing gradients
    v = torch.randn(e.shape, dtype=e.dtype, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        e0 = small_toy.test_env
        # a step of 1e-2 (the heights are ~100 px): t* stays, and the mean is linear in e* there
        fd = (
            m.predict(obs, env=e0 + 1e-2 * v).mean.sum()
            - m.predict(obs, env=e0 - 1e-2 * v).mean.sum()
        ) / 2e-2
        same = m.predict(obs, env=e0 + 1e-2 * v).t_star
    assert torch.equal(same, m.predict(obs, env=e0).t_star)
    # linear in e* at a fixed t*: the difference's rounding only, eps terms / h
    terms = float(m.predict(obs, env=e0).mean.abs().sum())
    assert float((e.grad * v).sum()) == pytest.approx(float(fd), rel=fd_tol(1e-2, terms, float(fd)))
    # a learned env noise set as the likelihood's buffer: its gradient is kept
    log_nv = m.env_likelihood.noise_var.detach().log().clone().requires_grad_()
    for b in (1, 3):
        m.env_likelihood.noise_var = log_nv.exp()
        loss = m.predict(obs[:b], env=small_toy.test_env[:b]).mean.square().mean()
        (g,) = torch.autograd.grad(loss, log_nv)
        with torch.no_grad():
            vals = []
            for step in (1e-4, 2e-4):  # and the step doubled, for the truncation
                for sign in (1, -1):
                    m.env_likelihood.noise_var = (log_nv + sign * step).exp()
                    vals.append(m.predict(obs[:b], env=small_toy.test_env[:b]).mean.square().mean())
        fd = float((vals[0] - vals[1]) / 2e-4)
        fd2 = float((vals[2] - vals[3]) / 4e-4)
        # the difference's rounding, eps |loss| / step with the loss ~1e4 px^2, and its h^2
        # truncation (measured 2.5e-8 relative)
        rel = fd_tol(1e-4, float(loss.detach()), fd, trunc=abs(fd2 - fd) / 3)
        assert float(g.sum()) == pytest.approx(fd, rel=rel)
    # many states of the likelihood leave one kept entry per kind, not one per state
    m.env_likelihood.noise_var = log_nv.detach().exp()
    for _ in range(20):
        with torch.no_grad():
            m.env_likelihood.weight.mul_(1.01)
            m.predict(obs, env=small_toy.test_env)
    kinds = [k[0] for k in m.prior.strategy.consts if isinstance(k, tuple)]
    assert kinds.count("env_prior") == 1 and kinds.count("env info") == 1


def test_a_noise_var_too_small_to_factor_is_refused_at_fit_and_when_set(small_toy):
    """noise_var = 1e-30 makes the frames' precision I + W^T W / sigma^2 impossible to factor
    in float64 (below 100 eps r |w|^2, the floor a load already applied). fit used to accept
    it and every prediction then raised torch's LinAlgError; fit refuses it now, naming
    noise_var, and so does setting it on a fitted model, which then keeps its value."""
    obs, _ = small_toy.observe(20)
    with pytest.raises(
        ValueError,
        match=r"^InteractionPrimitive\.fit: the noise variance in effect \(1e-30: noise_var",
    ):
        _fit(ep.InteractionPrimitive, small_toy, noise_var=1e-30)
    m = _fit(ep.InteractionPrimitive, small_toy, noise_var=1e-2)
    before = m.predict(obs[0]).mean
    with pytest.raises(ValueError, match=r"^noise_var=1e-30: .*smallest whose frames' precision"):
        m.noise_var = 1e-30
    assert m.noise_var == 1e-2 and m.config["noise_var"] == 1e-2
    assert torch.equal(m.predict(obs[0]).mean, before)
