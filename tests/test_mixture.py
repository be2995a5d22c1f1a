"""MixtureIP: the grouping, the choice of K, the responsibilities, the mixture's moments,
conditioning, save/load and the checks (eaip_torch.mixture)."""

from __future__ import annotations

import copy
import dataclasses
import math
import warnings

import pytest
import torch

from eaip_torch import EnvironmentAdaptiveIP, InteractionPrimitive, MixtureIP, MixtureStream
from eaip_torch.data.toy import make_toy_data
from eaip_torch.engine import log_evidence_at
from eaip_torch.mixture import responsibility_trace
from eaip_torch.plotting import plot_responsibilities

T = 60
SETTINGS = {"n_basis": 8, "noise_var": 1e-3}
EPS = torch.finfo(torch.float64).eps


def _skill(sign: float, s: int, gen: torch.Generator, t: int = T) -> torch.Tensor:
    """s demonstrations (s, t, 3) of one skill: the partner's (x, y) and the robot's DoF,
    y bending up (sign 1) or down (-1), with per-demo amplitude, timing and offset."""
    out = []
    for _ in range(s):
        amp = 1 + 0.1 * torch.randn((), generator=gen, dtype=torch.float64)
        warp = 1 + 0.15 * torch.rand((), generator=gen, dtype=torch.float64)
        u = torch.linspace(0, 1, t, dtype=torch.float64) ** warp
        x = u + 0.02 * torch.randn((), generator=gen, dtype=torch.float64)
        y = sign * amp * torch.sin(math.pi * u)
        r = sign * u**2 + 0.5 * u
        out.append(torch.stack([x, y, r], -1))
    return torch.stack(out)


@pytest.fixture(scope="module")
def two_skills():
    gen = torch.Generator().manual_seed(3)
    return torch.cat([_skill(1.0, 6, gen), _skill(-1.0, 6, gen)])


@pytest.fixture(scope="module")
def mixture(two_skills):
    return MixtureIP([0, 1], max_components=3, **SETTINGS).fit(two_skills)


def test_auto_finds_the_two_skills_and_recognises_them(mixture):
    sel = mixture.selection
    assert mixture.n_fitted == 2 and sel["k"] == 2 and sel["method"] == "held_out_prediction"
    # the one-standard-error rule: one component predicts the held-out rest worse than two by
    # more than its margin, and two is the smallest K within its margin of the best
    err, margin = sel["errors"], sel["margins"]
    best = min(err.values())
    assert err[1] - best > margin[1] and err[2] - best <= margin[2]
    assert torch.equal(mixture.weights, torch.tensor([0.5, 0.5], dtype=torch.float64))
    gen = torch.Generator().manual_seed(11)
    for sign, want in ((1.0, 0), (-1.0, 1)):
        demo = _skill(sign, 1, gen)[0]
        pred = mixture.predict(demo[:12, :2])  # the first 20% of the frames
        assert int(pred.skill) == want
        r = pred.responsibilities
        assert r.shape == (2,) and float(r[want]) > 0.99
        # sums to 1 up to the rounding of a K-term softmax
        assert abs(float(r.sum()) - 1) < 100 * 2 * EPS
        # the robot's DoF follows the recognised skill: its goal is sign * 1 + 0.5
        assert abs(float(pred.mean[-1, 2]) - (sign + 0.5)) < 0.1


def test_single_skill_auto_is_the_single_model():
    gen = torch.Generator().manual_seed(5)
    demos = _skill(1.0, 7, gen)
    mix = MixtureIP([0, 1], **SETTINGS).fit(demos)
    assert mix.n_fitted == 1 and mix.selection["k"] == 1
    single = InteractionPrimitive([0, 1], **SETTINGS).fit(demos)
    obs = _skill(1.0, 1, gen)[0, :15, :2]
    a, b = mix.predict(obs), single.predict(obs)
    assert torch.equal(a.responsibilities, torch.ones(1, dtype=torch.float64))
    # the one component is the single model fitted on the same demonstrations: the same
    # operations in the same order, so the same numbers
    assert torch.equal(a.mean, b.mean) and torch.equal(a.mean_of("moment"), b.mean)
    assert torch.equal(a.std, b.std) and torch.equal(a.t_star, b.t_star)


def test_auto_on_the_paper_toy_is_the_single_model():
    """One task whose variation (the object's height) shows only after the first frames: a
    mixture cannot predict the rest better, and "auto" keeps the single model."""
    data = make_toy_data(n_train_per_object=4, n_test_per_object=1, length=150, seed=0)
    demos, lengths = torch.as_tensor(data.train), torch.as_tensor(data.train_lengths)
    settings = {"n_basis": 10, "noise_var": 1e-3}
    mix = MixtureIP([0, 1], max_components=2, **settings).fit(demos, lengths=lengths)
    assert mix.n_fitted == 1 and mix.selection["k"] == 1
    assert set(mix.selection["errors"]) == {1, 2}  # K = 2 was tried
    single = InteractionPrimitive([0, 1], **settings).fit(demos, lengths=lengths)
    obs = torch.as_tensor(data.test_raw[0])[:40]
    a, b = mix.predict(obs), single.predict(obs)
    # the single model itself (same operations, same order): equal, within 1e-8 a fortiori
    assert torch.equal(a.mean, b.mean) and torch.equal(a.std, b.std)
    assert float((a.mean - b.mean).abs().max()) <= 1e-8


def test_log_evidence_is_a_density_of_the_original_units(two_skills, mixture):
    """Scaling every value by c scales the density by c^-(T' n): each component's Jacobian."""
    c = 1000.0
    big = MixtureIP([0, 1], n_components=2, **SETTINGS).fit(two_skills * c)
    obs = two_skills[0, :12, :2]
    a, b = mixture.predict(obs), big.predict(obs * c)
    shift = obs.numel() * math.log(c)
    # the numbers are sums of about T' n = 24 terms of size |log evidence| ~ 1e2: rounding
    # of 1e2 x 24 eps relative, 100 times over
    tol = 100 * 24 * EPS * float(a.log_evidence.abs().max() + shift)
    assert torch.allclose(b.log_evidence, a.log_evidence - shift, rtol=0, atol=tol)
    # a softmax of the evidences: r_k moves by at most a quarter of the evidences' change
    assert torch.allclose(b.responsibilities, a.responsibilities, rtol=0, atol=tol)


def test_log_evidence_at_is_the_dense_gaussian(mixture, two_skills):
    comp = mixture.components[0]
    prior = comp.prior
    z, _ = comp.standardise_observed(two_skills[:2, :10, :2])
    t_star = torch.tensor([14, 20])
    got = log_evidence_at(prior, z, t_star)
    idx = prior.placement_indices(z.shape[1], t_star)
    rows, resid, noise = prior.position_rows(z, idx, z[:, 0])
    cov = rows @ rows.transpose(-1, -2) + noise * torch.eye(rows.shape[1], dtype=rows.dtype)
    want = torch.distributions.MultivariateNormal(torch.zeros_like(resid), cov).log_prob(resid)
    # the dense route factors a (T' n)^2 covariance of condition ~ 1 / noise_var: its rounding
    # is ~ m eps / noise_var of |log p|; 100 times over
    tol = 100 * rows.shape[1] * EPS / 1e-3 * float(want.abs().max())
    assert torch.allclose(got, want, rtol=0, atol=tol)


def test_moments_and_sample(mixture, two_skills):
    gen = torch.Generator().manual_seed(2)
    # item 0 halfway between the skills (y = 0): neither is certain; item 1 the second's
    between = two_skills[0, :4, :2].clone()
    between[:, 1] = 0
    obs = torch.stack([between, two_skills[7, :4, :2]])
    pred = mixture.predict(obs)
    r = pred.responsibilities
    assert 0.01 < float(r[0, 0]) < 0.99, r
    assert r.shape == (2, 2) and pred.skill.shape == (2,)
    means = torch.stack([p.mean for p in pred.components], -1)
    bands = torch.stack([p.std for p in pred.components], -1)
    m = (means * r[:, None, None]).sum(-1)
    var = ((bands.square() + (means - m[..., None]).square()) * r[:, None, None]).sum(-1)
    # sums of K = 2 weighted terms and a square root, in another order
    rel = 100 * 4 * EPS
    assert torch.allclose(pred.mean_of("moment"), m, rtol=0, atol=rel * float(m.abs().max()))
    assert torch.allclose(pred.std, var.sqrt(), rtol=0, atol=rel * float(var.max()) ** 0.5)
    best = torch.stack([means[b, ..., int(pred.skill[b])] for b in range(2)])
    assert torch.equal(pred.mean, best)
    draws = pred.sample(200, generator=gen)
    assert draws.shape == (200, 2, T, 3)
    with pytest.raises(ValueError, match=r"k = 10000000000 draws of shape \(2, \d+, 3\)"):
        pred.sample(10**10)  # more than any machine's memory: refused naming k
    # the second item is certain: its draws scatter about its component's mean by its band
    k = int(pred.skill[1])
    dev = (draws[:, 1, 1:] - pred.components[k].mean[1, 1:]) / pred.components[k].std[1, 1:]
    assert float(dev.abs().max()) < 6
    with pytest.raises(ValueError, match="kind"):
        pred.mean_of("median")


@pytest.mark.parametrize("other", [0.0, 1e-300, 1e-30, 1e-17, 1e-16, 2e-16, 1e-14, 1e-9, 1e-3])
def test_the_band_of_one_prediction_is_the_moments_at_any_responsibility(
    mixture, two_skills, other
):
    """One prediction's band is sqrt(sum_k r_k (s_k^2 + (mean_k - mean)^2)) whatever the
    responsibilities: where the other component's share is below the band's rounding the
    most likely one's band is returned without forming the other's, and only there (a share
    of 2e-16 with means ~2 apart and a band of ~0.02 moves the band by ~1e-12 of itself)."""
    pred = mixture.predict(two_skills[7, :20, :2])
    k = int(pred.skill)
    r = torch.full((2,), other, dtype=torch.float64)
    r[k] = 1 - other
    pred = dataclasses.replace(pred, responsibilities=r)
    means = torch.stack([p.mean for p in pred.components], -1)
    bands = torch.stack([p.std for p in pred.components], -1)
    m = means @ r
    var = (bands.square() + (means - m[..., None]).square()) @ r
    # sums of K = 2 weighted terms and a square root, in another order (the package's
    # shortcut is within eps / 16 of the band by its bound)
    rel = 100 * 4 * EPS
    assert torch.allclose(pred.std, var.sqrt(), rtol=rel, atol=0)


def test_condition_reweights_by_the_via_points_density(mixture, two_skills):
    obs = two_skills[0, :4, :2].clone()
    obs[:, 1] = 0  # halfway between the skills: both plausible
    assert 0.01 < float(mixture.predict(obs).responsibilities[1]) < 0.99
    pred = mixture.predict(obs)
    goal = torch.tensor([[-0.5]], dtype=torch.float64)  # the robot's goal of the second skill
    new = pred.condition([-1], goal, dofs=[2], noise_var=1e-4)
    assert int(new.skill) == 1 and float(new.responsibilities[1]) > 0.99
    # each component's reweighting is its predictive density of the goal, dense
    for k, p in enumerate(pred.components):
        off, rows = p.positions_affine([-1])
        g = rows[0, 0, 2]
        sd2 = p.prior.scale[2] ** 2
        # the goal's variance in the component: its trajectory band there (J Sigma J^T, held
        # to the rollout of posterior draws in test_prediction_object) plus the via noise
        var = p.band(noise=False)[-1, 2] ** 2 + 1e-4 * sd2
        mu = off[0, 0, 2] + g @ p.latent_mean[0]
        want = torch.distributions.Normal(mu, var.sqrt()).log_prob(goal[0, 0])
        got = new.log_evidence[k] - pred.log_evidence[k]
        # Woodbury in r latent dimensions against the dense 1 x 1 variance: rounding of
        # r eps of the magnitudes involved (measured 3e-16 relative), 100 times over
        size = abs(float(want)) + abs(float(pred.log_evidence[k])) + 1
        assert abs(float(got - want)) < 100 * p.prior.rank * EPS * size
    assert abs(float(new.components[1].mean[-1, 2]) + 0.5) < 0.01


def test_skills_labels_fit_one_component_each(two_skills):
    labels = ["up"] * 6 + ["down"] * 6
    mix = MixtureIP([0, 1], **SETTINGS).fit(two_skills, skills=labels)
    assert mix.skills == ("up", "down") and mix.n_fitted == 2
    alone = InteractionPrimitive([0, 1], **SETTINGS).fit(two_skills[6:])
    obs = two_skills[8, :12, :2]
    assert torch.equal(mix.predict(obs).components[1].mean, alone.predict(obs).mean)
    with pytest.raises(ValueError, match="n_components=3"):
        MixtureIP([0, 1], n_components=3, **SETTINGS).fit(two_skills, skills=labels)
    with pytest.raises(ValueError, match="at least 2 demonstrations"):
        MixtureIP([0, 1], **SETTINGS).fit(two_skills, skills=["a"] * 11 + ["b"])
    with pytest.raises(ValueError, match="12 labels"):
        MixtureIP([0, 1], **SETTINGS).fit(two_skills, skills=labels[:5])


def test_skills_labels_in_a_numpy_array_are_the_same_labels(two_skills):
    """fit(skills=) takes a numpy array of ints or strings as it takes a list or a tensor
    (an array was refused as not a sequence)."""
    import numpy as np

    labels = [0] * 6 + [1] * 6
    want = MixtureIP([0, 1], **SETTINGS).fit(two_skills, skills=labels)
    obs = two_skills[7, :12, :2]
    for arr in (np.array(labels), np.array(["a"] * 6 + ["b"] * 6)):
        got = MixtureIP([0, 1], **SETTINGS).fit(two_skills, skills=arr)
        assert got.n_fitted == 2 and list(got.skills) == list(dict.fromkeys(arr.tolist()))
        assert torch.equal(got.predict(obs).mean, want.predict(obs).mean)
    # a list of numpy's ints (indexing an array gives them) is the same labels too
    got = MixtureIP([0, 1], **SETTINGS).fit(two_skills, skills=list(np.array(labels)))
    assert got.skills == (0, 1) and torch.equal(got.predict(obs).mean, want.predict(obs).mean)
    # lengths of the wrong shape are named by the shape given, not a component's slice of it
    lengths = torch.full((12, 1), 40.0)
    with pytest.raises(ValueError, match=r"^lengths must have shape \(12,\).*\(12, 1\)"):
        MixtureIP([0, 1], **SETTINGS).fit(two_skills, skills=labels, lengths=lengths)


def test_fixed_k_and_its_checks(two_skills):
    mix = MixtureIP([0, 1], n_components=2, seed=4, **SETTINGS).fit(two_skills)
    # the two skills, 6 each: the first component's demos are the first skill's
    first = InteractionPrimitive([0, 1], **SETTINGS).fit(two_skills[:6])
    assert torch.equal(mix.components[0].demo_theta, first.demo_theta)
    with pytest.raises(ValueError, match="groups of at least 2"):
        MixtureIP([0, 1], n_components=7, **SETTINGS).fit(two_skills)
    with pytest.raises(ValueError, match="n_components"):
        MixtureIP([0, 1], n_components="many")
    with pytest.raises(ValueError, match="n_components"):
        MixtureIP([0, 1], n_components=0)
    with pytest.raises(ValueError, match="model must be one of"):
        MixtureIP([0, 1], model="promp")
    with pytest.raises(ValueError, match="obs_space"):
        MixtureIP([0, 1], obs_space="forcing")
    with pytest.raises(ValueError, match="auto_observed"):
        MixtureIP([0, 1], auto_observed=1.0)
    with pytest.raises(TypeError, match="auto_observed"):
        MixtureIP([0, 1], auto_observed="half")
    with pytest.raises(RuntimeError, match="not fitted"):
        MixtureIP([0, 1]).predict(two_skills[0, :5, :2])


def test_save_load_round_trip_and_refusals(mixture, two_skills, tmp_path):
    path = tmp_path / "mix.pt"
    mixture.save(path)
    back = MixtureIP.load(path)
    obs = two_skills[3, :12, :2]
    a, b = mixture.predict(obs), back.predict(obs)
    assert torch.equal(a.responsibilities, b.responsibilities) and torch.equal(a.mean, b.mean)
    assert back.skills == mixture.skills and back.selection["k"] == 2
    assert back.selection == mixture.selection  # keyed as fit keys it (the file's keys are str)
    assert set(back.selection["errors"]) == set(range(1, 4))
    assert back.config == mixture.config and back.auto_observed == mixture.auto_observed
    payload = torch.load(path, weights_only=True)
    payload["state_dict"]["weights"] = torch.tensor([0.9, 0.9], dtype=torch.float64)
    torch.save(payload, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="sum to 1"):
        MixtureIP.load(tmp_path / "bad.pt")
    payload["state_dict"]["weights"] = torch.tensor([0.5, 0.5], dtype=torch.float64)
    payload["state_dict"]["component1.theta_mean"] = torch.full((24,), math.nan)
    torch.save(payload, tmp_path / "nan.pt")
    with pytest.raises(ValueError, match="component 1"):
        MixtureIP.load(tmp_path / "nan.pt")
    torch.save({"format": "eaip_torch.mixture/1", "x": _Pickled()}, tmp_path / "pickle.pt")
    with pytest.raises(ValueError, match="refusing to load"):
        MixtureIP.load(tmp_path / "pickle.pt")


class _Pickled:
    """An object only a full unpickler rebuilds: weights_only refuses it."""


def test_eaip_components_take_e(two_skills):
    env = torch.cat([torch.full((6, 1), 1.0), torch.full((6, 1), -1.0)]).double()
    env = env + 0.05 * torch.randn(12, 1, generator=torch.Generator().manual_seed(0)).double()
    mix = MixtureIP([0, 1], n_components=2, model="eaip", **SETTINGS).fit(two_skills, env)
    assert mix.n_fitted == 2 and all(isinstance(c, EnvironmentAdaptiveIP) for c in mix.components)
    # e* = 1 is the first skill's: within the mixture's demonstrations, no warning (the other
    # component has not seen it; the mixture checks against every skill's e*)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        pred = mix.predict(two_skills[2, :12, :2], env=torch.tensor([1.0], dtype=torch.float64))
    assert int(pred.skill) == 0 and float(pred.responsibilities[0]) > 0.99


def test_log_evidence_is_the_dense_gaussian_of_every_component(two_skills):
    """The batched evidence (Woodbury in r, K components at once, ranks padded) equals the
    dense Gaussian of each component's frame and e* rows, in original units, the frames'
    noise the values' pooled one (sum_k w_k sigma_k^2 scale_k^2 per DoF) for every component."""
    env = torch.cat([torch.full((6, 1), 1.0), torch.full((6, 1), -1.0)]).double()
    env = env + 0.05 * torch.randn(12, 1, generator=torch.Generator().manual_seed(0)).double()
    labels = [0] * 4 + [1] * 8  # unequal ranks: the first component's is padded
    demos = torch.cat([two_skills[:4], two_skills[4:6], two_skills[6:]])
    env = torch.cat([env[:4], env[4:6], env[6:]])
    mix = MixtureIP([0, 1], model="eaip", env_noise_var=0.01, **SETTINGS)
    mix.fit(demos, env, skills=labels)
    assert mix.components[0].prior.rank != mix.components[1].prior.rank
    obs, e = two_skills[[2, 9], :10, :2], env[[2, 9]]
    pred = mix.predict(obs, e)
    pooled = sum(
        w * c.prior.noise_var * c.prior.obs_scale.square()
        for w, c in zip(mix.weights, mix.components, strict=True)
    )
    for k, (comp, p) in enumerate(zip(mix.components, pred.components, strict=True)):
        prior = comp.prior.replace(frame_correlation=1.0)
        z, _ = comp.standardise_observed(obs)
        idx = prior.placement_indices(z.shape[1], p.t_star)
        rows, resid, _ = prior.position_rows(z, idx, z[:, 0])
        e_rows, e_resid, e_noise = prior.env_rows(prior.check_env(e, 2))
        a = torch.cat([rows, e_rows], 1)
        v = torch.cat([resid, e_resid], 1)
        frames = (pooled / prior.obs_scale.square()).repeat(z.shape[1])  # rows frame-major
        r = torch.cat([frames, e_noise])
        cov = a @ a.transpose(-1, -2) + torch.diag(r)
        dense = torch.distributions.MultivariateNormal(torch.zeros_like(v), cov).log_prob(v)
        dense = dense - z.shape[1] * torch.log(prior.obs_scale).sum()
        dense = dense - torch.log(prior.env_scale).sum()
        # the dense route factors an m x m covariance: its rounding is ~ m eps cond(cov) of
        # |log p| (the Woodbury one's is smaller, r x r of condition <= cond(cov)); 100 times
        m = cov.shape[-1]
        tol = 100 * m * EPS * float(torch.linalg.cond(cov).max()) * float(dense.abs().max())
        assert torch.allclose(pred.log_evidence[:, k], dense, rtol=0, atol=tol)
        # one movement at a time: its factors formed on the first call and kept for the
        # second, or formed on every call where the components keep no tables
        for i in range(2):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # warned once per model, above
                firsts = [mix.predict(obs[i], e[i]).log_evidence for _ in range(2)]
            for got in firsts:
                assert torch.allclose(got[k], dense[i], rtol=0, atol=tol)
    for comp in mix.components:
        comp.keep_tables = False
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            got = mix.predict(obs[1], e[1]).log_evidence
        assert torch.allclose(got, firsts[0], rtol=0, atol=tol)
    finally:
        for comp in mix.components:
            comp.keep_tables = True


def test_a_likelihood_edited_in_place_moves_the_responsibilities(two_skills):
    """The evidence's e* rows and the factors kept for it are those of the components'
    likelihoods as they are now: an in-place edit of one (its weight tripled) gives the
    log evidence of a mixture fitted fresh with that likelihood, single and batched."""
    env = torch.cat([torch.full((6, 1), 1.0), torch.full((6, 1), -1.0)]).double()
    env = env + 0.05 * torch.randn(12, 1, generator=torch.Generator().manual_seed(0)).double()
    mix = MixtureIP([0, 1], n_components=2, model="eaip", **SETTINGS).fit(two_skills, env)
    obs, e = two_skills[2, :12, :2], torch.tensor([0.0], dtype=torch.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the other skill's e*
        before = mix.predict(obs, env=e).log_evidence
        with torch.no_grad():
            mix.components[0].env_likelihood.weight.mul_(3.0)
        single = mix.predict(obs, env=e).log_evidence
        batch = mix.predict(obs[None], env=e[None]).log_evidence[0]
        # the same components, with the stacks and factors formed anew (keep_tables off)
        for comp in mix.components:
            comp.keep_tables = False
        fresh = mix.predict(obs, env=e).log_evidence
        cond = max(float(p.precision_condition) for p in mix.predict(obs, env=e).components)
    assert float((single[0] - before[0]).abs()) > 1.0  # the edit moves the evidence
    # the same maths formed kept and per call: sums of m = 25 terms and r x r solves, each
    # within ~ m eps cond(C) of |log p|; 100 times over
    tol = 100 * 25 * EPS * cond * float(fresh.abs().max())
    assert torch.allclose(single, fresh, rtol=0, atol=tol)
    assert torch.allclose(batch, fresh, rtol=0, atol=tol)


@pytest.mark.parametrize("strict", [False, True])
def test_inputs_are_checked_against_every_skill_not_each_component(two_skills, strict):
    """A skill's movements lie far outside the other skills' demonstrations by nature: the
    mixture checks its inputs (frames, start, e*) against every skill's together. Each skill's
    movements then predict and stream without a warning or, strict, a refusal; an input
    outside every skill's is still warned of (once per mixture), or refused."""
    offset = torch.tensor([5.0, 5.0, 0.0], dtype=torch.float64)  # skill B far from skill A
    demos = torch.cat([two_skills[:6], two_skills[6:] + offset])
    env = torch.cat([torch.full((6, 1), 1.0), torch.full((6, 1), -1.0)]).double()
    env = env + 0.05 * torch.randn(12, 1, generator=torch.Generator().manual_seed(0)).double()
    mix = MixtureIP([0, 1], n_components=2, model="eaip", strict_inputs=strict, **SETTINGS)
    mix.fit(demos, env)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # not one warning
        for i in (0, 7):
            demo = demos[i]
            pred = mix.predict(demo[:12, :2], env=env[i], start=demo[0])
            assert int(pred.skill) == (i >= 6)
            stream = MixtureStream(mix, env=env[i], start=demo[0])
            for frame in demo[:12, :2]:
                stream.observe(frame)
            assert stream.responsibilities.shape == (2,)  # one per component
            assert int(stream.skill) == (i >= 6)
    far = demos[7, :12, :2] + 50.0  # outside both skills' ranges
    if strict:
        with pytest.raises(ValueError, match="strict_inputs=True"):
            mix.predict(far, env=env[7])
        stream = MixtureStream(mix, env=env[7])
        with pytest.raises(ValueError, match="strict_inputs=True"):
            stream.observe(far[0])
        assert stream.n_frames == 0
    else:
        with pytest.warns(UserWarning, match="observed: DoF"):
            mix.predict(far, env=env[7])
        with pytest.warns(UserWarning, match="env \\(e\\*\\)"):
            mix.predict(demos[7, :12, :2], env=torch.tensor([10.0], dtype=torch.float64))
        # one component made strict makes the mixture's check strict (not only the first's)
        mix.components[1].strict_inputs = True
        with pytest.raises(ValueError, match="strict_inputs=True"):
            mix.predict(far, env=env[7])
        mix.components[1].strict_inputs = False


def _log_evidence_dense(mixture, k, frames, placements) -> torch.Tensor:
    """log p(frames) of component k at independent frames placed at ``placements``, in
    original units: the dense Gaussian of the rows, with the values' pooled noise
    (sum_j w_j sigma_j^2 scale_j^2 per DoF), minus the standardisation's Jacobian."""
    comp = mixture.components[k]
    prior = comp.prior
    z, _ = comp.standardise_observed(frames[None])
    idx = torch.tensor([placements], dtype=z.dtype)
    rows, resid, _ = prior.replace(frame_correlation=1.0).position_rows(z, idx, z[:, 0])
    rows, resid = rows[0], resid[0]
    pooled = sum(
        w * c.prior.noise_var * c.prior.obs_scale.square()
        for w, c in zip(mixture.weights, mixture.components, strict=True)
    )
    noise = (pooled / prior.obs_scale.square()).repeat(frames.shape[0])  # rows frame-major
    cov = rows @ rows.T + torch.diag(noise)
    mvn = torch.distributions.MultivariateNormal(torch.zeros_like(resid), cov)
    return mvn.log_prob(resid) - frames.shape[0] * torch.log(prior.obs_scale).sum()


def test_stream_responsibilities_are_predicts_where_the_placements_match(mixture):
    n = 15
    for k, comp in enumerate(mixture.components):
        # the component's own mean movement at the demonstrations' pace: its stream's DTW
        # places frame i on reference frame i, as predict with t* = n spreads them
        frames = (comp.reference * comp.scale + comp.loc)[:n, :2]
        stream = MixtureStream(mixture)
        for f in frames:
            stream.observe(f)
            r = stream.responsibilities
            assert r.shape == (2,) and abs(float(r.sum()) - 1) < 100 * 2 * EPS
        assert stream.placements[k] == list(range(n))
        pred = mixture.predict(frames, t_star=torch.tensor(n))
        got, want = stream.log_evidence[k], pred.log_evidence[k]
        # the same Woodbury evidence, its n x 2 rows' information summed frame by frame
        # instead of at once: rounding of m eps relative per entry, amplified by the
        # conditioning of I + Lambda (~ m / noise_var); 100 times over
        m = 2 * n
        tol = 100 * m * EPS / SETTINGS["noise_var"] * (abs(float(want)) + 1)
        assert abs(float(got - want)) < tol
        # the other component's stream places the frames by its own DTW, not predict's
        # spread: its evidence is the dense Gaussian at those placements
        other = 1 - k
        dense = _log_evidence_dense(mixture, other, frames, stream.placements[other])
        assert abs(float(stream.log_evidence[other] - dense)) < 100 * m * EPS / SETTINGS[
            "noise_var"
        ] * (abs(float(dense)) + 1)
        logits = [want, dense] if k == 0 else [dense, want]
        want_r = torch.softmax(torch.log(mixture.weights) + torch.stack(logits), -1)
        # a softmax moves by at most a quarter of its logits' change
        assert torch.allclose(stream.responsibilities, want_r, rtol=0, atol=tol)
        assert int(stream.skill) == int(pred.skill) == k


def test_stream_responsibilities_move_to_the_observed_skill():
    gen = torch.Generator().manual_seed(11)
    demos = torch.cat([_skill(1.0, 6, gen), _skill(-1.0, 6, gen)])
    mix = MixtureIP([0, 1], n_components=2, **SETTINGS).fit(demos)
    for sign, right in ((1.0, 0), (-1.0, 1)):
        demo = _skill(sign, 1, gen)[0]
        stream = MixtureStream(mix)
        trace = []
        for f in demo[:20, :2]:
            trace.append(float(stream.observe(f).responsibilities[right]))
        # both skills start at rest at the same place: the first frame cannot tell them apart
        assert 0.1 < trace[0] < 0.9
        # y bends up or down within the first frames; from the 4th on the skill is known
        assert min(trace[3:]) > 0.99
        pred = stream.predict()
        assert int(pred.skill) == right and pred.mean.shape == (T, 3)
        assert pred is stream.predict()  # no new frame, the same object
        # the robot's DoF follows the recognised skill (goal sign + 0.5)
        assert abs(float(pred.mean[-1, 2]) - (sign + 0.5)) < 0.1


def test_stream_refuses_bad_input_unchanged(mixture, two_skills):
    stream = MixtureStream(mixture)
    with pytest.raises(RuntimeError, match="frame first"):
        stream.responsibilities  # noqa: B018
    stream.observe(two_skills[0, 0, :2])
    before = stream.responsibilities.clone()
    with pytest.raises(ValueError, match="frame must have shape"):
        stream.observe(two_skills[0, 1])
    with pytest.raises(ValueError, match="NaN"):
        stream.observe(torch.tensor([math.nan, 0.0], dtype=torch.float64))
    assert stream.n_frames == 1 and all(s.n_frames == 1 for s in stream.streams)
    assert torch.equal(stream.responsibilities, before)
    with pytest.raises(TypeError, match="mixture must be a MixtureIP"):
        MixtureStream(mixture.components[0])
    stream.reset()
    assert stream.n_frames == 0 and stream.placements == [[], []]


def test_trace_and_figure_of_the_responsibilities(mixture, two_skills, tmp_path):
    frames = two_skills[[0, 7], :10, :2]
    trace = responsibility_trace(mixture, frames)
    assert trace.shape == (2, 10, 2)
    stream = MixtureStream(mixture)
    for i, f in enumerate(frames[1]):
        assert torch.equal(stream.observe(f).responsibilities, trace[1, i])
    assert torch.equal(responsibility_trace(mixture, frames[1]), trace[1])
    path = plot_responsibilities(mixture, frames, tmp_path / "r.png", titles=["up", "down"])
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="titles"):
        plot_responsibilities(mixture, frames, tmp_path / "r.png", titles=["up"])
    with pytest.raises(ValueError, match="frames must have shape"):
        responsibility_trace(mixture, frames[0, 0])


def test_a_component_setting_set_on_the_mixture_is_refused_by_name(mixture, two_skills):
    """mix.noise_var = 0.5 was taken and did nothing (each component predicts with its own):
    it is refused, naming the components as the place to set it; the mixture's own settings
    and attributes stay settable."""
    obs = two_skills[3, :12, :2]
    before = mixture.predict(obs).mean
    for name, value in (("noise_var", 0.5), ("strict_inputs", True), ("n_basis", 5)):
        with pytest.raises(AttributeError, match=rf"^{name} is a setting of each component"):
            setattr(mixture, name, value)
    assert torch.equal(mixture.predict(obs).mean, before)
    copy_ = copy.deepcopy(mixture)
    copy_.seed = 3  # the mixture's own
    assert copy_.seed == 3 and mixture.seed != 3


def test_every_component_is_scored_on_the_same_frames_with_an_idle_start(mixture, two_skills):
    """A mixture does not leave out an idle start: its responsibilities compare the
    components' evidence on one set of frames, so each component predicts from all of them,
    as the component's engine.predict (which does not look) does."""
    from eaip_torch import engine

    obs = torch.cat([two_skills[7, :1, :2].expand(40, -1), two_skills[7, :15, :2]])
    pred = mixture.predict(obs)
    for comp, got in zip(mixture.components, pred.components, strict=True):
        z = comp.standardise_observed(obs)[0].reshape(1, -1, 2)
        assert torch.equal(got.t_star.reshape(-1), engine.predict(comp.prior, z)[3].t_star)
    # the component alone does look (the frames from the partner's start on)
    alone = mixture.components[1].predict(obs)
    assert int(alone.t_star) != int(pred.components[1].t_star)
