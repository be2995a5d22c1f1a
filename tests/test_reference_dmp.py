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
    # measured 2.2e-16 (softmax against exp/sum rounding); eq 2 values are <= 1
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)
    # Phi~ of eq 12 appends alpha_y beta_y
    tilde = dmp.basis_tilde(torch.tensor(x, dtype=torch.float64)).numpy()
    np.testing.assert_allclose(tilde[:, -1], gains["alpha_y"] * gains["beta_y"], rtol=1e-15)
    np.testing.assert_allclose(tilde[:, :-1], want, rtol=0, atol=1e-15)


@pytest.mark.parametrize("gains", GAINS)
def test_canonical_system_and_its_inverse(gains):
    dmp = _dmp(5, gains)
    s = torch.linspace(0, 1, 11, dtype=torch.float64)
    x = dmp.canonical(s)
    np.testing.assert_allclose(
        x.numpy(), np.exp(-gains["alpha_x"] * gains["tau"] * s.numpy()), rtol=1e-15
    )
    # measured 1.1e-16
    np.testing.assert_allclose(dmp.time_of_phase(x).numpy(), s.numpy(), rtol=0, atol=1e-14)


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
    # measured 1.7e-11 and 3.4e-12 relative (RK4's own error at 40 sub-steps); a left hold
    # of the input or tau in place of tau^2 in the spring gives > 1e-3
    assert np.abs(got - want).max() / scale < 1e-10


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
    want = ref.integrate_eq1(th[0], 0.2, -1.0, t, hold="trapezoid", s0=s0, steps=t - k, **gains)
    assert got.shape == want.shape
    # measured 2.5e-11 and 4.6e-12 relative
    assert np.abs(got - want).max() / np.abs(want).max() < 1e-10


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
    # measured 1.1e-16 relative: linearity holds to rounding
    assert ((lhs - rhs).abs().max() / rhs.abs().max()) < 1e-14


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
        # measured at most 2.4e-14 (first) and 1.0e-12 (second) relative to the largest
        np.testing.assert_allclose(d1.numpy(), r1, rtol=0, atol=2e-13 * np.abs(r1).max())
        np.testing.assert_allclose(d2.numpy(), r2, rtol=0, atol=1e-11 * np.abs(r2).max())


def test_finite_differences_match_numpy_gradient():
    t = 50
    s = np.linspace(0, 1, t)
    y = np.stack([np.sin(4 * s), s**2], axis=1)
    dt = 1 / (t - 1)
    v, a = derivatives(torch.tensor(y), dt, "finite_difference")
    rv = np.gradient(y, dt, axis=0, edge_order=2)
    ra = np.gradient(rv, dt, axis=0, edge_order=2)
    # measured 0 and 2e-15 relative
    np.testing.assert_allclose(v.numpy(), rv, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(a.numpy(), ra, rtol=1e-12, atol=1e-11)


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
    # measured 9.5e-13 and 5.3e-13 relative (normal equations by Cholesky against lstsq)
    np.testing.assert_allclose(got / scale, want / scale, rtol=0, atol=1e-11)
    np.testing.assert_array_equal(got[:, -1], y[-1])
