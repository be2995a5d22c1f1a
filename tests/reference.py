"""Independent references for the paper's equations, in plain numpy/scipy.

Written from the paper (eqs 1-5, 8, 14-16) and the documented conventions of the package's
docstrings, never from its code: nothing here imports eaip_torch or reads a model's buffers.
Each function is the slow, obvious version (explicit loops, explicit solves), so a reader can
check it against the equation line by line.

Conventions the package documents and these references follow:
* normalised time s = 0 ... 1 over T samples, dt = 1 / (T - 1); derivatives are per unit s;
* canonical system x(s) = exp(-alpha_x tau s);
* M Gaussian bases with centres c_i = x(s_i), s_i equally spaced on [0, 1], and widths
  sigma_i = width_scale * |c_{i+1} - c_i| (the last spacing repeated);
* theta per DoF = [w_1 ... w_M, g], g the final position.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.signal import savgol_filter

# --- DMP (eqs 1-4) -------------------------------------------------------------------------


def centres_and_sigmas(n_basis, alpha_x, tau, width_scale=1.0):
    s = np.linspace(0.0, 1.0, n_basis)
    c = np.exp(-alpha_x * tau * s)
    spacing = np.abs(np.diff(c))
    spacing = np.append(spacing, spacing[-1])
    return c, width_scale * spacing


def basis(x, n_basis, alpha_x, tau, width_scale=1.0):
    """phi(x) of eq 2 for scalar or 1-d x: psi_i(x) x / sum_j psi_j(x), shape (len(x), M)."""
    c, sig = centres_and_sigmas(n_basis, alpha_x, tau, width_scale)
    x = np.atleast_1d(np.asarray(x, dtype=np.float64))
    out = np.zeros((len(x), n_basis))
    for t, xt in enumerate(x):
        logpsi = np.array([-((xt - c[i]) ** 2) / (2 * sig[i] ** 2) for i in range(n_basis)])
        psi = np.exp(logpsi - logpsi.max())  # the common factor cancels in the ratio
        for i in range(n_basis):
            out[t, i] = psi[i] * xt / psi.sum()
    return out


def forcing(s, w, alpha_x, tau, width_scale=1.0):
    """f(x(s)) = phi(x(s))^T w of eq 2 at a scalar normalised time s."""
    x = math.exp(-alpha_x * tau * s)
    return float(basis(x, len(w), alpha_x, tau, width_scale)[0] @ w)


def eq1_rhs(y, v, g, f, alpha_y, beta_y, tau):
    """(dy/ds, dv/ds) of eq 1: y'' = (alpha_y (beta_y (g - y) - y'/tau) + f) tau^2."""
    return v, (alpha_y * (beta_y * (g - y) - v / tau) + f) * tau**2


def _rk4(y, v, ds, g, f_of_s, s, alpha_y, beta_y, tau):
    k1y, k1v = eq1_rhs(y, v, g, f_of_s(s), alpha_y, beta_y, tau)
    k2y, k2v = eq1_rhs(
        y + 0.5 * ds * k1y, v + 0.5 * ds * k1v, g, f_of_s(s + 0.5 * ds), alpha_y, beta_y, tau
    )
    k3y, k3v = eq1_rhs(
        y + 0.5 * ds * k2y, v + 0.5 * ds * k2v, g, f_of_s(s + 0.5 * ds), alpha_y, beta_y, tau
    )
    k4y, k4v = eq1_rhs(y + ds * k3y, v + ds * k3v, g, f_of_s(s + ds), alpha_y, beta_y, tau)
    return (
        y + ds / 6 * (k1y + 2 * k2y + 2 * k3y + k4y),
        v + ds / 6 * (k1v + 2 * k2v + 2 * k3v + k4v),
    )


def integrate_eq1(
    theta,
    y0,
    v0,
    length,
    alpha_y,
    beta_y,
    alpha_x,
    tau,
    *,
    hold,
    s0=0.0,
    steps=None,
    substeps=40,
    width_scale=1.0,
):
    """Positions of eq 1 on s_k = s0 + k dt, dt = 1 / (length - 1), k = 0 ... steps - 1.

    One DoF; theta = [w (M), g]. ``hold="continuous"`` drives eq 1 with f(x(s)) evaluated
    continuously (the ODE itself); ``hold="trapezoid"`` holds the input over each step at the
    mean of its values at the step's two ends (the discretisation the package documents).
    Either way each step is RK4 with ``substeps`` sub-steps."""
    theta = np.asarray(theta, dtype=np.float64)
    w, g = theta[:-1], float(theta[-1])
    dt = 1.0 / (length - 1)
    steps = length if steps is None else steps
    y, v = float(y0), float(v0)
    out = [y]
    ds = dt / substeps
    for k in range(steps - 1):
        sa = s0 + k * dt
        if hold == "continuous":

            def f_of_s(s):
                return forcing(s, w, alpha_x, tau, width_scale)

        elif hold == "trapezoid":
            fa = forcing(sa, w, alpha_x, tau, width_scale)
            fb = forcing(sa + dt, w, alpha_x, tau, width_scale)

            def f_of_s(s, held=0.5 * (fa + fb)):
                return held

        else:
            raise ValueError(hold)
        for j in range(substeps):
            y, v = _rk4(y, v, ds, g, f_of_s, sa + j * ds, alpha_y, beta_y, tau)
        out.append(y)
    return np.array(out)


def savgol_derivatives(y, dt, window, order=3):
    """First and second derivatives (per unit s) along axis 0 by scipy's Savitzky-Golay filter;
    mode="interp" fits the first/last full window at the edges (no padding)."""
    d1 = savgol_filter(y, window, order, deriv=1, delta=dt, axis=0, mode="interp")
    d2 = savgol_filter(y, window, order, deriv=2, delta=dt, axis=0, mode="interp")
    return d1, d2


def fit_dmp(y, n_basis, alpha_y, beta_y, alpha_x, tau, window, order=3, width_scale=1.0):
    """theta (D, M + 1) of (T, D) trajectories: eq 3 targets from Savitzky-Golay derivatives,
    then eq 4 by numpy least squares, g = the final position."""
    y = np.asarray(y, dtype=np.float64)
    t = y.shape[0]
    dt = 1.0 / (t - 1)
    yd, ydd = savgol_derivatives(y, dt, window, order)
    g = y[-1]
    f = ydd / tau**2 - alpha_y * (beta_y * (g - y) - yd / tau)  # eq 3
    s = np.linspace(0.0, 1.0, t)
    phi = basis(np.exp(-alpha_x * tau * s), n_basis, alpha_x, tau, width_scale)
    w = np.linalg.lstsq(phi, f, rcond=None)[0]  # eq 4, (M, D)
    return np.concatenate([w.T, g[:, None]], axis=1)


def default_window(t):
    """The package's documented default window: odd, about 4% of T, at least 5 frames."""
    w = max(5, round(t / 25))
    return w + 1 - w % 2


# --- DTW (Section III-B, Section IV's metric) ----------------------------------------------


def dtw_accumulated(a, b):
    """D (Ta, Tb) of D[i, j] = c[i, j] + min(D[i-1, j], D[i-1, j-1], D[i, j-1]), D[0, 0] = c[0, 0],
    c the squared Euclidean point cost: the plain double loop."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    ta, tb = a.shape[0], b.shape[0]
    d = np.full((ta, tb), np.inf)
    for i in range(ta):
        for j in range(tb):
            c = float(((a[i] - b[j]) ** 2).sum())
            if i == 0 and j == 0:
                d[i, j] = c
                continue
            best = np.inf
            if i > 0:
                best = min(best, d[i - 1, j])
            if j > 0:
                best = min(best, d[i, j - 1])
            if i > 0 and j > 0:
                best = min(best, d[i - 1, j - 1])
            d[i, j] = c + best
    return d


def dtw_distance(a, b):
    """sqrt of the optimal path's summed squared point costs, both ends tied."""
    return math.sqrt(dtw_accumulated(a, b)[-1, -1])


# --- Gaussian conditioning (eq 14) ---------------------------------------------------------


def condition(mu, sigma, h, y, r):
    """Eq 14 as printed: A = R + H Sigma H^T, mean mu + Sigma H^T A^-1 (y - H mu),
    covariance Sigma - Sigma H^T A^-1 H Sigma, with numpy.linalg.solve."""
    a = r + h @ sigma @ h.T
    gain_t = np.linalg.solve(a, h @ sigma)  # A^-1 H Sigma
    return mu + gain_t.T @ (y - h @ mu), sigma - sigma @ h.T @ gain_t


def gaussian_logpdf(y, mean, cov):
    """log N(y; mean, cov) by numpy slogdet and solve."""
    d = y - mean
    sign, logdet = np.linalg.slogdet(cov)
    assert sign > 0
    return -0.5 * (d @ np.linalg.solve(cov, d) + logdet + len(y) * math.log(2 * math.pi))


# --- the environment regression (eq 16) ----------------------------------------------------


def zscore_columns(theta):
    mean = theta.mean(0)
    sd = theta.std(0)
    sd = np.where(sd > 1e-12 * (1 + np.abs(mean)), sd, 1.0)
    return (theta - mean) / sd, mean, sd


def ridge_fit(z, e, lam):
    """argmin |e - b - z beta|^2 + lam |beta|^2 with the intercept b unpenalised, by an explicit
    normal-equation solve of the centred problem: (beta (d, k), b (k,))."""
    zm, em = z.mean(0), e.mean(0)
    zc, ec = z - zm, e - em
    beta = np.linalg.solve(zc.T @ zc + lam * np.eye(z.shape[1]), zc.T @ ec)
    return beta, em - zm @ beta
