"""The learned MLP likelihood (eaip_torch/environment.py) against its documented formulas, on
short trainings (a few epochs: seconds, not the tens of seconds of test_environment.py's
end-to-end checks), so that the mutation run can afford them: h_phi recomputed in numpy from
the committee's parameters, the projection from the demonstrations' SVD, the initialisation,
and the held-out scores recomputed from the folds. Plus the linear likelihood's edge cases."""

import copy
import math
import os

import numpy as np
import pytest
import torch
from conftest import tol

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


def _axes_cond(sv, q):
    """How much an SVD's q leading singular vectors amplify rounding: the largest singular
    value over the smallest gap between two kept ones or to the next (0 for centred data)."""
    gaps = np.abs(np.diff(sv[: q + 1])) if q < len(sv) else np.abs(np.diff(sv[:q]))
    if q == len(sv):
        gaps = np.append(gaps, sv[q - 1])
    return sv[0] / max(gaps.min(), np.finfo(float).tiny)


def _fan_ins(lik):
    """The lengths of the dot products a member's forward pass sums (every layer's fan-in)."""
    return sum(w.shape[-2] for w in _params(lik)[0])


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


@pytest.fixture  # per test, not per module: mutmut credits a module fixture's fit to one test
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
    # each axis is defined up to its sign, and to eps (S + d) over its singular-value gap
    # (measured 7.0e-15 relative to the largest entry); the mean of S values
    signs = np.sign((got_proj * proj).sum(0))
    t = tol(torch.float64, size=sum(th.shape), cond=_axes_cond(sv, q))
    np.testing.assert_allclose(got_proj, proj * signs, rtol=0, atol=t * np.abs(proj).max())
    atol = tol(torch.float64, size=s) * np.abs(th).max()
    np.testing.assert_allclose(lik.proj_mean.numpy(), mean, rtol=0, atol=atol)
    # h_phi(theta) = (1/K) sum_j g_j(u), u = P^T D^-1 (theta - m) / s_1, on new points too
    pts = th[:4] + np.random.default_rng(5).normal(size=(4, th.shape[1]))
    u = (pts - mean) @ got_proj
    params = _params(lik)
    assert params[2] is not None and np.abs(params[2]).max() > 0  # the skip path was trained
    want = np.mean([_member(params, j, u) for j in range(3)], axis=0)
    got = lik(torch.tensor(pts)).numpy()
    # float64 sums in another order, the layers' dot products (measured 3.7e-16 relative
    # to the largest value: margin > 1e3)
    atol = tol(torch.float64, size=_fan_ins(lik)) * np.abs(want).max()
    np.testing.assert_allclose(got, want, rtol=0, atol=atol)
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
    # means of squared residuals of the forward passes: twice their relative rounding, which
    # is relative to the outputs, not the residuals (measured 1.2e-16 and 1.4e-16 relative)
    ratio = np.sqrt((e**2).mean() / min(val))
    rel = 2 * tol(torch.float64, size=_fan_ins(lik) + th.shape[0]) * ratio
    np.testing.assert_allclose(lik.val_mse.numpy(), val, rtol=rel)
    oof = (resid**2 * held[..., None]).sum((0, 1)) / th.shape[0]
    np.testing.assert_allclose(lik.noise_var.numpy(), np.maximum(oof, 1e-3), rtol=rel)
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
    # the skip path starts at 0 and the one AdamW step (max_epochs=1) moves it by at most
    # lr: Adam's first step is lr g / (|g| + eps), below lr in size, and weight decay leaves
    # a 0 weight at 0 (measured lr (1 - 1.4e-8))
    assert skip.shape == (2, 12, 2) and np.abs(skip).max() <= lik.lr
    no_skip = MLPEnvironmentLikelihood(
        hidden=3, depth=1, n_folds=2, max_epochs=1, linear_skip=False, seed=4
    ).fit(theta, env)
    assert no_skip.net.skip is None
    u = (theta.numpy() - no_skip.proj_mean.numpy()) @ no_skip.proj.numpy()
    want = np.mean([_member(_params(no_skip), j, u) for j in range(2)], axis=0)
    # as the trained committee above (3.7e-16 relative)
    atol = tol(torch.float64, size=_fan_ins(no_skip)) * np.abs(want).max()
    np.testing.assert_allclose(no_skip(theta).numpy(), want, rtol=0, atol=atol)


def test_the_linear_likelihood_survives_demonstrations_that_do_not_vary():
    """Identical demonstrations: Z = 0, so only the eps added to the ridge keeps the
    Cholesky factor of Z Z^T + lambda I defined (dual form) and of Z^T Z + lambda I
    (primal form); the regression is then the constant mean."""
    for s, d in ((4, 6), (8, 3)):  # dual (S <= d) and primal (S > d)
        theta = torch.ones(s, d, dtype=torch.float64) * 2.5
        env = torch.tensor(np.random.default_rng(s).normal(size=(s, 2)))
        lik = LinearEnvironmentLikelihood(ridge=1e-2).fit(theta, env)
        assert bool(torch.isfinite(lik.weight).all()) and float(lik.weight.abs().max()) == 0
        atol = tol(torch.float64, size=s) * float(env.abs().max())  # a mean of S values
        torch.testing.assert_close(lik(theta[:1])[0], env.mean(0), rtol=0, atol=atol)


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


# --- the training recipe, against a plain-torch loop --------------------------------------------


def _reference_training(net, u, e, held, *, lr, weight_decay, max_epochs, patience):
    """The documented recipe written out as a plain loop, without Lightning: one full-batch
    AdamW step per epoch on the sum over members of each member's MSE on its own training
    rows (mean over rows and env dims); after each step every member's MSE on its held-out
    fold, a member keeping its weights of the epoch where that MSE was strictly lowest
    (the initial weights are never scored); training stops once the committee's mean
    held-out MSE has not improved for ``patience`` epochs, or after ``max_epochs``.
    Returns (best epoch (K,), best held-out MSE (K,), epochs run); ``net`` ends at the kept
    weights."""
    held = torch.as_tensor(held)
    train, val = (~held).double(), held.double()

    def per_member(w):  # (K,): member j's mean squared error over the rows where w[j] is 1
        r = ((net(u) - e) ** 2).mean(-1)  # (K, S)
        return (r * w).sum(1) / w.sum(1)

    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=weight_decay)
    k = held.shape[0]
    best = torch.full((k,), math.inf, dtype=torch.float64)
    best_epoch = torch.zeros(k, dtype=torch.long)
    kept = {name: v.detach().clone() for name, v in net.state_dict().items()}
    monitor, wait, epochs = math.inf, 0, 0
    for epoch in range(max_epochs):
        opt.zero_grad()
        per_member(train).sum().backward()
        opt.step()
        epochs += 1
        with torch.no_grad():
            loss = per_member(val)
        better = loss < best
        best = torch.where(better, loss, best)
        best_epoch[better] = epoch
        for name, v in net.state_dict().items():
            kept[name][better] = v.detach()[better]
        if float(loss.mean()) < monitor:
            monitor, wait = float(loss.mean()), 0
        else:
            wait += 1
            if wait >= patience:
                break
    net.load_state_dict(kept)
    return best_epoch, best, epochs


# S = 10 in 3 folds: 4, 3 and 3 held out, 6, 7 and 7 trained on (1/3, 1/6 and 1/7 are not
# exact in float32).
# "stops early": the mean held-out MSE stops improving at epoch 2, so patience 2 ends the
# run after 5 of 25 epochs (with patience 3 member 2 would keep epoch 5; without stopping
# members 1 and 2 would keep epochs 24 and 19); no weight decay; member 1's best is its
# first step (scoring the initial weights too would change it).
# "runs to max_epochs": a member still improves at the 8th and last epoch (patience 6, so a
# longer run would go on); weight decay 0.1.
# "never moves": a step of 1e-300 leaves every weight but the zero-initialised skip path as
# it was (that one moves by 1e-300), so every held-out loss ties the first one and each
# member keeps epoch 0.
TRAININGS = {
    "stops early": dict(max_epochs=25, patience=2, lr=3e-2, weight_decay=0.0, seed=0),
    "runs to max_epochs": dict(max_epochs=8, patience=6, lr=3e-2, weight_decay=0.1, seed=0),
    "never moves": dict(max_epochs=10, patience=2, lr=1e-300, weight_decay=0.1, seed=0),
}


@pytest.mark.parametrize("case", list(TRAININGS))
def test_training_is_full_batch_adamw_stopped_early_on_the_held_out_folds(case):
    kw = TRAININGS[case]
    theta, env = _pairs(s=10, seed=0)
    lik = MLPEnvironmentLikelihood(hidden=4, depth=1, n_folds=3, noise_var=0.1, **kw)
    lik.fit(theta, env)
    # the same start: the seeded initialisation (checked on its own above), as a fit of one
    # step of 1e-300 keeps it (a step below every weight's last digit) but for the skip path,
    # which starts at 0 and moves by at most lr: set back to 0; and u from the projection
    # (checked against numpy above)
    start = MLPEnvironmentLikelihood(
        hidden=4, depth=1, n_folds=3, noise_var=0.1, max_epochs=1, lr=1e-300, seed=kw["seed"]
    ).fit(theta, env)
    net = copy.deepcopy(start.net).requires_grad_(True)
    with torch.no_grad():
        net.skip.zero_()
    u = (theta - lik.proj_mean) @ lik.proj
    want_epoch, want_mse, epochs = _reference_training(
        net, u, env, _folds(10, 3, kw["seed"]), **{k: kw[k] for k in TRAININGS[case] if k != "seed"}
    )
    # the cases do what their names say (of the reference; the package is compared below)
    if case == "stops early":
        assert epochs == 5 and want_epoch.tolist() == [1, 0, 4]
    elif case == "runs to max_epochs":
        assert epochs == 8 and int(want_epoch.max()) == 7
    else:
        assert epochs == 3 and want_epoch.tolist() == [0, 0, 0]
    assert torch.equal(lik.best_epoch, want_epoch) and lik.best_epoch.dtype == torch.long
    # Adam's normalised steps take a gradient's rounding (eps x the fan-ins) to each step,
    # relative to the weights, over the epochs run; val_mse as above (measured 0 (weights)
    # and 2.2e-16 (MSE)). Scaling a member's training loss (which only Adam's eps sees)
    # moves the weights by ~1e-5 relative and the held-out rows' weights rounded to float32
    # move val_mse by 1e-8, both above these bounds (<= 2e-12); rounding the training rows'
    # weights to float32 (a loss scale of 1 + 1e-8, 1e-14) is below them.
    t = tol(torch.float64, size=max(epochs, 1) * _fan_ins(lik))
    for got, want in zip(lik.net.parameters(), net.parameters(), strict=True):
        want = want.detach()
        torch.testing.assert_close(got, want, rtol=0, atol=t * float(want.abs().max()))
    torch.testing.assert_close(lik.val_mse, want_mse, rtol=t, atol=0)


def test_fit_prints_nothing_writes_nothing_and_leaves_the_global_rng_alone(
    tmp_path, monkeypatch, capfd
):
    """No progress bar, model summary, logger or checkpoint (Lightning's defaults write
    lightning_logs/ and checkpoints/ into the working directory), and the folds and the
    DataLoader draw from their own generators, not torch's global one."""
    monkeypatch.chdir(tmp_path)
    theta, env = _pairs(s=8, d=5)
    capfd.readouterr()
    state = torch.get_rng_state()
    MLPEnvironmentLikelihood(hidden=3, depth=1, n_folds=2, max_epochs=2, noise_var=0.1).fit(
        theta, env
    )
    assert torch.equal(torch.get_rng_state(), state)
    assert os.listdir(tmp_path) == []
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_the_default_hyperparameters():
    """The defaults a user gets with no arguments (the signature's): a change to any of them
    changes every model trained with them, so it must be deliberate."""
    assert MLPEnvironmentLikelihood().config == {
        "hidden": 16,
        "depth": 2,
        "n_components": None,
        "linear_skip": True,
        "standardize": True,
        "n_folds": 4,
        "weight_decay": 1e-2,
        "lr": 1e-2,
        "max_epochs": 2000,
        "patience": 200,
        "noise_var": None,
        "min_noise_var": 1e-3,
        "seed": 0,
    }


def test_the_smallest_arguments_are_accepted_and_one_less_is_refused_by_name():
    smallest = dict(
        hidden=1,
        depth=1,
        n_components=1,
        n_folds=2,
        weight_decay=0.0,
        lr=1e-300,
        max_epochs=1,
        patience=1,
        noise_var=1e-300,
        min_noise_var=1e-300,
        seed=0,
    )
    lik = MLPEnvironmentLikelihood(**smallest)
    assert {k: lik.config[k] for k in smallest} == smallest
    for name, bad, err in (
        ("hidden", 0, ValueError),
        ("depth", 0, ValueError),
        ("n_components", 0, ValueError),
        ("n_folds", 1, ValueError),
        ("weight_decay", -1e-3, ValueError),
        ("lr", 0.0, ValueError),
        ("max_epochs", 0, ValueError),
        ("patience", 0, ValueError),
        ("noise_var", 0.0, ValueError),
        ("min_noise_var", 0.0, ValueError),
        ("seed", -1, ValueError),
        ("max_epochs", 2.0, TypeError),
        ("lr", "fast", TypeError),
    ):
        with pytest.raises(err, match=name):
            MLPEnvironmentLikelihood(**{**smallest, name: bad})
    # one hidden unit on one principal component trains (q = n_components = 1)
    theta, env = _pairs(s=6, d=4)
    one = MLPEnvironmentLikelihood(**{**smallest, "lr": 1e-2}).fit(theta, env)
    assert one.proj.shape == (4, 1) and [w.shape for w in one.net.weights] == [(2, 1, 1), (2, 1, 2)]


def test_a_fixed_noise_var_is_used_as_given_and_an_unfitted_model_holds_nothing():
    fresh = MLPEnvironmentLikelihood()
    assert fresh.best_epoch is None and fresh.val_mse is None and fresh.net is None
    for name in ("proj_mean", "proj", "noise_var"):  # empty float64 buffers, resized on load
        buf = getattr(fresh, name)
        assert buf.shape == (0,) and buf.dtype == torch.float64
    theta, env = _pairs(s=6, d=4)
    lik = MLPEnvironmentLikelihood(hidden=2, depth=1, n_folds=2, max_epochs=1, noise_var=0.3)
    lik.fit(theta, env)
    assert lik.noise_var.dtype == torch.float64 and lik.noise_var.tolist() == [0.3, 0.3]


def test_the_principal_axes_follow_the_numerical_rank_and_at_most_s_minus_1():
    """q = min(n_components, S - 1, rank), rank counting singular values above 1e-8 of the
    largest, and fit refuses theta that does not vary."""
    fast = dict(hidden=2, depth=1, n_folds=2, max_epochs=1, noise_var=0.1)
    g = np.random.default_rng(3)
    a, b = g.normal(size=(8, 1)), g.normal(size=(1, 6))
    # rank 1 at a scale of 1e6 (standardize=False keeps it): the centring's rounding leaves
    # singular values of ~1e-10 that are not directions of the data
    for scale in (1e6, 1e-3):  # sigma_1 far above and far below 1
        lik = MLPEnvironmentLikelihood(standardize=False, **fast)
        lik.fit(torch.tensor(scale * a @ b), torch.tensor(g.normal(size=(8, 1))))
        assert lik.proj.shape == (6, 1)
    # an offset of 1e10 on a spread of 1e-2: the centring's rounding (1e-6) leaves an S-th
    # direction above 1e-8; q still stops at S - 1 = 5, even with n_components = 8
    theta = 1e10 + 1e-2 * g.normal(size=(6, 8))
    sv = np.linalg.svd((theta - theta.mean(0)) / theta.std(0), compute_uv=False)
    assert sv[5] > 1e-6 * sv[0]
    lik = MLPEnvironmentLikelihood(n_components=8, **fast)
    lik.fit(torch.tensor(theta), torch.tensor(g.normal(size=(6, 1))))
    assert lik.proj.shape == (8, 5)
    # orthogonal columns of spreads 1 and 1e-8: singular values [1, 1e-8] exactly, and one
    # at exactly 1e-8 of the largest is not above it
    edge = torch.tensor(
        [[1.0, 1e-8], [-1.0, 1e-8], [1.0, -1e-8], [-1.0, -1e-8]], dtype=torch.float64
    )
    lik = MLPEnvironmentLikelihood(standardize=False, **fast).fit(edge, torch.arange(4.0))
    assert lik.proj.shape == (2, 1)
    # d = 1: a single singular value
    one = MLPEnvironmentLikelihood(**fast).fit(torch.tensor(g.normal(size=(6, 1))), torch.ones(6))
    assert one.proj.shape == (1, 1)
    with pytest.raises(ValueError, match="theta must vary"):
        MLPEnvironmentLikelihood(**fast).fit(torch.full((6, 3), 2.0), torch.ones(6))


def test_three_demonstrations_are_enough_and_the_raw_axes_are_used_unstandardised():
    """S = 3 with the default 4 folds: 3 folds of one, each member trained on 2. Without
    ``standardize`` the axes are those of the raw, centred theta: P from its SVD, D = I."""
    theta, env = _pairs(s=3, d=4)
    MLPEnvironmentLikelihood(hidden=2, depth=1, max_epochs=1, noise_var=0.1).fit(theta, env)
    theta, env = _pairs(s=7, d=5)
    lik = MLPEnvironmentLikelihood(hidden=2, depth=1, n_folds=2, max_epochs=1, standardize=False)
    lik.fit(theta, env)
    th = theta.numpy()
    _, sv, vh = np.linalg.svd((th - th.mean(0)) / math.sqrt(7), full_matrices=False)
    proj = vh[:6].T / sv[0]
    signs = np.sign((lik.proj.numpy() * proj).sum(0))
    # as the standardised axes above (7.0e-15 relative)
    t = tol(torch.float64, size=sum(th.shape), cond=_axes_cond(sv, 6))
    np.testing.assert_allclose(lik.proj.numpy(), proj * signs, rtol=0, atol=t * abs(proj).max())


def test_one_theta_without_a_batch_dimension(trained):
    lik, theta, _ = trained
    # a vector and a batch of one may take other kernels (gemv, gemm): the layers' dot
    # products in another order
    one, batch = lik(theta[3]), lik(theta[3:4])[0]
    assert one.shape == batch.shape
    atol = tol(torch.float64, size=_fan_ins(lik)) * float(batch.abs().max())
    torch.testing.assert_close(one, batch, rtol=0, atol=atol)
    with pytest.raises(ValueError, match="theta must have shape"):
        lik(torch.tensor(1.0, dtype=torch.float64))


def test_loading_a_committee_of_the_wrong_shape_names_the_tensor(trained):
    lik, _, _ = trained
    sd = dict(lik.state_dict())
    sd["net.biases.0"] = torch.zeros(3, 4, dtype=torch.float64)  # hidden 5, not 4
    with pytest.raises(RuntimeError, match=r"size mismatch for net\.biases\.0"):
        MLPEnvironmentLikelihood(**lik.config).load_state_dict(sd)
    sd = dict(lik.state_dict())
    sd["proj"] = [[1.0]]  # the likelihood's own buffer, not a tensor
    with pytest.raises(RuntimeError, match="proj must be a tensor, got list"):
        MLPEnvironmentLikelihood(**lik.config).load_state_dict(sd)
