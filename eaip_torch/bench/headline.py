"""Benchmark sections of single predictions: the Baxter-size headline and the toy size."""

from __future__ import annotations

import copy
import itertools
import time

import numpy as np

from .peers import (
    dense_posterior,
    slow_refined_t_star,
)
from .problems import fit_model, interleaved, synthetic_problem


def headline(ctx: dict) -> None:
    """The Baxter-size headline: each stage and end to end, interleaved, with the fast path's
    correctness against slow exact ones; adds the problem, its models and observation to
    ``ctx``."""
    import torch

    import eaip_torch as ep
    from eaip_torch import engine, evidence

    mode = ctx["mode"]
    reps = ctx["reps"]
    res = ctx["res"]
    checks = ctx["checks"]
    prob = synthetic_problem()
    model = fit_model(prob, torch, ep)
    # the same model but for phase_refine: the noise levels "auto" chose for ``model`` (the
    # search predicts with the model's own phase search, so a fit with phase_refine=0 would
    # choose its own), so that fast and default differ only in how t* is found
    chosen = model.noise_selection
    fast = fit_model(
        prob,
        torch,
        ep,
        phase_refine=0.0,
        noise_var=chosen.noise_var,
        frame_correlation=chosen.frame_correlation,
        env_noise_var=chosen.env_noise_var,
    )
    # predictions keep what depends on (T', t*) alone (model.clear_cache): ``cold`` times
    # every call with those tables emptied first, on its own model so as not to empty
    # ``model``'s between interleaved calls
    cold = fit_model(prob, torch, ep)
    od = list(range(prob["n_human"]))
    obs = torch.as_tensor(prob["test"][0, :50, : prob["n_human"]])
    env = torch.as_tensor(prob["test_env"][0])
    z = ((obs - model.loc[od]) / model.scale[od])[None]
    prior = model.prior  # the fitted state: the stages below are its functions
    ez = prior.check_env(env, 1)
    t_star_default = engine.estimate_t_star(prior, z, env)
    ref = model.reference[:, od]
    # a second of work first, so that the clock and caches have settled before anything is timed
    t_warm = time.perf_counter()
    while time.perf_counter() - t_warm < 1.0:
        _ = model.predict(obs, env).std

    def stage_posterior():
        # eq 14 from the frames' and e*'s evidence terms, formed per call
        frames = evidence.frames(prior, z, t_star_default)
        return engine.conditioned(prior, frames, ez)

    z_mean, chol = stage_posterior()

    def stage_rollout():
        return prior.mean_default_start(z_mean, z[:, 0]), prior.std_band(chol)

    # partners at six speeds (0.6x ... 2x the demonstrations' duration; the training demos
    # are the same, only the test movements differ): the first 50 frames of 48 movements,
    # whose t* spread over the movement, cycled
    speeds = (0.6, 0.8, 1.0, 1.25, 1.5, 2.0)
    movers = [synthetic_problem(raw_factor=f) for f in speeds]
    assert all(np.array_equal(p["demos"], prob["demos"]) for p in movers)
    mixed_obs = torch.cat([torch.as_tensor(p["test"][:, :50, : p["n_human"]]) for p in movers])
    mixed_env = torch.cat([torch.as_tensor(p["test_env"]) for p in movers])
    mixed = list(zip(mixed_obs, mixed_env, strict=True))
    for o, e in mixed:  # one pass first: the steady state of a controller that has seen them
        _ = model.predict(o, e).std
    varied = itertools.cycle(mixed)
    phase_kw = dict(
        alpha_x=model.dmp.alpha_x,
        tau=model.dmp.tau,
        features=model.phase_features,
        normalize=model.phase_normalize,
        rate=float(model.rate),
        rate_weight=model.phase_rate_weight,
    )
    stages = interleaved(
        {
            "phase_dtw": lambda: ep.estimate_phase(z, ref, **phase_kw),
            "phase_dtw_plus_refine": lambda: engine.estimate_t_star(prior, z, env),
            "posterior": stage_posterior,
            "rollout_mean_std": stage_rollout,
            "end_to_end_default": lambda: model.predict(obs, env).std,
            "end_to_end_fast_refine0": lambda: fast.predict(obs, env).std,
            "end_to_end_default_mean_only": lambda: model.predict(obs, env),
            "end_to_end_default_cold_tables": lambda: (
                cold.clear_cache(),
                cold.predict(obs, env).std,
            ),
            "end_to_end_default_varied": lambda: model.predict(*next(varied)).std,
        },
        reps * 2,
    )
    res["baxter_stages"] = stages
    # the one-off cost of forming every table for 50-frame windows before a loop starts
    cold.clear_cache()
    t0 = time.perf_counter()
    cold.prepare(50)
    res["prepare_50_frames_s"] = time.perf_counter() - t0
    cold.clear_cache()
    print(
        f"[{mode}] Baxter end to end (default) "
        f"{stages['end_to_end_default']['median_s'] * 1e3:.3f} ms, fast mode "
        f"{stages['end_to_end_fast_refine0']['median_s'] * 1e3:.3f} ms",
        flush=True,
    )

    # correctness of the fast prediction path against slow exact ones: the paper's
    # prediction (the rollout from the start, t* around DTW's), whose literal forms these are
    paper = copy.deepcopy(model)
    paper.from_present = False
    paper.phase_search = "dtw"
    pred = paper.predict(obs, env)
    zs = z[0]
    idx = torch.arange(50, dtype=torch.float64) * (int(pred.t_star) - 1) / 49
    dense, _ = dense_posterior(torch, ep, model, zs, idx, env)
    s = prior.theta_scale
    post = pred.posterior
    checks.add(
        "predict posterior mean vs dense eq 14 (Cholesky, condition_gaussian)",
        (post.mean - (dense.mean * s + prior.theta_shift)).abs().max()
        / (dense.mean * s).abs().max(),
        1e-9,
        "relative to max |theta|",
    )
    dcov = dense.covariance * s[:, None] * s[None, :]
    checks.add(
        "predict posterior covariance vs dense eq 14",
        (post.covariance_matrix - dcov).abs().max() / dcov.abs().max(),
        1e-8,
        "relative to max |Sigma|",
    )
    v0 = model.start_vel_mean * model.scale
    y0_full = prior.start_positions(z[:, 0])[0] * model.scale + model.loc
    roll = model.dmp.rollout(pred.theta, y0_full, v0, length=model.length)
    checks.add(
        "predicted mean vs DMP.rollout of the posterior mean theta",
        (roll - pred.mean).abs().max(),
        1e-8 * float(pred.mean.abs().max()),
    )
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
    checks.add("std band vs dense R Sigma R^T", (pred.std - std_dense).abs().max(), 1e-8)
    t_dtw = fast.prior.dtw(z).t_star
    checks.equal(
        "DTW t* of the model == public estimate_phase",
        int(t_dtw),
        int(ep.estimate_phase(z, ref, **phase_kw).t_star),
    )
    checks.equal(
        "refined t* (phase_search='dtw') == brute-force dense evidence over candidates",
        int(pred.t_star),
        slow_refined_t_star(torch, paper, zs, env, int(t_dtw)),
    )
    ctx.update(
        prob=prob,
        model=model,
        fast=fast,
        cold=cold,
        od=od,
        obs=obs,
        env=env,
        z=z,
        prior=prior,
        ref=ref,
        phase_kw=phase_kw,
        mixed_obs=mixed_obs,
        mixed_env=mixed_env,
    )


def toy_size(ctx: dict) -> None:
    """The paper's toy size end to end, and the streaming placements' quality against batch
    prediction (information, not a check)."""
    import eaip_torch as ep
    from eaip_torch.data.toy import make_toy_data
    from eaip_torch.streaming import StreamingPredictor

    reps = ctx["reps"]
    res = ctx["res"]
    # --- toy size ----------------------------------------------------------------------------
    toy = make_toy_data()
    toy_m = ep.EnvironmentAdaptiveIP([0, 1]).fit(toy.train, toy.train_env, toy.train_lengths)
    toy_f = ep.EnvironmentAdaptiveIP([0, 1], phase_refine=0.0).fit(
        toy.train, toy.train_env, toy.train_lengths
    )
    tobs, _ = toy.observe(100)
    res["toy"] = interleaved(
        {
            "end_to_end_default": lambda: toy_m.predict(tobs[0], toy.test_env[0]).std,
            "end_to_end_fast_refine0": lambda: toy_f.predict(tobs[0], toy.test_env[0]).std,
        },
        reps,
    )
    # quality of the streaming placements against batch prediction (information, not a check)
    err_b, err_s = [], []
    for i in range(tobs.shape[0]):
        spt = StreamingPredictor(toy_m, env=toy.test_env[i])
        for f in tobs[i]:
            spt.observe(f)
        err_s.append(float((spt.predict().mean - toy.test[i]).abs().mean()))
        err_b.append(
            float((toy_m.predict(tobs[i], toy.test_env[i]).mean - toy.test[i]).abs().mean())
        )
    res["toy"]["streaming_vs_batch_mae_px_100_frames"] = {
        "batch_default": float(np.mean(err_b)),
        "streaming": float(np.mean(err_s)),
    }
