"""Eq 5's options (features, normalisation, the rate prior, per-DoF scales, batches) and DTW's
broadcasting, against the brute-force references of tests/reference.py. Written to kill the
mutants that survived the reference tests (see `make mutation`)."""

import math

import numpy as np
import pytest
import reference as ref
import torch
from conftest import tol

import eaip_torch as ep
from eaip_torch import phase


def _cost_tol(obs, refm):
    """eq 5's costs: sums over T' + T positive terms, of features that round relative to the
    frames: eps (T' + T) relative to the largest cost."""
    return tol(torch.float64, size=len(obs) + len(refm))


def _features(y, kind, per_frame):
    """The documented alignment features: positions; displacements from the first frame;
    frame differences (the first one 0) times ``per_frame``; or displacements and
    velocities side by side."""
    disp = y - y[0]
    vel = np.diff(y, axis=0, prepend=y[:1]) * per_frame
    return {
        "position": y,
        "displacement": disp,
        "velocity": vel,
        "displacement+velocity": np.concatenate([disp, vel], 1),
    }[kind]


def _reference_phase(obs, refm, kind, normalize, rate, rate_weight, alpha_x=2.0, tau=1.5):
    n_obs, n_ref = len(obs), len(refm)
    fr = _features(refm, kind, n_ref - 1.0)
    fo = _features(obs, kind, (n_ref - 1) / (1.0 if rate is None else rate))
    last = ref.dtw_accumulated(fo, fr)[-1]
    j = np.arange(1, n_ref + 1)
    cost = last / (j + n_obs) if normalize else last
    if rate is not None and rate_weight > 0:
        cost = cost + rate_weight * np.log(j / (rate * n_obs)) ** 2
    t_star = int(np.argmin(cost)) + 1
    return t_star, math.exp(-alpha_x * tau * t_star / n_ref), cost


def _pair(seed, n_obs=14, n_ref=40):
    g = np.random.default_rng(seed)
    s = np.linspace(0, 1, n_ref)
    refm = np.stack([np.sin(3 * s) * 2, s**2 * 5], 1)
    sq = np.linspace(0, g.uniform(0.2, 0.6), n_obs)
    obs = np.stack([np.sin(3 * sq) * 2, sq**2 * 5], 1) + g.normal(0, 0.02, (n_obs, 2)) + 0.3
    return obs, refm


@pytest.mark.parametrize("kind", phase.PHASE_FEATURES)
@pytest.mark.parametrize(
    ("normalize", "rate", "rate_weight"),
    [(True, None, 0.0), (False, None, 0.0), (True, 1.7, 0.0), (True, 1.7, 0.5), (True, 0.6, 2.0)],
)
def test_estimate_phase_options_match_the_reference(kind, normalize, rate, rate_weight):
    obs, refm = _pair(7)
    t_star, x_star, cost = _reference_phase(obs, refm, kind, normalize, rate, rate_weight)
    pe = ep.estimate_phase(
        torch.tensor(obs),
        torch.tensor(refm),
        alpha_x=2.0,
        tau=1.5,
        features=kind,
        normalize=normalize,
        rate=rate,
        rate_weight=rate_weight,
    )
    # sums over T' + T positive terms of features that round relative to the frames:
    # eps (T' + T) of the largest cost (measured 1.4e-17 absolute); the phase an exp of up
    # to alpha_x tau (measured 0)
    atol = _cost_tol(obs, refm) * cost.max()
    np.testing.assert_allclose(pe.cost.numpy(), cost, rtol=0, atol=atol)
    assert int(pe.t_star) == t_star
    assert float(pe.phase) == pytest.approx(x_star, rel=tol(torch.float64, size=1 + 2.0 * 1.5))


def test_estimate_phase_batches_and_scales():
    pairs = [_pair(s) for s in range(3)]
    refm = pairs[0][1]
    obs = np.stack([p[0] for p in pairs])
    want = [_reference_phase(o, refm, "displacement", True, None, 0.0) for o in obs]
    pe = ep.estimate_phase(torch.tensor(obs), torch.tensor(refm), alpha_x=2.0, tau=1.5)
    assert pe.t_star.tolist() == [w[0] for w in want]
    want_cost = np.stack([w[2] for w in want])
    atol = _cost_tol(obs[0], refm) * want_cost.max()  # as above
    np.testing.assert_allclose(pe.cost.numpy(), want_cost, rtol=0, atol=atol)
    # a per-DoF scale divides both sequences before aligning
    scale = np.array([0.5, 4.0])
    ws = [_reference_phase(o / scale, refm / scale, "position", True, None, 0.0) for o in obs]
    ps = ep.estimate_phase(
        torch.tensor(obs),
        torch.tensor(refm),
        alpha_x=2.0,
        tau=1.5,
        features="position",
        scale=scale,
    )
    assert ps.t_star.tolist() == [w[0] for w in ws]
    want_cost = np.stack([w[2] for w in ws])
    atol = _cost_tol(obs[0], refm) * want_cost.max()
    np.testing.assert_allclose(ps.cost.numpy(), want_cost, rtol=0, atol=atol)
    # three frames are enough
    assert ep.estimate_phase(torch.tensor(obs[0, :3]), torch.tensor(refm)).cost.shape == (40,)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"observed": np.zeros((2, 2))}, "at least 3 frames"),
        ({"observed": np.zeros((5, 3))}, "DoFs"),
        ({"features": "acceleration"}, "features"),
        ({"scale": [1.0, 0.0]}, "scale"),
        ({"scale": [1.0]}, "scale"),
    ],
)
def test_estimate_phase_rejects(kwargs, match):
    args = {"observed": np.zeros((5, 2)), "reference": np.zeros((9, 2)), **kwargs}
    obs, refm = args.pop("observed"), args.pop("reference")
    with pytest.raises(ValueError, match=match):
        ep.estimate_phase(torch.tensor(obs), torch.tensor(refm), **args)


@pytest.mark.parametrize("grad", [False, True])
def test_dtw_distance_broadcasts(grad):
    g = np.random.default_rng(4)
    a = g.normal(size=(2, 1, 5, 3))
    b = g.normal(size=(3, 7, 3))
    got = ep.dtw_distance(torch.tensor(a, requires_grad=grad), torch.tensor(b))
    assert got.shape == (2, 3)
    want = np.array([[ref.dtw_distance(a[i, 0], b[j]) for j in range(3)] for i in range(2)])
    # a path's sum of Ta + Tb positive costs of d terms: eps (Ta + Tb + d) relative, in the
    # path's dtype (measured <= 1.6e-16 in float64, 9.5e-9 in float32: margins > 2e3)
    rel = tol(torch.float64, size=5 + 7 + 3)
    np.testing.assert_allclose(got.detach().numpy(), want, rtol=rel)
    # one reference for a batch of queries, and the same batch shape on both sides
    one = ep.dtw_distance(torch.tensor(a[:, 0]), torch.tensor(b[0]))
    np.testing.assert_allclose(one.numpy(), want[:, 0], rtol=rel)
    same = ep.dtw_distance(torch.tensor(a[:, 0]), torch.tensor(b[:2]))
    np.testing.assert_allclose(same.numpy(), [want[0, 0], want[1, 1]], rtol=rel)
    f32 = ep.dtw_distance(torch.tensor(a[:, 0], dtype=torch.float32), torch.tensor(b[:2]))
    rel32 = tol(torch.float32, size=5 + 7 + 3)
    np.testing.assert_allclose(f32.double().numpy(), [want[0, 0], want[1, 1]], rtol=rel32)


def test_dtw_distance_of_zero_dofs_and_bad_shapes():
    z = ep.dtw_distance(torch.zeros(4, 0, dtype=torch.float64), torch.zeros(6, 0))
    assert float(z) == 0.0
    with pytest.raises(ValueError, match="same number of DoFs"):
        ep.dtw_distance(torch.zeros(4, 2), torch.zeros(4, 3))
    with pytest.raises(ValueError, match=r"\ba\b"):
        ep.dtw_distance(torch.zeros(4), torch.zeros(4, 1))
    with pytest.raises(ValueError, match=r"\bb\b"):
        ep.dtw_distance(torch.zeros(4, 1), torch.zeros(4))


def test_many_threads_give_the_compiled_loop_the_same_answer():
    """A batch large enough to be split across threads (>= 32 pairs a thread)."""
    g = np.random.default_rng(9)
    a = g.normal(size=(70, 6, 2))
    b = g.normal(size=(8, 2))
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        got = ep.dtw_distance(torch.tensor(a), torch.tensor(b))
    finally:
        torch.set_num_threads(old)
    want = [ref.dtw_distance(a[i], b) for i in range(70)]
    np.testing.assert_allclose(got.numpy(), want, rtol=tol(torch.float64, size=6 + 8 + 2))


# --- what the reference checks above left open (see docs/mutation-report.md) ---------------


def test_batched_displacement_and_velocity_features_match_one_at_a_time():
    """The two feature blocks are joined along the DoFs, also for a batch (B, T', n)."""
    pairs = [_pair(s) for s in (21, 22)]
    obs = torch.tensor(np.stack([o for o, _ in pairs]))
    refm = pairs[0][1]
    kw = {"features": "displacement+velocity", "alpha_x": 2.0, "tau": 1.5}
    pe = ep.estimate_phase(obs, torch.tensor(refm), **kw)
    for i, (o, _) in enumerate(pairs):
        t_star, _, cost = _reference_phase(o, refm, "displacement+velocity", True, None, 0.0)
        assert int(pe.t_star[i]) == t_star
        atol = _cost_tol(o, refm) * cost.max()  # as above
        np.testing.assert_allclose(pe.cost[i].numpy(), cost, rtol=0, atol=atol)


def test_the_rate_prior_is_off_unless_weighted():
    """rate alone changes the velocity features' scale, not the cost's prior; rate_weight
    without a rate has nothing to weigh."""
    obs, refm = _pair(23)
    o, r = torch.tensor(obs), torch.tensor(refm)
    kw = {"features": "displacement", "alpha_x": 2.0, "tau": 1.5}
    plain = ep.estimate_phase(o, r, **kw)
    # displacement features do not depend on the rate: with no weight the costs are equal
    assert torch.equal(ep.estimate_phase(o, r, rate=3.0, **kw).cost, plain.cost)
    assert torch.equal(ep.estimate_phase(o, r, rate_weight=2.0, **kw).cost, plain.cost)


def test_a_float32_reference_is_aligned_in_float64():
    obs, refm = _pair(24)
    want = ep.estimate_phase(torch.tensor(obs), torch.tensor(refm.astype(np.float32)).double())
    got = ep.estimate_phase(torch.tensor(obs), torch.tensor(refm, dtype=torch.float32))
    assert got.cost.dtype == torch.float64 and torch.equal(got.t_star, want.t_star)
    # the same numbers, maybe summed in another order
    atol = _cost_tol(obs, refm) * float(want.cost.max())
    np.testing.assert_allclose(got.cost.numpy(), want.cost.numpy(), rtol=0, atol=atol)


def test_the_frame_numbers_are_right_for_every_reference_length():
    """The normalisation's and the rate prior's frame numbers j = 1 ... T, kept per length:
    right for each of 77 lengths, most of them new to the process, more than the package
    keeps at once (so some are made again)."""
    for n in range(3, 80):
        obs, refm = _pair(25, n_ref=n)
        pe = ep.estimate_phase(
            torch.tensor(obs), torch.tensor(refm), alpha_x=2.0, tau=1.5, rate=1.7, rate_weight=0.5
        )
        t_star, _, cost = _reference_phase(obs, refm, "displacement", True, 1.7, 0.5)
        assert int(pe.t_star) == t_star, n
        # the normalised costs as _cost_tol, plus the prior's log of j / (rate T'), a few ulp
        np.testing.assert_allclose(
            pe.cost.numpy(), cost, rtol=0, atol=_cost_tol(obs, refm) * np.abs(cost).max()
        )


def test_dtw_distance_rejects_ranks_it_does_not_take_by_name():
    with pytest.raises(ValueError, match=r"a must have shape \(\.\.\., Ta, D\)"):
        ep.dtw_distance(torch.zeros(3), torch.zeros(4, 3))
    with pytest.raises(ValueError, match=r"b must have shape \(\.\.\., Tb, D\)"):
        ep.dtw_distance(torch.zeros(4, 3), torch.zeros(3))
    eight = torch.zeros((1,) * 6 + (3, 2))  # 8 dims: one more than the 7 documented
    with pytest.raises(ValueError, match=r"a must have shape"):
        ep.dtw_distance(eight, torch.zeros(3, 2))
    with pytest.raises(ValueError, match=r"b must have shape"):
        ep.dtw_distance(torch.zeros(3, 2), eight)


def test_the_last_row_and_its_extension_check_their_arguments_by_name():
    """dtw_last_row takes dtw_distance's arguments (and its last entry is that distance
    squared); dtw_extend refuses rows and costs that do not fit, naming the argument."""
    g = np.random.default_rng(12)
    a, b = g.normal(size=(5, 2)), g.normal(size=(7, 2))
    row = phase.dtw_last_row(a, b)
    assert row.shape == (7,) and row.dtype == torch.float64
    # one more square root of the same sum (measured 0)
    assert float(row[-1].sqrt()) == pytest.approx(float(ep.dtw_distance(a, b)), rel=tol())
    with pytest.raises(ValueError, match=r"a must have shape \(\.\.\., Ta, D\)"):
        phase.dtw_last_row(torch.zeros(3), b)
    with pytest.raises(ValueError, match="same number of DoFs"):
        phase.dtw_last_row(a, torch.zeros(7, 3))
    with pytest.raises(ValueError, match="dtw_last_row overflowed float64"):
        phase.dtw_last_row(np.full((3, 2), 1e200), b)
    cost = np.zeros((2, 7))
    assert phase.dtw_extend(row, cost).shape == (7,)
    with pytest.raises(ValueError, match=r"row must have shape \(\.\.\., Tb\)"):
        phase.dtw_extend(row[0], cost)
    with pytest.raises(ValueError, match=r"cost must have shape \(\.\.\., k, Tb\)"):
        phase.dtw_extend(row, cost[0])
    with pytest.raises(ValueError, match=r"the same Tb reference frames, got row \(7,\) and cost"):
        phase.dtw_extend(row, np.zeros((2, 6)))
    with pytest.raises(ValueError, match=r"batch shapes of row \(3,\) and cost \(2,\)"):
        phase.dtw_extend(np.zeros((3, 7)), np.zeros((2, 1, 7)))
    with pytest.raises(ValueError, match="cost contains 1 NaN"):
        phase.dtw_extend(row, np.array([[0.0] * 6 + [math.nan]]))


@pytest.mark.parametrize("big", ["a", "b"])
def test_dtw_distance_that_overflows_says_so(big):
    huge = torch.full((3, 2), 1e200, dtype=torch.float64)
    small = torch.zeros(4, 2, dtype=torch.float64)
    a, b = (huge, small) if big == "a" else (small, huge)
    with pytest.raises(ValueError, match="overflowed float64: a and b reach 1e\\+200"):
        ep.dtw_distance(a, b)


@pytest.mark.parametrize(
    ("a_shape", "b_shape"),
    [((40, 6, 2), (8, 2)), ((70, 6, 2), (70, 8, 2)), ((2, 35, 6, 2), (2, 35, 8, 2))],
)
def test_the_compiled_loop_splits_any_batch_across_threads(a_shape, b_shape):
    """Batches with fewer pairs than two threads' worth (40: one thread), with a reference
    per item (not shared), and with two batch dimensions, on two threads."""
    g = np.random.default_rng(10)
    a, b = g.normal(size=a_shape), g.normal(size=b_shape)
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        got = ep.dtw_distance(torch.tensor(a), torch.tensor(b))
    finally:
        torch.set_num_threads(old)
    shape = np.broadcast_shapes(a_shape[:-2], b_shape[:-2])
    aa = np.broadcast_to(a, (*shape, *a_shape[-2:]))
    bb = np.broadcast_to(b, (*shape, *b_shape[-2:]))
    want = np.array([ref.dtw_distance(aa[i], bb[i]) for i in np.ndindex(shape)]).reshape(shape)
    rel = tol(torch.float64, size=a_shape[-2] + b_shape[-2] + 2)  # as the test above
    np.testing.assert_allclose(got.numpy(), want, rtol=rel)


def test_an_empty_or_one_frame_reference_is_refused_by_name():
    # eq 5's phase runs over (t* - 1) / (T - 1): a reference needs two frames
    for t in (0, 1):
        with pytest.raises(ValueError, match=r"reference must have at least 2 frames"):
            ep.estimate_phase(torch.zeros(5, 2), torch.zeros(t, 2))
    ep.estimate_phase(torch.zeros(5, 2), torch.zeros(2, 2))  # two frames are enough


_GOOD = np.zeros((5, 2))
_NAN = np.array([[0.0, 0.0], [np.nan, 0.0], [0.0, 0.0], [0.0, 0.0]])


@pytest.mark.parametrize(
    ("call", "bad", "error", "match"),
    [
        # each argument is refused under its own name, whole (anchored: not "XXaXX", not "A")
        ("dtw", "a", TypeError, r"^a must be a torch\.Tensor or numpy array, got str"),
        ("dtw", "b", TypeError, r"^b must be a torch\.Tensor or numpy array, got str"),
        ("dtw", "a", ValueError, r"^a contains 1 NaN or inf value\(s\)"),
        ("dtw", "b", ValueError, r"^b contains 1 NaN or inf value\(s\)"),
        ("phase", "observed", TypeError, r"^observed must be a torch\.Tensor or numpy array"),
        ("phase", "reference", TypeError, r"^reference must be a torch\.Tensor or numpy array"),
        ("phase", "observed", ValueError, r"^observed contains 1 NaN or inf value\(s\)"),
        ("phase", "reference", ValueError, r"^reference contains 1 NaN or inf value\(s\)"),
    ],
)
def test_a_non_numeric_or_non_finite_argument_is_refused_under_its_own_name(
    call, bad, error, match
):
    value = "frames" if error is TypeError else _NAN
    if call == "dtw":
        args = {"a": _GOOD, "b": _GOOD, bad: value}
        with pytest.raises(error, match=match):
            ep.dtw_distance(args["a"], args["b"])
    else:
        args = {"observed": _GOOD, "reference": _GOOD, bad: value}
        with pytest.raises(error, match=match):
            ep.estimate_phase(args["observed"], args["reference"])
