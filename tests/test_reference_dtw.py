"""DTW (the phase estimate of eq 5 and Section IV's metric) against the brute-force double
loop of tests/reference.py, on every path the package takes: the compiled loop (float64 on
the CPU), the vectorised row scans (phase.COMPILED = False, as a build without a C compiler;
rows past the numpy-view size), and the autograd path that tensors needing gradients (and
tensors on a GPU) take."""

import math

import numpy as np
import pytest
import reference as ref
import torch
from conftest import fd_tol, tol

import eaip_torch as ep
from eaip_torch import phase

# rows of more than this many elements take the in-place torch scan instead of numpy views of
# the same memory (eaip_torch/phase.py): the sizes below straddle it
NUMPY_ROW_MAX = 4096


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
    # a path's sum of Ta + Tb positive costs of d terms each: eps (Ta + Tb + d) relative, in
    # the path's dtype (measured <= 1.3e-16 in float64, 1.2e-8 in float32: margins > 4e3)
    rel = tol(dtype, size=a.shape[0] + b.shape[0] + a.shape[1])
    assert abs(got - want) <= rel * want, (name, got, want)


def test_every_path_gives_the_same_last_row(monkeypatch):
    """The open-end row D[T'-1, :] that eq 5 minimises, on each path."""
    a, b = _pair(11, ta=7, tb=10)
    want = ref.dtw_accumulated(a, b)[-1]
    rows = {
        "compiled where built": phase.dtw_last_row(torch.tensor(a), torch.tensor(b)),
        "autograd": phase.dtw_last_row(torch.tensor(a, requires_grad=True), b).detach(),
    }
    monkeypatch.setattr(phase, "COMPILED", False)
    rows["vectorised"] = phase.dtw_last_row(a, b)
    for name, row in rows.items():
        assert row.dtype == torch.float64, name
        # as above (measured <= 2.2e-16: margin > 400)
        rel = tol(row.dtype, size=7 + 10 + 2)
        np.testing.assert_allclose(row.double().numpy(), want, rtol=rel, err_msg=name)


def test_batched_and_broadcast_queries_match_one_at_a_time():
    g = np.random.default_rng(5)
    a = np.cumsum(g.normal(size=(3, 6, 2)), axis=1)
    b = np.cumsum(g.normal(size=(8, 2)), axis=0)
    want = [ref.dtw_distance(a[i], b) for i in range(3)]
    for grad in (False, True):
        got = ep.dtw_distance(torch.tensor(a, requires_grad=grad), torch.tensor(b))
        # as above (measured <= 2e-16 relative: margin > 1e3)
        np.testing.assert_allclose(got.detach().numpy(), want, rtol=tol(torch.float64, size=16))


def test_wide_rows_take_the_in_place_scan(monkeypatch):
    """Rows longer than the numpy-view limit run the torch in-place scan (the vectorised
    scans here, so that the compiled loop does not take them)."""
    monkeypatch.setattr(phase, "COMPILED", False)
    g = np.random.default_rng(8)
    a = np.cumsum(g.normal(size=(5, 1)), axis=0)
    b = np.cumsum(g.normal(size=(NUMPY_ROW_MAX + 40, 1)), axis=0) * 0.05
    want = ref.dtw_accumulated(a, b)[-1]
    got = phase.dtw_last_row(a, b)
    # running sums over n = Ta + Tb ~ 4000 costs, whose rounding errors add up like a random
    # walk: eps sqrt(n) relative (measured 8.9e-15 relative: margin 160; the worst case
    # eps n would allow 9e-11)
    rel = tol(torch.float64, size=math.sqrt(a.shape[0] + b.shape[0]))
    np.testing.assert_allclose(got.numpy(), want, rtol=rel)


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
    # central differences (step 1e-6) of a piecewise-quadratic cost (the path is unique for
    # generic data): their rounding, the distance's eps (Ta + Tb) / 2 relative (its square
    # root halves it) over the step (measured <= 9.7e-10 absolute on gradients ~1: margin
    # > 500)
    terms = (a.shape[0] + b.shape[0]) / 2 * ref.dtw_distance(a, b)
    atol = fd_tol(1e-6, terms, 1.0)
    np.testing.assert_allclose(ta.grad.numpy(), ga, rtol=0, atol=atol)
    np.testing.assert_allclose(tb.grad.numpy(), gb, rtol=0, atol=atol)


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
    # exp of alpha_x tau t* / T: eps (1 + alpha_x tau) relative (measured 0). The costs are
    # sums over T' + T positive terms, but of features less their first frame, which round
    # relative to the frames, not to their small differences: eps (T' + T) of the largest
    # cost (measured 3e-16 of it: margin 8e3)
    assert float(pe.phase) == pytest.approx(x_star, rel=tol(torch.float64, size=1 + alpha_x * tau))
    atol = tol(torch.float64, size=len(obs) + len(refm)) * cost.max()
    np.testing.assert_allclose(pe.cost.detach().numpy(), cost, rtol=0, atol=atol)
    assert 0.25 * 80 <= t_star <= 0.35 * 80  # the match is where the observation ends


# --- the row scan's broadcasting, the paths' dispatch, and each argument's gradient ----------


def _sq(a, b):
    """Squared Euclidean point costs (Ta, Tb), plain numpy."""
    return ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)


@pytest.mark.parametrize("tb", [1, 2, 9, 300])
def test_one_row_extended_by_one_frame_is_the_longer_query_and_the_batched_scan(tb):
    """A stream's step, one row (Tb,) by one cost row (1, Tb), is D of the query one frame
    longer (to a row's rounding) and, bit for bit, the batched scan's step of the same row as
    a batch of one: the stream's t* and phase cost are the batch's own numbers."""
    g = np.random.default_rng(7 + tb)
    b = np.cumsum(g.normal(size=(tb, 2)), axis=0)
    head, tail = np.cumsum(g.normal(size=(4, 2)), axis=0), g.normal(size=(1, 2))
    row = torch.tensor(ref.dtw_accumulated(head, b)[-1])
    cost = torch.tensor(_sq(tail, b))
    got = phase.dtw_extend(row, cost)
    want = ref.dtw_accumulated(np.concatenate([head, tail]), b)[-1]
    np.testing.assert_allclose(got.numpy(), want, rtol=tol(torch.float64, size=5 + tb))
    assert torch.equal(got, phase.dtw_extend(row[None], cost[None])[0])
    assert torch.equal(row, torch.tensor(ref.dtw_accumulated(head, b)[-1]))  # not modified


@pytest.mark.parametrize(
    ("path", "tb"),
    [("numpy views", 9), ("in-place torch", NUMPY_ROW_MAX // 2 + 10), ("autograd", 9)],
)
def test_extending_a_row_broadcasts_it_against_a_batch_of_cost_rows(path, tb):
    """dtw_extend(D[i-1, :], cost rows) is D of the longer query, for one row shared by a
    batch of queries that go on differently, and for a batch of rows that go on alike.
    The three sizes/flags take the numpy-view scan, the in-place torch scan (rows past the
    numpy-view limit) and the autograd scan."""
    g = np.random.default_rng(41)
    b = np.cumsum(g.normal(size=(tb, 2)), axis=0) * (0.05 if tb > 100 else 1.0)
    head = [np.cumsum(g.normal(size=(3, 2)), axis=0) for _ in range(2)]
    tails = [g.normal(size=(2, 2)) for _ in range(2)]
    grad = path == "autograd"

    def t(x):
        return torch.tensor(np.asarray(x), requires_grad=grad)

    # one row (prefix head[0]) extended by two different tails: cost (2, 2, Tb)
    row = ref.dtw_accumulated(head[0], b)[-1]
    cost = np.stack([_sq(tl, b) for tl in tails])
    want = [ref.dtw_accumulated(np.concatenate([head[0], tl]), b)[-1] for tl in tails]
    got = phase.dtw_extend(t(row), t(cost))
    assert got.shape == (2, tb)
    # a row's sums of up to Ta + Tb positive costs: eps (Ta + Tb) relative (measured <=
    # 1.8e-15 relative, the wide grid's rows summing ~2000 costs: margin > 800)
    rel = tol(torch.float64, size=5 + tb)
    np.testing.assert_allclose(got.detach().numpy(), want, rtol=rel)
    # two rows (prefixes head[0], head[1]) extended by the same tail: cost (2, Tb)
    rows = np.stack([ref.dtw_accumulated(h, b)[-1] for h in head])
    want = [ref.dtw_accumulated(np.concatenate([h, tails[0]]), b)[-1] for h in head]
    rows_in = t(rows)
    got = phase.dtw_extend(rows_in, t(_sq(tails[0], b)))
    assert got.shape == (2, tb)
    np.testing.assert_allclose(got.detach().numpy(), want, rtol=rel)
    # the row passed in is not modified
    np.testing.assert_array_equal(rows_in.detach().numpy(), rows)
    if tb > 100:
        return
    # batch shapes that only broadcasting relates: one row (1, 1, Tb) against cost rows of a
    # (1, 1, 3) batch, and one row (Tb,) against a batch of Tb queries (Tb, 2, Tb)
    for lead, n in (((1, 1), 3), ((), tb)):
        more = [g.normal(size=(2, 2)) for _ in range(n)]
        cost = np.stack([_sq(tl, b) for tl in more])
        want = [ref.dtw_accumulated(np.concatenate([head[0], tl]), b)[-1] for tl in more]
        got = phase.dtw_extend(t(row.reshape(*lead, tb)), t(cost.reshape(*lead, n, 2, tb)))
        assert got.shape == (*lead, n, tb)
        np.testing.assert_allclose(got.detach().numpy().reshape(n, tb), want, rtol=rel)
    # rows (2, 1, Tb) against cost rows (2, 2, Tb): item [i, j] is prefix i then tail j
    got = phase.dtw_extend(t(rows.reshape(2, 1, tb)), t(cost[:2]))
    assert got.shape == (2, 2, tb)
    for i, j in np.ndindex(2, 2):
        want = ref.dtw_accumulated(np.concatenate([head[i], more[j]]), b)[-1]
        np.testing.assert_allclose(got[i, j].detach().numpy(), want, rtol=rel)


def test_a_cost_that_needs_gradients_takes_the_autograd_scan_on_its_own():
    """A row without gradients (e.g. a stream's row kept from earlier frames) extended by
    cost rows that need them: the result carries the cost's gradient."""
    g = np.random.default_rng(42)
    a, b = np.cumsum(g.normal(size=(5, 2)), axis=0), np.cumsum(g.normal(size=(7, 2)), axis=0)
    row = torch.tensor(ref.dtw_accumulated(a[:3], b)[-1])
    cost = torch.tensor(_sq(a[3:], b), requires_grad=True)
    out = phase.dtw_extend(row, cost)
    want = ref.dtw_accumulated(a, b)[-1]  # sums of <= 5 + 7 costs (measured 1.7e-16)
    np.testing.assert_allclose(out.detach().numpy(), want, rtol=tol(torch.float64, size=12))
    out[-1].backward()
    # d D[-1, -1] / d cost is 1 on the cells of the (unique) optimal path's last two query
    # rows, 0 elsewhere: the gradient has only 0s and 1s and the last cell is on it
    grad = cost.grad.numpy()
    assert set(np.unique(grad)) <= {0.0, 1.0} and grad[-1, -1] == 1.0 and grad.sum() >= 2


@pytest.mark.parametrize("which", ["a", "b"])
def test_dtw_gradient_through_either_argument_alone(which):
    """Only one of the two sequences needs gradients; they share their first frame, so the
    path starts on a point cost of 0, where the square root of cdist has no derivative."""
    a, b = _pair(50, ta=5, tb=6)
    b[0] = a[0]
    ta = torch.tensor(a, requires_grad=which == "a")
    tb = torch.tensor(b, requires_grad=which == "b")
    ep.dtw_distance(ta, tb).backward()
    x = ta if which == "a" else tb
    if which == "a":
        want = _numeric_gradient(lambda v: ref.dtw_distance(v, b), a)
    else:
        want = _numeric_gradient(lambda v: ref.dtw_distance(a, v), b)
    # as the two-sided check above (measured <= 1.8e-9 absolute on gradients ~1)
    atol = fd_tol(1e-6, (a.shape[0] + b.shape[0]) / 2 * ref.dtw_distance(a, b), 1.0)
    np.testing.assert_allclose(x.grad.numpy(), want, rtol=0, atol=atol)


@pytest.mark.parametrize(
    ("a_shape", "b_shape"), [((2, 1, 5, 3), (3, 7, 3)), ((5, 3), (2, 7, 3)), ((4, 5, 3), (7, 3))]
)
def test_without_the_compiled_loop_dtw_broadcasts_like_the_reference(monkeypatch, a_shape, b_shape):
    """A build without a C compiler (and a GPU) aligns by the vectorised scan, with its own
    point costs (torch.cdist, batch dimensions broadcast)."""
    monkeypatch.setattr(phase, "COMPILED", False)
    g = np.random.default_rng(43)
    a, b = g.normal(size=a_shape), g.normal(size=b_shape)
    got = ep.dtw_distance(torch.tensor(a), torch.tensor(b))
    shape = np.broadcast_shapes(a_shape[:-2], b_shape[:-2])
    assert got.shape == shape
    aa = np.broadcast_to(a, (*shape, *a_shape[-2:]))
    bb = np.broadcast_to(b, (*shape, *b_shape[-2:]))
    want = np.array([ref.dtw_distance(aa[i], bb[i]) for i in np.ndindex(shape)]).reshape(shape)
    # sums of Ta + Tb costs of d terms; cdist's root squared back costs a few ulp more
    # (measured <= 2.2e-16 relative: margin > 1e3)
    rel = tol(torch.float64, size=a_shape[-2] + b_shape[-2] + a_shape[-1] + 4)
    np.testing.assert_allclose(got.numpy(), want, rtol=rel)


@pytest.mark.parametrize("grad", [False, True])
def test_zero_dof_sequences_on_the_vectorised_paths(monkeypatch, grad):
    monkeypatch.setattr(phase, "COMPILED", False)
    a = torch.zeros(4, 0, dtype=torch.float64, requires_grad=grad)
    z = ep.dtw_distance(a, torch.zeros(2, 6, 0))
    assert z.shape == (2,) and bool((z == 0).all())


def test_point_costs_do_not_cancel_for_near_identical_frames_far_from_the_origin(monkeypatch):
    """Far from the origin, |a|^2 + |b|^2 - 2 a.b loses every digit of a small distance; the
    point costs are summed from coordinate differences instead (the uncompiled build, and
    more than 25 frames, where torch.cdist would switch to that matrix-product form)."""
    monkeypatch.setattr(phase, "COMPILED", False)
    g = np.random.default_rng(44)
    b = 1e4 + np.cumsum(g.normal(size=(40, 3)), axis=0)
    a = b[:30] + 1e-3 * g.normal(size=(30, 3))
    want = ref.dtw_distance(a, b)
    got = float(ep.dtw_distance(torch.tensor(a), torch.tensor(b)))
    # coordinate differences are exact here (Sterbenz), so eps (Ta + Tb + d) relative
    # (measured 3.2e-15 relative: margin 500); the matrix-product form is off by 2.9e-9,
    # 1.8e3 above it
    assert got == pytest.approx(want, rel=tol(torch.float64, size=30 + 40 + 3))
