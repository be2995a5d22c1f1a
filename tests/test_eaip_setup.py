"""The EaIP's construction, its env argument and the e* term of a held-out fold
(eaip_torch/primitives.py): the parts the prediction tests reach only with their defaults.
Written to kill the mutants that survived primitives' subset (see docs/mutation-report.md)."""

import copy

import pytest
import torch
from conftest import module_scope, tol

import eaip_torch as ep
from eaip_torch.environment import LinearEnvironmentLikelihood, MLPEnvironmentLikelihood


@pytest.fixture(scope=module_scope)
def eaip(small_toy):
    m = ep.EnvironmentAdaptiveIP(observed_dofs=[0, 1], noise_var=1e-3, env_noise_var=0.05)
    return m.fit(small_toy.train, small_toy.train_env, lengths=small_toy.train_lengths)


def test_a_fresh_eaip_has_the_fitted_ones_buffers_empty_and_in_float64(eaip):
    """An unfitted EaIP holds the same buffers as a fitted one (so a fitted file loads into
    it), each empty (nothing learned yet) and float64 (inference's dtype)."""
    fresh = ep.EnvironmentAdaptiveIP(observed_dofs=[0, 1], noise_var=1e-3, env_noise_var=0.05)
    fitted = eaip.state_dict()
    got = fresh.state_dict()
    assert set(got) == set(fitted)
    for name in ("env_loc", "env_scale", "demo_env"):
        assert got[name].dtype == torch.float64 == fitted[name].dtype, name
        assert got[name].numel() == 0 < fitted[name].numel(), name
    fresh.load_state_dict(fitted)
    for name in ("env_loc", "env_scale", "demo_env"):
        assert torch.equal(getattr(fresh, name), fitted[name]), name


def test_eaip_defaults_and_the_arguments_it_hands_to_its_regression():
    m = ep.EnvironmentAdaptiveIP(observed_dofs=[0])
    # eq 17's linear h needs no relinearisation: one pass is the default
    assert m.env_iterations == 1 == m.config["env_iterations"]
    m = ep.EnvironmentAdaptiveIP(observed_dofs=[0], env_ridge=0.37, env_noise_var=0.2)
    assert isinstance(m.env_likelihood, LinearEnvironmentLikelihood)
    assert m.env_likelihood.ridge == 0.37
    assert m.env_likelihood.fixed_noise_var == 0.2
    with pytest.raises(TypeError, match=r"env_likelihood must be an eaip_torch\.environment"):
        ep.EnvironmentAdaptiveIP(observed_dofs=[0], env_likelihood=object())


def test_fit_takes_env_as_s_or_s_by_k_and_refuses_other_shapes(small_toy, eaip):
    demos, lengths, env = small_toy.train, small_toy.train_lengths, small_toy.train_env
    s = demos.shape[0]
    one_d = ep.EnvironmentAdaptiveIP(observed_dofs=[0, 1], noise_var=1e-3, env_noise_var=0.05)
    one_d.fit(demos, env[:, 0], lengths=lengths)  # (S,): one environment parameter
    assert torch.equal(one_d.demo_env, eaip.demo_env)
    assert torch.equal(one_d.env_likelihood.weight, eaip.env_likelihood.weight)
    bad = ep.EnvironmentAdaptiveIP(observed_dofs=[0, 1], noise_var=1e-3, env_noise_var=0.05)
    for e in (env[:-1], env[:, :, None], torch.cat([env, env[:1]])):
        with pytest.raises(ValueError, match=rf"env must have shape \({s}, k\)"):
            bad.fit(demos, e, lengths=lengths)


def test_a_fold_refits_the_linear_regression_on_its_demonstrations_only(eaip):
    """The e* term of a held-out fold (noise_var/env_noise_var="auto") is the regression
    refitted on the fold's kept demonstrations, in the full fit's standardised units of e,
    never the one that saw the held-out ones; the full fit's likelihood is left as it was."""
    theta = eaip.demo_theta
    before = copy.deepcopy(eaip.env_likelihood.state_dict())
    keep = torch.arange(theta.shape[0]) != 2
    got = eaip.fold_likelihood(keep)
    ez = (eaip.demo_env - eaip.env_loc) / eaip.env_scale
    want = copy.deepcopy(eaip.env_likelihood).fit(theta[keep], ez[keep])
    assert got is not eaip.env_likelihood
    for name in ("weight", "bias", "noise_var"):
        # the same closed form on the same data, maybe summed in another order: eps (S + d)
        # (measured 0)
        rel = tol(torch.float64, size=sum(theta.shape))
        torch.testing.assert_close(getattr(got, name), getattr(want, name), rtol=rel, atol=0)
    # the same fold by its indices
    by_index = eaip.fold_likelihood(torch.nonzero(keep).reshape(-1).tolist())
    assert torch.equal(by_index.weight, got.weight)
    # and not the regression of all the demonstrations (it differs by far more than that)
    full = eaip.env_likelihood
    assert (got.weight - full.weight).abs().max() > 1e-3 * full.weight.abs().max()
    for name, value in before.items():
        assert torch.equal(eaip.env_likelihood.state_dict()[name], value), name


def test_a_fold_keeps_a_learned_likelihood_as_fitted(small_toy):
    """A likelihood other than the linear regression is not refitted per fold (it would cost a
    training each): the fold's e* term is the full fit's."""
    lik = MLPEnvironmentLikelihood(hidden=4, max_epochs=20, patience=5, seed=0)
    m = ep.EnvironmentAdaptiveIP(observed_dofs=[0], env_likelihood=lik, noise_var=1e-3)
    m.fit(small_toy.train, small_toy.train_env)
    keep = torch.arange(m.demo_theta.shape[0]) != 0
    assert m.fold_likelihood(keep) is m.env_likelihood


@pytest.mark.parametrize(
    "keep, error, match",
    [
        (torch.ones(3, dtype=torch.bool), ValueError, r"keep must be a bool mask of shape \(12,\)"),
        ([0, 12], ValueError, r"keep must be .*indices 0 \.\.\. 11, got \[0, 12\]"),
        ([-1, 2], ValueError, r"got \[-1, 2\]"),
        ([1, 1, 2], ValueError, r"got repeated indices \[1, 1, 2\]"),
        ([[0, 1]], ValueError, r"got \[\[0, 1\]\]"),
        ([3], ValueError, r"keep must keep at least 2 of the 12 demonstrations, got 1"),
        ([0.0, 1.0], TypeError, r"keep must be .*got a torch.float32 tensor"),
        ("ab", TypeError, r"keep must be .*got str"),
    ],
)
def test_a_fold_s_keep_is_checked_by_name(eaip, keep, error, match):
    with pytest.raises(error, match=match):
        eaip.fold_likelihood(keep)


class _NoNoiseYet(ep.EnvironmentLikelihood):
    """A user's likelihood before its fit: it has not set noise_var at all."""

    def fit(self, theta, env):  # pragma: no cover - never called here
        raise NotImplementedError

    def forward(self, theta):  # pragma: no cover - never called here
        raise NotImplementedError


def test_a_likelihood_that_has_not_set_noise_var_is_named_before_a_prediction(eaip, small_toy):
    m = copy.deepcopy(eaip)
    m.env_likelihood = _NoNoiseYet()
    obs, _ = small_toy.observe(25)
    with pytest.raises(RuntimeError, match=r"its noise_var is NoneType, not \(1,\) for the 1"):
        m.predict(obs[0], env=small_toy.test_env[0])
