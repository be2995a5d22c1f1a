"""The phase search and the future continued from the present (eaip_torch.present).

What is checked, against independent computations through the public API:
- ``predict(t_star=...)`` uses the phase given, and refuses one outside 2 ... T;
- the phase prior from the demonstrations' raw lengths: equal lengths put t* where the
  observation's own length says;
- the continued mean is the DMP of the posterior theta restarted at t* from the present
  state (the rollout's state plus the gap a line through the last frames gives), near the
  last frame;
- the band is that of the continued rollout: the affine map of ``positions_affine`` under
  the posterior covariance, and the moments of ``sample``;
- the robot's measured joints (``predict(robot=...)``) start the robot DoFs' future;
- via-points hold on the continued prediction;
- ``from_present=False`` is the paper's rollout from the start.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from conftest import tol

import eaip_torch as ep
from eaip_torch.present import window


def _demos(s=8, t=120, seed=0):
    """S smooth 3-DoF movements (2 observed, 1 robot) with a random amplitude and phase
    offset each: a small, well-conditioned problem whose truth is known."""
    g = torch.Generator().manual_seed(seed)
    u = torch.linspace(0, 1, t, dtype=torch.float64)
    a = 1 + 0.3 * torch.randn(s, 1, generator=g, dtype=torch.float64)
    b = 0.2 * torch.randn(s, 1, generator=g, dtype=torch.float64)
    x = a * torch.sin(math.pi * u) + b * u
    y = a * u**2 - b * torch.cos(2 * u)
    r = a * torch.sin(0.5 * math.pi * u) * 2 + b
    return torch.stack([x, y, r], -1) * 100.0  # (S, T, 3)


@pytest.fixture(scope="module")
def fitted():
    demos = _demos()
    test = _demos(s=1, seed=7)[0]
    lengths = torch.full((demos.shape[0],), float(demos.shape[1]))
    m = ep.InteractionPrimitive(observed_dofs=[0, 1], noise_var=0.05).fit(demos, lengths=lengths)
    return m, test


@pytest.mark.numeric
def test_a_known_phase_is_used_and_a_bad_one_refused(fitted):
    m, test = fitted
    obs = test[:40, :2]
    p = m.predict(obs, t_star=55)
    assert int(p.t_star) == 55
    pb = m.predict(torch.stack([obs, obs]), t_star=torch.tensor([40, 60]))
    assert pb.t_star.tolist() == [40, 60]
    one = m.predict(obs, t_star=40).mean
    # batched and single products round differently: the latent solve (cond(C)) and ~T
    # steps of the rollout, at the trajectory's scale (measured 1.4e-16 of it)
    atol = tol(size=m.length, cond=float(pb.precision_condition.max())) * float(one.abs().max())
    assert torch.allclose(pb.mean[0], one, rtol=0, atol=atol)
    for bad in (1, m.length + 1, 40.5, [40, 41, 42]):
        with pytest.raises(ValueError, match="t_star"):
            m.predict(obs, t_star=bad)


def test_a_known_phase_takes_every_whole_frame_of_2_to_t_and_nothing_else(fitted):
    """The edges of what ``t_star`` takes: 2 and T themselves, a whole float, one value for
    a whole batch; refused by name: NaN and inf, a (B, 1) or (1, 1) array, a length other
    than 1 or B, bools and complex numbers (TypeError), and a string."""
    m, test = fitted
    obs = test[:40, :2]
    two = torch.stack([obs, obs])
    for ok in (2, m.length, 40.0, np.int64(40), torch.tensor(40)):
        assert int(m.predict(obs, t_star=ok).t_star) == int(ok)
    assert m.predict(two, t_star=torch.tensor([41])).t_star.tolist() == [41, 41]
    for bad in (math.nan, math.inf, torch.tensor([[40], [41]]), torch.tensor([[40]])):
        with pytest.raises(ValueError, match="t_star"):
            m.predict(two if torch.is_tensor(bad) and bad.shape[0] == 2 else obs, t_star=bad)
    with pytest.raises(ValueError, match=r"t_star must be an int or have shape \(2,\)"):
        m.predict(two, t_star=torch.tensor([40, 41, 42]))
    for bad in (True, torch.tensor(40 + 0j), "40"):
        with pytest.raises(TypeError, match="t_star"):
            m.predict(obs, t_star=bad)


def test_a_bad_start_is_refused_by_name(fitted):
    """``start`` is (N,) or (B, N) positions: NaN, the wrong N and a 3-D array are refused,
    each naming start and what it got; a stream's NaN start too."""
    m, test = fitted
    obs = test[:40, :2]
    n = m.n_dofs
    for bad, says in (
        (torch.full((n,), math.nan, dtype=torch.float64), "start contains"),
        (torch.zeros(n + 1, dtype=torch.float64), r"start must have shape \(3,\)"),
        (torch.zeros(1, 1, n, dtype=torch.float64), r"start must have shape .*got \(1, 1, 3\)"),
    ):
        with pytest.raises(ValueError, match=says):
            m.predict(obs, start=bad)
    with pytest.raises(ValueError, match="start contains"):  # a stream's, at its start
        ep.StreamingPredictor(m, start=torch.full((n,), math.nan, dtype=torch.float64))


def test_equal_raw_lengths_put_t_star_where_the_observation_ends(fitted):
    """All demonstrations took T raw frames, so T' frames of a new one end on reference
    frame T' (the phase prior is sharp); the global search finds it."""
    m, test = fitted
    for n in (12, 40, 90):
        assert int(m.predict(test[:n, :2]).t_star) == n


def test_without_lengths_the_search_runs_over_the_whole_range(fitted):
    """No raw lengths: no phase prior; the evidence alone over 2 ... T still finds the phase
    of an observation drawn from the demonstrations' own family to within a few frames."""
    _m0, test = fitted
    m = ep.InteractionPrimitive(observed_dofs=[0, 1], noise_var=0.05).fit(_demos())
    assert m.prior.rate_prior is None
    assert m.prior.admissible_range(40) == (2, m.length)
    assert abs(int(m.predict(test[:40, :2]).t_star) - 40) <= 6


@pytest.mark.numeric
def test_the_future_is_the_dmp_restarted_from_the_present(fitted):
    """The continued mean is the posterior rollout from the start until t*, then the DMP of
    the same theta restarted at t* from the present state: the rollout's own state there plus
    the gap, read off a least-squares line (numpy's polyfit here) through the last frames'
    gaps to the rollout."""
    m, test = fitted
    n = 40
    obs = test[:n, :2]
    p = m.predict(obs)
    ts = int(p.t_star)
    t = m.length
    theta = p.theta  # (N, M + 1), original units
    v0 = m.start_vel_mean * m.scale
    y0 = torch.cat([obs[0], (m.start_mean * m.scale + m.loc)[2:]])
    full = m.dmp.rollout(theta, y0, v0, length=t)
    w = int(window(m.prior, n, torch.tensor([ts])))
    idx = torch.arange(n, dtype=torch.float64) * (ts - 1) / (n - 1)
    at = idx[n - w :]
    lo = at.floor().long().clamp(max=t - 2)
    fr = (at - lo)[:, None]
    model_pos = full[lo, :2] * (1 - fr) + full[lo + 1, :2] * fr  # at the placed frames
    gap = (obs[n - w :] - model_pos).numpy()
    ds = (ts - 1) / ((n - 1) * (t - 1))  # normalised time per frame
    u = (np.arange(w) - (w - 1)) * ds
    fit = [np.polyfit(u, gap[:, j], 1) for j in range(2)]  # (slope, value at u = 0)
    gap_v = torch.tensor([f[0] for f in fit], dtype=torch.float64)
    gap_y = torch.tensor([f[1] for f in fit], dtype=torch.float64)
    # eq 1 is time invariant: the restart is the full rollout plus the free response
    p0, p1, _ = m.dmp.rollout_operator(t)
    lag = torch.arange(t - ts + 1)
    expect = full[ts - 1 :, :2] + p0[lag, None] * gap_y + p1[lag, None] * gap_v
    got = p.mean[ts - 1 :, :2]
    # ~T rounding steps of the rollout and the W gaps, through the line fit's conditioning
    # (cond of its W x 2 design), at the trajectory's scale (measured 1.6e-15 of it)
    cond_fit = float(np.linalg.cond(np.vander(u, 2)))
    atol = tol(size=t + w, cond=cond_fit) * float(full.abs().max())
    assert torch.allclose(got, expect, rtol=0, atol=atol)
    # before the present, the posterior rollout as in the paper
    assert torch.allclose(p.mean[: ts - 1], full[: ts - 1], rtol=0, atol=atol)
    # and the present is near the last frame (the line through the frames' gaps passes
    # within their scatter: this movement is smooth, so well within 1% of its range)
    assert (p.mean[ts - 1, :2] - obs[-1]).abs().max() < 0.01 * float(test.abs().max())


@pytest.mark.numeric
def test_the_band_is_that_of_the_continued_rollout(fitted):
    m, test = fitted
    p = m.predict(test[:40, :2], robot=test[39, 2:])
    t = m.length
    offset, rows = p.positions_affine(list(range(t)))  # (1, T, N), (1, T, N, r)
    # the latent posterior's factor X (P = X X^T) from the prediction's own posterior over
    # theta, whose factor is F X (F = d theta / d z in original units): X by least squares
    post = p.posterior
    f = m.prior.theta_factor * m.prior.theta_scale[:, None]
    x = torch.linalg.lstsq(f, post.factor).solution
    var = (rows[0] @ x).square().sum(-1)
    # these demonstrations are a two-parameter family, so F is of rank 2 to rounding (cond
    # 1e14) and X is lost along its null directions; but the rows, J F, vanish along those by
    # the same factor, so the variance two ways differs by eps (d + r) of the band's squared
    # size, from which the noise is taken (measured 2.4e-4 of it; pinv, which truncates those
    # directions, errs by 3.5e-5 of the band)
    r = rows.shape[-1]
    band_var = p.std.square() - m.prior.noise_var * m.scale**2
    atol = tol(size=f.shape[0] + r) * float(p.std.max()) ** 2
    assert torch.allclose(band_var, var, rtol=0, atol=atol)
    at_mean = offset[0] + rows[0] @ p.latent_mean[0]
    # the affine map's r terms and the rollout's T steps (measured 2.7e-16 of the mean)
    assert torch.allclose(at_mean, p.mean, rtol=0, atol=tol(size=t + r) * float(p.mean.abs().max()))
    # at the present the measured robot DoF's latent spread is 0 (to eps r of its prior
    # variance there; measured 0), and the observed DoFs' is below that of the rollout from
    # the start
    m.from_present = False
    try:
        start = m.predict(test[:40, :2])
    finally:
        m.from_present = True
    assert float(p.band(False)[39, 2]) ** 2 <= tol(size=r) * float(start.band(False)[39, 2]) ** 2
    floor = (m.prior.noise_var * m.scale**2).sqrt()
    assert torch.allclose(p.std[39, 2], floor[2], rtol=tol(size=r), atol=0)
    assert (p.std[39, :2] < start.std[39, :2]).all()
    # samples: their spread is the band's latent part. The sample std of n draws has a
    # relative standard error of 1 / sqrt(2 (n - 1)) (1.1% here); every entry within six
    # of them (measured 2.0)
    n = 4000
    g = torch.Generator().manual_seed(0)
    sd = p.sample(n, generator=g).std(0)
    latent = var.sqrt()
    big = latent > 0.05 * float(latent.max())
    assert ((sd[big] / latent[big]) - 1).abs().max() < 6 / math.sqrt(2 * (n - 1))


@pytest.mark.numeric
def test_the_robots_measured_joint_starts_its_future(fitted):
    m, test = fitted
    q = test[39, 2:] + 5.0
    p = m.predict(test[:40, :2], robot=q)
    ts = int(p.t_star)
    # the rollout's ~T steps at the trajectory's scale (measured 6.8e-17 of it, and 0)
    atol = tol(size=m.length) * float(p.mean.abs().max())
    assert torch.allclose(p.mean[ts - 1, 2:], q, rtol=0, atol=atol)
    free = m.predict(test[:40, :2])
    assert torch.allclose(p.mean[: ts - 1], free.mean[: ts - 1], rtol=0, atol=atol)
    with pytest.raises(ValueError, match="robot must have shape"):
        m.predict(test[:40, :2], robot=torch.zeros(2))


@pytest.mark.parametrize("from_present", [True, False])
def test_the_robots_measured_joint_starts_its_future_in_predict_and_the_stream(
    fitted, from_present
):
    """Given the robot's measured joints, predict and the stream both start its future
    there, whether or not the observed DoFs continue from the present (from_present): the
    robot's state is a measurement the user gave, not a setting."""
    m0, test = fitted
    m = ep.InteractionPrimitive(**{**m0.config, "from_present": from_present})
    m.load_state_dict(m0.state_dict())
    q = test[39, 2:] + 5.0
    sp = ep.StreamingPredictor(m)
    for k in range(40):
        sp.observe(test[k, :2], robot=test[k, 2:] if k < 39 else q)
    for p in (m.predict(test[:40, :2], robot=q), sp.predict()):
        ts = int(p.t_star)
        atol = tol(size=m.length) * float(p.mean.abs().max())
        assert torch.allclose(p.mean[ts - 1, 2:], q, rtol=0, atol=atol)


def test_a_dropped_robot_message_keeps_the_robots_present_but_a_stale_one_does_not(fitted):
    """A frame without the robot's state (a message lost at 30 Hz) used to drop the robot
    DoFs' continuation: the predicted robot jumped back to the posterior rollout. The latest
    state given stands for the present while it lies within the frames the present is read
    from; one given only at frame 0 does not stand for frame 39."""
    m, test = fitted
    q = test[38, 2:] + 5.0
    sp = ep.StreamingPredictor(m)
    for k in range(40):  # the state at frame 38 is the last one given
        sp.observe(test[k, :2], robot=(test[k, 2:] if k < 38 else q) if k < 39 else None)
    p = sp.predict()
    atol = tol(size=m.length) * float(p.mean.abs().max())
    assert torch.allclose(p.mean[int(p.t_star) - 1, 2:], q, rtol=0, atol=atol)
    # a state at frame 0 only is the robot's start, as start= would give it, and no present
    stale, started = ep.StreamingPredictor(m), ep.StreamingPredictor(m, start=[*test[0, :2], *q])
    for k in range(40):
        stale.observe(test[k, :2], robot=q if k == 0 else None)
        started.observe(test[k, :2])
    a, b = stale.predict(), started.predict()
    torch.testing.assert_close(a.mean, b.mean, rtol=0, atol=atol)


def test_a_start_given_does_not_move_the_present_of_the_observed_dofs(fitted):
    """predict(start=...) rolls the mean out from the start given, and the observed DoFs'
    continuation must be from there too: it was anchored at their first frame instead, so a
    start 15 px off the first frame moved the present by 4 px (27% of the offset) on the toy.
    The present is where the frames say the partner is now: a start offset moves it by the
    rollout's curvature over the present's window alone."""
    m, test = fitted
    obs = test[:40, :2]
    base = m.predict(obs, start=test[0])
    ts = int(base.t_star)
    for dx in (1.0, 5.0):
        start = test[0].clone()
        start[:2] += dx
        p = m.predict(obs, start=start)
        assert int(p.t_star) == ts
        moved = (p.mean[ts - 1, :2] - base.mean[ts - 1, :2]).abs().max()
        assert float(moved) < 0.01 * dx  # (measured 0.06% of it; 8.5% when anchored wrong)


def test_the_band_with_and_without_the_robots_state_is_each_its_own(fitted):
    """The band's terms are kept per (T', t*) and per the DoFs the present continues: with
    the robot's state the robot DoF is continued too, so the band with it and the band
    without it (same frames, same t*) differ there, in either order of the calls."""
    m, test = fitted
    obs, q = test[:40, :2], test[39, 2:]
    for first_robot in (True, False):
        m.clear_cache()
        calls = [("robot", q), ("free", None)]
        if not first_robot:
            calls.reverse()
        bands = {}
        for name, robot in calls:
            p = m.predict(obs) if robot is None else m.predict(obs, robot=robot)
            bands[name] = p.std
        assert bands["robot"].shape == bands["free"].shape
        assert bool(torch.isfinite(bands["robot"]).all() and torch.isfinite(bands["free"]).all())
        ts = int(m.predict(obs).t_star)
        # after t*, the robot DoF continues from its measured joint: a narrower band there
        assert bool((bands["robot"][ts:, 2] < bands["free"][ts:, 2]).any())


def test_via_points_hold_on_the_continued_prediction(fitted):
    m, test = fitted
    p = m.predict(test[:40, :2], robot=test[39, 2:])
    c = p.condition([80, -1], torch.tensor([[150.0], [120.0]]), noise_var=1e-10)
    # Prediction.condition's documented promise, not rounding: the mean within about 1e-3 of
    # the DoF's spread at noise_var 1e-6, as the via-point's noise std, so 1e-5 at 1e-10
    # (measured 7.8e-6); ten times for its "about" (the prior mean is 33 and 88 off)
    want = torch.tensor([150.0, 120.0], dtype=torch.float64)
    assert torch.allclose(c.mean[[80, -1], 2], want, rtol=0, atol=1e-4 * float(m.scale[2]))
    # the observed DoFs still continue from the present: near the last frame (the via-points
    # move the posterior, and the line through the last frames' gaps with it, a little)
    assert (c.mean[39, :2] - test[39, :2]).abs().max() < 0.02 * float(test.abs().max())


@pytest.mark.numeric
def test_from_present_false_is_the_papers_rollout(fitted):
    m, test = fitted
    m2 = ep.InteractionPrimitive(**{**m.config, "from_present": False})
    m2.load_state_dict(m.state_dict())
    obs = test[:40, :2]
    p = m2.predict(obs)
    v0 = m2.start_vel_mean * m2.scale
    roll = m2.dmp.rollout(
        p.theta, torch.cat([obs[0], (m2.start_mean * m2.scale + m2.loc)[2:]]), v0, length=m2.length
    )
    # the rollout's T steps and the mean map's p terms, from one theta (measured 1.9e-15)
    atol = tol(size=m2.length + m2.dmp.n_params) * float(roll.abs().max())
    assert torch.allclose(roll, p.mean, rtol=0, atol=atol)
    with pytest.raises(TypeError, match="from_present"):
        m2.from_present = 1


def test_a_stream_continues_from_its_last_frame(fitted):
    m, test = fitted
    s = ep.StreamingPredictor(m)
    for f in test[:40, :2]:
        s.observe(f)
    p = s.predict()
    ts = int(p.t_star)
    assert (p.mean[ts - 1, :2] - test[39, :2]).abs().max() < 0.01 * float(test.abs().max())
    m.from_present = False
    try:
        far = ep.StreamingPredictor(m)
        for f in test[:40, :2]:
            far.observe(f)
        away = (far.predict().mean[ts - 1, :2] - test[39, :2]).abs().max()
    finally:
        m.from_present = True
    assert (p.mean[ts - 1, :2] - test[39, :2]).abs().max() < away
