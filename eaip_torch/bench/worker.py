"""The benchmark worker: every measurement in one thread setting (one process each)."""

from __future__ import annotations

import itertools
import json
import math
import resource
import time
from pathlib import Path

import numpy as np

from .peers import (
    dense_posterior,
    literal_condition,
    literal_forcing_omega,
    literal_forcing_targets,
    literal_pipeline,
    literal_position_omega,
    literal_tables,
    slow_refined_t_star,
)
from .problems import Checks, fit_model, interleaved, synthetic_problem, timed
from .reports import _atomic_write


# --- the worker: every measurement in one thread setting -------------------------------------
def worker(mode: str, quick: bool, out_path: Path) -> None:
    import torch

    import eaip_torch as ep
    from eaip_torch import engine, evidence
    from eaip_torch.data.toy import make_toy_data
    from eaip_torch.phase import COMPILED, _dtw_last_row, _dtw_last_row_of, _sq_dist
    from eaip_torch.streaming import StreamingPredictor

    if mode == "single":
        torch.set_num_threads(1)
    threads = torch.get_num_threads()
    print(f"[{mode}] torch {torch.__version__}, {threads} thread(s), quick={quick}", flush=True)
    t_start = [time.perf_counter(), None]

    def _section(name):
        now = time.perf_counter()
        if t_start[1]:
            print(f"[{mode}] {t_start[1]}: {now - t_start[0]:.1f} s", flush=True)
        t_start[0], t_start[1] = now, name

    reps = (15 if mode == "single" else 5) if quick else 100
    res = {"mode": mode, "threads": threads, "peers": {}, "checks": []}
    checks = Checks()
    peers = {}
    for name in ("dtaidistance", "movement_primitives", "pytransform3d"):
        try:
            peers[name] = __import__(name)
            res["peers"][name] = getattr(peers[name], "__version__", "installed")
        except Exception as err:  # any import failure: report it, measure the rest
            res["peers"][name] = f"missing ({type(err).__name__}: {err})"
    dtw_ndim = None
    if "dtaidistance" in peers:
        from dtaidistance import dtw_ndim

        if not dtw_ndim.dtw.try_import_c(verbose=False):
            res["peers"]["dtaidistance"] += " (C library missing: pure Python)"

    _section("Baxter-size headline")
    # --- Baxter-size headline ----------------------------------------------------------------
    prob = synthetic_problem()
    model = fit_model(prob, torch, ep)
    fast = fit_model(prob, torch, ep, phase_refine=0.0)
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

    # correctness of the fast prediction path against slow exact ones
    pred = model.predict(obs, env)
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
        "refined t* (default) == brute-force dense evidence over candidates",
        int(pred.t_star),
        slow_refined_t_star(torch, model, zs, env, int(t_dtw)),
    )

    _section("peer (a): literal numpy eqs 11-14")
    # --- peer (a): literal numpy eqs 11-14 ----------------------------------------------------
    lit = literal_tables(model)
    res["literal"] = {}
    for n_obs in (50, 200):
        o = torch.as_tensor(prob["test"][1, :n_obs, : prob["n_human"]])
        zz = ((o - model.loc[od]) / model.scale[od])[None]
        t_star = torch.tensor([min(model.length, round(1 + (n_obs - 1) * 300 / 449))])
        idx = torch.arange(n_obs, dtype=torch.float64) * (int(t_star) - 1) / (n_obs - 1)
        zn, idxn, en = zz[0].numpy(), idx.numpy(), env.numpy()

        def lit_pos(zn=zn, idxn=idxn, en=en):
            omega, y = literal_position_omega(
                lit["r_op"], lit["p0"], lit["p1"], zn, idxn, od, lit["v0"], lit["p"], lit["d"]
            )
            omega = np.vstack([omega, lit["w_env"]])
            ez = (en - lit["env_loc"]) / lit["env_scale"]
            y = np.concatenate([y, ez - lit["b_env"]])
            nz = np.concatenate([np.full(len(y) - len(ez), lit["noise"]), lit["noise_env"]])
            return literal_condition(lit["mu"], lit["sigma"], omega, y, nz)

        def ours_pos(zz=zz, t_star=t_star):
            frames = evidence.frames(prior, zz, t_star)
            zm, ch = engine.conditioned(prior, frames, prior.check_env(env, 1))
            return model.theta_mean + zm @ model.theta_factor.T, ch

        # timed apart: the literal's 10 MB matrices would leave our call a cold cache
        tt = {
            "literal": timed(lit_pos, max(5, reps // 5), warmup=2),
            "ours": timed(ours_pos, reps, warmup=5),
        }
        lm, lc = lit_pos()
        om, ch = ours_pos()
        fac = model.theta_factor @ ep.gaussian.latent_factor(ch)[0]
        scale_m, scale_c = np.abs(lm).max(), np.abs(lc).max()
        checks.add(
            f"posterior mean, ours vs literal inverse (position, {n_obs} frames)",
            np.abs(om[0].numpy() - lm).max() / scale_m,
            1e-7,
            "relative",
        )
        checks.add(
            f"posterior cov, ours vs literal inverse (position, {n_obs} frames)",
            np.abs((fac @ fac.T).numpy() - lc).max() / scale_c,
            1e-7,
            "relative",
        )
        res["literal"][f"position_{n_obs}"] = {
            **tt,
            "speedup": tt["literal"]["median_s"] / tt["ours"]["median_s"],
            "rows": n_obs * len(od) + 1,
        }
    full = mode == "single" or not quick  # the default-thread quick run skips these sections
    if full:
        # the paper's own observation model: forcing space, eqs 11-12
        frc = fit_model(prob, torch, ep, obs_space="forcing", phase_refine=0.0)
        n_obs = 200
        o = torch.as_tensor(prob["test"][1, :n_obs, : prob["n_human"]])
        zz = ((o - frc.loc[od]) / frc.scale[od])[None]
        t_star = torch.tensor([min(frc.length, round(1 + (n_obs - 1) * 300 / 449))])
        phi_t = frc.dmp.basis_tilde(frc.dmp.canonical(frc.dmp.time_grid(frc.length))).numpy()
        litf = literal_tables(frc)
        span = float(t_star) - 1
        ds = span / ((n_obs - 1) * (frc.length - 1))
        idxn = np.arange(n_obs) * span / (n_obs - 1)
        fs = frc.forcing_scale.numpy()

        def lit_frc():
            fstar = literal_forcing_targets(zz[0].numpy(), ds, frc.dmp, frc.dmp.savgol_window)
            omega, y = literal_forcing_omega(phi_t, fstar, idxn, od, litf["p"], litf["d"])
            omega = np.vstack([omega, litf["w_env"]])
            ez = (env.numpy() - litf["env_loc"]) / litf["env_scale"]
            y = np.concatenate([y, ez - litf["b_env"]])
            nz = np.concatenate([np.tile(frc.noise_var * fs[od] ** 2, n_obs), litf["noise_env"]])
            return literal_condition(litf["mu"], litf["sigma"], omega, y, nz)

        def ours_frc():
            fp = frc.prior
            frames = evidence.frames(fp, zz, t_star)
            zm, ch = engine.conditioned(fp, frames, fp.check_env(env, 1))
            return frc.theta_mean + zm @ frc.theta_factor.T, ch

        tt = {
            "literal": timed(lit_frc, max(5, reps // 5), warmup=2),
            "ours": timed(ours_frc, reps, warmup=5),
        }
        lm, lc = lit_frc()
        om, ch = ours_frc()
        fac = frc.theta_factor @ ep.gaussian.latent_factor(ch)[0]
        checks.add(
            "posterior mean, ours vs literal inverse (forcing eqs 11-12, 200 frames)",
            np.abs(om[0].numpy() - lm).max() / np.abs(lm).max(),
            1e-7,
            "relative",
        )
        checks.add(
            "posterior cov, ours vs literal inverse (forcing eqs 11-12, 200 frames)",
            np.abs((fac @ fac.T).numpy() - lc).max() / np.abs(lc).max(),
            1e-7,
            "relative",
        )
        res["literal"]["forcing_200"] = {
            **tt,
            "speedup": tt["literal"]["median_s"] / tt["ours"]["median_s"],
            "rows": n_obs * len(od) + 1,
        }

        # the literal end-to-end pipeline (needs dtaidistance for its DTW matrix)
        if dtw_ndim is not None:
            obs_np, env_np = obs.numpy(), env.numpy()
            tt = interleaved(
                {
                    "literal_pipeline": lambda: literal_pipeline(
                        model, obs_np, env_np, lit, dtw_ndim
                    ),
                    "ours_default": lambda: model.predict(obs, env).std,
                    "ours_fast_refine0": lambda: fast.predict(obs, env).std,
                },
                max(5, reps // 3),
            )
            ts_lit, m_lit, s_lit = literal_pipeline(model, obs_np, env_np, lit, dtw_ndim)
            pf = fast.predict(obs, env)
            rob = lit["robot"]
            checks.equal("literal pipeline t* == fast-mode t* (DTW)", ts_lit, int(pf.t_star))
            checks.add(
                "literal pipeline robot mean vs fast mode",
                np.abs(m_lit - pf.mean[:, rob].numpy()).max(),
                1e-6,
            )
            checks.add(
                "literal pipeline robot std vs fast mode",
                np.abs(s_lit - pf.std[:, rob].numpy()).max(),
                1e-6,
            )
            res["literal_pipeline"] = tt

    _section("peer (b): DTW vs dtaidistance")
    # --- peer (b): DTW vs dtaidistance ----------------------------------------------------------
    if dtw_ndim is not None:
        fo = (z - z[:, :1])[0]
        fr = ref - ref[:1]
        fo_n, fr_n = fo.numpy().copy(), fr.numpy().copy()
        t_ref = fr.shape[0]
        one = interleaved(
            {
                "ours_estimate_phase": lambda: ep.estimate_phase(z, ref, **phase_kw),
                "ours_dtw_row": lambda: _dtw_last_row_of(fo, fr),
                "ours_dtw_row_vectorised_scan": lambda: _dtw_last_row(_sq_dist(fo, fr)),
                "dtai_open_end_distance": lambda: dtw_ndim.distance(
                    fo_n, fr_n, use_c=True, psi=(0, 0, 0, t_ref - 1)
                ),
                "dtai_warping_paths": lambda: dtw_ndim.warping_paths(fo_n, fr_n, use_c=True),
            },
            reps * 2,
        )
        row = _dtw_last_row_of(fo, fr)
        scan = _dtw_last_row(_sq_dist(fo, fr))
        checks.add(
            f"DTW last row, {'compiled loop' if COMPILED else 'scan (no C build)'} vs the "
            "vectorised scan",
            (row - scan).abs().max().item() / row.abs().max().item(),
            1e-13,
            "relative",
        )
        _, paths = dtw_ndim.warping_paths(fo_n, fr_n, use_c=True)
        checks.add(
            "DTW last row vs dtaidistance warping_paths (squared)",
            np.abs(row.numpy() - paths[-1, 1:] ** 2).max() / row.abs().max().item(),
            1e-12,
            "relative",
        )
        d_psi = dtw_ndim.distance(fo_n, fr_n, use_c=True, psi=(0, 0, 0, t_ref - 1))
        checks.add(
            "open-end DTW distance vs dtaidistance psi-relaxed distance",
            abs(math.sqrt(float(row.min())) - d_psi),
            1e-9,
        )
        b = 256
        obs_b = torch.as_tensor(prob["test"][:, :50, : prob["n_human"]]).repeat(b // 8, 1, 1)
        obs_b = obs_b + 0.01 * torch.randn(obs_b.shape, dtype=torch.float64)
        zb = (obs_b - model.loc[od]) / model.scale[od]
        fb = (zb - zb[:, :1]).numpy()
        bat = interleaved(
            {
                "ours_estimate_phase": lambda: ep.estimate_phase(zb, ref, **phase_kw),
                "dtai_open_end_distance_loop": lambda: [
                    dtw_ndim.distance(q, fr_n, use_c=True, psi=(0, 0, 0, t_ref - 1)) for q in fb
                ],
            },
            max(3, reps // 10),
            warmup=1,
        )
        res["dtw"] = {"one_query": one, "batch_256": bat, "shape": [50, t_ref, len(od)]}

    _section("peer (c): DMP rollout vs movement_primitives")
    # --- peer (c): DMP rollout vs movement_primitives ------------------------------------------
    dmp = ep.DMP(n_basis=20)
    robot = torch.as_tensor(prob["demos"][0][:, prob["n_human"] :])
    y7 = ep.resample(robot, 500)  # (500, 7)
    theta7 = dmp.fit(y7)
    v0 = ep.derivatives(y7, 1 / 499)[0][0]
    p0, p1, r7 = dmp.rollout_operator(500)
    rol = {
        "ours_DMP.rollout": lambda: dmp.rollout(theta7, y7[0], v0, length=500),
        "ours_precomputed_operator": lambda: (
            torch.einsum("km,dm->kd", r7, theta7) + p0[:, None] * y7[0] + p1[:, None] * v0
        ),
    }
    if "movement_primitives" in peers:
        from movement_primitives.dmp import DMP as MPDMP

        mp = MPDMP(n_dims=7, execution_time=1.0, dt=1 / 499, n_weights_per_dim=20)
        tgrid = np.linspace(0.0, 1.0, 500)
        mp.imitate(tgrid, y7.numpy())
        mp.configure(start_y=y7[0].numpy(), goal_y=y7[-1].numpy())
        rol["movement_primitives_open_loop"] = lambda: mp.open_loop()
    rt = interleaved(rol, max(5, reps // 3))
    ours_roll = dmp.rollout(theta7, y7[0], v0, length=500)
    # slow exact: step the same discretisation (exact ZOH of the trapezoid input) one by one
    a_, b_, tau = dmp.alpha_y, dmp.beta_y, dmp.tau
    aug = torch.zeros(3, 3, dtype=torch.float64)
    aug[:2, :2] = torch.tensor([[0.0, 1.0], [-(tau**2) * a_ * b_, -tau * a_]])
    aug[1, 2] = 1.0
    e = torch.linalg.matrix_exp(aug / 499)
    ad, bd = e[:2, :2], e[:2, 2]
    u = tau**2 * dmp.basis_tilde(dmp.canonical(torch.linspace(0, 1, 500, dtype=torch.float64)))
    u = u @ theta7.T  # (500, 7)
    x = torch.stack([y7[0], v0])  # (2, 7)
    steps = [x[0]]
    for k in range(499):
        x = ad @ x + bd[:, None] * (0.5 * (u[k] + u[k + 1]))
        steps.append(x[0])
    checks.add(
        "DMP.rollout vs step-by-step integration of the same discretisation",
        (torch.stack(steps) - ours_roll).abs().max(),
        1e-9,
    )
    res["rollout"] = {"timing": rt, "dofs": 7, "steps": 500}
    res["rollout"]["reproduction_rmse_ours"] = float(((ours_roll - y7) ** 2).mean().sqrt())
    if "movement_primitives" in peers:
        _, ymp = mp.open_loop()
        res["rollout"]["reproduction_rmse_movement_primitives"] = float(
            np.sqrt(((ymp[:500] - y7.numpy()) ** 2).mean())
        )

    if full:
        _section("streaming")
        # --- streaming ---------------------------------------------------------------------------
        sp = StreamingPredictor(model, env=env)
        frames = torch.as_tensor(prob["test"][0, :, : prob["n_human"]])
        n_fr = frames.shape[0]
        k = [0]

        def step():
            sp.observe(frames[k[0] % n_fr])
            k[0] += 1

        def step_predict():
            step()
            return sp.predict()

        def step_predict_std():
            return step_predict().std

        strm = {}
        for name, fn in (
            ("observe", step),
            ("observe_predict_mean", step_predict),
            ("observe_predict_mean_std", step_predict_std),
        ):
            sp.reset()
            k[0] = 0
            strm[name] = timed(fn, reps * 3, warmup=5)

        # flat in the number of frames: state size and time per frame after N frames
        def state_bytes(spr):
            return int(
                sum(
                    v.numel() * v.element_size()
                    for v in vars(spr).values()
                    if isinstance(v, torch.Tensor) and v is not spr.prior.ref_features
                )
            )

        sp.reset()
        k[0] = 0
        grow = []
        marks = (10, 100, 1000) if quick else (10, 100, 1000, 10000)
        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        done = 0
        for mark in marks:
            while done < mark:
                step()
                done += 1
            t_obs = timed(step, 30, warmup=0)
            done += 30
            grow.append(
                {
                    "frames": mark,
                    "state_bytes": state_bytes(sp),
                    "observe_median_s": t_obs["median_s"],
                    "maxrss_kb_delta": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0,
                }
            )
        strm["growth"] = grow
        from .via import streaming as via_streaming  # issue 11: via-points, the robot's state

        strm["via"] = via_streaming(model, prob, reps * 3)
        res["streaming"] = strm
        # streaming correctness: batch conditioning at the same placements, and the DTW phase
        sp.reset()
        placed = []
        for f in frames[:60]:
            sp.observe(f)
            placed.append(float(sp.last_placement))
        sz = (frames[:60] - model.loc[od]) / model.scale[od]
        pl = torch.tensor(placed, dtype=torch.float64)
        dense_s, _ = dense_posterior(torch, ep, model, sz, pl, env)
        sp_pred = sp.predict()
        sp_post = sp_pred.posterior  # original units: back to standardised ones
        theta_s = (sp_post.mean - model.prior.theta_shift) / model.prior.theta_scale
        checks.add(
            "streaming posterior mean vs dense eq 14 at the same placements",
            (theta_s - dense_s.mean).abs().max() / dense_s.mean.abs().max(),
            1e-9,
            "relative",
        )
        fac = sp_post.factor / model.prior.theta_scale[:, None]
        checks.add(
            "streaming posterior cov vs dense eq 14 at the same placements",
            (fac @ fac.T - dense_s.covariance).abs().max() / dense_s.covariance.abs().max(),
            1e-8,
            "relative",
        )
        checks.equal(
            "streaming t* (incremental DTW) == estimate_phase on all frames",
            int(sp.t_star),
            int(ep.estimate_phase(sz, ref, **phase_kw).t_star),
        )

        _section("toy size")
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

    _section("batched throughput")
    # --- batched throughput ---------------------------------------------------------------------
    bs = (1, 16, 256, 1024) if quick else (1, 4, 16, 64, 256, 1024, 4096)
    if quick and mode != "single":
        bs = bs[:2]
    # the 48 movements at six speeds (t* spread as a real batch's would be), with noise
    pool, penv = mixed_obs, mixed_env
    gen = torch.Generator().manual_seed(0)

    def batch(b, device="cpu"):
        rep = -(-b // pool.shape[0])
        o = pool.repeat(rep, 1, 1)[:b]
        o = o + 0.01 * torch.randn(o.shape, dtype=torch.float64, generator=gen)
        return o.to(device), penv.repeat(rep, 1)[:b].to(device)

    thr = []
    for b in bs:
        ob, eb = batch(b)
        r_b = max(5, min(reps, int(2000 / b) + 2))  # at least 5: one slow call is no median
        warm = 0 if ((quick or mode != "single") and b >= 1024) else 1
        for name, mdl in (("default", model), ("fast_refine0", fast)):
            t_mean = timed(lambda mdl=mdl, ob=ob, eb=eb: mdl.predict(ob, eb), r_b, warmup=warm)
            pr = mdl.predict(ob, eb)
            t_std = timed(lambda pr=pr: pr.std, r_b, warmup=warm)
            both = t_mean["median_s"] + t_std["median_s"]
            cold_row = {}
            if name == "default" and b in (1, 1024):
                # every call from emptied tables (model.clear_cache), on its own model
                t_cold = timed(
                    lambda ob=ob, eb=eb: (cold.clear_cache(), cold.predict(ob, eb).std),
                    max(2, r_b // 2),
                    warmup=0,
                )
                cold_row = {
                    "mean_std_cold_tables_per_s": b / t_cold["median_s"],
                    "distinct_t_star": int(torch.unique(pr.t_star).numel()),
                }
            thr.append(
                {
                    **cold_row,
                    "B": b,
                    "config": name,
                    "mean_only_per_s": b / t_mean["median_s"],
                    "mean_std_per_s": b / both,
                    "mean_only_median_s": t_mean["median_s"],
                    "std_median_s": t_std["median_s"],
                    "reps": r_b,
                }
            )
        print(f"[{mode}] batched B={b} done", flush=True)
    # batched == one at a time
    ob, eb = batch(16)
    pb = model.predict(ob, eb)
    one = torch.stack([model.predict(ob[i], eb[i]).mean for i in range(16)])
    checks.add("batched predict vs one at a time (B=16)", (pb.mean - one).abs().max(), 1e-9)
    # the kept tables (factors, maps, std bands per (T', t*)) against forming every block
    # from the rows in the same call
    ob, eb = batch(64)
    kept = model.predict(ob, eb)
    model.keep_tables = False
    try:
        formed = model.predict(ob, eb)
    finally:
        model.keep_tables = True
    checks.equal(
        "t* with kept tables == t* formed per call (B=64, all equal)",
        bool(torch.equal(kept.t_star, formed.t_star)),
        True,
    )
    checks.add(
        "mean and std with kept tables vs formed per call (B=64)",
        max((kept.mean - formed.mean).abs().max(), (kept.std - formed.std).abs().max()),
        1e-9,
    )
    res["batched"] = thr

    _section("GPU")
    # --- GPU -------------------------------------------------------------------------------------
    res["gpu"] = None
    if torch.cuda.is_available() and mode == "default":
        try:
            dev = torch.device("cuda")
            g_model = fit_model(prob, torch, ep).to(dev)
            g_fast = fit_model(prob, torch, ep, phase_refine=0.0).to(dev)
            gthr = []
            for b in bs:
                ob, eb = batch(b, dev)
                for name, mdl in (("default", g_model), ("fast_refine0", g_fast)):
                    tt = timed(
                        lambda mdl=mdl, ob=ob, eb=eb: mdl.predict(ob, eb).std,
                        max(3, reps // 5),
                        warmup=2,
                        sync=torch.cuda.synchronize,
                    )
                    gthr.append(
                        {"B": b, "config": name, "mean_std_per_s": b / tt["median_s"], **tt}
                    )
            ob, eb = batch(64)
            diff = g_model.predict(ob.to(dev), eb.to(dev)).mean.cpu() - model.predict(ob, eb).mean
            checks.add("GPU batched predict vs CPU (B=64)", diff.abs().max(), 1e-8)
            res["gpu"] = {"device": torch.cuda.get_device_name(0), "batched": gthr}
        except Exception as err:  # report, do not crash the CPU figures
            res["gpu"] = {"error": f"{type(err).__name__}: {err}"}
            checks.equal("GPU batched paths run", "error", "ok", note=res["gpu"]["error"])

    _section("scaling sweeps (single-threaded worker only)")
    # --- scaling sweeps (single-threaded worker only) ------------------------------------------
    if mode == "single":
        sweeps = {}
        sw_reps = 5 if quick else 40
        grid = {
            "observed": (25, 100, 400) if quick else (25, 50, 100, 200, 300, 400),
            "S": (5, 30, 200) if quick else (5, 10, 15, 30, 60, 100, 200),
            "M": (10, 20, 50) if quick else (10, 15, 20, 30, 40, 50),
            "dofs": (2, 13, 40) if quick else (2, 4, 8, 13, 20, 30, 40),
        }
        for key, values in grid.items():
            rows = []
            for v in values:
                kw = {}
                if key == "S":
                    kw["s"] = v
                if key == "dofs":
                    kw["n_human"] = max(1, v // 2)
                    kw["n_robot"] = v - max(1, v // 2)
                pr = synthetic_problem(**kw)
                mb = 20 if key != "M" else v
                md = fit_model(pr, torch, ep, n_basis=mb)
                mf = fit_model(pr, torch, ep, n_basis=mb, phase_refine=0.0)
                n_obs = v if key == "observed" else 50
                ob = torch.as_tensor(pr["test"][0, :n_obs, : pr["n_human"]])
                eb = torch.as_tensor(pr["test_env"][0])
                zq = ((ob - md.loc[: pr["n_human"]]) / md.scale[: pr["n_human"]])[None]
                refq = md.reference[:, : pr["n_human"]]
                kwq = dict(phase_kw, rate=float(md.rate))
                tt = interleaved(
                    {
                        "end_to_end_default": lambda md=md, ob=ob, eb=eb: md.predict(ob, eb).std,
                        "end_to_end_fast_refine0": lambda mf=mf, ob=ob, eb=eb: (
                            mf.predict(ob, eb).std
                        ),
                        "phase_dtw": lambda zq=zq, refq=refq, kwq=kwq: ep.estimate_phase(
                            zq, refq, **kwq
                        ),
                    },
                    sw_reps,
                    warmup=2,
                )
                rows.append({key: v, **{k2: t2["median_s"] for k2, t2 in tt.items()}})
            sweeps[key] = rows
            print(f"[{mode}] sweep {key} done", flush=True)
        res["sweeps"] = sweeps

    _section(None)
    res["checks"] = checks.rows
    _atomic_write(out_path, json.dumps(res, indent=1))


def rss_probe(out_path: Path, quick: bool) -> None:
    """Peak RSS of the Baxter-size benchmark alone: fit, 200 predictions, a 1000-frame stream
    (50 and 300 with ``quick``)."""
    import torch

    import eaip_torch as ep
    from eaip_torch.streaming import StreamingPredictor

    torch.set_num_threads(1)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    prob = synthetic_problem()
    model = fit_model(prob, torch, ep)
    obs = torch.as_tensor(prob["test"][0, :50, : prob["n_human"]])
    env = torch.as_tensor(prob["test_env"][0])
    for _ in range(50 if quick else 200):
        _ = model.predict(obs, env).std
    sp = StreamingPredictor(model, env=env)
    frames = torch.as_tensor(prob["test"][0, :, : prob["n_human"]])
    for i in range(300 if quick else 1000):
        _ = sp.observe(frames[i % frames.shape[0]]).predict().std
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    doc = {"after_imports_kb": base, "peak_kb": peak, "predictions": 50 if quick else 200}
    doc["frames"] = 300 if quick else 1000
    _atomic_write(out_path, json.dumps(doc))


# --- report -----------------------------------------------------------------------------------
