"""The benchmark's fast-vs-exact checks, as tests (the benchmark times and compares; these
decide). At Baxter size: 6 partner + 7 robot DoFs, M = 20, S = 15, T = 300, 50 frames."""

import numpy as np
import pytest
import torch
from conftest import eq14_tol, tol

import eaip_torch as ep
from eaip_torch import engine
from eaip_torch.bench.peers import (
    dense_posterior,
    frames_noise,
    literal_condition,
    literal_position_omega,
    literal_tables,
    slow_refined_t_star,
)
from eaip_torch.bench.problems import fit_model, synthetic_problem


@pytest.fixture(scope="module")
def baxter():
    prob = synthetic_problem()
    model = fit_model(prob, torch, ep)
    # the benchmark checks the paper's prediction (the rollout from the start, t* around
    # DTW's), whose literal forms it has: as bench.headline does
    model.from_present = False
    model.phase_search = "dtw"
    od = list(range(prob["n_human"]))
    obs = torch.as_tensor(prob["test"][0, :50, : prob["n_human"]])
    env = torch.as_tensor(prob["test_env"][0])
    return prob, model, od, obs, env


@pytest.mark.numeric
def test_predict_equals_dense_eq14_and_the_rollout_of_its_theta(baxter):
    _, model, od, obs, env = baxter
    pred = model.predict(obs, env)
    z = (obs - model.loc[od]) / model.scale[od]
    idx = torch.arange(50, dtype=torch.float64) * (int(pred.t_star) - 1) / 49
    dense, (h, _, noise) = dense_posterior(torch, ep, model, z, idx, env)
    s, shift = model.prior.theta_scale, model.prior.theta_shift
    post = pred.posterior
    # eq 14 in two forms: eps (d + m) cond(A) relative to the mean's and Sigma's size
    # (measured 6.6e-16 and 9.2e-16 relative against t = 1.1e-10)
    t = eq14_tol(model.theta_factor @ model.theta_factor.T, h, noise)
    rel = (post.mean - (dense.mean * s + shift)).abs().max() / (dense.mean * s).abs().max()
    assert float(rel) <= t
    dcov = dense.covariance * s[:, None] * s[None, :]
    assert float((post.covariance_matrix - dcov).abs().max() / dcov.abs().max()) <= t
    # the band: R Sigma_post R^T per DoF, densely
    _, _, r_op = model.dmp.rollout_operator(model.length)
    p = model.dmp.n_params
    var = torch.stack(
        [
            torch.einsum(
                "tm,mk,tk->t",
                r_op,
                dense.covariance[i * p : (i + 1) * p, i * p : (i + 1) * p],
                r_op,
            )
            for i in range(model.n_dofs)
        ],
        -1,
    )
    std_dense = (var + model.noise_var).sqrt() * model.scale
    # Sigma's rounding (t of its size) pushed through a DoF's p x p block, plus those p^2 terms'
    # sums, relative to the band; halved by the square root (measured 3.6e-16 relative,
    # against 6e-11)
    rel = (t + tol(size=p * p)) / 2
    assert float((pred.std - std_dense).abs().max()) <= rel * float(std_dense.max())
    # the mean is the DMP rollout of the posterior mean theta
    y0 = model.prior.start_positions(z[None, 0])[0] * model.scale + model.loc
    roll = model.dmp.rollout(
        pred.theta, y0, model.start_vel_mean * model.scale, length=model.length
    )
    # the rollout's T steps and the mean map's p terms, from one theta (measured 6.3e-16 relative,
    # against 7.1e-12)
    rel = tol(size=model.length + p)
    assert float((roll - pred.mean).abs().max()) <= rel * float(pred.mean.abs().max())


def test_refined_t_star_is_the_brute_force_dense_evidence_argmax(baxter):
    _, model, od, obs, env = baxter
    z = ((obs - model.loc[od]) / model.scale[od])[None]
    t_dtw = int(model.prior.dtw(z).t_star)
    ref = model.reference[:, od]
    public = ep.estimate_phase(
        z,
        ref,
        alpha_x=model.dmp.alpha_x,
        tau=model.dmp.tau,
        features=model.phase_features,
        normalize=model.phase_normalize,
        rate=float(model.rate),
        rate_weight=model.phase_rate_weight,
    )
    assert t_dtw == int(public.t_star)
    best = slow_refined_t_star(torch, model, z[0], env, t_dtw)
    assert int(model.predict(obs, env).t_star) == best
    assert int(engine.estimate_t_star(model.prior, z, env)) == best


@pytest.mark.numeric
@pytest.mark.parametrize("n_obs", [50, 200])
def test_conditioning_equals_the_literal_inverse_of_eq14(baxter, n_obs):
    prob, model, od, _, env = baxter
    lit = literal_tables(model)
    o = torch.as_tensor(prob["test"][1, :n_obs, : prob["n_human"]])
    zz = ((o - model.loc[od]) / model.scale[od])[None]
    t_star = torch.tensor([min(model.length, round(1 + (n_obs - 1) * 300 / 449))])
    idx = np.arange(n_obs) * (int(t_star) - 1) / (n_obs - 1)
    omega, y = literal_position_omega(
        lit["r_op"], lit["p0"], lit["p1"], zz[0].numpy(), idx, od, lit["v0"], lit["p"], lit["d"]
    )
    omega = np.vstack([omega, lit["w_env"]])
    ez = (env.numpy() - lit["env_loc"]) / lit["env_scale"]
    y = np.concatenate([y, ez - lit["b_env"]])
    # the frames' AR(1) noise covariance written densely (frame_correlation), then e*'s
    frames = frames_noise(np, lit["kappa"], np.full(len(od), lit["noise"]), n_obs)
    nz = np.zeros((len(y), len(y)))
    nz[: frames.shape[0], : frames.shape[0]] = frames
    nz[frames.shape[0] :, frames.shape[0] :] = np.diag(lit["noise_env"])
    mean, cov = literal_condition(lit["mu"], lit["sigma"], omega, y, nz)
    prior = model.prior
    frames = ep.evidence.frames(prior, zz, t_star)
    zm, chol = engine.conditioned(prior, frames, prior.check_env(env, 1))
    ours = (model.theta_mean + zm @ model.theta_factor.T)[0].numpy()
    fac = (model.theta_factor @ ep.gaussian.latent_factor(chol)[0]).numpy()
    # eq 14 against its literal form, the explicit inverse of A: eps (d + m) cond(A) of the
    # mean's and Sigma's size (measured 2.8e-14 relative at 200 frames, against t = 3.8e-8)
    t = eq14_tol(lit["sigma"], omega, nz)
    np.testing.assert_allclose(ours, mean, rtol=0, atol=t * np.abs(mean).max())
    np.testing.assert_allclose(fac @ fac.T, cov, rtol=0, atol=t * np.abs(cov).max())


@pytest.mark.numeric
def test_batched_equals_one_at_a_time_and_kept_equals_per_call_at_baxter_size(baxter):
    prob, model, _, _, _ = baxter
    ob = torch.as_tensor(prob["test"][:, :50, : prob["n_human"]])
    eb = torch.as_tensor(prob["test_env"])
    pb = model.predict(ob, eb)

    def close(a, b):
        # one prediction formed two ways: sums over at most T N rows, solved with C = I +
        # Lambda (the factor b holds), eps T N cond(C) of the mean's and band's size
        rel = tol(size=b.mean.shape[-2] * b.mean.shape[-1], cond=float(b.precision_condition.max()))
        torch.testing.assert_close(a.mean, b.mean, rtol=0, atol=rel * float(b.mean.abs().max()))
        torch.testing.assert_close(a.std, b.std, rtol=0, atol=rel * float(b.std.abs().max()))

    for i in range(ob.shape[0]):
        one = model.predict(ob[i], eb[i])
        # the batch's item i, as close() (measured 1.1e-15 of their size, against 3.8e-9)
        rel = tol(
            size=pb.mean.shape[-2] * pb.mean.shape[-1], cond=float(one.precision_condition.max())
        )
        torch.testing.assert_close(
            one.mean, pb.mean[i], rtol=0, atol=rel * float(one.mean.abs().max())
        )
        torch.testing.assert_close(
            one.std, pb.std[i], rtol=0, atol=rel * float(one.std.abs().max())
        )
    model.keep_tables = False
    try:
        formed = model.predict(ob, eb)
    finally:
        model.keep_tables = True
    assert torch.equal(formed.t_star, pb.t_star)
    close(formed, pb)  # kept tables and formed per call


def test_the_input_checks_section_runs_and_reports(baxter):
    """The benchmark's share of the input checks (no timing is asserted: the figures are
    printed by ``python -m eaip_torch.bench.input_checks``)."""
    from eaip_torch.bench import input_checks

    prob, model, _, _, _ = baxter
    res = input_checks.measure(model, prob, reps=3)
    for call in ("predict", "predict_start", "condition_2_vias"):
        assert res[f"{call}_share"] == (res[f"{call}_checks"]["median_s"] / res[call]["median_s"])
        assert 0 < res[f"{call}_share"] < 1  # the checks are part of their call
    rows = input_checks.target_rows({"input_checks": res})
    assert [r[1] for r in rows] == ["≤ 5%", "(≤ 5%)", "(info)"]
    assert rows[0][3] in (True, False) and rows[2][3] is None
    assert input_checks.target_rows({}) == []
