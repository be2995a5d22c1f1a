"""The evidence terms' algebra (eaip_torch/evidence.py) on the cases the model's default path
does not reach: information kept without its Lambda, shared and per-row noise, evidence from
a kept factor's parts, a batch searched in chunks, the forcing-space frames. Written to kill
the mutants that survived the engine's tests (see docs/mutation-report.md)."""

import math

import numpy as np
import pytest
import torch
from conftest import tol

import eaip_torch as ep
from eaip_torch import engine, evidence
from eaip_torch.strategy import KeptTables, PerCall


def _rows(seed, b=3, m=7, r=4):
    g = torch.Generator().manual_seed(seed)
    rows = torch.randn(b, m, r, dtype=torch.float64, generator=g)
    resid = torch.randn(b, m, dtype=torch.float64, generator=g)
    noise = 0.1 + torch.rand(m, dtype=torch.float64, generator=g)
    return rows, resid, noise


def _dense_log_evidence(rows, resid, noise):
    """log N(resid; 0, B B^T + diag(R)) per item, by numpy's dense solve and slogdet."""
    out = []
    for bi, ri in zip(rows.numpy(), resid.numpy(), strict=True):
        cov = bi @ bi.T + np.diag(np.broadcast_to(noise.numpy(), ri.shape))
        _, logdet = np.linalg.slogdet(cov)
        quad = ri @ np.linalg.solve(cov, ri)
        out.append(-0.5 * (quad + logdet + len(ri) * math.log(2 * math.pi)))
    return np.array(out)


def _close(got, want, tol):
    """max |got - want| <= tol max |want| (errors relative to the array's size)."""
    got, want = np.asarray(got), np.asarray(want)
    assert np.abs(got - want).max() <= tol * np.abs(want).max(), np.abs(got - want).max()


def test_information_per_row_and_shared_noise():
    """lam, eta, quad and log det R from their definitions, for per-row variances (m,) and
    for one shared 0-dim variance; log det R has one value per item (B,) with per-row noise."""
    rows, resid, noise = _rows(0)
    for nv in (noise, torch.tensor(0.37, dtype=torch.float64)):
        info = evidence.information(rows, resid, nv)
        r_inv = np.diag(1 / np.broadcast_to(nv.numpy(), (rows.shape[1],)))
        for i in range(rows.shape[0]):
            bi, ri = rows[i].numpy(), resid[i].numpy()
            # the same sums of m terms in another order (measured <= 3.9e-16 relative)
            t = tol(torch.float64, size=rows.shape[1])
            _close(info.lam[i].numpy(), bi.T @ r_inv @ bi, t)
            _close(info.eta[i].numpy(), bi.T @ r_inv @ ri, t)
            _close(float(info.quad[i]), ri @ r_inv @ ri, t)
        want = float(np.log(np.broadcast_to(nv.numpy(), (rows.shape[1],))).sum())
        logdet = torch.as_tensor(info.logdet)
        if nv.dim():
            assert logdet.shape == (rows.shape[0],)
        np.testing.assert_allclose(logdet.numpy(), want, rtol=t)  # m logs summed
        assert info.m == rows.shape[1]


def test_rows_added_to_a_running_sum_are_their_information():
    """add_rows(lam, eta, B, resid, 1 / sigma^2) is (lam + B^T B / sigma^2, eta + B^T resid /
    sigma^2), what `information` gives for a shared variance, as new tensors: the sum passed
    in is not changed."""
    rows, resid, _ = _rows(0)
    b, e = rows[0], resid[0]  # (m, r), (m,)
    r = b.shape[1]
    g = torch.Generator().manual_seed(5)
    lam0 = torch.randn(r, r, dtype=torch.float64, generator=g)
    lam0 = lam0 @ lam0.T
    eta0 = torch.randn(r, dtype=torch.float64, generator=g)
    keep = (lam0.clone(), eta0.clone())
    for nv in (1.0, 0.37):
        lam, eta = evidence.add_rows(lam0, eta0, b, e, 1.0 / nv)
        info = evidence.information(b, e, torch.tensor(nv, dtype=torch.float64))
        # sums of m products, and one addition to the running sum
        t = tol(torch.float64, size=b.shape[0] + 1)
        _close(lam.numpy(), (lam0 + info.lam).numpy(), t)
        _close(eta.numpy(), (eta0 + info.eta).numpy(), t)
    assert torch.equal(lam0, keep[0]) and torch.equal(eta0, keep[1])


@pytest.mark.parametrize("rho", [0.0, 0.6, -0.3])
def test_a_frame_whitened_on_the_one_before_is_the_last_row_of_the_frames_whitened(rho):
    """whiten_next(prev, x, rho), a stream's newest frame, is bit for bit the last row of
    whiten_frames of the two frames, rows (n, r) and residuals (n,) alike."""
    g = torch.Generator().manual_seed(3)
    for shape in ((4, 6), (4,)):
        prev, x = (torch.randn(shape, dtype=torch.float64, generator=g) for _ in range(2))
        want = evidence.whiten_frames(torch.stack([prev, x]), rho, 0)[1]
        assert torch.equal(evidence.whiten_next(prev, x, rho), want)


def test_rows_shared_by_a_batch_give_the_information_of_the_rows_repeated():
    """shared_information of one set of rows (m, r) against B residuals is information of the
    rows repeated per item: lam, eta, quad, log det R and m."""
    rows, resid, noise = _rows(1)
    one = rows[0]
    got = evidence.shared_information(evidence.shared_rows(one, noise), resid)
    want = evidence.information(one.expand_as(rows), resid, noise)
    # the same m-term sums in another order (measured <= 4e-16 relative)
    t = tol(torch.float64, size=rows.shape[1])
    for a, b in ((got.lam, want.lam), (got.eta, want.eta), (got.quad, want.quad)):
        _close(a.numpy(), b.numpy(), t)
    np.testing.assert_allclose(got.logdet.numpy(), want.logdet.numpy(), rtol=t)
    assert got.m == want.m == rows.shape[1]


def test_the_frames_log_det_is_the_noise_s_plus_the_ar1_correlation_s():
    """frames_logdet of T' frames of n DoFs: T' n log sigma^2 (a number or a 0-dim tensor) or
    the sum of per-row logs, plus (T' - 1) n log(1 - rho^2); frames_information carries it."""
    n_obs, n, rho = 5, 2, 0.5
    ar1 = (n_obs - 1) * n * math.log(1 - rho * rho)
    t = tol(torch.float64, size=n_obs * n)
    for nv in (0.37, torch.tensor(0.37, dtype=torch.float64)):
        got = float(evidence.frames_logdet(nv, rho, n_obs, n))
        assert got == pytest.approx(n_obs * n * math.log(0.37) + ar1, rel=t)
    rows, resid, noise = _rows(2, m=n_obs * n)
    info = evidence.frames_information(rows, resid, noise, n_obs, n, rho)
    want = evidence.frames_logdet(noise, rho, n_obs, n)
    np.testing.assert_allclose(info.logdet.numpy(), want.expand(rows.shape[0]).numpy(), rtol=t)
    assert float(evidence.frames_logdet(0.37, 0.0, n_obs, n)) == n_obs * n * math.log(0.37)


def test_log_evidence_is_the_dense_gaussian_from_any_parts_given():
    """log_evidence from the information alone, and from a caller that passes only
    log det C or only eta^T C^-1 eta (the rest is formed): the dense Gaussian each time."""
    rows, resid, noise = _rows(1)
    info = evidence.information(rows, resid, noise)
    want = _dense_log_evidence(rows, resid, noise)
    ll, chol = evidence.log_evidence(info)
    # against the dense slogdet / solve of B B^T + R (m x m): eps m cond (measured <= 4.8e-16
    # relative: margin > 1e3)
    noise_m = torch.diag(noise).expand(rows.shape[0], -1, -1)
    rel = tol(torch.float64, size=rows.shape[1], cond=rows @ rows.transpose(1, 2) + noise_m)
    np.testing.assert_allclose(ll.numpy(), want, rtol=rel)
    logdet_c = 2 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
    u = torch.linalg.solve_triangular(chol, info.eta.unsqueeze(-1), upper=False)
    q = u.squeeze(-1).square().sum(-1)
    for kw in ({"logdet_chol": logdet_c}, {"eta_cinv_eta": q}, {"chol": chol}):
        np.testing.assert_allclose(evidence.log_evidence(info, **kw)[0].numpy(), want, rtol=rel)
    # the posterior of eq 14 in information form: (I + Lambda)^-1 eta, of order r after m
    # rows (measured 8e-16 relative)
    z, _ = evidence.condition(info)
    eye = np.eye(rows.shape[-1])
    for i in range(rows.shape[0]):
        c = eye + info.lam[i].numpy()
        t = tol(torch.float64, size=rows.shape[1] + rows.shape[2], cond=c)
        _close(z[i].numpy(), np.linalg.solve(c, info.eta[i].numpy()), t)


def test_information_without_lambda_and_with_a_number_for_logdet_broadcasts_and_selects():
    """Information kept without its Lambda (a strategy keeps the factor instead), with
    log det R a number or a 0-dim tensor: expanding to candidates and selecting items keep
    that form and the values."""
    rows, resid, _ = _rows(2)
    shared = evidence.information(rows, resid, torch.tensor(0.5, dtype=torch.float64))
    assert torch.is_tensor(shared.logdet) and shared.logdet.dim() == 0
    for logdet in (shared.logdet, 3.25):
        info = evidence.Information(None, shared.eta, shared.quad, logdet, shared.m)
        ex = info.expand_candidates()
        assert ex.lam is None
        assert ex.eta.shape == (3, 1, 4) and ex.quad.shape == (3, 1)
        assert torch.equal(ex.eta[:, 0], shared.eta) and torch.equal(ex.quad[:, 0], shared.quad)
        assert float(torch.as_tensor(ex.logdet).reshape(-1)[0]) == float(logdet)
        sel = info.select(slice(1, 3))
        assert sel.lam is None and torch.equal(sel.eta, shared.eta[1:3])
        assert float(torch.as_tensor(sel.logdet)) == float(logdet)
        # a sum with information that has its Lambda: lam stays None, the rest adds
        total = info + shared
        assert total.lam is None and total.m == 2 * shared.m
        assert torch.equal(total.eta, 2 * shared.eta)
    # per-item log det R (B,): both follow the items
    per = evidence.information(rows, resid, _rows(2)[2])
    assert per.expand_candidates().logdet.shape == (3, 1)
    assert torch.equal(per.select(torch.tensor([2, 0])).logdet, per.logdet[[2, 0]])
    assert torch.equal(per.select(torch.tensor([2, 0])).lam, per.lam[[2, 0]])


@pytest.mark.parametrize("space", ["position", "forcing"])
def test_a_batch_searched_in_chunks_equals_one_pass(small_toy, space, monkeypatch):
    """A batch whose search takes two items at a time (as a batch too large for one pass is
    taken: engine.batch_chunk) gives the one-pass prediction, per call and with kept tables."""
    m = ep.EnvironmentAdaptiveIP([0, 1], obs_space=space, noise_var=1e-3)
    m.fit(small_toy.train, small_toy.train_env, lengths=small_toy.train_lengths)
    obs, _ = small_toy.observe(20)
    env = small_toy.test_env
    m.prediction_strategy = PerCall()
    want = m.predict(obs, env=env)
    chunks = []

    def two_at_a_time(*args):
        chunks.append(2)
        return 2

    monkeypatch.setattr(engine, "batch_chunk", two_at_a_time)
    for strat in (PerCall(), KeptTables()):
        m.prediction_strategy = strat
        got = m.predict(obs, env=env)
        assert torch.equal(got.t_star, want.t_star)
        scale = float(want.mean.abs().max())
        # the same sums over T' n rows in another grouping, solved with C = I + Lambda:
        # eps T' n cond(C) (measured <= 8e-16 relative: margin > 1e3)
        rel = tol(torch.float64, size=20 * 2, cond=float(want.precision_condition.max()))
        assert float((got.mean - want.mean).abs().max()) <= rel * scale
        assert float((got.std - want.std).abs().max()) <= rel * float(want.std.max())
    assert chunks  # the search took the chunked route


def test_frames_are_the_prior_s_observation_space(small_toy):
    obs, _ = small_toy.observe(20)
    for space, term in (
        ("position", evidence.position_frames),
        ("forcing", evidence.forcing_frames),
    ):
        m = ep.InteractionPrimitive([0, 1], obs_space=space, noise_var=1e-3)
        m.fit(small_toy.train, lengths=small_toy.train_lengths)
        z, _ = m.standardise_observed(obs)
        t_star = torch.full((z.shape[0],), 40)
        got, want = evidence.frames(m.prior, z, t_star), term(m.prior, z, t_star)
        assert torch.equal(got.eta, want.eta) and torch.equal(got.lam, want.lam)
        # and the two spaces are different rows (so the choice is visible)
        other = evidence.forcing_frames if space == "position" else evidence.position_frames
        assert not torch.allclose(other(m.prior, z, t_star).eta, want.eta)


def _toy_prediction(data):
    # explicit noise (a fast fit); the rollout from the start, whose rows positions_at_steps
    # gives (the continuation's are added by Prediction.positions_affine: test_present.py)
    m = ep.InteractionPrimitive(observed_dofs=[0], noise_var=1e-5, from_present=False)
    m.fit(data.train, data.train_env, lengths=data.train_lengths)
    return m.predict(data.test_raw[0][:30, [0]])


def test_positions_at_steps_take_dofs_as_any_integer_array(small_toy):
    """DoFs given as a list, an int32 tensor or a uint8 numpy array all index DoFs (a uint8
    array left uncast would be read as a mask): offset + rows z at the posterior mean is the
    prediction's own mean there (the DMP rollout against the gathered tables: measured 3.3e-16
    relative)."""
    from eaip_torch.conditioning import start_positions

    pred = _toy_prediction(small_toy)
    p = pred.prior
    steps = torch.tensor([3, 25, p.length - 1])
    want = ((pred.mean[steps] - p.loc) / p.scale)[:, [1, 0]]
    y0 = start_positions(pred)
    for dofs in ([1, 0], torch.tensor([1, 0], dtype=torch.int32), np.array([1, 0], np.uint8)):
        rows, offset = evidence.positions_at_steps(p, steps, dofs, y0)
        assert rows.shape == (3, 2, p.rank) and offset.shape == (1, 3, 2)
        got = offset[0] + (rows @ pred.latent_mean[0].unsqueeze(-1)).squeeze(-1)
        # the rollout's T steps against the tables (measured 3.3e-16 relative)
        _close(got.numpy(), want.numpy(), tol(torch.float64, size=p.length))


def test_via_points_noise_given_as_python_numbers_is_taken_in_float64(small_toy):
    """noise_var as a float (0.01, not representable in float32) or as a (K, n) list of
    floats: lam = B^T R^-1 B, eta = B^T R^-1 (v - offset) in float64 (a float32 noise would
    be off by 5e-9 to 2e-8 relative; measured <= 2.8e-16 here)."""
    from eaip_torch.conditioning import start_positions

    pred = _toy_prediction(small_toy)
    p = pred.prior
    steps = torch.tensor([10, 40])
    y0 = start_positions(pred)
    rows, offset = evidence.positions_at_steps(p, steps, [0, 1], y0)
    values = offset + 0.3  # (1, 2, 2)
    b = rows.reshape(4, -1).numpy()
    resid = (values - offset).reshape(4).numpy()
    per_point = [[0.01, 0.03], [0.07, 0.11]]
    for nv, r_diag in ((0.01, np.full(4, 0.01)), (per_point, np.array(per_point).ravel())):
        info = evidence.via_points(p, steps, [0, 1], values, y0, nv)
        t = tol(torch.float64, size=4)  # sums over 4 rows (measured <= 2.8e-16 relative)
        _close(info.lam[0].numpy(), b.T @ np.diag(1 / r_diag) @ b, t)
        _close(info.eta[0].numpy(), b.T @ (resid / r_diag), t)


@pytest.mark.parametrize("rho", [0.6, -0.3])
@pytest.mark.parametrize("n", [1, 2, 3, 6])
def test_the_ar1_whitening_and_its_log_det_against_the_dense_correlation(rho, n):
    """whiten_frames is W with W R W^T = I for the AR(1) correlation R = rho^|i - j| of n
    frames (along any axis), whiten_frames_adjoint is W^T, and ar1_logdet is log det R per
    DoF times the DoFs: by numpy's dense matrices, from one frame (nothing to whiten) on."""
    idx = np.arange(n)
    corr = rho ** np.abs(idx[:, None] - idx[None, :])
    eye = torch.eye(n, dtype=torch.float64)
    w = evidence.whiten_frames(eye, rho, 0).numpy()  # W applied to each column of I
    # products of n terms, the correlation's condition number at most (1 + |rho|)/(1 - |rho|)
    cond = (1 + abs(rho)) / (1 - abs(rho))
    t = tol(torch.float64, size=n, cond=cond)
    np.testing.assert_allclose(w @ corr @ w.T, np.eye(n), atol=t)
    wt = evidence.whiten_frames_adjoint(eye, rho, 0).numpy()
    np.testing.assert_allclose(wt, w.T, atol=t)
    # along another axis, with leading and trailing dimensions
    x = torch.randn(2, n, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(n))
    scale = float(x.abs().max())  # the tolerance above is relative to values of size 1
    want = np.einsum("ij,ajk->aik", w, x.numpy())
    np.testing.assert_allclose(evidence.whiten_frames(x, rho, 1).numpy(), want, atol=t * scale)
    want = np.einsum("ji,ajk->aik", w, x.numpy())
    np.testing.assert_allclose(
        evidence.whiten_frames_adjoint(x, rho, -2).numpy(), want, atol=t * scale
    )
    _, logdet = np.linalg.slogdet(corr)
    assert evidence.ar1_logdet(rho, n, 3) == pytest.approx(3 * logdet, abs=t)


def test_the_e_star_term_is_the_information_of_its_rows_at_the_prior_mean(small_toy):
    """evidence.environment (e* linearised at the prior mean) is the information of the rows
    J F, residual e* - h(mu) and noise of FittedPrior.env_rows (one solve of k rows: the same
    products in another order, eps k of the largest value)."""
    m = ep.EnvironmentAdaptiveIP(observed_dofs=[0, 1], noise_var=1e-3, env_noise_var=0.05)
    m.fit(small_toy.train, small_toy.train_env, lengths=small_toy.train_lengths)
    p = m.prior
    ez = p.check_env(small_toy.test_env, small_toy.test_env.shape[0])
    got = evidence.environment(p, ez)
    rows, resid, noise = p.env_rows(ez)
    want = evidence.information(rows, resid, noise)
    for f in ("lam", "eta", "quad", "logdet"):
        a, b = getattr(got, f), getattr(want, f)
        scale = max(float(torch.as_tensor(b).abs().max()), 1.0)
        assert float(torch.as_tensor(a - b).abs().max()) <= tol(size=p.env_dim) * scale, f
    assert got.m == want.m


def test_a_via_point_on_the_continued_future_pins_the_continued_mean(small_toy):
    """A prediction continued from the present (the default): a via-point of a partner's DoF
    a few steps after t*, where the free response from the present is still large, pins the
    continued mean there (its rows include the free response); the rows of the rollout from
    the start would miss it by that response."""
    m = ep.InteractionPrimitive(observed_dofs=[0, 1], noise_var=1e-3)
    m.fit(small_toy.train, lengths=small_toy.train_lengths)
    obs, _ = small_toy.observe(30)
    pred = m.predict(obs[0] + torch.tensor([8.0, -6.0], dtype=torch.float64))
    step = int(pred.t_star) + 3
    target = pred.mean[step, [0, 1]] + torch.tensor([5.0, 4.0], dtype=torch.float64)
    pinned = pred.condition(step, target, dofs=[0, 1], noise_var=1e-10)
    # the via-point's noise: 1e-5 of each DoF's spread, and the solve's rounding
    spread = m.prior.scale[[0, 1]]
    err = (pinned.mean[step, [0, 1]] - target).abs() / spread
    assert float(err.max()) < 1e-4, err
    free = (pred.mean[step, [0, 1]] - m.predict(obs[0]).mean[step, [0, 1]]).abs() / spread
    assert float(free.max()) > 1e-2  # the present moves the future there (so rows matter)
