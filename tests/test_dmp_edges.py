"""The DMP module's edges: boundaries of every argument, dtypes, defaults and the documented
rules (resampling, the default Savitzky-Golay window), each against numpy/scipy. Written to
kill the mutants that survived the reference tests (see `make mutation`)."""

import math

import numpy as np
import pytest
import reference as ref
import torch
from conftest import est_tol, tol
from scipy.signal import savgol_coeffs

import eaip_torch as ep
from eaip_torch.dmp import default_savgol_window, derivatives

F64, F32 = torch.float64, torch.float32


def _savgol_size(window, order, deriv, dt, n):
    """What a Savitzky-Golay derivative's rounding is relative to, per unit of max |y|: its
    stencil's |c|_1 (the largest of the centre's and the edges' off-centre stencils) times
    the terms that round: the window's sum, the coefficients' least squares (cond of the
    local Vandermonde matrix) and an FFT's log2 n stages."""
    h = (window - 1) // 2
    c1 = max(
        np.abs(savgol_coeffs(window, order, deriv=deriv, delta=dt, pos=p, use="dot")).sum()
        for p in range(h + 1)
    )
    cond_v = np.linalg.cond(np.vander(np.arange(-h, h + 1), order + 1))
    return c1 * (window + cond_v + math.log2(n))


def _interp(y, length):
    t_in = y.shape[-2]
    pos = np.linspace(0, t_in - 1, length)
    return np.stack([np.interp(pos, np.arange(t_in), y[:, d]) for d in range(y.shape[1])], 1)


@pytest.mark.parametrize(("t_in", "length"), [(2, 2), (2, 7), (9, 4), (50, 137), (101, 37)])
def test_resample_is_linear_interpolation(t_in, length):
    y = np.random.default_rng(t_in).normal(size=(t_in, 3)).cumsum(0)
    got = ep.resample(torch.tensor(y), length)
    assert got.dtype == F64 and got.shape == (length, 3)
    sc = np.abs(y).max()
    # a lerp y0 + w (y1 - y0) at a position k (t_in - 1) / (length - 1), whose rounding (eps
    # t_in) moves it along slopes up to 2 max |y|: eps (3 + 2 t_in) of the largest value
    # (measured <= 2.1e-15 of it: margin > 1e3)
    atol = tol(F64, size=3 + 2 * t_in) * sc
    np.testing.assert_allclose(got.numpy(), _interp(y, length), rtol=0, atol=atol)
    # float32 keeps its dtype, with positions computed in float64: a float32 lerp (measured
    # 2.4e-7 of the largest value: margin > 1e3)
    g32 = ep.resample(torch.tensor(y, dtype=F32), length)
    assert g32.dtype == F32
    atol32 = tol(F32, size=3) * sc
    np.testing.assert_allclose(g32.double().numpy(), _interp(y, length), rtol=0, atol=atol32)
    # batched over leading dimensions
    both = ep.resample(torch.tensor(np.stack([y, 2 * y])), length)
    np.testing.assert_allclose(both[1].numpy(), 2 * _interp(y, length), rtol=0, atol=2 * atol)


def test_resample_of_integers_is_float64():
    y = torch.arange(10).reshape(5, 2)
    got = ep.resample(y, 9)
    assert got.dtype == F64
    atol = tol(F64, size=3 + 2 * 5) * 9  # as above, on values up to 9
    np.testing.assert_allclose(got.numpy(), _interp(y.numpy().astype(float), 9), rtol=0, atol=atol)


@pytest.mark.parametrize(
    ("y", "length", "match"),
    [
        (torch.zeros(1, 2), 5, "at least 2 frames"),
        (torch.zeros(5, 2), 1, "length"),
        (torch.zeros(5), 3, "shape"),
    ],
)
def test_resample_rejects(y, length, match):
    with pytest.raises(ValueError, match=match):
        ep.resample(y, length)


def test_default_window_is_odd_4pc_at_least_5_at_most_the_sequence():
    for n in range(3, 400):
        w = max(5, round(n / 25))
        w += 1 - w % 2
        w = min(w, n if n % 2 else n - 1)  # the largest odd window that fits
        assert default_savgol_window(n) == w, n
        assert default_savgol_window(n) % 2 == 1 and default_savgol_window(n) <= n


@pytest.mark.parametrize(("n", "window"), [(3, None), (4, None), (6, 9), (12, 3), (30, 5)])
def test_savgol_window_and_order_are_clamped_as_scipys(n, window):
    """A window longer than the data shrinks to the largest odd one that fits, and the
    polynomial order to window - 1."""
    s = np.linspace(0, 1, n)
    y = np.stack([np.sin(3 * s), s**3], 1)
    dt = 1 / (n - 1)
    w = default_savgol_window(n) if window is None else min(window, n if n % 2 else n - 1)
    d1, d2 = derivatives(torch.tensor(y), dt, "savgol", window=window)
    order = min(3, w - 1)
    r1, r2 = ref.savgol_derivatives(y, dt, w, order)
    # eps x the stencils' size (see _savgol_size) of max |y| (measured <= 1e-12 of the
    # largest value)
    ym = np.abs(y).max()
    atol1 = tol(F64, size=_savgol_size(w, order, 1, dt, n)) * ym
    np.testing.assert_allclose(d1.numpy(), r1, rtol=0, atol=atol1)
    atol2 = tol(F64, size=_savgol_size(w, order, 2, dt, n)) * ym
    np.testing.assert_allclose(d2.numpy(), r2, rtol=0, atol=atol2)
    # float32 data stay float32
    f1, f2 = derivatives(torch.tensor(y, dtype=F32), dt, "savgol", window=window)
    assert f1.dtype == F32 and f2.dtype == F32


def test_derivatives_reject():
    with pytest.raises(ValueError, match="at least 3 frames"):
        derivatives(torch.zeros(2, 1), 0.1)
    with pytest.raises(ValueError, match="odd"):
        derivatives(torch.zeros(20, 1), 0.1, window=6)
    with pytest.raises(ValueError, match="derivative method"):
        derivatives(torch.zeros(20, 1), 0.1, method="spline")


def test_constructor_defaults_and_boundaries():
    d = ep.DMP()
    assert (d.n_basis, d.alpha_y, d.beta_y, d.tau, d.width_scale) == (20, 25.0, 6.25, 1.0, 1.0)
    assert d.alpha_x == pytest.approx(math.log(100.0), rel=tol(F64))  # one log
    assert ep.DMP(alpha_y=20.0).beta_y == 5.0  # critically damped: alpha_y / 4
    assert ep.DMP(alpha_y=20.0, beta_y=3.0).beta_y == 3.0
    assert ep.DMP(n_basis=2).n_basis == 2
    assert ep.DMP(savgol_window=3).savgol_window == 3
    assert ep.DMP(ridge=0.0).ridge == 0.0


@pytest.mark.parametrize(
    "kwargs",
    [
        {"tau": 0.0},
        {"alpha_y": -1.0},
        {"alpha_x": -1.0},
        {"beta_y": 0.0},
        {"width_scale": 0.0},
        {"ridge": -1e-3},
        {"savgol_window": 2},
        {"n_basis": 1},
    ],
)
def test_constructor_errors_name_the_argument(kwargs):
    (name,) = kwargs
    with pytest.raises((ValueError, TypeError), match=rf"\b{name}\b"):
        ep.DMP(**kwargs)


def test_fit_uses_the_configured_window():
    t = 80
    s = np.linspace(0, 1, t)
    y = np.stack([np.sin(4 * s) * 50, s**2 * 20], 1)
    g = {"alpha_y": 25.0, "beta_y": 6.25, "alpha_x": math.log(100.0), "tau": 1.0}
    got = ep.DMP(n_basis=8, ridge=0.0, savgol_window=13).fit(torch.tensor(y)).numpy()
    want = ref.fit_dmp(y, 8, window=13, **g)
    # normal equations by Cholesky against lstsq: eps T cond(Phi)^2 (measured 3e-13
    # relative)
    phi = ref.basis(np.exp(-g["alpha_x"] * s), 8, g["alpha_x"], 1.0)
    atol = tol(F64, size=t, cond=np.linalg.cond(phi) ** 2) * np.abs(want).max()
    np.testing.assert_allclose(got, want, rtol=0, atol=atol)


def test_fit_ridge_is_relative_to_the_mean_diagonal():
    """w = (Phi^T Phi + ridge mean(diag Phi^T Phi) I)^-1 Phi^T f, by numpy."""
    t, m, ridge = 60, 6, 0.05
    s = np.linspace(0, 1, t)
    y = np.stack([np.sin(4 * s) * 50], 1)
    got = ep.DMP(n_basis=m, ridge=ridge).fit(torch.tensor(y)).numpy()[0]
    g = {"alpha_y": 25.0, "beta_y": 6.25, "alpha_x": math.log(100.0), "tau": 1.0}
    yd, ydd = ref.savgol_derivatives(y, 1 / (t - 1), ref.default_window(t))
    f = ydd - g["alpha_y"] * (g["beta_y"] * (y[-1] - y) - yd)
    phi = ref.basis(np.exp(-g["alpha_x"] * s), m, g["alpha_x"], 1.0)
    gram = phi.T @ phi
    w = np.linalg.solve(gram + ridge * np.diag(gram).mean() * np.eye(m), phi.T @ f)[:, 0]
    # the same ridge system solved two ways: eps T cond (measured 2.8e-14 relative)
    a = gram + ridge * np.diag(gram).mean() * np.eye(m)
    np.testing.assert_allclose(got[:-1], w, rtol=0, atol=tol(F64, size=t, cond=a) * np.abs(w).max())
    # three frames are enough
    assert ep.DMP(n_basis=2).fit(torch.tensor(y[:3])).shape == (1, 3)
    with pytest.raises(ValueError, match="at least 3 frames"):
        ep.DMP().fit(torch.zeros(2, 1))


def test_basis_keeps_the_dtype_and_batches():
    d = ep.DMP(n_basis=5)
    x32 = torch.linspace(0.05, 1, 7, dtype=F32)
    assert d.basis(x32).dtype == F32
    x = torch.rand(3, 4, dtype=F64, generator=torch.Generator().manual_seed(0))
    tilde = d.basis_tilde(x)
    assert tilde.shape == (3, 4, 6)
    flat = d.basis_tilde(x.reshape(-1)).reshape(3, 4, 6)
    torch.testing.assert_close(tilde, flat, rtol=0, atol=0)


def test_rollout_operator_defaults_and_dtype():
    d = ep.DMP(n_basis=5)
    p0, p1, r = d.rollout_operator(12)
    q0, q1, q = d.rollout_operator(12, 0.0, 1 / 11)
    assert torch.equal(p0, q0) and torch.equal(p1, q1) and torch.equal(r, q)
    one = d.rollout_operator(1)
    assert one[0].shape == (1,) and float(one[0][0]) == 1.0 and float(one[1][0]) == 0.0
    a0, a1, ar = d.rollout_operator(12, dtype=F32)
    assert a0.dtype == a1.dtype == ar.dtype == F32
    with pytest.raises(ValueError, match="dt must be given"):
        d.rollout_operator(5, start_time=0.2)
    # many grids: the kept operators stay correct
    for k in range(3, 40):
        d.rollout_operator(k)
    torch.testing.assert_close(d.rollout_operator(12)[2], r, rtol=0, atol=0)


def test_rollout_batches_dtypes_and_phase_boundaries():
    d = ep.DMP(n_basis=4)
    g = torch.Generator().manual_seed(3)
    theta = torch.randn(2, 3, 5, dtype=F64, generator=g) * 20  # (B, D, M + 1)
    y0 = torch.randn(2, 3, dtype=F64, generator=g)
    out = d.rollout(theta, y0, length=30)
    assert out.shape == (2, 30, 3)
    # the same recursion over T = 30 steps, batched or not (measured 7.1e-15 absolute on
    # values ~33: margin > 1e3)
    atol = tol(F64, size=30) * float(out.abs().max())
    torch.testing.assert_close(out[1], d.rollout(theta[1], y0[1], length=30), rtol=0, atol=atol)
    assert d.rollout(theta, y0, length=2).shape == (2, 2, 3)
    # resuming at phase 1 is the whole movement; at the last phase it is one frame
    full = d.rollout(theta[0], y0[0], length=30, start_phase=1.0)
    torch.testing.assert_close(full, d.rollout(theta[0], y0[0], length=30), rtol=0, atol=atol)
    end = float(d.canonical(torch.tensor(1.0, dtype=F64)))
    assert d.rollout(theta[0], y0[0], length=30, start_phase=end).shape == (1, 3)
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match="start_phase"):
            d.rollout(theta[0], y0[0], length=30, start_phase=bad)
    with pytest.raises(ValueError, match="length"):
        d.rollout(theta[0], y0[0])
    with pytest.raises(ValueError, match="y0 must have shape"):
        d.rollout(theta[0], torch.zeros(2, dtype=F64), length=10)


# --- long recordings: past 2048 frames the operators are applied in O(T) memory -----------
# (the subset's other tests stay below 2048 frames, so nothing else reaches these routes)
LONG = 2049  # the first length past the dense operators' 2048 frames


# (window, order): the unscaled local polynomials of order 4-5 over 31-41 frames lose digits
# (cond of their Vandermonde matrix up to 2e6), in scipy's filter or ours
LONG_CASES = [(5, 2), (7, 3), (31, 4), (None, 3), (41, 5)]  # None: the default, 85 frames


@pytest.mark.parametrize("t", [LONG + 40, LONG + 41])  # odd and even: FFT sizes of each parity
@pytest.mark.parametrize(("window", "order"), LONG_CASES)
def test_long_savgol_derivatives_match_scipy(t, window, order):
    """The FFT-convolution route (interior) and its off-centre edge stencils against scipy's
    savgol_filter(mode="interp"), batched, with dt = 1 / (T - 1)."""
    s = np.linspace(0, 1, t)
    rng = np.random.default_rng(7)
    y = np.stack([np.sin(9 * s) + s**3, np.exp(-3 * s) * 40, s**5 * 3], 1)
    y = y + rng.normal(0, 1e-3, y.shape)
    batch = np.stack([y, -2 * y[:, ::-1]])  # (2, T, 3)
    dt = 1 / (t - 1)
    w = ref.default_window(t) if window is None else window
    d1, d2 = derivatives(torch.tensor(batch), dt, "savgol", window=window, order=order)
    assert d1.shape == d2.shape == batch.shape and d1.dtype == d2.dtype == F64
    # eps x the stencils' size (_savgol_size) of max |y| (measured <= 0.11 of that: margin
    # >= 900; up to 0.4% of the largest value for the second derivative of order 5 over 41)
    sizes = [_savgol_size(w, order, k, dt, t) for k in (1, 2)]
    for b in range(2):
        r1, r2 = ref.savgol_derivatives(batch[b], dt, w, order)
        ym = np.abs(batch[b]).max()
        np.testing.assert_allclose(d1[b].numpy(), r1, rtol=0, atol=tol(F64, size=sizes[0]) * ym)
        np.testing.assert_allclose(d2[b].numpy(), r2, rtol=0, atol=tol(F64, size=sizes[1]) * ym)
    # float32 data stay float32 on this route too: against float64 on the same (rounded)
    # data, the float32 FFT's rounding, eps32 log2(T) ||c||_2 max |y| (measured <= 0.32 of
    # it: margin > 300). Over dt^2 that is ~1e-2 of the second derivative's size, so a
    # margin of 100 leaves its check coarse (a wrong scale or stencil still fails it).
    y32 = torch.tensor(batch, dtype=F32)
    f1, f2 = derivatives(y32, dt, "savgol", window=window, order=order)
    g1, g2 = derivatives(y32.double(), dt, "savgol", window=window, order=order)
    assert f1.dtype == f2.dtype == F32
    ym = float(y32.abs().max())
    for k, (f, g) in enumerate(((f1, g1), (f2, g2)), 1):
        c2 = max(
            np.linalg.norm(savgol_coeffs(w, order, deriv=k, delta=dt, pos=p, use="dot"))
            for p in range((w - 1) // 2 + 1)
        )
        atol = tol(F32, size=math.log2(t)) * c2 * ym
        torch.testing.assert_close(f.double(), g, rtol=0, atol=atol)


@pytest.mark.parametrize("t", [LONG - 1, LONG])
def test_savgol_derivatives_match_scipy_on_both_sides_of_2048_frames(t):
    """2048 frames take the dense (n, n) matrices and 2049 the O(T)-memory route (the
    module's documented boundary): both are scipy's savgol_filter(mode="interp")."""
    s = np.linspace(0, 1, t)
    y = np.stack([np.sin(9 * s) + s**3, np.exp(-3 * s) * 40], 1)
    dt, w, order = 1 / (t - 1), 7, 3
    d1, d2 = derivatives(torch.tensor(y), dt, "savgol", window=w, order=order)
    r1, r2 = ref.savgol_derivatives(y, dt, w, order)
    # as the long recordings above: eps x the stencils' size of max |y| (measured <= 2.6e-4 of it)
    ym = np.abs(y).max()
    for got, want, k in ((d1, r1, 1), (d2, r2, 2)):
        atol = tol(F64, size=_savgol_size(w, order, k, dt, t)) * ym
        np.testing.assert_allclose(got.numpy(), want, rtol=0, atol=atol)


GAINS = {"alpha_y": 18.0, "beta_y": 3.1, "alpha_x": 2.3, "tau": 1.7}


def test_long_rollout_is_the_trapezoid_hold_of_eq1():
    """Past 2048 steps the operator is built by its recursion: against the RK4
    reference of the trapezoid hold, two DoFs, float64 and float32."""
    m, t = 6, LONG + 10
    dmp = ep.DMP(n_basis=m, **GAINS)
    rng = np.random.default_rng(11)
    th = rng.normal(0.0, 40.0, size=(2, m + 1))
    y0, v0 = np.array([0.5, -1.0]), np.array([1.5, -0.3])
    got = dmp.rollout(torch.tensor(th), torch.tensor(y0), torch.tensor(v0), length=t)
    want = np.stack(
        [
            ref.integrate_eq1(th[d], y0[d], v0[d], t, hold="trapezoid", substeps=2, **GAINS)
            for d in range(2)
        ],
        1,
    )
    scale = np.abs(want).max()
    # RK4's own error at two sub-steps of 1/2058, by Richardson from four (measured 1e-12
    # relative), plus the recursion's rounding over T steps
    fine = np.stack(
        [
            ref.integrate_eq1(th[d], y0[d], v0[d], t, hold="trapezoid", substeps=4, **GAINS)
            for d in range(2)
        ],
        1,
    )
    rk4 = np.abs(want - fine).max() * 16 / 15 / scale
    assert np.abs(got.numpy() - want).max() / scale <= est_tol(rk4) + tol(F64, size=t)
    p0, p1, r = dmp.rollout_operator(t, dtype=F32)
    assert p0.dtype == p1.dtype == r.dtype == F32 and r.shape == (t, m + 1)
    assert float(r[0].abs().max()) == 0.0


def test_two_sample_rollout_spans_the_whole_movement():
    """rollout_operator(2) steps dt = 1 (s = 0 and 1), as eq 1 over the whole movement."""
    dmp = ep.DMP(n_basis=4, **GAINS)
    th = np.array([30.0, -20.0, 10.0, 5.0, 1.5])
    p0, p1, r = dmp.rollout_operator(2)
    got = p0 * 0.4 + p1 * 2.0 + r @ torch.tensor(th)
    want = ref.integrate_eq1(th, 0.4, 2.0, 2, hold="trapezoid", substeps=400, **GAINS)
    # RK4 at 400 sub-steps, its error by Richardson from 800 (measured 5.5e-12 relative), and
    # the operator's rounding
    fine = ref.integrate_eq1(th, 0.4, 2.0, 2, hold="trapezoid", substeps=800, **GAINS)
    rk4 = np.abs(want - fine).max() * 16 / 15
    atol = est_tol(rk4) + tol(F64, size=th.size) * np.abs(want).max()
    np.testing.assert_allclose(got.numpy(), want, rtol=0, atol=atol)


@pytest.mark.parametrize("x", [0.3, 0.77, 0.5])
def test_start_phase_is_converted_to_time_in_float64(x):
    """A resumed rollout runs on s_k = s* + k dt with s* = -ln(x*) / (alpha_x tau) in float64:
    a float32 s* moves it by 1e-10 relative."""
    dmp = ep.DMP(n_basis=8, **GAINS)
    th = torch.tensor(np.random.default_rng(3).normal(0, 40, size=(1, 9)))
    t, dt = 51, 1 / 50
    s0 = -math.log(x) / (GAINS["alpha_x"] * GAINS["tau"])
    k = round((1 - s0) / dt) + 1
    p0, p1, r = dmp.rollout_operator(k, s0, dt)
    want = r @ th[0] + p0 * 0.2 - p1 * 1.0
    got = dmp.rollout(
        th, torch.tensor([0.2], dtype=F64), torch.tensor([-1.0], dtype=F64), length=t, start_phase=x
    )[:, 0]
    # the same operator's products over k steps, in float64 (measured 3e-16 relative); a
    # float32 s* moves it by 1e-10, above this bound
    assert float((got - want).abs().max() / want.abs().max()) <= tol(F64, size=k)


@pytest.mark.parametrize("name", ["n_basis", "alpha_y", "beta_y", "tau", "ridge", "derivative"])
def test_constructor_arguments_are_fixed_once_built(name):
    d = ep.DMP()
    before = getattr(d, name)
    with pytest.raises(AttributeError, match=rf"^DMP\.{name} is fixed .* build a new DMP"):
        setattr(d, name, 3)
    assert getattr(d, name) == before


def test_fit_and_resample_errors_name_y():
    bad = torch.zeros(6, 2, dtype=F64)
    bad[2, 1] = float("nan")
    for call in (ep.DMP().fit, lambda y: ep.resample(y, 4)):
        with pytest.raises(ValueError, match=r"^y contains 1 NaN"):
            call(bad)
        with pytest.raises(TypeError, match=r"^y must be"):
            call([["a", "b"], ["c", "d"], ["e", "f"]])
    # (..., T, D) up to 7 dims: a rank-8 array is refused by name
    ep.DMP(n_basis=3).fit(torch.zeros(1, 1, 1, 1, 1, 6, 2, dtype=F64))
    with pytest.raises(ValueError, match=r"^y must have shape \(\.\.\., T, D\)"):
        ep.DMP(n_basis=3).fit(torch.zeros(1, 1, 1, 1, 1, 1, 6, 2, dtype=F64))


def test_singular_gram_is_refused_with_its_sizes():
    y = torch.linspace(0, 1, 4, dtype=F64)[:, None]
    with pytest.raises(ValueError, match=r"n_basis=12 over T=4 frames\) is singular"):
        ep.DMP(n_basis=12, ridge=0.0).fit(y)


def test_rollout_errors_name_the_argument_exactly():
    """Each refusal starts with the argument's own name (not a look-alike)."""
    d = ep.DMP(n_basis=3)
    theta, y0 = torch.zeros(2, 4, dtype=F64), torch.zeros(2, dtype=F64)
    nan = torch.tensor([0.0, float("nan")], dtype=F64)
    cases = [
        (
            ValueError,
            r"^theta contains 4 NaN",
            lambda: d.rollout(theta * nan[:, None], y0, length=5),
        ),
        (TypeError, r"^theta must be", lambda: d.rollout([["a"] * 4] * 2, y0, length=5)),
        (ValueError, r"^y0 contains 1 NaN", lambda: d.rollout(theta, nan, length=5)),
        (TypeError, r"^y0 must be", lambda: d.rollout(theta, ["a", "b"], length=5)),
        (ValueError, r"^v0 contains 1 NaN", lambda: d.rollout(theta, y0, nan, length=5)),
        (TypeError, r"^v0 must be", lambda: d.rollout(theta, y0, ["a", "b"], length=5)),
        (ValueError, r"^length \(number of samples", lambda: d.rollout(theta, y0)),
        (ValueError, r"^length must be >= 2", lambda: d.rollout(theta, y0, length=1)),
        (TypeError, r"^length must be an int", lambda: d.rollout(theta, y0, length=5.0)),
        (ValueError, r"^length must be >= 1", lambda: d.rollout_operator(0)),
        (TypeError, r"^length must be an int", lambda: d.rollout_operator(3.0)),
        (
            ValueError,
            r"^dt must be given when start_time is not 0$",
            lambda: d.rollout_operator(4, start_time=0.5),
        ),
        (ValueError, r"^length must be >= 2", lambda: ep.resample(torch.zeros(4, 1), 1)),
        (TypeError, r"^length must be an int", lambda: ep.resample(torch.zeros(4, 1), 2.0)),
    ]
    for kind, match, call in cases:
        with pytest.raises(kind, match=match):
            call()


def test_rollout_operator_follows_a_loaded_basis():
    """After load_state_dict, rollout_operator agrees with basis() (which reads the loaded
    buffers) and with a DMP that loaded the same state before its first rollout."""
    other = ep.DMP(n_basis=5, width_scale=2.0).state_dict()
    d = ep.DMP(n_basis=5)
    d.rollout_operator(10)  # fills the cache with the width_scale=1 basis
    d.load_state_dict(other)
    fresh = ep.DMP(n_basis=5)
    fresh.load_state_dict(other)
    torch.testing.assert_close(d.rollout_operator(10)[2], fresh.rollout_operator(10)[2])
    # and an in-place edit of the basis (the same memory, a new version)
    before = d.rollout_operator(10)[2].clone()
    with torch.no_grad():
        d.widths.mul_(1.5)
    edited = ep.DMP(n_basis=5)
    edited.load_state_dict(d.state_dict())
    after = d.rollout_operator(10)[2]
    assert not torch.allclose(after, before)
    torch.testing.assert_close(after, edited.rollout_operator(10)[2])
