"""frame_correlation (kappa): the frames condition at noise sigma^2 kappa, the band keeps sigma^2;
"auto" chooses kappa with sigma^2 by the held-out objective (eaip_torch.noise)."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import make_toy_data, module_scope, tol

import eaip_torch as ep


@pytest.fixture(scope=module_scope)
def toy(request):
    return make_toy_data(n_train_per_object=4, n_test_per_object=2, length=120, seed=3)


@pytest.fixture(scope=module_scope)
def auto_model(toy):
    return ep.EnvironmentAdaptiveIP(observed_dofs=[0]).fit(
        toy.train, toy.train_env, lengths=toy.train_lengths
    )


def _fit(d, **kw):
    return ep.EnvironmentAdaptiveIP(observed_dofs=[0], env_noise_var=0.05, **kw).fit(
        d.train, d.train_env, lengths=d.train_lengths
    )


@pytest.mark.numeric
@pytest.mark.parametrize("kappa", [1.0, 7.5, 300.0])
def test_the_frames_condition_at_sigma2_kappa_and_the_band_adds_sigma2(toy, kappa):
    """A model at (sigma^2, kappa) conditions as one at (sigma^2 kappa, 1): the same mean and
    the same band of the trajectory; its predictive band adds sigma^2, not sigma^2 kappa."""
    s2 = 0.004
    a = _fit(toy, noise_var=s2, frame_correlation=kappa)
    b = _fit(toy, noise_var=s2 * kappa, frame_correlation=1.0)
    obs = toy.test[:, :40, :1]
    pa, pb = (m.predict(obs, env=toy.test_env, t_star=40) for m in (a, b))
    # one solve of the latent size r (<= 11) per item and a rollout of it: eps r cond(C) |mean|
    # with cond(C) <= 1 + 40 |H F|^2 / (sigma^2 kappa), a few 1e4 here
    t = tol(torch.float64, size=40, cond=1e5)
    scale = float(pa.mean.abs().max())
    assert float((pa.mean - pb.mean).abs().max()) <= t * scale
    band_a, band_b = pa.band(noise=False), pb.band(noise=False)
    assert float((band_a - band_b).abs().max()) <= t * float(band_a.max())
    noise = a.noise_var * a.prior.scale**2  # sigma^2 in each DoF's units
    torch.testing.assert_close(
        pa.std.square() - band_a.square(),
        noise.expand_as(band_a),
        rtol=t * 10,
        atol=t * float(pa.std.square().max()),
    )
    if kappa > 1:  # the other's band adds its frames' noise: wider by sigma^2 (kappa - 1)
        assert bool((pb.std > pa.std).all())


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
        assert float(values[obj.argmax()]) == pytest.approx(value)
    # kappa = 1 (the paper's independent frames) is among the values tried, and scores no
    # better than the choice
    values, obj = sel.curves["frame_correlation"]
    assert float(values[0]) == 1.0 and float(obj[0]) <= float(obj.max())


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
    assert back.prior.frames_noise_var == pytest.approx(3.0 * back.noise_var)
    back.save(tmp_path / "b.pt")
    assert ep.EnvironmentAdaptiveIP.load(tmp_path / "b.pt").frame_correlation == 3.0


def test_a_fixed_noise_var_keeps_independent_frames(toy):
    m = _fit(toy, noise_var=0.01)
    assert m.config["frame_correlation"] == "auto" and m.frame_correlation == 1.0
    assert m.prior.frames_noise_var == 0.01


@pytest.mark.parametrize("bad", [0.5, 0.0, -3.0, math.nan, math.inf, "often", True])
def test_bad_kappas_are_refused_by_name(bad):
    with pytest.raises((ValueError, TypeError), match="frame_correlation"):
        ep.InteractionPrimitive(observed_dofs=[0], frame_correlation=bad)


def test_auto_cannot_be_set_on_a_fitted_model(auto_model):
    import copy

    m = copy.deepcopy(auto_model)
    with pytest.raises(ValueError, match="frame_correlation='auto'"):
        m.frame_correlation = "auto"
