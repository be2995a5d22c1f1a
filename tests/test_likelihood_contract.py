"""The duties of an environment likelihood: the package's own pass
eaip_torch.testing.LikelihoodTestCase, the test case finds each broken duty of a user's class,
and the EaIP's fit names a broken duty before any prediction; what a model keeps of a
likelihood follows its cache_key."""

import copy

import numpy as np
import pytest
import torch
from conftest import WrappedLinear
from test_memo_property import _bounds, _errors

import eaip_torch as ep
from eaip_torch.environment import (
    LinearEnvironmentLikelihood,
    MLPEnvironmentLikelihood,
    memo_key,
)
from eaip_torch.testing import LikelihoodTestCase


class TestLinearEnvironmentLikelihood(LikelihoodTestCase):
    def make_likelihood(self):
        return LinearEnvironmentLikelihood()


class TestMLPEnvironmentLikelihood(LikelihoodTestCase):
    def make_likelihood(self):  # a small, short training: the duties, not the fit, are tested
        return MLPEnvironmentLikelihood(hidden=8, depth=1, max_epochs=30, patience=5)


# --- user classes, each with one duty broken ---------------------------------------------------
_Wrapped = WrappedLinear  # a subclass adds what its h reads on top


@ep.register_likelihood
class Offset(_Wrapped):
    """The linear regression plus an offset held in a plain attribute; ``declare`` says
    whether cache_key holds it."""

    def __init__(self, declare: bool = True):
        super().__init__()
        self.declare = declare
        self.offset = 0.0

    @property
    def config(self):
        return {"declare": self.declare}

    def forward(self, theta):
        return self.inner(theta) + self.offset

    def cache_key(self):
        return (super().cache_key(), self.offset if self.declare else None)


@ep.register_likelihood
class Plain(_Wrapped):
    """h reads a plain attribute and the class defines no cache_key."""

    def __init__(self):
        super().__init__()
        self.gain = 1.0

    def forward(self, theta):
        return self.inner(theta) * self.gain


@ep.register_likelihood
class Hidden(_Wrapped):
    """h reads state no key sees in a form the case once skipped: ``how`` says which (a
    private attribute, a numpy array, a dict of numbers)."""

    def __init__(self, how: str = "private"):
        super().__init__()
        self.how = how
        if how == "private":
            self._offset = 0.0
        elif how == "numpy":
            self.offsets = np.zeros(1)
        else:
            self.opts = {"offset": 0.0}

    @property
    def config(self):
        return {"how": self.how}

    def forward(self, theta):
        if self.how == "private":
            off = self._offset
        elif self.how == "numpy":
            off = float(self.offsets[0])
        else:
            off = self.opts["offset"]
        return self.inner(theta) + off

    def cache_key(self):
        return super().cache_key()  # it forgets the offset: duty 'state' broken


def _check(factory, test: str):
    """Run one test of the test case on the likelihoods ``factory`` makes, in a test class
    of its own (made here, so pytest does not collect it)."""
    case = type("Case", (LikelihoodTestCase,), {"make_likelihood": lambda self: factory()})
    getattr(case(), test)()


def test_the_test_case_passes_a_class_that_declares_its_plain_state():
    for test in (
        "test_everything_h_reads_is_registered_or_in_cache_key",
        "test_state_dict_round_trip",
        "test_config_rebuilds_it",
        "test_is_registered",
        "test_plugs_into_an_eaip",
    ):
        _check(Offset, test)


@pytest.mark.parametrize(
    "factory",
    [
        Plain,
        lambda: Offset(declare=False),
        # each passed the whole case before: a private attribute, a numpy array, a dict
        lambda: Hidden("private"),
        lambda: Hidden("numpy"),
        lambda: Hidden("dict"),
    ],
)
def test_the_test_case_finds_a_plain_attribute_that_no_key_sees(factory):
    with pytest.raises(AssertionError, match=r"duty 'state'.*(gain|offset|opts)"):
        _check(factory, "test_everything_h_reads_is_registered_or_in_cache_key")


class _Broken(LinearEnvironmentLikelihood):
    """The linear likelihood with one duty broken (``how``)."""

    def __init__(self, how: str = ""):
        super().__init__()
        self.how = how

    @property
    def config(self):
        return {"how": self.how, "extra": object()} if self.how == "config" else {"how": self.how}

    def fit(self, theta, env):
        super().fit(theta, env)
        if self.how == "noise_var shape":
            self.noise_var = self.noise_var[:1]
        if self.how == "noise_var sign":
            self.noise_var = -self.noise_var
        return None if self.how == "fit" else self

    def forward(self, theta):
        if self.how == "forward" and theta.dim() > 1:  # every row gets the first row's h
            return super().forward(theta[..., :1, :]).expand(*theta.shape[:-1], -1)
        return super().forward(theta)

    def linearize(self, theta0):
        h0, jac = super().linearize(theta0)
        if self.how == "linearize":
            return h0, 2 * jac
        if self.how == "linearize shape":
            return h0, jac[..., :1, :]
        return h0, jac

    def cache_key(self):
        return [self.how] if self.how == "cache_key" else super().cache_key()


@pytest.mark.parametrize(
    ("how", "test", "duty"),
    [
        ("fit", "test_fit_returns_self", "fit"),
        ("noise_var shape", "test_noise_var_is_a_positive_vector_of_k_variances", "noise_var"),
        ("noise_var sign", "test_noise_var_is_a_positive_vector_of_k_variances", "noise_var"),
        ("forward", "test_forward_is_batched", "forward"),
        ("linearize", "test_linearize_gives_h_and_its_jacobian", "linearize"),
        ("linearize shape", "test_linearize_gives_h_and_its_jacobian", "linearize"),
        ("cache_key", "test_everything_h_reads_is_registered_or_in_cache_key", "cache_key"),
        ("config", "test_config_rebuilds_it", "config"),
        ("", "test_is_registered", "registered"),  # _Broken is not registered
    ],
)
def test_the_test_case_names_each_broken_duty(how, test, duty):
    with pytest.raises(AssertionError, match=f"duty '{duty}'"):
        _check(lambda: _Broken(how), test)


# --- the duties checked at the EaIP's fit ------------------------------------------------------
def _demos(s=8, t=30, n=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.linspace(0, 1, t, dtype=torch.float64)[None, :, None]
    a, b = (torch.randn(s, 1, n, generator=g, dtype=torch.float64) for _ in range(2))
    y = 10 * (a * torch.sin(3 * x) + b * x)
    env = torch.cat([a[:, 0, :1], b[:, 0, :1]], 1) + 0.1 * torch.randn(s, 2, generator=g)
    return y, env.to(torch.float64)


class _NoCopy(LinearEnvironmentLikelihood):
    def __deepcopy__(self, memo):
        raise RuntimeError("holds a device handle")


@pytest.mark.parametrize(
    ("lik", "error", "message"),
    [
        (_Broken("noise_var shape"), TypeError, r"duty 'noise_var'.*shape \(2,\)"),
        (_Broken("noise_var sign"), ValueError, r"duty 'noise_var'.*finite and > 0"),
        (_Broken("linearize shape"), ValueError, r"env_likelihood\.linearize.*'linearize'"),
        (_Broken("forward"), None, None),  # row-wise wrong but of the right shape: fits
        (_Broken("cache_key"), TypeError, r"duty 'cache_key'.*hashable"),
        (_NoCopy(), TypeError, r"duty 'deepcopy'.*device handle"),
    ],
)
def test_the_eaip_s_fit_names_a_broken_duty(lik, error, message):
    y, env = _demos()
    model = ep.EnvironmentAdaptiveIP([0], env_likelihood=lik, noise_var=0.01, n_basis=4)
    if error is None:
        model.fit(y, env)
        return
    with pytest.raises(error, match=message):
        model.fit(y, env)
    assert not model.is_fitted  # nothing of the failed fit was kept


# --- what a model keeps of a likelihood --------------------------------------------------------
def test_only_likelihoods_that_a_key_describes_are_kept():
    """The package's own classes and classes that define cache_key are kept under their key;
    a class that defines none (a subclass of the package's included) is formed per call, and
    so is one whose cache_key returns None."""
    y, env = _demos()
    theta = torch.randn(8, 10, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    e = (env - env.mean(0)) / env.std(0)

    class Sub(LinearEnvironmentLikelihood):
        pass

    class Never(Offset):
        def cache_key(self):
            return None

    for lik, kept in (
        (LinearEnvironmentLikelihood(), True),
        (Offset(), True),
        (Plain(), False),
        (Sub(), False),
        (Never(), False),
    ):
        lik.fit(theta, e)
        assert (memo_key(lik) is not None) is kept, type(lik).__name__
        model = ep.EnvironmentAdaptiveIP([0], env_likelihood=lik, noise_var=0.01, n_basis=4)
        model.fit(y, env)
        model.predict(y[0, :12, :1], env[0]).std  # noqa: B018 - what is kept is made here
        held = [k for k in model.prior.strategy.consts if k[0] == "env_prior"]
        assert bool(held) is kept, type(lik).__name__


@pytest.mark.numeric
def test_a_declared_plain_attribute_changed_after_fit_reaches_the_kept_prediction():
    y, env = _demos()
    model = ep.EnvironmentAdaptiveIP([0], env_likelihood=Offset(), noise_var=0.01, n_basis=4)
    model.fit(y, env)
    obs, e = y[0, :12, :1], env[0]
    before = model.predict(obs, e)
    before.std  # noqa: B018 - kept under the current key
    model.env_likelihood.offset = 0.5
    kept = model.predict(obs, e)
    per_call = copy.deepcopy(model)
    per_call.keep_tables = False
    fresh = per_call.predict(obs, e)
    assert float((fresh.mean - before.mean).abs().max()) > 1e-3  # the offset does move it
    assert torch.equal(kept.t_star, fresh.t_star)
    # the kept and per-call maths: the mean and both bands within the first-order rounding
    # bound of two routes of one solve (test_memo_property's, eps size kappa)
    assert _errors(kept, fresh, *_bounds(model, obs, e, fresh)) <= 1
