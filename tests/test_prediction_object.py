"""The Prediction object (``sample``, ``std``'s batch handling, ``within_limits``) and the
model's ``prepare``, ``predict(start=...)`` and the frames' rows, each against a reference that
does not share the code under test: the DMP rollout of the posterior (its mean, and its
covariance pushed through the rollout's Jacobian), the unprepared model, and a dense solve
of the latent posterior from the rows."""

import copy
import math

import numpy as np
import pytest
import torch
from conftest import TOL_SCALE, module_scope, tol

import eaip_torch as ep
from eaip_torch.strategy import KeptTables, PerCall


@pytest.fixture(scope=module_scope)
def ip(small_toy):
    """An IP that observes DoF 0 (x) and predicts DoF 1, explicit noise (a fast fit). These
    tests are of the rollout of the posterior (eq 1 from the start): ``from_present=False``;
    the continuation from the present is tested in test_present.py."""
    m = ep.InteractionPrimitive(observed_dofs=[0], noise_var=0.01, from_present=False)
    return m.fit(small_toy.train, lengths=small_toy.train_lengths)


@pytest.fixture(scope="module")
def obs(small_toy):
    frames, _ = small_toy.observe(30)
    return frames[..., :1]  # (B, 30, 1)


def _rollout(m, pred, theta=None):
    """The DMP rollout (eq 1) of ``theta`` (default: the posterior mean) from the prediction's
    start state: the start positions it fixes and the demonstrations' mean start velocity."""
    theta = pred.theta if theta is None else theta
    v0 = m.start_vel_mean * m.scale
    return m.dmp.rollout(theta, pred.mean[0], v0, length=m.length)


def _kappa(m, n_obs: int) -> float:
    """A bound on the condition number of the latent posterior precision C = I + sum_t
    (H_t F)^T (H_t F) / sigma^2 over n_obs frames: 1 + n_obs max_t |H_t F|^2 / sigma^2."""
    p = m.prior
    od = list(m.observed_dofs)
    return 1 + n_obs * float(p.position_factor[od].square().sum((0, 2)).max()) / p.noise_var


def _rollout_atol(m, values) -> float:
    """Two routes to one trajectory from the same theta or latent draw (the DMP's rollout of
    eq 1 and the model's latent map): its T steps and the r terms of theta = mu + F z, eps
    (T + r) of the trajectory's size."""
    return tol(torch.float64, size=m.length + m.prior.rank) * float(values.abs().max())


def _mean_atol(m, n_obs: int, values, extra: int = 0) -> float:
    """Two computations of one posterior mean trajectory (batched or not, kept tables or not):
    sums over the T N steps and ``extra`` rows, solved with C (conditioning <= _kappa), of the
    trajectory's size."""
    size = m.length * m.n_dofs + extra + m.prior.rank
    return tol(torch.float64, size=size, cond=_kappa(m, n_obs)) * float(values.abs().max())


# --- sample ----------------------------------------------------------------------------------
def test_sample_default_is_one_draw_and_k_one_is_allowed(ip, obs):
    pred = ip.predict(obs[0])
    t = ip.length
    assert pred.sample().shape == (1, t, 2)
    assert pred.sample(1).shape == (1, t, 2)
    assert pred.sample(5).shape == (5, t, 2)
    with pytest.raises(ValueError, match="k"):
        pred.sample(0)


def test_more_draws_than_memory_holds_are_refused_naming_k(ip, obs):
    """k draws that would outgrow any machine's memory are a ValueError naming k, the draws'
    shape and the memory they need, before anything is allocated (the allocator's own failure
    named neither); a batched prediction's too."""
    pred = ip.predict(obs[0])
    with pytest.raises(ValueError, match=r"k = 1000000000000 draws of shape \(\d+, 2\) need"):
        pred.sample(10**12)
    batched = ip.predict(obs[:2])
    with pytest.raises(ValueError, match=r"k = 10000000000 draws of shape \(2, \d+, 2\)"):
        batched.sample(10**10)
    assert batched.sample(3).shape == (3, 2, ip.length, 2)


def test_samples_scatter_as_the_posterior_pushed_through_the_rollout(ip, obs):
    """Draws reproduce per seed; their mean is the predicted mean and their covariance at a
    few steps is J Sigma J^T, Sigma the posterior covariance of theta and J the Jacobian of
    the DMP rollout in theta, each within five Monte Carlo standard errors for k draws."""
    pred = ip.predict(obs[0])
    k = 4000
    draws = pred.sample(k, generator=torch.Generator().manual_seed(5))
    again = pred.sample(k, generator=torch.Generator().manual_seed(5))
    other = pred.sample(k, generator=torch.Generator().manual_seed(6))
    assert torch.equal(draws, again)
    assert not torch.allclose(draws, other)
    # the reference: the rollout is affine in theta, so its covariance is J Sigma J^T
    steps = [10, 40, 80, ip.length - 1]
    post = pred.posterior
    shape = pred.theta.shape

    def positions(flat):
        return _rollout(ip, pred, flat.reshape(shape))[steps, 1]  # the predicted DoF

    jac = torch.autograd.functional.jacobian(positions, post.mean)  # (4, dim theta)
    cov = jac @ post.covariance_matrix @ jac.T
    var = cov.diagonal()
    assert bool((var > 0).all())
    x = draws[:, steps, 1]
    mean_err = (x.mean(0) - pred.mean[steps, 1]).abs()
    assert bool((mean_err <= 5 * (var / k).sqrt()).all()), (mean_err, var)
    sample_cov = torch.cov(x.T)
    se = ((var[:, None] * var[None, :] + cov**2) / k).sqrt()
    assert bool(((sample_cov - cov).abs() <= 5 * se).all()), (sample_cov, cov)


@pytest.mark.numeric
def test_each_draw_is_the_rollout_of_the_posterior_draw_of_the_same_seed(ip, obs):
    """With one seed, trajectory draws and theta draws pair up: draw i of ``sample`` is the
    DMP rollout of draw i of ``posterior.sample`` (both take the same normals, in order)."""
    pred = ip.predict(obs[0])
    k = 4
    draws = pred.sample(k, generator=torch.Generator().manual_seed(11))
    thetas = pred.posterior.sample(k, generator=torch.Generator().manual_seed(11))
    for i in range(k):
        roll = _rollout(ip, pred, thetas[i].reshape(pred.theta.shape))
        # the same draw by two routes (measured 5.5e-4 of _rollout_atol)
        torch.testing.assert_close(draws[i], roll, rtol=0, atol=_rollout_atol(ip, roll))
    assert not torch.allclose(draws[0], pred.mean)  # the draws do scatter


# --- a batch of one keeps its batch dimension ------------------------------------------------
@pytest.mark.numeric
def test_a_batch_of_one_keeps_its_batch_dimension_in_std_and_sample(ip, obs):
    one = ip.predict(obs[0])
    batch = ip.predict(obs[:1])
    t = ip.length
    assert batch.mean.shape == (1, t, 2)
    assert batch.std.shape == (1, t, 2)
    # one band, batched or not: its variance within _variance_tolerance, plus the noise's
    # variance (measured 0)
    n_obs = obs.shape[1]
    var_tol = _variance_tolerance(ip, n_obs, ip.length * ip.n_dofs)
    assert bool(((batch.std[0] ** 2 - one.std**2).abs() <= var_tol).all())
    draws = batch.sample(3, generator=torch.Generator().manual_seed(0))
    assert draws.shape == (3, 1, t, 2)
    single = one.sample(3, generator=torch.Generator().manual_seed(0))
    # the same normals through one factor, batched or not (measured 0)
    atol = _mean_atol(ip, n_obs, single)
    torch.testing.assert_close(draws[:, 0], single, rtol=0, atol=atol)


# --- predict(start=...) --------------------------------------------------------------------
@pytest.mark.numeric
def test_predict_starts_at_the_given_start(ip, obs):
    default = ip.predict(obs[0])
    start = default.mean[0] + torch.tensor([0.0, 7.5], dtype=torch.float64)
    pred = ip.predict(obs[0], start=start)
    # the start, standardised and back (measured 0)
    torch.testing.assert_close(pred.mean[0], start, rtol=0, atol=tol(size=4) * start.abs().max())
    assert not torch.allclose(pred.mean[0], default.mean[0])
    # the whole trajectory is the rollout of the posterior mean from that start (measured 6e-4
    # of _rollout_atol)
    roll = _rollout(ip, pred)
    torch.testing.assert_close(roll, pred.mean, rtol=0, atol=_rollout_atol(ip, pred.mean))


def test_an_observation_far_outside_the_demonstrations_is_a_clear_error(ip, obs):
    """The posterior mean overflows: a ValueError that says how far outside the frames are
    (from the standardised observation), never NaN trajectories."""
    with pytest.raises(ValueError, match=r"observed lies far outside.*standard deviations"):
        ip.predict(obs[0] * 1e150)


# --- within_limits -------------------------------------------------------------------------
def _upper_below_peak(pred, frac):
    """An upper limit on DoF 1 a fraction ``frac`` of the way from its start to its peak."""
    y = pred.mean[:, 1]
    return float(y[0] + frac * (y.max() - y[0]))


def test_within_limits_that_do_not_bind_change_nothing(ip, obs):
    pred = ip.predict(obs[0])
    lo, hi = float(pred.mean[:, 1].min()) - 1.0, float(pred.mean[:, 1].max()) + 1.0
    new, rep = pred.within_limits([lo], [hi])
    assert rep.converged == [True] and rep.iterations == [0] and rep.pinned == [[]]
    assert torch.equal(new.mean, pred.mean)
    # numpy's numbers are numbers
    again, rep2 = pred.within_limits([lo], [hi], margin=np.float32(0.02), max_iter=np.int64(3))
    assert rep2.iterations == [0] and torch.equal(again.mean, pred.mean)


@pytest.mark.numeric
def test_within_limits_pulls_the_mean_inside_and_names_the_dofs(ip, obs):
    pred = ip.predict(obs[0])
    hi = _upper_below_peak(pred, 0.9)
    new, rep = pred.within_limits([-math.inf], [hi])
    assert rep.all_converged and rep.iterations[0] >= 1
    assert float(new.mean[1:, 1].max()) <= hi
    assert float(pred.mean[1:, 1].max()) > hi  # it did bind
    # naming the DoFs: DoF 0 (observed, not in the default) with limits that do not bind
    # gives the same as the default DoFs; the limits then have one entry per named DoF
    named, rep2 = pred.within_limits([-math.inf, -math.inf], [math.inf, hi], dofs=[0, 1])
    assert rep2.pinned == rep.pinned
    # the same pins, their rows in another order: one posterior mean (measured 0)
    n_pins = sum(len(x) for x in rep.pinned)
    atol = _mean_atol(ip, obs.shape[1] + n_pins, new.mean, extra=n_pins)
    torch.testing.assert_close(named.mean, new.mean, rtol=0, atol=atol)
    # DoF 0 alone, limited below its own peak: only DoF 0's steps are pinned
    hi0 = float(pred.mean[0, 0] + 0.9 * (pred.mean[:, 0].max() - pred.mean[0, 0]))
    only0, rep0 = pred.within_limits([-math.inf], [hi0], dofs=[0])
    assert rep0.pinned[0] and {d for _, d, _ in rep0.pinned[0]} == {0}
    assert float(only0.mean[1:, 0].max()) <= hi0


@pytest.mark.numeric
def test_within_limits_of_a_batch_is_each_item_within_limits_with_the_present(small_toy, obs):
    """A batch continued from the present (the default, ``from_present=True``) with limits
    that bind some items and not others: each item of the batched result is that item's own
    single call (a mean that did not bind is unchanged), and the result is a whole
    Prediction (its band, draws and conditioning work)."""
    m = ep.InteractionPrimitive(observed_dofs=[0], noise_var=0.01)
    m.fit(small_toy.train, lengths=small_toy.train_lengths)
    pb = m.predict(obs[:4])
    peaks = pb.mean[:, 1:, 1].amax(1).sort().values
    hi = float(peaks[1:3].mean())  # between the middle two peaks: binds two items of four
    new, rep = pb.within_limits([-math.inf], [hi])
    assert 0 in rep.iterations and max(rep.iterations) >= 1  # a mixed batch
    n_pins = max(len(x) for x in rep.pinned)
    for i in range(4):
        one, rep1 = m.predict(obs[i]).within_limits([-math.inf], [hi])
        assert rep1.pinned[0] == rep.pinned[i]
        atol = _mean_atol(m, obs.shape[1] + n_pins, one.mean, extra=n_pins)
        torch.testing.assert_close(new.mean[i], one.mean, rtol=0, atol=atol)
        if rep.iterations[i] == 0:
            torch.testing.assert_close(new.mean[i], pb.mean[i], rtol=0, atol=atol)
        var_tol = _variance_tolerance(m, obs.shape[1] + n_pins, m.length * m.n_dofs + n_pins)
        assert bool(((new.std[i] ** 2 - one.std**2).abs() <= var_tol).all())
    assert new.band(noise=False).shape == pb.mean.shape
    assert new.sample(2).shape == (2, *pb.mean.shape)
    # conditioning on its own mean at a step moves nothing (the result's present included)
    # (a solve with the pinned precision: eps (T N + r) cond(C') of the mean's size)
    pinned = new.condition(10, new.mean[:, 10, 1:])
    cond = float(pinned.precision_condition.max())
    size = m.length * m.n_dofs + m.prior.rank
    atol = tol(torch.float64, size=size, cond=cond) * float(new.mean.abs().max())
    torch.testing.assert_close(pinned.mean, new.mean, rtol=0, atol=atol)


def test_within_limits_stops_after_max_iter_rounds(ip, obs):
    pred = ip.predict(obs[0])
    hi = _upper_below_peak(pred, 0.9)
    _, full = pred.within_limits([-math.inf], [hi], margin=0.0)
    assert full.iterations[0] >= 2  # the case needs more than one round
    _, one = pred.within_limits([-math.inf], [hi], margin=0.0, max_iter=1)
    assert one.iterations == [1]
    assert len(one.pinned[0]) < len(full.pinned[0])


# --- prepare -------------------------------------------------------------------------------
@pytest.mark.numeric
def test_prepare_then_predict_equals_predict_and_batch_maps_only_when_asked(ip, obs):
    m = copy.deepcopy(ip)
    m.prediction_strategy = KeptTables()
    ref = copy.deepcopy(m)
    assert m.prepare(30) is m
    plain = m.prior.strategy.nbytes
    assert plain > 0
    m.prepare(30, batch=True)
    assert m.prior.strategy.nbytes > plain  # the batched search's maps: only with batch=True
    a, b = m.predict(obs), ref.predict(obs)
    assert torch.equal(a.t_star, b.t_star)
    # one prediction from kept tables and formed per call (measured 0, and 5e-4 of the
    # variance's tolerance)
    torch.testing.assert_close(a.mean, b.mean, rtol=0, atol=_mean_atol(m, obs.shape[1], b.mean))
    var_tol = _variance_tolerance(m, obs.shape[1], m.length * m.n_dofs)
    assert bool(((a.std**2 - b.std**2).abs() <= var_tol).all())


def test_prepare_allows_as_many_lengths_as_the_strategy_keeps(ip):
    m = copy.deepcopy(ip)
    # a strategy's own max_lengths (a budget of 0 keeps nothing: the check alone is timed)
    m.prediction_strategy = KeptTables(max_bytes=0, max_lengths=2)
    assert m.prepare([5, 6]) is m
    with pytest.raises(ValueError, match="n_observed names 3 lengths; at most 2"):
        m.prepare([5, 6, 7])
    # a strategy that keeps nothing: at most 8 all the same
    m.prediction_strategy = PerCall()
    assert m.prepare(range(3, 11)) is m
    with pytest.raises(ValueError, match="n_observed names 9 lengths; at most 8"):
        m.prepare(range(3, 12))


def test_within_limits_takes_at_most_20_rounds_by_default():
    """A band of +-1e-5 around the start, pinned with margin 0, keeps breaching between the
    pins round after round (over 20 rounds here): the default stops at max_iter = 20 rounds;
    21 goes one round further."""
    from eaip_torch.data.toy import make_toy_data

    data = make_toy_data(n_train_per_object=4, n_test_per_object=2, length=200, seed=3)
    m = ep.InteractionPrimitive(observed_dofs=[0], noise_var=0.01)
    m.fit(data.train, lengths=data.train_lengths)
    frames, _ = data.observe(30)
    pred = m.predict(frames[0, :, :1])
    s0 = float(pred.mean[0, 1])
    kw = {"margin": 0.0, "noise_var": 3e-7}
    _, default = pred.within_limits([s0 - 1e-5], [s0 + 1e-5], **kw)
    _, more = pred.within_limits([s0 - 1e-5], [s0 + 1e-5], max_iter=21, **kw)
    assert default.iterations == [20] and not default.all_converged
    assert more.iterations == [21] and len(more.pinned[0]) > len(default.pinned[0])


# --- inputs in any memory layout -------------------------------------------------------------
def _layouts(x: torch.Tensor) -> dict:
    """The values of x (..., T', n) in the layouts users hand in: Fortran-ordered numpy
    (pandas' ``to_numpy()`` often is), a tensor made from it, a tensor transposed back from a
    contiguous transpose, every other row of a longer one, and a numpy view in reverse order
    (negative strides, as ``a[::-1]`` or ``np.flip`` give)."""
    f = np.asfortranarray(x.numpy())
    return {
        "fortran numpy": f,
        "fortran tensor": torch.tensor(f),
        "transposed": x.transpose(-1, -2).contiguous().transpose(-1, -2),
        "strided": torch.repeat_interleave(x, 2, dim=-2)[..., ::2, :],
        "reversed numpy": np.flip(np.flip(x.numpy(), -2).copy(), -2),
    }


def _contiguous(a) -> bool:
    return a.flags.c_contiguous if isinstance(a, np.ndarray) else a.is_contiguous()


def _strided(v: torch.Tensor) -> torch.Tensor:
    """v (..., k) as every other element of a longer last dimension: not contiguous."""
    return torch.repeat_interleave(v, 2, dim=-1)[..., ::2]


@pytest.fixture(scope=module_scope)
def eaip_two(small_toy):
    """An EaIP that observes both DoFs (the observation's rows then have two columns)."""
    m = ep.EnvironmentAdaptiveIP(observed_dofs=[0, 1], noise_var=0.01, env_noise_var=0.05)
    return m.fit(small_toy.train, small_toy.train_env, lengths=small_toy.train_lengths)


@pytest.mark.parametrize("keep", [True, False])
def test_an_observation_in_any_memory_layout_predicts_as_its_contiguous_copy(
    eaip_two, small_toy, keep
):
    """Observations, e* and start positions that are not C-contiguous (single and batched)
    give the prediction of their contiguous copies, with kept tables or without. Each is
    standardised elementwise, which rounds every element as the copy's, so the same numbers
    enter the same maths: the answers are equal, not merely close."""
    m = copy.deepcopy(eaip_two)
    m.keep_tables = keep
    frames, _ = small_toy.observe(30)
    for x, e in ((frames[0], small_toy.test_env[0]), (frames[:3], small_toy.test_env[:3])):
        st = x[..., 0, :] + 0.5
        for kw, odd_kw in (({}, {}), ({"start": st}, {"start": _strided(st)})):
            ref = m.predict(x, e, **kw)
            for name, odd in _layouts(x).items():
                assert not _contiguous(odd), name
                for odd_e in (e, _strided(e)):
                    pred = m.predict(odd, odd_e, **odd_kw)
                    assert torch.equal(pred.t_star, ref.t_star), name
                    assert torch.equal(pred.mean, ref.mean), name
                    assert torch.equal(pred.std, ref.std), name


def test_via_values_and_stream_frames_in_any_memory_layout(eaip_two, small_toy):
    """Via-point values and a stream's frames that are not C-contiguous are taken as their
    contiguous copies."""
    from eaip_torch.streaming import StreamingPredictor

    frames, _ = small_toy.observe(12)
    e = small_toy.test_env[0]
    pred = eaip_two.predict(frames[0], e)
    values = pred.mean[[40, 60]] + 1.0  # (2, 2)
    ref = pred.condition([40, 60], values, dofs=[0, 1])
    for name, odd in _layouts(values).items():
        got = pred.condition([40, 60], odd, dofs=[0, 1])
        assert torch.equal(got.mean, ref.mean), name
        assert torch.equal(got.std, ref.std), name
    plain, odd = StreamingPredictor(eaip_two, env=e), StreamingPredictor(eaip_two, env=e)
    rows = np.asfortranarray(frames[0].numpy())  # each frame a (strided) row of it
    for k in range(frames.shape[1]):
        plain.observe(frames[0, k])
        odd.observe(torch.from_numpy(rows)[k])
        assert torch.equal(odd.predict().mean, plain.predict().mean)


# --- the band: predictive (std) and the trajectory's own -------------------------------------
def _variance_tolerance(m, n_obs: int, extra: int) -> torch.Tensor:
    """(T, N) bound on the rounding of a band's variance g_t^T C^-1 g_t (g_t: step t's rows
    of the rollout in latent coordinates, C = L L^T the posterior precision) between two
    computations of it from the same factor: sums of ``extra`` + r terms round by
    eps (extra + r) |g_t|^2, and a triangular solve with L multiplies that by L's condition
    number sqrt(kappa(C)), kappa(C) <= 1 + T' max_t |H_t F|^2 / sigma^2. |g_t|^2 is the prior
    variance of step t (C >= I bounds the posterior's by it). Times 100 for margin."""
    p = m.prior
    r, eps = p.rank, torch.finfo(torch.float64).eps
    prior_var = p.mean_map[:r].square().sum(0).reshape(m.length, m.n_dofs)
    return 100 * eps * (extra + r) * _kappa(m, n_obs) ** 0.5 * prior_var * TOL_SCALE


@pytest.mark.numeric
def test_the_trajectory_band_is_the_posterior_pushed_through_the_rollout(ip, obs):
    """band(noise=False)^2 is diag(J Sigma J^T), Sigma the posterior covariance of theta and J
    the Jacobian of the DMP rollout (autograd through dmp.rollout, an independent route); the
    predictive band adds the observation noise: band()^2 = band(noise=False)^2 + sigma^2
    scale^2, and band() is std."""
    pred = ip.predict(obs[0])
    lat = pred.band(noise=False)
    assert torch.equal(pred.band(), pred.std) and torch.equal(pred.band(noise=True), pred.std)
    post, shape = pred.posterior, pred.theta.shape

    def positions(flat):
        return _rollout(ip, pred, flat.reshape(shape)).reshape(-1)

    jac = torch.autograd.functional.jacobian(positions, post.mean)  # (T N, dim theta)
    var = (jac @ post.covariance_matrix @ jac.T).diagonal().reshape(lat.shape)
    # the rollout's T steps and J Sigma J^T's dim theta terms: measured 0.002 of the bound
    var_tol = _variance_tolerance(ip, obs.shape[1], ip.length + shape.numel())
    assert bool(((lat**2 - var).abs() <= var_tol).all())
    assert bool((var[1:] > 1e3 * var_tol[1:]).all())  # the test can tell a wrong band
    noise = ip.prior.noise_var * ip.scale**2
    # std = sqrt(lat^2 + noise), squared, against lat^2 + noise: a sum, a square root and a
    # square, 3 roundings relative (measured 2e-16)
    torch.testing.assert_close(pred.std**2, lat**2 + noise, rtol=tol(size=3), atol=0)
    assert torch.equal(lat[0], torch.zeros_like(lat[0]))  # the start is fixed
    with pytest.raises(TypeError, match="noise must be a bool, got 'no'"):
        pred.band("no")


@pytest.mark.numeric
def test_at_a_pinned_via_point_only_the_predictive_band_keeps_the_noise(ip, obs):
    """A via-point of noise 1e-12 pins DoF 1 at step 60: the trajectory's band there is the
    via-point's own sqrt(1e-12) scale, while std keeps the model's noise floor sqrt(noise_var)
    scale, here 1e5 times larger."""
    pred = ip.predict(obs[0])
    pinned = pred.condition([60], pred.mean[60:61, 1:] + 2.0, noise_var=1e-12)
    scale = float(ip.scale[1])
    # conditioning on a value of variance v leaves a posterior variance below v (eq 14): the
    # band at most sqrt(1e-12) of the DoF's scale (measured 1 - 1.5e-12 of it), up to the
    # rounding of a variance, eps r x the prior variance there (C >= I bounds the solve)
    p = ip.prior
    prior_var = float(p.mean_map[: p.rank].square().sum(0).reshape(ip.length, ip.n_dofs)[60, 1])
    bound = (1e-12 * scale**2 + tol(size=p.rank) * prior_var) ** 0.5
    assert float(pinned.band(noise=False)[60, 1]) <= bound
    # it was not pinned before: the model's own band there is of the scale's order (measured
    # 0.58 of it), 1e5 times the pinned one
    assert float(pred.band(noise=False)[60, 1]) > 1e-2 * scale
    assert float(pinned.std[60, 1]) >= (ip.prior.noise_var**0.5) * scale


@pytest.mark.numeric
@pytest.mark.parametrize("keep", [True, False])
def test_the_trajectory_band_of_a_batch_is_each_item_s(ip, obs, keep):
    """A batched prediction's band(noise=False) is each single prediction's, with kept tables
    or without, for a batch of 4 and one of 8 (the band's products-of-pairs route)."""
    m = copy.deepcopy(ip)
    m.keep_tables = keep
    var_tol = _variance_tolerance(m, obs.shape[1], m.length * m.n_dofs)
    eight = torch.cat([obs, obs[:2] * 1.01])
    for b in (4, 8):
        lat = m.predict(eight[:b]).band(noise=False)
        for i in range(b):
            one = m.predict(eight[i]).band(noise=False)
            assert bool(((lat[i] ** 2 - one**2).abs() <= var_tol).all()), (b, i)


def test_precision_condition_is_bounded_by_the_frames_and_grows_where_a_via_point_pins(ip, obs):
    """The latent posterior precision C = I + sum_t (H_t F)^T (H_t F) / sigma^2 (eq 14 in the
    latent z) has eigenvalues in [1, _kappa]: its condition number lies there, one per item of
    a batch, a 0-d tensor for a single prediction. A via-point of noise 1e-12 adds a row of
    weight ~ prior variance / 1e-12 of the scale: the condition grows by orders of magnitude."""
    batched = ip.predict(obs)
    cond = batched.precision_condition
    assert cond.shape == (obs.shape[0],)
    # rounding of the singular values: eps r of the largest, relative
    slack = 1 + tol(size=ip.prior.rank)
    assert bool((cond >= 1 / slack).all())
    assert bool((cond <= _kappa(ip, obs.shape[1]) * slack).all())
    one = ip.predict(obs[0])
    assert one.precision_condition.shape == ()
    pinned = one.condition([60], one.mean[60:61, 1:], noise_var=1e-12)
    # the pinned row's weight is its prior variance over 1e-12 (measured 1.4e11 x the frames'
    # condition); 1e6 leaves five orders of margin
    assert float(pinned.precision_condition) > 1e6 * float(one.precision_condition)


def test_a_prediction_from_the_fitted_state_is_the_model_s(ip, obs, small_toy):
    """Prediction.from_prior(model.prior, ...) is model.predict(...), bit for bit (one
    function behind both), single and batched; a state that replace() made predicts with its
    own hyperparameters; anything but a fitted state is refused by name."""
    for x in (obs[0], obs):
        a, b = ep.Prediction.from_prior(ip.prior, x), ip.predict(x)
        assert torch.equal(a.mean, b.mean) and torch.equal(a.std, b.std)
        assert torch.equal(a.t_star, b.t_star) and a.mean.shape == b.mean.shape
    noisier = ip.prior.replace(noise_var=4 * ip.prior.noise_var)
    wide = ep.Prediction.from_prior(noisier, obs[0])
    assert bool((wide.std > ip.predict(obs[0]).std).all())
    with pytest.raises(TypeError, match=r"prior must be an eaip_torch\.engine\.FittedPrior.*got"):
        ep.Prediction.from_prior(ip, obs[0])
    with pytest.raises(ValueError, match=r"observed must have shape"):
        ep.Prediction.from_prior(ip.prior, torch.cat([obs[0], obs[0]], -1))


def test_condition_on_refuses_information_that_is_not_psd(ip, obs):
    """condition_on's term is an information matrix B^T R^-1 B: one that is not symmetric
    positive semi-definite is refused, naming it (it would make the prediction less certain
    than its prior allows); a PSD one of lower rank, formed in float64, is taken."""
    pred = ip.predict(obs)
    r = pred.latent_mean.shape[-1]
    gen = torch.Generator().manual_seed(0)
    rows = torch.randn(2, r, generator=gen, dtype=torch.float64)
    ok = ep.evidence.information(rows, torch.zeros(2, dtype=torch.float64), torch.tensor(0.1))
    assert torch.isfinite(pred.condition_on(ok).mean).all()  # rank 2 < r: PSD with zeros
    bad_lam = -0.5 * torch.eye(r, dtype=torch.float64)
    bad = ep.evidence.Information(bad_lam, torch.zeros(r, dtype=torch.float64), 0.0, 0.0, 0)
    with pytest.raises(ValueError, match=r"info\.lam must be symmetric positive semi-definite"):
        pred.condition_on(bad)
    skew = torch.zeros(r, r, dtype=torch.float64)
    skew[0, 1] = 1.0
    bad = ep.evidence.Information(skew, torch.zeros(r, dtype=torch.float64), 0.0, 0.0, 0)
    with pytest.raises(ValueError, match=r"from its transpose"):
        pred.condition_on(bad)


def test_a_t_star_or_generator_of_the_wrong_type_is_named(ip, obs):
    """predict(t_star='a') and sample(generator='x') raise TypeErrors naming the argument, not
    torch's own messages about new() or randn()."""
    with pytest.raises(TypeError, match="t_star must be an int"):
        ip.predict(obs, t_star="a")
    with pytest.raises(TypeError, match="t_star must be an int"):
        ip.predict(obs, t_star={})
    pred = ip.predict(obs)
    with pytest.raises(TypeError, match=r"generator must be a torch\.Generator"):
        pred.sample(2, generator="x")
