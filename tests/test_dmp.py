import math

import pytest
import torch
from conftest import tol

import eaip_torch as ep
from eaip_torch.dmp import derivatives


def _smooth(t=400):
    s = torch.linspace(0, 1, t, dtype=torch.float64)
    x = 300 * (10 * s**3 - 15 * s**4 + 6 * s**5)
    y = 80 * torch.exp(-(((s - 0.5) / 0.15) ** 2)) + 10 * s
    z = 0.3 * torch.sin(2 * math.pi * s) * (1 - s)  # radians-like, small range, moving start
    return torch.stack([x, y, z], -1)


def test_fit_reproduces_smooth_demo_within_one_percent():
    y = _smooth()
    dmp = ep.DMP(n_basis=25)
    theta = dmp.fit(y)
    assert theta.shape == (3, 26)
    v0 = derivatives(y, 1 / (y.shape[0] - 1))[0][0]
    out = dmp.rollout(theta, y[0], v0, length=y.shape[0])
    rng = y.max(0).values - y.min(0).values
    rmse = ((out - y) ** 2).mean(0).sqrt()
    assert (rmse / rng < 0.01).all(), rmse / rng
    assert torch.allclose(theta[:, -1], y[-1])  # the goal is the final position


def test_fit_is_batched_over_demonstrations():
    y = _smooth()
    batch = torch.stack([y, 2 * y + 1])
    dmp = ep.DMP()
    th = dmp.fit(batch)
    assert th.shape == (2, 3, 21)
    assert torch.allclose(th[0], dmp.fit(y))
    # affine equivariance: scaling a trajectory scales w and maps g
    # the fit of 2 y + 1 against twice y's: normal equations of T samples, eps T cond(Phi)^2
    # (cond(Phi) = 600 for the default basis) of the weights' size
    atol = tol(torch.float64, size=y.shape[0], cond=600.0**2) * float(th[1].abs().max())
    torch.testing.assert_close(th[1, :, :-1], 2 * th[0, :, :-1], rtol=0, atol=atol)


def test_rollout_from_phase_resumes_the_movement():
    y = _smooth()
    t = y.shape[0]
    dmp = ep.DMP(n_basis=25)
    theta = dmp.fit(y)
    yd = derivatives(y, 1 / (t - 1))[0]
    k = 200
    x_star = float(dmp.canonical(torch.tensor(k / (t - 1), dtype=torch.float64)))
    tail = dmp.rollout(theta, y[k], yd[k], length=t, start_phase=x_star)
    assert tail.shape[0] == t - k
    rng = y.max(0).values - y.min(0).values
    assert (((tail - y[k:]) ** 2).mean(0).sqrt() / rng < 0.01).all()


def test_rollout_is_linear_and_matches_step_integration():
    dmp = ep.DMP(n_basis=10)
    g = torch.Generator().manual_seed(0)
    theta = torch.randn(4, 11, dtype=torch.float64, generator=g) * 50
    y0 = torch.randn(4, dtype=torch.float64, generator=g)
    t = 300
    out = dmp.rollout(theta, y0, None, length=t)
    # reference: fine explicit integration of eq 1
    sub = 50
    dt = 1 / (t - 1) / sub
    y, v = y0.clone(), torch.zeros(4, dtype=torch.float64)
    ref = [y.clone()]
    a, b = dmp.alpha_y, dmp.beta_y
    for k in range(1, (t - 1) * sub + 1):
        s = (k - 0.5) * dt
        f = dmp.basis(dmp.canonical(torch.tensor(s, dtype=torch.float64))) @ theta[:, :-1].T
        acc = a * (b * (theta[:, -1] - y) - v) + f
        v = v + acc * dt
        y = y + v * dt
        if k % sub == 0:
            ref.append(y.clone())
    ref = torch.stack(ref)
    scale = ref.abs().max()
    assert ((out - ref).abs().max() / scale) < 5e-3


def test_resample_keeps_ends_and_length():
    y = _smooth(101)
    r = ep.resample(y, 37)
    assert r.shape == (37, 3)
    assert torch.allclose(r[0], y[0]) and torch.allclose(r[-1], y[-1])
    assert torch.allclose(ep.resample(r, 37), r)


def test_savgol_derivative_is_robust_to_noise():
    t = 500
    s = torch.linspace(0, 1, t, dtype=torch.float64)
    y = torch.sin(2 * math.pi * s).unsqueeze(-1)
    noisy = y + 1e-3 * torch.randn(
        t, 1, dtype=torch.float64, generator=torch.Generator().manual_seed(1)
    )
    true_acc = -((2 * math.pi) ** 2) * y
    _, acc_sg = derivatives(noisy, 1 / (t - 1), "savgol", window=31)
    _, acc_fd = derivatives(noisy, 1 / (t - 1), "finite_difference")
    err_sg = (acc_sg - true_acc)[20:-20].abs().mean()
    err_fd = (acc_fd - true_acc)[20:-20].abs().mean()
    assert err_sg < 0.05 * err_fd


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n_basis": 1}, "n_basis"),
        ({"alpha_y": -1.0}, "alpha_y"),
        ({"derivative": "x"}, "derivative"),
    ],
)
def test_bad_constructor_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ep.DMP(**kwargs)


def test_bad_inputs_name_the_argument():
    dmp = ep.DMP()
    with pytest.raises(ValueError, match="y must"):
        dmp.fit(torch.zeros(5))
    with pytest.raises(ValueError, match="NaN"):
        dmp.fit(torch.full((20, 2), float("nan")))
    with pytest.raises(ValueError, match="theta must have shape"):
        dmp.rollout(torch.zeros(2, 5), torch.zeros(2), length=10)
    with pytest.raises(ValueError, match="start_phase"):
        dmp.rollout(torch.zeros(2, 21), torch.zeros(2), length=10, start_phase=2.0)
    with pytest.raises(TypeError, match="y must be"):
        dmp.fit("abc")
