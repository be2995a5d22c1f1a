"""A fitted model's summary() and the settings it reports (noise_var, cov_reg, sigma_e^2),
each value checked against what it means: the demonstrations fitted, numpy's rank of their
centred parameters, the constructor's arguments, the saved model's summary (issue 15)."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import torch
from conftest import module_scope, tol

import eaip_torch as ep
from eaip_torch import noise

S, T, N, N_BASIS = 6, 40, 3, 5  # S < dim theta: a count of demos is not a size of theta

IP_KEYS = {
    "class",
    "frame_correlation",
    "frame_correlation_spec",
    "n_demos",
    "n_dofs",
    "length",
    "observed_dofs",
    "obs_space",
    "rank",
    "noise_var",
    "noise_var_spec",
    "cov_reg",
    "cov_reg_spec",
    "noise_selection",
}
EAIP_KEYS = IP_KEYS | {"env_noise_var", "env_noise_var_spec"}


def _demos(s: int = S, seed: int = 0):
    """s smooth N-DoF demonstrations (T frames) varying along 4 directions per DoF, and a 2-D
    environment read off their first DoF's coefficients (with a little noise)."""
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 1, T, dtype=torch.float64)
    basis = torch.stack([torch.sin((k + 1) * torch.pi * t) for k in range(4)])  # (4, T)
    coef = torch.randn(s, N, 4, dtype=torch.float64, generator=g)
    y = (coef @ basis).transpose(1, 2) + t[None, :, None] * torch.tensor([1.0, -2.0, 0.5])
    env = coef[:, 0, :2] + 0.1 * torch.randn(s, 2, dtype=torch.float64, generator=g)
    return y, env


class _ConstantMean(ep.EnvironmentLikelihood):
    """h(theta) = the demonstrations' mean e, sigma_e^2 their variance: a user's likelihood
    whose config has no noise_var (its noise level is its own). Not registered: a test must
    not add a class to the process-wide registry."""

    def __init__(self):
        super().__init__()
        self.register_buffer("mean", torch.empty(0, dtype=torch.float64))
        self.register_buffer("noise_var", torch.empty(0, dtype=torch.float64))

    def fit(self, theta, env):
        theta, env = self.check_pairs(theta, env)
        self.mean, self.noise_var = env.mean(0), env.var(0)
        return self

    def forward(self, theta):
        return self.mean.expand(*theta.shape[:-1], -1) + 0.0 * theta[..., :1]


@pytest.fixture(scope=module_scope)
def data():
    return _demos()


@pytest.fixture(scope=module_scope)
def ip(data):
    """Non-default settings throughout, so that a spec read from the wrong place shows."""
    y, _ = data
    return ep.InteractionPrimitive(
        [0, 2], n_basis=N_BASIS, obs_space="forcing", noise_var=0.01, cov_reg=0.0
    ).fit(y)


@pytest.fixture(scope=module_scope)
def cov_auto(data):
    """cov_reg="auto" with sigma^2 fixed: only the shrinkage is searched (phase_refine = 0:
    the held-out phases are DTW's, the quickest search; 4 demonstrations, 4 folds)."""
    y, _ = data
    return ep.InteractionPrimitive(
        [0], n_basis=N_BASIS, noise_var=0.01, cov_reg="auto", phase_refine=0.0
    ).fit(y[:4])


@pytest.fixture(scope=module_scope)
def eaip_loo(data):
    y, env = data
    return ep.EnvironmentAdaptiveIP([0], n_basis=N_BASIS, noise_var=0.01, env_noise_var="loo").fit(
        y, env
    )


def test_the_summary_of_an_ip_describes_what_was_fitted(ip, data):
    y, _ = data
    s = ip.summary()
    assert set(s) == IP_KEYS  # no environment keys for the IP
    assert s["class"] == "InteractionPrimitive"
    assert s["n_demos"] == y.shape[0] == S
    assert s["n_dofs"] == y.shape[2] == N and s["length"] == y.shape[1] == T
    assert s["observed_dofs"] == [0, 2] and s["obs_space"] == "forcing"
    # Sigma's factor has exactly the rank of the centred demonstration parameters (cov_reg 0)
    theta = ip.demo_theta.numpy()
    assert theta.shape[0] == S < theta.shape[1]
    assert s["rank"] == np.linalg.matrix_rank(theta - theta.mean(0)) == S - 1
    # the specs are the constructor's arguments; the values in effect are those (none auto)
    assert s["noise_var_spec"] == ip.config["noise_var"] == 0.01 == s["noise_var"]
    assert s["cov_reg_spec"] == ip.config["cov_reg"] == 0.0 == s["cov_reg"]
    # kappa "auto" with a fixed noise_var: eq 10's independent frames, not searched
    assert s["frame_correlation_spec"] == "auto" and s["frame_correlation"] == 1.0
    # nothing was searched: no selection, and no search run behind it
    assert s["noise_selection"] is None and ip.noise_selection is None
    assert ip.noise_folds.numel() == 0 and ip.noise_curve.numel() == 0
    json.dumps(s, allow_nan=False)  # JSON-able, strictly


@pytest.mark.parametrize("env_noise_var", ["loo", 0.02])
def test_the_summary_of_an_eaip_reports_sigma_e2_and_its_spec(data, env_noise_var):
    y, env = data
    m = ep.EnvironmentAdaptiveIP(
        [0], n_basis=N_BASIS, noise_var=0.01, env_noise_var=env_noise_var
    ).fit(y, env)
    s = m.summary()
    assert set(s) == EAIP_KEYS
    assert s["class"] == "EnvironmentAdaptiveIP" and s["n_demos"] == S
    assert s["env_noise_var_spec"] == env_noise_var == m.env_likelihood.config["noise_var"]
    nv = m.env_likelihood.noise_var
    assert nv.shape == (env.shape[1],)
    assert s["env_noise_var"] == float(nv.mean())
    if env_noise_var != "loo":
        # the mean of k copies of the fixed value
        rel = tol(torch.float64, size=env.shape[1])
        assert s["env_noise_var"] == pytest.approx(env_noise_var, rel=rel)
    json.dumps(s, allow_nan=False)


def test_a_likelihood_without_a_noise_var_setting_reports_its_own(data):
    y, env = data
    m = ep.EnvironmentAdaptiveIP(
        [0], n_basis=N_BASIS, noise_var=0.01, env_likelihood=_ConstantMean()
    ).fit(y, env)
    assert "noise_var" not in m.env_likelihood.config
    s = m.summary()
    assert s["env_noise_var_spec"] == "own"
    # the likelihood's sigma_e^2 of the standardised e: the unbiased variance, S / (S - 1)
    # (a sum of S squares; measured 1.9e-16 relative)
    assert s["env_noise_var"] == pytest.approx(S / (S - 1), rel=tol(torch.float64, size=S))


def test_an_unfitted_likelihood_has_no_sigma_e2(eaip_loo):
    """A fitted EaIP given a likelihood not fitted yet (before the next fit) has no sigma_e^2
    to report: None, not a NaN, which strict JSON refuses."""
    m = copy.deepcopy(eaip_loo)
    m.env_likelihood = ep.LinearEnvironmentLikelihood()
    s = m.summary()
    assert s["env_noise_var"] is None and s["env_noise_var_spec"] == "loo"
    json.dumps(s, allow_nan=False)


def test_a_prediction_with_an_unfitted_likelihood_names_it(eaip_loo, data):
    y, env = data
    m = copy.deepcopy(eaip_loo)
    m.env_likelihood = ep.LinearEnvironmentLikelihood()
    # before the fix: RuntimeError 'tensor.mT is only supported on matrices' from its forward
    unfitted = r"env_likelihood is not fitted .* \(0,\), not \(2,\) for the 2"
    with pytest.raises(RuntimeError, match=unfitted):
        m.predict(y[0, :10, :1], env=env[0])
    with pytest.raises(RuntimeError, match="env_likelihood is not fitted"):
        m.prepare(10)
    m.fit(*data)  # fit fits a copy of the assigned likelihood: predictions work again
    m.predict(y[0, :10, :1], env=env[0])


def test_settings_of_a_model_not_fitted_read_as_given():
    assert ep.InteractionPrimitive([0]).noise_var == "auto"
    assert ep.InteractionPrimitive([0], noise_var=0.03).noise_var == 0.03
    assert ep.InteractionPrimitive([0], cov_reg="auto").cov_reg == "auto"
    assert ep.InteractionPrimitive([0], cov_reg=0.1).cov_reg == 0.1


def test_cov_reg_auto_reports_the_shrinkage_chosen(cov_auto):
    m = cov_auto
    sel = m.noise_selection
    values, obj = sel.curves["cov_reg"]
    assert values.tolist() == list(noise.COV_REG_GRID)
    chosen = float(values[int(obj.argmax())])
    assert m.cov_reg == sel.cov_reg == chosen == float(m.cov_reg_selected)
    s = m.summary()
    assert s["cov_reg_spec"] == "auto" == m.config["cov_reg"] and s["cov_reg"] == chosen
    assert s["noise_selection"]["chosen"] == ["cov_reg"]  # sigma^2 was fixed
    assert s["noise_selection"]["cov_reg"] == chosen
    assert s["noise_var"] == s["noise_var_spec"] == 0.01
    json.dumps(s, allow_nan=False)


@pytest.mark.parametrize("name", ["cov_auto", "eaip_loo"])
def test_a_loaded_model_summarises_as_the_saved_one(name, request, tmp_path):
    """The selection is rebuilt from the saved buffers; only the search's time is not kept
    (0 after a load)."""
    m = request.getfixturevalue(name)
    m.save(tmp_path / "m.pt")
    back = type(m).load(tmp_path / "m.pt")
    a, b = m.summary(), back.summary()
    if a["noise_selection"] is not None:
        assert b["noise_selection"]["seconds"] == 0.0 < a["noise_selection"]["seconds"]
        a["noise_selection"]["seconds"] = b["noise_selection"]["seconds"] = None
        sa, sb = m.noise_selection, back.noise_selection
        assert sb.chosen == sa.chosen and sb.cov_reg == sa.cov_reg
        assert sb.curves.keys() == sa.curves.keys()
    assert b == a


def test_setting_noise_var_leaves_the_state_a_fit_with_it_gives(data):
    """A float set on a fitted model: the same buffers (values and dtypes) as a model fitted
    with that float, and the same summary."""
    y, _ = data
    m = ep.InteractionPrimitive([0], n_basis=N_BASIS, noise_var=0.01).fit(y)
    m.noise_var = 0.05
    ref = ep.InteractionPrimitive([0], n_basis=N_BASIS, noise_var=0.05).fit(y)
    got, want = m.state_dict(), ref.state_dict()
    assert got.keys() == want.keys()
    for k, v in want.items():
        assert got[k].dtype == v.dtype, k
        torch.testing.assert_close(got[k], v, rtol=0, atol=0, msg=k)
    assert m.summary() == ref.summary()
