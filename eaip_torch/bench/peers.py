"""The peers the benchmark compares with: the paper's formulas literally in numpy, and slow
exact references (dense eq 14, brute-force evidence)."""

from __future__ import annotations

import math

import numpy as np


# --- peer (a): the paper's formulas, literally, in numpy -------------------------------------
def frames_noise(xp, kappa: float, noise_per_dof, n_obs: int):
    """The frames' noise covariance (T' n, T' n), frame-major, written densely: noise_d
    rho^|i - j| between frames i and j of DoF d, rho = (kappa - 1) / (kappa + 1) (the AR(1)
    residual of ``frame_correlation``; diagonal for kappa = 1), 0 across DoFs. ``xp``: numpy
    or torch; ``noise_per_dof`` (n,)."""
    rho = (kappa - 1.0) / (kappa + 1.0)
    k = xp.arange(n_obs, dtype=xp.float64)
    corr = rho ** abs(k[:, None] - k[None, :])
    return xp.kron(corr, xp.diag(xp.asarray(noise_per_dof, dtype=xp.float64)))


def _block_diag(a, b):
    out = np.zeros((a.shape[0] + b.shape[0],) * 2)
    out[: a.shape[0], : a.shape[0]] = a
    out[a.shape[0] :, a.shape[0] :] = b
    return out


def literal_condition(mu, sigma, omega, f_star, noise):
    """Eqs 13-14 as written: A = noise + Omega Sigma Omega^T, inverted explicitly; ``noise``
    a vector of variances or a covariance matrix."""
    noise = np.asarray(noise)
    a = (np.diag(noise) if noise.ndim == 1 else noise) + omega @ sigma @ omega.T  # eq 13 / 19
    a_inv = np.linalg.inv(a)
    k = sigma @ omega.T @ a_inv
    mean = mu + k @ (f_star - omega @ mu)  # eq 14
    cov = sigma - k @ omega @ sigma
    return mean, cov


def literal_position_omega(r_op, p0, p1, z, idx, od, v0, p, d):
    """Position-space Omega: frame k of DoF od[j] observes the rollout operator's row at the
    fractional reference index idx[k] (the position analogue of eq 12's block diagonal)."""
    t = r_op.shape[0]
    n_obs, n = z.shape
    omega = np.zeros((n_obs * n, d))
    y = np.zeros(n_obs * n)
    for k in range(n_obs):
        lo = min(int(np.floor(idx[k])), t - 2)
        fr = idx[k] - lo
        row = r_op[lo] * (1 - fr) + r_op[lo + 1] * fr
        q0 = p0[lo] * (1 - fr) + p0[lo + 1] * fr
        q1 = p1[lo] * (1 - fr) + p1[lo + 1] * fr
        for j, dof in enumerate(od):
            omega[k * n + j, dof * p : (dof + 1) * p] = row
            y[k * n + j] = z[k, j] - q0 * z[0, j] - q1 * v0[j]
    return omega, y


def literal_forcing_omega(phi_t, fstar, idx, od, p, d):
    """Eq 12: block-diagonal Phi~ = [phi(x_t)^T, alpha_y beta_y] rows at the observed phases."""
    t = phi_t.shape[0]
    n_obs, n = fstar.shape
    omega = np.zeros((n_obs * n, d))
    for k in range(n_obs):
        lo = min(int(np.floor(idx[k])), t - 2)
        fr = idx[k] - lo
        row = phi_t[lo] * (1 - fr) + phi_t[lo + 1] * fr
        for j, dof in enumerate(od):
            omega[k * n + j, dof * p : (dof + 1) * p] = row
    return omega, fstar.reshape(-1)


def literal_forcing_targets(z, ds, dmp, window):
    """Eq 11 from the observation's first and second derivatives (the model's own
    Savitzky-Golay stencils, so both sides differentiate alike)."""
    from eaip_torch.dmp import _savgol_matrices, default_savgol_window

    n = z.shape[0]
    w = default_savgol_window(n) if window is None else window
    w = min(w, n if n % 2 else n - 1)
    d1, d2 = _savgol_matrices(n, w, min(3, w - 1))
    yd, ydd = (d1 @ z) / ds, (d2 @ z) / ds**2
    a, b, tau = dmp.alpha_y, dmp.beta_y, dmp.tau
    return ydd / tau**2 + a * b * z + a * yd / tau


def literal_pipeline(model, obs_np, env_np, lit, dtw_ndim):
    """The paper's prediction written out in numpy: DTW phase (dtaidistance's C matrix, the
    same normalised open-end choice), eq 14 with an explicit inverse, and the robot's rollout
    with its std band from the full posterior covariance."""
    od = lit["od"]
    z = (obs_np - lit["loc"][od]) / lit["scale"][od]
    fo = z - z[:1]
    _, paths = dtw_ndim.warping_paths(fo, lit["ref_feat"], use_c=True)
    row = paths[-1, 1:] ** 2
    j = np.arange(1, lit["t"] + 1)
    t_star = int(np.argmin(row / (z.shape[0] + j))) + 1
    idx = np.arange(z.shape[0]) * (t_star - 1) / (z.shape[0] - 1)
    omega, y = literal_position_omega(
        lit["r_op"], lit["p0"], lit["p1"], z, idx, od, lit["v0"], lit["p"], lit["d"]
    )
    ez = (env_np - lit["env_loc"]) / lit["env_scale"]
    omega = np.vstack([omega, lit["w_env"]])
    y = np.concatenate([y, ez - lit["b_env"]])
    frames = frames_noise(np, lit["kappa"], np.full(len(od), lit["noise"]), z.shape[0])
    noise = _block_diag(frames, np.diag(lit["noise_env"]))
    mean, cov = literal_condition(lit["mu"], lit["sigma"], omega, y, noise)
    out_m, out_s = [], []
    y0 = lit["start"].copy()
    y0[od] = z[0]
    for dof in lit["robot"]:
        blk = slice(dof * lit["p"], (dof + 1) * lit["p"])
        traj = lit["r_full"] @ mean[blk] + lit["p0"] * y0[dof] + lit["p1"] * lit["v0_all"][dof]
        var = np.einsum("tm,mk,tk->t", lit["r_full"], cov[blk, blk], lit["r_full"])
        out_m.append(traj * lit["scale"][dof] + lit["loc"][dof])
        out_s.append(np.sqrt(var + lit["band_noise"]) * lit["scale"][dof])
    return t_star, np.stack(out_m, 1), np.stack(out_s, 1)


def literal_tables(model):
    """The dense prior and operators the literal code works with, in numpy."""
    od = list(model.observed_dofs)
    p = model.dmp.n_params
    p0, p1, r_op = (x.numpy() for x in model.dmp.rollout_operator(model.length))
    f = model.theta_factor.numpy()
    lik = model.env_likelihood
    start = model.start_mean.numpy()
    return {
        "od": od,
        "robot": [i for i in range(model.n_dofs) if i not in od],
        "p": p,
        "d": model.theta_mean.numel(),
        "t": model.length,
        "mu": model.theta_mean.numpy(),
        "sigma": f @ f.T,
        "r_op": r_op,
        "r_full": r_op,
        "p0": p0,
        "p1": p1,
        "v0": model.start_vel_mean.numpy()[od],
        "v0_all": model.start_vel_mean.numpy(),
        "loc": model.loc.numpy(),
        "scale": model.scale.numpy(),
        "ref_feat": (model.reference[:, od] - model.reference[:1, od]).numpy(),
        "env_loc": model.env_loc.numpy(),
        "env_scale": model.env_scale.numpy(),
        "w_env": lik.weight.numpy(),
        "b_env": lik.bias.numpy(),
        # the frames condition at sigma^2 kappa (frame_correlation); the band adds sigma^2
        "noise": model.prior.noise_var,
        "kappa": float(model.prior.frame_correlation),
        "band_noise": model.noise_var,
        # the fit's sigma_e^2 (what "auto" chose overrides the likelihood's)
        "noise_env": model.prior.env_noise().numpy(),
        "start": start,
    }


# --- slow exact references for the checks ----------------------------------------------------
def dense_observation(torch, model, z, idx):
    """H (m, d) and y (m,) of the position-space observation, built from the DMP operator."""
    od = list(model.observed_dofs)
    p, d, t = model.dmp.n_params, model.theta_mean.numel(), model.length
    p0, p1, r_op = model.dmp.rollout_operator(t)
    lo = idx.floor().long().clamp(max=t - 2)
    fr = (idx - lo).unsqueeze(-1)
    rows = r_op[lo] * (1 - fr) + r_op[lo + 1] * fr
    q0 = p0[lo] * (1 - fr[:, 0]) + p0[lo + 1] * fr[:, 0]
    q1 = p1[lo] * (1 - fr[:, 0]) + p1[lo + 1] * fr[:, 0]
    h = torch.zeros(z.shape[0], len(od), d, dtype=torch.float64)
    for j, dof in enumerate(od):
        h[:, j, dof * p : (dof + 1) * p] = rows
    y = z - q0[:, None] * z[0] - q1[:, None] * model.start_vel_mean[od]
    return h.reshape(-1, d), y.reshape(-1)


def _dense_frames_noise(torch, model, z):
    """The frames' noise covariance of standardised frames z (T', n), densely."""
    n = len(model.observed_dofs)
    per_dof = torch.full((n,), model.prior.noise_var, dtype=torch.float64)
    return frames_noise(torch, float(model.prior.frame_correlation), per_dof, z.shape[0])


def dense_posterior(torch, ep, model, z, idx, env):
    h, y = dense_observation(torch, model, z, idx)
    noise = _dense_frames_noise(torch, model, z)
    if env is not None:
        lik = model.env_likelihood
        h = torch.cat([h, lik.weight])
        y = torch.cat([y, (env - model.env_loc) / model.env_scale - lik.bias])
        noise = torch.block_diag(noise, torch.diag(model.prior.env_noise()))
    cov = model.theta_factor @ model.theta_factor.T
    return ep.condition_gaussian(model.theta_mean, cov, h, y, noise), (h, y, noise)


def slow_refined_t_star(torch, model, z, env, t_dtw):
    """phase_refine by brute force: each candidate's evidence from the dense N(y; H mu,
    H Sigma H^T + R), with torch.distributions, one candidate at a time."""
    grid = torch.linspace(
        1 - model.phase_refine, 1 + model.phase_refine, model.phase_candidates, dtype=z.dtype
    )
    cands = (t_dtw * grid).round().clamp(2, model.length)
    cov = model.theta_factor @ model.theta_factor.T
    best, best_ll = None, -math.inf
    for c in cands.tolist():
        idx = torch.arange(z.shape[0], dtype=z.dtype) * (c - 1) / (z.shape[0] - 1)
        h, y = dense_observation(torch, model, z, idx)
        noise = _dense_frames_noise(torch, model, z)
        if env is not None:
            lik = model.env_likelihood
            h = torch.cat([h, lik.weight])
            y = torch.cat([y, (env - model.env_loc) / model.env_scale - lik.bias])
            noise = torch.block_diag(noise, torch.diag(model.prior.env_noise()))
        a = h @ cov @ h.T + noise
        mvn = torch.distributions.MultivariateNormal(h @ model.theta_mean, covariance_matrix=a)
        ll = float(mvn.log_prob(y))
        if ll > best_ll:
            best, best_ll = int(c), ll
    return best
