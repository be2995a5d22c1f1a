import math

import numpy as np
import pytest
import torch
from conftest import condition_number, eq14_tol, frames_noise_matrix, tol

import eaip_torch as ep
from eaip_torch.streaming import StreamingPredictor


def _fit(cls, data, **kw):
    m = cls(observed_dofs=kw.pop("observed_dofs", [0, 1]), **kw)
    return m.fit(data.train, data.train_env, lengths=data.train_lengths)


def _arm_demos(s=8, t=80, n_human=3, n_robot=4, seed=0):
    """Smooth synthetic demonstrations: human and robot DoFs share a random phase offset and
    scale with the environment value, so the robot is predictable from both."""
    rng = np.random.default_rng(seed)
    u = np.linspace(0.0, 1.0, t)
    env = rng.uniform(0.7, 1.0, s)
    y = np.empty((s, t, n_human + n_robot))
    for i in range(s):
        warp = u + rng.uniform(-0.1, 0.1) * np.sin(np.pi * u) / np.pi
        for d in range(n_human + n_robot):
            y[i, :, d] = np.sin(np.pi * (0.5 + 0.3 * d) * warp + rng.normal(0, 0.2)) + (
                env[i] * (1 + d % 2) * warp**2
            )
    return torch.as_tensor(y), torch.as_tensor(env)[:, None]


def _stream(model, frames, env=None):
    sp = StreamingPredictor(model, env=env)
    placed, t_star = [], []
    for f in frames:
        assert sp.observe(f) is sp
        placed.append(float(sp.last_placement))
        t_star.append(int(sp.t_star))
    return sp, torch.tensor(placed, dtype=torch.float64), t_star


def _dense_posterior(model, frames, placed, env=None):
    """Eq 14 on theta with H built from the DMP rollout operator at the stream's placements,
    and eq14_tol of it (the relative tolerance of another form of this posterior)."""
    od = list(model.observed_dofs)
    z = (frames - model.loc[od]) / model.scale[od]
    n_obs, n, p = z.shape[0], len(od), model.dmp.n_params
    d = model.theta_mean.shape[0]
    p0, p1, rpos = model.dmp.rollout_operator(model.length)
    lo = placed.floor().long().clamp(max=model.length - 2)
    fr = (placed - lo).unsqueeze(-1)
    rows = rpos[lo] * (1 - fr) + rpos[lo + 1] * fr
    p0i = p0[lo] * (1 - fr[:, 0]) + p0[lo + 1] * fr[:, 0]
    p1i = p1[lo] * (1 - fr[:, 0]) + p1[lo + 1] * fr[:, 0]
    h = torch.zeros(n_obs, n, d, dtype=torch.float64)
    for j, dof in enumerate(od):
        h[:, j, dof * p : (dof + 1) * p] = rows
    y = z - p0i[:, None] * z[0] - p1i[:, None] * model.start_vel_mean[od]
    h, y = h.reshape(-1, d), y.reshape(-1)
    noise = frames_noise_matrix(model, n_obs, n)
    if env is not None:
        lik = model.env_likelihood
        h = torch.cat([h, lik.weight])
        y = torch.cat([y, (env - model.env_loc) / model.env_scale - lik.bias])
        noise = torch.block_diag(noise, torch.diag(lik.noise_var))
    cov = model.theta_factor @ model.theta_factor.T
    return ep.condition_gaussian(model.theta_mean, cov, h, y, noise), eq14_tol(cov, h, noise)


def _latent_rel(chol, n_rows: int) -> float:
    """The relative tolerance of a latent posterior (mean and factor) accumulated over n_rows
    rows in another order or way: sums of n_rows + r terms, solved with C = L L^T."""
    return tol(size=n_rows + chol.shape[-1], cond=condition_number(chol) ** 2)


def _rows(m, z, placed, start):
    """(rows, residual, noise (rows,)) of standardised frames z (B, T', n) placed at reference
    indices ``placed`` (B, T'), for a movement that started at ``start`` (B, n)."""
    rows, resid, noise = m.prior.position_rows(z, placed, start)
    return rows, resid, noise.expand(rows.shape[-2])


def _env_rows(m, env, theta0=None):
    """(rows (1, k, r), residual (1, k), noise (k,)) of one e* in original units, linearised
    at the prior mean or at theta0 (1, d)."""
    p = m.prior
    return p.env_rows(p.check_env(env, 1), theta0)


def _posterior_factor(m, chol):
    """The factor of p(theta | ...) in original units, Sigma = G G^T, of a latent posterior
    with precision factor chol (1, r, r): theta_factor L^-T, scaled as the prediction's."""
    inv_t = torch.linalg.solve_triangular(chol[0].T, torch.eye(chol.shape[-1]), upper=True)
    return (m.prior.theta_factor @ inv_t) * m.prior.theta_scale.unsqueeze(-1)


def _close_latent(pred, m, z_mean, chol, rel):
    """A prediction's latent posterior against (z_mean, chol) formed another way: the mean to
    rel, and the posterior factor of theta to rel cond(L) (L^-T amplifies L's error by up to
    its condition number; cond(L)^2 = cond(C), the prediction's precision_condition)."""
    _close(pred.latent_mean, z_mean, rel)
    amplified = rel * float(pred.precision_condition) ** 0.5
    _close(pred.posterior.factor, _posterior_factor(m, chol), amplified)


def _close(a, b, rel):
    """a and b agree to rel of b's size."""
    torch.testing.assert_close(a, b, rtol=0, atol=rel * float(b.abs().max()))


@pytest.mark.numeric
@pytest.mark.parametrize("kind", ["ip", "eaip"])
def test_stream_equals_batch_conditioning_at_the_same_placements(small_toy, kind):
    cls = ep.EnvironmentAdaptiveIP if kind == "eaip" else ep.InteractionPrimitive
    # the paper's rollout from the start (the continuation is tested in test_present.py)
    m = _fit(cls, small_toy, from_present=False)
    obs, _ = small_toy.observe(40)
    frames, env = obs[1], (small_toy.test_env[1] if kind == "eaip" else None)
    sp, placed, _ = _stream(m, frames, env)
    pred = sp.predict()
    assert placed[0] == 0 and bool((placed[1:] >= 0).all())
    assert bool((placed <= m.length - 1).all())

    # the latent posterior: condition_latent on every frame's rows at once
    z = (frames - m.loc) / m.scale
    rows, resid, noise = _rows(m, z[None], placed[None], z[:1])
    if kind == "eaip":
        er, eres, enoise = _env_rows(m, env)
        rows, resid = torch.cat([rows, er], 1), torch.cat([resid, eres], 1)
        noise = torch.cat([noise, enoise])
    z_mean, chol = ep.condition_latent(rows, resid, noise)
    # the stream's information added frame by frame, against all rows at once (measured
    # <= 1.5e-4 of the tolerance, the posterior factor <= 7.2e-6)
    rel = _latent_rel(chol, rows.shape[1])
    _close_latent(pred, m, z_mean, chol, rel)

    # the same posterior over theta, densely by eq 14, independent of the model's tables
    dense, t = _dense_posterior(m, frames, placed, env)
    theta = m.theta_mean + z_mean[0] @ m.theta_factor.T
    fac = m.theta_factor @ torch.linalg.solve_triangular(
        chol[0].T, torch.eye(chol.shape[-1]), upper=True
    )
    # eq 14 two ways: eps (d + m) cond(A) of the mean's and Sigma's size, plus the latent
    # posterior's rounding (each within 1% of it: EAIP_TEST_TOL_SCALE=0.01 passes)
    _close(theta, dense.mean, t + rel)
    _close(fac @ fac.T, dense.covariance, t + rel)

    # and the Prediction the stream hands out is the rollout of that posterior
    post = pred.posterior
    s = m.prior.theta_scale
    _close(post.mean, dense.mean * s + m.prior.theta_shift, t + rel)
    v0 = m.start_vel_mean * m.scale
    roll = m.dmp.rollout(pred.theta, frames[0], v0, length=m.length)
    # the rollout's T steps and the mean map's p terms, from one theta
    _close(roll, pred.mean, tol(size=m.length + m.dmp.n_params))
    t, n = m.length, m.n_dofs
    assert pred.mean.shape == (t, n) and pred.std.shape == (t, n)
    assert pred.sample(2).shape == (2, t, n)
    assert pred.t_star.shape == () and int(pred.t_star) == int(sp.t_star)
    expected_phase = math.exp(-m.dmp.alpha_x * m.dmp.tau * int(pred.t_star) / t)
    # exp of one product, rounded a few times (measured 0)
    assert float(pred.phase) == pytest.approx(expected_phase, rel=tol(size=4), abs=0)


@pytest.mark.numeric
def test_stream_on_many_dofs_with_partial_observation():
    demos, env = _arm_demos()
    m = ep.EnvironmentAdaptiveIP([0, 1, 2], n_basis=10).fit(demos, env)
    g = torch.Generator().manual_seed(1)
    frames = demos[2, :30, :3] + 0.01 * torch.randn(30, 3, generator=g, dtype=torch.float64)
    e = env[2] + 0.02
    sp, placed, _ = _stream(m, frames, e)
    dense, t = _dense_posterior(m, frames, placed, e)
    pred = sp.predict()
    theta = m.theta_mean + pred.latent_mean[0] @ m.theta_factor.T
    rel = tol(size=3 * frames.shape[0] + 1 + m.prior.rank, cond=float(pred.precision_condition))
    _close(theta, dense.mean, t + rel)  # as above (measured <= 2.5e-6 of it)
    assert sp.predict() is pred  # no new frame: the same result


@pytest.mark.numeric
@pytest.mark.parametrize(
    "features, rate_weight",
    [
        ("displacement", 0.0),
        ("position", 0.0),
        ("velocity", 0.0),
        ("displacement+velocity", 1.0),
    ],
)
def test_incremental_dtw_phase_equals_estimate_phase(small_toy, features, rate_weight):
    m = _fit(
        ep.InteractionPrimitive,
        small_toy,
        phase_features=features,
        phase_rate_weight=rate_weight,
        phase_refine=0.0,
    )
    obs, _ = small_toy.observe(60)
    frames = obs[0]
    z = (frames - m.loc) / m.scale
    ref = m.reference
    sp = StreamingPredictor(m)
    for k, f in enumerate(frames, 1):
        sp.observe(f)
        if k < 3 or (k - 3) % 7:
            continue
        pe = ep.estimate_phase(
            z[:k],
            ref,
            alpha_x=m.dmp.alpha_x,
            tau=m.dmp.tau,
            features=features,
            normalize=m.phase_normalize,
            rate=float(m.rate),
            rate_weight=rate_weight,
        )
        assert int(pe.t_star) == int(sp.t_star)
        # and the cost over the reference frames is the batch one: the DTW row's entries
        # are sums along a warping path of at most frames + T costs, added frame by frame or
        # at once, then normalised (measured 0)
        _close(sp.phase_cost, pe.cost, tol(size=k + m.length))
    # the model's own DTW phase (phase_refine=0) on all frames is the stream's
    assert int(m.predict(frames).t_star) == int(sp.t_star)


def _state(sp):
    """What a stream's state shows: its frames, phase and cost over the reference, and the
    prediction of the frames so far (its latent posterior mean and band)."""
    if sp.n_frames == 0:
        return (0, None, None, None, None)
    pred = sp.predict()
    return (sp.n_frames, int(sp.t_star), sp.phase_cost, pred.latent_mean, pred.std)


def _same_state(a, b):
    assert a[:2] == b[:2]
    for x, y in zip(a[2:], b[2:], strict=True):
        assert (x is None and y is None) or torch.equal(x, y)


@pytest.mark.parametrize(
    "bad, error, match",
    [
        ([float("nan"), 1.0], ValueError, r"frame contains NaN or inf.*\(2,\)"),
        ([1.0, float("inf")], ValueError, r"frame contains NaN or inf"),
        ([1.0, 2.0, 3.0], ValueError, r"frame must have shape \(2,\).*got shape \(3,\)"),
        ([[1.0, 2.0]], ValueError, r"frame must have shape \(2,\).*got shape \(1, 2\)"),
        (5.0, ValueError, r"frame must have shape \(2,\).*got shape \(\)"),
        ("12", TypeError, r"frame must be a torch.Tensor or numpy array, got str"),
        (None, TypeError, r"frame must be .*got NoneType"),
        ({"x": 1.0}, TypeError, r"frame must be .*got dict"),
        (np.array(["a", "b"]), TypeError, r"frame must be numeric"),
        (torch.tensor([True, False]), TypeError, r"frame must hold real numbers"),
    ],
)
def test_bad_frames_are_rejected_and_leave_the_state_unchanged(small_toy, bad, error, match):
    m = _fit(ep.EnvironmentAdaptiveIP, small_toy)
    obs, _ = small_toy.observe(20)
    frames, env = obs[0], small_toy.test_env[0]
    sp = StreamingPredictor(m, env=env)
    with pytest.raises(error, match=match):  # before any frame
        sp.observe(bad)
    assert sp.n_frames == 0 and sp.t_star is None
    for f in frames[:10]:
        sp.observe(f)
    before = _state(sp)
    first = sp.predict()
    with pytest.raises(error, match=match):
        sp.observe(bad)
    _same_state(before, _state(sp))
    assert sp.predict() is first
    for f in frames[10:]:
        sp.observe(f)
    clean, _, _ = _stream(m, frames, env)
    _same_state(_state(clean), _state(sp))
    assert torch.equal(clean.predict().mean, sp.predict().mean)


def test_reset_starts_a_new_movement(small_toy):
    m = _fit(ep.EnvironmentAdaptiveIP, small_toy)
    obs, _ = small_toy.observe(25)
    env = small_toy.test_env[0]
    sp, _, _ = _stream(m, obs[1], env)
    sp.reset()
    assert sp.n_frames == 0 and sp.t_star is None and sp.phase is None
    with pytest.raises(RuntimeError, match="observe"):
        sp.predict()
    for f in obs[0]:
        sp.observe(f)
    fresh, _, _ = _stream(m, obs[0], env)
    _same_state(_state(fresh), _state(sp))
    assert torch.equal(fresh.predict().mean, sp.predict().mean)
    assert torch.equal(fresh.predict().std, sp.predict().std)


def test_state_memory_is_flat_in_the_number_of_frames(small_toy):
    m = _fit(ep.InteractionPrimitive, small_toy)
    obs, _ = small_toy.observe(100)

    def state_bytes(sp):
        return sum(
            v.numel() * v.element_size()
            for v in vars(sp).values()
            if isinstance(v, torch.Tensor) and v is not sp.prior.ref_features
        )

    sp = StreamingPredictor(m)
    sizes = []
    for k, f in enumerate(obs[0].repeat(3, 1)):  # a stream longer than any demonstration
        sp.observe(f)
        if k + 1 in (10, 100, 3 * len(obs[0])):
            sizes.append(state_bytes(sp))
    assert sizes[0] == sizes[1] == sizes[2]
    assert sp.predict().mean.shape == (m.length, m.n_dofs)


def test_constructor_checks(small_toy):
    ea = _fit(ep.EnvironmentAdaptiveIP, small_toy)
    with pytest.raises(ValueError, match=r"env \(e\*\) is required"):
        StreamingPredictor(ea)
    with pytest.raises(ValueError, match=r"env must have shape \(1,\)"):
        StreamingPredictor(ea, env=[1.0, 2.0])
    with pytest.raises(TypeError, match="model must be an InteractionPrimitive"):
        StreamingPredictor("model")
    with pytest.raises(RuntimeError, match="not fitted"):
        StreamingPredictor(ep.InteractionPrimitive([0]))
    frc = _fit(ep.InteractionPrimitive, small_toy, obs_space="forcing")
    with pytest.raises(ValueError, match="obs_space='position'"):
        StreamingPredictor(frc)
    with pytest.raises(ValueError, match=r"start must have shape \(2,\)"):
        StreamingPredictor(ea, env=small_toy.test_env[0], start=[1.0, 2.0, 3.0])


@pytest.mark.numeric
def test_a_stream_predicts_from_its_first_frame(small_toy):
    """After one frame the stream's phase is t* = 1 and its prediction starts where that
    frame is (the prior conditioned on the start), band finite; after two, t* = 2. predict
    itself asks for at least 3 frames."""
    m = _fit(ep.InteractionPrimitive, small_toy)
    obs, _ = small_toy.observe(30)
    sp = StreamingPredictor(m)
    with pytest.raises(RuntimeError, match="needs a frame first"):
        sp.predict()
    for k in (1, 2):
        sp.observe(obs[0, k - 1])
        pred = sp.predict()
        assert int(pred.t_star) == k and bool(torch.isfinite(pred.std).all())
        # the start, standardised and back
        _close(pred.mean[0, list(m.observed_dofs)], obs[0, 0], tol(size=4))
    with pytest.raises(ValueError, match="at least 3 frames"):
        m.predict(obs[0, :2])


def test_start_positions_are_used(small_toy):
    m = _fit(ep.InteractionPrimitive, small_toy)
    obs, _ = small_toy.observe(30)
    start = small_toy.test[0, 0] + torch.tensor([5.0, -3.0], dtype=torch.float64)
    sp = StreamingPredictor(m, start=start)
    for f in obs[0]:
        sp.observe(f)
    pred = sp.predict()
    # the start, standardised and back (measured 2.1e-14 against 4.5e-12)
    _close(pred.mean[0], start, tol(size=4))


class _QuadraticEnv(ep.EnvironmentLikelihood):
    """e = c0 + c1 s + c2 s^2 with s = theta . u: a nonlinear h, so that env_iterations > 1
    relinearises (Gauss-Newton)."""

    def __init__(self):
        super().__init__()
        for name in ("u", "coef", "noise_var"):
            self.register_buffer(name, torch.empty(0, dtype=torch.float64))

    def fit(self, theta, env):
        theta, env = self.check_pairs(theta, env)
        u = (theta - theta.mean(0)).T @ (env[:, 0] - env[:, 0].mean())
        self.u = u / u.norm()
        s = theta @ self.u
        basis = torch.stack([torch.ones_like(s), s, s**2], -1)
        self.coef = torch.linalg.lstsq(basis, env).solution
        self.noise_var = torch.full((env.shape[1],), 0.05, dtype=torch.float64)
        return self

    def forward(self, theta):
        s = theta @ self.u
        return torch.stack([torch.ones_like(s), s, s**2], -1) @ self.coef


def _gauss_newton_rows(m, rows, resid, noise, env, iterations):
    """The iterated linearisation by hand, on concatenated rows and condition_latent."""
    er, eres, enoise = _env_rows(m, env)
    for i in range(iterations):
        z_mean, chol = ep.condition_latent(
            torch.cat([rows, er], 1), torch.cat([resid, eres], 1), torch.cat([noise, enoise])
        )
        if i + 1 < iterations:
            theta_hat = m.theta_mean + z_mean @ m.theta_factor.T
            er, eres, enoise = _env_rows(m, env, theta_hat)
    return z_mean, chol


@pytest.mark.numeric
def test_env_iterations_relinearise_in_stream_and_batch(small_toy):
    m = _fit(
        ep.EnvironmentAdaptiveIP,
        small_toy,
        env_likelihood=_QuadraticEnv(),
        env_iterations=3,
        phase_refine=0.0,
    )
    obs, _ = small_toy.observe(30)
    frames, env = obs[0], small_toy.test_env[0] + 20.0
    z = (frames - m.loc) / m.scale
    # stream: information form, at the stream's placements
    sp, placed, _ = _stream(m, frames, env)
    pred = sp.predict()
    rows, resid, noise = _rows(m, z[None], placed[None], z[:1])
    z_ref, chol_ref = _gauss_newton_rows(m, rows, resid, noise, env, 3)
    # three linearisations, each a latent posterior over the rows (measured <= 9.2e-6 of it)
    rel = 3 * _latent_rel(chol_ref, rows.shape[1] + 1)
    _close_latent(pred, m, z_ref, chol_ref, rel)
    once, _ = _gauss_newton_rows(m, rows, resid, noise, env, 1)
    # the iterations do something: the mean moves by far more than rounding
    assert float((once - z_ref).abs().max()) > 1e6 * rel * float(z_ref.abs().max())
    # batch predict: the same iterations at its own (evenly spread) placements
    batch = m.predict(frames, env)
    # (evenly: frame k at k (t* - 1) / (T' - 1))
    placed = m.prior.placement_indices(z.shape[0], batch.t_star[None])
    rows, resid, noise = _rows(m, z[None], placed, z[:1])
    z_ref, chol_ref = _gauss_newton_rows(m, rows, resid, noise, env, 3)
    _close(batch.latent_mean, z_ref, 3 * _latent_rel(chol_ref, rows.shape[1] + 1))  # as above


def test_a_reset_onto_a_refit_it_cannot_take_leaves_the_stream_as_it_was(small_toy):
    """A reset after a refit to fewer DoFs raised IndexError half-way, leaving the new fit's
    input range on the old movement (every later observe raised IndexError too). Now: with
    the default robot DoFs the stream takes the new fit; with robot_dofs that the new fit
    lacks, a ValueError names them and the stream goes on with its movement, as it was."""
    d = small_toy
    train = torch.as_tensor(d.train)
    three = torch.cat([train, 0.5 * train[..., 1:]], -1)  # a third DoF, robot's
    m = ep.InteractionPrimitive(observed_dofs=[0], noise_var=0.01)
    m.fit(three, lengths=d.train_lengths)
    test = torch.as_tensor(d.test[0])
    test3 = torch.cat([test, 0.5 * test[:, 1:]], -1)
    default, named = StreamingPredictor(m), StreamingPredictor(m, robot_dofs=[2])
    for k in range(10):
        default.observe(test3[k, :1], robot=test3[k, 1:])
        named.observe(test3[k, :1], robot=test3[k, 2:])
    before = named.predict().mean.clone()
    m.fit(train, lengths=d.train_lengths)  # two DoFs now
    default.reset()
    assert default.prior.n_dofs == 2
    default.observe(test[0, :1], robot=test[0, 1:])
    with pytest.raises(ValueError, match=r"^robot_dofs \[2\] do not exist in the model's fit"):
        named.reset()
    assert named.n_frames == 10 and torch.equal(named.predict().mean, before)
    named.observe(test3[10, :1], robot=test3[10, 2:])  # the movement goes on
    assert named.n_frames == 11


def test_a_stream_fed_by_one_thread_and_read_by_another(small_toy, monkeypatch):
    """The camera's thread observes, the controller's predicts. A predict that had read the
    stream's state when a frame came in used to store its answer after observe had cleared the
    kept one: every later predict returned that older frame's prediction until the next frame
    (5 px off on the toy). The stream's calls now take turns."""
    import threading

    from eaip_torch import engine

    model = _fit(ep.EnvironmentAdaptiveIP, small_toy)
    obs, _ = small_toy.observe(30)
    env = small_toy.test_env[0]
    s = StreamingPredictor(model, env=env)
    for k in range(20):
        s.observe(obs[0, k])
    real = engine.conditioned
    armed, entered, release = [True], threading.Event(), threading.Event()

    def paused(*args, **kwargs):  # the first call waits, halfway through the predict
        if armed[0]:
            armed[0] = False
            entered.set()
            release.wait(30)
        return real(*args, **kwargs)

    monkeypatch.setattr(engine, "conditioned", paused)
    reader = threading.Thread(target=s.predict)
    feeder = threading.Thread(target=s.observe, args=(obs[0, 20],))
    try:
        reader.start()
        assert entered.wait(30)
        feeder.start()
        feeder.join(0.5)  # the frame waits for the predict in progress
    finally:
        release.set()
        reader.join()
    feeder.join()
    fresh = _stream(model, obs[0, :21], env)[0]
    assert s.n_frames == 21
    assert torch.equal(s.predict().mean, fresh.predict().mean)


def test_placements_never_run_backwards_under_sensor_noise(small_toy):
    """Noisy frames make the open end of the DTW match jitter back and forth; a frame is
    placed at the end of its match or at the previous frame's placement, whichever is later,
    so the placements never decrease (a partner does not go back along the movement)."""
    m = _fit(ep.InteractionPrimitive, small_toy)
    obs, _ = small_toy.observe(60)
    frames = obs[0]
    spread = frames.amax(0) - frames.amin(0)
    gen = torch.Generator().manual_seed(0)
    noisy = frames + 0.02 * spread * torch.randn(frames.shape, generator=gen, dtype=frames.dtype)
    _, placed, t_star = _stream(m, noisy)
    ends = torch.tensor([0] + [t - 1 for t in t_star[1:]], dtype=torch.float64)
    assert bool((ends.diff() < 0).any())  # the match's end does fall back here
    assert bool((placed.diff() >= 0).all())
    assert torch.equal(placed, torch.cummax(ends, 0).values)
