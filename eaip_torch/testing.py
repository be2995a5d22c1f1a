"""Checks for extension authors: a test case that a user's environment likelihood subclasses.

A likelihood p(e | theta) of your own
([`EnvironmentLikelihood`][eaip_torch.environment.EnvironmentLikelihood]) has the duties listed in
that class's docstring. [`LikelihoodTestCase`][eaip_torch.testing.LikelihoodTestCase] checks each
one that can be checked; subclass it in your test suite and say how to build your likelihood::

    from eaip_torch.testing import LikelihoodTestCase

    class TestQuadraticPeak(LikelihoodTestCase):
        def make_likelihood(self):
            return QuadraticPeak(direction=[1.0] + [0.0] * 9)

pytest collects the subclass (its name starts with ``Test``) and runs one test per duty; a
failure says which duty is broken and how to mend it. The test case is a plain class (no
unittest, nothing imported from pytest), with no ``__init__``.

The data: ``make_data()`` gives the S pairs (theta (S, d), e (S, k)) that ``fit`` is called
with, standardised as the EaIP hands them over (e with zero mean and unit variance per
dimension); by default S = ``n_demos`` smooth random parameter vectors of d =
``n_dofs * (n_basis + 1)`` values and k = ``env_dim`` environment parameters that depend on
them nonlinearly. Override ``make_data`` (or the class attributes) where your likelihood
needs other data; `test_plugs_into_an_eaip` fits an EaIP of ``n_dofs`` DoFs and
``n_basis`` basis functions with it, whose theta has that d.
"""

from __future__ import annotations

import copy
import io
import json
import math

import numpy as np
import torch
from torch import nn

from .environment import (
    EnvironmentLikelihood,
    likelihood_name,
    memo_key,
    registered_likelihoods,
    resolve_likelihood,
)

EPS = torch.finfo(torch.float64).eps


def _fail(duty: str, text: str):
    raise AssertionError(f"duty {duty!r}: {text}")


def _perturbed(value):
    """Another value of the same kind as ``value`` (a number, a floating tensor or numpy
    array, a tuple or list of numbers, a dict of such values), or None where it is not such
    a value."""
    if isinstance(value, bool):
        return not value
    if isinstance(value, int | float) and math.isfinite(value):
        return value * 1.5 + 0.25 if isinstance(value, float) else value + 1
    if torch.is_tensor(value) and value.is_floating_point() and value.numel():
        return value.detach() * 1.5 + 0.25
    if isinstance(value, np.ndarray) and np.issubdtype(value.dtype, np.floating) and value.size:
        return value * 1.5 + 0.25
    if isinstance(value, list | tuple) and value and all(_perturbed(v) is not None for v in value):
        if all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
            return type(value)(_perturbed(v) for v in value)
    if isinstance(value, dict) and value:
        new = {k: _perturbed(v) for k, v in value.items()}
        if all(v is not None for v in new.values()):
            return new
    return None


# what every nn.Module holds of its own (its registries and hooks): not state of a likelihood's
_MODULE_INTERNALS = frozenset(vars(nn.Module())) | {"training"}


# the fitted likelihood of each test class, made by its first test that needs one
_FITTED: dict[type, tuple] = {}


def _rounding(model, n_obs: int, pred) -> float:
    """A bound on how far two routes of the same prediction (kept tables and per-call maths)
    may differ by rounding, for an EaIP observing DoF 0 on ``n_obs`` frames: both solve
    C z = eta with C = I + Lambda from sums of m = T' + k + r terms, so z moves by
    eps m kappa(C) (|z| + |data|) and the mean by that times its rows' size, with
    kappa(C) <= 1 + T' max_t |H_t F|^2 / sigma^2 + sum |J F|^2 / sigma_e^2. Times 100."""
    p = model.prior
    lik = model.env_likelihood
    kappa = 1 + n_obs * float(p.position_factor[[0]].square().sum((0, 2)).max()) / p.noise_var
    with torch.no_grad():
        _, jac = lik.linearize(p.theta_mean)
    kappa += float(((jac @ p.theta_factor).square().sum(-1) / lik.noise_var).sum())
    m = n_obs + lik.noise_var.numel() + p.rank
    data = m**0.5 * (1 + float(p.reference.abs().max())) / p.noise_var**0.5
    rows = float(p.mean_map[: p.rank].norm(dim=0).max())
    return 100 * EPS * m * kappa * (float(pred.latent_mean.norm()) + data) * rows


class LikelihoodTestCase:
    """The duties of an environment likelihood, one test each (see the module docstring).

    Subclass it and define
    [`make_likelihood`][eaip_torch.testing.LikelihoodTestCase.make_likelihood]; optionally override
    [`make_data`][eaip_torch.testing.LikelihoodTestCase.make_data], the sizes (``n_demos``,
    ``n_dofs``, ``n_basis``, ``env_dim``, ``seed``) or ``jacobian_tolerance`` (relative, for a
    custom ``linearize`` against central differences of ``forward``)."""

    n_demos = 12
    n_dofs = 2
    n_basis = 4
    env_dim = 2
    seed = 0
    jacobian_tolerance = 1e-6

    # --- what a subclass provides ------------------------------------------------------
    def make_likelihood(self) -> EnvironmentLikelihood:
        """A new, unfitted instance of the likelihood under test."""
        raise NotImplementedError(
            f"{type(self).__name__} must define make_likelihood() returning a new, unfitted "
            "instance of the likelihood under test"
        )

    def make_data(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(theta (S, d), env (S, k)) in standardised units, float64."""
        g = torch.Generator().manual_seed(self.seed)
        s, d, k = self.n_demos, self.n_dofs * (self.n_basis + 1), self.env_dim
        theta = torch.randn(s, d, generator=g, dtype=torch.float64)
        mix = torch.randn(d, k, generator=g, dtype=torch.float64) / math.sqrt(d)
        u = theta @ mix
        env = u + 0.3 * torch.tanh(2 * u) + 0.05 * torch.randn(s, k, generator=g, dtype=u.dtype)
        return theta, (env - env.mean(0)) / env.std(0, unbiased=False)

    # --- helpers -----------------------------------------------------------------------
    def _fitted(self):
        """(a fitted likelihood, theta, env): fitted once per test class, a deep copy of it
        for each test (a fresh fit where deep copies fail, which test_deepcopy reports)."""
        hit = _FITTED.get(type(self))
        if hit is None:
            theta, env = self.make_data()
            lik = self.make_likelihood()
            lik.fit(theta, env)
            hit = _FITTED[type(self)] = (lik, theta, env)
        lik, theta, env = hit
        try:
            return copy.deepcopy(lik), theta, env
        except Exception:  # reported by test_deepcopy_shares_no_state
            fresh = self.make_likelihood()
            fresh.fit(theta, env)
            return fresh, theta, env

    # --- the duties --------------------------------------------------------------------
    def test_is_an_environment_likelihood(self):
        lik = self.make_likelihood()
        if not isinstance(lik, EnvironmentLikelihood):
            _fail(
                "module",
                f"make_likelihood() gave a {type(lik).__name__}, not an "
                "eaip_torch.EnvironmentLikelihood subclass",
            )

    def test_fit_returns_self(self):
        theta, env = self.make_data()
        lik = self.make_likelihood()
        out = lik.fit(theta, env)
        if out is not lik:
            _fail("fit", f"fit(theta, env) must return self, got {type(out).__name__}")

    def test_noise_var_is_a_positive_vector_of_k_variances(self):
        lik, _, env = self._fitted()
        k = env.shape[1]
        nv = getattr(lik, "noise_var", None)
        if not (torch.is_tensor(nv) and nv.is_floating_point() and tuple(nv.shape) == (k,)):
            got = f"shape {tuple(nv.shape)}" if torch.is_tensor(nv) else type(nv).__name__
            _fail("noise_var", f"after fit, noise_var must be a float tensor ({k},), got {got}")
        if not bool((torch.isfinite(nv) & (nv > 0)).all()):
            _fail("noise_var", f"noise_var must be finite and > 0, got {nv.tolist()}")

    def test_forward_is_batched(self):
        """h (..., k) of theta (..., d), each item as alone: (S, d), (2, 3, d) and (1, d)."""
        lik, theta, env = self._fitted()
        s, k = env.shape
        with torch.no_grad():
            h = lik(theta)
            if tuple(h.shape) != (s, k) or not bool(torch.isfinite(h).all()):
                _fail("forward", f"forward(theta {tuple(theta.shape)}) gave {tuple(h.shape)}")
            six = theta[:6].reshape(2, 3, -1) if s >= 6 else theta[:1].expand(2, 3, -1)
            h6 = lik(six)
            one = torch.stack([lik(six[i, j : j + 1])[0] for i in range(2) for j in range(3)])
        if tuple(h6.shape) != (2, 3, k):
            _fail("forward", f"forward(theta (2, 3, d)) must give (2, 3, {k}), got {h6.shape}")
        # the same function of the same rows: a batched product may sum in another order,
        # by d eps of each term; 1e3 d eps leaves a margin of 1e3
        tol = 1e3 * theta.shape[1] * EPS * (1 + float(one.abs().max()))
        if float((h6.reshape(6, k) - one).abs().max()) > tol:
            _fail("forward", "a batch of thetas is not mapped row by row (items interact)")

    def test_linearize_gives_h_and_its_jacobian(self):
        """h0 (B, k) = forward(theta0) and J (B, k, d) = dh/dtheta (against central
        differences of forward), and (d,) gives (k,) and (k, d)."""
        lik, theta, env = self._fitted()
        d, k = theta.shape[1], env.shape[1]
        at = theta[:2]
        with torch.no_grad():
            h0, jac = lik.linearize(at)
            h1, j1 = lik.linearize(at[0])
            if (tuple(h0.shape), tuple(jac.shape)) != ((2, k), (2, k, d)):
                _fail("linearize", f"theta0 (2, {d}) gave {tuple(h0.shape)}, {tuple(jac.shape)}")
            if (tuple(h1.shape), tuple(j1.shape)) != ((k,), (k, d)):
                _fail("linearize", f"theta0 ({d},) gave {tuple(h1.shape)}, {tuple(j1.shape)}")
            h = lik(at)
            # the same function: 1e3 d eps of its size, as in test_forward_is_batched
            if float((h0 - h).abs().max()) > 1e3 * d * EPS * (1 + float(h.abs().max())):
                _fail("linearize", "h0 of linearize(theta0) is not forward(theta0)")
            # central differences, step eps^(1/3) |theta0|: truncation ~ step^2 |h'''| and
            # rounding ~ eps |h| / step, both ~ 5e-11 of the sizes for a smooth h
            step = EPS ** (1 / 3) * (1 + float(at[0].abs().max()))
            eye = torch.eye(d, dtype=at.dtype) * step
            fd = (lik(at[0] + eye) - lik(at[0] - eye)).T / (2 * step)  # (k, d)
        scale = 1 + float(fd.abs().max()) + float(h.abs().max())
        if float((j1 - fd).abs().max()) > self.jacobian_tolerance * scale:
            _fail(
                "linearize",
                "J of linearize(theta0) is not the Jacobian of forward (central differences "
                f"differ by {float((j1 - fd).abs().max()):.3g}); raise jacobian_tolerance only "
                "for an h whose third derivatives are large",
            )
        # the same Jacobian by a batched route: 1e3 d eps of its size, as for h0
        if float((jac[0] - j1).abs().max()) > 1e3 * d * EPS * scale:
            _fail("linearize", "a batch of theta0 does not give each item's Jacobian")

    def test_works_in_standardised_units(self):
        """Fitted to standardised e (unit variance), h explains e at least as well as twice
        the constant mean would (mean squared residual <= 2), and noise_var is of that
        order (<= 4): an h or noise_var in original units is far off both."""
        lik, theta, env = self._fitted()
        with torch.no_grad():
            mse = (lik(theta) - env).square().mean(0)
        if not bool((mse <= 2).all()):
            _fail(
                "standardised units",
                f"h's mean squared residual on the data it was fitted to is {mse.tolist()}, "
                "for e of unit variance: h is not in standardised units",
            )
        if not bool((lik.noise_var <= 4).all()):
            _fail(
                "standardised units",
                f"noise_var {lik.noise_var.tolist()} for e of unit variance: not standardised",
            )

    def test_deepcopy_shares_no_state(self):
        """A deep copy (fitted or not) predicts the same, and fitting a copy to other data
        leaves the original as it was."""
        try:
            copy.deepcopy(self.make_likelihood())
            lik, theta, env = self._fitted()
            twin = copy.deepcopy(lik)
        except Exception as err:  # whatever a user's class raises, named as the duty
            _fail("deepcopy", f"copy.deepcopy failed: {err!r}")
        with torch.no_grad():
            before = lik(theta).clone()
            if not torch.equal(twin(theta), before):
                _fail("deepcopy", "a deep copy predicts differently from the original")
            twin.fit(theta, env.flip(0))
            if not torch.equal(lik(theta), before):
                _fail("deepcopy", "fitting a deep copy changed the original: shared state")

    def test_everything_h_reads_is_registered_or_in_cache_key(self):
        """Each plain attribute (number, tensor, list of numbers) and each parameter or
        buffer, changed in turn: where h or noise_var then changes, cache_key() changes
        too. Else a model that keeps tables would answer from the earlier state."""
        lik, theta, _ = self._fitted()
        try:
            hash(lik.cache_key())
        except TypeError as err:
            _fail("cache_key", f"cache_key() must return a hashable value: {err}")

        def outputs():
            with torch.no_grad():
                try:
                    return lik(theta).clone(), lik.noise_var.clone()
                except Exception:  # the changed value broke h: h reads it
                    return None

        base = outputs()
        missed = []
        for prefix, mod in lik.named_modules():
            where = f"{prefix}." if prefix else ""
            # every attribute but the module's own registries: a private one (self._offset)
            # that h reads must be in cache_key() as much as a public one (torch's own modules,
            # a ParameterList's _size, keep their private ones to themselves)
            own = not type(mod).__module__.startswith("torch.")
            for name, value in list(vars(mod).items()):
                if name in _MODULE_INTERNALS or (name.startswith("_") and not own):
                    continue
                new = _perturbed(value)
                if new is None:
                    continue
                key = lik.cache_key()
                object.__setattr__(mod, name, new)
                try:
                    now = outputs()
                    moved = now is None or not all(map(torch.equal, now, base))
                    if moved and lik.cache_key() == key:
                        missed.append(f"plain attribute {where}{name}")
                finally:
                    object.__setattr__(mod, name, value)
            tensors = {**mod._parameters, **mod._buffers}
            for name, x in tensors.items():
                if x is None or not x.is_floating_point() or not x.numel():
                    continue
                key, saved = lik.cache_key(), x.detach().clone()
                with torch.no_grad():
                    x.mul_(1.5).add_(0.25)
                try:
                    now = outputs()
                    moved = now is None or not all(map(torch.equal, now, base))
                    if moved and lik.cache_key() == key:
                        missed.append(f"tensor {where}{name} (edited in place)")
                finally:
                    with torch.no_grad():
                        x.copy_(saved)
        if missed:
            _fail(
                "state",
                f"h or noise_var reads {', '.join(missed)}, and cache_key() does not change "
                "with it: register a tensor as a buffer (register_buffer), or define "
                "cache_key() returning (super().cache_key(), <those values>)",
            )

    def test_state_dict_round_trip(self):
        """A fresh instance loads a fitted one's state_dict (through torch.save and
        torch.load(weights_only=True)) and then predicts the same."""
        lik, theta, _ = self._fitted()
        buf = io.BytesIO()
        torch.save(lik.state_dict(), buf)
        buf.seek(0)
        fresh = self.make_likelihood()
        fresh.load_state_dict(torch.load(buf, weights_only=True))
        with torch.no_grad():
            if not torch.equal(fresh(theta), lik(theta)):
                _fail("state", "a fresh instance that loaded the state_dict predicts otherwise")
        if not torch.equal(fresh.noise_var, lik.noise_var):
            _fail("state", "noise_var is not restored by load_state_dict")

    def test_config_rebuilds_it(self):
        lik = self.make_likelihood()
        try:
            text = json.dumps(lik.config)
        except TypeError as err:
            _fail("config", f"config must be JSON-able: {err}")
        again = type(lik)(**json.loads(text))
        if again.config != lik.config:
            _fail("config", f"type(lik)(**config) has config {again.config}, not {lik.config}")

    def test_is_registered(self):
        lik = self.make_likelihood()
        name = likelihood_name(type(lik))
        if name not in registered_likelihoods():
            _fail(
                "registered",
                f"{name} is not registered: put @eaip_torch.register_likelihood on the class, "
                "so that a saved model naming it can be loaded",
            )
        if type(resolve_likelihood({"_target_": name, **lik.config})) is not type(lik):
            _fail("registered", f"{name} resolves to another class")

    def test_plugs_into_an_eaip(self):
        """An EaIP of ``n_dofs`` DoFs fits with it (its duties checked at fit) and predicts
        the same with kept tables and without."""
        from .primitives import EnvironmentAdaptiveIP

        theta, env = self.make_data()
        s, t = theta.shape[0], 30
        g = torch.Generator().manual_seed(self.seed)
        x = torch.linspace(0, 1, t, dtype=torch.float64)[None, :, None]
        amp = 1 + 0.3 * torch.randn(s, 1, self.n_dofs, generator=g, dtype=torch.float64)
        demos = amp * torch.sin(3 * x) + 0.1 * env[:, :1, None] * x
        model = EnvironmentAdaptiveIP(
            [0], env_likelihood=self.make_likelihood(), noise_var=0.01, n_basis=self.n_basis
        )
        model.fit(demos, env)
        per_call = copy.deepcopy(model)
        per_call.keep_tables = False
        obs = demos[0, :12, :1]

        def same(when):
            a, b = model.predict(obs, env[0]), per_call.predict(obs, env[0])
            if not torch.equal(a.t_star, b.t_star):
                _fail("state", f"{when}, kept tables chose another t* than the per-call maths")
            if float((a.mean - b.mean).abs().max()) > _rounding(model, obs.shape[0], b):
                _fail("state", f"{when}, kept tables predict another mean than per call")

        same("cold")
        same("warm")
        if memo_key(model.env_likelihood) is not None:  # kept: it must see an edit
            with torch.no_grad():
                for m in (model, per_call):
                    for x in m.env_likelihood.buffers():
                        if x.is_floating_point() and x.numel():
                            x.mul_(1.1)
            same("after an in-place edit of the likelihood's buffers")
