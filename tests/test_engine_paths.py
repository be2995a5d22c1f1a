"""Routes through the prediction engine (eaip_torch/engine.py) that the default prediction
does not take: an explicit start state, the t* estimate alone (the learner's), a stream's
one-frame rows, and observations that reach the reference's last frame. Each is held to the
default route or to a reference built from the public DMP operators. Written to kill the
mutants that survived the engine's tests (see docs/mutation-report.md)."""

import copy
import itertools

import numpy as np
import pytest
import torch
from conftest import condition_number, fd_tol, module_scope, tol

import eaip_torch as ep
from eaip_torch import engine
from eaip_torch.strategy import KeptTables, PerCall

F64 = torch.float64


def _pred_tol(p, n_obs, n=2):
    """A prediction formed two ways, relative to its size: the frames' sums over T' n rows
    solved with C = I + Lambda (p's factor), eps T' n cond(C) with the margin."""
    return tol(F64, size=n_obs * n, cond=float(p.precision_condition.max()))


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
    # two products of the same tables, rolled out over T steps: eps T of the mean's size
    # (measured 0)
    atol = tol(F64, size=m.length) * scale
    got = m.predict(obs, env=env, start=start)
    assert float((got.mean - want.mean).abs().max()) <= atol
    one = m.predict(obs[1], env=None if env is None else env[1], start=start[1])
    assert float((one.mean - want.mean[1]).abs().max()) <= atol
    # a start moved by delta moves each DoF's rollout by p0(t) delta (the response to the
    # start position: the rollout is linear in it), the same for every item, up to the
    # present; from there the observed DoFs (both, here) continue from where the frames say
    # they are, whatever the start
    delta = torch.tensor([0.3, -0.2, 0.5, 0.1], dtype=torch.float64)[: m.n_dofs]
    moved = m.predict(obs, env=env, start=start + delta)
    p0, _, _ = m.dmp.rollout_operator(m.length)
    shift = p0[:, None] * delta  # (T, N) in original units
    for i in range(obs.shape[0]):
        now = int(moved.t_star[i]) - 1
        assert now == int(want.t_star[i]) - 1
        np.testing.assert_allclose(
            # the difference of two rollouts: eps T of the mean's size (measured 1.3e-16 of
            # it: margin > 2e4)
            (moved.mean[i, :now] - want.mean[i, :now]).numpy(),
            shift[:now].numpy(),
            rtol=0,
            atol=atol,
        )
        # at the present, the rollout's curvature over the present's window alone
        step = float((moved.mean[i, now] - want.mean[i, now]).abs().max())
        assert step < 0.01 * float(delta.abs().max())  # 1% of the start's largest move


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
        atol = tol(F64, size=3) * float(b_resid.abs().max())
        torch.testing.assert_close(resid, b_resid[0], rtol=0, atol=atol)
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
        # integer indices: the interpolation weights are exactly (1, 0); sums of P products,
        # eps P of their absolute values (measured 1.4e-14 absolute: margin > 1e3)
        atol = tol(F64, size=p) * float((phi.abs() @ f.abs()).max())
        torch.testing.assert_close(got, want, rtol=0, atol=atol)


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
    fstar = resid[0].reshape(n_obs, 2) + prior.forcing_mean[[0, 1], :n_obs].T
    d1, d2 = ref.savgol_derivatives(z[0].numpy(), 1.0 / (t - 1), 7)
    a, b, tau = m.dmp.alpha_y, m.dmp.beta_y, m.dmp.tau
    want = d2 / tau**2 + a * b * z[0].numpy() + a * d1 / tau
    # window sums of 7 terms of z over dt and dt^2 (eps 7 |z| / dt^k), with coefficients
    # from a cubic's least squares over 7 points (cond(V) of its Vandermonde matrix), the
    # terms of eq 11, and f* - mu added back (measured 1.3e-10 absolute, 1.4e-15 of the
    # largest value: margin > 1e3; the default window instead errs by 1.45 of it)
    dt, zmax = 1.0 / (t - 1), float(z.abs().max())
    terms = zmax * (1 / (dt * tau) ** 2 + a * b + a / (dt * tau))
    cond_v = np.linalg.cond(np.vander(np.arange(-3, 4), 4))
    atol = tol(F64, size=7, cond=cond_v) * terms + tol(F64) * float(prior.forcing_mean.abs().max())
    np.testing.assert_allclose(fstar.numpy(), want, rtol=0, atol=atol)


# --- held to dense references, one engine route at a time --------------------------------
# Written against the survivors of the engine's mutation run (scripts/mutation.py engine):
# the batched search's maps, the single search's placement, the band's two routes, the
# fitted state's replace, e* checks, the phase, and a float32 model.
def _dense_information(prior, dmp, y, c):
    """(rows (T' n, r) = H F, eta (r,), quad) of standardised frames y (T', n) placed on
    reference frames 1 ... c, built from the public DMP operator and the fitted theta prior
    (none of the prior's tables): frame k at reference index k (c - 1) / (T' - 1), linear
    between frames, the start-state response p0 y0 + p1 v0 taken off."""
    n_obs, n = y.shape
    t, p = prior.length, dmp.n_params
    p0, p1, rpos = dmp.rollout_operator(t)
    idx = torch.arange(n_obs, dtype=torch.float64) * (c - 1) / (n_obs - 1)
    lo = idx.floor().long().clamp(max=t - 2)
    fr = idx - lo

    def interp(a):
        w = fr.reshape(-1, *[1] * (a.dim() - 1))
        return a[lo] * (1 - w) + a[lo + 1] * w

    h, p0i, p1i = interp(rpos), interp(p0), interp(p1)
    dofs = list(prior.observed_dofs)
    rows = torch.stack([h @ prior.theta_factor[d * p : (d + 1) * p] for d in dofs], 1)
    mean = torch.stack([h @ prior.theta_mean[d * p : (d + 1) * p] for d in dofs], 1)
    resid = y - mean - p0i[:, None] * y[0] - p1i[:, None] * prior.start_vel_mean[dofs]
    rows = rows.reshape(n_obs * n, -1)
    noise = prior.noise_var
    return rows, rows.T @ resid.reshape(-1) / noise, float(resid.square().sum()) / noise


@pytest.fixture(scope=module_scope)
def ip(small_toy):
    return _fit(ep.InteractionPrimitive, small_toy)


@pytest.fixture(scope=module_scope)
def eaip(small_toy):
    return _fit(ep.EnvironmentAdaptiveIP, small_toy, env_noise_var=0.05)


def _frames(data, n_obs, b, seed=0):
    """b standardised-looking observations (b, T', 2): the test movements' first n_obs
    frames, jittered so that items differ."""
    obs, _ = data.observe(n_obs)
    g = torch.Generator().manual_seed(seed)
    reps = obs.repeat((b + obs.shape[0] - 1) // obs.shape[0], 1, 1)[:b]
    return reps + 0.5 * torch.randn(reps.shape, dtype=torch.float64, generator=g)


def test_the_single_search_at_candidates_up_to_the_last_frame_is_dense_eq_14(ip):
    """position_information_one (the single prediction's rows-free route, with placement) and
    position_information_rows (with candidate_rows), at candidates that reach t* = T (the
    last frame on the reference's last frame) and T - 1, against the dense rows."""
    prior, t = ip.prior, ip.length
    y = torch.randn(1, 30, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    cand = torch.tensor([[2.0, 57.0, t - 1.0, float(t)]], dtype=torch.float64)
    place = prior.placement(30, cand[0].long())
    eta1, quad1 = prior.position_information_one(y, cand, place)
    eta2, quad2 = prior.position_information_rows(y, *prior.candidate_rows(30, cand[0]))
    for j, c in enumerate(cand[0].tolist()):
        _, eta, quad = _dense_information(prior, ip.dmp, y[0], c)
        scale = float(eta.abs().max())
        # three orderings of the same sums over T' n rows: eps T' n (measured <= 9e-16 of the
        # largest entry, 2.9e-16 relative on quad: margin > 1e3)
        t_rows = tol(F64, size=30 * 2)
        for e, q in ((eta1, quad1), (eta2, quad2)):
            torch.testing.assert_close(e[0, j], eta, rtol=0, atol=t_rows * scale)
            assert float(q[0, j]) == pytest.approx(quad, rel=t_rows)


def test_the_batched_search_maps_give_each_item_its_dense_information(ip):
    """position_information_batch with batch_maps (the kept batch search): every item's eta,
    quad and eta_all^T C^-1 eta_all at its candidates, against the dense rows, with
    candidates that repeat within an item, are shared between items, reach T - 1 and T, and
    (second case) a batch whose candidates are all one value."""
    prior, t = ip.prior, ip.length
    n_obs = 20
    g = torch.Generator().manual_seed(5)
    r = prior.rank
    cases = [
        [[50.0, 50.0, 51.0, float(t)], [t - 1.0, 60.0, 50.0, 2.0], [float(t), t - 1.0, 3.0, 3.0]],
        [[40.0], [40.0]],
    ]
    for cand in cases:
        cand = torch.tensor(cand, dtype=torch.float64)
        b = cand.shape[0]
        y = torch.randn(b, n_obs, 2, dtype=torch.float64, generator=g)
        uniq = torch.unique(cand.long())
        c_inv = {}
        for v in uniq.tolist():
            a = torch.randn(r, r, dtype=torch.float64, generator=g)
            c_inv[v] = a @ a.T + torch.eye(r, dtype=torch.float64)
        e_eta = torch.randn(b, r, dtype=torch.float64, generator=g)

        def maps(u):
            return prior.batch_maps(n_obs, u, prior.placement(n_obs, u.long()))

        stacked = torch.stack([c_inv[v] for v in uniq.tolist()])
        eta, quad, q = prior.position_information_batch(y, cand, maps, (e_eta, stacked))
        for i in range(b):
            for j, c in enumerate(cand[i].tolist()):
                _, eta_d, quad_d = _dense_information(prior, ip.dmp, y[i], c)
                scale = float(eta_d.abs().max())
                # sums over T' n rows: eps T' n (measured <= 1.4e-15 of the largest entry);
                # the quad expands |y - prior - p0 y0|^2 into terms that cancel, so relative
                # to |y|^2 / sigma^2 (measured 1.7e-16 relative); eta_all^T C^-1 eta_all, a
                # quadratic form of order r, eps (T' n + r) cond(C^-1)
                t_rows = tol(F64, size=n_obs * 2)
                torch.testing.assert_close(eta[i, j], eta_d, rtol=0, atol=t_rows * scale)
                yy = float(y[i].square().sum()) / prior.noise_var
                assert float(quad[i, j]) == pytest.approx(quad_d, rel=t_rows * max(1, yy / quad_d))
                ea = eta_d + e_eta[i]
                rel = tol(F64, size=n_obs * 2 + r, cond=c_inv[int(c)])
                assert float(q[i, j]) == pytest.approx(float(ea @ c_inv[int(c)] @ ea), rel=rel)


def _reference_band(m, chol):
    """(B, T, N) std from the public DMP operator: var = g^T C^-1 g + sigma^2 scale^2 with
    g the rollout rows (H F, original units) of each step and DoF and C = chol chol^T."""
    prior, p = m.prior, m.dmp.n_params
    _, _, rpos = m.dmp.rollout_operator(m.length)
    c = chol @ chol.transpose(-1, -2)
    out = []
    for d in range(m.n_dofs):
        g = rpos @ prior.theta_factor[d * p : (d + 1) * p] * prior.scale[d]  # (T, r)
        sol = torch.linalg.solve(c, g.T.expand(c.shape[0], -1, -1))  # (B, r, T)
        var = (g.T * sol).sum(-2) + prior.noise_var * prior.scale[d] ** 2
        out.append(var.sqrt())
    return torch.stack(out, -1)


@pytest.mark.parametrize("b", [1, 2, 7, 8, 9])
def test_the_band_of_either_route_is_the_dense_band_with_its_gradient(ip, b):
    """std_band from precision factors (B, r, r), below and above the batch size where it
    takes the products-of-pairs route, with and without gradients: the dense band, and the
    dense band's gradient with respect to the factors."""
    prior = ip.prior
    r = prior.rank
    g = torch.Generator().manual_seed(10 + b)
    a = torch.randn(b, r, r, dtype=torch.float64, generator=g)
    chol = torch.linalg.cholesky(a @ a.transpose(-1, -2) + torch.eye(r, dtype=torch.float64))
    want = _reference_band(ip, chol)
    got = prior.std_band(chol)
    # a solve against a triangular inverse or the pairs' GEMM, of order r: eps r cond(C),
    # C = chol chol^T (measured <= 8.3e-16 relative: margin > 1e3)
    cond_c = condition_number(chol) ** 2
    torch.testing.assert_close(got, want, rtol=tol(F64, size=r, cond=cond_c), atol=0)
    w = torch.randn(want.shape, dtype=torch.float64, generator=g)
    leaf = chol.clone().requires_grad_(True)
    (prior.std_band(leaf) * w).sum().backward()
    ref_leaf = chol.clone().requires_grad_(True)
    (_reference_band(ip, ref_leaf) * w).sum().backward()
    # a factor is read as lower triangular: the gradients of its lower triangle, sums over
    # the T N steps and DoFs (measured <= 3.4e-15 of the largest entry: margin > 1e3)
    want_g = ref_leaf.grad.tril()
    atol = tol(F64, size=ip.length * ip.n_dofs, cond=cond_c) * float(want_g.abs().max())
    torch.testing.assert_close(leaf.grad.tril(), want_g, rtol=0, atol=atol)


def test_a_batch_band_is_each_item_s_band(ip, small_toy):
    """Predictions of a batch (per call, so the band is std_band of the batch's factors):
    each item's band is the one it gets alone, for B = 2 (the direct route) and 9 (pairs)."""
    per_call = ip.prior.replace(strategy=PerCall())
    for b in (2, 9):
        obs = _frames(small_toy, 25, b)
        z, _ = ip.standardise_observed(obs)
        _, chol, _, _, _, _ = engine.predict(per_call, z)
        band = per_call.std_band(chol)
        for i in range(b):
            one = per_call.std_band(chol[i : i + 1])
            # the same sums of order r, batched or not (measured <= 6.3e-16 relative)
            rel = tol(F64, size=per_call.rank, cond=condition_number(chol[i]) ** 2)
            torch.testing.assert_close(band[i], one[0], rtol=rel, atol=0)


def test_the_phase_is_eq_5_of_the_chosen_t_star(small_toy):
    """x* = exp(-alpha_x (t*/T) tau) (eq 5) of the t* chosen, in float64, with tau != 1 and a
    non-default alpha_x, with and without the t* search."""
    for refine in (0.25, 0.0):
        m = _fit(ep.InteractionPrimitive, small_toy, tau=1.7, alpha_x=3.0, phase_refine=refine)
        obs, _ = small_toy.observe(25)
        pred = m.predict(obs)
        assert pred.phase.dtype == torch.float64
        want = np.exp(-3.0 * (pred.t_star.numpy() / m.length) * 1.7)
        # exp of an argument up to alpha_x tau: eps (1 + alpha_x tau) relative (measured
        # 1.5e-16)
        np.testing.assert_allclose(pred.phase.numpy(), want, rtol=tol(F64, size=1 + 3 * 1.7))


def test_candidates_are_rounded_and_kept_in_2_to_t(ip):
    """candidates(t_dtw): phase_candidates values over t_dtw (1 -/+ phase_refine), rounded,
    clamped to 2 ... T (numpy's arithmetic as the reference). At 50 and 70 some products
    fall on a half (50 x 0.77 = 38.5): the grid is numpy's numbers on every CPU (torch's
    linspace kernels differ by an ulp from one CPU to another), so the ties round alike."""
    prior, t = ip.prior, ip.length
    t_dtw = torch.tensor([1.0, 2.0, 40.0, 50.0, 70.0, t - 3.0, float(t)], dtype=torch.float64)
    grid = np.linspace(0.75, 1.25, prior.phase_candidates)
    want = np.clip(np.round(t_dtw.numpy()[:, None] * grid), 2, t)
    assert (np.abs(t_dtw.numpy()[:, None] * grid % 1 - 0.5) == 0).any()  # ties are tried
    got = prior.candidates(t_dtw)
    assert got.shape == (7, prior.phase_candidates)
    np.testing.assert_array_equal(got.numpy(), want)


def test_a_float32_model_under_a_float64_default_predicts_as_under_float32(ip, eaip, small_toy):
    """A user who sets torch's default dtype to float64 and runs a float32 copy of the model
    (env and start given as float64): the predictions are float32 and the same numbers as
    under torch's float32 default, in a batch (the batched search, the band's pairs route)
    and alone, kept or per call. Every tensor the engine makes takes the model's dtype."""
    obs = _frames(small_toy, 25, 9)
    env = small_toy.test_env.repeat(2, 1)[:9]
    for model in (ip, eaip):
        m32 = copy.deepcopy(model).float()
        e = env if model is eaip else None
        start = torch.tensor([1.0, 2.0, -1.0, 0.5], dtype=torch.float64)[: m32.n_dofs]
        for keep in (True, False):
            m32.keep_tables = keep
            args = [(obs, e, None), (obs[0], None if e is None else e[0], None), (obs, e, start)]
            want = [m32.predict(o, env=v, start=s) for o, v, s in args]
            want = [(p.mean, p.std, p.phase) for p in want]
            default = torch.get_default_dtype()
            torch.set_default_dtype(torch.float64)
            try:
                m32.keep_tables = not keep
                m32.keep_tables = keep  # a fresh strategy: nothing kept from float32 runs
                got = [m32.predict(o, env=v, start=s) for o, v, s in args]
                got = [(p.mean, p.std, p.phase) for p in got]
            finally:
                torch.set_default_dtype(default)
            for g, w in zip(got, want, strict=True):
                for x, y in zip(g, w, strict=True):
                    assert x.dtype == torch.float32
                    torch.testing.assert_close(x, y, rtol=0, atol=0)


def test_env_of_a_wrong_shape_or_kind_is_refused_by_name(eaip, small_toy):
    """e* (k,) or (B, k) in a batch of B = 2: other shapes, NaN and non-numbers are refused
    with errors that name env; (k,) serves every item."""
    obs, _ = small_toy.observe(25)
    obs = obs[:2]
    k = eaip.env_loc.numel()
    for bad in (torch.zeros(1, 1, k), torch.zeros(3, k), torch.zeros(1, k), torch.zeros(2, k + 1)):
        with pytest.raises(ValueError, match=r"^env must have shape"):
            eaip.predict(obs, env=bad)
    with pytest.raises(ValueError, match=r"^env contains 1 NaN"):
        eaip.predict(obs, env=torch.tensor([[float("nan")], [0.0]]))
    with pytest.raises(TypeError, match=r"^env must be numeric"):
        eaip.predict(obs, env=[["a"], ["b"]])
    one = small_toy.test_env[0]
    shared = eaip.predict(obs, env=one)
    both = eaip.predict(obs, env=one.expand(2, k))
    torch.testing.assert_close(shared.mean, both.mean, rtol=0, atol=0)


class _Bent(ep.EnvironmentLikelihood):
    """h(theta) = mix (u + bend u^2), u = W theta + b: a nonlinear likelihood made from a
    fitted linear one, with a None buffer first (the state scan must skip it, not stop)."""

    def __init__(self, lin, bend=0.3):
        super().__init__()
        k = lin.weight.shape[0]
        self.register_buffer("gap", None)
        self.register_buffer("weight", lin.weight.clone())
        mix = torch.eye(k, dtype=torch.float64)
        mix[0, -1] = 0.5 if k > 1 else 0.0
        self.register_buffer("mix", mix)
        self.register_buffer("bias", lin.bias.clone())
        self.register_buffer("noise_var", lin.noise_var.clone())
        self.bend = bend

    def forward(self, theta):
        u = theta @ self.weight.T + self.bias
        return (u + self.bend * u**2) @ self.mix.T


@pytest.fixture(scope=module_scope)
def eaip2(small_toy):
    """An EaIP with two environment components (the toy's e* and a second, made from it)."""
    env = torch.cat([small_toy.train_env, small_toy.train_env.square() / 100], 1)
    m = ep.EnvironmentAdaptiveIP(observed_dofs=[0, 1], noise_var=1e-3, env_noise_var=0.05)
    return m.fit(small_toy.train, env, lengths=small_toy.train_lengths)


def _env2(small_toy):
    e = small_toy.test_env
    return torch.cat([e, e.square() / 100], 1)


def _prediction(prior, obs, env=None):
    """The prediction of the fitted state ``prior`` from frames ``obs`` (B, T', n) in original
    units: the model's predict on that state."""
    return ep.Prediction.from_prior(prior, obs, env)


def test_relinearising_a_linear_likelihood_of_two_components_changes_nothing(eaip2, small_toy):
    """For a linear h the e* rows relinearised at the posterior mean are the rows at the
    prior mean: env_iterations = 3 gives env_iterations = 1's prediction (k = 2)."""
    obs, _ = small_toy.observe(25)
    env = _env2(small_toy)
    once = _prediction(eaip2.prior, obs, env)
    thrice = _prediction(eaip2.prior.replace(env_iterations=3), obs, env)
    assert torch.equal(once.t_star, thrice.t_star)
    scale = float(once.mean.abs().max())
    # the same rows, formed at another point (measured <= 5e-16 of the largest value,
    # 2.2e-16 relative on the band: margin > 1e3)
    rel = _pred_tol(once, 25)
    torch.testing.assert_close(thrice.mean, once.mean, rtol=0, atol=rel * scale)
    torch.testing.assert_close(thrice.std, once.std, rtol=rel, atol=0)


def test_a_relinearised_prediction_s_band_is_its_own_posterior_s(eaip2, small_toy):
    """A nonlinear likelihood relinearised (env_iterations 2, 3): the band read from a
    prediction of the strategy that keeps tables is the one of its own (relinearised)
    factor, as the per-call strategy gives it, not the kept band of the prior-mean rows."""
    obs, _ = small_toy.observe(25)
    env = _env2(small_toy)
    bent = _Bent(eaip2.env_likelihood)
    for iters in (2, 3):
        kept = eaip2.prior.replace(env_likelihood=bent, env_iterations=iters)
        assert isinstance(kept.strategy, KeptTables)
        per_call = kept.replace(strategy=PerCall())
        a, b = _prediction(kept, obs, env), _prediction(per_call, obs, env)
        assert torch.equal(a.t_star, b.t_star)
        # the kept and per-call maths: measured <= 3.5e-15 relative
        torch.testing.assert_close(a.std, b.std, rtol=_pred_tol(b, 25), atol=0)
        one = kept.replace(env_iterations=1)
        assert float((_prediction(one, obs, env).std - b.std).abs().max()) > 1e-6


class _KeyedBent(_Bent):
    """_Bent that declares what its h reads besides its buffers (bend), so the memo keeps
    what it can of it."""

    def cache_key(self):
        return (self.bend,)


def test_a_relinearised_band_is_never_read_from_another_e_star_s_prediction(eaip2, small_toy):
    """A keyed nonlinear likelihood relinearised (env_iterations 2): a prediction's band is
    its own relinearised factor's, even where an earlier prediction at the same (T', t*)
    with another e* was read first (a band kept per t* would hand the second the first's:
    15.7 px off here)."""
    obs, _ = small_toy.observe(25)
    env = _env2(small_toy)
    kept = eaip2.prior.replace(env_likelihood=_KeyedBent(eaip2.env_likelihood), env_iterations=2)
    per_call = kept.replace(strategy=PerCall())
    o = obs[:1]
    first = env[:1]
    second = first.clone()
    second[:, 0] += 40.0  # another object's height
    _ = ep.Prediction.from_prior(kept, o, first, t_star=20).std  # read first: would be kept
    got = ep.Prediction.from_prior(kept, o, second, t_star=20)
    want = ep.Prediction.from_prior(per_call, o, second, t_star=20)
    # the kept and per-call maths (measured 0 here)
    rel = _pred_tol(want, 25)
    torch.testing.assert_close(got.std, want.std, rtol=rel, atol=0)
    scale = float(want.mean.abs().max())
    torch.testing.assert_close(got.mean, want.mean, rtol=0, atol=rel * scale)


def test_a_kept_prediction_s_band_is_kept(ip, eaip, small_toy):
    """The band of a prediction whose factors are kept (IP; EaIP linearised once) is kept
    beside them, one row per t*: reading it makes a kept std table."""
    obs, _ = small_toy.observe(25)
    for m, env in ((ip, None), (eaip, small_toy.test_env)):
        m = copy.deepcopy(m)
        for x in (obs, obs[0]):
            m.keep_tables = False
            m.keep_tables = True
            pred = m.predict(x, env=env if x is obs or env is None else env[0])
            assert not any(key[0] == "latent std" for key in m.prior.strategy.tables)
            assert pred.std.shape[-2:] == (m.length, m.n_dofs)
            assert any(key[0] == "latent std" for key in m.prior.strategy.tables)


def test_a_likelihood_that_linearises_to_wrong_shapes_is_refused(eaip):
    """env_likelihood.linearize must give h0 (..., k) and J (..., k, d): either one wrong
    is refused by name."""

    class Wrong(ep.EnvironmentLikelihood):
        def __init__(self, lin, which):
            super().__init__()
            self.lin, self.which = lin, which
            self.register_buffer("noise_var", lin.noise_var.clone())

        def linearize(self, theta0):
            h0, jac = self.lin.linearize(theta0)
            if self.which == "h0":
                return torch.cat([h0, h0], -1), jac
            return h0, torch.cat([jac, jac], -1)

    for which in ("h0", "jac"):
        prior = eaip.prior.replace(env_likelihood=Wrong(eaip.env_likelihood, which))
        with pytest.raises(ValueError, match=r"env_likelihood\.linearize must return h0"):
            prior.env_prior_rows()


def test_the_kept_env_rows_follow_in_place_edits_and_new_views(eaip2, small_toy):
    """The e* rows at the prior mean, kept, are formed again after an in-place edit of a
    likelihood buffer that follows a None buffer, and after a buffer is replaced by a view
    of the same memory (same data pointer and version, new values): each prediction equals
    the per-call one of the likelihood as it is then."""
    obs, _ = small_toy.observe(25)
    env = _env2(small_toy)
    bent = _Bent(eaip2.env_likelihood)
    kept = eaip2.prior.replace(env_likelihood=bent)
    per_call = kept.replace(strategy=PerCall())

    def check():
        a, b = _prediction(kept, obs, env), _prediction(per_call, obs, env)
        scale = float(b.mean.abs().max())
        # the kept and per-call maths: measured <= 1.1e-15 of the largest value
        torch.testing.assert_close(a.mean, b.mean, rtol=0, atol=_pred_tol(b, 25) * scale)
        return b.mean

    first = check()
    bent.bias.add_(0.5)
    second = check()
    bent.mix = bent.mix.T  # a view: the same memory, read transposed
    third = check()
    assert float((second - first).abs().max()) > 1e-3
    assert float((third - second).abs().max()) > 1e-3


def test_a_noise_override_that_needs_gradients_gets_them_through_kept_tables(eaip, small_toy):
    """sigma_e^2 overridden by a tensor that requires gradients (being learned): the kept
    strategy forms the e* rows per call, so the prediction's gradient with respect to it is
    the per-call strategy's."""
    obs, _ = small_toy.observe(25)
    z, _ = eaip.standardise_observed(obs)
    grads = []
    for strategy in (KeptTables(), PerCall()):
        over = torch.tensor(0.3, dtype=torch.float64, requires_grad=True)
        prior = eaip.prior.replace(env_noise_override=over, strategy=strategy)
        z_mean = engine.predict(prior, z, small_toy.test_env)[0]
        z_mean.square().sum().backward()
        grads.append(over.grad)
    assert grads[0] is not None and float(grads[1].abs()) > 0
    # the kept and per-call maths through C = I + Lambda (measured 3e-16 relative)
    chol = engine.predict(eaip.prior.replace(strategy=PerCall()), z, small_toy.test_env)[1]
    rel = tol(F64, size=25 * 2, cond=condition_number(chol.detach()) ** 2)
    torch.testing.assert_close(grads[0], grads[1], rtol=rel, atol=0)


def test_replace_keeps_the_state_immutable_and_rebuilds_what_a_change_reaches(ip, small_toy):
    """FittedPrior.replace: the copy is immutable; a hyperparameter change shares the tables
    (never written); a change the tables depend on (observed DoFs) rebuilds them as
    build_prior does, and keeps the earlier changes; a new phase_features gets its own
    reference features (the DTW of a prior built with it); a prior built with no strategy
    replaced keeps the per-call one."""
    prior = ip.prior
    light = prior.replace(noise_var=2e-3)
    with pytest.raises(AttributeError, match="immutable"):
        light.noise_var = 1.0
    assert light.noise_var == 2e-3 and light.position_factor is prior.position_factor
    # the change is the copy's own argument: a rebuild from it, or a later replace that
    # rebuilds the tables, keeps it
    assert light.build_arguments()["noise_var"] == 2e-3
    assert light.replace(observed_dofs=(0,)).noise_var == 2e-3
    assert light.replace(phase_refine=0.1).replace(strategy=PerCall()).noise_var == 2e-3
    heavy = prior.replace(observed_dofs=(0,))
    fresh = engine.build_prior(**{**prior.build_arguments(), "observed_dofs": (0,)})
    assert (
        heavy.observed_position_table.shape
        == fresh.observed_position_table.shape
        == (ip.length, prior.rank)
    )
    assert torch.equal(heavy.observed_position_table, fresh.observed_position_table)
    obs, _ = small_toy.observe(25)
    z, _ = ip.standardise_observed(obs)
    for kind in ("velocity", "position"):
        new = prior.replace(phase_features=kind).dtw(z)
        want = engine.build_prior(**{**prior.build_arguments(), "phase_features": kind}).dtw(z)
        assert torch.equal(new.t_star, want.t_star) and torch.equal(new.cost, want.cost)
    bare = engine.build_prior(**{**prior.build_arguments(), "strategy": None})
    moved = bare.replace(noise_var=2e-3)
    assert type(moved.strategy) is PerCall
    a, b = _prediction(moved, obs), _prediction(light.replace(strategy=PerCall()), obs)
    torch.testing.assert_close(a.mean, b.mean, rtol=0, atol=0)


def test_reg_scale_rescales_the_shrinkage_columns_to_another_cov_reg(small_toy):
    """The learner's route to another cov_reg without a refit: replace(reg_scale=a) multiplies
    the regularised columns sqrt(c var) by a and leaves the sample factor's, so reg_scale
    sqrt(c1 / c0) on a fit with cov_reg c0 is the fit with c1: the same factor and prediction."""
    a = _fit(ep.InteractionPrimitive, small_toy, cov_reg=0.1)
    b = _fit(ep.InteractionPrimitive, small_toy, cov_reg=0.4)
    n = a.prior.n_sample
    assert 0 < n < a.prior.rank == b.prior.rank
    moved = a.prior.replace(reg_scale=torch.tensor(2.0, dtype=torch.float64))  # sqrt(0.4 / 0.1)
    assert torch.equal(moved.theta_factor[:, :n], a.prior.theta_factor[:, :n])
    want = b.prior.theta_factor
    # the same products sqrt(0.1 var) 2 and sqrt(0.4 var), a root and a product each
    # (measured 0)
    scale = float(want.abs().max())
    torch.testing.assert_close(moved.theta_factor, want, rtol=0, atol=tol(F64, size=2) * scale)
    obs, _ = small_toy.observe(25)
    got, ref = _prediction(moved, obs), _prediction(b.prior, obs)
    assert torch.equal(got.t_star, ref.t_star)
    atol = _pred_tol(ref, 25) * float(ref.mean.abs().max())  # (measured 0)
    torch.testing.assert_close(got.mean, ref.mean, rtol=0, atol=atol)


def test_build_prior_linearises_e_star_once_by_default(eaip):
    """build_prior called without env_iterations (a caller of the engine's own function) gets
    the model's documented default, one linearisation at the prior mean."""
    base = {k: v for k, v in eaip.prior.build_arguments().items() if k != "env_iterations"}
    assert engine.build_prior(**base).env_iterations == 1
    assert eaip.config["env_iterations"] == eaip.prior.env_iterations == 1


def test_placement_indices_take_the_reference_s_dtype(ip):
    """Frame k of T' at k (t* - 1) / (T' - 1), in the prior's dtype whatever t*'s: a float64
    t* on a float32 prior gives float32 indices."""
    prior = copy.deepcopy(ip).float().prior
    t_star = torch.tensor([7.0, 60.5, float(ip.length)], dtype=torch.float64)
    idx = prior.placement_indices(5, t_star)
    assert idx.dtype == torch.float32 and idx.shape == (3, 5)
    want = np.arange(5)[None, :] * (t_star.numpy()[:, None] - 1) / 4
    # a product and a quotient in float32 (measured 0: these values are exact in float32)
    np.testing.assert_allclose(idx.numpy(), want, rtol=tol(torch.float32, size=2), atol=0)


def test_a_refined_t_star_keeps_the_dtw_s_cost_and_its_own_phase(ip, small_toy):
    """engine.predict with the t* search (phase_refine > 0): the PhaseEstimate it returns has
    the chosen t*'s phase and the open-end DTW's cost row, as without the search."""
    prior = ip.prior
    assert prior.phase_refine > 0
    z, _ = ip.standardise_observed(_frames(small_toy, 25, 3))
    pe = engine.predict(prior, z)[3]
    dtw = prior.dtw(z)
    assert pe.cost is not None and torch.equal(pe.cost, dtw.cost)
    assert torch.equal(pe.phase, prior.phase_of(pe.t_star))


@pytest.mark.parametrize("refine", [0.25, 0.0])
def test_a_search_in_chunks_joins_to_the_search_in_one(
    ip, eaip, eaip2, small_toy, monkeypatch, refine
):
    """A batch searched a few items at a time (chunks of 2 of B = 4, and of B = 5 with the last
    one alone), kept or per call, IP and EaIP, and an EaIP whose likelihood no key describes
    (every term formed now, the frames' Lambda joined across chunks): the same t*, mean and
    band as one search of the batch."""
    obs5 = _frames(small_toy, 25, 5, seed=3)
    env5 = small_toy.test_env.repeat(2, 1)[:5]
    unkeyed = eaip2.prior.replace(env_likelihood=_Bent(eaip2.env_likelihood))
    assert engine.env_state(unkeyed) is None  # formed on every call
    envs = {id(eaip.prior): env5, id(unkeyed): _env2(small_toy).repeat(2, 1)[:5]}
    priors = (ip.prior, eaip.prior, unkeyed)
    for base, b, strategy in itertools.product(priors, (4, 5), (KeptTables(), PerCall())):
        e = envs[id(base)][:b] if base.uses_env else None
        prior = base.replace(phase_refine=refine, strategy=strategy)
        whole = _prediction(prior, obs5[:b], e)
        with monkeypatch.context() as mp:
            mp.setattr(engine, "batch_chunk", lambda *a: 2)
            parts = _prediction(prior.replace(strategy=strategy), obs5[:b], e)
        assert torch.equal(parts.t_star, whole.t_star)
        scale = float(whole.mean.abs().max())
        # the same per-item maths in smaller batches (measured <= 1.5e-15 of the largest
        # value (mean), 2.5e-16 relative (band): margin > 1e3)
        rel = _pred_tol(whole, 25)
        torch.testing.assert_close(parts.mean, whole.mean, rtol=0, atol=rel * scale)
        torch.testing.assert_close(parts.std, whole.std, rtol=rel, atol=0)


def test_a_still_observation_without_search_is_placed_on_the_first_frame(ip, small_toy):
    """Frames that never leave the start match the reference's first frame: with no t*
    search, t* = 1 (every frame on reference index 0), and the posterior is dense eq 14
    there: z = C^-1 eta, C = I + (H F)^T (H F) / sigma^2."""
    obs, _ = small_toy.observe(25)
    still = obs[:1, :1].expand(1, 10, 2).clone()
    prior = ip.prior.replace(phase_refine=0.0)
    z, _ = ip.standardise_observed(still)
    z_mean, _, _, pe, _, _ = engine.predict(prior, z)
    assert pe.t_star.tolist() == [1]
    rows, eta, _ = _dense_information(prior, ip.dmp, z[0], 1.0)
    c = torch.eye(prior.rank, dtype=torch.float64) + rows.T @ rows / prior.noise_var
    want = torch.linalg.solve(c, eta)
    # the same solve of the same sums, eps (T' n + r) cond(C) (measured 0)
    atol = tol(F64, size=10 * 2 + prior.rank, cond=c) * float(want.abs().max())
    torch.testing.assert_close(z_mean[0], want, rtol=0, atol=atol)


def test_one_candidate_is_the_search_s_only_choice(ip, small_toy):
    """phase_candidates = 1: the t* search has one candidate, t_dtw (1 - phase_refine)
    rounded, and takes it, alone and in a batch."""
    obs, _ = small_toy.observe(40)
    prior = ip.prior.replace(phase_candidates=1, phase_search="dtw")
    for x in (obs[:1], obs):
        z, _ = ip.standardise_observed(x)
        t_dtw = prior.dtw(z).t_star.to(torch.float64)
        want = torch.clamp(torch.round(t_dtw * 0.75), 2, ip.length).long()
        assert torch.equal(engine.predict(prior, z)[3].t_star, want)
        assert torch.equal(engine.estimate_t_star(prior, z), want)


def test_a_rank_one_prior_s_batch_band_is_each_item_s(small_toy):
    """A prior of one latent dimension (max_rank = 1): each item of a batch gets its own
    band (the dense one), B = 2 and 9."""
    m = _fit(ep.InteractionPrimitive, small_toy, max_rank=1)
    assert m.prior.rank == 1
    g = torch.Generator().manual_seed(12)
    for b in (2, 9):
        chol = 0.5 + torch.rand(b, 1, 1, dtype=torch.float64, generator=g)
        # a band of rank 1 (measured <= 1.7e-15 relative): eps cond(C) of order 1, and the
        # T N rows' products
        rel = tol(F64, size=m.length, cond=condition_number(chol) ** 2)
        torch.testing.assert_close(
            m.prior.std_band(chol), _reference_band(m, chol), rtol=rel, atol=0
        )


def test_a_likelihood_with_no_tensors_predicts_as_per_call(eaip, small_toy):
    """A user's likelihood that registers no parameter or buffer (its noise a plain
    attribute) and declares no cache_key: the kept strategy forms its e* rows per call, so a
    prediction equals the per-call strategy's, before and after the attribute changes."""

    class Fixed(ep.EnvironmentLikelihood):
        def __init__(self, lin):
            super().__init__()
            self.__dict__["noise_var"] = lin.noise_var.clone()
            self.__dict__["lin"] = lin

        def forward(self, theta):
            return self.lin(theta)

    obs, _ = small_toy.observe(25)
    z, _ = eaip.standardise_observed(obs)
    fixed = Fixed(eaip.env_likelihood)
    kept = eaip.prior.replace(env_likelihood=fixed, strategy=KeptTables())
    per_call = kept.replace(strategy=PerCall())
    for _ in range(2):
        a = engine.predict(kept, z, small_toy.test_env)[2]
        _, chol, b, *_ = engine.predict(per_call, z, small_toy.test_env)
        # the kept and per-call maths through C = I + Lambda: eps x size x cond(C), of the
        # largest value (measured <= 1e-15 of it)
        atol = tol(F64, size=25 * 2, cond=condition_number(chol) ** 2) * float(b.abs().max())
        torch.testing.assert_close(a, b, rtol=0, atol=atol)
        fixed.__dict__["noise_var"] = fixed.noise_var * 4  # read by the next call


def test_the_band_forms_its_pairs_table_only_within_its_byte_budget(ip, monkeypatch):
    """The products-of-pairs route of std_band (batches of 8 or more) forms a table of the
    T N rows' r (r + 1) / 2 products, float64: T N r (r + 1) 4 bytes. It is formed only where
    that fits engine.STD_PAIRS_BYTES (a budget of exactly that size is enough, one byte less
    is not) and the strategy keeps it (a constant of at most max_bytes / 8: formed per call
    it would cost more than the direct route, so PerCall never forms it), and never for a
    batch of 7; the band is the dense one either way."""
    r = ip.prior.rank
    need = ip.length * ip.n_dofs * (r * (r + 1) // 2) * 8
    made = []
    real = type(ip.prior).std_pairs
    monkeypatch.setattr(type(ip.prior), "std_pairs", lambda p: made.append(1) or real(p))
    g = torch.Generator().manual_seed(13)
    cases = (
        (need, 8, KeptTables(8 * need), True),
        (need - 1, 8, KeptTables(8 * need), False),
        (need, 7, KeptTables(8 * need), False),
        (need, 8, KeptTables(8 * need - 8), False),  # max_bytes / 8 one byte short
        (need, 8, PerCall(), False),
    )
    for budget, b, strategy, formed in cases:
        prior = ip.prior.replace(strategy=strategy)
        monkeypatch.setattr(engine, "STD_PAIRS_BYTES", budget)
        a = torch.randn(b, r, r, dtype=torch.float64, generator=g)
        chol = torch.linalg.cholesky(a @ a.transpose(-1, -2) + torch.eye(r, dtype=torch.float64))
        made.clear()
        band = prior.std_band(chol)
        assert bool(made) is formed, (budget - need, b, type(strategy).__name__)
        # as in the test of both routes (measured <= 8e-16 relative)
        rel = tol(F64, size=r, cond=condition_number(chol) ** 2)
        torch.testing.assert_close(band, _reference_band(ip, chol), rtol=rel, atol=0)


def test_the_t_star_estimate_alone_uses_the_kept_tables(ip, eaip, small_toy):
    """estimate_t_star (the learner's) searches through the strategy's kept tables, as
    predict does: after it, the tables of its (T', t*) candidates are kept."""
    obs, _ = small_toy.observe(25)
    for m, env in ((ip, None), (eaip, small_toy.test_env)):
        z, _ = m.standardise_observed(obs)
        for x, e in ((z, env), (z[:1], None if env is None else env[0])):
            prior = m.prior.replace(strategy=KeptTables())
            engine.estimate_t_star(prior, x, e)
            assert prior.strategy.tables, (type(m).__name__, x.shape[0])


def test_the_phase_prior_is_the_demonstrations_log_rate_as_documented(ip, small_toy):
    """The phase prior of fit(..., lengths=L): log r, r = (T - 1) / (L - 1), is normal with
    the demonstrations' mean and the sample spread times sqrt(1 + 1/S) (at least 0.5 / mean
    L); T' frames end at t* = 1 + (T' - 1) r. So its centre is 1 + (T' - 1) exp(mean), its
    log density at t* is -(log((t* - 1) / (T' - 1)) - mean)^2 / (2 sd^2), and the admissible
    range is the whole frames within 4 spreads, clipped to 2 ... T: all from the lengths
    alone, an independent route."""
    prior, t = ip.prior, ip.length
    lengths = small_toy.train_lengths.to(F64)
    u = torch.log((t - 1) / (lengths - 1))
    s = lengths.numel()
    mean = float(u.mean())
    sd = max(float(u.std()) * (1 + 1 / s) ** 0.5, 0.5 / float(lengths.mean()))
    assert sd > 0.5 / float(lengths.mean())  # the sample's spread, not the floor
    # a mean and a spread of S logs: a few roundings relative (measured 0)
    eps = tol(F64, size=s)
    for n_obs in (3, 10, 25):
        centre = 1 + (n_obs - 1) * np.exp(mean)
        assert abs(prior.phase_centre(n_obs) - centre) <= eps * centre
        cand = torch.arange(2, t + 1, dtype=F64)
        want = -0.5 * ((torch.log((cand - 1) / (n_obs - 1)) - mean) / sd) ** 2
        got = prior.phase_log_prior(n_obs, cand)
        # log and square of values up to ~(log T)^2 / sd^2: eps relative of the largest
        torch.testing.assert_close(got, want, rtol=0, atol=eps * float(want.abs().max()))
        lo_x = 1 + (n_obs - 1) * np.exp(mean - 4 * sd)
        hi_x = 1 + (n_obs - 1) * np.exp(mean + 4 * sd)
        # the bounds are not within rounding of a whole frame, where floor / ceil could flip
        assert min(abs(x - round(x)) for x in (lo_x, hi_x)) > 1e-6
        lo, hi = max(2, int(np.floor(lo_x))), min(t, int(np.ceil(hi_x)))
        assert prior.admissible_range(n_obs) == (min(lo, t), max(min(lo, t), hi))
        assert lo <= centre <= hi
        assert n_obs < 10 or (lo, hi) != (2, t)  # the prior narrows the range


def test_the_phase_search_follows_the_frames_beyond_the_phase_prior(ip, small_toy):
    """Movements twice as fast as the demonstrations (every 2nd frame, 30 frames) and three
    times as slow (20 frames stretched to 60): open-end DTW places them beyond the phase
    prior's admissible range. The search used to stop at the range's bound; it now scores
    DTW's estimate where it lies and refines around the best, so its t* is at least as probable
    as the best of the range, and lies beyond it where the frames outweigh the prior. Where the
    range holds at most phase_candidates frames (16 frames twice as fast), each of its frames
    is tried and DTW is not run: t* stays inside (docs/phase-and-present.md)."""
    fast = small_toy.test[:, :60:2, :2]
    seg = small_toy.test[:, :20, :2].transpose(1, 2)
    slow = torch.nn.functional.interpolate(seg, size=60, mode="linear", align_corners=True)
    slow = slow.transpose(1, 2).contiguous()
    short = small_toy.test[:, :32:2, :2]  # a range of at most phase_candidates frames
    prior = ip.prior
    for obs, beyond in ((fast, "above"), (slow, "below"), (short, "inside")):
        n_obs = obs.shape[1]
        lo, hi = prior.admissible_range(n_obs)
        z, _ = ip.standardise_observed(obs)
        dtw = prior.dtw(z).t_star
        t = ip.predict(obs).t_star
        if beyond == "inside":
            assert hi - lo + 1 <= prior.phase_candidates
            assert bool(((t >= lo) & (t <= hi)).all()), (t, lo, hi)
            continue
        cand = torch.arange(2, prior.length + 1)
        for i in range(z.shape[0]):
            lp = engine.log_evidence_at(prior, z[i : i + 1].expand(len(cand), -1, -1), cand)
            lp = lp + prior.phase_log_prior(n_obs, cand.to(F64))
            slack = 100 * len(cand) * torch.finfo(F64).eps * float(lp.abs().max())
            in_range = float(lp[lo - 2 : hi - 1].max())
            assert float(lp[int(t[i]) - 2]) >= in_range - slack, (i, int(t[i]), lo, hi)
        # DTW leaves the range, and the search follows it out: the test can fail
        if beyond == "above":
            assert bool((dtw > hi).any()) and bool((t > hi).any())
        else:
            assert bool((dtw < lo).any()) and bool((t < lo).any())


def _assert_the_most_probable_t_star(model, obs, env=None):
    """predict's t* for each item of obs (B, T', n) is the frame of largest log posterior
    (engine.log_evidence_at, with env where given, plus the phase prior) among every whole
    frame of the admissible range, each scored on its own."""
    prior, n_obs = model.prior, obs.shape[1]
    z, _ = model.standardise_observed(obs)
    lo, hi = prior.admissible_range(n_obs)
    pred = model.predict(obs, env=env)
    cand = torch.arange(lo, hi + 1)
    for i in range(z.shape[0]):
        e = None if env is None else env[i : i + 1].expand(len(cand), -1)
        lp = engine.log_evidence_at(prior, z[i : i + 1].expand(len(cand), -1, -1), cand, e)
        lp = lp + prior.phase_log_prior(n_obs, cand.to(F64))
        got = lp[int(pred.t_star[i]) - lo]
        # the search's route and this one: the same sums, rounded apart (measured 0)
        slack = _pred_tol(pred, n_obs) * float(lp.abs().max())
        assert float(lp.max() - got) <= slack, (n_obs, i, int(pred.t_star[i]))


def test_the_phase_search_finds_the_most_probable_t_star_of_the_whole_range(ip, small_toy):
    """predict's t* is the most probable whole frame of the admissible range: the
    coarse-to-fine search misses none of these toy movements (ranges of 71 frames and more
    at T' >= 60: the grid and its refinement, not every frame)."""
    for n_obs in (25, 60, 90):
        lo, hi = ip.prior.admissible_range(n_obs)
        assert n_obs < 60 or hi - lo + 1 > 2 * ip.prior.phase_candidates
        _assert_the_most_probable_t_star(ip, small_toy.test[:, :n_obs, :2])


def test_one_environment_parameter_may_be_given_as_a_number(eaip, eaip2, small_toy):
    """With k = 1, env as a Python float or a 0-d tensor is env as a (1,) tensor: the same
    prediction, bit for bit; a number where k = 2 is refused by its shape."""
    obs, _ = small_toy.observe(25)
    e = float(small_toy.test_env[0, 0])
    want = eaip.predict(obs[0], env=torch.tensor([e], dtype=F64))
    for number in (e, torch.tensor(e, dtype=F64)):
        got = eaip.predict(obs[0], env=number)
        assert torch.equal(got.mean, want.mean) and torch.equal(got.std, want.std)
    with pytest.raises(ValueError, match=r"env must have shape \(2,\) or \(1, 2\), got \(\)"):
        eaip2.predict(obs[0], env=e)


def test_a_likelihood_no_key_describes_is_never_answered_from_a_kept_table(eaip2, small_toy):
    """A likelihood that reads a plain attribute (bend) and declares no cache_key: after a
    prediction (its band read), bend changes, and the next prediction's mean and band are
    those of the changed likelihood, formed per call; nothing of it was kept."""
    obs, _ = small_toy.observe(25)
    env = _env2(small_toy)
    lik = _Bent(eaip2.env_likelihood)
    lik.bias += 1.0  # u = 1 at the prior mean, where the slope 1 + 2 bend u reads bend
    kept = eaip2.prior.replace(env_likelihood=lik, strategy=KeptTables())
    before = [_prediction(kept, o, e) for o, e in ((obs, env), (obs[:1], env[:1]))]
    _ = [p.std for p in before]
    lik.bend = 0.9  # what no key sees
    for (o, e), old in zip(((obs, env), (obs[:1], env[:1])), before, strict=True):
        got = _prediction(kept, o, e)
        want = _prediction(kept.replace(strategy=PerCall()), o, e)
        # the test can fail: bend moves the band (measured: by up to 0.34 of it)
        assert float(((want.std - old.std) / want.std).abs().max()) > 1e-3
        rel = _pred_tol(want, 25)
        torch.testing.assert_close(got.std, want.std, rtol=rel, atol=0)
        scale = float(want.mean.abs().max())
        torch.testing.assert_close(got.mean, want.mean, rtol=0, atol=rel * scale)
    assert not any(None in key for key in kept.strategy.tables)


def test_a_noise_variance_that_requires_a_gradient_gets_one_through_a_kept_model(ip, small_toy):
    """noise_var as a tensor being learned (requires_grad), on a model whose strategy keeps
    tables: predict forms every term with autograd, so d mean / d noise_var is its central
    difference, not the 0 or the error of rows read from a table."""
    obs, _ = small_toy.observe(25)
    v0 = float(ip.prior.noise_var)
    nv = torch.tensor(v0, dtype=F64, requires_grad=True)
    prior = ip.prior.replace(noise_var=nv, strategy=KeptTables())
    loss = _prediction(prior, obs).mean.square().mean()
    (grad,) = torch.autograd.grad(loss, nv)
    h = 1e-3 * v0
    with torch.no_grad():
        vals = [
            _prediction(ip.prior.replace(noise_var=v0 + s, strategy=PerCall()), obs)
            .mean.square()
            .mean()
            for s in (h, -h, 2 * h, -2 * h)
        ]
    fd, fd2 = float((vals[0] - vals[1]) / (2 * h)), float((vals[2] - vals[3]) / (4 * h))
    assert abs(fd) > 0  # the noise moves the mean: the test can fail
    rel = fd_tol(h, float(loss.detach()), fd, trunc=abs(fd2 - fd) / 3)
    assert float(grad) == pytest.approx(fd, rel=rel)


def test_the_largest_frame_correlation_is_a_finite_prediction(ip, small_toy):
    """frame_correlation takes kappa in [1, 1e6], both ends included: at kappa = 1e6 the
    frames' AR(1) correlation is ar1_rho(1e6) (just below 1) and the prediction is finite."""
    prior = ip.prior.replace(frame_correlation=1e6)
    assert prior.frame_rho == ep.evidence.ar1_rho(1e6) and 0.999 < prior.frame_rho < 1
    obs, _ = small_toy.observe(25)
    pred = _prediction(prior, obs)
    assert bool(pred.mean.isfinite().all()) and bool(pred.std.isfinite().all())


def test_an_eaip_s_phase_search_finds_its_most_probable_t_star(eaip, small_toy):
    """As for the IP: the EaIP's t* is the most probable whole frame of its admissible
    range, the frames and e* scored together (engine.log_evidence_at with env)."""
    _assert_the_most_probable_t_star(eaip, small_toy.test[:, :60, :2], small_toy.test_env)
