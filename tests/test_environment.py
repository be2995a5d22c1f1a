"""Environment likelihoods p(e | theta) (eq 16), conditioning on them (eqs 17-19, iterated for
a nonlinear h), the learned MLP likelihood, user plug-ins by config, and the nonlinear toy."""

import importlib
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import WrappedLinear, module_scope, tol

import eaip_torch as ep
from eaip_torch.data.toy_nonlinear import (
    INSIDE_OBJECTS,
    clearance,
    toy_nonlinear_experiment_data,
)
from eaip_torch.environment import (
    EnvironmentLikelihood,
    LinearEnvironmentLikelihood,
    MLPEnvironmentLikelihood,
)
from eaip_torch.evidence import information

ROOT = Path(__file__).resolve().parents[1]
FAST_MLP = {"max_epochs": 300, "patience": 50}


class LinearViaJacrev(WrappedLinear):
    """A linear h whose Jacobian comes from the interface's default (torch.func) linearize."""

    def forward(self, theta):
        return self.inner(theta)


class TanhOfLinear(WrappedLinear):
    """A smooth nonlinear h: the linear regression passed through a scaled tanh."""

    def __init__(self, gain: float = 0.5):
        super().__init__()
        self.gain = gain

    @property
    def config(self):
        return {"gain": self.gain}

    def forward(self, theta):
        return torch.tanh(self.gain * self.inner(theta)) / self.gain


def _rel(p):
    """A prediction formed two ways, relative to its size: sums over at most T N rows solved
    with C = I + Lambda (p's factor), eps T N cond(C) with the margin."""
    n = p.mean.shape[-2] * p.mean.shape[-1]
    return tol(torch.float64, size=n, cond=float(p.precision_condition.max()))


def _fit(data, **kw):
    m = ep.EnvironmentAdaptiveIP(observed_dofs=kw.pop("observed_dofs", [0]), **kw)
    return m.fit(data.train, data.train_env, lengths=data.train_lengths)


def _frames_only(m, data):
    """The IP with the EaIP's fitted prior and noise: its prediction is the posterior of the
    frames' evidence alone, the EaIP's without the e* term."""
    ip = ep.InteractionPrimitive(
        observed_dofs=list(m.observed_dofs),
        noise_var=float(m.noise_var),
        cov_reg=m.cov_reg,
        frame_correlation=float(m.frame_correlation),
    ).fit(data.train, lengths=data.train_lengths)
    # the same latent space z (theta = mu + F z), or the step below would mix two of them
    assert torch.equal(ip.theta_mean, m.theta_mean) and torch.equal(ip.theta_factor, m.theta_factor)
    return ip


def _gauss_newton_step(m, ip, pred, obs, env) -> torch.Tensor:
    """One more Gauss-Newton step in z on the negative log posterior |z|^2/2 + frames' term
    + |e* - h(mu + F z)|^2_{sigma_e^2}/2 from the predicted latent mean z: the frames' posterior
    (``ip``'s prediction at the same t*) conditioned on the e* term linearised at z, with h and
    its Jacobian evaluated directly. The step is C'^-1 times the gradient there (C' the posterior
    precision, I plus the terms' information: C' >= I, so the step is no longer than the
    gradient): 0 exactly at the MAP."""
    z = pred.latent_mean  # (1, r)
    lik = m.env_likelihood
    ez = ((env - m.env_loc) / m.env_scale).reshape(1, -1)

    def h(zz):
        return lik(m.theta_mean + zz @ m.theta_factor.T)

    jac = torch.func.jacrev(h)(z[0].unsqueeze(0))[0, :, 0]  # (k, r)
    resid = ez - h(z) + z @ jac.T  # the linearised term's data: h(z') ~ h(z) + J (z' - z)
    info = information(jac.unsqueeze(0), resid, lik.noise_var)
    frames = ip.predict(obs, t_star=pred.t_star)
    return frames.condition_on(info).latent_mean - z


# --- conditioning on a linear h: every route gives the exact posterior --------------------
def test_linear_likelihood_iterated_equals_single_equals_exact(small_toy):
    obs, _ = small_toy.observe(25)
    obs = obs[:, :, :1]
    env = small_toy.test_env
    one = _fit(small_toy).predict(obs, env=env)
    five = _fit(small_toy, env_iterations=5).predict(obs, env=env)
    # a linear h relinearised gives the same rows: eps T N cond(C) of the values
    rel = _rel(one)
    torch.testing.assert_close(five.mean, one.mean, rtol=0, atol=rel * float(one.mean.abs().max()))
    torch.testing.assert_close(five.std, one.std, rtol=0, atol=rel * float(one.std.max()))
    assert torch.equal(five.t_star, one.t_star)
    # exact: the predicted z is the stationary point of the (quadratic) log posterior
    m = _fit(small_toy, env_iterations=5)
    ip = _frames_only(m, small_toy)
    for j in range(2):
        p = m.predict(obs[j], env=env[j])
        step = _gauss_newton_step(m, ip, p, obs[j], env[j])
        # the same posterior solved two ways: eps T N cond(C) of (1 + |z|)
        assert float(step.abs().max()) < _rel(p) * (1 + float(p.latent_mean.abs().max()))


def test_default_jacrev_linearize_gives_the_same_prediction_for_a_linear_h(small_toy):
    obs, _ = small_toy.observe(25)
    obs, env = obs[:, :, :1], small_toy.test_env
    # the same noise levels for both (a likelihood of one's own keeps its sigma_e^2: here
    # the linear one's leave-one-out estimate)
    ref = _fit(small_toy, noise_var=0.01, env_noise_var="loo").predict(obs, env=env)
    for it in (1, 5):
        lik = LinearViaJacrev()
        pred = _fit(small_toy, env_likelihood=lik, env_iterations=it, noise_var=0.01).predict(
            obs, env=env
        )
        # jacrev's Jacobian of a linear h is its weight (measured <= 1e-13 relative)
        atol = _rel(ref) * float(ref.mean.abs().max())
        torch.testing.assert_close(pred.mean, ref.mean, rtol=0, atol=atol)


def test_iterated_linearisation_reaches_the_map_of_a_nonlinear_h(small_toy):
    obs, _ = small_toy.observe(25)
    obs, env = obs[0, :, :1], small_toy.test_env[0] + 20.0  # a little off the demos
    steps = {}
    for it in (1, 8):
        m = _fit(small_toy, env_likelihood=TanhOfLinear(gain=0.8), env_iterations=it)
        ip = _frames_only(m, small_toy)
        step = _gauss_newton_step(m, ip, m.predict(obs, env=env), obs, env)
        steps[it] = float(step.abs().max())
    assert steps[1] > 1e-4  # one linearisation at the prior mean is not the MAP ...
    assert steps[8] < 1e-5 * steps[1]  # ... Gauss-Newton converges to it


def test_default_linearize_matches_the_analytic_jacobian():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(3, 5, dtype=torch.float64, generator=g)
    c = torch.randn(3, dtype=torch.float64, generator=g)

    class Analytic(EnvironmentLikelihood):
        def forward(self, theta):  # h = tanh(A theta) + c |theta|^2
            return torch.tanh(theta @ a.T) + c * (theta**2).sum(-1, keepdim=True)

    theta0 = torch.randn(4, 2, 5, dtype=torch.float64, generator=g)
    h0, jac = Analytic().linearize(theta0)
    sech2 = 1 - torch.tanh(theta0 @ a.T) ** 2  # (4, 2, 3)
    expected = sech2.unsqueeze(-1) * a + 2 * c[:, None] * theta0.unsqueeze(-2)
    assert h0.shape == (4, 2, 3) and jac.shape == (4, 2, 3, 5)
    torch.testing.assert_close(h0, Analytic()(theta0))
    torch.testing.assert_close(jac, expected)
    h1, j1 = Analytic().linearize(theta0[0, 0])  # an unbatched point
    assert h1.shape == (3,) and j1.shape == (3, 5)
    torch.testing.assert_close(j1, expected[0, 0])


# --- the MLP likelihood -------------------------------------------------------------------
@pytest.fixture(scope=module_scope)
def nl_data():
    return toy_nonlinear_experiment_data(
        n_train_per_object=2, n_test_per_object=1, length=150, n_novel_per_object=1
    )


@pytest.fixture(scope=module_scope)
def nl_pairs(nl_data):
    m = ep.EnvironmentAdaptiveIP(nl_data.observed_dofs)
    m.fit(nl_data.train.demos, nl_data.train.env, lengths=nl_data.train.lengths)
    return m.demo_theta, (m.demo_env - m.env_loc) / m.env_scale


def test_mlp_fits_the_training_pairs_better_than_a_constant_and_is_deterministic(nl_pairs):
    theta, env = nl_pairs
    state = torch.get_rng_state()
    lik = MLPEnvironmentLikelihood(seed=3, **FAST_MLP).fit(theta, env)
    assert torch.equal(torch.get_rng_state(), state)  # the global RNG is left alone
    mse = ((lik(theta) - env) ** 2).mean(0)
    const = ((env - env.mean(0)) ** 2).mean(0)  # = 1 per dim: e is standardised
    assert bool((mse < 0.25 * const).all()), mse
    assert lik.noise_var.shape == (2,) and bool((lik.noise_var >= 1e-3).all())
    assert lik.best_epoch.shape == (4,)  # a committee of 4 folds
    again = MLPEnvironmentLikelihood(seed=3, **FAST_MLP).fit(theta, env)
    assert torch.equal(again(theta), lik(theta))
    h0, jac = lik.linearize(theta[:3])
    assert h0.shape == (3, 2) and jac.shape == (3, 2, theta.shape[1])
    assert not jac.requires_grad and not lik(theta).requires_grad


def test_eaip_with_mlp_likelihood_saves_and_loads(nl_data, tmp_path):
    lik = MLPEnvironmentLikelihood(hidden=8, seed=1, **FAST_MLP)
    m = ep.EnvironmentAdaptiveIP(nl_data.observed_dofs, env_likelihood=lik, env_iterations=3)
    m.fit(nl_data.train.demos, nl_data.train.env, lengths=nl_data.train.lengths)
    obs, _ = nl_data.test.observe(30, nl_data.observed_dofs)
    pred = m.predict(obs, env=nl_data.test.env)
    m.save(tmp_path / "m.pt")
    back = ep.EnvironmentAdaptiveIP.load(tmp_path / "m.pt")
    assert isinstance(back.env_likelihood, MLPEnvironmentLikelihood)
    assert back.env_iterations == 3
    assert back.config == m.config
    json.dumps(back.config)  # JSON-able, so Hydra and the checkpoint can carry it
    again = back.predict(obs, env=nl_data.test.env)
    assert torch.equal(again.mean, pred.mean) and torch.equal(again.std, pred.std)


# --- a user's own likelihood, selected by config ---------------------------------------------
PLUGIN = '''
import torch
from eaip_torch.environment import (
    EnvironmentLikelihood,
    LinearEnvironmentLikelihood,
    register_likelihood,
)


@register_likelihood  # so that a saved model may name it
class MyLikelihood(EnvironmentLikelihood):
    """e = a tanh(theta w + b) / a: a bounded h, linearised by the default torch.func."""

    def __init__(self, gain: float = 0.5):
        super().__init__()
        self.gain = gain
        self.inner = LinearEnvironmentLikelihood()

    @property
    def config(self):
        return {"gain": self.gain}

    @property
    def noise_var(self):
        return self.inner.noise_var

    def fit(self, theta, env):
        self.inner.fit(theta, env)
        return self

    def forward(self, theta):
        return torch.tanh(self.gain * self.inner(theta)) / self.gain
'''


def test_user_likelihood_plugs_in_by_hydra_config(tmp_path, monkeypatch):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "mymod.py").write_text(textwrap.dedent(PLUGIN))
    run = tmp_path / "run"
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(pkg), str(ROOT), env.get("PYTHONPATH", "")])
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "eaip_torch.cli.train",
            "model=eaip",
            "+model.env_likelihood._target_=mymod.MyLikelihood",
            "++model.env_iterations=3",
            f"hydra.run.dir={run}",
            "data.n_train_per_object=4",
            "data.n_test_per_object=2",
            "data.n_novel_per_object=1",
            "data.length=120",
            "eval.observed_lengths=[20,60]",
            "eval.main_length=60",
            "eval.figures=false",
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "DTW@60" in proc.stdout
    rows = json.loads((run / "metrics.json").read_text())["rows"]
    assert {r["observed"] for r in rows} == {20, 60} and all(r["dtw_mean"] > 0 for r in rows)
    monkeypatch.syspath_prepend(str(pkg))
    monkeypatch.delitem(sys.modules, "mymod", raising=False)
    with pytest.raises(ValueError, match="not registered"):  # the file's name is not imported
        ep.EnvironmentAdaptiveIP.load(run / "model.pt")
    assert "mymod" not in sys.modules
    importlib.import_module("mymod")  # the user's own import registers the class
    model = ep.EnvironmentAdaptiveIP.load(run / "model.pt")
    assert type(model.env_likelihood).__module__ == "mymod"
    assert type(model.env_likelihood).__name__ == "MyLikelihood"
    assert model.config["env_likelihood"] == {"_target_": "mymod.MyLikelihood", "gain": 0.5}
    assert model.env_iterations == 3
    pred = model.predict(torch.zeros(10, 2) + torch.tensor([50.0, 5.0]), env=[215.0])
    assert pred.mean.shape == (120, 2) and bool(torch.isfinite(pred.mean).all())


# --- bad inputs -----------------------------------------------------------------------------
@pytest.mark.parametrize("cls", [LinearEnvironmentLikelihood, MLPEnvironmentLikelihood])
def test_fit_rejects_bad_shapes_by_name(cls):
    theta = torch.randn(6, 4, dtype=torch.float64)
    with pytest.raises(ValueError, match="theta"):
        cls().fit(theta[0], torch.zeros(6, 1))
    with pytest.raises(ValueError, match="env"):
        cls().fit(theta, torch.zeros(5, 1))
    with pytest.raises(ValueError, match="env"):
        cls().fit(theta, torch.zeros(6, 1, 1))
    with pytest.raises(ValueError, match="env"):
        cls().fit(theta, torch.full((6, 1), float("nan")))


def test_mlp_rejects_bad_arguments_and_inputs_by_name(nl_pairs):
    for kw, name in (
        ({"hidden": 0}, "hidden"),
        ({"n_folds": 1}, "n_folds"),
        ({"lr": -1.0}, "lr"),
        ({"n_components": 0}, "n_components"),
        ({"noise_var": 0.0}, "noise_var"),
    ):
        with pytest.raises(ValueError, match=name):
            MLPEnvironmentLikelihood(**kw)
    with pytest.raises(RuntimeError, match="not fitted"):
        MLPEnvironmentLikelihood()(torch.zeros(3))
    with pytest.raises(ValueError, match="at least 3"):
        MLPEnvironmentLikelihood().fit(torch.randn(2, 4), torch.zeros(2, 1))
    theta, env = nl_pairs
    lik = MLPEnvironmentLikelihood(max_epochs=5).fit(theta, env)
    with pytest.raises(ValueError, match=r"theta must have shape \(\.\.\., 42\)"):
        lik(torch.zeros(3, 41, dtype=torch.float64))


def test_eaip_rejects_bad_iterations_and_likelihood_outputs_by_name(small_toy):
    with pytest.raises(ValueError, match="env_iterations"):
        ep.EnvironmentAdaptiveIP([0], env_iterations=0)
    with pytest.raises(TypeError, match="env_iterations"):
        ep.EnvironmentAdaptiveIP([0], env_iterations=2.5)

    class WrongK(LinearViaJacrev):
        def forward(self, theta):
            return torch.cat([self.inner(theta)] * 2, -1)  # 2 outputs for a 1-D e

    # fit checks the likelihood's shapes (its duty 'linearize'), noise_var "auto" or not
    for kw in ({}, {"noise_var": 0.01}):
        with pytest.raises(ValueError, match=r"env_likelihood\.linearize.*'linearize'"):
            _fit(small_toy, env_likelihood=WrongK(), **kw)
    # and a prediction does, for one assigned to a fitted model
    m = _fit(small_toy, noise_var=0.01)
    wrong = WrongK()
    wrong.fit(m.demo_theta, (m.demo_env - m.env_loc) / m.env_scale)
    m.env_likelihood = wrong
    obs, _ = small_toy.observe(25)
    with pytest.raises(ValueError, match=r"env_likelihood\.linearize"):
        m.predict(obs[0, :, :1], env=small_toy.test_env[0])
    with pytest.raises(ValueError, match="env"):
        _fit(small_toy).predict(obs[0, :, :1], env=torch.zeros(2))


# --- the nonlinear toy ----------------------------------------------------------------------
def test_nonlinear_toy_is_deterministic_shaped_and_collision_free():
    kw = {"n_train_per_object": 2, "n_test_per_object": 1, "length": 100}
    a = toy_nonlinear_experiment_data(observe="partial", novel=INSIDE_OBJECTS, **kw)
    b = toy_nonlinear_experiment_data(observe="partial", novel=INSIDE_OBJECTS, **kw)
    assert torch.equal(a.train.demos, b.train.demos) and torch.equal(a.novel.env, b.novel.env)
    assert a.train.demos.shape == (18, 100, 2) and a.train.env.shape == (18, 2)
    assert a.test.demos.shape == (9, 100, 2) and a.novel.demos.shape == (12, 100, 2)
    assert a.observed_dofs == [0] and a.peak_dof == 1 and a.name == "toy_nonlinear"
    assert len(a.train.raw) == 18 and a.train.raw[0].shape[0] == int(a.train.lengths[0])
    for split in (a.train, a.novel):
        for y, (h, w) in zip(split.demos, split.env.tolist()):
            over = (y[:, 0] > 450 - w / 2) & (y[:, 0] < 450 + w / 2)
            assert bool(over.any()) and bool((y[over, 1] > h).all())
    noisy = toy_nonlinear_experiment_data(noise_std=2.0, **kw)
    assert "clean_test" in noisy.extras
    assert torch.allclose(noisy.extras["clean_test"], a.test.demos)  # the same motions


def test_nonlinear_toy_peak_is_not_affine_in_the_environment():
    h, w = np.meshgrid([125.0, 215.0, 305.0], [100.0, 200.0, 300.0])
    peak = (h + clearance(h, w)).ravel()
    basis = np.stack([np.ones(9), h.ravel(), w.ravel()], 1)
    resid = peak - basis @ np.linalg.lstsq(basis, peak, rcond=None)[0]
    assert np.abs(resid).mean() > 10 and np.abs(resid).max() > 25  # px


def test_nonlinear_toy_rejects_bad_arguments():
    with pytest.raises(ValueError, match="observe"):
        toy_nonlinear_experiment_data(observe="sideways")
    with pytest.raises(ValueError, match="n_train_per_object"):
        toy_nonlinear_experiment_data(n_train_per_object=0)
    with pytest.raises(ValueError, match="novel"):
        toy_nonlinear_experiment_data(novel={"X": (100.0,)})


def test_importing_the_mlp_likelihood_loads_no_lightning():
    code = (
        "import sys, eaip_torch; from eaip_torch.environment import MLPEnvironmentLikelihood;"
        "MLPEnvironmentLikelihood(); assert 'lightning' not in sys.modules, 'lightning'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT, timeout=120)


def test_a_likelihood_that_is_not_one_is_refused_when_set(small_toy):
    """model.env_likelihood = None (or any non-likelihood) on a fitted EaIP raises a TypeError
    naming it, and the model predicts on as before (None used to be taken, then predict
    failed with a RuntimeError about an unfitted likelihood)."""
    m = ep.EnvironmentAdaptiveIP([0, 1], noise_var=1e-2, env_noise_var=0.05)
    m.fit(small_toy.train, small_toy.train_env, lengths=small_toy.train_lengths)
    obs, _ = small_toy.observe(25)
    before = m.predict(obs[0], env=small_toy.test_env[0]).mean
    for bad in (None, torch.nn.Linear(2, 1)):
        with pytest.raises(TypeError, match="env_likelihood must be an"):
            m.env_likelihood = bad
    assert torch.equal(m.predict(obs[0], env=small_toy.test_env[0]).mean, before)


def test_an_edit_through_data_is_seen_after_clear_cache(small_toy):
    """The kept tables key on each tensor's version: an edit through ``.data`` (or a numpy
    view) bypasses it, as documented, and ``clear_cache()`` makes the next prediction the one
    formed per call from the edited weight."""
    import copy

    d = small_toy
    m = ep.EnvironmentAdaptiveIP([0], noise_var=0.01, env_noise_var=0.05)
    m.fit(d.train, d.train_env, lengths=d.train_lengths)
    obs, _ = d.observe(25)
    obs, env = obs[:2, :, :1], d.test_env[:2]
    m.predict(obs, env=env)  # the tables are kept
    m.env_likelihood.weight.data.mul_(3.0)
    per_call = copy.deepcopy(m)
    per_call.keep_tables = False
    ref = per_call.predict(obs, env=env)
    want = ref.mean
    m.clear_cache()
    got = m.predict(obs, env=env).mean
    # the same posterior through kept or formed tables: eps (T N + r) cond(C) of its size
    size = m.length * m.n_dofs + m.prior.rank
    cond = float(ref.precision_condition.max())
    atol = tol(torch.float64, size=size, cond=cond) * float(want.abs().max())
    torch.testing.assert_close(got, want, rtol=0, atol=atol)


def test_a_fixed_env_noise_var_is_taken_as_given_not_raised_to_the_floor(small_toy):
    """min_noise_var floors the leave-one-out estimate; a fixed sigma_e^2 below it (1e-6, or
    one a learner chose) was silently raised to 1e-4. "a float: fixed" is the user's value."""
    d = small_toy
    m = ep.EnvironmentAdaptiveIP([0], noise_var=0.01, env_noise_var=1e-6)
    m.fit(d.train, d.train_env, lengths=d.train_lengths)
    assert m.env_likelihood.noise_var.tolist() == [1e-6]
    assert m.summary()["env_noise_var"] == pytest.approx(1e-6, rel=1e-12)
