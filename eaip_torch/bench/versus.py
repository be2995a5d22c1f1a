"""Benchmark sections against the peers: literal eqs 11-14, dtaidistance's DTW,
movement_primitives' DMP."""

from __future__ import annotations

import math

import numpy as np

from .peers import (
    _block_diag,
    frames_noise,
    literal_condition,
    literal_forcing_omega,
    literal_forcing_targets,
    literal_pipeline,
    literal_position_omega,
    literal_tables,
)
from .problems import fit_model, interleaved, timed


def literal(ctx: dict) -> None:
    """Peer (a): the literal numpy eqs 11-14 with an explicit inverse, position and forcing space,
    and the literal end-to-end pipeline."""
    import torch

    import eaip_torch as ep
    from eaip_torch import engine, evidence

    reps = ctx["reps"]
    res = ctx["res"]
    checks = ctx["checks"]
    dtw_ndim = ctx["dtw_ndim"]
    full = ctx["full"]
    prob = ctx["prob"]
    model = ctx["model"]
    fast = ctx["fast"]
    od = ctx["od"]
    obs = ctx["obs"]
    env = ctx["env"]
    prior = ctx["prior"]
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
            per_dof = np.full(len(od), lit["noise"])
            frames = frames_noise(np, lit["kappa"], per_dof, len(zn))
            nz = _block_diag(frames, np.diag(lit["noise_env"]))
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
            per_dof = frc.prior.noise_var * fs[od] ** 2
            frames = frames_noise(np, float(frc.prior.frame_correlation), per_dof, n_obs)
            nz = _block_diag(frames, np.diag(litf["noise_env"]))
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


def dtw(ctx: dict) -> None:
    """Peer (b): the open-end DTW against dtaidistance's C DTW, one query and a batch of 256."""
    import torch

    import eaip_torch as ep
    from eaip_torch.phase import COMPILED, _dtw_last_row, _dtw_last_row_of, _sq_dist

    reps = ctx["reps"]
    res = ctx["res"]
    checks = ctx["checks"]
    dtw_ndim = ctx["dtw_ndim"]
    prob = ctx["prob"]
    model = ctx["model"]
    od = ctx["od"]
    z = ctx["z"]
    ref = ctx["ref"]
    phase_kw = ctx["phase_kw"]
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


def rollout(ctx: dict) -> None:
    """Peer (c): the DMP rollout against movement_primitives, and against stepping the same
    discretisation."""
    import torch

    import eaip_torch as ep

    reps = ctx["reps"]
    res = ctx["res"]
    checks = ctx["checks"]
    peers = ctx["peers"]
    prob = ctx["prob"]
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
