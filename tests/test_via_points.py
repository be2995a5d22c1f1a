"""Prediction.condition / condition_on / positions_affine / within_limits (issue 11)."""

import pytest
import torch
from conftest import tol

import eaip_torch as ep
from eaip_torch import evidence as ev
from eaip_torch.phase import dtw_distance


def _rel(p):
    """A (conditioned) prediction formed two ways, relative to its size: sums over at most
    T N rows solved with its C = I + Lambda, eps T N cond(C) with the margin; a tight via
    point's rows make cond(C) large."""
    return tol(
        torch.float64,
        size=p.mean.shape[-2] * p.mean.shape[-1],
        cond=float(p.precision_condition.max()),
    )


def _atol(p, x=None):
    """_rel(p) of the size of x (by default p's mean)."""
    return _rel(p) * float((p.mean if x is None else x).abs().max())


def _fit(data, cls=ep.InteractionPrimitive, observed=(0,), **kw):
    kw.setdefault("noise_var", 1e-5)  # explicit: issue 14 changes the default
    m = cls(observed_dofs=list(observed), **kw)
    return m.fit(data.train, data.train_env, lengths=data.train_lengths)


def _predict(m, data, i=0, n_obs=30):
    obs = data.test_raw[i][:n_obs, list(m.observed_dofs)]
    env = data.test_env[i] if m.uses_env else None
    return m.predict(obs, env=env)


def _batch(m, data, items=(0, 1, 2), n_obs=30):
    obs = torch.stack([data.test_raw[i][:n_obs, list(m.observed_dofs)] for i in items])
    env = data.test_env[list(items)] if m.uses_env else None
    return m.predict(obs, env=env)


def test_tight_via_point_is_hit_and_the_band_shrinks(small_toy):
    m = _fit(small_toy)
    pred = _predict(m, small_toy)
    step, value = 60, small_toy.test[0, 60, 1]  # the true height of the test movement there
    out = pred.condition(step, [value])
    assert abs(float(out.mean[step, 1] - value)) <= 1e-3 * float(m.scale[1])
    assert float(out.std[step, 1]) <= 0.05 * float(pred.std[step, 1])
    # the prediction it came from is unchanged (a Prediction never changes)
    again = float(_predict(m, small_toy).mean[step, 1])
    assert float(pred.mean[step, 1]) == pytest.approx(again, abs=_atol(pred))
    assert abs(float(pred.mean[step, 1] - value)) > 10 * abs(float(out.mean[step, 1] - value))
    # far from the via-point the band is (nearly) what it was: a modelling claim, not rounding
    # (the via-point's pull fades with distance along the trajectory; within 20% here)
    assert float(out.std[5, 1]) == pytest.approx(float(pred.std[5, 1]), rel=0.2)


def test_goal_via_negative_step(small_toy):
    m = _fit(small_toy)
    pred = _predict(m, small_toy)
    t = m.length
    goal = small_toy.test[0, -1]  # both DoFs' true end
    a = pred.condition(-1, goal, dofs=[0, 1])
    b = pred.condition([t - 1], goal[None], dofs=[0, 1])
    torch.testing.assert_close(a.mean, b.mean, rtol=0, atol=_atol(b))
    assert (a.mean[-1] - goal).abs().max() <= 1e-3 * m.scale.min()


@pytest.mark.parametrize(
    "cls,obs_space",
    [(ep.InteractionPrimitive, "position"), (ep.EnvironmentAdaptiveIP, "forcing")],
)
def test_sequential_equals_joint(small_toy, cls, obs_space):
    """With the partner's frames (and e*) in either observation space."""
    m = _fit(small_toy, cls, obs_space=obs_space)
    pred = _predict(m, small_toy)
    v = small_toy.test[0]
    seq = pred.condition([40], v[[40], 1:]).condition([80, -1], v[[80, -1], 1:], noise_var=1e-4)
    # one joint term: rows at all three steps, noise per point
    y0 = (pred.mean[0] - m.loc) / m.scale
    z = ((v[[40, 80, -1], 1:] - m.loc[1]) / m.scale[1])[None]
    noise = torch.tensor([[1e-6], [1e-4], [1e-4]], dtype=torch.float64)
    info = ev.via_points(m.prior, torch.tensor([40, 80, m.length - 1]), [1], z, y0[None], noise)
    joint = pred.condition_on(info)
    # in two steps or at once: the worse conditioned of the two's bounds
    rel = max(_rel(seq), _rel(joint))
    for a, b in [(seq.mean, joint.mean), (seq.std, joint.std)]:
        torch.testing.assert_close(a, b, rtol=0, atol=rel * float(b.abs().max()))
    want = joint.posterior.mean
    torch.testing.assert_close(seq.posterior.mean, want, rtol=0, atol=rel * float(want.abs().max()))


def test_batched_equals_single(small_toy):
    m = _fit(small_toy, ep.EnvironmentAdaptiveIP)
    items = (0, 1, 2)
    batch = _batch(m, small_toy, items)
    vals = small_toy.test[list(items)][:, [30, 70], 1:]  # (B, K, n)
    out = batch.condition([30, 70], vals)
    for k, i in enumerate(items):
        one = _predict(m, small_toy, i).condition([30, 70], vals[k])
        torch.testing.assert_close(out.mean[k], one.mean, rtol=0, atol=_atol(one))
        torch.testing.assert_close(out.std[k], one.std, rtol=0, atol=_atol(one, one.std))


def test_positions_affine_is_the_map_condition_uses(small_toy):
    m = _fit(small_toy, observed=(0,))
    pred = _predict(m, small_toy)
    steps = [0, 25, -1]
    offset, rows = pred.positions_affine(steps)
    assert offset.shape == (1, 3, 2) and rows.shape == (1, 3, 2, m.prior.rank)
    at_mean = offset + (rows @ pred.latent_mean[:, None, :, None]).squeeze(-1)
    torch.testing.assert_close(at_mean[0], pred.mean[[0, 25, -1]], rtol=0, atol=_atol(pred))
    assert float(rows[0, 0].abs().max()) == 0  # the start is fixed
    # a term built on the map in original units == condition()
    v = torch.tensor([150.0], dtype=torch.float64)
    r1 = rows[:, 1, 1:2]  # (1, 1, r): DoF 1 at step 25
    info = ev.information(r1, v - offset[:, 1, 1:2], 1e-6 * m.scale[1:2] ** 2)
    torch.testing.assert_close(
        pred.condition_on(info).mean,
        pred.condition(25, v).mean,
        rtol=0,
        atol=_atol(pred.condition(25, v)),
    )


def test_held_out_via_point_lowers_the_toy_dtw(toy):
    """A true via-point (the height of each held-out test movement at the middle of its
    time-aligned trajectory) makes the X-only IP's prediction closer to the truth."""
    m = _fit(toy, observed=(0,))
    items = range(toy.test.shape[0])
    pred = _batch(m, toy, items, n_obs=50)
    mid = toy.test.shape[1] // 2
    via = pred.condition(mid, toy.test[:, mid, 1:])
    before = dtw_distance(pred.mean, toy.test).mean()
    after = dtw_distance(via.mean, toy.test).mean()
    assert float(after) < 0.8 * float(before)


def test_within_limits_conditions_rather_than_clamps(small_toy):
    m = _fit(small_toy)
    pred = _predict(m, small_toy)
    top = float(pred.mean[:, 1].max()) - 15.0
    out, rep = pred.within_limits([-1e9], [top])
    assert rep.converged == [True] and rep.all_converged and rep.iterations[0] >= 1
    assert rep.breach_before[0] == pytest.approx(15.0, abs=_atol(pred))
    assert rep.breach_after[0] == 0.0
    assert float(out.mean[:, 1].max()) <= top
    # a smooth movement of the model, not a clamped copy: no plateau at the limit
    assert int((out.mean[:, 1] > top - 1e-3).sum()) <= 2
    assert rep.pinned[0] and all(d == 1 for _, d, _ in rep.pinned[0])
    # nothing breaches: nothing changes
    same, rep2 = pred.within_limits([-1e9], [1e9])
    assert rep2.iterations == [0] and torch.equal(same.mean, pred.mean)
    # a start outside the limits is reported, never moved
    low = float(pred.mean[0, 1]) + 1.0
    out3, rep3 = pred.within_limits([low], [1e9])
    assert rep3.start_outside == [[1]] and rep3.converged == [False]
    assert float(out3.mean[0, 1]) == pytest.approx(float(pred.mean[0, 1]), abs=_atol(out3))


def test_within_limits_batched(small_toy):
    m = _fit(small_toy)
    batch = _batch(m, small_toy, (0, 1))
    top = float(batch.mean[..., 1].amax()) - 10.0
    out, rep = batch.within_limits([-1e9], [top])
    assert len(rep.converged) == 2 and out.mean.shape == batch.mean.shape
    assert float(out.mean[..., 1].max()) <= top
    one, _ = _predict(m, small_toy, 1).within_limits([-1e9], [top])
    torch.testing.assert_close(out.mean[1], one.mean, rtol=0, atol=_atol(one))


# --- bad input: a ValueError naming the argument and the expected shape -------------------------
BAD = [
    (dict(steps=[120], values=[[1.0]]), "steps must lie in -120 ... 119"),
    (dict(steps=[-121], values=[[1.0]]), "steps must lie in"),
    (dict(steps=[0], values=[[1.0]]), "steps includes step 0"),
    (dict(steps=[], values=torch.zeros(0, 1)), r"steps must name at least one step \(K >= 1\)"),
    (dict(steps=[10], values=[[float("nan")]]), r"values contains 1 NaN or inf.*\(1, 1\)"),
    (dict(steps=[10], values=[[float("inf")]]), r"values contains 1 NaN or inf"),
    (dict(steps=[10, 20], values=[[1.0]]), r"values must have shape \(2, 1\)"),
    (dict(steps=[10], values=[[1.0, 2.0]]), r"values must have shape \(1, 1\)"),
    (dict(steps=[10], values=[[1.0]], dofs=[2]), r"dofs must lie in 0 \.\.\. 1.*got \[2\]"),
    (dict(steps=[10], values=[[1.0]], dofs=[-1]), r"dofs must lie in 0 \.\.\. 1"),
    (dict(steps=[10], values=[[1.0]], noise_var=0.0), "noise_var must be a finite number > 0"),
    (dict(steps=[10], values=[[[1.0]]]), r"values must have shape \(1, 1\).*single prediction"),
]


@pytest.mark.parametrize("kwargs,match", BAD)
def test_bad_inputs(small_toy, kwargs, match):
    pred = _predict(_fit(small_toy), small_toy)
    with pytest.raises(ValueError, match=match):
        pred.condition(**kwargs)


def test_bad_inputs_batched_and_typed(small_toy):
    m = _fit(small_toy)
    batch = _batch(m, small_toy, (0, 1))
    with pytest.raises(ValueError, match=r"values must have shape \(2, 1, 1\).*unbatched"):
        batch.condition([10], [[1.0]])
    with pytest.raises(ValueError, match=r"values must have shape \(2, 1, 1\)"):
        batch.condition([10], torch.ones(3, 1, 1))
    # one DoF at an int step: its value may be a number, in condition and a stream's add_via
    single = _predict(m, small_toy)
    a, b = single.condition(10, 1.5), single.condition(10, [1.5])
    assert torch.equal(a.mean, b.mean)
    from eaip_torch.streaming import StreamingPredictor

    sp = StreamingPredictor(m)
    h = sp.add_via(10, 1.5)
    assert sp.via_points[h][2].tolist() == [[1.5]]
    # an int step with (B', n) values: the message names the shape given, (1, 1)
    with pytest.raises(ValueError, match=r"values must have shape \(2, 1, 1\).*got \(1, 1\)$"):
        batch.condition(10, [[1.0]])
    pred = _predict(m, small_toy)
    with pytest.raises(TypeError, match="steps must be an int or a sequence of ints"):
        pred.condition([1.5], [[1.0]])
    with pytest.raises(ValueError, match=r"dofs: every DoF \(2\) is observed"):
        _predict(_fit(small_toy, observed=(0, 1)), small_toy).condition([10], [[1.0]])
    with pytest.raises(ValueError, match=r"info must carry lam of shape \(\d+, \d+\)"):
        pred.condition_on(ev.Information(torch.eye(3), torch.zeros(3), torch.zeros(()), 0.0, 1))
    with pytest.raises(ValueError, match=r"upper must have shape \(1,\)"):
        pred.within_limits([0.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="lower must lie below upper"):
        pred.within_limits([2.0], [1.0])


def test_the_distance_of_one_value_is_its_squared_z_score_on_the_trajectorys_band(small_toy):
    """`via_distance` of one value is (v - mean)^2 over the trajectory's own variance there plus
    the via-point's noise (in the DoF's units): the chi-squared distance the warning reads."""
    m = _fit(small_toy)
    pred = _predict(m, small_toy)
    step, value, nv = 60, float(small_toy.test[0, 60, 1]), 1e-3
    sd = float(pred.band(noise=False)[step, 1])
    want = (value - float(pred.mean[step, 1])) ** 2 / (sd**2 + nv * float(m.scale[1]) ** 2)
    got = pred.via_distance(step, [value], noise_var=nv)
    assert got.shape == ()
    # Woodbury subtracts two terms that are larger than the distance by up to the ratio of
    # the trajectory's variance to the via-point's noise, over r-sized solves
    amplification = 1 + sd**2 / (nv * float(m.scale[1]) ** 2)
    assert float(got) == pytest.approx(want, rel=tol(size=m.prior.rank, cond=amplification))
    batch = _batch(m, small_toy)
    values = small_toy.test[[0, 1, 2], 60, 1:2]
    assert batch.via_distance(step, values, noise_var=nv).shape == (3,)


def test_values_the_prediction_cannot_meet_warn_once_and_its_own_do_not(small_toy):
    """Exact values beside the start the prediction fixes (the test movement's own heights
    near its start, where the band is nearly 0) bend the prediction: a warning names them and
    the way out, once per model. Values on the prediction's own mean at more points than the
    posterior has dimensions ask nothing of it: no warning."""
    import warnings

    m = _fit(small_toy)
    pred = _predict(m, small_toy)
    steps = list(range(1, m.prior.rank + 8))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        pred.condition(steps, pred.mean[steps, 1:2])
    truth = small_toy.test[0, steps, 1:2]
    far = r"^values: the \d+ via-point value\(s\) lie far.*noise_var"
    with pytest.warns(UserWarning, match=far):
        pred.condition(steps, truth)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once per model
        pred.condition(steps, truth)
