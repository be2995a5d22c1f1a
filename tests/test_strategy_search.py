"""The candidate search through kept tables (engine.candidate_information, candidate_chols,
env_information with a KeptTables memo) against every term formed now (the route of
gradients and forcing space), compared term by term (log evidence per candidate, the
frames' and the e* rows' Information, the factors) on the routes the search can take: a
single prediction (kept candidate set, per-t* tables, factors read in place from VIEW_RANK
on), a batch (kept maps, per-value path where they do not fit or an observation needs
gradients), one or two candidates, and budgets too small for the factors or C^-1. Kept
tables are a cache: each term must equal the per-call one to rounding. Written to kill the
survivors of the strategy's mutation run (issue 15)."""

import copy

import pytest
import torch
from conftest import condition_number, module_scope, tol

import eaip_torch as ep
from eaip_torch import engine
from eaip_torch.strategy import VIEW_RANK, KeptTables, PerCall

F64 = torch.float64


@pytest.fixture(scope=module_scope)
def models(small_toy):
    d = small_toy
    ip = ep.InteractionPrimitive(observed_dofs=[0, 1], noise_var=1e-3)
    ip.fit(d.train, lengths=d.train_lengths)
    eaip = ep.EnvironmentAdaptiveIP(observed_dofs=[0, 1], noise_var=1e-3, env_noise_var=0.05)
    eaip.fit(d.train, d.train_env, lengths=d.train_lengths)
    env2 = torch.cat([d.train_env, d.train_env.square() / 100], 1)
    eaip2 = ep.EnvironmentAdaptiveIP(observed_dofs=[0, 1], noise_var=1e-3, env_noise_var=0.05)
    eaip2.fit(d.train, env2, lengths=d.train_lengths)
    return {"ip": ip, "eaip": eaip, "eaip2": eaip2}


@pytest.fixture(scope=module_scope)
def big():
    """An EaIP of latent rank >= VIEW_RANK (kept factors read in place)."""
    data = ep.data.make_toy_data(n_train_per_object=20, n_test_per_object=1, length=80, seed=5)
    m = ep.EnvironmentAdaptiveIP([0, 1], n_basis=30, noise_var=1e-3, env_noise_var=0.05)
    m.fit(data.train, data.train_env, lengths=data.train_lengths)
    assert m.prior.rank >= VIEW_RANK
    return m, data


def _env(name, d, b):
    e = d.test_env[:b]
    if name == "eaip2":
        return torch.cat([e, e.square() / 100], 1)
    return None if name == "ip" else e


def _close(a, b, tol, what, scale=None):
    """max |a - b| <= tol x scale, scale the size of the values that round (by default the
    largest value of b, at least 1)."""
    assert (a is None) == (b is None), what
    if a is None:
        return
    a = torch.as_tensor(a, dtype=torch.float64)  # a python float (log det R) is float32
    b = torch.as_tensor(b, dtype=torch.float64)  # to as_tensor otherwise
    assert a.shape == b.shape, (what, a.shape, b.shape)
    a, b = a.detach(), b.detach()
    if scale is None:
        scale = max(float(b.abs().max()), 1.0)
    assert float((a - b).abs().max()) <= tol * scale, (what, float((a - b).abs().max()) / scale)


def _info_close(a, b, tol, what, scale=None):
    for f in ("eta", "quad", "logdet"):
        _close(getattr(a, f), getattr(b, f), tol, (what, f), scale)
    assert a.m == b.m, (what, a.m, b.m)


def _search(prior, z, cand, env):
    """The kept and per-call candidate searches of one call, compared term by term."""
    assert isinstance(prior.strategy, KeptTables)
    per_call = prior.replace(strategy=PerCall())
    ez = prior.check_env(env, z.shape[0]) if prior.uses_env else None
    ek, token = engine.env_information(prior, ez)
    ep_, _ = engine.env_information(per_call, ez)
    r = prior.rank
    if ez is not None:
        # the e* rows' products, sums of r terms: margin x eps x r relative to the largest
        # value (measured 0: the same products here)
        _close(ek.lam, ep_.lam, tol(F64, size=r), "env lam")
        _info_close(ek, ep_, tol(F64, size=r), "env info")
    llk, infok, cholk = engine.candidate_information(prior, z, cand, ek, token)
    # token None: every term formed now (the route of gradients and forcing space)
    llp, infop, cholp = engine.candidate_information(per_call, z, cand, ep_, None)
    # Kept and per-call maths round differently. The frames' terms are sums over the T' n
    # observed rows, and the kept ones expand |resid|^2 / sigma^2: they round relative to
    # zz = |z|^2 / sigma^2. The evidence adds eta^T C^-1 eta (at most the total quad), solved
    # with C = I + Lambda of order r; C's factor moves by cond(C) x its perturbation, eps T' n.
    # Measured on an AMD EPYC: frames <= 4.5e-3 of these bounds, ll <= 1.3e-3, factors
    # <= 2e-5 (margins 220, 800, 5e4); a wrong term errs by > 1e-3 relative.
    rows = z.shape[1] * z.shape[2]
    zz = float(z.detach().square().sum((1, 2)).max()) / prior.noise_var
    _info_close(infok, infop, tol(F64, size=rows), "frames", scale=zz)
    cond_c = 1.0 if cholp is None else condition_number(cholp) ** 2
    quad = float(infop.quad.detach().max()) + (0.0 if ep_ is None else float(ep_.quad.max()))
    quad = max(quad, 1.0)
    _close(llk, llp, tol(F64, size=rows * zz / quad + r * cond_c), "ll", scale=quad)
    if cholk is not None and cholp is not None:
        _close(cholk, cholp, tol(F64, size=rows, cond=cond_c), "chol")
    return llk


def _inputs(m, d, n_obs, b):
    obs, _ = d.observe(n_obs)
    z, _ = m.standardise_observed(obs)
    z = z[:b]
    cand = m.prior.candidates(m.prior.dtw(z).t_star.to(z.dtype))
    return z, cand


@pytest.mark.parametrize("name", ["ip", "eaip", "eaip2"])
@pytest.mark.parametrize(
    "max_bytes",
    [256 * 2**20, 2**20, 2**15],  # default; no candidate set; no batch maps
)
def test_the_kept_search_equals_per_call_on_each_route(models, small_toy, name, max_bytes):
    """IP and EaIP (k = 1, 2), two observed lengths, single and batched searches over many,
    one or two candidates, cold and warm, under the default budget, one too small for a
    candidate set (the per-t* tables) and one too small for the batch maps (per value)."""
    m = models[name]
    prior = m.prior.replace(strategy=KeptTables(max_bytes=max_bytes))
    for n_obs in (25, 40):
        z, cand = _inputs(m, small_toy, n_obs, 4)
        for b in (1, 2, 4):
            env = _env(name, small_toy, b)
            for c in (cand[:b], cand[:b, :1], cand[:b, :2]):  # many, one, two candidates
                for _ in range(2):  # cold, warm
                    ll = _search(prior, z[:b], c, env)
                assert (ll is None) == (c.shape[1] == 1)


@pytest.mark.parametrize("name", ["ip", "eaip2"])
def test_a_batch_needing_gradients_takes_the_per_value_path_and_equals_per_call(
    models, small_toy, name
):
    """An observation that needs gradients (see _maps_ok): the batch search is not used,
    the per-value one equals PerCall and carries the gradient."""
    m = models[name]
    prior = m.prior.replace(strategy=KeptTables())
    z, cand = _inputs(m, small_toy, 25, 3)
    z = z.clone().requires_grad_(True)
    ll = _search(prior, z, cand, _env(name, small_toy, 3))
    assert ll.requires_grad


@pytest.mark.parametrize("extra", [0, 8])
def test_budgets_below_a_factor_or_c_inverse_row_form_them_per_call(big, extra):
    """Three frames: a batch map row (1 + (T' n + n + 2)(r + 1 + n) 8 bytes) fits an eighth
    of the budget, a factor row (r r + 1 floats and a mask byte) does not; with ``extra``
    bytes more C^-1 (r r floats and a mask byte) fits and the factor does not."""
    m, data = big
    r, n = m.prior.rank, 2
    map_row = 1 + (3 * n + n + 2) * (r + 1 + n) * 8
    cinv_row = 1 + r * r * 8
    assert map_row < cinv_row
    budget = 8 * (cinv_row - 1 + extra)
    prior = m.prior.replace(strategy=KeptTables(max_bytes=budget))
    z, cand = _inputs(m, data, 3, 3)
    cand = torch.stack([cand[:, 0], cand[:, 0] + 3, cand[:, 0] + 7], 1)
    env = data.test_env
    for b in (1, 3):
        for _ in range(2):
            _search(prior, z[:b], cand[:b], env[:b])


@pytest.mark.parametrize("max_bytes", [256 * 2**20, 2**15, 2**16])
def test_large_factors_single_and_per_value_batches_equal_per_call(big, max_bytes):
    """r >= VIEW_RANK: a single prediction reads the kept factors in place (2**16: a
    factor row does not fit, formed per call); a batch whose maps do not fit (2**15,
    2**16) or that needs gradients takes the per-value path."""
    m, data = big
    prior = m.prior.replace(strategy=KeptTables(max_bytes=max_bytes))
    obs, _ = data.observe(30)
    z, _ = m.standardise_observed(obs)
    z = z[:3]
    cand = prior.candidates(prior.dtw(z).t_star.to(z.dtype))
    env = data.test_env[:3]
    for b in (1, 2, 3):
        _search(prior, z[:b], cand[:b], env[:b])
    _search(prior, z[:2].clone().requires_grad_(True), cand[:2], env[:2])


def test_an_in_place_edit_of_the_likelihood_gives_new_kept_factors(big, models, small_toy):
    """The kept factors hold the e* rows' Lambda: after an in-place edit of the likelihood
    (a new token) the search uses the edited one's, on the in-place read (r >= VIEW_RANK)
    and the per-t* tables."""
    cases = [(big[0], big[1], 30, 2**26), (models["eaip"], small_toy, 25, 2**20)]
    for m0, d, n_obs, max_bytes in cases:
        m = copy.deepcopy(m0)
        prior = m.prior.replace(strategy=KeptTables(max_bytes=max_bytes))
        obs, _ = d.observe(n_obs)
        z, _ = m.standardise_observed(obs)
        env = d.test_env
        cand = prior.candidates(prior.dtw(z).t_star.to(z.dtype))
        for b in (1, 2):
            _search(prior, z[:b], cand[:b], env[:b])
        with torch.no_grad():
            m.env_likelihood.weight.mul_(3.0)
        for b in (1, 2):
            _search(prior, z[:b], cand[:b], env[:b])
