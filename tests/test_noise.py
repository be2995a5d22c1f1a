"""noise_var / env_noise_var = "auto": the held-out search of eaip_torch.noise."""

from __future__ import annotations

import json
import math
import time

import pytest
import torch
from conftest import module_scope, tol

import eaip_torch as ep
from eaip_torch import evidence as ev
from eaip_torch import noise


@pytest.fixture(scope=module_scope)
def fitted(request):
    from conftest import make_toy_data

    d = make_toy_data(n_train_per_object=4, n_test_per_object=2, length=120, seed=3)
    m = ep.EnvironmentAdaptiveIP(observed_dofs=[0]).fit(
        d.train, d.train_env, lengths=d.train_lengths
    )
    return d, m


def _information(p, rows_n, r, g):
    """The unit-noise Information of P items of ``rows_n`` random rows over r latents."""
    rows = torch.randn(p, rows_n, r, dtype=torch.float64, generator=g)
    resid = torch.randn(p, rows_n, dtype=torch.float64, generator=g)
    return ev.information(rows, resid, torch.tensor(1.0, dtype=torch.float64))


def test_predictive_scan_equals_eq14_at_every_scale():
    """The eigendecomposed scan gives eq 14's mean and variance (evidence.condition) exactly."""
    g = torch.Generator().manual_seed(0)
    p, r, m = 3, 5, 7
    fixed, varying = _information(p, 2, r, g), _information(p, 9, r, g)
    rows = torch.randn(p, m, r, dtype=torch.float64, generator=g)
    s = torch.tensor([1e-3, 0.1, 2.0], dtype=torch.float64)
    mean, var = noise.PredictiveScan(fixed, varying, rows)(s)
    for k, sk in enumerate(s.tolist()):
        total = fixed + ev.Information(
            varying.lam / sk, varying.eta / sk, varying.quad / sk, 0.0, varying.m
        )
        z, chol = ev.condition(total)
        cinv = torch.cholesky_inverse(chol)
        torch.testing.assert_close(mean[:, k], (rows @ z.unsqueeze(-1)).squeeze(-1))
        torch.testing.assert_close(var[:, k], torch.einsum("pmr,prq,pmq->pm", rows, cinv, rows))


def test_scans_sharing_a_fixed_part_equal_scans_formed_alone():
    """A search forms the fixed term's factor and solves once for every kappa's varying term
    (noise.FixedPart): each scan that shares them is the one formed alone, bit for bit (the
    same operations on the same operands; the scan formed alone is eq 14's, above)."""
    g = torch.Generator().manual_seed(1)
    p, r, m = 4, 6, 9
    fixed = _information(p, 3, r, g)
    rows = torch.randn(p, m, r, dtype=torch.float64, generator=g)
    part = noise.FixedPart(fixed, rows)
    s = torch.tensor([1e-2, 1.0, 30.0], dtype=torch.float64)
    for varying in (_information(p, 5, r, g), _information(p, 11, r, g)):
        shared = noise.PredictiveScan(part, varying)(s)
        alone = noise.PredictiveScan(fixed, varying, rows)(s)
        for a, b in zip(shared, alone, strict=True):
            assert torch.equal(a, b)


@pytest.mark.numeric
def test_auto_is_the_default_and_is_chosen_by_fit(fitted):
    _d, m = fitted
    assert m.config["noise_var"] == "auto"
    assert m.env_likelihood.config["noise_var"] == "auto"
    sel = m.noise_selection
    # (kappa, frame_correlation="auto", is chosen with sigma^2)
    assert sel is not None and set(sel.chosen) == {
        "noise_var",
        "env_noise_var",
        "frame_correlation",
    }
    assert m.frame_correlation == sel.frame_correlation == float(m.prior.frame_correlation) >= 1
    # the values in effect are the chosen ones, and each is the maximum of its curve
    assert m.noise_var == sel.noise_var == float(m.prior.noise_var)
    # the chosen value in every env dimension, averaged: k roundings (measured 0)
    k = m.env_likelihood.noise_var.numel()
    assert float(m.env_likelihood.noise_var.mean()) == pytest.approx(
        sel.env_noise_var, rel=tol(size=k), abs=0
    )
    for name, value in (("noise_var", sel.noise_var), ("env_noise_var", sel.env_noise_var)):
        values, obj = sel.curves[name]
        assert values.shape == obj.shape and len(values) >= noise.GRID
        # the same grid point's 10^g, taken from the curve's vector or alone: one rounding of
        # the power (measured 0)
        assert float(values[obj.argmax()]) == pytest.approx(value, rel=tol(), abs=0)
        assert bool(torch.isfinite(obj).all())
    assert sel.n_folds == 10 and sel.n_scored == 12  # 10 folds over 12 demos, all scored
    summary = m.summary()
    assert summary["noise_var"] == sel.noise_var
    curve = summary["noise_selection"]["curves"]["env_noise_var"]
    assert curve["values"] == values.tolist() and curve["objective"] == obj.tolist()


def test_selection_survives_save_and_load(fitted, tmp_path):
    d, m = fitted
    m.save(tmp_path / "m.pt")
    back = ep.EnvironmentAdaptiveIP.load(tmp_path / "m.pt")
    assert back.noise_var == m.noise_var
    assert back.summary()["env_noise_var"] == m.summary()["env_noise_var"]
    a, b = m.noise_selection, back.noise_selection
    assert b.chosen == a.chosen and (b.n_folds, b.n_scored) == (a.n_folds, a.n_scored)
    for name in a.curves:
        torch.testing.assert_close(b.curves[name][0], a.curves[name][0])
        torch.testing.assert_close(b.curves[name][1], a.curves[name][1])
    obs, _ = d.observe(30)
    torch.testing.assert_close(
        back.predict(obs[:, :, :1], env=d.test_env).mean,
        m.predict(obs[:, :, :1], env=d.test_env).mean,
    )


def test_fixed_values_skip_the_search_and_loo_is_the_former_estimator(fitted):
    d, _ = fitted
    m = ep.EnvironmentAdaptiveIP(observed_dofs=[0], noise_var=0.01, env_noise_var="loo")
    m.fit(d.train, d.train_env, lengths=d.train_lengths)
    assert m.noise_selection is None and m.noise_var == 0.01
    old = ep.LinearEnvironmentLikelihood(noise_var=None)  # a file of an earlier version
    assert old.config["noise_var"] == "loo"
    old.fit(m.demo_theta, (m.demo_env - m.env_loc) / m.env_scale)
    torch.testing.assert_close(m.env_likelihood.noise_var, old.noise_var)
    # only sigma_e^2 searched: sigma^2 stays fixed
    e = ep.EnvironmentAdaptiveIP(observed_dofs=[0], noise_var=0.02)
    e.fit(d.train, d.train_env, lengths=d.train_lengths)
    assert e.noise_var == 0.02 and e.noise_selection.chosen == ("env_noise_var",)


def test_bad_values_are_refused_by_name(fitted):
    _, m = fitted
    with pytest.raises(ValueError, match="noise_var must be 'auto' or a float"):
        ep.InteractionPrimitive(observed_dofs=[0], noise_var="automatic")
    with pytest.raises(ValueError, match="noise_var must be 'auto', 'loo' or a float"):
        ep.EnvironmentAdaptiveIP(observed_dofs=[0], env_noise_var="best")
    with pytest.raises(ValueError, match="noise_var='auto' is chosen by fit"):
        m.noise_var = "auto"


def test_setting_a_float_replaces_the_choice(fitted):
    d, _ = fitted
    m2 = ep.EnvironmentAdaptiveIP(observed_dofs=[0]).fit(
        d.train, d.train_env, lengths=d.train_lengths
    )
    m2.noise_var = 0.05
    assert m2.noise_var == 0.05 == float(m2.prior.noise_var)
    assert m2.noise_selection is None and m2.summary()["noise_selection"] is None


@pytest.mark.numeric
def test_the_choice_does_not_depend_on_units(fitted):
    d, m = fitted
    k = 1e-3
    b = ep.EnvironmentAdaptiveIP(observed_dofs=[0]).fit(
        d.train * k, d.train_env * k, lengths=d.train_lengths
    )
    # the choice is a grid point, 10^g: in other units the same point, to the power's rounding
    # (measured 0); another point would differ by a fine step, a factor 10^(1/(FINE - 1))
    assert b.noise_var == pytest.approx(m.noise_var, rel=tol(), abs=0)
    env_var = m.summary()["env_noise_var"]
    assert b.summary()["env_noise_var"] == pytest.approx(env_var, rel=tol(), abs=0)


def test_noisier_demonstrations_get_a_larger_sigma2():
    """The same latent family with white noise of variance v (in each DoF's standardised
    units) added: the chosen sigma^2 grows with v (it is a predictive choice, which also
    pays for the phase and DMP errors, so it is not v itself)."""
    g = torch.Generator().manual_seed(1)
    t, s = 150, 24
    x = torch.linspace(0, 1, t, dtype=torch.float64)
    a = torch.randn(s, 2, dtype=torch.float64, generator=g)
    base = torch.stack([x * 3, torch.sin(math.pi * x)], -1)  # (T, 2)
    shape = torch.stack([torch.sin(2 * math.pi * x), x**2], -1)
    clean = base + 0.3 * a[:, :1, None] * shape + 0.2 * a[:, 1:, None] * shape.flip(-1)
    scale = clean.std(dim=(0, 1))
    white = torch.randn(clean.shape, dtype=torch.float64, generator=g) * scale
    chosen = [
        ep.InteractionPrimitive(observed_dofs=[0]).fit(clean + math.sqrt(v) * white).noise_var
        for v in (1e-4, 1e-2, 1e-1)
    ]
    assert chosen[0] < chosen[1] < chosen[2], chosen
    assert chosen[2] >= 1e-1 / 2, chosen


@pytest.mark.parametrize("cov_reg", [0.0, "auto"])
def test_noise_selection_never_calls_back_into_the_model(cov_reg):
    """The held-out search is a function of the fitted state's arguments and the settings
    (noise.SelectionSpec): during a fit, nothing in eaip_torch/noise.py calls into
    eaip_torch/primitives.py (it called the model's own moments and arguments back, once per
    fold prior)."""
    import os
    import sys

    from conftest import make_toy_data

    pkg = os.path.dirname(ep.__file__)
    here, model_file = noise.__file__, os.path.join(pkg, "primitives.py")
    back, seen = [], []

    def probe(frame, event, arg):
        if event == "call" and frame.f_back is not None:
            if frame.f_back.f_code.co_filename == here:
                seen.append(frame.f_code.co_name)
                if frame.f_code.co_filename == model_file:
                    back.append(frame.f_code.co_name)

    d = make_toy_data(n_train_per_object=2, n_test_per_object=1, length=60, seed=4)
    m = ep.EnvironmentAdaptiveIP(observed_dofs=[0], n_basis=6, cov_reg=cov_reg)
    sys.setprofile(probe)
    try:
        m.fit(d.train, d.train_env, lengths=d.train_lengths)
    finally:
        sys.setprofile(None)
    assert seen and m.noise_selection is not None and m.noise_selection.n_folds > 0
    assert back == []


def test_the_summary_holds_the_selection_whole_and_each_choice_is_its_curves_best(fitted):
    """summary()["noise_selection"] is the NoiseSelection field by field, JSON-able; each
    searched quantity's value is the best point of its curve (the last pass holds the others
    at their choice), and ``objective`` reads the curve there."""
    _, m = fitted
    sel = m.noise_selection
    got = m.summary()["noise_selection"]
    assert json.loads(json.dumps(got)) == got
    assert got == {
        "noise_var": sel.noise_var,
        "frame_correlation": sel.frame_correlation,
        "env_noise_var": sel.env_noise_var,
        "cov_reg": sel.cov_reg,
        "chosen": list(sel.chosen),
        "objective": "held-out log p(rest | first fraction, e*) per predicted value",
        "fractions": list(sel.fractions),
        "n_folds": sel.n_folds,
        "n_scored": sel.n_scored,
        "seconds": sel.seconds,
        "at_edge": sel.at_edge,
        "curves": {
            k: {"values": v.tolist(), "objective": o.tolist()} for k, (v, o) in sel.curves.items()
        },
        "fallback": None,  # the data sufficed for the search
    }
    assert set(sel.chosen) == set(sel.curves) == {"noise_var", "frame_correlation", "env_noise_var"}
    chosen = {
        "noise_var": sel.noise_var,
        "frame_correlation": sel.frame_correlation,
        "env_noise_var": sel.env_noise_var,
    }
    for name, (values, obj) in sel.curves.items():
        best = int(obj.argmax())
        assert float(values[best]) == chosen[name]
        assert sel.objective(name) == float(obj[best])
    assert sel.objective() == sel.objective("noise_var")
    # the curves over sigma^2 and over kappa cross at the chosen pair: one objective there
    # (the same sums, batched apart: rounding of a sum over the scored values)
    both = sel.objective("noise_var"), sel.objective("frame_correlation")
    assert both[0] == pytest.approx(both[1], rel=tol(size=sel.n_scored * noise.SCORED_FRAMES))


def _on_grid(values: torch.Tensor, grid: torch.Tensor) -> bool:
    """Whether each point of ``grid`` (log10) is among ``values`` (log10), to the rounding of
    10 ** x and its log (a few ulps of numbers of order 10)."""
    return bool(((values[None, :] - grid[:, None]).abs().min(1).values <= 1e-12).all())


def test_each_curve_is_its_grid_then_the_finer_one_around_its_best(fitted):
    """The searched ranges as documented: sigma^2 and kappa on their joint log10 grids
    (GRID x KAPPA_GRID), then a FINE x FINE grid one coarse step either side of the best
    pair, so each choice lies on the lattice of an eighth of a coarse step; each curve through
    the best pair holds its whole coarse grid and the choice. sigma_e^2: its grid (GRID), then
    FINE values one step either side of its best, all of them kept, sorted and distinct."""
    _, m = fitted
    sel = m.noise_selection
    chosen = {"noise_var": sel.noise_var, "frame_correlation": sel.frame_correlation}
    ranges = {
        "noise_var": (noise.NOISE_RANGE, noise.GRID),
        "frame_correlation": (noise.CORRELATION_RANGE, noise.KAPPA_GRID),
        "env_noise_var": (noise.ENV_RANGE, noise.GRID),
    }
    for name, ((lo, hi), n) in ranges.items():
        values, obj = sel.curves[name]
        lv = values.log10()
        assert values.shape == obj.shape and bool((lv[1:] > lv[:-1]).all())
        coarse = torch.linspace(lo, hi, n, dtype=torch.float64)
        assert _on_grid(lv, coarse)
        step = (hi - lo) / (n - 1)
        if name in chosen:  # the coarse grid and the choice, nothing else
            best = math.log10(chosen[name])
            assert len(values) <= n + 1 and _on_grid(lv, torch.tensor([best]))
            k = (best - lo) / (step / 8)
            assert abs(k - round(k)) <= 1e-9
            continue
        # sigma_e^2: the coarse grid's best, then the fine grid around it
        at = torch.tensor([bool((coarse - x).abs().min() <= 1e-12) for x in lv])
        i = int(obj[at].argmax())
        a, b = max(lo, float(coarse[i]) - step), min(hi, float(coarse[i]) + step)
        fine = torch.linspace(a, b, noise.FINE, dtype=torch.float64)
        assert _on_grid(lv, fine)
        both = torch.cat([coarse, fine]).sort().values  # distinct: more than rounding apart
        assert len(values) == 1 + int((both[1:] - both[:-1] > 1e-12).sum())


def _interpolated(z: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """z (T, n) at fractional frame indices idx (K,), linearly between neighbours."""
    lo = idx.floor().long().clamp(0, z.shape[0] - 2)
    w = (idx - lo.to(idx.dtype)).unsqueeze(-1)
    return z[lo] * (1 - w) + z[lo + 1] * w


def _held_out_objective(m, demos, lengths, noise_var, kappa, env=None, env_noise=None, start=None):
    """The module docstring's objective, written out with ``predict``: leave-one-out fold
    priors (the final prior with the fold's moments), each held-out demonstration observed
    over the first fraction f (placed at its true t*, at its own frame rate), its t* found
    by predict's search under the search's starting noise (sigma^2 = FALLBACK_NOISE_VAR,
    kappa = 1: a model whose sigma^2 is "auto" or fixed at that value), then predict's mean
    and band at the scored frames, the mean marginal log density of what was not observed.
    Returns it, the largest condition number of the posterior precisions it solved against,
    and the mean magnitude of its terms (what a rounding error of each term scales with, where
    terms of both signs cancel in the mean). An EaIP's folds
    condition on e (``env``, original units) through `fold_likelihood` at sigma_e^2
    ``env_noise``, their phases found at sigma_e^2 ``start``."""
    from eaip_torch import engine
    from eaip_torch.dmp import default_savgol_window, derivatives

    y = torch.as_tensor(demos, dtype=torch.float64)
    s, t, n = y.shape
    z = (y - m.loc) / m.scale
    win = m.dmp.savgol_window or default_savgol_window(t)
    head = min(t, win if m.dmp.derivative == "savgol" else 3)
    v0 = derivatives(z[:, :head], 1.0 / (t - 1), m.dmp.derivative, win)[0][:, 0]
    od = list(m.observed_dofs)
    frames = torch.linspace(0, t - 1, min(t, noise.SCORED_FRAMES)).round().long().unique()
    total = count = cond = size = 0.0
    for k in range(s):
        keep = [i for i in range(s) if i != k]
        kw = m.prior.build_arguments()
        moments = engine.prior_moments(m.demo_theta[keep], z[keep], v0[keep], 0.0)
        kw.update(engine.moment_arguments(moments))
        at_start = {"noise_var": noise.FALLBACK_NOISE_VAR, "frame_correlation": 1.0}
        at = {"noise_var": noise_var, "frame_correlation": kappa}
        e = None
        if env is not None:
            kw["env_likelihood"] = m.fold_likelihood(keep)
            at_start["env_noise_override"] = torch.tensor(start, dtype=torch.float64)
            at["env_noise_override"] = torch.tensor(env_noise, dtype=torch.float64)
            e = torch.as_tensor(env[k], dtype=torch.float64)[None]
        first = engine.build_prior(**{**kw, **at_start})
        fold = engine.build_prior(**{**kw, **at})
        for f in noise.FRACTIONS:
            t_true = 1.0 + f * (t - 1)
            n_obs = max(3, round(f * (float(lengths[k]) - 1)) + 1)
            idx = fold.placement_indices(n_obs, torch.tensor([t_true], dtype=torch.float64))[0]
            obs = _interpolated(z[k][:, od], idx)
            t_star = engine.estimate_t_star(first, obs[None], e)
            pred = ep.Prediction.from_prior(
                fold, obs * m.scale[od] + m.loc[od], env=e, t_star=t_star
            )
            cond = max(cond, float(pred.precision_condition.max()))
            mean = ((pred.mean - m.loc) / m.scale)[frames]
            var = (pred.std / m.scale).square()[frames]
            w = torch.ones(len(frames), n, dtype=torch.float64)
            w[:, od] = (frames > t_true - 1).to(torch.float64)[:, None]
            ll = -0.5 * (torch.log(2 * math.pi * var) + (z[k][frames] - mean).square() / var)
            total += float((ll * w).sum())
            size += float((ll * w).abs().sum())
            count += float(w.sum())
    return total / count, cond, size / count


@pytest.mark.parametrize(
    ("frame_correlation", "from_present", "length"),
    # T = 61: the true t* - 1 = f (T - 1) of every fraction is a scored frame, the last one
    # observed (not scored)
    [(1.0, True, 100), ("auto", True, 100), (1.0, False, 61)],
)
def test_the_search_scores_what_predict_predicts_for_held_out_demonstrations(
    frame_correlation, from_present, length
):
    """Each point of the curves is the held-out objective that predict's own mean and band
    give (`_held_out_objective`): the search's scans (one eigendecomposition per item for
    every noise level, the frames whitened per kappa) are the same numbers as a prediction of
    each fold's prior, over sigma^2 at the chosen kappa and over kappa at the chosen sigma^2,
    the future continued from the present or rolled out from the start."""
    from conftest import make_toy_data

    d = make_toy_data(n_train_per_object=3, n_test_per_object=1, length=length, seed=5)
    m = ep.InteractionPrimitive(
        observed_dofs=[0], frame_correlation=frame_correlation, from_present=from_present
    )
    m.fit(d.train, lengths=d.train_lengths)
    sel = m.noise_selection
    assert sel.n_folds == sel.n_scored == len(d.train)  # leave-one-out, every one scored
    at = {"noise_var": sel.noise_var, "frame_correlation": sel.frame_correlation}
    for name, (values, obj) in sel.curves.items():
        # the ends, the best and a point between
        for j in sorted({0, 3, int(obj.argmax()), len(values) - 1}):
            point = {**at, name: float(values[j])}
            ref, cond, scale = _held_out_objective(
                m, d.train, d.train_lengths, point["noise_var"], point["frame_correlation"]
            )
            # each term a solve of rank r against the posterior precision: its rounding is
            # eps r cond (Prediction.precision_condition) of its size, and the mean's at most
            # that of the terms' mean magnitude
            bound = tol(size=m.prior.rank, cond=cond) * scale
            assert abs(float(obj[j]) - ref) <= bound, (name, j, float(obj[j]), ref)


@pytest.mark.parametrize("s", [noise.MIN_DEMOS, noise.LOO_MAX, noise.LOO_MAX + 1])
def test_the_folds_are_leave_one_out_up_to_loo_max_then_k_folds(s):
    """MIN_DEMOS demonstrations are enough to choose; leave-one-out up to LOO_MAX of them,
    K_FOLDS folds beyond; every held-out one scored up to MAX_SCORED."""
    from conftest import make_toy_data

    d = make_toy_data(n_train_per_object=4, n_test_per_object=1, length=60, seed=2)
    demos, lengths = d.train[:s], d.train_lengths[:s]
    t0 = time.perf_counter()
    m = ep.InteractionPrimitive(observed_dofs=[0]).fit(demos, lengths=lengths)
    took = time.perf_counter() - t0
    sel = m.noise_selection
    assert "noise_var" in sel.chosen and m.summary()["noise_selection"]["fallback"] is None
    assert sel.n_folds == (s if s <= noise.LOO_MAX else noise.K_FOLDS)
    assert sel.n_scored == min(s, noise.MAX_SCORED)
    assert 0 < sel.seconds <= took  # the search's own time, within the fit's


@pytest.mark.parametrize("kind", ["ip", "eaip"])
def test_too_few_demonstrations_fall_back_and_say_so(kind):
    """Below MIN_DEMOS nothing is held out: the fallback values, no curve, and a warning and
    the summary that name each value kept (the EaIP's sigma_e^2 the regression's own); with
    cov_reg="auto", no shrinkage."""
    from conftest import make_toy_data

    d = make_toy_data(n_train_per_object=1, n_test_per_object=1, length=60, seed=2)
    s = noise.MIN_DEMOS - 1
    demos, env = d.train[:s], d.train_env[:s]
    kept = "noise_var=0.01, frame_correlation=1, cov_reg=0"
    if kind == "eaip":
        m = ep.EnvironmentAdaptiveIP(observed_dofs=[0], cov_reg="auto")
        kept = (
            r"noise_var=0\.01, env_noise_var=[0-9.e+-]+ \(the regression's leave-one-out "
            r"residual, floored\), frame_correlation=1, cov_reg=0"
        )
    else:
        m = ep.InteractionPrimitive(observed_dofs=[0], cov_reg="auto")
    t0 = time.perf_counter()
    with pytest.warns(UserWarning, match=f"fell back to {kept} instead of choosing"):
        m.fit(demos, env)
    took = time.perf_counter() - t0
    sel = m.noise_selection
    assert sel.chosen == () and sel.curves == {} and sel.n_folds == 0
    assert sel.noise_var == noise.FALLBACK_NOISE_VAR and sel.frame_correlation == 1.0
    assert sel.cov_reg == 0.0 == float(m.cov_reg)
    if kind == "eaip":
        assert sel.env_noise_var == m.summary()["env_noise_var"] > 0
    else:
        assert sel.env_noise_var is None
    assert 0 <= sel.seconds <= took
    assert f"S={s}" in m.summary()["noise_selection"]["fallback"]


def test_a_fixed_env_noise_is_kept_and_not_searched(fitted):
    """An EaIP with env_noise_var fixed searches sigma^2 and kappa only: sigma_e^2 stays
    what was given."""
    d, _ = fitted
    m = ep.EnvironmentAdaptiveIP(observed_dofs=[0], env_noise_var=0.05)
    m.fit(d.train, d.train_env, lengths=d.train_lengths)
    sel = m.noise_selection
    assert sel.chosen == ("noise_var", "frame_correlation")
    assert set(sel.curves) == {"noise_var", "frame_correlation"}
    assert sel.env_noise_var == 0.05


def test_auto_chooses_in_forcing_space_too():
    """obs_space="forcing" (eqs 10-12): the held-out prefixes become forcing rows, and the
    choice is still the best point of its curve."""
    from conftest import make_toy_data

    d = make_toy_data(n_train_per_object=3, n_test_per_object=1, length=80, seed=4)
    m = ep.InteractionPrimitive(observed_dofs=[0], obs_space="forcing", frame_correlation=1)
    m.fit(d.train, lengths=d.train_lengths)
    sel = m.noise_selection
    values, obj = sel.curves["noise_var"]
    assert sel.chosen == ("noise_var",) and bool(torch.isfinite(obj).all())
    assert float(values[int(obj.argmax())]) == sel.noise_var == m.noise_var


def test_the_search_over_env_noise_scores_what_predict_predicts():
    """The EaIP's curve over sigma_e^2 (sigma^2 and kappa fixed) is the held-out objective of
    predict conditioned on e* too: each fold's regression refitted on its own demonstrations
    (`fold_likelihood`), at each sigma_e^2, the phases found at the search's start (the
    regression's leave-one-out estimate, what env_noise_var="loo" keeps)."""
    from conftest import make_toy_data

    d = make_toy_data(n_train_per_object=3, n_test_per_object=1, length=100, seed=5)
    # sigma^2 and kappa fixed at the search's starts (the phases are found under the starts)
    fixed = dict(observed_dofs=[0], noise_var=noise.FALLBACK_NOISE_VAR, frame_correlation=1)
    m = ep.EnvironmentAdaptiveIP(**fixed).fit(d.train, d.train_env, lengths=d.train_lengths)
    loo = ep.EnvironmentAdaptiveIP(**fixed, env_noise_var="loo")
    loo.fit(d.train, d.train_env, lengths=d.train_lengths)
    start = float(loo.env_likelihood.noise_var.mean())
    sel = m.noise_selection
    assert sel.chosen == ("env_noise_var",)
    values, obj = sel.curves["env_noise_var"]
    for j in sorted({0, 3, int(obj.argmax()), len(values) - 1}):
        ref, cond, scale = _held_out_objective(
            m, d.train, d.train_lengths, m.noise_var, 1.0, d.train_env, float(values[j]), start
        )
        bound = tol(size=m.prior.rank, cond=cond) * scale  # as in the IP's test
        assert abs(float(obj[j]) - ref) <= bound, (j, float(obj[j]), ref)


def test_the_joint_search_ends_on_curves_through_its_choice():
    """With sigma^2, kappa and sigma_e^2 all "auto" (coordinate ascent: sigma^2 and kappa,
    then sigma_e^2, then sigma^2 and kappa again where sigma_e^2 moved), the curves over
    sigma^2 and kappa are those of the last pass: predict's held-out objective at the chosen
    sigma_e^2 (and each other's choice)."""
    from conftest import make_toy_data

    d = make_toy_data(n_train_per_object=3, n_test_per_object=1, length=100, seed=5)
    m = ep.EnvironmentAdaptiveIP(observed_dofs=[0])
    m.fit(d.train, d.train_env, lengths=d.train_lengths)
    sel = m.noise_selection
    assert sel.n_folds == len(d.train)  # leave-one-out, as the reference
    loo = ep.EnvironmentAdaptiveIP(observed_dofs=[0], env_noise_var="loo")
    loo.fit(d.train, d.train_env, lengths=d.train_lengths)
    start = float(loo.env_likelihood.noise_var.mean())
    assert sel.env_noise_var != start  # sigma_e^2 moved: the last pass is the second
    at = {"noise_var": sel.noise_var, "frame_correlation": sel.frame_correlation}
    for name in ("noise_var", "frame_correlation"):
        values, obj = sel.curves[name]
        for j in sorted({0, int(obj.argmax()), len(values) - 1}):
            point = {**at, name: float(values[j])}
            ref, cond, scale = _held_out_objective(
                m,
                d.train,
                d.train_lengths,
                point["noise_var"],
                point["frame_correlation"],
                d.train_env,
                sel.env_noise_var,
                start,
            )
            bound = tol(size=m.prior.rank, cond=cond) * scale  # as in the IP's test
            assert abs(float(obj[j]) - ref) <= bound, (name, j, float(obj[j]), ref)


def test_a_dof_that_never_moves_changes_no_choice_and_no_other_dof(small_toy):
    """A robot DoF that stays at one value in every demonstration (a gripper never opened)
    is not scored by the held-out objective: its values are that one value, which every
    sigma^2 predicts, and their density only grows as sigma^2 shrinks (it pulled the choice
    from 2.4e-3 to 7.5e-4 and moved DoF 1 by 11 px on the toy). With it appended, sigma^2,
    kappa and the other DoFs' predictions are those of the model without it."""
    d = small_toy
    demos = torch.as_tensor(d.train)
    held = torch.cat([demos, torch.full_like(demos[..., :1], 7.0)], -1)
    plain = ep.InteractionPrimitive([0]).fit(demos, lengths=d.train_lengths)
    with_it = ep.InteractionPrimitive([0]).fit(held, lengths=d.train_lengths)
    assert with_it.noise_var == plain.noise_var
    assert with_it.frame_correlation == plain.frame_correlation
    obs, _ = d.observe(30)
    a, b = plain.predict(obs[..., :1]), with_it.predict(obs[..., :1])
    # the same posterior from sums over a third more rows: eps (T N + r) cond(C) of its size
    size = with_it.length * with_it.n_dofs + with_it.prior.rank
    cond = float(b.precision_condition.max())
    atol = tol(torch.float64, size=size, cond=cond) * float(a.mean.abs().max())
    torch.testing.assert_close(b.mean[..., :2], a.mean, rtol=0, atol=atol)
    assert bool((b.mean[..., 2] == 7.0).all())
