"""The DMP (eqs 1-4) against the independent numpy/scipy references of tests/reference.py.

Gains are deliberately far from the defaults (tau != 1, beta_y != alpha_y / 4, alpha_x !=
ln 100): with tau = 1 a tau^2 -> tau slip is invisible, and with the default gains a wrong
gain in one place can cancel another.
"""

import math

import numpy as np
import pytest
import reference as ref
import torch
from conftest import est_tol, tol

import eaip_torch as ep
from eaip_torch.dmp import derivatives

GAINS = [
    {"alpha_y": 18.0, "beta_y": 3.1, "alpha_x": 2.3, "tau": 1.7},
    {"alpha_y": 30.0, "beta_y": 9.0, "alpha_x": 4.0, "tau": 0.6},
]


def _dmp(n_basis, gains, **kw):
    return ep.DMP(n_basis=n_basis, **gains, **kw)


def _theta(n_basis, seed, n_dofs=1):
    g = np.random.default_rng(seed)
    th = g.normal(0.0, 40.0, size=(n_dofs, n_basis + 1))
    th[:, -1] = g.normal(0.0, 2.0, size=n_dofs)
    return th


@pytest.mark.parametrize("gains", GAINS)
@pytest.mark.parametrize("width_scale", [1.0, 1.7])
def test_basis_is_eq2(gains, width_scale):
    m = 9
    dmp = _dmp(m, gains, width_scale=width_scale)
    x = np.concatenate([np.linspace(1e-3, 1.0, 57), [1.0, 0.5, 0.02]])
    want = ref.basis(x, m, gains["alpha_x"], gains["tau"], width_scale)
    got = dmp.basis(torch.tensor(x, dtype=torch.float64)).numpy()
    # softmax against exp / sum: a sum of M terms, eq 2's values <= 1 (measured 3.5e-16:
    # margin 570)
    t = tol(torch.float64, size=m)
    np.testing.assert_allclose(got, want, rtol=0, atol=t)
    # Phi~ of eq 12 appends alpha_y beta_y (one product)
    tilde = dmp.basis_tilde(torch.tensor(x, dtype=torch.float64)).numpy()
    ab = gains["alpha_y"] * gains["beta_y"]
    np.testing.assert_allclose(tilde[:, -1], ab, rtol=tol(torch.float64), atol=0)
    np.testing.assert_allclose(tilde[:, :-1], want, rtol=0, atol=t)


@pytest.mark.parametrize("gains", GAINS)
def test_canonical_system_and_its_inverse(gains):
    dmp = _dmp(5, gains)
    s = torch.linspace(0, 1, 11, dtype=torch.float64)
    x = dmp.canonical(s)
    # exp of an argument up to alpha_x tau rounds to eps (1 + |argument|) relative, and the
    # log back to s to that over alpha_x tau (measured 1.8e-16 and 1.1e-16: margin > 280)
    at = gains["alpha_x"] * gains["tau"]
    want = np.exp(-at * s.numpy())
    np.testing.assert_allclose(x.numpy(), want, rtol=tol(torch.float64, size=1 + at), atol=0)
    atol = tol(torch.float64, size=(1 + at) / at)
    np.testing.assert_allclose(dmp.time_of_phase(x).numpy(), s.numpy(), rtol=0, atol=atol)


@pytest.mark.parametrize("gains", GAINS)
def test_rollout_is_the_documented_trapezoid_hold_of_eq1(gains):
    """Against RK4 (40 sub-steps per step) of eq 1 with the input held at the step's
    trapezoid mean: the same discretisation, integrated independently."""
    m, t = 8, 61
    dmp = _dmp(m, gains)
    th = _theta(m, seed=1, n_dofs=2)
    y0 = np.array([0.7, -1.3])
    v0 = np.array([2.0, -0.5])
    got = dmp.rollout(torch.tensor(th), torch.tensor(y0), torch.tensor(v0), length=t).numpy()
    want = np.stack(
        [ref.integrate_eq1(th[d], y0[d], v0[d], t, hold="trapezoid", **gains) for d in range(2)],
        axis=1,
    )
    scale = np.abs(want).max()
    # RK4's own error at 40 sub-steps, by Richardson from 80 (measured 1.7e-11 and 3.4e-12
    # relative, the estimate within 1e-3 of it), plus the rollout's rounding over T steps;
    # a left hold of the input or tau in place of tau^2 in the spring gives > 1e-3
    fine = np.stack(
        [
            ref.integrate_eq1(th[d], y0[d], v0[d], t, hold="trapezoid", substeps=80, **gains)
            for d in range(2)
        ],
        axis=1,
    )
    rk4 = np.abs(want - fine).max() * 16 / 15 / scale
    assert np.abs(got - want).max() / scale <= est_tol(rk4) + tol(torch.float64, size=t)


@pytest.mark.parametrize("gains", GAINS)
def test_rollout_converges_to_eq1_at_second_order(gains):
    """Against eq 1 itself (the input evaluated continuously): halving the step must divide the
    error by ~4. A left (zero-order) hold of the input is first order and halves it."""
    m = 8
    dmp = _dmp(m, gains)
    th = _theta(m, seed=2)
    errs = []
    for t in (41, 81):
        got = dmp.rollout(
            torch.tensor(th),
            torch.tensor([0.4], dtype=torch.float64),
            torch.tensor([1.5], dtype=torch.float64),
            length=t,
        )
        want = ref.integrate_eq1(th[0], 0.4, 1.5, t, hold="continuous", substeps=20, **gains)
        errs.append(np.abs(got.numpy()[:, 0] - want).max() / np.abs(want).max())
    ratio = errs[0] / errs[1]
    # measured ratios 3.96 and 3.94 (second order); a left hold is first order (~2)
    assert 3.6 < ratio < 4.4, (errs, ratio)
    # measured 7.2e-4 and 2.2e-4 at T = 41
    assert errs[0] < 5e-3, errs


@pytest.mark.parametrize("gains", GAINS)
def test_rollout_from_a_phase_is_eq1_from_that_time(gains):
    m, t, k = 8, 51, 20
    dmp = _dmp(m, gains)
    th = _theta(m, seed=3)
    s0 = k / (t - 1)
    x0 = math.exp(-gains["alpha_x"] * gains["tau"] * s0)
    got = dmp.rollout(
        torch.tensor(th),
        torch.tensor([0.2], dtype=torch.float64),
        torch.tensor([-1.0], dtype=torch.float64),
        length=t,
        start_phase=x0,
    ).numpy()[:, 0]
    kw = dict(hold="trapezoid", s0=s0, steps=t - k, **gains)
    want = ref.integrate_eq1(th[0], 0.2, -1.0, t, **kw)
    assert got.shape == want.shape
    # as above: RK4's error by Richardson (measured 2.5e-11 and 4.6e-12 relative)
    scale = np.abs(want).max()
    rk4 = np.abs(want - ref.integrate_eq1(th[0], 0.2, -1.0, t, substeps=80, **kw)).max()
    rel = est_tol(rk4 * 16 / 15 / scale) + tol(torch.float64, size=t)
    assert np.abs(got - want).max() / scale <= rel


def test_rollout_is_linear_in_start_state_and_theta():
    gains = GAINS[0]
    m, t = 6, 40
    dmp = _dmp(m, gains)
    th1, th2 = torch.tensor(_theta(m, 4)), torch.tensor(_theta(m, 5))
    y1, y2 = torch.tensor([0.3], dtype=torch.float64), torch.tensor([-2.0], dtype=torch.float64)
    v1, v2 = torch.tensor([1.0], dtype=torch.float64), torch.tensor([4.0], dtype=torch.float64)
    a, b = 0.7, -1.9
    lhs = dmp.rollout(a * th1 + b * th2, a * y1 + b * y2, a * v1 + b * v2, length=t)
    rhs = a * dmp.rollout(th1, y1, v1, length=t) + b * dmp.rollout(th2, y2, v2, length=t)
    # linearity holds to rounding: the recursion's T steps, relative to the terms combined
    # (measured 1.1e-16 relative: margin > 1e3)
    terms = (
        abs(a) * dmp.rollout(th1, y1, v1, length=t).abs()
        + abs(b) * dmp.rollout(th2, y2, v2, length=t).abs()
    )
    assert (lhs - rhs).abs().max() <= tol(torch.float64, size=t) * terms.max()


@pytest.mark.parametrize("gains", GAINS)
@pytest.mark.parametrize("t", [60, 151])
def test_savgol_derivatives_match_scipy(gains, t):
    s = np.linspace(0, 1, t)
    y = np.stack([np.sin(5 * s) + s**3, np.exp(-3 * s) * 40], axis=1)
    y += np.random.default_rng(0).normal(0, 1e-2, y.shape)
    dt = 1 / (t - 1)
    for window in (None, 7, 11):
        w = ref.default_window(t) if window is None else window
        d1, d2 = derivatives(torch.tensor(y), dt, "savgol", window=window)
        r1, r2 = ref.savgol_derivatives(y, dt, w)
        # window sums of w terms of y, over dt and dt^2: eps w |y| / dt^k (measured <= 0.4
        # of it: margin 250)
        t1 = tol(torch.float64, size=w) * np.abs(y).max() / dt
        np.testing.assert_allclose(d1.numpy(), r1, rtol=0, atol=t1)
        np.testing.assert_allclose(d2.numpy(), r2, rtol=0, atol=t1 / dt)


def test_finite_differences_match_numpy_gradient():
    t = 50
    s = np.linspace(0, 1, t)
    y = np.stack([np.sin(4 * s), s**2], axis=1)
    dt = 1 / (t - 1)
    v, a = derivatives(torch.tensor(y), dt, "finite_difference")
    rv = np.gradient(y, dt, axis=0, edge_order=2)
    ra = np.gradient(rv, dt, axis=0, edge_order=2)
    # differences of 3 terms of y over dt, twice: eps 3 |y| / dt^k (measured 2.2e-15, 2.2e-13
    # absolute: margin > 700)
    t1 = tol(torch.float64, size=3) * np.abs(y).max() / dt
    np.testing.assert_allclose(v.numpy(), rv, rtol=0, atol=t1)
    np.testing.assert_allclose(a.numpy(), ra, rtol=0, atol=t1 / dt)


@pytest.mark.parametrize("gains", GAINS)
def test_fit_is_eq3_and_eq4_by_least_squares(gains):
    m, t = 10, 120
    s = np.linspace(0, 1, t)
    y = np.stack(
        [300 * (10 * s**3 - 15 * s**4 + 6 * s**5), 80 * np.exp(-(((s - 0.5) / 0.15) ** 2))],
        axis=1,
    )
    dmp = _dmp(m, gains, ridge=0.0)
    got = dmp.fit(torch.tensor(y)).numpy()
    want = ref.fit_dmp(
        y,
        m,
        gains["alpha_y"],
        gains["beta_y"],
        gains["alpha_x"],
        gains["tau"],
        ref.default_window(t),
    )
    scale = np.abs(want).max(axis=1, keepdims=True)
    # normal equations by Cholesky against lstsq: eps T cond(Phi)^2 (cond(Phi) = 186 and 60;
    # measured 1.5e-12 and 8.8e-13 relative: margin > 1e4)
    s = np.linspace(0.0, 1.0, t)
    phi = ref.basis(np.exp(-gains["alpha_x"] * gains["tau"] * s), m, gains["alpha_x"], gains["tau"])
    atol = tol(torch.float64, size=t, cond=np.linalg.cond(phi) ** 2)
    np.testing.assert_allclose(got / scale, want / scale, rtol=0, atol=atol)
    np.testing.assert_array_equal(got[:, -1], y[-1])
