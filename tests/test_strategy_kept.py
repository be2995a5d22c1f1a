"""KeptTables (eaip_torch/strategy.py) against PerCall and exact references on the routes
the default prediction does not take: a unit or tensor noise variance, batches whose maps do
not fit the budget, the candidate-set budget at its border, prepare (IP and EaIP),
relinearisation and latent ranks from VIEW_RANK on. Kept tables are a cache: each
prediction must equal the per-call one to rounding. Written to kill the mutants that
survived the strategy's subset (see docs/mutation-report.md)."""

import copy

import pytest
import torch
from conftest import module_scope, tol

import eaip_torch as ep
from eaip_torch import engine, strategy
from eaip_torch.primitives import Prediction
from eaip_torch.strategy import VIEW_RANK, KeptTables, PerCall

F64 = torch.float64


@pytest.fixture(scope=module_scope)
def ip(small_toy):
    # the kept search around DTW (phase_search="dtw"); the default global search's kept
    # tables are held equal to per-call maths by test_memo_property
    m = ep.InteractionPrimitive(observed_dofs=[0, 1], noise_var=1e-3, phase_search="dtw")
    return m.fit(small_toy.train, lengths=small_toy.train_lengths)


@pytest.fixture(scope=module_scope)
def eaip(small_toy):
    m = ep.EnvironmentAdaptiveIP(
        observed_dofs=[0, 1], noise_var=1e-3, env_noise_var=0.05, phase_search="dtw"
    )
    return m.fit(small_toy.train, small_toy.train_env, lengths=small_toy.train_lengths)


@pytest.fixture(scope=module_scope)
def eaip2(small_toy):
    """An EaIP with two environment components (k = 2: the toy's e* and its square)."""
    env = torch.cat([small_toy.train_env, small_toy.train_env.square() / 100], 1)
    m = ep.EnvironmentAdaptiveIP(
        observed_dofs=[0, 1], noise_var=1e-3, env_noise_var=0.05, phase_search="dtw"
    )
    return m.fit(small_toy.train, env, lengths=small_toy.train_lengths)


def _prediction(prior, obs, env=None):
    """The prediction of the fitted state ``prior`` from frames ``obs`` (B, T', n) in original
    units: the model's predict on that state."""
    return Prediction.from_prior(prior, obs, env)


def _same(a, b, tol):
    """The same t*, and mean and band equal to ``tol`` relative to the largest value."""
    assert torch.equal(a.t_star, b.t_star)
    for x, y in ((a.mean, b.mean), (a.std, b.std)):
        scale = float(y.abs().max())
        assert float((x - y).abs().max()) <= tol * scale, float((x - y).abs().max()) / scale


def _pred_tol(p, n_obs, n=2):
    """A prediction formed two ways (kept or per call, batched or not), relative to its size:
    the frames' sums over T' n rows, solved with C = I + Lambda (p's factor),
    eps T' n cond(C) with the margin."""
    return tol(F64, size=n_obs * n, cond=float(p.precision_condition.max()))


def _nbytes(entry):
    return sum(x.nbytes for x in entry if torch.is_tensor(x))


def test_kept_single_prediction_at_unit_noise_float_and_tensor_equals_per_call(ip, small_toy):
    """noise_var = 1 (log R = 0) as a float and as a 0-dim tensor: the kept single
    prediction's candidate search (its log det R term) chooses the per-call t*."""
    obs, _ = small_toy.observe(25)
    z, _ = ip.standardise_observed(obs)
    for noise in (1.0, torch.tensor(1.0, dtype=torch.float64)):
        kept = ip.prior.replace(noise_var=noise)
        assert isinstance(kept.strategy, KeptTables)
        per_call = kept.replace(strategy=PerCall())
        for i in range(z.shape[0]):
            a, b = _prediction(kept, obs[i : i + 1]), _prediction(per_call, obs[i : i + 1])
            # the same products in both strategies here: measured 0
            _same(a, b, _pred_tol(b, 25))
        # the batch search (its log det R term), kept maps: measured 1.3e-16 relative
        b = _prediction(per_call, obs)
        _same(_prediction(kept, obs), b, _pred_tol(b, 25))


@pytest.mark.parametrize("refine", [0.25, 0.0])
def test_a_batch_whose_maps_do_not_fit_takes_the_per_value_path_and_equals_per_call(
    ip, small_toy, refine
):
    """A budget too small for the batch maps: batches of 2 and 3 items with their own t*
    (one candidate each, or several) are searched per distinct value, as PerCall does."""
    obs, _ = small_toy.observe(40)
    base = ip.prior.replace(phase_refine=refine)
    kept = base.replace(strategy=KeptTables(max_bytes=40000))
    r, n, m = kept.rank, 2, 40 * 2
    assert (m + n + 2) * (r + 1 + n) * 8 > 40000 // 8  # the maps are not kept
    per_call = base.replace(strategy=PerCall())
    for b in (2, 3):
        want = _prediction(per_call, obs[:b])
        assert len(set(want.t_star.tolist())) == b  # the items' t* differ
        # the same products in both strategies here: measured 0
        _same(_prediction(kept, obs[:b]), want, _pred_tol(want, 40))


def test_a_candidate_set_is_kept_exactly_when_it_fits_a_128th_of_the_budget(ip, small_toy):
    """candidate_set's documented border: a set of S bytes is kept under max_bytes = 128 S
    and not under 128 S - 1; the predictions are the per-call ones either way."""
    obs, _ = small_toy.observe(25)
    obs = obs[:1]
    per_call = ip.prior.replace(strategy=PerCall())
    want = _prediction(per_call, obs)
    probe = ip.prior.replace(strategy=KeptTables())
    _prediction(probe, obs)
    sets = [v for k, v in probe.strategy.tables.items() if k[0] == "set"]
    assert len(sets) == 1
    size = _nbytes(sets[0])
    for budget, kept_set in ((128 * size, True), (128 * size - 1, False)):
        prior = ip.prior.replace(strategy=KeptTables(max_bytes=budget))
        got = _prediction(prior, obs)
        assert any(k[0] == "set" for k in prior.strategy.tables) is kept_set, budget
        # kept and per-call maths: measured 1.3e-16 relative
        _same(got, want, _pred_tol(want, 25))


def test_prepare_fills_every_t_star_and_its_tables_give_the_per_call_prediction(
    ip, eaip2, small_toy
):
    """prepare(T') fills the factors, C^-1 and band of every t* in 2 ... T (IP, and EaIP
    with the e* rows' Lambda in them, k = 2 components); a prediction afterwards fills
    nothing new of them, and its mean and band are the per-call ones."""
    obs, _ = small_toy.observe(25)
    env2 = torch.cat([small_toy.test_env, small_toy.test_env.square() / 100], 1)
    for model, env in ((ip, None), (eaip2, env2)):
        m = copy.deepcopy(model)
        m.prepare(25)
        tables = m.prior.strategy.tables
        kinds = ("chol", "cinv", "latent std")
        masks = {k: v[-1].clone() for k, v in tables.items() if k[0] in kinds}
        assert {k[0] for k in masks} == set(kinds)
        for k, known in masks.items():
            assert known.shape[0] == m.length + 1, k  # whole tables at the default budget
            assert bool(known[2:].all()), k
        ref = copy.deepcopy(model)
        ref.keep_tables = False
        for x, e in ((obs, env), (obs[0], None if env is None else env[0])):
            got, want = m.predict(x, env=e), ref.predict(x, env=e)
            # kept and per-call maths: measured <= 1.9e-15 relative
            _same(got, want, _pred_tol(want, 25))
        after = {k: v[-1] for k, v in tables.items() if k[0] in kinds}
        assert after.keys() == masks.keys()
        assert all(torch.equal(after[k], masks[k]) for k in masks)


def test_relinearising_a_linear_likelihood_kept_and_per_call_change_nothing(eaip, small_toy):
    """env_iterations = 2 with the linear likelihood: the frames' Lambda comes from
    frames_information_matrix (kept grams / noise, or per call) and the prediction is the one of
    env_iterations = 1, for both strategies."""
    obs, _ = small_toy.observe(25)
    env = small_toy.test_env
    once = _prediction(eaip.prior.replace(strategy=PerCall()), obs, env)
    for strat in (KeptTables(), PerCall()):
        twice = eaip.prior.replace(env_iterations=2, strategy=strat)
        for sl in (slice(0, 1), slice(None)):
            got = _prediction(twice, obs[sl], env[sl])
            assert torch.equal(got.t_star, once.t_star[sl])
            scale = float(once.mean.abs().max())
            # relinearised at the posterior mean: measured <= 1.1e-15 of the largest value
            err = float((got.mean - once.mean[sl]).abs().max())
            assert err <= _pred_tol(once, 25) * scale, (strat, err / scale)


@pytest.mark.parametrize("max_bytes", [256 * 2**20, 2**23])
def test_a_latent_rank_from_the_view_rank_on_reads_the_kept_factors_in_place(max_bytes):
    """r >= VIEW_RANK (an EaIP: the e* rows' Lambda is in each factor): a single
    prediction's search reads each kept factor as a view (_chol_views); cold and warm, it
    equals the per-call prediction. With 2**23 bytes each factor is a block of its own, and
    a block dropped between its fill and its read (another thread's prediction making room)
    is formed afresh."""
    data = ep.data.make_toy_data(n_train_per_object=20, n_test_per_object=1, length=80, seed=5)
    m = ep.EnvironmentAdaptiveIP([0, 1], n_basis=30, noise_var=1e-3, env_noise_var=0.05)
    m.fit(data.train, data.train_env, lengths=data.train_lengths)
    assert m.prior.rank >= VIEW_RANK
    obs, _ = data.observe(30)
    env = data.test_env
    kept = m.prior.replace(strategy=KeptTables(max_bytes=max_bytes))
    per_call = kept.replace(strategy=PerCall())
    strat = kept.strategy
    for drop in (False, True):
        if drop:
            real = strat.block

            def dropping(key, *args, real=real):
                entry = real(key, *args)
                if key[0] == "chol":
                    strat.tables.pop(key, None)  # dropped as soon as it is read
                return entry

            strat.block = dropping
        for i in (0, 1):
            want = _prediction(per_call, obs[i : i + 1], env[i : i + 1])
            for _ in range(2):  # cold, then warm
                # kept and per-call maths: measured <= 9.2e-16 relative
                got = _prediction(kept, obs[i : i + 1], env[i : i + 1])
                _same(got, want, _pred_tol(want, 30))
        # the factors were kept as blocks of their own (and, dropped after each read, are not)
        assert any(k[0] == "chol" for k in strat.tables) is not drop


def test_frames_information_matrix_is_the_frames_lambda_of_the_chosen_t_star(ip, small_toy):
    """frames_information_matrix (the frames' Lambda that relinearisation reads where the
    search left it out) equals the Lambda of the frames' Information at the same t*, for both
    strategies."""
    obs, _ = small_toy.observe(25)
    z, _ = ip.standardise_observed(obs)
    prior = ip.prior
    t_star = torch.tensor([40, 70, 41])
    want = engine.candidate_frames_information(prior, z[:3], t_star[:, None]).lam[:, 0]
    one = engine.candidate_frames_information(prior, z[:1], t_star[:1, None]).lam[:, 0]
    scale = float(want.abs().max())
    # the same Gram product (kept or not), a sum over T' n = 50 rows: eps 50 of the largest
    # entry allows it reordered (measured 0)
    atol = tol(F64, size=25 * 2) * scale
    torch.testing.assert_close(one, want[:1], rtol=0, atol=atol)
    for strat in (PerCall(), KeptTables()):
        got = engine.frames_information_matrix(prior.replace(strategy=strat), 25, t_star)
        torch.testing.assert_close(got, want, rtol=0, atol=atol)


def test_prepare_after_an_in_place_edit_of_the_likelihood_gives_the_edited_band(eaip2, small_toy):
    """prepare, an in-place edit of the likelihood's weight (a new state: new kept
    entries), prepare again: the predictions read the bands of the edited likelihood."""
    obs, _ = small_toy.observe(25)
    env = torch.cat([small_toy.test_env, small_toy.test_env.square() / 100], 1)
    m = copy.deepcopy(eaip2)
    m.prepare(25)
    with torch.no_grad():
        m.env_likelihood.weight.mul_(3.0)
    m.prepare(25)
    ref = copy.deepcopy(m)
    ref.keep_tables = False
    for x, e in ((obs, env), (obs[0], env[0])):
        # kept and per-call maths: measured <= 1.6e-15 relative
        want = ref.predict(x, env=e)
        _same(m.predict(x, env=e), want, _pred_tol(want, 25))


def test_prepare_under_a_budget_too_small_for_a_band_keeps_none(ip, small_toy):
    """A budget whose eighth is below one band row (T N floats and a mask byte): prepare
    keeps factor tables (C's factors or C^-1, whichever it formed last: the budget holds a
    few dozen of their rows) but no band, and the predictions are the per-call ones."""
    row = ip.length * ip.n_dofs * 8 + 1
    m = copy.deepcopy(ip)
    m.prediction_strategy = KeptTables(max_bytes=8 * row - 8)
    m.prepare(25)
    tables = m.prior.strategy.tables
    assert not any(k[0] == "latent std" for k in tables)
    assert any(k[0] in ("chol", "cinv") for k in tables)
    ref = copy.deepcopy(ip)
    ref.keep_tables = False
    obs, _ = small_toy.observe(25)
    # the same products in both strategies here: measured 0
    want = ref.predict(obs)
    _same(m.predict(obs), want, _pred_tol(want, 25))


def test_percall_band_is_the_band_of_the_given_factor_and_the_kept_one(ip, small_toy):
    """engine.band with a PerCall memo (no prediction of PerCall calls it, as PerCall keeps
    nothing) is the band of the factor it is given, the kept band of the same factors."""
    obs, _ = small_toy.observe(25)
    z, _ = ip.standardise_observed(obs)
    kept = ip.prior.replace(strategy=KeptTables())
    t = _prediction(kept, obs).t_star.reshape(-1)
    # the factors of C = I + Lambda of the frames placed for each t*, by condition_latent on
    # their rows
    rows, resid, noise = kept.position_rows(z, kept.placement_indices(25, t), z[:, 0])
    _, chol = ep.condition_latent(rows, resid, noise.expand(rows.shape[-2]))
    got = engine.band(kept.replace(strategy=PerCall()), 25, ("no env",), t, chol)
    want = engine.band(kept, 25, ("no env",), t, chol)
    # the same band formula on the same factors, sums of r terms (measured 0)
    torch.testing.assert_close(got, want, rtol=tol(F64, size=kept.rank), atol=0)


def test_kept_predictions_with_two_e_star_components_equal_per_call(eaip2, small_toy):
    """k = 2 e* components, nothing prepared (the e* rows whitened on first use): single and
    batched kept predictions are the per-call ones."""
    obs, _ = small_toy.observe(25)
    env = torch.cat([small_toy.test_env, small_toy.test_env.square() / 100], 1)
    m = copy.deepcopy(eaip2)
    ref = copy.deepcopy(eaip2)
    ref.keep_tables = False
    for x, e in ((obs[0], env[0]), (obs, env)):
        # kept and per-call maths: measured <= 1.1e-15 relative
        want = ref.predict(x, env=e)
        _same(m.predict(x, env=e), want, _pred_tol(want, 25))


def test_a_band_formed_without_a_factor_uses_the_e_star_rows_lambda(eaip2, small_toy):
    """std with no factor given (prepare's call) on a strategy that keeps nothing yet forms
    the factors itself, with the e* rows' Lambda at the prior mean: the band of the
    per-call prediction at the same t*."""
    obs, _ = small_toy.observe(25)
    env = torch.cat([small_toy.test_env, small_toy.test_env.square() / 100], 1)
    z, _ = eaip2.standardise_observed(obs)
    # the band of the rollout from the start, which the strategy keeps (the continuation's
    # terms are added by the Prediction)
    per_call = _prediction(eaip2.prior.replace(strategy=PerCall(), from_present=False), obs, env)
    kept = eaip2.prior.replace(strategy=KeptTables())
    # the token the strategy keeps the e* rows' whitened form under (the same for every e*)
    token = engine.env_information(kept, kept.check_env(env, z.shape[0]))[1]
    band = engine.band(kept, 25, token, per_call.t_star, None)
    # the kept factors and the per-call ones: measured 3.7e-16 relative
    want = per_call.band(noise=False)
    torch.testing.assert_close(band, want, rtol=_pred_tol(per_call, 25), atol=0)


@pytest.mark.parametrize("cls", [KeptTables, PerCall])
def test_every_chunk_size_of_a_batched_search_gives_the_same_prediction(
    ip, small_toy, monkeypatch, cls
):
    """The chunk of a batched search only bounds its temporaries (strategy.CHUNK_ELEMENTS
    elements): with the budget lowered, chunk gives an int in 1 ... B (1 where no item fits,
    B where all do), the search runs in ceil(B / chunk) chunks, and the t*, mean and band
    are those of the unchunked batch (chunks of one: each item predicted alone). The test
    that shows every chunk size gives the same result (mutants that only resize chunks).

    B = 8 (the toy's 6 and 2 again), so that 2**16 elements hold PerCall's position rows of
    every t* ((T - 1) T' n r = 65450 here: the branch whose items take less) but not the
    whole batch."""
    obs, _ = small_toy.observe(25)
    obs = torch.cat([obs, obs[:2]])
    z, _ = ip.standardise_observed(obs)
    b = z.shape[0]
    prior = ip.prior.replace(strategy=cls())
    whole = _prediction(prior, obs)
    cand = prior.candidates(prior.dtw(z).t_star.to(z.dtype))
    token = ("no env",)
    seen = set()
    for budget in (1, 2**7, 2**9, 2**13, 2**16, 2**22):
        monkeypatch.setattr(strategy, "CHUNK_ELEMENTS", budget)
        p = prior.replace(strategy=cls())
        chunk = engine.batch_chunk(p, z, cand, token)
        assert type(chunk) is int and 1 <= chunk <= b, (budget, chunk)
        if budget == 1:
            assert chunk == 1  # no item fits: one at a time
        if budget == 2**22:
            assert chunk == b  # the default: the whole batch at once
        if chunk in seen:
            continue  # the prediction depends on the chunk size alone
        seen.add(chunk)
        calls = []
        real = engine.candidate_information

        def counting(prior_, observed, *args, real=real, calls=calls):
            calls.append(observed.shape[0])
            return real(prior_, observed, *args)

        with monkeypatch.context() as mp:
            mp.setattr(engine, "candidate_information", counting)
            got = _prediction(p, obs)
        assert calls == [min(chunk, b - i) for i in range(0, b, chunk)], (chunk, calls)
        # the same per-item maths in smaller batches (or alone): measured <= 1.9e-15 relative
        _same(got, whole, _pred_tol(whole, 25))
    assert len(seen) == 3, seen  # one at a time, the whole batch and a size between


@pytest.mark.parametrize("extra", [0, 1])
def test_a_batch_at_the_maps_budget_border_keeps_the_maps_exactly_when_they_fit(
    ip, small_toy, extra, monkeypatch
):
    """A budget whose eighth is one batch map's bytes without (extra = 0) or with (extra =
    1) its mask byte: the batch search keeps the maps exactly in the second case, as
    the memo's layout counts them, and the batch prediction is the per-call one in both (at 0:
    TypeError before the fix of the border)."""
    obs, _ = small_toy.observe(25)
    r, n, m = ip.prior.rank, 2, 25 * 2
    row = (m + n + 2) * (r + 1 + n) * 8
    kept = ip.prior.replace(strategy=KeptTables(max_bytes=8 * (row + extra)))
    got_maps = []
    real = engine.kept_batch_maps
    monkeypatch.setattr(
        engine, "kept_batch_maps", lambda *a: got_maps.append(real(*a)) or got_maps[-1]
    )
    want = _prediction(ip.prior.replace(strategy=PerCall()), obs)
    got = _prediction(kept, obs)
    # the maps in one row a block: 8 blocks fit the budget, the batch's values are more
    assert bool(got_maps) is bool(extra) and all(x is not None for x in got_maps)
    # the same products in both strategies here: measured 0 (extra = 0), 1.3e-16 relative (1)
    _same(got, want, _pred_tol(want, 25))


@pytest.mark.parametrize("n_cand", [2, 1])
def test_a_batch_search_over_one_or_two_candidates_equals_per_call(ip, small_toy, n_cand):
    """phase_candidates = 2 (t_dtw x 0.75 and x 1.25; some items take the second) and 1 (the
    search's fast path of one candidate): the kept batch search (its maps) gives the
    per-call t*, mean and band."""
    obs, _ = small_toy.observe(25)
    z, _ = ip.standardise_observed(obs)
    base = ip.prior.replace(phase_candidates=n_cand)
    want = _prediction(base.replace(strategy=PerCall()), obs)
    kept = base.replace(strategy=KeptTables())
    got = _prediction(kept, obs)
    assert any(k[0] == "maps" for k in kept.strategy.tables)  # the batch search's path
    if n_cand == 2:
        cand = base.candidates(base.dtw(z).t_star.to(z.dtype))
        assert not torch.equal(want.t_star, cand[:, 0].long())  # not all the first candidate
    # kept and per-call maths: measured <= 1.3e-16 relative
    _same(got, want, _pred_tol(want, 25))


def test_a_float32_batch_under_a_float64_default_is_the_float32_one(ip, small_toy):
    """torch's default dtype float64 and a float32 model: the kept batch search (no e*: its
    zero e* information made in the model's dtype) gives the prediction of the float32
    default, in float32."""
    obs, _ = small_toy.observe(25)
    m32 = copy.deepcopy(ip).float()
    want = m32.predict(obs)
    default = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        m32.keep_tables = False
        m32.keep_tables = True  # a fresh strategy: nothing kept from the float32 run
        got = m32.predict(obs)
    finally:
        torch.set_default_dtype(default)
    assert got.mean.dtype == torch.float32
    # the same float32 products in the same order, whatever the default dtype: exactly
    torch.testing.assert_close(got.mean, want.mean, rtol=0, atol=0)
    torch.testing.assert_close(got.std, want.std, rtol=0, atol=0)


@pytest.mark.parametrize("max_bytes", [256 * 2**20, 0])
def test_the_kept_placement_is_the_prior_s(ip, max_bytes):
    """engine.kept_placement (T' frames placed for each candidate t*, unsorted and repeated)
    is FittedPrior.placement itself, dtypes and shapes included: formed, read back, and
    (max_bytes = 0: no row fits) formed per call."""
    prior = ip.prior.replace(strategy=KeptTables(max_bytes=max_bytes))
    c = torch.tensor([40, 2, ip.length, 40, 77])
    want = prior.placement(25, c)
    for _ in range(2):  # formed, then read from the kept table
        got = engine.kept_placement(prior, 25, c)
        assert len(got) == len(want)
        for x, y in zip(got[:6], want[:6], strict=True):
            assert x.dtype == y.dtype and torch.equal(x, y)
        assert got[6] == want[6]
    assert any(k[0] == "place" for k in prior.strategy.tables) is (max_bytes > 0)


def test_the_continuation_s_pieces_are_kept_by_the_strategy_alone(ip, small_toy):
    """The continuation from the present (default) of a single prediction keeps its pieces of
    (T', t*) (the line's table rows, the band's extra terms) in the strategy's tables, under
    its budget: KeptTables keeps them and reads them back unchanged; PerCall and a budget of
    0 keep nothing. PerCall is the memo that keeps nothing: the same prediction as a budget
    of 0 to the last bit (the same functions of the same inputs), and the kept one to
    rounding (a kept candidate set takes the route of one product against its rows)."""
    obs, _ = small_toy.observe(25)
    kept = ip.prior.replace(strategy=KeptTables())
    first = _prediction(kept, obs[:1])
    assert first.std.shape == first.mean.shape  # the band's terms form when it is read
    kinds = {k[0] for k in kept.strategy.tables}
    assert {"present", "band"} <= kinds, kinds
    again = _prediction(kept, obs[:1])  # read back from the tables
    assert torch.equal(again.mean, first.mean) and torch.equal(again.std, first.std)
    per_call = _prediction(ip.prior.replace(strategy=PerCall()), obs[:1])
    zero = ip.prior.replace(strategy=KeptTables(0))
    none = _prediction(zero, obs[:1])
    assert zero.strategy.tables == {} and zero.strategy.consts == {}
    assert torch.equal(per_call.t_star, none.t_star)
    assert torch.equal(per_call.mean, none.mean) and torch.equal(per_call.std, none.std)
    _same(per_call, first, _pred_tol(first, 25))
