"""Edges of InteractionPrimitive.fit checked against what the stored values mean: the demos'
bounds, ``lengths`` (the rate and the raw lengths given to the held-out search), the
standardisation's thresholds, the first frame's velocity, the stored theta and its moments
against numpy, the cov_reg shrinkage (fixed and "auto") and the buffers fit stores with their
dtypes. Small fits with explicit noise levels (fast)."""

import math

import numpy as np
import pytest
import torch
from conftest import module_scope, tol

import eaip_torch as ep
import eaip_torch.noise as noise
from eaip_torch.dmp import derivatives
from eaip_torch.noise import COV_REG_GRID
from eaip_torch.primitives import EnvironmentAdaptiveIP, InteractionPrimitive

F64 = torch.float64


def smooth_demos(s=6, t=40, n=3, seed=0):
    """(S, T, N) smooth random trajectories: three sine modes plus a ramp per DoF."""
    g = torch.Generator().manual_seed(seed)
    x = torch.linspace(0, 1, t, dtype=F64)
    c = torch.randn(s, n, 3, generator=g, dtype=F64)
    y = sum(c[:, :, k, None] * torch.sin((k + 1) * math.pi * x) for k in range(3))
    y = y + torch.linspace(0, 1, n, dtype=F64)[:, None] * x
    return y.transpose(1, 2).contiguous()


def ip(**kw):
    kw.setdefault("n_basis", 5)
    kw.setdefault("noise_var", 1e-3)
    return InteractionPrimitive([0], **kw)


def sigma(m):
    f = m.theta_factor
    return (f @ f.T).numpy()


# --- the demos' bounds ----------------------------------------------------------------------
def test_two_demonstrations_and_ten_frames_are_enough():
    y = smooth_demos(s=2, t=10)
    m = ip().fit(y)
    assert m.demo_theta.shape[0] == 2
    with pytest.raises(ValueError, match="at least 2 demonstrations"):
        ip().fit(y[:1])
    with pytest.raises(ValueError, match="at least 10 frames"):
        ip().fit(smooth_demos(s=2, t=9))


def test_frames_needed_are_half_the_basis_functions_rounded_down():
    # n_basis = 23: at least 11 frames (23 // 2), so 11 frames are enough
    y11 = smooth_demos(s=3, t=11)
    assert ip(n_basis=23).fit(y11).is_fitted
    # n_basis = 24: at least 12 frames, so 11 are too few, and the message says 12
    with pytest.raises(ValueError, match=r"at least 12 frames .*n_basis=24"):
        ip(n_basis=24).fit(y11)
    assert ip(n_basis=24).fit(smooth_demos(s=3, t=12)).is_fitted


def test_observed_dof_beyond_the_demos_is_refused_by_name():
    y = smooth_demos(n=3)
    with pytest.raises(ValueError, match=r"observed_dofs \[3\].*N=3"):
        InteractionPrimitive([3], n_basis=5, noise_var=1e-3).fit(y)
    InteractionPrimitive([2], n_basis=5, noise_var=1e-3).fit(y)  # the last DoF is fine


# --- lengths ----------------------------------------------------------------------------------
def test_rate_is_one_in_float64_without_lengths():
    m = ip().fit(smooth_demos())
    assert m.rate.dtype == F64
    assert float(m.rate) == 1.0


def test_rate_is_frames_over_mean_raw_length():
    y = smooth_demos()
    lens = [20, 30, 40, 50, 60, 3]
    m = ip().fit(y, lengths=lens)
    assert m.rate.dtype == F64
    assert float(m.rate) == pytest.approx(40 / np.mean(lens), rel=tol(F64, size=len(lens) + 1))


def test_eaip_passes_lengths_on():
    y = smooth_demos()
    env = torch.linspace(0, 1, 6, dtype=F64)[:, None]
    m = EnvironmentAdaptiveIP([0], n_basis=5, noise_var=1e-3, env_noise_var=1e-2)
    m.fit(y, env, lengths=[80] * 6)
    assert float(m.rate) == pytest.approx(0.5, rel=tol(F64, size=7))  # a mean of 6, a ratio


@pytest.mark.parametrize(
    "lens",
    [[40] * 5, [40] * 7, [40, 40, 40, 40, 40, 2], [2] * 6],
    ids=["short", "long", "one_below_3", "all_below_3"],
)
def test_bad_lengths_are_refused(lens):
    with pytest.raises(ValueError, match=r"lengths must have shape \(6,\)"):
        ip().fit(smooth_demos(), lengths=lens)


def test_raw_lengths_reach_the_held_out_search(monkeypatch):
    seen = []
    original = noise.select_noise

    def spy(fold_prior, z, lengths, *a, **kw):
        seen.append(lengths.clone())
        return original(fold_prior, z, lengths, *a, **kw)

    monkeypatch.setattr(noise, "select_noise", spy)
    lens = [30, 35, 40, 45, 50, 55]
    ip(noise_var="auto").fit(smooth_demos(), lengths=lens)
    assert seen and all(torch.equal(v, torch.tensor(lens, dtype=F64)) for v in seen)
    seen.clear()
    ip(noise_var="auto").fit(smooth_demos())
    assert seen and all(torch.equal(v, torch.full((6,), 40.0, dtype=F64)) for v in seen)


# --- standardisation ------------------------------------------------------------------------
@pytest.fixture(scope=module_scope)
def odd_scales():
    """DoF 0 ordinary; DoF 1 a tiny wiggle (1e-8) on a large offset (1e6): under the relative
    threshold 1e-12 (1 + |loc|), so unit scale; DoF 2 alternating +-1.5e-12 about exactly 0:
    above 1e-12 (1 + 0), so kept; DoF 3 constant."""
    y = smooth_demos(s=6, t=40, n=4)
    wiggle = smooth_demos(s=6, t=40, n=1, seed=1)[..., 0]
    y[..., 1] = 1e6 + 1e-8 * wiggle
    sign = torch.tensor([1.0, -1.0], dtype=F64).repeat(20)
    y[..., 2] = 1.5e-12 * sign
    y[..., 3] = 0.25
    return y, ip().fit(y)


def test_scale_thresholds_are_relative_to_the_offset(odd_scales):
    y, m = odd_scales
    std = y.numpy().reshape(-1, 4).std(0)
    # DoF 1 is under the standardisation's rule, a spread at most 1e-12 (1 + |mean|) counts
    # as none (the fixture's premise; measured 1.8e-8 against 1e-6): unit scale
    assert std[1] <= 1e-12 * (1 + abs(float(y[..., 1].mean()))) and float(m.scale[1]) == 1.0
    # spreads of S T values: eps S T relative, of deviations from a mean 0 (DoF 2) or of
    # the size of the values (DoF 0)
    rel = tol(F64, size=y.shape[0] * y.shape[1])
    assert float(m.scale[2]) == pytest.approx(1.5e-12, rel=rel)
    assert float(m.scale[3]) == 1.0
    ratio = 1 + float(np.abs(y.numpy()[..., 0]).max()) / std[0]
    assert float(m.scale[0]) == pytest.approx(std[0], rel=rel * ratio)


def test_a_spread_whose_variance_overflows_is_refused_by_name():
    """The band is the standardised variance times scale^2: a DoF (or an environment
    parameter) whose spread, or its square, float64 cannot hold (here 1e160) used to fit
    without a word and predict NaN; it is refused, naming the argument and the DoF, and so is
    one whose mean overflows. 1e150 (a square of about 1e300, finite) still fits and predicts
    finite values."""
    y = smooth_demos(s=6, t=40, n=3)
    big = y.clone()
    big[..., 1] *= 1e160
    with pytest.raises(
        ValueError, match=r"demos has DoF\(s\) \[1\] whose spread overflows float64"
    ):
        ip().fit(big)
    ok = y.clone()
    ok[..., 1] *= 1e150
    p = ip().fit(ok).predict(ok[0, :12, :1])
    assert bool(torch.isfinite(p.mean).all()) and bool(torch.isfinite(p.std).all())
    env = torch.linspace(1.0, 2.0, 6, dtype=F64)[:, None]
    off = y.clone()
    off[..., 2] += 1e307  # finite values, but their sum, so their mean, overflows: said so
    with pytest.raises(ValueError, match=r"demos has DoF\(s\) \[2\] whose mean overflows"):
        ip().fit(off)
    with pytest.raises(ValueError, match=r"env has parameter\(s\) \[0\] whose spread overflows"):
        EnvironmentAdaptiveIP([0], n_basis=5, noise_var=1e-3).fit(y, env * 1e160)


def test_forcing_scale_keeps_a_tiny_spread(odd_scales):
    _, m = odd_scales
    fs = m.forcing_scale
    assert 0 < float(fs[1]) < 1e-3  # DoF 1's forcing is tiny (z ~ 1e-8): kept, not 1
    assert float(fs[3]) == 1.0  # a constant DoF has no forcing: the unit fallback


def test_shrinkage_adds_columns_only_where_a_parameter_varies(odd_scales):
    y, _ = odd_scales
    m = ip(cov_reg=0.5).fit(y)
    theta = m.demo_theta.numpy()
    var = theta.var(0)
    assert (var == 0).any()  # the constant DoF's weights and goal are exactly 0
    f = m.theta_factor
    assert f.shape[1] == int(m.n_sample) + int((var > 0).sum())
    assert bool((f.abs().sum(0) > 0).all())


# --- theta, its moments and the first frame's velocity --------------------------------------
def test_theta_and_moments_against_numpy():
    y = smooth_demos()
    m = ip().fit(y)
    z = (y - m.loc) / m.scale
    for i in range(6):  # each demonstration's DMP fit on its own
        ref = m.dmp.fit(z[i : i + 1]).reshape(-1)
        # the same fit, batched or not: eps T of theta's size
        atol = tol(F64, size=y.shape[1]) * float(ref.abs().max())
        torch.testing.assert_close(m.demo_theta[i], ref, rtol=0, atol=atol)
    theta = m.demo_theta.numpy()
    # moments of S = 6 fits: eps S of the values' (and their squares') size
    t = tol(F64, size=theta.shape[0])
    np.testing.assert_allclose(
        m.theta_mean.numpy(), theta.mean(0), rtol=0, atol=t * np.abs(theta).max()
    )
    cov = np.cov(theta.T, bias=True)
    np.testing.assert_allclose(sigma(m), cov, rtol=0, atol=t * np.abs(theta).max() ** 2)
    assert int(m.n_sample) == np.linalg.matrix_rank(theta - theta.mean(0)) == 5


def test_start_velocity_uses_the_dmp_savgol_window():
    y = smooth_demos(t=40)
    m = ip(savgol_window=9).fit(y)
    z = (y - m.loc) / m.scale
    v0 = derivatives(z, 1.0 / 39, "savgol", 9)[0][:, 0]  # the whole demos, window 9
    # a mean of S window sums (9 terms over dt, and the edge's off-centre stencil)
    atol = tol(F64, size=9 + y.shape[0]) * float(z.abs().max()) * 39 * 9
    torch.testing.assert_close(m.start_vel_mean, v0.mean(0), rtol=0, atol=atol)


def test_fixed_shrinkage_is_a_fraction_of_each_variance():
    y = smooth_demos()
    m = ip(cov_reg=0.5).fit(y)
    theta = m.demo_theta.numpy()
    ref = np.cov(theta.T, bias=True) + 0.5 * np.diag(theta.var(0))
    atol = tol(F64, size=theta.shape[0]) * np.abs(theta).max() ** 2  # moments of S fits
    np.testing.assert_allclose(sigma(m), ref, rtol=0, atol=atol)
    assert m.cov_reg_selected.numel() == 0 and m.cov_reg_selected.dtype == F64
    assert m.cov_reg_curve.numel() == 0 and m.cov_reg_curve.dtype == F64


# --- cov_reg="auto" -------------------------------------------------------------------------
@pytest.fixture(scope=module_scope)
def auto_cov():
    y = smooth_demos()
    return y, ip(cov_reg="auto").fit(y)


def test_auto_cov_reg_stores_its_choice_and_curve(auto_cov):
    _, m = auto_cov
    c = m.cov_reg_selected
    curve = m.cov_reg_curve
    assert c.dtype == F64 and c.shape == () and curve.dtype == F64
    assert curve.shape == (2, len(COV_REG_GRID))
    assert curve[0].tolist() == list(COV_REG_GRID)
    assert float(c) == COV_REG_GRID[int(curve[1].argmax())]
    sel = m.noise_selection
    assert sel.cov_reg == float(c) and math.isfinite(sel.score) and sel.seconds > 0


def test_auto_cov_reg_prior_is_the_fixed_fit_at_its_choice(auto_cov):
    y, m = auto_cov
    c = float(m.cov_reg_selected)
    assert c > 0  # these few demos choose a shrinkage: the prior is formed again with it
    fixed = ip(cov_reg=c).fit(y)
    torch.testing.assert_close(m.theta_factor, fixed.theta_factor, rtol=0, atol=0)
    theta = m.demo_theta.numpy()
    ref = np.cov(theta.T, bias=True) + c * np.diag(theta.var(0))
    atol = tol(F64, size=theta.shape[0]) * np.abs(theta).max() ** 2  # moments of S fits
    np.testing.assert_allclose(sigma(m), ref, rtol=0, atol=atol)


# --- the buffers of the noise selection -----------------------------------------------------
def test_fixed_noise_leaves_empty_float64_buffers():
    m = ip().fit(smooth_demos())
    # what fit records of its noise and cov_reg searches (the state_dict's names)
    searches = ("noise_selected", "noise_curve", "env_noise_curve", "noise_folds")
    for name in (*searches, "cov_reg_selected", "cov_reg_curve"):
        buf = getattr(m, name)
        assert buf.numel() == 0 and buf.dtype == F64, name
    assert m.noise_selection is None


def test_auto_noise_buffers_and_selection():
    m = ip(noise_var="auto").fit(smooth_demos())
    assert m.noise_folds.dtype == F64 and m.noise_folds.tolist() == [6.0, 6.0]
    assert m.env_noise_curve.numel() == 0 and m.env_noise_curve.dtype == F64
    assert m.noise_curve.dtype == F64 and m.noise_curve.shape[0] == 2
    assert m.noise_selected.dtype == F64
    sel = m.noise_selection
    assert sel.seconds > 0  # the fit's own selection, not one formed again from buffers
    assert float(m.noise_selected) == sel.noise_var


def test_fit_takes_tensors_that_require_grad_and_names_an_empty_env(small_toy):
    """fit is closed form: demonstrations, e and lengths that require grad are taken as their
    values (the fit used to fail deep in a deepcopy); an env of shape (S, 0) is refused
    naming env and the k >= 1 it needs (it failed in a float() of None)."""
    d = small_toy
    demos = torch.as_tensor(d.train).clone().requires_grad_()
    env = torch.as_tensor(d.train_env).clone().requires_grad_()
    m = ep.EnvironmentAdaptiveIP([0, 1], noise_var=1e-2, env_noise_var=0.05)
    m.fit(demos, env, lengths=d.train_lengths)
    ref = ep.EnvironmentAdaptiveIP([0, 1], noise_var=1e-2, env_noise_var=0.05)
    ref.fit(d.train, d.train_env, lengths=d.train_lengths)
    obs, _ = d.observe(25)
    assert torch.equal(
        m.predict(obs[0], env=d.test_env[0]).mean, ref.predict(obs[0], env=d.test_env[0]).mean
    )
    assert not any(b.requires_grad for b in m.buffers())
    with pytest.raises(ValueError, match=r"env must have shape \(\d+, k\) with k >= 1"):
        ep.EnvironmentAdaptiveIP([0, 1]).fit(d.train, torch.empty(len(d.train), 0))


def test_a_fitted_model_holds_its_own_copy_of_what_it_was_fitted_on(small_toy):
    """Editing the caller's demonstrations, env or lengths after fit (a float64 tensor or
    array, which a model could have kept without a copy) changes neither the model's state,
    nor its predictions, nor what it saves."""
    d = small_toy
    demos, env = torch.as_tensor(d.train).clone(), torch.as_tensor(d.train_env).clone()
    lengths = np.asarray(d.train_lengths, dtype=np.float64).copy()
    m = ep.EnvironmentAdaptiveIP([0], noise_var=1e-2, env_noise_var=0.05)
    m.fit(demos, env.numpy(), lengths=lengths)
    state = {k: v.clone() for k, v in m.state_dict().items()}
    obs, _ = d.observe(25)
    want = m.predict(obs[0, :, :1], env=d.test_env[0]).mean
    demos.mul_(100.0)
    env.mul_(100.0)  # the array given was a view of this tensor's memory
    lengths *= 3
    assert all(torch.equal(v, state[k]) for k, v in m.state_dict().items())
    assert torch.equal(m.predict(obs[0, :, :1], env=d.test_env[0]).mean, want)


@pytest.mark.parametrize("unit", [1.0, 1e3, 1e-3])
def test_a_dof_constant_in_every_demonstration_has_no_band(unit):
    """A DoF that never moves (a gripper held closed) keeps a unit scale in place of its spread
    of 0. Its band was sigma times that unit scale, in whatever units it came in (0.065 m, mm
    or km alike); the model knows its one value, so the band there is 0, and the moving DoFs'
    bands are those of the model without it."""
    from eaip_torch.experiment import toy_experiment_data

    d = toy_experiment_data(observe="partial", n_train_per_object=4, n_test_per_object=1)
    tr, te = d.train, d.test
    held = torch.full_like(tr.demos[..., :1], 0.25 * unit)
    with_it = InteractionPrimitive([0]).fit(torch.cat([tr.demos, held], -1), lengths=tr.lengths)
    without = InteractionPrimitive([0]).fit(tr.demos, lengths=tr.lengths)
    obs, _ = te.observe(100, [0])
    p, q = with_it.predict(obs), without.predict(obs)
    assert torch.equal(p.mean[..., 2], torch.full_like(p.mean[..., 2], 0.25 * unit))
    # the latent part of a DoF whose every parameter is 0: rounding of nothing
    assert float(p.std[..., 2].abs().max()) <= tol() * 0.25 * unit
    # the same choices and factor, rounded apart over the band's r^2 products
    rel = float(((p.std[..., :2] - q.std) / q.std).abs().max())
    assert rel <= tol(size=with_it.prior.rank**2), rel
