"""Routes through the prediction engine (eaip_torch/engine.py) that the default prediction
does not take: an explicit start state, the t* estimate alone (the learner's), a stream's
one-frame rows, and observations that reach the reference's last frame. Each is held to the
default route or to a reference built from the public DMP operators. Written to kill the
mutants that survived the engine's tests (see docs/mutation-report.md)."""

import numpy as np
import pytest
import torch

import eaip_torch as ep
from eaip_torch import engine


def _fit(cls, data, **kw):
    m = cls(observed_dofs=[0, 1], noise_var=1e-3, **kw)
    if cls is ep.EnvironmentAdaptiveIP:
        return m.fit(data.train, data.train_env, lengths=data.train_lengths)
    return m.fit(data.train, lengths=data.train_lengths)


def _default_start(m, obs):
    """The documented default start, in original units: the observed DoFs at their first
    frame, the others at the demonstrations' mean start."""
    start = (m.prior.start_mean * m.prior.scale + m.prior.loc).expand(obs.shape[0], -1).clone()
    start[:, [0, 1]] = obs[:, 0]
    return start


@pytest.mark.parametrize("cls", [ep.InteractionPrimitive, ep.EnvironmentAdaptiveIP])
def test_an_explicit_start_equal_to_the_default_gives_the_default_prediction(small_toy, cls):
    m = _fit(cls, small_toy)
    obs, _ = small_toy.observe(25)
    env = small_toy.test_env if cls is ep.EnvironmentAdaptiveIP else None
    want = m.predict(obs, env=env)
    start = _default_start(m, obs)
    scale = float(want.mean.abs().max())
    # two products of the same tables: measured 0
    got = m.predict(obs, env=env, start=start)
    assert float((got.mean - want.mean).abs().max()) <= 1e-14 * scale
    one = m.predict(obs[1], env=None if env is None else env[1], start=start[1])
    assert float((one.mean - want.mean[1]).abs().max()) <= 1e-14 * scale
    # a start moved by delta moves each DoF's rollout by p0(t) delta (the response to the
    # start position: the rollout is linear in it), the same for every item
    delta = torch.tensor([0.3, -0.2, 0.5, 0.1], dtype=torch.float64)[: m.n_dofs]
    moved = m.predict(obs, env=env, start=start + delta)
    p0, _, _ = m.dmp.rollout_operator(m.length)
    shift = p0[:, None] * delta  # (T, N) in original units
    for i in range(obs.shape[0]):
        np.testing.assert_allclose(
            # measured 1.3e-16 relative to the mean's size
            (moved.mean[i] - want.mean[i]).numpy(),
            shift.numpy(),
            rtol=0,
            atol=1e-15 * scale,
        )


def test_a_bad_start_is_refused_by_name(small_toy):
    m = _fit(ep.InteractionPrimitive, small_toy)
    obs, _ = small_toy.observe(25)
    n = m.n_dofs
    for bad in (torch.zeros(n + 1), torch.zeros(3, n), torch.zeros(1, 1, n), torch.zeros(())):
        with pytest.raises(ValueError, match="start must have shape"):
            m.predict(obs, start=bad)
    with pytest.raises(ValueError, match="start"):
        m.predict(obs, start=torch.full((n,), float("nan")))


@pytest.mark.parametrize("cls", [ep.InteractionPrimitive, ep.EnvironmentAdaptiveIP])
@pytest.mark.parametrize("refine", [0.25, 0.0])
def test_the_t_star_estimate_alone_is_the_one_predict_chooses(small_toy, cls, refine):
    m = _fit(cls, small_toy, phase_refine=refine)
    env = small_toy.test_env if cls is ep.EnvironmentAdaptiveIP else None
    for n_obs in (12, 40):
        obs, _ = small_toy.observe(n_obs)
        z, _ = m.standardise_observed(obs)
        got = engine.estimate_t_star(m.prior, z, env)
        assert torch.equal(got, m.predict(obs, env=env).t_star)


def test_a_stream_s_one_frame_rows_are_the_batch_rows_at_that_frame(small_toy):
    """position_rows_at_frame (a stream's update) against position_rows at the same
    reference frame, for frames away from the start (so the start-state term counts)."""
    m = _fit(ep.InteractionPrimitive, small_toy)
    prior = m.prior
    obs, _ = small_toy.observe(30)
    z, _ = m.standardise_observed(obs)
    y0 = z[0, 0]
    for k in (0, 7, prior.length - 1):
        frame = z[0, min(k, 29)]
        rows, resid, noise = prior.position_rows_at_frame(frame, k, y0)
        idx = torch.tensor([[float(k)]], dtype=torch.float64)
        b_rows, b_resid, b_noise = prior.position_rows(frame[None, None], idx, y0[None])
        torch.testing.assert_close(rows, b_rows[0], rtol=0, atol=0)
        # the same three terms, gathered or interpolated with weights (1, 0): measured 0
        torch.testing.assert_close(resid, b_resid[0], rtol=0, atol=1e-15)
        assert float(noise) == float(b_noise) == m.noise_var


def test_forcing_rows_reach_the_reference_s_last_frame(small_toy):
    """t* = T places the last observed frame on the reference's last frame (index T - 1):
    its forcing row is phi~(x_T) F there, not an extrapolation or a neighbour's row."""
    m = _fit(ep.InteractionPrimitive, small_toy, obs_space="forcing")
    prior = m.prior
    t = prior.length
    # T' = T frames on 1 ... T: integer reference indices (the rows do not depend on the
    # frames' values, only on where they are placed)
    z = torch.randn(1, t, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    rows, _, _ = prior.forcing_rows(z, torch.tensor([t]))
    phi = m.dmp.basis_tilde(m.dmp.canonical(m.dmp.time_grid(t, dtype=torch.float64)))
    p = m.dmp.n_params
    for dof in (0, 1):
        f = prior.theta_factor[dof * p : (dof + 1) * p]  # (P, r)
        want = phi @ f  # (T, r): every reference frame's row
        got = rows[0].reshape(t, 2, -1)[:, dof]
        # integer indices: the interpolation weights are exactly (1, 0), measured 0
        torch.testing.assert_close(got, want, rtol=0, atol=1e-15 * float(want.abs().max()))


def test_forcing_rows_use_the_model_s_savgol_window(small_toy):
    """Eq 11's f* of the observed frames, from Savitzky-Golay derivatives over the window the
    model was given (scipy's filter as the reference), per unit of normalised time."""
    import reference as ref

    m = _fit(ep.InteractionPrimitive, small_toy, obs_space="forcing", savgol_window=7)
    prior, t, n_obs = m.prior, m.length, 30
    z = torch.cumsum(
        torch.randn(1, n_obs, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(1)),
        dim=1,
    )
    # t* = T': frame k on reference index k exactly, one reference frame per observed frame
    _, resid, _ = prior.forcing_rows(z, torch.tensor([n_obs]))
    fstar = resid[0].reshape(n_obs, 2) + prior.frc_mu[[0, 1], :n_obs].T
    d1, d2 = ref.savgol_derivatives(z[0].numpy(), 1.0 / (t - 1), 7)
    a, b, tau = m.dmp.alpha_y, m.dmp.beta_y, m.dmp.tau
    want = d2 / tau**2 + a * b * z[0].numpy() + a * d1 / tau
    # measured 1.4e-15 relative to the largest value (the default window instead: 1.45)
    np.testing.assert_allclose(fstar.numpy(), want, rtol=0, atol=1.4e-14 * np.abs(want).max())
