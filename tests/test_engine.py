"""The prediction engine: the fitted state as a value, evidence terms, strategies, scaling."""

import copy
import math
import threading

import numpy as np
import pytest
import torch
from conftest import dense_eaip_evidence, eq14_tol, tol

import eaip_torch as ep
from eaip_torch import engine, evidence
from eaip_torch.engine import FittedPrior, sample_factor
from eaip_torch.strategy import KeptTables, PerCall


def _fit(cls, data, **kw):
    m = cls(observed_dofs=kw.pop("observed_dofs", [0, 1]), **kw)
    return m.fit(data.train, data.train_env, lengths=data.train_lengths)


F64 = torch.float64


def _rel(p):
    """A prediction formed two ways, relative to its size: sums over at most T N rows solved
    with C = I + Lambda (p's factor), eps T N cond(C) with the margin."""
    return tol(
        F64, size=p.mean.shape[-2] * p.mean.shape[-1], cond=float(p.precision_condition.max())
    )


def _same(a, b, rel=None):
    """Predictions a and b agree to ``rel`` (by default _rel(b)) relative to their size (mean,
    band, posterior)."""
    rel = _rel(b) if rel is None else rel
    assert torch.equal(a.t_star, b.t_star)
    for x, y in ((a.mean, b.mean), (a.std, b.std), (a.posterior.factor, b.posterior.factor)):
        scale = float(y.abs().max())
        assert float((x - y).abs().max()) <= rel * scale, float((x - y).abs().max()) / scale


# --- kept == not kept --------------------------------------------------------------------
@pytest.mark.parametrize("cls", [ep.InteractionPrimitive, ep.EnvironmentAdaptiveIP])
@pytest.mark.parametrize("space", ["position", "forcing"])
@pytest.mark.parametrize("refine", [0.25, 0.0])
def test_kept_equals_not_kept(small_toy, cls, space, refine):
    """The strategy that keeps the tables of (T', t*) and the one that forms everything per
    call give the same numbers to rounding, single and batched, at several lengths, on the
    first call (tables cold) and on later ones (warm)."""
    kept = _fit(cls, small_toy, obs_space=space, phase_refine=refine)
    per_call = copy.deepcopy(kept)
    per_call.keep_tables = False
    assert isinstance(per_call.prior.strategy, PerCall) and not per_call.keep_tables
    assert isinstance(kept.prior.strategy, KeptTables) and kept.keep_tables
    env = small_toy.test_env
    for n_obs in (8, 25, 60):
        obs, _ = small_toy.observe(n_obs)
        ref = per_call.predict(obs, env=env)
        for _ in range(2):  # cold, then warm
            _same(kept.predict(obs, env=env), ref)
        for i in (0, obs.shape[0] - 1):
            one = per_call.predict(obs[i], env=env[i])
            _same(kept.predict(obs[i], env=env[i]), one)
            atol = _rel(ref) * float(ref.mean.abs().max())
            torch.testing.assert_close(one.mean, ref.mean[i], rtol=0, atol=atol)
    if space == "position":
        assert len(kept.prior.strategy.tables) > 0  # something was kept
    assert not hasattr(per_call.prior.strategy, "tables")


def test_the_maths_modules_hold_no_cache():
    """engine.py and evidence.py keep nothing between calls: no dict, no lock of their own,
    no strategy type test (what to keep is the strategy's business; the engine forms what the
    memo lacks inside the memo's own ``keeping`` context)."""
    import inspect

    for mod in (engine, evidence):
        src = inspect.getsource(mod)
        for word in ("KeptTables", "_LOCK", ".tables", ".consts", "known["):
            assert word not in src, (mod, word)


@pytest.mark.parametrize("kept", [True, False])
def test_the_memo_never_calls_the_maths(small_toy, kept):
    """No function of eaip_torch/strategy.py calls into another file of the package (but the
    argument checks) during a fit, first and repeated single and batched predictions with
    their bands, a stream and prepare: the maths asks the memo and forms what it lacks, the
    memo only answers and keeps."""
    import os
    import sys

    import eaip_torch.strategy as strategy_module

    pkg = os.path.dirname(ep.__file__)
    memo_file = strategy_module.__file__
    allowed = {memo_file, os.path.join(pkg, "_checks.py")}
    seen, calls_out = [], []

    def probe(frame, event, arg):
        if event != "call":
            return
        callee = frame.f_code.co_filename
        caller = frame.f_back.f_code.co_filename if frame.f_back is not None else ""
        if caller == memo_file:
            seen.append(frame.f_code.co_name)
            if callee.startswith(pkg) and callee not in allowed:
                calls_out.append((frame.f_code.co_name, callee))

    obs, _ = small_toy.observe(25)
    sys.setprofile(probe)
    try:
        m = _fit(ep.EnvironmentAdaptiveIP, small_toy)
        m.keep_tables = kept
        bands = []
        for _ in range(2):  # cold, then warm
            bands.append(m.predict(obs[0], env=small_toy.test_env[0]).std)
            bands.append(m.predict(obs, env=small_toy.test_env).std)
        stream = ep.StreamingPredictor(m, env=small_toy.test_env[0])
        for frame in obs[0]:
            stream.observe(frame)
        bands.append(stream.predict().std)
        m.prepare(25)
    finally:
        sys.setprofile(None)
    assert seen  # the probe saw the memo at work
    assert calls_out == []
    assert all(bool(torch.isfinite(b).all()) for b in bands)


# --- the fitted state is a value -----------------------------------------------------------
def test_the_fitted_state_is_immutable_and_swapped_whole(small_toy):
    m = _fit(ep.EnvironmentAdaptiveIP, small_toy)
    prior = m.prior
    assert isinstance(prior, FittedPrior)
    with pytest.raises(AttributeError, match="immutable"):
        prior.noise_var = 0.5
    chosen = prior.noise_var  # noise_var="auto": what fit chose
    m.noise_var = 0.05  # a new state, recorded in config
    assert m.prior is not prior and m.prior.noise_var == 0.05 and prior.noise_var == chosen
    assert m.config["noise_var"] == 0.05
    with pytest.raises(AttributeError, match="fixed when the model is built"):
        m.cov_reg = 0.1
    with pytest.raises(ValueError, match="noise_var"):
        m.noise_var = -1.0


def test_hyperparameters_set_by_attribute_are_saved(small_toy, tmp_path):
    """Every hyperparameter that changes predictions and may be set on a fitted model is
    written by save and read by load."""
    m = _fit(ep.EnvironmentAdaptiveIP, small_toy)
    obs, _ = small_toy.observe(30)
    env = small_toy.test_env
    m.noise_var = 0.3
    m.phase_refine = 0.1
    m.phase_candidates = 9
    m.phase_rate_weight = 0.2
    m.env_iterations = 2
    before = m.predict(obs, env=env)
    m.save(tmp_path / "m.pt")
    back = ep.EnvironmentAdaptiveIP.load(tmp_path / "m.pt")
    for k in ("noise_var", "phase_refine", "phase_candidates", "phase_rate_weight"):
        assert getattr(back, k) == getattr(m, k)
    assert back.env_iterations == 2
    _same(back.predict(obs, env=env), before)


def test_a_prediction_read_after_a_refit_is_unchanged(small_toy, toy):
    """std, posterior and sample come from what the Prediction owns: a refit on other data,
    a new noise variance, a cleared cache or a move afterwards leave them as they were."""
    m = _fit(ep.EnvironmentAdaptiveIP, small_toy)
    obs, _ = small_toy.observe(25)
    env = small_toy.test_env
    preds = [m.predict(obs, env=env), m.predict(obs[1], env=env[1])]
    fresh = copy.deepcopy(m)
    expect = [fresh.predict(obs, env=env), fresh.predict(obs[1], env=env[1])]
    m.fit(toy.train[:12], toy.train_env[:12], lengths=toy.train_lengths[:12])
    m.noise_var = 0.2
    m.clear_cache()
    m.float().double()
    for p, e in zip(preds, expect, strict=True):
        _same(p, e, rel=0)
        assert torch.equal(p.posterior.mean, e.posterior.mean)
        g1, g2 = torch.Generator().manual_seed(4), torch.Generator().manual_seed(4)
        assert torch.equal(p.sample(3, generator=g1), e.sample(3, generator=g2))
    assert m.predict(obs, env=env).std.shape != preds[0].std.shape  # the model moved (T 500)


def test_refit_during_predict_gives_one_model_or_the_other(small_toy):
    """One thread refits the model back and forth between two data sets while others
    predict: every prediction (mean, band, posterior) equals one of the two models'."""
    fits = [
        (small_toy.train, small_toy.train_env, small_toy.train_lengths),
        # the same shapes, other numbers: a mixture would be a wrong number, not an error
        (small_toy.train.flip(0) * 1.05 + 2.0, small_toy.train_env * 1.1, small_toy.train_lengths),
    ]
    obs, _ = small_toy.observe(25)
    env = small_toy.test_env
    models = [ep.EnvironmentAdaptiveIP([0, 1]).fit(*f) for f in fits]
    expect = [m.predict(obs, env=env) for m in models]
    assert not torch.allclose(expect[0].mean, expect[1].mean)
    m = ep.EnvironmentAdaptiveIP([0, 1]).fit(*fits[0])
    stop = threading.Event()
    got, errors = [], []

    def refit():
        i = 0
        while not stop.is_set():
            i += 1
            m.fit(*fits[i % 2])

    def work():
        try:
            for _ in range(25):
                p = m.predict(obs, env=env)
                got.append((p.t_star, p.mean, p.std, p.posterior.factor))
        except Exception as err:  # reported below
            errors.append(repr(err))

    t_refit = threading.Thread(target=refit)
    workers = [threading.Thread(target=work) for _ in range(2)]
    t_refit.start()
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    stop.set()
    t_refit.join()
    assert errors == []
    seen = set()
    for t_star, mean, std, factor in got:
        match = [
            i
            for i, e in enumerate(expect)
            if torch.equal(t_star, e.t_star)
            and float((mean - e.mean).abs().max()) <= _rel(e) * float(e.mean.abs().max())
            and float((std - e.std).abs().max()) <= _rel(e) * float(e.std.abs().max())
            and float((factor - e.posterior.factor).abs().max())
            <= _rel(e) * float(e.posterior.factor.abs().max())
        ]
        assert match, "a prediction that matches neither model"
        seen.add(match[0])
    assert len(got) == 50


class _PausedLoad(ep.EnvironmentAdaptiveIP):
    """An EaIP whose load waits for ``release`` once ``entered`` is set, after it has
    emptied the buffers it loads into and before it fills them: a load held half done, so
    that a prediction can be made in the middle of it."""

    entered: threading.Event | None = None
    release: threading.Event | None = None

    def _load_from_state_dict(self, *args, **kwargs):  # (torch's hook for each module)
        if type(self).entered is not None:
            type(self).entered.set()
            type(self).release.wait(30)
        return super()._load_from_state_dict(*args, **kwargs)


def test_a_prediction_during_a_load_gives_the_old_model_or_the_new(small_toy):
    """load_state_dict swaps the fitted state in under the fit's lock, emptying the buffers it
    loads into on the way; an EaIP's predict read its likelihood and demo_env without that
    lock, so a prediction made in the middle of a load raised "env_likelihood is not fitted"
    (or warned of an e* outside a training range of nothing). It now takes the state whole:
    the old one or, as here, the new one."""
    obs, _ = small_toy.observe(25)
    env = small_toy.test_env
    new_fit = (small_toy.train.flip(0) * 1.05 + 2.0, small_toy.train_env * 1.1)
    new = ep.EnvironmentAdaptiveIP([0, 1]).fit(*new_fit, lengths=small_toy.train_lengths)
    m = _PausedLoad([0, 1])
    m.fit(small_toy.train, small_toy.train_env, lengths=small_toy.train_lengths)
    old = m.predict(obs, env=env).mean
    loader = threading.Thread(target=m.load_state_dict, args=(new.state_dict(),))
    got, errors = [], []

    def predict():
        try:
            got.append(m.predict(obs, env=env).mean)
        except Exception as err:  # reported below
            errors.append(repr(err))

    _PausedLoad.entered, _PausedLoad.release = threading.Event(), threading.Event()
    try:
        loader.start()
        assert _PausedLoad.entered.wait(30)
        worker = threading.Thread(target=predict)
        worker.start()
        worker.join(0.5)  # the prediction waits for the load (it raised here before)
    finally:
        _PausedLoad.release.set()
        loader.join()
        _PausedLoad.entered = _PausedLoad.release = None
    worker.join()
    assert errors == []
    after = m.predict(obs, env=env).mean  # the loaded model's
    assert not torch.equal(after, old)
    assert torch.equal(got[0], after)


def test_a_stream_keeps_its_fit_until_reset(small_toy, toy):
    """As documented in eaip_torch.streaming: a refit does not touch the movement in
    progress; reset() starts the next movement on the new fit."""
    m = _fit(ep.EnvironmentAdaptiveIP, small_toy)
    old = copy.deepcopy(m)
    obs, _ = small_toy.observe(30)
    frames, env = obs[0], small_toy.test_env[0]
    sp = ep.StreamingPredictor(m, env=env)
    ref = ep.StreamingPredictor(old, env=env)
    for k in range(30):
        if k == 15:
            m.fit(toy.train[:12], toy.train_env[:12], lengths=toy.train_lengths[:12])
        sp.observe(frames[k])
        ref.observe(frames[k])
    assert sp.prior is not m.prior
    a, b = sp.predict(), ref.predict()
    # the same stream on two copies of the fit (measured 0)
    torch.testing.assert_close(a.mean, b.mean, rtol=0, atol=_rel(b) * float(b.mean.abs().max()))
    torch.testing.assert_close(a.std, b.std, rtol=0, atol=_rel(b) * float(b.std.abs().max()))
    sp.reset()
    assert sp.prior is m.prior
    new = ep.StreamingPredictor(m, env=env)
    for k in range(30):
        sp.observe(frames[k])
        new.observe(frames[k])
    want = new.predict()
    atol = _rel(want) * float(want.mean.abs().max())
    torch.testing.assert_close(sp.predict().mean, want.mean, rtol=0, atol=atol)
    assert sp.predict().mean.shape != b.mean.shape  # the new fit (T 500)


# --- the latent dimension ------------------------------------------------------------------
def test_sample_factor_is_exact_with_min_s_minus_1_d_columns():
    g = torch.Generator().manual_seed(0)
    # S - 1 < d, S = d (S - 1 just below d: still the complement's basis), S - 1 = d, S - 1 > d
    for s, d in ((2, 9), (5, 9), (9, 9), (10, 9), (11, 9), (200, 9)):
        theta = torch.randn(s, d, dtype=torch.float64, generator=g)
        f = sample_factor(theta)
        assert f.shape == (d, min(s - 1, d))
        x = theta.numpy() - theta.numpy().mean(0)
        cov = x.T @ x / s
        # F F^T of a backward-stable factorisation (order d) against sums of S products: eps
        # (S + d) of the largest entry (measured <= 7.9e-16 of it: margin > 400)
        atol = tol(F64, size=s + d) * np.abs(cov).max()
        np.testing.assert_allclose((f @ f.T).numpy(), cov, rtol=0, atol=atol)


def test_sample_factor_of_float32_demos_under_a_float64_default_is_float32_and_exact():
    """A user who sets torch's default dtype to float64 and fits float32 parameters: the
    factor's basis is made in theta's dtype, not the default one, so F is float32 and exact."""
    g = torch.Generator().manual_seed(1)
    theta = torch.randn(5, 9, dtype=torch.float64, generator=g).float()
    default = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        f = sample_factor(theta)
    finally:
        torch.set_default_dtype(default)
    assert f.dtype == torch.float32 and f.shape == (9, 4)
    x = theta.double().numpy()
    x = x - x.mean(0)
    cov = x.T @ x / 5
    f = f.double().numpy()
    # as above in float32, S = 5 (measured 1.3e-7 of the largest entry: margin 450)
    np.testing.assert_allclose(
        f @ f.T, cov, rtol=0, atol=tol(torch.float32, size=5) * np.abs(cov).max()
    )


def test_truncate_factor_keeps_the_leading_eigenpairs_of_f_f_t():
    """Against numpy's eigendecomposition of F F^T: the kept factor K (d, k) has K K^T =
    V_k diag(w_k) V_k^T and the dropped fraction is the other eigenvalues' share of the trace;
    a zero factor drops nothing (no 0 / 0), and a trace of exactly 1 is no special case."""
    g = torch.Generator().manual_seed(2)
    f = torch.randn(8, 6, dtype=torch.float64, generator=g)
    kept, dropped = engine.truncate_factor(f, 3)
    w, v = np.linalg.eigh((f @ f.T).numpy())
    w, v = w[::-1], v[:, ::-1]
    want = (v[:, :3] * w[:3]) @ v[:, :3].T
    assert kept.shape == (8, 3)
    k = kept.numpy()
    # the leading eigenspace of F F^T (order 8) to eps 8 |F F^T| / gap, the gap between the
    # kept and the dropped eigenvalues; the fraction, sums of 8 eigenvalues (measured
    # 1.2e-15 of the largest entry and 1.1e-16: margins > 1e3)
    cond = w[0] / (w[2] - w[3])
    np.testing.assert_allclose(k @ k.T, want, rtol=0, atol=tol(F64, size=8, cond=cond) * w[0])
    assert dropped == pytest.approx(w[3:].sum() / w.sum(), rel=0, abs=tol(F64, size=8, cond=cond))
    zero, none = engine.truncate_factor(torch.zeros(5, 3, dtype=torch.float64), 1)
    assert none == 0.0 and zero.shape == (5, 1) and not zero.any()
    half = 0.5 * torch.eye(4, dtype=torch.float64)  # singular values 1/2: a trace of exactly 1
    assert float(torch.linalg.svdvals(half).square().sum()) == 1.0
    kept, dropped = engine.truncate_factor(half, 1)
    assert dropped == 0.75 and float(kept.square().sum()) == pytest.approx(
        0.25, rel=tol(F64, size=4)
    )


def test_more_demonstrations_than_parameters_equals_dense_eq14():
    """S = 60 demonstrations of 2 DoFs with 4 basis functions (dim theta = 10): the factor is
    square (r = 10, not 60) and the posterior equals eq 14 with Sigma formed densely from the
    demonstrations' parameters by numpy."""
    data = ep.data.make_toy_data(n_train_per_object=20, n_test_per_object=1, length=80, seed=5)
    m = ep.EnvironmentAdaptiveIP([0, 1], n_basis=4, phase_refine=0.0)
    m.fit(data.train, data.train_env, lengths=data.train_lengths)
    s, d = m.demo_theta.shape
    assert s == 60 and d == 10 and m.prior.rank == 10
    obs, _ = data.observe(30)
    obs, env = obs[0], data.test_env[0]
    pred = m.predict(obs, env=env)
    # H densely, in standardised coordinates, from the public DMP operator
    h, y, noise = dense_eaip_evidence(m, obs, env, int(pred.t_star))
    theta = m.demo_theta.numpy()
    mu = theta.mean(0)
    cov = torch.from_numpy(np.cov(theta.T, bias=True))
    dense = ep.condition_gaussian(torch.from_numpy(mu), cov, h, y, noise)
    post = pred.posterior
    s_ = m.prior.theta_scale
    # the factor form against eq 14 formed densely (eq14_tol, relative to the values in
    # original units; measured 4.4e-15 and 7.2e-15 of them)
    t = eq14_tol(cov, h, noise)
    want_mean = dense.mean * s_ + m.prior.theta_shift
    atol = t * float(want_mean.abs().max())
    torch.testing.assert_close(post.mean, want_mean, rtol=0, atol=atol)
    dense_cov = dense.covariance * s_[:, None] * s_[None, :]
    atol = t * float((cov * s_[:, None] * s_[None, :]).abs().max())
    torch.testing.assert_close(post.covariance_matrix, dense_cov, rtol=0, atol=atol)


def test_max_rank_at_full_rank_is_exact_and_below_it_reports_what_it_dropped(small_toy):
    full = _fit(ep.EnvironmentAdaptiveIP, small_toy)
    r = full.prior.rank
    same = _fit(ep.EnvironmentAdaptiveIP, small_toy, max_rank=r)
    assert same.prior.rank == r and float(same.dropped_variance) == 0.0
    obs, _ = small_toy.observe(30)
    env = small_toy.test_env
    _same(same.predict(obs, env=env), full.predict(obs, env=env))
    low = _fit(ep.EnvironmentAdaptiveIP, small_toy, max_rank=3)
    assert low.prior.rank == 3 and low.config["max_rank"] == 3
    sv = torch.linalg.svdvals(full.theta_factor).square()
    rel = tol(F64, size=r, cond=float(sv[0] / (sv[2] - sv[3])))  # as for truncate_factor
    assert float(low.dropped_variance) == pytest.approx(float(sv[3:].sum() / sv.sum()), rel=rel)
    assert low.predict(obs, env=env).std.isfinite().all()


def test_a_table_too_large_for_the_budget_is_never_made(small_toy):
    """The budget is checked before a table is allocated: with a tiny budget no table is
    kept, what is kept (a constant within max_bytes / 8) stays within the budget, and the
    predictions are those of the per-call path."""
    m = _fit(ep.EnvironmentAdaptiveIP, small_toy)
    m.prediction_strategy = KeptTables(max_bytes=1000)
    obs, _ = small_toy.observe(25)
    ref = copy.deepcopy(m)
    ref.keep_tables = False
    _same(m.predict(obs, env=small_toy.test_env), ref.predict(obs, env=small_toy.test_env))
    kept = m.prior.strategy
    assert not kept.tables and kept.nbytes <= 1000 // 8


# --- evidence terms add -------------------------------------------------------------------
def test_evidence_terms_add_and_condition_like_stacked_rows(small_toy):
    m = _fit(ep.EnvironmentAdaptiveIP, small_toy, phase_refine=0.0)
    prior = m.prior
    obs, _ = small_toy.observe(20)
    z, _ = m.standardise_observed(obs)
    t_star = torch.full((z.shape[0],), 40)
    frames = evidence.frames(prior, z, t_star)
    ez = prior.check_env(small_toy.test_env, z.shape[0])
    env = evidence.environment(prior, ez)
    total = frames + env
    # the same as the rows stacked
    rows, resid, noise = prior.position_rows(z, prior.placement_indices(20, t_star), z[:, 0])
    noise = noise.expand(rows.shape[-2])
    er, eres, enoise = prior.env_rows(ez)
    stacked = evidence.information(
        torch.cat([rows, er], 1), torch.cat([resid, eres], 1), torch.cat([noise, enoise])
    )
    # the same sums over the rows, grouped otherwise: eps (rows) of the largest value
    t = tol(F64, size=rows.shape[1] + er.shape[1])
    for a, b in ((total.lam, stacked.lam), (total.eta, stacked.eta), (total.quad, stacked.quad)):
        torch.testing.assert_close(a, b, rtol=0, atol=t * float(b.abs().max()))
    assert total.m == stacked.m
    z_mean, _ = evidence.condition(total)
    ll, _ = evidence.log_evidence(total)
    lml = ep.log_marginal_likelihood(
        torch.cat([rows, er], 1), torch.cat([resid, eres], 1), torch.cat([noise, enoise])
    )
    # the rows are whitened across frames (frame_correlation): their correlation's log
    # determinant is the frames' term's own, not the stacked rows'
    lml = lml - 0.5 * prior.frames_logdet(z.shape[1], z.shape[2])
    # and solved with C = I + Lambda: eps (rows) cond(C), ll relative to its quad's size
    # (measured 9.3e-15 relative)
    c = torch.eye(prior.rank, dtype=F64) + total.lam
    tc = tol(F64, size=rows.shape[1] + er.shape[1], cond=c)
    torch.testing.assert_close(ll, lml, rtol=0, atol=tc * float(total.quad.abs().max()))
    ref_mean, _ = engine.conditioned(prior, frames, ez)
    torch.testing.assert_close(z_mean, ref_mean, rtol=0, atol=tc * float(ref_mean.abs().max()))


# --- the learner predicts with the model it learns for --------------------------------------
# outside a Trainer, Lightning's self.log (in validation_step) is a no-op that warns
@pytest.mark.filterwarnings("ignore:You are trying to `self.log\\(\\)`")
def test_learned_hyperparameters_belong_to_the_model_that_predicts():
    """With a nonlinear likelihood and env_iterations = 3 on toy_nonlinear, the learner's
    held-out prediction is the public predict of the model its values make: the same
    relinearised evidence, the same t*, the same band."""
    from eaip_torch.data.toy_nonlinear import toy_nonlinear_experiment_data
    from eaip_torch.training import (
        HyperparameterLearner,
        apply_hyperparameters,
        predictive_variance,
    )

    data = toy_nonlinear_experiment_data(
        observe="partial", n_train_per_object=3, n_test_per_object=1, length=120, seed=0
    )
    lik = ep.MLPEnvironmentLikelihood(hidden=8, max_epochs=150, patience=30, seed=1)
    model = ep.EnvironmentAdaptiveIP(
        data.observed_dofs, env_likelihood=lik, env_iterations=3, noise_var=0.05
    )
    tr = data.train
    folds = [[0, 4], [1, 5, 8]]
    learner = HyperparameterLearner(model, data, folds, ("noise_var", "env_noise_var"))
    with torch.no_grad():  # a learning step's worth of change
        learner.log_noise.add_(0.7)
        learner.log_env_noise.sub_(0.4)
    values = learner.values()
    for fold, held in enumerate(folds):
        keep = [i for i in range(tr.demos.shape[0]) if i not in set(held)]
        public = apply_hyperparameters(learner.fold_models[fold], values)
        public.fit(tr.demos[keep], tr.env[keep], lengths=tr.lengths[keep])
        assert public.env_iterations == 3
        # the phase the learner holds fixed: what predict chooses under the initial values
        # (the fold's model), for the fold's held-out demonstrations together
        held_obs = torch.stack([tr.raw[i][:30, list(model.observed_dofs)] for i in held])
        initial = learner.fold_models[fold].predict(held_obs, env=tr.env[held]).t_star
        for j in held:
            with torch.no_grad():
                mean, chol, prior, now = learner.held_out_prediction(fold, j, 30)
            obs = tr.raw[j][:30, list(model.observed_dofs)]
            t_fixed = int(initial[held.index(j)])
            pred = public.predict(obs, env=tr.env[j], t_star=t_fixed)
            assert int(pred.t_star) == t_fixed
            # the same model's maths by two routes (measured <= 2e-15 relative)
            rel = _rel(pred)
            atol = rel * float(pred.mean.abs().max())
            torch.testing.assert_close(pred.mean, mean[0], rtol=0, atol=atol)
            band = predictive_variance(prior, chol, now).sqrt()[0]
            torch.testing.assert_close(pred.std, band, rtol=0, atol=rel * float(band.max()))
    # and the relinearisation matters here: one linearisation predicts otherwise
    once = apply_hyperparameters(learner.fold_models[0], values)
    once.env_iterations = 1
    keep = [i for i in range(tr.demos.shape[0]) if i not in {0, 4}]
    once.fit(tr.demos[keep], tr.env[keep], lengths=tr.lengths[keep])
    with torch.no_grad():
        mean3 = learner.held_out_prediction(0, 0, 30)[0][0]
    pred1 = once.predict(tr.raw[0][:30, list(model.observed_dofs)], env=tr.env[0])
    # by far more than the rounding of one prediction two ways, _rel (measured 3.7e-2 of the
    # mean, 2.2e8 times _rel)
    moved = float((pred1.mean - mean3).abs().max()) / float(mean3.abs().max())
    assert moved > 1e3 * _rel(pred1)
    # the held-out loss a step minimises (validation_step returns it) is finite at these values
    assert math.isfinite(float(learner.validation_step([(0, 0, 30), (1, 5, 40)], 0).detach()))


# --- long movements and many demonstrations: nothing quadratic ------------------------------
def test_long_movements_use_operators_linear_in_their_length():
    """Past a few thousand frames, the Savitzky-Golay derivatives and the rollout operator
    are applied in O(T) memory (FFT convolution, a recursion) instead of (T, T) matrices;
    they give the dense results of a shorter grid to rounding where the two grids agree: the
    derivatives are local (a window of w frames: the long recording's first and last frames
    are a short one's, each edge with its own), the rollout is causal (its first steps on the
    same dt do not depend on how long it runs)."""
    import eaip_torch.dmp as dm

    g = torch.Generator().manual_seed(0)
    n_long, n, w = 3000, 600, 41  # 3000 frames: past the dense operators' 2048
    y = torch.randn(2, n_long, 3, dtype=torch.float64, generator=g).cumsum(-2)
    long = dm.derivatives(y, 0.01, "savgol", w)
    head = dm.derivatives(y[:, :n], 0.01, "savgol", w)
    tail = dm.derivatives(y[:, -n:], 0.01, "savgol", w)
    # the FFT against the dense filter: eps (w + log2 T) |c|_1 max |y| per derivative, |c|_1
    # from the filter's own dense operator (its rows' sums of absolute values, the edge rows'
    # included) (measured <= 1e-14 relative)
    ym = float(y.abs().max())
    eye = dm.derivatives(torch.eye(n, dtype=F64), 0.01, "savgol", w)
    for k, (a, b, c) in enumerate(zip(long, head, tail, strict=True)):
        c1 = float(eye[k].abs().sum(0).max())
        bound = tol(F64, size=w + math.log2(n_long)) * c1 * ym
        assert float((a[:, : n - w] - b[:, : n - w]).abs().max()) <= bound
        assert float((a[:, -(n - w) :] - c[:, w:]).abs().max()) <= bound
    dt = 1.0 / (n_long - 1)
    op_long = dm.DMP(n_basis=8).rollout_operator(n_long, dt=dt)
    op_dense = dm.DMP(n_basis=8).rollout_operator(n, dt=dt)
    # the recursion against the dense operator, eps T (measured <= 1e-14 relative)
    for a, b in zip(op_long, op_dense, strict=True):
        assert a.shape[0] == n_long
        assert float((a[:n] - b).abs().max()) <= tol(F64, size=n_long) * float(b.abs().max())


def test_linear_likelihood_primal_form_equals_the_dual_one():
    """With more demonstrations than parameters the ridge regression is solved in its d x d
    primal form (no S x S matrices); weights and leave-one-out noise equal the dual form's."""
    from eaip_torch.environment import LinearEnvironmentLikelihood

    g = torch.Generator().manual_seed(1)
    theta = torch.randn(40, 6, dtype=torch.float64, generator=g)
    env = theta[:, :2] @ torch.tensor([[1.0], [-0.5]], dtype=torch.float64)
    env = env + 0.1 * torch.randn(40, 1, dtype=torch.float64, generator=g)
    primal = LinearEnvironmentLikelihood().fit(theta, env)
    # the same regression with 40 extra all-zero columns of theta: S <= d, the dual form
    padded = torch.cat([theta, torch.zeros(40, 40, dtype=torch.float64)], 1)
    dual = LinearEnvironmentLikelihood().fit(padded, env)
    # the same ridge solve in two forms: eps (S + d) cond of the centred normal matrix (an
    # upper bound: the ridge only lowers it; measured 2.5e-13 relative)
    x = theta - theta.mean(0)
    t = tol(F64, size=40 + 46, cond=x.T @ x)
    torch.testing.assert_close(
        dual.weight[:, :6], primal.weight, rtol=0, atol=t * float(primal.weight.abs().max())
    )
    torch.testing.assert_close(dual.noise_var, primal.noise_var, rtol=t, atol=0)


def test_the_equation_map_names_what_every_default_call_runs(small_toy):
    """Every function the equation map (docs/concepts.md) lists under 'what every default
    call runs' is called by each such call, traced one at a time: a default EaIP fit for
    eqs 1-4, 6-8 and 15-16; for the rest, each of a first and a repeated single prediction
    with .std, and a first and a repeated batched one (the map is true of every call, not
    of their union)."""
    import re
    import sys
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "concepts.md").read_text()
    section = text.split("## Where each equation lives")[1].split("\n## ")[0]
    fit_rows = ("eqs 1–4", "eqs 6–8", "eqs 15–16")
    named = {"fit": set(), "predict": set()}
    for line in section.splitlines():
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", line)]  # not at "\|" (escaped)
        if len(cells) > 3 and (cells[1].startswith("eq") or "outputs" in cells[1]):
            kind = "fit" if cells[1].startswith(fit_rows) else "predict"
            for name in re.findall(r"`([A-Za-z_][\w.]*)`", cells[2]):
                if not name.startswith("eaip_torch"):  # module paths are not functions
                    named[kind].add(name)
    assert "LinearEnvironmentLikelihood.linearize" in named["fit"], named  # eqs 15-16's row
    assert len(named["fit"]) >= 7 and len(named["predict"]) >= 12, named

    def traced(fn):
        called = set()

        def prof(frame, event, arg):
            if event == "call":
                code = frame.f_code
                mod = frame.f_globals.get("__name__", "").rsplit(".", 1)[-1]
                called.add(code.co_qualname)
                called.add(f"{mod}.{code.co_qualname}")

        sys.setprofile(prof)
        try:
            fn()
        finally:
            sys.setprofile(None)
        return called

    obs, _ = small_toy.observe(25)
    m = ep.EnvironmentAdaptiveIP([0, 1])

    def fit():
        m.fit(small_toy.train, small_toy.train_env, lengths=small_toy.train_lengths)

    single = lambda: m.predict(obs[0], env=small_toy.test_env[0]).std  # noqa: E731
    batch = lambda: m.predict(obs, env=small_toy.test_env).std  # noqa: E731
    # each first call on a model fresh from fit: nothing kept by the other kind
    calls = {"fit": fit, "single, first": single, "single, repeated": single}
    calls.update({"refit": fit, "batch, first": batch, "batch, repeated": batch})
    missing = {}
    for what, fn in calls.items():
        called = traced(fn)
        if what == "refit":
            continue
        kind = "fit" if what == "fit" else "predict"
        gone = sorted(n for n in named[kind] if n not in called)
        if gone:
            missing[what] = gone
    assert missing == {}, missing


def test_every_constructor_argument_the_fit_depends_on_is_read_only_on_the_model(small_toy):
    """model.n_basis = 5 (or any DMP setting, set on the model rather than on model.dmp)
    raises and names the way to build a new model, as model.cov_reg does: it used to become a
    plain attribute that predictions, config and save ignored. Each reads back its value."""
    import inspect

    m = ep.EnvironmentAdaptiveIP([0, 1], noise_var=1e-2, n_basis=12)
    m.fit(small_toy.train, small_toy.train_env, lengths=small_toy.train_lengths)
    obs, _ = small_toy.observe(25)
    before = m.predict(obs[0], env=small_toy.test_env[0]).mean
    assert m.n_basis == 12 and m.tau == m.config["tau"]
    settable = {"observed_dofs", "env_likelihood"}  # refused or swapped by their own rules
    for name in sorted(set(m.config) - settable):
        desc = getattr(type(m), name, None)
        assert desc is not None, f"{name}: neither a setting nor read-only on the model"
    # the DMP's constructor arguments, as the model names them (its ridge is dmp_ridge)
    dmp_args = [n for n in inspect.signature(ep.DMP).parameters if n != "self"]
    assert "n_basis" in dmp_args and "ridge" in dmp_args
    for name in ("dmp_ridge" if n == "ridge" else n for n in dmp_args):
        with pytest.raises(AttributeError, match=rf"{name} is fixed when the model is built"):
            setattr(m, name, 5)
    # the way the message gives builds an EaIP too (its config holds the likelihood's spec)
    with pytest.raises(AttributeError, match=r"type\(model\)\.from_config\(\{\*\*model"):
        m.n_basis = 5
    assert type(m).from_config({**m.config, "n_basis": 5}).n_basis == 5
    for bad in ("False", 1, None):  # a bool setting takes a bool, as from_present does
        with pytest.raises(TypeError, match="phase_normalize must be True or False"):
            m.phase_normalize = bad
        with pytest.raises(TypeError, match="phase_normalize must be True or False"):
            ep.InteractionPrimitive([0], phase_normalize=bad)
    assert m.config["n_basis"] == 12
    assert torch.equal(m.predict(obs[0], env=small_toy.test_env[0]).mean, before)


def test_dmp_hyperparameters_are_read_only_on_a_built_model(small_toy):
    """model.dmp.<hyperparameter> = v would change (or silently not change) predictions
    without config/save recording it: it raises, names the way to build a new model, and
    leaves predictions and config as they were; the recipe in the message works."""
    import inspect

    # every constructor argument of the DMP is fixed once it is built
    fixed = [n for n in inspect.signature(ep.DMP).parameters if n != "self"]
    assert "n_basis" in fixed and "tau" in fixed

    m = ep.EnvironmentAdaptiveIP([0, 1], noise_var=1e-2)
    m.fit(small_toy.train, small_toy.train_env, lengths=small_toy.train_lengths)
    obs, _ = small_toy.observe(25)
    before = m.predict(obs[0], env=small_toy.test_env[0]).mean
    config = m.config
    for name in fixed:
        with pytest.raises(AttributeError, match=rf"dmp\.{name} is fixed.*EnvironmentAdaptiveIP\("):
            setattr(m.dmp, name, 3)
    for name in ("dmp", "observed_dofs"):
        with pytest.raises(AttributeError, match=f"{name} is fixed when the model is built"):
            setattr(m, name, ep.DMP() if name == "dmp" else (1,))
    assert m.config == config and m.dmp.alpha_y == config["alpha_y"]
    assert torch.equal(m.predict(obs[0], env=small_toy.test_env[0]).mean, before)
    with pytest.raises(AttributeError, match=r"DMP\.tau is fixed when the DMP is built"):
        ep.DMP().tau = 2.0
    rebuilt = ep.EnvironmentAdaptiveIP(
        **{**m.config, "alpha_y": 30.0, "env_likelihood": m.env_likelihood}
    )
    assert rebuilt.dmp.alpha_y == 30.0 and rebuilt.config["alpha_y"] == 30.0


def test_a_single_predictions_candidate_set_is_kept_once_within_the_budget(small_toy):
    """A single prediction keeps its candidates' rows and factors as one entry (one per
    distinct candidate set: the same window again adds none), inside the byte budget; with a
    budget too small for a set none is kept, and the answers are the same either way."""
    from eaip_torch.strategy import KeptTables

    m = ep.EnvironmentAdaptiveIP([0, 1], noise_var=1e-2)
    m.fit(small_toy.train, small_toy.train_env, lengths=small_toy.train_lengths)
    obs, _ = small_toy.observe(25)
    env = small_toy.test_env[0]
    first = m.predict(obs[0], env=env)
    sets = [k for k in m.prior.strategy.tables if k[0] == "set"]
    again = m.predict(obs[0], env=env)
    # one set per round of the coarse-to-fine search (or one where the phase prior leaves a
    # single round), and the same window again adds none
    assert 1 <= len(sets) <= 4 and [k for k in m.prior.strategy.tables if k[0] == "set"] == sets
    assert m.prior.strategy.nbytes <= m.prior.strategy.max_bytes
    m.prediction_strategy = KeptTables(max_bytes=2**16)  # a set (~0.4 MB) > 2**16 / 128
    small = m.predict(obs[0], env=env)
    assert not [k for k in m.prior.strategy.tables if k[0] == "set"]
    for p in (again, small):
        assert torch.equal(p.t_star, first.t_star)
        rel = _rel(first)  # kept in a set, or not (measured 0)
        torch.testing.assert_close(
            p.mean, first.mean, rtol=0, atol=rel * float(first.mean.abs().max())
        )
        torch.testing.assert_close(p.std, first.std, rtol=0, atol=rel * float(first.std.max()))
