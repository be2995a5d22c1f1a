"""DTW (the phase estimate of eq 5 and Section IV's metric) against the brute-force double
loop of tests/reference.py, on every path the package takes: the compiled loop (float64 on
the CPU), the vectorised row scans (float32; rows past the numpy-view size), and the
autograd path that tensors needing gradients (and tensors on a GPU) take."""

import math

import numpy as np
import pytest
import reference as ref
import torch

import eaip_torch as ep
from eaip_torch import phase


def _pair(seed, ta=9, tb=13, d=2):
    g = np.random.default_rng(seed)
    a = np.cumsum(g.normal(size=(ta, d)), axis=0)
    b = np.cumsum(g.normal(size=(tb, d)), axis=0)
    return a, b


def _paths():
    yield "float64", torch.float64, False
    yield "float32", torch.float32, False
    yield "autograd", torch.float64, True


@pytest.mark.parametrize(("name", "dtype", "grad"), list(_paths()))
@pytest.mark.parametrize("seed", range(4))
def test_dtw_distance_is_the_brute_force_recursion(name, dtype, grad, seed):
    a, b = _pair(seed)
    want = ref.dtw_distance(a, b)
    ta = torch.tensor(a, dtype=dtype, requires_grad=grad)
    tb = torch.tensor(b, dtype=dtype)
    got = float(ep.dtw_distance(ta, tb).detach())
    # float64 paths measured <= 1.3e-16 relative; float32 measured <= 1.2e-8
    tol = 1e-7 if dtype == torch.float32 else 1e-15
    assert abs(got - want) <= tol * want, (name, got, want)


def test_every_path_gives_the_same_last_row():
    """The open-end row D[T'-1, :] that eq 5 minimises, on each path (and for a batch)."""
    a, b = _pair(11, ta=7, tb=10)
    want = ref.dtw_accumulated(a, b)[-1]
    rows = {
        "compiled": phase._dtw_last_row_of(torch.tensor(a), torch.tensor(b)),
        "float32": phase._dtw_last_row_of(
            torch.tensor(a, dtype=torch.float32), torch.tensor(b, dtype=torch.float32)
        ),
        "autograd": phase._dtw_last_row_of(
            torch.tensor(a, requires_grad=True), torch.tensor(b)
        ).detach(),
    }
    for name, row in rows.items():
        # measured 1.2e-7 (float32) and <= 2.2e-16 (float64) relative
        tol = 1e-6 if row.dtype == torch.float32 else 2e-15
        np.testing.assert_allclose(row.double().numpy(), want, rtol=tol, err_msg=name)


def test_batched_and_broadcast_queries_match_one_at_a_time():
    g = np.random.default_rng(5)
    a = np.cumsum(g.normal(size=(3, 6, 2)), axis=1)
    b = np.cumsum(g.normal(size=(8, 2)), axis=0)
    want = [ref.dtw_distance(a[i], b) for i in range(3)]
    for grad in (False, True):
        got = ep.dtw_distance(torch.tensor(a, requires_grad=grad), torch.tensor(b))
        # measured <= 2e-16 relative
        np.testing.assert_allclose(got.detach().numpy(), want, rtol=1e-15)


def test_wide_rows_take_the_in_place_scan():
    """Rows longer than the numpy-view limit run the torch in-place scan (float32 here, so
    the compiled loop does not take them)."""
    g = np.random.default_rng(8)
    a = np.cumsum(g.normal(size=(5, 1)), axis=0)
    b = np.cumsum(g.normal(size=(phase._NUMPY_ROW_MAX + 40, 1)), axis=0) * 0.05
    want = ref.dtw_accumulated(a, b)[-1]
    got = phase._dtw_last_row_of(
        torch.tensor(a, dtype=torch.float32), torch.tensor(b, dtype=torch.float32)
    )
    # float32 running sums over ~4000 costs: measured 3.3e-6 relative
    np.testing.assert_allclose(got.double().numpy(), want, rtol=3e-5)


def _numeric_gradient(f, x, eps=1e-6):
    g = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        xp, xm = x.copy(), x.copy()
        xp[idx] += eps
        xm[idx] -= eps
        g[idx] = (f(xp) - f(xm)) / (2 * eps)
    return g


@pytest.mark.parametrize("seed", range(3))
def test_dtw_gradient_matches_finite_differences_of_the_reference(seed):
    a, b = _pair(seed + 20, ta=6, tb=8)
    ta = torch.tensor(a, requires_grad=True)
    tb = torch.tensor(b, requires_grad=True)
    ep.dtw_distance(ta, tb).backward()
    ga = _numeric_gradient(lambda x: ref.dtw_distance(x, b), a)
    gb = _numeric_gradient(lambda x: ref.dtw_distance(a, x), b)
    # central differences of a piecewise-quadratic cost (the path is unique for generic
    # data): measured <= 9.7e-10 absolute on gradients of size ~1
    np.testing.assert_allclose(ta.grad.numpy(), ga, rtol=0, atol=1e-8)
    np.testing.assert_allclose(tb.grad.numpy(), gb, rtol=0, atol=1e-8)


def test_dtw_gradcheck():
    a, b = _pair(30, ta=5, tb=7)
    ta = torch.tensor(a, requires_grad=True)
    tb = torch.tensor(b, requires_grad=True)
    assert torch.autograd.gradcheck(ep.dtw_distance, (ta, tb))


def _reference_phase(obs, refm, alpha_x, tau):
    """Eq 5 by open-end DTW on displacement features (each sequence less its first frame),
    the end cost D[T'-1, j] normalised by the path-length bound (T' + j), j = 1 ... T."""
    fo, fr = obs - obs[0], refm - refm[0]
    last = ref.dtw_accumulated(fo, fr)[-1]
    n_obs, n_ref = len(obs), len(refm)
    cost = last / (np.arange(1, n_ref + 1) + n_obs)
    t_star = int(np.argmin(cost)) + 1
    return t_star, math.exp(-alpha_x * tau * t_star / n_ref), cost


@pytest.mark.parametrize("grad", [False, True])
def test_estimate_phase_is_open_end_dtw_and_eq5(grad):
    s = np.linspace(0, 1, 80)
    refm = np.stack([np.sin(3 * s), s**2], axis=1)
    # the first 30% of the movement, slower and offset
    sq = np.linspace(0, 0.3, 35)
    obs = np.stack([np.sin(3 * sq), sq**2], axis=1) + np.array([0.4, -0.2])
    alpha_x, tau = 2.5, 1.3
    t_star, x_star, cost = _reference_phase(obs, refm, alpha_x, tau)
    pe = ep.estimate_phase(
        torch.tensor(obs, requires_grad=grad), torch.tensor(refm), alpha_x=alpha_x, tau=tau
    )
    assert int(pe.t_star) == t_star
    # measured 0 and 1e-16 relative
    assert float(pe.phase) == pytest.approx(x_star, rel=1e-14)
    np.testing.assert_allclose(pe.cost.detach().numpy(), cost, rtol=1e-12)
    assert 0.25 * 80 <= t_star <= 0.35 * 80  # the match is where the observation ends
