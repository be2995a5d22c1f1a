"""An idle start (eaip_torch.idle): frames of a partner who has not started to move yet are
found by the evidence and left out of the placement, so that they do not push the phase on."""

import pytest
import torch
from conftest import condition_number, tol

import eaip_torch as ep
from eaip_torch import engine, idle
from eaip_torch.evidence import ar1_logdet


def _rel(p) -> float:
    """A prediction formed two ways (batched or not, its t* searched or given), relative to its
    size: sums over at most T N rows solved with the posterior precision C, eps T N cond(C)
    with the margin."""
    size = p.mean.shape[-2] * p.mean.shape[-1]
    return tol(torch.float64, size=size, cond=float(p.precision_condition.max()))


def _fit(cls, data, **kw):
    m = cls(observed_dofs=[0, 1], **kw)
    return m.fit(data.train, data.train_env, lengths=data.train_lengths)


def _idle(frames: torch.Tensor, k: int, jitter: float = 0.0, seed: int = 0) -> torch.Tensor:
    """k frames of a partner waiting at the first frame of ``frames`` (T', n), then
    ``frames``; with Gaussian jitter of standard deviation ``jitter`` on the waiting frames."""
    gen = torch.Generator().manual_seed(seed)
    wait = frames[:1].expand(k, -1)
    wait = wait + jitter * torch.randn(wait.shape, generator=gen, dtype=frames.dtype)
    return torch.cat([wait, frames])


@pytest.fixture(scope="module")
def ip(small_toy):
    return _fit(ep.InteractionPrimitive, small_toy)


@pytest.mark.numeric
@pytest.mark.parametrize("k", [1, 7])
def test_idle_frames_and_the_rest_are_the_density_of_all_frames(ip, small_toy, k):
    """log evidence of the frames from k on + idle_log_density of the first k equals the dense
    Gaussian density of all T' frames placed with the first k on reference frame 0 and the rest
    spread evenly over 0 ... t* - 1, the movement starting at frame k (AR(1) frames)."""
    prior = ip.prior
    assert prior.frame_rho > 0.5  # the whitening's coupling across the join is exercised
    obs, _ = small_toy.observe(30)
    z = ip.standardise_observed(_idle(obs[0], k, jitter=2.0))[0].reshape(1, -1, 2)
    t_star = torch.tensor([40])
    got = engine.log_evidence_at(prior, z[:, k:], t_star) + idle.idle_log_density(
        prior, z[:, :k], z[:, k]
    )
    n_obs, n = z.shape[1], z.shape[2]
    rest = n_obs - k
    idx = torch.cat(
        [
            torch.zeros(k, dtype=torch.float64),
            torch.arange(rest, dtype=torch.float64) * (t_star - 1) / (rest - 1),
        ]
    )[None]
    rows, resid, noise = prior.position_rows(z, idx, z[:, k])
    cov = rows @ rows.transpose(-1, -2) + noise * torch.eye(rows.shape[1], dtype=rows.dtype)
    want = torch.distributions.MultivariateNormal(torch.zeros_like(resid), cov).log_prob(resid)
    want = want - 0.5 * ar1_logdet(prior.frame_rho, n_obs, n)  # the whitening's Jacobian
    # the dense route factors the (T' n)^2 covariance: eps (T' n) cond with the margin
    atol = tol(torch.float64, size=rows.shape[1], cond=condition_number(cov))
    atol *= float(want.abs().max())
    torch.testing.assert_close(got, want, rtol=0, atol=atol)


def test_a_partner_moving_from_the_first_frame_is_not_compared(ip, small_toy):
    obs, _ = small_toy.observe(40)
    z, _ = ip.standardise_observed(obs)
    assert idle.idle_frames(ip.prior, z) is None


@pytest.mark.parametrize("jitter", [0.0, 0.3])
def test_an_idle_start_leaves_the_prediction_as_without_it(ip, small_toy, jitter):
    """A partner who waits as long as the movement observed, then moves, every frame with the
    tracker's jitter (px): the phase and the prediction are those of the movement alone. (The
    waiting frames, placed along the movement, moved the mean by up to a quarter of its range
    on these items.)"""
    obs, _ = small_toy.observe(40)
    gen = torch.Generator().manual_seed(1)
    obs = obs + jitter * torch.randn(obs.shape, generator=gen, dtype=obs.dtype)
    for i in range(obs.shape[0]):
        clean = ip.predict(obs[i])
        waited = ip.predict(_idle(obs[i], 40, jitter, seed=i))
        spread = float((clean.mean.amax(0) - clean.mean.amin(0)).max())
        off = float((waited.mean - clean.mean).abs().max())
        if jitter == 0:  # the waiting frames repeat the first exactly: all of them go
            assert int(waited.t_star) == int(clean.t_star), i
            assert off <= _rel(clean) * float(clean.mean.abs().max()), i
        else:  # a frame or two of either may be taken for the other
            assert abs(int(waited.t_star) - int(clean.t_star)) <= 3, i
            assert off < 0.1 * spread, i


@pytest.mark.parametrize("kind", ["ip", "eaip"])
def test_a_batch_of_different_idle_starts_equals_its_items(small_toy, kind):
    cls = ep.EnvironmentAdaptiveIP if kind == "eaip" else ep.InteractionPrimitive
    m = _fit(cls, small_toy)
    obs, _ = small_toy.observe(40)
    items = torch.stack([obs[0, :36], _idle(obs[1, :26], 10), _idle(obs[2, :6], 30)])
    env = small_toy.test_env[:3] if kind == "eaip" else None
    robot = small_toy.test[:3, 20, 2:] if small_toy.test.shape[-1] > 2 else None
    batch = m.predict(items, env=env, robot=robot)
    for i in range(3):
        one = m.predict(
            items[i],
            env=None if env is None else env[i],
            robot=None if robot is None else robot[i],
        )
        assert int(batch.t_star[i]) == int(one.t_star)
        for got, want in ((batch.mean[i], one.mean), (batch.std[i], one.std)):
            atol = _rel(one) * float(want.abs().max())
            torch.testing.assert_close(got, want, rtol=0, atol=atol)


def test_without_the_evidence_nothing_is_left_out(small_toy):
    """phase_refine = 0 is the paper's open-end DTW (eq 5): no evidence to compare by."""
    m = _fit(ep.InteractionPrimitive, small_toy, phase_refine=0)
    obs, _ = small_toy.observe(20)
    z = m.standardise_observed(_idle(obs[0], 40))[0].reshape(1, -1, 2)
    assert idle.idle_frames(m.prior, z) is None


def test_demo_still_reach_is_the_least_any_demonstration_has_moved(ip, small_toy):
    """By frame t, every demonstration has moved at least demo_still_reach[t] (squared) from
    its start at some frame up to t, and one has moved no more: a loop over demonstrations."""
    z = ((small_toy.train - ip.loc) / ip.scale)[..., [0, 1]]
    want = torch.full((z.shape[1],), float("inf"), dtype=torch.float64)
    for demo in z:
        far = torch.tensor(0.0, dtype=torch.float64)
        for t in range(z.shape[1]):
            far = torch.maximum(far, (demo[t] - demo[0]).square().sum())
            want[t] = torch.minimum(want[t], far)
    torch.testing.assert_close(ip.demo_still_reach, want, rtol=0, atol=0)
    assert torch.equal(ip.prior.still_reach, ip.demo_still_reach)


def test_a_state_without_the_demonstrations_reach_uses_their_mean(ip, small_toy):
    """A state of a version before the idle start loads, and measures a wait against the
    demonstrations' mean instead."""
    sd = ip.state_dict()
    sd["demo_still_reach"] = torch.empty(0, dtype=torch.float64)
    old = ep.InteractionPrimitive.from_config(ip.config)
    old.load_state_dict(sd)
    ref = old.prior.reference[:, [0, 1]]
    want = (ref - ref[:1]).square().sum(-1).cummax(0).values
    assert torch.equal(old.prior.still_reach, want)
    obs, _ = small_toy.observe(20)
    assert old.predict(_idle(obs[0], 40)).mean.isfinite().all()


def test_a_known_phase_is_kept_and_the_wait_still_left_out(ip, small_toy):
    obs, _ = small_toy.observe(40)
    clean = ip.predict(obs[0], t_star=35)
    waited = ip.predict(_idle(obs[0], 40), t_star=35)
    assert int(waited.t_star) == 35
    off = float((waited.mean - clean.mean).abs().max())
    assert off <= _rel(clean) * float(clean.mean.abs().max())


@pytest.mark.parametrize("frames", [3, 4, 9, 50])
def test_jitter_var_is_the_median_of_squared_second_differences(frames):
    """The lower median (torch.median's) of the squared second differences over frames and
    DoFs, over 6 times chi-squared(1)'s median, for an odd and an even count of them."""
    gen = torch.Generator().manual_seed(frames)
    z = torch.randn(3, frames, 2, dtype=torch.float64, generator=gen)
    d2 = torch.diff(z, n=2, dim=1).square().flatten(1)
    want = d2.median(-1).values / (6.0 * 0.454936)
    assert torch.equal(idle.jitter_var(z), want)


def test_a_slow_partner_is_not_a_waiting_one(ip, small_toy):
    """A partner at half the demonstrations' pace stays near its start longer than any
    demonstration did at the typical pace, but not at its own: no wait is compared."""
    from eaip_torch.dmp import resample

    typical = idle.typical_rate(ip.prior)
    slower = 0
    for raw in small_toy.test_raw:
        slow = resample(raw[:, :2], 2 * raw.shape[0])[:80]
        z = ip.standardise_observed(slow)[0].reshape(1, -1, 2)
        count, j = idle.leading_still(ip.prior, z)
        slower += bool(count > j * typical + 1)
        assert idle.candidate_waits(ip.prior, z) is None
    assert slower >= len(small_toy.test_raw) // 2  # the typical pace alone would compare
