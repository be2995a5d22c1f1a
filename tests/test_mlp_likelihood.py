"""The learned MLP likelihood (eaip_torch/environment.py) against its documented formulas, on
short trainings (a few epochs: seconds, not the tens of seconds of test_environment.py's
end-to-end checks), so that the mutation run can afford them: h_phi recomputed in numpy from
the committee's parameters, the projection from the demonstrations' SVD, the initialisation,
and the held-out scores recomputed from the folds. Plus the linear likelihood's edge cases."""

import math

import numpy as np
import pytest
import torch

from eaip_torch.environment import (
    EnvironmentLikelihood,
    LinearEnvironmentLikelihood,
    MLPEnvironmentLikelihood,
    likelihood_name,
)


def _pairs(s=12, d=14, k=2, seed=0):
    """S demonstrations of theta (S, d) and standardised e (S, k), smoothly nonlinear in theta."""
    g = np.random.default_rng(seed)
    theta = g.normal(size=(s, d)) * np.linspace(0.5, 3.0, d) + 2.0
    a = g.normal(size=(d, k)) / math.sqrt(d)
    e = np.tanh((theta - theta.mean(0)) @ a)
    e = (e - e.mean(0)) / e.std(0)
    return torch.tensor(theta), torch.tensor(e)


def _member(params, j, u):
    """Member j of the committee in numpy: tanh hidden layers, a linear last layer, plus the
    linear skip path W_j u where there is one."""
    ws, bs, skip = params
    x = u
    for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
        x = x @ w[j] + b[j]
        if i < len(ws) - 1:
            x = np.tanh(x)
    return x + (0 if skip is None else u @ skip[j])


def _params(lik):
    net = lik.net
    ws = [w.detach().numpy() for w in net.weights]
    bs = [b.detach().numpy() for b in net.biases]
    skip = None if net.skip is None else net.skip.detach().numpy()
    return ws, bs, skip


def _folds(s, k, seed):
    """The documented folds: a seeded permutation dealt round-robin into K folds."""
    perm = torch.randperm(s, generator=torch.Generator().manual_seed(seed)).numpy()
    held = np.zeros((k, s), dtype=bool)
    for j in range(k):
        held[j, perm[j::k]] = True
    return held


@pytest.fixture(scope="module")
def trained():
    theta, env = _pairs()
    lik = MLPEnvironmentLikelihood(
        hidden=5, depth=2, n_folds=3, max_epochs=40, patience=40, lr=3e-2, seed=2
    )
    return lik.fit(theta, env), theta, env


def test_h_is_the_committee_mean_of_tanh_mlps_on_the_demonstrations_principal_axes(trained):
    lik, theta, env = trained
    th = theta.numpy()
    s = th.shape[0]
    mean, sd = th.mean(0), th.std(0)
    _, sv, vh = np.linalg.svd((th - mean) / sd / math.sqrt(s), full_matrices=False)
    q = s - 1  # all the principal axes by default (S - 1 <= d of them: the data are centred)
    proj = vh[:q].T / sv[0] / sd[:, None]
    got_proj = lik.proj.numpy()
    assert got_proj.shape == (th.shape[1], q)
    # each axis is defined up to its sign: measured 7.0e-15 relative to the largest entry
    signs = np.sign((got_proj * proj).sum(0))
    np.testing.assert_allclose(got_proj, proj * signs, rtol=0, atol=7e-14 * np.abs(proj).max())
    np.testing.assert_allclose(lik.proj_mean.numpy(), mean, rtol=1e-14)
    # h_phi(theta) = (1/K) sum_j g_j(u), u = P^T D^-1 (theta - m) / s_1, on new points too
    pts = th[:4] + np.random.default_rng(5).normal(size=(4, th.shape[1]))
    u = (pts - mean) @ got_proj
    params = _params(lik)
    assert params[2] is not None and np.abs(params[2]).max() > 0  # the skip path was trained
    want = np.mean([_member(params, j, u) for j in range(3)], axis=0)
    got = lik(torch.tensor(pts)).numpy()
    # float64 sums in another order: measured 3.7e-16 relative to the largest value
    np.testing.assert_allclose(got, want, rtol=0, atol=4e-15 * np.abs(want).max())
    # batched input keeps its leading dimensions
    assert lik(torch.tensor(pts).reshape(2, 2, -1)).shape == (2, 2, env.shape[1])


def test_the_held_out_scores_are_recomputed_from_the_folds(trained):
    """val_mse[j]: member j's MSE on its own fold (the rows it never trained on), averaged
    over the env dimensions, at its kept (best) weights; noise_var: the out-of-fold squared
    residual per dimension, each row scored by the member that did not see it."""
    lik, theta, env = trained
    th, e = theta.numpy(), env.numpy()
    held = _folds(th.shape[0], 3, seed=2)
    u = (th - lik.proj_mean.numpy()) @ lik.proj.numpy()
    params = _params(lik)
    resid = np.stack([_member(params, j, u) - e for j in range(3)])  # (K, S, k)
    val = [(resid[j][held[j]] ** 2).mean() for j in range(3)]
    # measured 1.2e-16 and 1.4e-16 relative
    np.testing.assert_allclose(lik.val_mse.numpy(), val, rtol=2e-15)
    oof = (resid**2 * held[..., None]).sum((0, 1)) / th.shape[0]
    np.testing.assert_allclose(lik.noise_var.numpy(), np.maximum(oof, 1e-3), rtol=2e-15)
    assert lik.best_epoch.shape == (3,) and bool((lik.best_epoch >= 0).all())
    assert bool((lik.best_epoch < 40).all())
    # 40 epochs fit the training pairs better than the constant (MSE 1 per standardised dim)
    assert float(((lik(theta) - env) ** 2).mean()) < 0.5


def test_the_initialisation_is_nn_linear_s_and_the_skip_path_starts_at_zero():
    """With a learning rate of 1e-12 the kept weights are the initial ones: uniform in
    +/- 1 / sqrt(fan_in) (weights and biases, as nn.Linear), centred, and a zero skip."""
    theta, env = _pairs(s=30, d=12, seed=1)
    lik = MLPEnvironmentLikelihood(hidden=40, depth=2, n_folds=2, max_epochs=1, lr=1e-12, seed=4)
    lik.fit(theta, env)
    ws, bs, skip = _params(lik)
    fan_ins = [12, 40, 40]  # q = min(S - 1, d) = 12 inputs, then the hidden width
    assert [w.shape for w in ws] == [(2, 12, 40), (2, 40, 40), (2, 40, 2)]
    assert [b.shape for b in bs] == [(2, 40), (2, 40), (2, 2)]
    for w, b, fan_in in zip(ws, bs, fan_ins, strict=True):
        bound = 1 / math.sqrt(fan_in)
        for x in (w, b):
            assert np.abs(x).max() <= bound
            # a uniform draw over +/- bound: the extremes reach past half of it on both sides
            assert x.max() > 0.5 * bound and x.min() < -0.5 * bound
        assert abs(w.mean()) < 0.1 * bound  # 2 * 12 * 40 or more draws: centred
    assert skip.shape == (2, 12, 2) and np.abs(skip).max() < 1e-9
    no_skip = MLPEnvironmentLikelihood(
        hidden=3, depth=1, n_folds=2, max_epochs=1, linear_skip=False, seed=4
    ).fit(theta, env)
    assert no_skip.net.skip is None
    u = (theta.numpy() - no_skip.proj_mean.numpy()) @ no_skip.proj.numpy()
    want = np.mean([_member(_params(no_skip), j, u) for j in range(2)], axis=0)
    # as the trained committee above (3.7e-16 relative)
    np.testing.assert_allclose(
        no_skip(theta).numpy(), want, rtol=0, atol=4e-15 * np.abs(want).max()
    )


def test_the_linear_likelihood_survives_demonstrations_that_do_not_vary():
    """Identical demonstrations: Z = 0, so only the eps added to the ridge keeps the
    Cholesky factor of Z Z^T + lambda I defined (dual form) and of Z^T Z + lambda I
    (primal form); the regression is then the constant mean."""
    for s, d in ((4, 6), (8, 3)):  # dual (S <= d) and primal (S > d)
        theta = torch.ones(s, d, dtype=torch.float64) * 2.5
        env = torch.tensor(np.random.default_rng(s).normal(size=(s, 2)))
        lik = LinearEnvironmentLikelihood(ridge=1e-2).fit(theta, env)
        assert bool(torch.isfinite(lik.weight).all()) and float(lik.weight.abs().max()) == 0
        torch.testing.assert_close(lik(theta[:1])[0], env.mean(0), rtol=1e-14, atol=1e-14)


def test_the_linear_likelihood_linearises_a_batch_with_one_jacobian_per_point():
    theta, env = _pairs(s=6, d=4)
    lik = LinearEnvironmentLikelihood().fit(theta, env)
    pts = theta[:3].reshape(3, 1, 4).expand(3, 2, 4)
    h0, jac = lik.linearize(pts)
    assert h0.shape == (3, 2, 2) and jac.shape == (3, 2, 2, 4)
    assert torch.equal(jac[2, 1], lik.weight)
    torch.testing.assert_close(h0, pts @ lik.weight.T + lik.bias, rtol=0, atol=0)


def test_a_fitted_mlp_reloads_from_its_state_dict(trained):
    """load_state_dict shapes the committee from the saved tensors (K members, q inputs,
    k outputs) before loading them: the reloaded likelihood is the same function."""
    from eaip_torch.environment import resolve_likelihood

    lik, theta, _ = trained
    back = resolve_likelihood({"_target_": likelihood_name(MLPEnvironmentLikelihood), **lik.config})
    back.load_state_dict(lik.state_dict())
    assert not any(p.requires_grad for p in back.parameters())
    assert torch.equal(back(theta), lik(theta))
    torch.testing.assert_close(back.noise_var, lik.noise_var, rtol=0, atol=0)
    ws = [w.shape for w in back.net.weights]
    assert ws == [w.shape for w in lik.net.weights] and back.net.skip is not None


class _Fixed(EnvironmentLikelihood):
    """A user likelihood for the registry tests: e = c, whatever theta."""

    def __init__(self, c: float = 1.0):
        super().__init__()
        self.c = c

    @property
    def config(self):
        return {"c": self.c}


def test_the_registry_builds_registered_classes_only_and_says_why_not():
    from eaip_torch.environment import (
        register_likelihood,
        registered_likelihoods,
        resolve_likelihood,
    )

    name = likelihood_name(LinearEnvironmentLikelihood)
    assert name == "eaip_torch.environment.LinearEnvironmentLikelihood"
    assert {name, likelihood_name(MLPEnvironmentLikelihood)} <= set(registered_likelihoods())
    assert registered_likelihoods() == sorted(registered_likelihoods())
    built = resolve_likelihood({"_target_": name, "ridge": 0.5, "noise_var": 0.2})
    assert isinstance(built, LinearEnvironmentLikelihood)
    assert built.config == {"ridge": 0.5, "noise_var": 0.2, "min_noise_var": 1e-4}
    user = likelihood_name(_Fixed)
    if user not in registered_likelihoods():  # (a second run in the same process)
        with pytest.raises(ValueError, match="is not registered"):
            resolve_likelihood({"_target_": user})
    assert register_likelihood(_Fixed) is _Fixed
    assert user in registered_likelihoods()
    assert resolve_likelihood({"_target_": user, "c": 2.0}).c == 2.0
    for spec, match in (
        ("LinearEnvironmentLikelihood", "must be a dict"),
        ({"ridge": 1.0}, "None is not registered"),
        ({"_target_": "os.system"}, "'os.system' is not registered"),
        ({"_target_": name, "not an identifier": 1}, "invalid argument names"),
        ({"_target_": name, "bogus": 1}, "cannot be built from"),
    ):
        with pytest.raises(ValueError, match=match):
            resolve_likelihood(spec)
    with pytest.raises(TypeError, match="EnvironmentLikelihood subclass"):
        register_likelihood(dict)
    with pytest.raises(TypeError, match="EnvironmentLikelihood subclass"):
        register_likelihood(_Fixed(1.0))
    # the interface's methods a subclass must write say so by name
    with pytest.raises(NotImplementedError, match="_Fixed must implement fit"):
        _Fixed().fit(torch.zeros(3, 2), torch.zeros(3, 1))
    with pytest.raises(NotImplementedError, match="_Fixed must implement forward"):
        _Fixed()(torch.zeros(3, 2))


def test_loading_an_incomplete_or_padded_state_dict_names_the_keys(trained):
    lik, theta, _ = trained
    sd = lik.state_dict()
    # an unfitted likelihood's state has no committee: loading it builds none
    empty = MLPEnvironmentLikelihood()
    MLPEnvironmentLikelihood().load_state_dict(empty.state_dict())
    fresh = MLPEnvironmentLikelihood(**lik.config)
    with pytest.raises(RuntimeError, match="Unexpected key"):
        fresh.load_state_dict({**sd, "bogus": torch.zeros(1)})
    no_noise = {k: v for k, v in sd.items() if k != "noise_var"}
    with pytest.raises(RuntimeError, match=r"Missing key.*noise_var"):
        MLPEnvironmentLikelihood(**lik.config).load_state_dict(no_noise)
    back = MLPEnvironmentLikelihood(**lik.config)
    result = back.load_state_dict({**sd, "bogus": torch.zeros(1)}, strict=False)
    assert result.unexpected_keys == ["bogus"] and result.missing_keys == []
    assert torch.equal(back(theta), lik(theta))
