"""The DMP module's edges: boundaries of every argument, dtypes, defaults and the documented
rules (resampling, the default Savitzky-Golay window), each against numpy/scipy. Written to
kill the mutants that survived the reference tests (see `make mutation`)."""

import math

import numpy as np
import pytest
import reference as ref
import torch

import eaip_torch as ep
from eaip_torch.dmp import default_savgol_window, derivatives

F64, F32 = torch.float64, torch.float32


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
    # measured <= 1.2e-15 relative to the largest value
    np.testing.assert_allclose(got.numpy(), _interp(y, length), rtol=0, atol=1e-14 * sc)
    # float32 keeps its dtype, with positions computed in float64 (measured 2.4e-7)
    g32 = ep.resample(torch.tensor(y, dtype=F32), length)
    assert g32.dtype == F32
    np.testing.assert_allclose(g32.double().numpy(), _interp(y, length), rtol=0, atol=2e-6 * sc)
    # batched over leading dimensions
    both = ep.resample(torch.tensor(np.stack([y, 2 * y])), length)
    np.testing.assert_allclose(both[1].numpy(), 2 * _interp(y, length), rtol=0, atol=2e-14 * sc)


def test_resample_of_integers_is_float64():
    y = torch.arange(10).reshape(5, 2)
    got = ep.resample(y, 9)
    assert got.dtype == F64
    np.testing.assert_allclose(got.numpy(), _interp(y.numpy().astype(float), 9), atol=1e-14)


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
    # measured <= 1e-12 relative
    np.testing.assert_allclose(d1.numpy(), r1, rtol=0, atol=1e-11 * np.abs(r1).max())
    np.testing.assert_allclose(d2.numpy(), r2, rtol=0, atol=1e-10 * max(np.abs(r2).max(), 1))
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
    assert d.alpha_x == pytest.approx(math.log(100.0), rel=1e-15)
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
    # measured 3e-13 relative
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-11 * np.abs(want).max())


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
    # measured 2e-15 relative
    np.testing.assert_allclose(got[:-1], w, rtol=0, atol=1e-13 * np.abs(w).max())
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
    torch.testing.assert_close(out[1], d.rollout(theta[1], y0[1], length=30), rtol=0, atol=1e-13)
    assert d.rollout(theta, y0, length=2).shape == (2, 2, 3)
    # resuming at phase 1 is the whole movement; at the last phase it is one frame
    full = d.rollout(theta[0], y0[0], length=30, start_phase=1.0)
    torch.testing.assert_close(full, d.rollout(theta[0], y0[0], length=30), rtol=0, atol=1e-13)
    end = float(d.canonical(torch.tensor(1.0, dtype=F64)))
    assert d.rollout(theta[0], y0[0], length=30, start_phase=end).shape == (1, 3)
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match="start_phase"):
            d.rollout(theta[0], y0[0], length=30, start_phase=bad)
    with pytest.raises(ValueError, match="length"):
        d.rollout(theta[0], y0[0])
    with pytest.raises(ValueError, match="y0 must have shape"):
        d.rollout(theta[0], torch.zeros(2, dtype=F64), length=10)


# --- long recordings: past _DENSE_MAX frames the operators are applied in O(T) memory ------
# (the subset's other tests stay below 2048 frames, so nothing else reaches these routes)
LONG = 2049  # the first length past dmp._DENSE_MAX = 2048


# (window, order, tolerance of d1, of d2): 10x the measured error relative to the largest
# value (the unscaled local polynomials of order 4-5 over 31-41 frames lose digits, in scipy's
# filter or ours)
LONG_CASES = [
    (5, 2, 3e-12, 1e-10),  # measured 3.1e-13, 1.0e-11
    (7, 3, 3e-11, 3e-10),  # 2.8e-12, 2.6e-11
    (31, 4, 6e-11, 6e-8),  # 5.5e-12, 6.3e-9
    (None, 3, 1e-12, 1.5e-9),  # the default window (85 frames): 1.0e-13, 1.5e-10
    (41, 5, 4e-9, 4e-8),  # 4.4e-10, 3.9e-9
]


@pytest.mark.parametrize("t", [LONG + 40, LONG + 41])  # odd and even: FFT sizes of each parity
@pytest.mark.parametrize(("window", "order", "tol1", "tol2"), LONG_CASES)
def test_long_savgol_derivatives_match_scipy(t, window, order, tol1, tol2):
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
    for b in range(2):
        r1, r2 = ref.savgol_derivatives(batch[b], dt, w, order)
        np.testing.assert_allclose(d1[b].numpy(), r1, rtol=0, atol=tol1 * np.abs(r1).max())
        np.testing.assert_allclose(d2[b].numpy(), r2, rtol=0, atol=tol2 * np.abs(r2).max())
    # float32 data stay float32 on this route too: against float64 on the same (rounded)
    # data, measured <= 1.4e-4 (d1) and 3.9e-3 (d2) relative (float32 FFT rounding / dt^2)
    y32 = torch.tensor(batch, dtype=F32)
    f1, f2 = derivatives(y32, dt, "savgol", window=window, order=order)
    g1, g2 = derivatives(y32.double(), dt, "savgol", window=window, order=order)
    assert f1.dtype == f2.dtype == F32
    torch.testing.assert_close(f1.double(), g1, rtol=0, atol=1.5e-3 * float(g1.abs().max()))
    torch.testing.assert_close(f2.double(), g2, rtol=0, atol=4e-2 * float(g2.abs().max()))


def test_savgol_route_changes_past_2048_frames(monkeypatch):
    """Up to _DENSE_MAX frames the dense (n, n) matrices serve, beyond the banded route
    (the module's documented boundary)."""
    import eaip_torch.dmp as dm

    calls = []
    real = dm._savgol_banded

    def spy(y, window, order):
        calls.append(y.shape[-2])
        return real(y, window, order)

    monkeypatch.setattr(dm, "_savgol_banded", spy)
    y = torch.randn(dm._DENSE_MAX + 1, 1, dtype=F64, generator=torch.Generator().manual_seed(0))
    derivatives(y[:-1], 0.1, "savgol", window=5)
    assert calls == []
    derivatives(y, 0.1, "savgol", window=5)
    assert calls == [dm._DENSE_MAX + 1]


GAINS = {"alpha_y": 18.0, "beta_y": 3.1, "alpha_x": 2.3, "tau": 1.7}


def test_long_rollout_is_the_trapezoid_hold_of_eq1():
    """Past _DENSE_MAX steps the operator is built by its recursion: against the RK4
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
    # measured 1e-12 relative (RK4 at two sub-steps of 1/2058)
    assert np.abs(got.numpy() - want).max() / scale < 1e-11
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
    # measured 2e-12 relative (RK4 at 400 sub-steps)
    np.testing.assert_allclose(got.numpy(), want, rtol=0, atol=2e-11 * np.abs(want).max())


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
    # measured 3e-16 relative
    assert float((got - want).abs().max() / want.abs().max()) < 1e-14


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
