"""The IP's and EaIP's construction, argument checks and the EaIP's standardisation of the
environment parameters (eaip_torch/primitives.py): each argument reaching config and the
fitted state, the documented defaults, the boundaries of every check (exactly 3 observed
frames allowed, phase_refine < 1, ...), and env's loc / scale against numpy. Written to kill
the mutants that survived primitives' subset (see docs/mutation-report.md)."""

import copy

import numpy as np
import pytest
import torch
from conftest import module_scope, tol

import eaip_torch as ep

F64 = torch.float64

NV = 1e-3  # an explicit noise level: fast, and nothing here depends on its choice


@pytest.fixture(scope=module_scope)
def ip(small_toy):
    m = ep.InteractionPrimitive(observed_dofs=[0], noise_var=NV)
    return m.fit(small_toy.train, lengths=small_toy.train_lengths)


def _eaip(small_toy, env):
    m = ep.EnvironmentAdaptiveIP(observed_dofs=[0], noise_var=NV, env_noise_var=0.05)
    return m.fit(small_toy.train, env, lengths=small_toy.train_lengths)


# --- construction: defaults and every argument reaching config and the DMP -----------------
def test_the_documented_defaults_are_what_config_holds():
    cfg = ep.InteractionPrimitive(observed_dofs=[0]).config
    # the signature's defaults (phase_normalize / phase_candidates are documented there and
    # in eaip_torch.phase); cov_reg 0 is the docstring's "default 0"
    assert cfg["phase_normalize"] is True
    assert cfg["phase_candidates"] == 26
    assert cfg["phase_refine"] == 0.25
    assert cfg["cov_reg"] == 0.0
    assert cfg["noise_var"] == "auto"
    assert cfg["max_rank"] is None


def test_every_argument_reaches_config_and_the_dmp():
    m = ep.InteractionPrimitive(
        observed_dofs=[1, 0],
        width_scale=1.7,
        derivative="finite_difference",
        savgol_window=9,
        phase_normalize=True,
        phase_rate_weight=0.3,
        phase_refine=0.5,
        phase_candidates=2,
        max_rank=1,
        cov_reg="auto",
    )
    assert m.observed_dofs == (1, 0)
    assert (m.dmp.width_scale, m.dmp.derivative, m.dmp.savgol_window) == (
        1.7,
        "finite_difference",
        9,
    )
    cfg = m.config
    assert cfg["width_scale"] == 1.7 and cfg["savgol_window"] == 9
    assert cfg["derivative"] == "finite_difference"
    assert cfg["phase_normalize"] is True
    assert (cfg["phase_rate_weight"], cfg["phase_refine"]) == (0.3, 0.5)
    assert (cfg["phase_candidates"], cfg["max_rank"], cfg["cov_reg"]) == (2, 1, "auto")
    off = ep.InteractionPrimitive(observed_dofs=[0], phase_normalize=False)
    assert off.config["phase_normalize"] is False


def test_the_smallest_allowed_values_are_accepted_and_one_below_refused(small_toy):
    # max_rank=1 keeps one principal component; phase_candidates=2 is the fewest that search
    m = ep.InteractionPrimitive(observed_dofs=[0], noise_var=NV, max_rank=1, phase_candidates=2)
    m.fit(small_toy.train, lengths=small_toy.train_lengths)
    assert m.theta_factor.shape[1] == 1
    assert m.max_rank == 1 and m.phase_candidates == 2
    with pytest.raises(ValueError, match="max_rank"):
        ep.InteractionPrimitive(observed_dofs=[0], max_rank=0)
    with pytest.raises(ValueError, match="phase_candidates"):
        ep.InteractionPrimitive(observed_dofs=[0], phase_candidates=1)


def test_observed_dofs_must_be_a_non_empty_sequence_of_distinct_indices():
    for bad in ({0, 1}, "01", 0, (d for d in (0, 1))):
        with pytest.raises(TypeError, match="observed_dofs must be a sequence of DoF indices"):
            ep.InteractionPrimitive(observed_dofs=bad)
    for bad in ([], [0, 0], (1, 0, 1)):
        with pytest.raises(ValueError, match="observed_dofs must be non-empty and unique"):
            ep.InteractionPrimitive(observed_dofs=bad)


def test_phase_refine_must_lie_in_0_1():
    assert ep.InteractionPrimitive(observed_dofs=[0], phase_refine=0.0).phase_refine == 0.0
    assert ep.InteractionPrimitive(observed_dofs=[0], phase_refine=0.999).phase_refine == 0.999
    for bad in (1.0, 1.5):
        with pytest.raises(ValueError, match=r"phase_refine must lie in \[0, 1\)"):
            ep.InteractionPrimitive(observed_dofs=[0], phase_refine=bad)


def test_phase_rate_weight_is_refused_by_its_name():
    for bad in (-0.1, float("nan")):
        with pytest.raises(ValueError, match=r"^phase_rate_weight must be a finite number >= 0"):
            ep.InteractionPrimitive(observed_dofs=[0], phase_rate_weight=bad)


def test_the_eaips_likelihood_arguments_are_refused_by_the_eaips_names():
    """env_noise_var and env_ridge go to the default linear likelihood, whose messages said
    noise_var and ridge: the EaIP's own names are the ones a user gave."""
    for kw, match in (
        ({"env_noise_var": -2.0}, r"^env_noise_var must be a finite number > 0, got -2"),
        ({"env_noise_var": "often"}, r"^env_noise_var must be 'auto', 'loo' or a float > 0"),
        ({"env_ridge": -1.0}, r"^env_ridge must be a finite number > 0, got -1"),
    ):
        with pytest.raises(ValueError, match=match):
            ep.EnvironmentAdaptiveIP(observed_dofs=[0], **kw)


def test_cov_reg_takes_auto_or_a_number_and_no_other_string():
    assert ep.InteractionPrimitive(observed_dofs=[0], cov_reg="auto").config["cov_reg"] == "auto"
    for bad in ("Auto", "none", ""):
        with pytest.raises(ValueError, match="cov_reg must be 'auto' or a float >= 0"):
            ep.InteractionPrimitive(observed_dofs=[0], cov_reg=bad)


def test_a_fresh_ip_has_every_buffer_empty_in_float64_and_nothing_chosen(ip):
    fresh = ep.InteractionPrimitive(observed_dofs=[0], noise_var=NV)
    got = fresh.state_dict()
    assert set(got) == set(ip.state_dict())
    learned = [name for name in got if not name.startswith("dmp.")]  # (the DMP's basis is built)
    assert "loc" in learned and "noise_selected" in learned
    for name in learned:
        assert got[name].dtype == torch.float64 and got[name].numel() == 0, name
    assert fresh.noise_selection is None and not fresh.is_fitted
    # a fitted state loads into it whole, in float64
    fresh.load_state_dict(ip.state_dict())
    loaded = fresh.state_dict()
    for name, t in ip.state_dict().items():
        assert torch.equal(loaded[name], t) and loaded[name].dtype == t.dtype, name
    assert fresh.noise_selection is None  # a fixed noise_var: nothing was chosen


# --- the observation's checks -----------------------------------------------------------------
def test_exactly_three_observed_frames_are_allowed_and_two_refused(ip, small_toy):
    obs = small_toy.train[0, :3, :1]
    pred = ip.predict(obs)
    assert pred.mean.shape == (ip.prior.length, 2)
    assert torch.isfinite(pred.mean).all()
    with pytest.raises(ValueError, match="observed must have at least 3 frames"):
        ip.predict(obs[:2])
    with pytest.raises(ValueError, match="observed must have at least 3 frames"):
        ip.standardise_observed(obs[None, :2])


def test_the_observation_takes_the_fitted_states_dtype(ip, small_toy):
    """A model moved to float32 (``.float()``) standardises a float64 observation in float32:
    the observation is cast to the fitted state's dtype, never the other way round."""
    obs = small_toy.train[0, :20, :1].to(torch.float64)
    m32 = copy.deepcopy(ip).float()
    z, squeeze = m32.standardise_observed(obs)
    assert z.dtype == torch.float32 and squeeze
    p = m32.prior
    want = (obs.to(torch.float32) - p.obs_loc) / p.obs_scale
    assert torch.equal(z[0], want)
    assert m32.predict(obs).mean.dtype == torch.float32


def test_standardise_observed_uses_the_prior_it_is_given(ip, small_toy):
    """The prior passed in (predict passes the one it read once) is the one used, not the
    model's current one: here the model has none."""
    obs = small_toy.train[1, :10, :1]
    fresh = ep.InteractionPrimitive(observed_dofs=[0], noise_var=NV)
    z, squeeze = fresh.standardise_observed(obs, ip.prior)
    p = ip.prior
    torch.testing.assert_close(z[0], (obs - p.obs_loc) / p.obs_scale, rtol=0, atol=0)
    assert squeeze


# --- the EaIP's environment: standardised by the mean and the population std ------------------
def test_env_is_standardised_by_its_mean_and_population_std(small_toy):
    s = small_toy.train.shape[0]
    rng = np.random.default_rng(0)
    env = np.stack([rng.normal(3.0, 2.0, s), rng.normal(-50.0, 0.1, s)], axis=1)  # (S, 2)
    m = _eaip(small_toy, torch.as_tensor(env))
    # means of S values (eps S of the largest), and spreads of their deviations, which
    # round relative to the values, not to the spread: eps S |mean| / sd relative (500 for
    # the second column; measured 1.1e-14 relative)
    mean, sd = env.mean(0), env.std(0, ddof=0)
    atol = tol(F64, size=s) * np.abs(env).max()
    np.testing.assert_allclose(m.env_loc.numpy(), mean, rtol=0, atol=atol)
    rel = tol(F64, size=s) * float((1 + np.abs(mean) / sd).max())
    np.testing.assert_allclose(m.env_scale.numpy(), sd, rtol=rel)
    assert torch.equal(m.demo_env, torch.as_tensor(env))


def test_a_1d_env_is_its_s_by_1_column(small_toy):
    s = small_toy.train.shape[0]
    env = torch.linspace(-1.0, 2.0, s, dtype=torch.float64) ** 2
    one = _eaip(small_toy, env)
    col = _eaip(small_toy, env[:, None])
    assert one.demo_env.shape == (s, 1) == col.demo_env.shape
    for name in ("demo_env", "env_loc", "env_scale"):
        assert torch.equal(getattr(one, name), getattr(col, name)), name
    assert torch.equal(one.env_likelihood.weight, col.env_likelihood.weight)


def test_a_constant_env_column_gets_scale_1(small_toy):
    """A column constant up to rounding (relative to its magnitude) is not divided by its
    rounding noise: its scale is 1, so its standardised values are 0 (finite)."""
    s = small_toy.train.shape[0]
    c = 12345678.9
    wobble = torch.tensor([c, np.nextafter(c, np.inf)] * (s // 2), dtype=torch.float64)
    # rounding noise only (half an ulp of c), under the standardisation's rule: a spread of at
    # most 1e-12 (1 + |mean|) counts as none
    assert 0 < wobble.std(unbiased=False) <= 1e-12 * (1 + c)
    env = torch.stack(
        [torch.full((s,), 5.0, dtype=torch.float64), wobble, torch.arange(s) * 1.0], dim=1
    )
    m = _eaip(small_toy, env)
    assert m.env_scale[0] == 1.0 and m.env_scale[1] == 1.0
    # the spread of 0 ... S - 1 by another reduction than the model's: eps S relative
    want = torch.arange(s, dtype=torch.float64).std(unbiased=False)
    torch.testing.assert_close(m.env_scale[2], want, rtol=tol(F64, size=s), atol=0)
    assert torch.isfinite(m.env_likelihood.weight).all()


def test_the_constant_tolerance_is_strict_at_its_boundary(small_toy):
    """A spread above 1e-12 (1 + |mean|) is kept; one at or below it is constant (scale 1).
    The spreads tried lie either side of the boundary by more than the std's own rounding
    (eps S relative, with margin), so no CPU's summation order moves one across it."""
    s = small_toy.train.shape[0]

    def alternating(d):
        return torch.tensor([[d], [-d]] * (s // 2), dtype=torch.float64)  # (S, 1), mean 0

    t = tol(F64, size=s)
    below, above = alternating(1e-12 * (1 - t)), alternating(1e-12 * (1 + t))
    assert below.mean(0) == 0 and above.mean(0) == 0
    assert float(below.std(0, unbiased=False)) <= 1e-12 < float(above.std(0, unbiased=False))
    assert _eaip(small_toy, below).env_scale == 1.0
    got = _eaip(small_toy, above).env_scale
    # a spread of S values of mean 0 (measured 0)
    torch.testing.assert_close(got, above.std(0, unbiased=False), rtol=tol(F64, size=s), atol=0)
    assert 1e-12 < got < 2e-12
