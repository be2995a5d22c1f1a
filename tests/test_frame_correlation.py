"""frame_correlation (kappa): the frames' residual is AR(1) across frames, rho = (kappa - 1) /
(kappa + 1), of stationary variance sigma^2 (the band's); "auto" chooses kappa with sigma^2 by
the held-out objective (eaip_torch.noise)."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import dense_eaip_evidence, eq14_tol, make_toy_data, module_scope, tol

import eaip_torch as ep
from eaip_torch import noise


@pytest.fixture(scope=module_scope)
def toy(request):
    return make_toy_data(n_train_per_object=4, n_test_per_object=2, length=120, seed=3)


@pytest.fixture(scope=module_scope)
def auto_model(toy):
    return ep.EnvironmentAdaptiveIP(observed_dofs=[0]).fit(
        toy.train, toy.train_env, lengths=toy.train_lengths
    )


def _fit(d, observed_dofs=(0, 1), **kw):
    return ep.EnvironmentAdaptiveIP(
        observed_dofs=list(observed_dofs), env_noise_var=0.05, **kw
    ).fit(d.train, d.train_env, lengths=d.train_lengths)


@pytest.mark.numeric
@pytest.mark.parametrize("kappa", [1.0, 7.5, 300.0])
def test_the_frames_condition_under_their_ar1_correlation_and_the_band_adds_sigma2(toy, kappa):
    """At (sigma^2, kappa) the posterior over theta is eq 14 with the frames' noise
    covariance sigma^2 rho^|i - j| (rho = (kappa - 1) / (kappa + 1)), formed densely; the
    predictive band adds sigma^2 to the band of the trajectory."""
    m = _fit(toy, noise_var=0.004, frame_correlation=kappa, phase_refine=0.0)
    obs, env = toy.test[0, :40, :2], toy.test_env[0]
    pred = m.predict(obs, env=env, t_star=40)
    h, y, noise = dense_eaip_evidence(m, obs, env, 40)
    cov = m.theta_factor @ m.theta_factor.T
    dense = ep.condition_gaussian(m.theta_mean, cov, h, y, noise)
    s = m.prior.theta_scale
    t = eq14_tol(cov, h, noise)
    want = dense.mean * s + m.prior.theta_shift
    got = pred.posterior.mean
    assert float((got - want).abs().max()) <= t * float(want.abs().max())
    band = pred.band(noise=False)
    noise_units = m.noise_var * m.prior.scale**2  # sigma^2 in each DoF's units
    diff = pred.std.square() - band.square() - noise_units
    # a sum of two squares and their difference: eps of the largest
    assert float(diff.abs().max()) <= tol(torch.float64, size=4) * float(pred.std.square().max())


def test_auto_chooses_kappa_with_sigma2_at_the_best_of_both_curves(auto_model):
    m = auto_model
    sel = m.noise_selection
    assert {"noise_var", "frame_correlation"} <= set(sel.chosen)
    assert m.frame_correlation == sel.frame_correlation == m.summary()["frame_correlation"]
    assert 1.0 <= sel.frame_correlation <= 1e3
    # the two curves are slices through the chosen pair: each has its maximum there
    for name, value in (("noise_var", sel.noise_var), ("frame_correlation", sel.frame_correlation)):
        values, obj = sel.curves[name]
        assert bool(torch.isfinite(obj).all())
        # the chosen value is a point of its grid: the same float
        assert float(values[obj.argmax()]) == value
    # kappa = 1 (the paper's independent frames) is among the values tried, and scores no
    # better than the choice
    values, obj = sel.curves["frame_correlation"]
    assert float(values[0]) == 1.0 and float(obj[0]) <= float(obj.max())


def test_a_fixed_kappa_scores_sigma2_as_the_search_at_that_kappa(toy):
    """sigma^2 searched at a fixed kappa scores each sigma^2 as the joint search does at that
    kappa: the held-out prefixes are whitened once, by the kappa scored. With DTW phases
    alone (no evidence refinement) both place the held-out frames alike, so the two curves
    agree on the grid points they share."""
    kw = dict(phase_search="dtw", phase_refine=0.0)
    joint = _fit(toy, **kw)
    kappa = joint.frame_correlation
    assert kappa > 1.0  # the joint search chose correlated frames here
    fixed = _fit(toy, frame_correlation=kappa, **kw)
    (v1, o1), (v2, o2) = (
        joint.noise_selection.curves["noise_var"],
        fixed.noise_selection.curves["noise_var"],
    )
    shared = [(a, b) for a, b in zip(v1.tolist(), o1.tolist()) if a in v2.tolist()]
    assert len(shared) >= noise.GRID - 1
    got = {a: b for a, b in zip(v2.tolist(), o2.tolist())}
    # the same sums of the same terms: a mean of log densities, eps x its terms
    for v, o in shared:
        assert got[v] == pytest.approx(o, rel=tol(size=10**4), abs=tol(size=10**4))


def test_kappa_is_saved_loaded_and_set(auto_model, toy, tmp_path):
    m = auto_model
    m.save(tmp_path / "m.pt")
    back = ep.EnvironmentAdaptiveIP.load(tmp_path / "m.pt")
    assert back.frame_correlation == m.frame_correlation
    got, want = (x.summary()["noise_selection"] for x in (back, m))
    assert got["frame_correlation"] == want["frame_correlation"]
    assert got["curves"]["frame_correlation"] == want["curves"]["frame_correlation"]
    obs = toy.test[:1, :30, :1]
    torch.testing.assert_close(
        back.predict(obs, env=toy.test_env[:1]).mean,
        m.predict(obs, env=toy.test_env[:1]).mean,
        rtol=0,
        atol=0,
    )
    # a number set on a fitted model is what predicts next, and is saved
    back.frame_correlation = 3.0
    assert back.frame_correlation == 3.0 and back.config["frame_correlation"] == 3.0
    assert back.prior.frame_rho == 0.5  # (3 - 1) / (3 + 1), exact in binary
    back.save(tmp_path / "b.pt")
    assert ep.EnvironmentAdaptiveIP.load(tmp_path / "b.pt").frame_correlation == 3.0


def test_a_fixed_noise_var_keeps_independent_frames(toy):
    m = _fit(toy, noise_var=0.01)
    assert m.config["frame_correlation"] == "auto" and m.frame_correlation == 1.0
    assert m.prior.frame_rho == 0.0 and m.prior.noise_var == 0.01


@pytest.mark.parametrize("bad", [0.5, 0.0, -3.0, 2e6, math.nan, math.inf, "often", True])
def test_bad_kappas_are_refused_by_name(bad):
    with pytest.raises((ValueError, TypeError), match="frame_correlation"):
        ep.InteractionPrimitive(observed_dofs=[0], frame_correlation=bad)


def test_a_checkpoint_with_a_kappa_out_of_its_domain_is_refused(auto_model, tmp_path):
    """A tampered chosen kappa (correlation_selected) beyond [1, 1e6] would whiten with
    1 - rho^2 rounded to 0: refused at load, naming the file."""
    m = auto_model
    m.save(tmp_path / "m.pt")
    payload = torch.load(tmp_path / "m.pt", weights_only=True)
    for bad in (1e300, 0.5, -1.0):
        payload["state_dict"]["correlation_selected"] = torch.tensor(bad, dtype=torch.float64)
        torch.save(payload, tmp_path / "t.pt")
        with pytest.raises(ValueError, match=r"t\.pt.*frame_correlation"):
            ep.EnvironmentAdaptiveIP.load(tmp_path / "t.pt")


def test_auto_cannot_be_set_on_a_fitted_model(auto_model):
    import copy

    m = copy.deepcopy(auto_model)
    with pytest.raises(ValueError, match="frame_correlation='auto'"):
        m.frame_correlation = "auto"


def test_the_run_metrics_and_the_sweep_report_carry_kappa(auto_model, toy):
    """A run's metrics meta holds the kappa in effect and whether "auto" chose it, and
    eaip-report's noise table shows it beside sigma^2 (a sweep over frame_correlation reads
    its values there); a job without it (metrics of an earlier version) shows a dash."""
    import importlib

    from eaip_torch import runner

    report = importlib.import_module("eaip_torch.cli.report")
    fixed = _fit(toy, observed_dofs=(0,), noise_var=0.01)  # kappa "auto" stands for 1
    rows = []
    for job, m, spec in (("a", auto_model, "auto"), ("b", fixed, "fixed")):
        meta = runner.noise_meta(m)
        assert meta["frame_correlation"] == float(m.frame_correlation)
        assert meta["frame_correlation_spec"] == spec
        meta = {k: v for k, v in meta.items() if not isinstance(v, dict | list)}
        rows.append({"job": job, "model": "eaip", "observe": "full", "obs_space": "position"})
        rows[-1].update(meta)
    rows.append({**rows[-1], "job": "c"})
    del rows[-1]["frame_correlation"]
    table = report.noise_table(rows).splitlines()
    assert "| κ |" in table[0]
    cells = [line.split("|")[6].strip() for line in table[2:]]
    assert f"{float(auto_model.frame_correlation):.3g} (auto)" in cells
    assert "1 (fixed)" in cells and "–" in cells
