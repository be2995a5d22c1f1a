"""cov_reg="auto": the diagonal shrinkage of Sigma chosen at fit by the held-out objective of
eaip_torch.noise, one noise search per value of noise.COV_REG_GRID."""

from __future__ import annotations

import pytest
import torch
from conftest import tol

import eaip_torch as ep
from eaip_torch import noise


def _demos(s: int, seed: int = 0):
    """s smooth 3-DoF demonstrations (T = 60) whose shape varies along 4 directions, more
    than s - 1 can span for small s: the case shrinkage is for."""
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 1, 60, dtype=torch.float64)
    basis = torch.stack([torch.sin((k + 1) * torch.pi * t) for k in range(4)])  # (4, T)
    coef = torch.randn(s, 3, 4, dtype=torch.float64, generator=g)
    y = (coef @ basis).transpose(1, 2)  # (s, T, 3)
    return y + t[None, :, None] * torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)


@pytest.fixture(scope="module")
def auto_fit():
    y = _demos(8)
    m = ep.InteractionPrimitive([0], n_basis=6, cov_reg="auto").fit(y)
    return y, m


def test_the_chosen_shrinkage_is_the_best_of_its_curve(auto_fit):
    _, m = auto_fit
    sel = m.noise_selection
    values, obj = sel.curves["cov_reg"]
    assert values.tolist() == list(noise.COV_REG_GRID)
    assert m.cov_reg == sel.cov_reg == float(values[int(obj.argmax())])
    assert sel.objective("cov_reg") == float(obj.max())
    assert "cov_reg" in sel.chosen and m.summary()["cov_reg_spec"] == "auto"


def test_each_point_of_the_curve_is_the_objective_of_that_shrinkage_fitted_alone():
    """The curve against separate fits with cov_reg fixed at each value (noise_var "auto"):
    the objective at their chosen sigma^2. With phase_refine = 0 the held-out phases are
    DTW's alone, the same under every shrinkage (the search finds them once, at c = 0), so
    the two agree to rounding: the same arithmetic."""
    y = _demos(8)
    m = ep.InteractionPrimitive([0], n_basis=6, cov_reg="auto", phase_refine=0.0).fit(y)
    values, obj = m.noise_selection.curves["cov_reg"]
    for c, o in zip(values.tolist(), obj.tolist(), strict=True):
        alone = ep.InteractionPrimitive([0], n_basis=6, cov_reg=c, phase_refine=0.0).fit(y)
        # the same arithmetic: a held-out log evidence over the demonstrations' frames, to
        # eps (S T) of its size
        atol = tol(torch.float64, size=y.shape[0] * y.shape[1]) * max(abs(o), 1.0)
        assert alone.noise_selection.objective("noise_var") == pytest.approx(o, abs=atol)


def test_the_fitted_model_is_the_one_fixed_at_the_chosen_values(auto_fit):
    y, m = auto_fit
    fixed = ep.InteractionPrimitive(
        [0],
        n_basis=6,
        cov_reg=m.cov_reg,
        noise_var=float(m.noise_var),
        frame_correlation=float(m.frame_correlation),
    ).fit(y)
    torch.testing.assert_close(m.theta_factor, fixed.theta_factor, rtol=0, atol=0)
    obs = y[0, :20, :1]
    a, b = m.predict(obs), fixed.predict(obs)
    # the same factor and noise: eps T N cond(C) of the values (measured 0)
    n = b.mean.shape[-2] * b.mean.shape[-1]
    rel = tol(torch.float64, size=n, cond=float(b.precision_condition.max()))
    torch.testing.assert_close(a.mean, b.mean, rtol=0, atol=rel * float(b.mean.abs().max()))
    torch.testing.assert_close(a.std, b.std, rtol=0, atol=rel * float(b.std.max()))


def test_shrinkage_is_chosen_where_the_demonstrations_are_too_few_to_span_the_variation():
    """4 directions of variation per DoF and 4 demonstrations (rank 3): a held-out one always
    leaves the span of the other 3, which only the shrinkage's band covers. (With
    independent frames: a frames' correlation kappa > 1 also keeps the frames from fitting
    the deviation, and with kappa "auto" the objective may prefer it to a shrinkage.)"""
    m = ep.InteractionPrimitive([0], n_basis=6, cov_reg="auto", frame_correlation=1.0)
    m.fit(_demos(4, seed=1))
    assert m.cov_reg > 0
    assert m.prior.rank > 3  # the shrinkage's columns were added


def test_cov_reg_auto_survives_save_and_load(auto_fit, tmp_path):
    _, m = auto_fit
    path = tmp_path / "m.pt"
    m.save(path)
    back = ep.InteractionPrimitive.load(path)
    assert back.cov_reg == m.cov_reg and back.config["cov_reg"] == "auto"
    _values, obj = back.noise_selection.curves["cov_reg"]
    torch.testing.assert_close(obj, m.noise_selection.curves["cov_reg"][1])


def test_too_few_demonstrations_keep_no_shrinkage():
    m = ep.InteractionPrimitive([0], n_basis=6, cov_reg="auto").fit(_demos(2))
    assert m.cov_reg == 0.0 and m.prior.rank == 1


def test_cov_reg_auto_with_fixed_noise_levels_still_chooses():
    y = _demos(8)
    m = ep.InteractionPrimitive([0], n_basis=6, cov_reg="auto", noise_var=0.05).fit(y)
    assert m.noise_var == 0.05
    assert m.noise_selection.chosen == ("cov_reg",)
    assert m.cov_reg in noise.COV_REG_GRID


@pytest.mark.parametrize("bad", ["bogus", -0.1, float("nan")])
def test_a_bad_cov_reg_is_named(bad):
    with pytest.raises(ValueError, match="cov_reg"):
        ep.InteractionPrimitive([0], cov_reg=bad)


def test_cov_reg_stays_fixed_on_a_built_model(auto_fit):
    with pytest.raises(AttributeError, match="cov_reg is fixed"):
        auto_fit[1].cov_reg = 0.1


def test_model_cov_reg_auto_from_hydra_reaches_the_run_metrics():
    """`eaip-train model.cov_reg=auto`: the config builds the model, and the run's metrics
    meta (runner.noise_meta) carry the chosen shrinkage beside its spec."""
    from hydra import compose, initialize_config_dir

    from eaip_torch import runner
    from eaip_torch.cli import CONFIG_DIR

    tiny = ["data.n_train_per_object=3", "data.n_test_per_object=1", "data.length=80"]
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("config", overrides=["model.cov_reg=auto", "model.n_basis=6", *tiny])
    model, data = runner.build(cfg)
    assert model.config["cov_reg"] == "auto"
    model.fit(data.train.demos, data.train.env, lengths=data.train.lengths)
    meta = runner.noise_meta(model)
    assert meta["cov_reg_spec"] == "auto" and meta["cov_reg"] in noise.COV_REG_GRID
    assert meta["noise_selection"]["cov_reg"] == meta["cov_reg"]


def test_a_fit_with_a_fixed_shrinkage_does_not_score_its_choice():
    """The objective at the choice is computed only for cov_reg="auto" (the others have
    their curves): the plain fit's selection leaves score unset."""
    import math

    m = ep.InteractionPrimitive([0], n_basis=6).fit(_demos(8))
    assert math.isnan(m.noise_selection.score) and "cov_reg" not in m.noise_selection.curves
