"""load_state_dict, load and to_empty (nn.Module._apply) of the models: files of earlier
versions, strict / assign, partial loads, and the fitted state in use never written to (issue
15, mutation testing).

The files of earlier versions are built from today's state by the changes each version
lacked (their layouts are in git history):

* before the engine (e996632): no ``n_sample`` / ``dropped_variance``; the factor had one
  column per demonstration, (Theta - mu)^T / sqrt(S), then the cov_reg columns;
* before noise_var="auto" (998f177) and cov_reg="auto" (4ddd271): no noise-selection and no
  cov_reg buffers.
"""

from __future__ import annotations

import io
import math
import re

import pytest
import torch
from conftest import module_scope, tol

import eaip_torch as ep
from eaip_torch.environment import LinearEnvironmentLikelihood
from eaip_torch.primitives import FORMAT

# what fit records of its searches (noise_var, cov_reg and frame_correlation "auto"), by their
# state_dict names: files of earlier versions lack them, and a fit with fixed values leaves
# them empty
SELECTION_BUFFERS = ("noise_selected", "noise_curve", "env_noise_curve", "noise_folds")
COV_REG_BUFFERS = ("cov_reg_selected", "cov_reg_curve")
CORRELATION_BUFFERS = ("correlation_selected", "correlation_curve")

# explicit noise levels: fast fits whose state does not depend on a search
FIXED = {"noise_var": 1e-2}
ENV_FIXED = {"noise_var": 1e-2, "env_noise_var": 0.05}


@pytest.fixture(scope=module_scope)
def ip_reg(small_toy):
    """An IP with shrinkage (its factor has S - 1 sample columns and d regularised ones)."""
    m = ep.InteractionPrimitive([0, 1], n_basis=10, cov_reg=0.05, **FIXED)
    return m.fit(small_toy.train, lengths=small_toy.train_lengths)


@pytest.fixture(scope=module_scope)
def eaip(small_toy):
    """An EaIP whose every setting differs from the default where a load could lose it:
    a truncated factor (max_rank, so dropped_variance > 0) and a likelihood of its own."""
    m = ep.EnvironmentAdaptiveIP([0, 1], max_rank=3, env_ridge=0.5, **ENV_FIXED)
    return m.fit(small_toy.train, small_toy.train_env, lengths=small_toy.train_lengths)


def _fresh(m):
    """An unfitted model of ``m``'s config: its constructor arguments, an EaIP's likelihood
    rebuilt from its saved spec (as ``load`` does): ``from_config``."""
    return type(m).from_config(m.config)


def test_from_config_rebuilds_the_settings_unfitted_and_refits_to_the_same_model(eaip, small_toy):
    """from_config(config) is an unfitted model of the same settings (its likelihood rebuilt
    from the spec, not the fitted object); fitted on the same demonstrations it is the same
    model: the same buffers, and the same predictions."""
    fresh = type(eaip).from_config(eaip.config)
    assert not fresh.is_fitted and fresh.config == eaip.config
    assert fresh.env_likelihood is not eaip.env_likelihood
    fresh.fit(small_toy.train, small_toy.train_env, lengths=small_toy.train_lengths)
    got, want = fresh.state_dict(), eaip.state_dict()
    assert got.keys() == want.keys()
    assert all(got[k].shape == want[k].shape and got[k].dtype == want[k].dtype for k in want)
    # the same operations on the same data (bit-equal here); a BLAS whose rounding follows
    # memory alignment may differ by the solve's rounding, eps T N cond(C) of each's largest entry
    pm = _predict(eaip, small_toy)
    rel = tol(torch.float64, size=pm.mean.numel() // 2, cond=float(pm.precision_condition.max()))
    assert_same_predictions(fresh, eaip, small_toy, rtol=rel)


def _predict(m, data):
    obs = data.observe(30)[0][:2]  # two test demonstrations, their first 30 frames
    return m.predict(obs, env=data.test_env[:2]) if m.uses_env else m.predict(obs)


def assert_same_state(got: dict, want: dict) -> None:
    """Same keys, and each tensor of the same dtype, shape and values."""
    assert sorted(got) == sorted(want)
    for k, v in want.items():
        assert (got[k].dtype, got[k].shape) == (v.dtype, v.shape), k
        assert torch.equal(got[k], v), k


def assert_same_predictions(a, b, data, rtol=0.0) -> None:
    """The same mean, band, t* and posterior over theta (to ``rtol`` of each's largest entry)."""
    pa, pb = _predict(a, data), _predict(b, data)
    assert torch.equal(pa.t_star, pb.t_star)
    for x, y in (
        (pa.mean, pb.mean),
        (pa.std, pb.std),
        (pa.posterior.mean, pb.posterior.mean),
        (pa.posterior.covariance_matrix, pb.posterior.covariance_matrix),
    ):
        assert x.dtype == y.dtype == torch.float64
        torch.testing.assert_close(x, y, rtol=0, atol=rtol * float(y.abs().max()))


def _write(path, m, state, config=None):
    """A model file as ``save`` writes it, with the given state (and config)."""
    payload = {
        "format": FORMAT,
        "class": type(m).__name__,
        "config": m.config if config is None else config,
        "state_dict": state,
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    path.write_bytes(buf.getvalue())
    return path


# --- files of earlier versions ---------------------------------------------------------------


def test_a_file_of_the_first_version_loads_and_predicts_as_the_model_it_came_from(
    ip_reg, small_toy, tmp_path
):
    m = ip_reg
    sd = m.state_dict()
    s, n_sample = m.demo_theta.shape[0], int(m.n_sample)
    assert n_sample == s - 1  # today: min(S - 1, d) sample columns
    old = {
        k: v
        for k, v in sd.items()
        if k not in ("n_sample", "dropped_variance", *SELECTION_BUFFERS, *COV_REG_BUFFERS)
    }
    # its factor: one column per demonstration, then the same cov_reg columns
    centred = (m.demo_theta - m.theta_mean).T / math.sqrt(s)
    old["theta_factor"] = torch.cat([centred, m.theta_factor[:, n_sample:]], dim=1)
    config = m.config
    del config["max_rank"]  # (max_rank came later)
    loaded = ep.InteractionPrimitive.load(_write(tmp_path / "v0.pt", m, old, config))
    # the migration: S sample columns, nothing dropped, the later buffers empty
    assert loaded.n_sample.dtype == torch.int64 and int(loaded.n_sample) == s
    want = dict(sd, theta_factor=old["theta_factor"], n_sample=torch.tensor(s))
    assert_same_state(loaded.state_dict(), want)
    # the same Sigma in one more latent column: the same predictions to rounding (measured:
    # at most 6.7e-15 of the largest entry, the posterior mean's; the trajectory's 2.0e-15)
    # the factor's extra (zero) column sums in another order: eps T N cond(C) of each's
    # largest entry, C = I + Lambda of the prediction (measured 4.2e-15 of it)
    pm = _predict(m, small_toy)
    rel = tol(torch.float64, size=pm.mean.numel() // 2, cond=float(pm.precision_condition.max()))
    assert_same_predictions(loaded, m, small_toy, rtol=rel)
    got, ref = loaded.summary(), m.summary()
    assert got.pop("rank") == ref.pop("rank") + 1  # the factor's extra column
    assert got == ref
    # training's reg_scale scales the cov_reg columns only: the same Sigma as today's model
    k = torch.tensor(2.0, dtype=torch.float64)
    f_old = loaded.prior.replace(reg_scale=k).theta_factor
    f_new = m.prior.replace(reg_scale=k).theta_factor
    sig_new = f_new @ f_new.T
    # sums over the factor's r columns (measured 1.7e-16 of the largest entry)
    atol = tol(torch.float64, size=f_old.shape[1]) * float(sig_new.abs().max())
    torch.testing.assert_close(f_old @ f_old.T, sig_new, rtol=0, atol=atol)


@pytest.mark.parametrize("fixture", ["ip_reg", "eaip"])
def test_a_state_before_noise_selection_loads_as_the_model_it_came_from(
    fixture, request, small_toy
):
    """A state dict of 998f177^ (no noise-selection, no cov_reg buffers): the missing buffers
    come back empty, in float64, as a fit with fixed noise levels leaves them."""
    m = request.getfixturevalue(fixture)
    sd = m.state_dict()
    old = {k: v for k, v in sd.items() if k not in SELECTION_BUFFERS + COV_REG_BUFFERS}
    loaded = _fresh(m)
    result = loaded.load_state_dict(old)
    assert result.missing_keys == [] and result.unexpected_keys == []
    assert_same_state(loaded.state_dict(), sd)
    assert_same_predictions(loaded, m, small_toy)
    assert loaded.summary() == m.summary()


# --- today's files ---------------------------------------------------------------------------


def test_save_and_load_keep_a_truncated_factor_and_the_likelihood_config(eaip, small_toy, tmp_path):
    m = eaip
    assert int(m.n_sample) == 3 and float(m.dropped_variance) > 0  # max_rank=3 dropped some
    m.save(tmp_path / "m.pt")
    loaded = ep.EnvironmentAdaptiveIP.load(tmp_path / "m.pt")
    # the likelihood rebuilt from its spec in the config (ridge 0.5, sigma_e^2 0.05)
    assert loaded.config == m.config
    assert loaded.env_likelihood.config == {"ridge": 0.5, "noise_var": 0.05, "min_noise_var": 1e-4}
    assert_same_state(loaded.state_dict(), m.state_dict())
    assert_same_predictions(loaded, m, small_toy)
    assert loaded.summary() == m.summary()


def test_an_eaip_file_without_a_likelihood_spec_loads_with_the_default_likelihood(
    eaip, small_toy, tmp_path
):
    """A config with no ``env_likelihood`` builds the constructor's default (the linear
    regression of eq 16), which then takes the file's fitted weights."""
    config = eaip.config
    del config["env_likelihood"]
    path = _write(tmp_path / "m.pt", eaip, eaip.state_dict(), config)
    loaded = ep.EnvironmentAdaptiveIP.load(path)
    assert type(loaded.env_likelihood) is LinearEnvironmentLikelihood
    assert loaded.env_likelihood.config == LinearEnvironmentLikelihood(noise_var="auto").config
    assert_same_state(loaded.state_dict(), eaip.state_dict())
    assert_same_predictions(loaded, eaip, small_toy)


@pytest.mark.parametrize("part", ["config", "state"])
def test_a_file_that_does_not_build_is_a_value_error_naming_it(part, ip_reg, tmp_path):
    config, state = ip_reg.config, ip_reg.state_dict()
    if part == "config":
        config["n_basis"] = 0
    else:
        state["theta_mean"] = state["theta_mean"][:-1]
    path = _write(tmp_path / f"bad_{part}.pt", ip_reg, state, config)
    with pytest.raises(ValueError, match=re.escape(str(path))):
        ep.InteractionPrimitive.load(path)


# --- strict, assign, partial loads -----------------------------------------------------------


def test_strict_refuses_an_unknown_key_and_strict_false_reports_it(ip_reg, small_toy):
    sd = dict(ip_reg.state_dict(), bogus=torch.zeros(2))
    with pytest.raises(RuntimeError, match=r'Unexpected key\(s\) in state_dict: "bogus"'):
        _fresh(ip_reg).load_state_dict(sd)  # strict by default, as torch's
    loaded = _fresh(ip_reg)
    result = loaded.load_state_dict(sd, strict=False)
    assert result.unexpected_keys == ["bogus"] and result.missing_keys == []
    assert_same_state(loaded.state_dict(), ip_reg.state_dict())
    assert_same_predictions(loaded, ip_reg, small_toy)


def test_a_state_whose_fit_chose_a_setting_is_refused_by_a_model_that_fixes_it(small_toy):
    """A state fitted with noise_var and frame_correlation "auto" holds their choices; a
    model built with either fixed would report its own value and predict with the state's.
    It is refused, naming both; the model stays unfitted; the way the message gives (build
    with "auto", then fix the value) predicts with the fixed value."""
    auto = ep.InteractionPrimitive([0]).fit(small_toy.train, lengths=small_toy.train_lengths)
    for kw, key in (
        ({"noise_var": 0.05}, "noise_selected"),
        ({"frame_correlation": 2.0}, "correlation_selected"),
    ):
        (setting,) = kw
        fixed = ep.InteractionPrimitive([0], **kw)
        with pytest.raises(ValueError, match=rf"state '{key}' holds the {setting} .* fixes"):
            fixed.load_state_dict(auto.state_dict())
        assert not fixed.is_fitted
        way = ep.InteractionPrimitive([0])
        way.load_state_dict(auto.state_dict())
        setattr(way, setting, kw[setting])
        assert getattr(way, setting) == kw[setting] == getattr(way.prior, setting)


def test_a_load_copies_the_tensors_and_assign_true_takes_them(ip_reg, small_toy):
    sd = {k: v.clone() for k, v in ip_reg.state_dict().items()}
    copied, taken = _fresh(ip_reg), _fresh(ip_reg)
    copied.load_state_dict(sd)
    taken.load_state_dict(sd, assign=True)
    for k, v in sd.items():
        if v.numel() == 0:  # (an empty tensor has no memory to compare)
            continue
        # (state_dict() detaches: a new tensor object over the same memory)
        assert taken.state_dict()[k].data_ptr() == v.data_ptr(), k
        assert copied.state_dict()[k].data_ptr() != v.data_ptr(), k
    assert_same_predictions(copied, ip_reg, small_toy)
    assert_same_predictions(taken, ip_reg, small_toy)


@pytest.mark.parametrize("fixture", ["ip_reg", "eaip"])
def test_a_load_of_nothing_with_strict_false_leaves_an_unfitted_model(fixture, request):
    """Every fitted buffer it did not receive is empty, in the dtype it had: no stale fitted
    state, and the model is not fitted (predict raises)."""
    fitted = request.getfixturevalue(fixture)
    m = _fresh(fitted)
    m.load_state_dict(fitted.state_dict())
    before = {k: v.dtype for k, v in m.named_buffers(recurse=False)}
    result = m.load_state_dict({}, strict=False)
    # (those default to empty, and so does the phase prior of files that predate it)
    own = set(before) - {
        *SELECTION_BUFFERS,
        *COV_REG_BUFFERS,
        *CORRELATION_BUFFERS,
        "rate_prior",
    }
    assert own <= set(result.missing_keys)
    assert not m.is_fitted
    for k, v in m.named_buffers(recurse=False):
        assert v.numel() == 0 and v.dtype == before[k], k
    with pytest.raises(RuntimeError, match="not fitted"):
        m.predict(torch.zeros(5, 2), env=torch.zeros(1))


def test_an_unfitted_state_loads_into_a_fitted_model_and_unfits_it(ip_reg):
    m = _fresh(ip_reg)
    m.load_state_dict(ip_reg.state_dict())
    assert m.is_fitted
    m.load_state_dict(_fresh(ip_reg).state_dict())
    assert not m.is_fitted and m.theta_mean.numel() == 0


def test_a_load_never_writes_into_the_fitted_state_in_use(eaip, small_toy):
    """A prediction running during a load keeps the old state: the prior it holds, the
    likelihood's tensors included, are unchanged; the model's new prior is the loaded one."""
    m = _fresh(eaip)
    m.load_state_dict(eaip.state_dict())
    old = m.prior
    kept = {k: v.clone() for k, v in old.env_likelihood.state_dict().items()}
    loc = old.loc.clone()
    sd = eaip.state_dict()
    sd["loc"] = sd["loc"] + 1.0
    sd["env_likelihood.weight"] = sd["env_likelihood.weight"] * 2.0
    m.load_state_dict(sd)
    assert torch.equal(old.loc, loc)
    assert_same_state(old.env_likelihood.state_dict(), kept)
    assert torch.equal(m.prior.loc, sd["loc"])
    assert torch.equal(m.prior.env_likelihood.weight, sd["env_likelihood.weight"])


# --- to_empty: torch's nn.Module._apply ----------------------------------------------------


@pytest.mark.parametrize("recurse", [False, True])
def test_to_empty_passes_recurse_through_the_models_apply(recurse, eaip, small_toy):
    """The models' override of nn.Module._apply (a new fitted state after .to(), .double(),
    ...) passes ``recurse`` on to torch by keyword, as to_empty does: recurse=False replaces
    the model's own buffers and leaves its likelihood's alone, True replaces both. The state
    loaded back predicts as before."""
    m = _fresh(eaip)
    m.load_state_dict(eaip.state_dict())
    child = dict(m.env_likelihood.named_buffers())
    own = dict(m.named_buffers(recurse=False))
    m.to_empty(device="cpu", recurse=recurse)
    for k, v in m.env_likelihood.named_buffers():
        assert (v is child[k]) is not recurse, k
    for k, v in m.named_buffers(recurse=False):
        assert v is not own[k], k
    m.load_state_dict(eaip.state_dict())
    assert_same_predictions(m, eaip, small_toy)


@pytest.mark.parametrize("kind", ["ip", "eaip"])
def test_a_buffer_edited_in_place_predicts_as_the_state_it_writes(kind, small_toy):
    """What predicts is what ``save`` writes: every float buffer of a fitted model's
    state_dict, edited in place, gives the predictions of a fresh model loaded from the
    edited state_dict, or the same refusal (the buffers the fitted state is built from
    included, the phase prior's and the chosen kappa's among them)."""
    obs, _ = small_toy.observe(25)
    if kind == "ip":
        m = ep.InteractionPrimitive([0, 1]).fit(small_toy.train, lengths=small_toy.train_lengths)
        env = None
    else:
        m = ep.EnvironmentAdaptiveIP([0, 1]).fit(
            small_toy.train, small_toy.train_env, lengths=small_toy.train_lengths
        )
        env = small_toy.test_env[0]
    names = [n for n, b in m.named_buffers(recurse=False) if b.is_floating_point() and b.numel()]
    assert {"rate_prior", "correlation_selected", "theta_mean"} <= set(names), names
    for name in names:
        buf = getattr(m, name)
        kept = buf.clone()
        m.predict(obs[0], env=env)  # the fitted state in use, built before the edit
        with torch.no_grad():
            buf.view(-1)[0] += 2.0  # (the phase prior: its centre moves by a factor e^2)
        fresh = _fresh(m)
        try:
            try:
                fresh.load_state_dict(m.state_dict())
                want = fresh.predict(obs[0], env=env)
            except ValueError:
                with pytest.raises(ValueError):
                    m.predict(obs[0], env=env)
                continue
            got = m.predict(obs[0], env=env)
            # the same state built the same way: the same numbers
            assert torch.equal(got.t_star, want.t_star), name
            assert torch.equal(got.mean, want.mean) and torch.equal(got.std, want.std), name
        finally:
            with torch.no_grad():
                buf.copy_(kept)


def test_a_dtype_or_device_no_fitted_state_runs_in_is_refused_before_anything_moves(
    ip_reg, small_toy
):
    """.half(), .to(torch.bfloat16) and .to("meta") raise before any buffer moves: the model
    predicts on as it did (float16 used to be taken, then every predict failed in the phase
    search, and a failed move to meta left the buffers half moved)."""
    import copy

    m = copy.deepcopy(ip_reg)
    obs, _ = small_toy.observe(25)
    before = m.predict(obs[0]).mean
    for move, err in (
        (lambda: m.half(), TypeError),
        (lambda: m.to(torch.bfloat16), TypeError),
        (lambda: m.to("meta"), ValueError),
    ):
        with pytest.raises(err, match=r"float64|meta device"):
            move()
        assert all(b.dtype != torch.float16 and b.device.type == "cpu" for b in m.buffers())
        assert torch.equal(m.predict(obs[0]).mean, before)
    m.to(torch.float32)  # float32 is supported
    pred = m.predict(obs[0])
    assert pred.mean.dtype == torch.float32
    # a via-point's noise floor is float32's, and the message says so
    with pytest.raises(ValueError, match=r"precision float32 can factor.*float64 model"):
        pred.condition([m.length // 2], [[0.0]], dofs=[1], noise_var=1e-9)


def test_an_edit_through_data_is_taken_up_by_reloading_the_state_dict(small_toy):
    """An edit through ``.data`` bypasses the version counter the model watches, so the model
    cannot see it; the documented remedy, ``load_state_dict(state_dict())``, makes what
    predicts what ``save`` writes again."""
    obs, _ = small_toy.observe(25)
    env = small_toy.test_env[0]
    m = ep.EnvironmentAdaptiveIP([0, 1]).fit(
        small_toy.train, small_toy.train_env, lengths=small_toy.train_lengths
    )
    before = m.predict(obs[0], env=env).mean
    m.loc.data.add_(5.0)
    assert torch.equal(m.predict(obs[0], env=env).mean, before)  # not seen: the limitation
    m.load_state_dict(m.state_dict())
    fresh = _fresh(m)
    fresh.load_state_dict(m.state_dict())
    got = m.predict(obs[0], env=env).mean
    assert not torch.equal(got, before)
    assert torch.equal(got, fresh.predict(obs[0], env=env).mean)


@pytest.mark.parametrize(
    "fitted_with, loaded_into",
    [(0.1, 0.0), (0.0, 0.1), (0.2, 0.1)],
    ids=["shrunk-into-none", "none-into-shrunk", "other-shrinkage"],
)
def test_a_state_of_another_shrinkage_is_refused(small_toy, fitted_with, loaded_into):
    """A state's regularised columns are those of the cov_reg it was fitted with. A model whose
    config fixes another refused a shrunk state only when its own cov_reg was 0; a cov_reg=0.1
    model took an unshrunk state (or one of 0.2) and predicted with it while its config,
    summary and files said 0.1."""
    kw = dict(noise_var=0.01, frame_correlation=1.0, env_noise_var=0.5)
    fit = (small_toy.train, small_toy.train_env)
    state = ep.EnvironmentAdaptiveIP([0, 1], cov_reg=fitted_with, **kw).fit(*fit).state_dict()
    model = ep.EnvironmentAdaptiveIP([0, 1], cov_reg=loaded_into, **kw)
    with pytest.raises(ValueError, match=r"cov_reg=.* does not fit its state: theta_factor"):
        model.load_state_dict(state)
    assert not model.is_fitted
    same = ep.EnvironmentAdaptiveIP([0, 1], cov_reg=fitted_with, **kw)
    same.load_state_dict(state)  # the shrinkage it was fitted with: taken
    assert same.is_fitted


def test_a_shallow_copy_refitted_leaves_the_original_whole(small_toy):
    """copy.copy of a fitted model shared nn.Module's buffer dict: a fit of the copy rewrote
    the original's buffers, and the original then saved the copy's fit while it predicted its
    own (40 px apart). The copy now holds its own containers."""
    import copy

    obs, _ = small_toy.observe(25)
    env = small_toy.test_env
    m = ep.EnvironmentAdaptiveIP([0, 1]).fit(
        small_toy.train, small_toy.train_env, lengths=small_toy.train_lengths
    )
    before = {k: v.clone() for k, v in m.state_dict().items()}
    mean = m.predict(obs, env=env).mean
    c = copy.copy(m)
    c.fit(small_toy.train.flip(0) * 1.05 + 2.0, small_toy.train_env * 1.1)
    c.noise_var = 0.5
    assert not torch.equal(c.predict(obs, env=env).mean, mean)
    after = m.state_dict()
    assert after.keys() == before.keys()
    assert all(torch.equal(after[k], before[k]) for k in before)
    assert m.config["noise_var"] == "auto"
    fresh = _fresh(m)
    fresh.load_state_dict(after)
    assert torch.equal(fresh.predict(obs, env=env).mean, mean)
    assert torch.equal(m.predict(obs, env=env).mean, mean)
