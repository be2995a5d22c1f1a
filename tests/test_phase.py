import math

import numpy as np
import pytest
import torch
from conftest import tol

import eaip_torch as ep
from eaip_torch import phase


def brute_dtw(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Plain O(Ta Tb) dynamic programme; returns the accumulated squared-cost matrix."""
    ta, tb = len(a), len(b)
    d = np.full((ta, tb), np.inf)
    for i in range(ta):
        for j in range(tb):
            c = float(((a[i] - b[j]) ** 2).sum())
            if i == 0 and j == 0:
                d[i, j] = c
                continue
            best = min(
                d[i - 1, j] if i > 0 else np.inf,
                d[i, j - 1] if j > 0 else np.inf,
                d[i - 1, j - 1] if i > 0 and j > 0 else np.inf,
            )
            d[i, j] = c + best
    return d


@pytest.mark.parametrize("seed", range(5))
def test_dtw_distance_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(rng.integers(2, 9), 3))
    b = rng.normal(size=(rng.integers(2, 9), 3))
    ours = float(ep.dtw_distance(torch.as_tensor(a), torch.as_tensor(b)))
    # a path's sum of Ta + Tb positive costs of 3 terms each, square-rooted
    rel = tol(torch.float64, size=len(a) + len(b) + 3)
    assert ours == pytest.approx(math.sqrt(brute_dtw(a, b)[-1, -1]), rel=rel)


def test_dtw_distance_is_batched_and_zero_on_identity():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(4, 7, 2, dtype=torch.float64, generator=g)
    b = torch.randn(4, 9, 2, dtype=torch.float64, generator=g)
    batched = ep.dtw_distance(a, b)
    single = torch.stack([ep.dtw_distance(a[i], b[i]) for i in range(4)])
    torch.testing.assert_close(batched, single, rtol=tol(torch.float64, size=7 + 9 + 2), atol=0)
    # the identity path costs exactly 0
    torch.testing.assert_close(ep.dtw_distance(a, a), torch.zeros(4, dtype=torch.float64))


def test_open_end_cost_matches_brute_force_last_row():
    rng = np.random.default_rng(7)
    obs, ref = rng.normal(size=(6, 2)), rng.normal(size=(15, 2))
    pe = ep.estimate_phase(
        torch.as_tensor(obs), torch.as_tensor(ref), features="position", normalize=False
    )
    last = brute_dtw(obs, ref)[-1]
    np.testing.assert_allclose(pe.cost.numpy(), last, rtol=tol(torch.float64, size=6 + 15 + 2))
    assert int(pe.t_star) == int(np.argmin(last)) + 1


@pytest.mark.parametrize("stretch", [0.8, 1.0, 1.3])
@pytest.mark.parametrize("frac", [0.2, 0.5, 0.8])
def test_prefix_of_stretched_reference_recovers_phase(stretch, frac):
    t = 400
    s = torch.linspace(0, 1, t, dtype=torch.float64)
    ref = torch.stack([torch.sin(3 * s) + s, 300 * s**2 * (1 - s)], -1)
    n = round(t * stretch)
    stretched = ep.resample(ref, n)
    k = round(frac * n)
    pe = ep.estimate_phase(stretched[:k], ref)
    true = 1 + (k - 1) * (t - 1) / (n - 1)
    assert abs(float(pe.t_star) - true) <= 0.02 * t
    # estimate_phase's default alpha_x is ln 100 rounded to float32, so the exponent is off
    # by eps32 ln 100 at most (measured 5.1e-8 relative: margin > 1e3)
    want = math.exp(-math.log(100) * float(pe.t_star) / t)
    assert float(pe.phase) == pytest.approx(want, rel=tol(torch.float32, size=math.log(100)))


def test_displacement_features_survive_an_offset_partner(toy):
    """Plain DTW on positions is biased by a start offset; displacement alignment is not."""
    ref = toy.train.mean(0)
    obs, true = toy.observe(50)
    offset = obs + torch.tensor([40.0, 25.0], dtype=torch.float64)
    err_pos = (ep.estimate_phase(offset, ref, features="position").t_star - true).abs().mean()
    err_disp = (ep.estimate_phase(offset, ref).t_star - true).abs().mean()
    assert err_disp < 0.02 * ref.shape[0]
    assert err_disp < 0.5 * err_pos


def test_phase_is_batched(toy):
    ref = toy.train.mean(0)
    obs, _ = toy.observe(80)
    batched = ep.estimate_phase(obs, ref).t_star
    single = torch.stack([ep.estimate_phase(o, ref).t_star for o in obs])
    assert torch.equal(batched, single)


def test_bad_inputs():
    ref = torch.zeros(50, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match="at least 3 frames"):
        ep.estimate_phase(torch.zeros(2, 2), ref)
    with pytest.raises(ValueError, match="DoFs"):
        ep.estimate_phase(torch.zeros(5, 3), ref)
    with pytest.raises(ValueError, match="NaN"):
        ep.estimate_phase(torch.full((5, 2), float("nan")), ref)
    with pytest.raises(ValueError, match="features"):
        ep.estimate_phase(torch.zeros(5, 2), ref, features="nope")
    with pytest.raises(ValueError, match="same number of DoFs"):
        ep.dtw_distance(torch.zeros(4, 2), torch.zeros(4, 3))


compiled = pytest.mark.skipif(not phase.COMPILED, reason="the C extension was not built")


@compiled
@pytest.mark.parametrize(
    ("a_shape", "b_shape"),
    [
        ((1, 3), (5, 3)),  # a single query frame: only the first row
        ((2, 1), (1, 1)),
        ((9, 2), (17, 2)),  # 8 rows after the first: one sweep of eight
        ((20, 3), (31, 3)),  # 19 rows after the first: 8 + 8 + 3 single rows
        ((3, 10, 4), (12, 4)),  # a batch against one shared reference (rows 1..9: 8 + 1)
        ((9, 14, 3), (21, 3)),  # two groups of four pairs side by side + one: rows 4 + 4 + 4 + 1
        ((4, 2, 2), (5, 2)),  # four pairs, one row after the first
        ((3, 6, 2), (3, 8, 2)),  # one reference per item
        ((2, 1, 6, 2), (3, 8, 2)),  # broadcast batch dimensions
        ((7, 0), (4, 0)),  # no coordinates: zero cost everywhere
    ],
)
def test_compiled_dtw_matches_the_vectorised_scan_and_brute_force(monkeypatch, a_shape, b_shape):
    g = torch.Generator().manual_seed(sum(a_shape) + 10 * sum(b_shape))
    a = torch.randn(a_shape, dtype=torch.float64, generator=g)
    b = torch.randn(b_shape, dtype=torch.float64, generator=g)
    fast = phase.dtw_last_row(a, b)
    with monkeypatch.context() as m:
        m.setattr(phase, "COMPILED", False)
        scan = phase.dtw_last_row(a, b)
    assert fast.shape == scan.shape
    # sums of up to Ta + Tb positive costs of d terms, relative to the row's largest
    # (measured <= 4.7e-16 of it)
    atol = tol(torch.float64, size=a.shape[-2] + b.shape[-2] + a.shape[-1]) * float(
        scan.abs().max()
    )
    torch.testing.assert_close(fast, scan, rtol=0, atol=atol)
    if a.dim() == 2:
        np.testing.assert_allclose(
            fast.numpy(), brute_dtw(a.numpy(), b.numpy())[-1], rtol=0, atol=atol
        )


@compiled
def test_compiled_dtw_batch_equals_each_pair_bit_for_bit():
    """Pairs against a shared reference run four at a time (vector lanes) where the CPU has
    AVX2; each lane does one pair's arithmetic in the same order, so the numbers are equal."""
    g = torch.Generator().manual_seed(5)
    a = torch.randn(11, 23, 6, dtype=torch.float64, generator=g)
    b = torch.randn(40, 6, dtype=torch.float64, generator=g)
    batch = phase.dtw_last_row(a, b)
    for i in range(a.shape[0]):
        assert torch.equal(batch[i], phase.dtw_last_row(a[i], b))


def test_phase_without_the_compiled_loop_is_the_same(monkeypatch, toy):
    """The pure torch/numpy path (a machine without a C compiler) gives the same phases, and
    gradients, float32 and the compiled path all route where they should."""
    model = ep.InteractionPrimitive([0], n_basis=10)
    model.fit(toy.train, lengths=toy.train_lengths)
    obs, _ = toy.observe(120)
    obs = obs[..., :1]
    with_c = model.predict(obs)
    monkeypatch.setattr(phase, "COMPILED", False)
    without = model.predict(obs)
    assert torch.equal(with_c.t_star, without.t_star)
    # the same costs by another loop: the same t*, so the same prediction (measured 0)
    atol = tol(torch.float64, size=model.length) * float(without.mean.abs().max())
    torch.testing.assert_close(with_c.mean, without.mean, rtol=0, atol=atol)
    a = torch.randn(6, 2, dtype=torch.float64, requires_grad=True)
    b = torch.randn(9, 2, dtype=torch.float64)
    ep.dtw_distance(a, b).backward()
    assert a.grad is not None and torch.isfinite(a.grad).all()
