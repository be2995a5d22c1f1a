"""Eq 14 (and eqs 17-19) from the raw demonstrations, by the references of tests/reference.py.

Nothing is read from the model's buffers: the reference standardises the demonstrations
itself, fits theta with the reference DMP (eqs 3-4 by numpy least squares), forms the prior
mean and covariance with numpy (eq 8), builds the observation matrix H from the reference
integrator of eq 1 (position space) or the eq 2 basis (forcing space, eqs 10-12), the
environment rows from its own ridge regression and leave-one-out refits (eq 16), and solves
eq 14 with numpy. The only thing taken from the prediction is t* (checked separately against
open-end DTW, eq 5), because the rows depend on where the frames are placed.
"""

import math

import numpy as np
import pytest
import reference as ref
import torch
from conftest import est_tol, module_scope, tol

import eaip_torch as ep

M = 7
GAINS = {"alpha_y": 16.0, "beta_y": 3.5, "alpha_x": 2.8, "tau": 1.4}
T, S = 50, 9
OBSERVED = [0]
_MEASURE = None  # a list to record the measured errors into (see the tolerances' comments)


def _rel(got, want):
    return float(np.abs(got - want).max() / np.abs(want).max())


def _demos():
    g = np.random.default_rng(42)
    s = np.linspace(0, 1, T)
    env = g.uniform(1.0, 3.0, size=S)
    demos = []
    for j in range(S):
        h = env[j]
        x = 300 * (10 * s**3 - 15 * s**4 + 6 * s**5) * (1 + 0.05 * g.normal())
        y = 80 * h * np.sin(np.pi * s) ** 2 + 5 * g.normal() * s
        r = 0.4 * h * s**2 + 0.05 * g.normal() * np.sin(2 * np.pi * s)  # a robot DoF, radians
        demos.append(np.stack([x, y, r], axis=1) + g.normal(0, 0.3, size=(T, 3)))
    return np.array(demos), env[:, None] * 100.0  # the environment in cm


@pytest.fixture(scope=module_scope)
def demos():
    return _demos()


@pytest.fixture(scope=module_scope)
def rollout_matrices():
    """p0, p1 (T,) and R (T, M + 1) of the reference integrator: eq 1 is linear in
    (y0, v0, theta), so each is the response to one unit input."""
    zero = np.zeros(M + 1)
    kw = {"hold": "trapezoid", "substeps": 20, **GAINS}
    p0 = ref.integrate_eq1(zero, 1.0, 0.0, T, **kw)
    p1 = ref.integrate_eq1(zero, 0.0, 1.0, T, **kw)
    r = np.stack([ref.integrate_eq1(np.eye(M + 1)[j], 0.0, 0.0, T, **kw) for j in range(M + 1)], 1)
    return p0, p1, r


@pytest.fixture(scope=module_scope)
def rk4_error(rollout_matrices):
    """The reference integrator's own relative error at 20 sub-steps (Richardson: against
    40, times 16 / 15), which enters H in position space and every rollout."""
    zero = np.zeros(M + 1)
    kw = {"hold": "trapezoid", "substeps": 40, **GAINS}
    fine = (
        ref.integrate_eq1(zero, 1.0, 0.0, T, **kw),
        ref.integrate_eq1(zero, 0.0, 1.0, T, **kw),
        np.stack([ref.integrate_eq1(np.eye(M + 1)[j], 0.0, 0.0, T, **kw) for j in range(M + 1)], 1),
    )
    return max(_rel(a, b) for a, b in zip(rollout_matrices, fine)) * 16 / 15


def _prior(y):
    """Per-DoF standardisation over the demonstrations, theta by the reference DMP fit, and
    eq 8's mean and covariance (divided by S)."""
    loc = y.mean(axis=(0, 1))
    scale = y.std(axis=(0, 1))
    z = (y - loc) / scale
    win = ref.default_window(T)
    theta = np.array([ref.fit_dmp(z[j], M, window=win, **GAINS).reshape(-1) for j in range(len(z))])
    mu = theta.mean(0)
    sigma = (theta - mu).T @ (theta - mu) / len(theta)
    v0 = np.array([ref.savgol_derivatives(z[j], 1 / (T - 1), win)[0][0] for j in range(len(z))])
    return loc, scale, z, theta, mu, sigma, v0.mean(0)


def _lerp(table, idx):
    lo = min(math.floor(idx), len(table) - 2)
    frac = idx - lo
    return (1 - frac) * table[lo] + frac * table[lo + 1]


def _position_observation(z_obs, t_star, mats, mu_len, v0):
    """H (m, d), y - offset (m,) of standardised observed frames (T', n) placed at reference
    indices k (t* - 1) / (T' - 1), started at their first frame with velocity v0."""
    p0, p1, r = mats
    n_obs = len(z_obs)
    p = M + 1
    rows, ys = [], []
    for k in range(n_obs):
        idx = k * (t_star - 1) / (n_obs - 1)
        for i, d in enumerate(OBSERVED):
            h = np.zeros(mu_len)
            h[d * p : (d + 1) * p] = _lerp(r, idx)
            rows.append(h)
            ys.append(z_obs[k, i] - _lerp(p0, idx) * z_obs[0, i] - _lerp(p1, idx) * v0[d])
    return np.array(rows), np.array(ys)


def _forcing_observation(z_obs, t_star, theta, mu_len):
    """H (m, d), f* (m,) and the rows' forcing scale: eq 11's forcing of the observed frames
    against eq 12's rows Phi~ = [phi(x)^T, alpha_y beta_y]."""
    a, b, tau = GAINS["alpha_y"], GAINS["beta_y"], GAINS["tau"]
    n_obs = len(z_obs)
    ds = (t_star - 1) / ((n_obs - 1) * (T - 1))  # normalised time per observed frame
    yd, ydd = ref.savgol_derivatives(z_obs, 1.0, ref.default_window(n_obs))
    yd, ydd = yd / ds, ydd / ds**2
    fstar = ydd / tau**2 + a * b * z_obs + a * yd / tau  # eq 11
    s = np.linspace(0, 1, T)
    phi_t = np.concatenate(
        [
            ref.basis(
                np.exp(-GAINS["alpha_x"] * GAINS["tau"] * s), M, GAINS["alpha_x"], GAINS["tau"]
            ),
            np.full((T, 1), a * b),
        ],
        axis=1,
    )
    p = M + 1
    rows, ys, scales = [], [], []
    for k in range(n_obs):
        idx = k * (t_star - 1) / (n_obs - 1)
        for i, d in enumerate(OBSERVED):
            h = np.zeros(mu_len)
            h[d * p : (d + 1) * p] = _lerp(phi_t, idx)
            rows.append(h)
            ys.append(fstar[k, i])
            values = theta[:, d * p : (d + 1) * p] @ phi_t.T  # (S, T) forcing of the demos
            scales.append(values.std())
    return np.array(rows), np.array(ys), np.array(scales)


def _original_units(mean, cov, loc, scale):
    """theta = [w, g] per DoF back to original units: w scales, g = scale g + loc."""
    p = M + 1
    sc = np.repeat(scale, p)
    shift = np.zeros_like(mean)
    shift[p - 1 :: p] = loc
    return mean * sc + shift, cov * np.outer(sc, sc)


def _env_rows(theta, env, env_star, ridge=1e-2):
    """The e* rows of eqs 17-19: standardised e, ridge on z-scored theta, sigma_e^2 by explicit
    leave-one-out refits. Returns (H_e (k, d), e* - intercept (k,), sigma_e^2 (k,))."""
    eloc, escale = env.mean(0), env.std(0)
    ez = (env - eloc) / escale
    zt, tmean, tsd = ref.zscore_columns(theta)
    lam = ridge * np.trace(zt @ zt.T) / len(zt)
    beta, b = ref.ridge_fit(zt, ez, lam)
    w = (beta / tsd[:, None]).T
    bias = b - w @ tmean
    res = []  # leave-one-out refits of the slope (the intercept is the mean of all S)
    for i in range(len(zt)):
        keep = np.arange(len(zt)) != i
        zk = zt[keep]
        bi = np.linalg.solve(zk.T @ zk + lam * np.eye(zt.shape[1]), zk.T @ ez[keep])
        res.append(ez[i] - zt[i] @ bi)
    nv = np.maximum((np.array(res) ** 2).mean(0), 1e-4)
    return w, (env_star - eloc) / escale - bias, nv


def _observation(demos, n_obs=14, j=3, frac=0.35):
    """The first n_obs frames of a held-out variant of demo j, covering ``frac`` of it."""
    s = np.linspace(0, frac, n_obs)
    y = demos[j]
    src = np.linspace(0, 1, T)
    obs = np.stack([np.interp(s, src, y[:, d]) for d in OBSERVED], axis=1)
    return obs + np.array([4.0])  # offset: the partner starts elsewhere


def _check_phase(model, z_obs, zref, t_star):
    """t* is eq 5's open-end DTW on displacement features (phase_refine=0)."""
    fo = z_obs - z_obs[0]
    fr = zref - zref[0]
    last = ref.dtw_accumulated(fo, fr)[-1]
    want = int(np.argmin(last / (np.arange(1, T + 1) + len(z_obs)))) + 1
    assert int(t_star) == want


def _frames_covariance(noise, n_obs, kappa):
    """The frames' noise covariance, rows frame-major: noise_i rho^|k - l| between frames k
    and l of one observed DoF (AR(1), rho = (kappa - 1) / (kappa + 1)), 0 across DoFs."""
    rho = (kappa - 1.0) / (kappa + 1.0)
    k = np.arange(n_obs)
    corr = np.kron(rho ** np.abs(k[:, None] - k[None, :]), np.eye(len(OBSERVED)))
    sd = np.sqrt(noise)
    return sd[:, None] * corr * sd[None, :]


@pytest.mark.parametrize("obs_space", ["position", "forcing"])
@pytest.mark.parametrize("use_env", [False, True])
@pytest.mark.parametrize("kappa", [1.0, 7.5])
def test_eq14_from_raw_demonstrations(
    demos, rollout_matrices, rk4_error, obs_space, use_env, kappa
):
    """kappa = 1 is the paper's eq 10 (independent frames); 7.5 the frames' AR(1) residual,
    its covariance formed densely here where the package whitens its rows."""
    y, env = demos
    kw = {"n_basis": M, **GAINS, "dmp_ridge": 0.0, "phase_refine": 0.0, "noise_var": 0.05}
    kw["frame_correlation"] = kappa
    cls = ep.EnvironmentAdaptiveIP if use_env else ep.InteractionPrimitive
    if use_env:  # the reference's sigma_e^2 is the regression's leave-one-out residual
        kw["env_noise_var"] = "loo"
    # eq 14 and the rollout from the start, literally: the paper's prediction
    model = cls(OBSERVED, obs_space=obs_space, from_present=False, **kw)
    model.fit(torch.tensor(y), torch.tensor(env))
    obs = _observation(y)
    env_star = np.array([210.0])
    pred = model.predict(torch.tensor(obs), env=torch.tensor(env_star) if use_env else None)

    loc, scale, z, theta, mu, sigma, v0 = _prior(y)
    z_obs = (obs - loc[OBSERVED]) / scale[OBSERVED]
    t_star = int(pred.t_star)
    _check_phase(model, z_obs, z.mean(0)[:, OBSERVED], t_star)
    d = len(mu)
    if obs_space == "position":
        h, yv = _position_observation(z_obs, t_star, rollout_matrices, d, v0)
        noise = np.full(len(yv), 0.05)
    else:
        h, yv, fscale = _forcing_observation(z_obs, t_star, theta, d)
        noise = 0.05 * fscale**2
    cov_noise = _frames_covariance(noise, len(z_obs), kappa)
    if use_env:
        he, re, nve = _env_rows(theta, env, env_star)
        h, yv, noise = np.vstack([h, he]), np.concatenate([yv, re]), np.concatenate([noise, nve])
        m = len(yv)
        full = np.zeros((m, m))
        full[: len(cov_noise), : len(cov_noise)] = cov_noise
        full[len(cov_noise) :, len(cov_noise) :] = np.diag(nve)
        cov_noise = full
    post_mean, post_cov = ref.condition(mu, sigma, h, yv, cov_noise)
    want_mean, want_cov = _original_units(post_mean, post_cov, loc, scale)

    got = pred.posterior
    if _MEASURE is not None:
        _MEASURE.append(
            (
                obs_space,
                use_env,
                _rel(got.mean.numpy(), want_mean),
                _rel(got.covariance_matrix.numpy(), want_cov),
            )
        )
    # Rounding: theta by the normal equations (the package) against lstsq (the reference),
    # eps T cond(Phi)^2 relative, then eq 14's own eps (d + m), both through cond(A); in
    # position space the reference integrator's RK4 error (6.4e-10 relative) enters H too.
    # Measured (relative): mean 1.3e-11 and covariance 1.8e-12 in position space, 4.8e-14
    # and 4.3e-14 in forcing space; the bounds are 3e-8 to 5.7e-6 (margins > 5e3). Noise
    # variances 1% off move the posterior by 3.5e-5 to 9.3e-4, above every bound.
    s_ = np.linspace(0, 1, T)
    phi = ref.basis(
        np.exp(-GAINS["alpha_x"] * GAINS["tau"] * s_), M, GAINS["alpha_x"], GAINS["tau"]
    )
    size = T * np.linalg.cond(phi) ** 2 + d + len(yv)
    rel = tol(torch.float64, size=size, cond=h @ sigma @ h.T + cov_noise)
    if obs_space == "position":
        rel += est_tol(rk4_error)
    np.testing.assert_allclose(
        got.mean.numpy(), want_mean, rtol=0, atol=rel * np.abs(want_mean).max()
    )
    np.testing.assert_allclose(
        got.covariance_matrix.numpy(), want_cov, rtol=0, atol=rel * np.abs(want_cov).max()
    )

    # the predicted trajectory: eq 1 rolled out from the posterior mean, observed DoFs from
    # their first frame, the others from the demonstrations' mean start
    p0, p1, r = rollout_matrices
    y0 = z[:, 0].mean(0)
    y0[OBSERVED] = z_obs[0]
    p = M + 1
    traj = np.stack(
        [p0 * y0[n] + p1 * v0[n] + r @ post_mean[n * p : (n + 1) * p] for n in range(3)], 1
    )
    want_traj = traj * scale + loc
    # the band: the rollout's posterior spread plus the observation noise
    var = np.stack(
        [
            np.einsum("ti,ij,tj->t", r, post_cov[n * p : (n + 1) * p, n * p : (n + 1) * p], r)
            for n in range(3)
        ],
        1,
    )
    want_std = np.sqrt(var + 0.05) * scale
    if _MEASURE is not None:
        _MEASURE.append((_rel(pred.mean.numpy(), want_traj), _rel(pred.std.numpy(), want_std)))
    # the rollout's RK4 error on top of the posterior's (measured <= 6.2e-11 (mean) and
    # 8.4e-11 (std) relative: margin > 1e3)
    rel_traj = rel + est_tol(rk4_error)
    np.testing.assert_allclose(
        pred.mean.numpy(), want_traj, rtol=0, atol=rel_traj * np.abs(want_traj).max()
    )
    if obs_space == "position":
        np.testing.assert_allclose(
            pred.std.numpy(), want_std, rtol=0, atol=rel_traj * np.abs(want_std).max()
        )
