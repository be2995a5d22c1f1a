r"""Environment likelihoods p(e | theta) (paper eqs 15-19): the EaIP's extension point.

The model
---------
An environment likelihood says how the environment parameters e (k values, e.g. the height
and width of the object to cover) relate to the DMP parameters theta (d values) of the
demonstration performed in that environment:

    e = h(theta) + eps,    eps ~ N(0, diag(sigma_e^2)),                          (eq 16)

with a mean function h: R^d -> R^k and noise variances sigma_e^2 (``noise_var``, shape (k,)).
The paper's h is linear, h(theta) = theta w_e; any differentiable h fits the same slot.

How the EaIP conditions on it
-----------------------------
The prior over theta is Gaussian and held as a factor, theta = mu + F z with z ~ N(0, I_r)
(eq 8). At run time the partner's observed frames give linear rows H theta (eq 18) and the
environment e* gives k more rows. For a nonlinear h these come from its first-order Taylor
expansion at a point theta0,

    h(theta) ~ h(theta0) + J (theta - theta0),    J = dh/dtheta (theta0)   (k, d),

so that e* - h(theta0) + J (theta0 - mu) = (J F) z + eps: rows J F (k, r), residual
e* - h(theta0) + J (theta0 - mu) and noise sigma_e^2, stacked under the partner's rows and
conditioned on together in z by eq 14 / eq 19 (`eaip_torch.gaussian`).

* ``EnvironmentAdaptiveIP(env_iterations=1)`` linearises once at the prior mean theta0 = mu
  (an extended Kalman filter update). For a linear h this is exact: it is eqs 17-19.
* ``env_iterations=n > 1`` relinearises n - 1 more times at the current posterior mean
  theta0 = mu + F z_mean and conditions again (the iterated EKF, i.e. Gauss-Newton on
  |z|^2 + |y - H theta|^2_R + |e* - h(theta)|^2_{sigma_e^2}). For a linear h every
  iteration returns the same, exact posterior.

The prior stays Gaussian, so with an uninformative observation the posterior mean is the
point of the level set {h(theta) = e*} nearest the prior mean. A learned nonlinear h helps
most when e depends nonlinearly on a few directions of theta along which the demonstrations
vary (e.g. a peak height that saturates with the object's size); it does not make
extrapolation to environments far outside the demonstrations reliable.

The interface
-------------
A likelihood is a torch module (buffers are fine, and may be registered empty: they are
resized when a saved model is loaded, see `ResizableBuffers`):

* [`EnvironmentLikelihood.fit`][eaip_torch.environment.EnvironmentLikelihood.fit]
  ``(theta (S, d), env (S, k)) -> self``: learn h and sigma_e^2 from the S demonstrations;
* [`EnvironmentLikelihood.forward`][eaip_torch.environment.EnvironmentLikelihood.forward]
``theta (..., d) -> h(theta) (..., k)``, batched;
* a ``noise_var`` tensor (k,) of variances, set by ``fit``;
* [`EnvironmentLikelihood.config`][eaip_torch.environment.EnvironmentLikelihood.config], the
  JSON-able constructor arguments, so that a saved model rebuilds the likelihood as
  ``{"_target_": "pkg.module.Class", **config}`` (a class registered with
  [`register_likelihood`][eaip_torch.environment.register_likelihood]: a saved model never names
  code to import);
* optionally
  [`EnvironmentLikelihood.linearize`][eaip_torch.environment.EnvironmentLikelihood.linearize]
  ``theta0 (..., d) -> (h0 (..., k), J (..., k, d))``: by default ``forward`` is differentiated with
  ``torch.func.jacrev`` (vmapped over the batch), so ``forward`` must be written in torch operations
  without data-dependent Python control flow.

All quantities are in the model's standardised coordinates: theta of per-DoF standardised
trajectories, e standardised per dimension over the training demonstrations (zero mean, unit
variance), so the same defaults work for pixels, metres or radians.

Two likelihoods come with the package:
[`LinearEnvironmentLikelihood`][eaip_torch.environment.LinearEnvironmentLikelihood] (the paper's
regression, made well posed by ridge) and
[`MLPEnvironmentLikelihood`][eaip_torch.environment.MLPEnvironmentLikelihood] (a small network
trained with Lightning). A user's own class plugs in unchanged, in code or by config
(``model.env_likelihood._target_=my_pkg.MyLikelihood`` with Hydra)::

    import torch
    from eaip_torch import EnvironmentAdaptiveIP, EnvironmentLikelihood, register_likelihood

    @register_likelihood  # lets EnvironmentAdaptiveIP.load rebuild it from a saved model
    class QuadraticPeak(EnvironmentLikelihood):
        '''e = a + b . theta + c (b . theta)^2 + eps, with b fixed by the user.'''

        def __init__(self, direction: list[float], noise_var: float = 1e-2):
            super().__init__()
            self.direction, self.fixed_noise_var = direction, noise_var
            self.register_buffer("coef", torch.empty(0, dtype=torch.float64))
            self.register_buffer("noise_var", torch.empty(0, dtype=torch.float64))

        @property
        def config(self):
            return {"direction": self.direction, "noise_var": self.fixed_noise_var}

        def fit(self, theta, env):
            theta, env = self.check_pairs(theta, env)
            s = theta @ torch.tensor(self.direction, dtype=theta.dtype)
            basis = torch.stack([torch.ones_like(s), s, s**2], -1)  # (S, 3)
            self.coef = torch.linalg.lstsq(basis, env).solution  # (3, k)
            self.noise_var = torch.full((env.shape[1],), self.fixed_noise_var, dtype=env.dtype)
            return self

        def forward(self, theta):
            s = theta @ torch.tensor(self.direction, dtype=theta.dtype)
            return torch.stack([torch.ones_like(s), s, s**2], -1) @ self.coef

        def cache_key(self):  # h reads a plain attribute besides the buffers: declare it
            return (super().cache_key(), tuple(self.direction))

    model = EnvironmentAdaptiveIP([0], env_likelihood=QuadraticPeak([...]), env_iterations=3)

Check a class of your own against every duty of
[`EnvironmentLikelihood`][eaip_torch.environment.EnvironmentLikelihood] with
[`LikelihoodTestCase`][eaip_torch.testing.LikelihoodTestCase].
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import math

import torch
from torch import nn

from ._buffers import ResizableBuffers
from ._checks import as_tensor, check_finite, check_int, check_positive, standardisation
from ._lightning import quiet_lightning


class _Same(int):
    """A part of a key that stands for one object: the object's id as an int, holding the object
    alive so that its id is not reused while a key holds it. Two parts are equal exactly when
    they stand for the same live object; being an int, a key made of them hashes and compares
    in C, with no Python call per lookup."""

    def __new__(cls, obj):
        part = super().__new__(cls, id(obj))
        part.obj = obj
        return part


def tensor_state(module: nn.Module) -> tuple:
    """The identity, memory and version of every parameter and buffer of ``module`` and its
    submodules: it changes with an in-place edit (through torch), an assignment, a load or
    a move to another device or dtype. Not with an edit through ``.data`` or a numpy view,
    which bypass the version counter: call the model's ``clear_cache()`` after one."""
    out = []
    for mod in module.modules():
        for x in itertools.chain(mod._parameters.values(), mod._buffers.values()):
            if x is not None:
                out.append((_Same(x), x.data_ptr(), x._version))
    return tuple(out)


class EnvironmentLikelihood(ResizableBuffers):
    """Interface of p(e | theta) = N(e | h(theta), diag(noise_var)) (eq 16).

    Subclasses implement [`fit`][eaip_torch.environment.EnvironmentLikelihood.fit] and
    [`forward`][eaip_torch.environment.EnvironmentLikelihood.forward], set ``noise_var`` (k,) and
    list their constructor arguments in
    [`config`][eaip_torch.environment.EnvironmentLikelihood.config]; see the module docstring.

    The duties of a likelihood. The first five are checked at the EaIP's ``fit`` (a
    ValueError or TypeError that names the duty), and every one that can be checked is a test
    of [`LikelihoodTestCase`][eaip_torch.testing.LikelihoodTestCase]:

    1. *deepcopy*: ``copy.deepcopy`` works and shares no state with the original (the EaIP
       fits a copy, so a prediction running meanwhile keeps the old one);
    2. *noise_var*: after ``fit``, ``noise_var`` is a floating tensor of shape (k,), finite
       and > 0;
    3. *linearize*: ``linearize(theta0 (B, d))`` returns h0 (B, k) = h(theta0) and the
       Jacobian J (B, k, d), and (d,) gives (k,) and (k, d); the default differentiates
       ``forward`` with ``torch.func``, so ``forward`` is made of torch operations without
       data-dependent Python control flow;
    4. *forward*: ``forward(theta (..., d))`` returns h (..., k), batched over the leading
       dimensions, finite;
    5. *cache_key*: where the class defines ``cache_key``, it returns a hashable value;
    6. *fit*: ``fit(theta (S, d), env (S, k))`` learns h and noise_var and returns ``self``;
    7. *standardised units*: theta and e arrive standardised (e with zero mean and unit
       variance per dimension over the demonstrations), and h and noise_var are in those
       units: nothing may assume pixels, metres or radians;
    8. *state*: everything h and noise_var read is a registered parameter or buffer (moved
       by ``.to()``, saved by ``state_dict``, seen by the default ``cache_key``) or is part of
       ``cache_key()``; buffers may be registered empty, and a fresh instance loads a fitted
       one's ``state_dict`` and predicts the same;
    9. *fitted once*: the EaIP fits the likelihood once, on all demonstrations; the
       held-out noise search of [`eaip_torch.noise`][eaip_torch.noise] does not refit it per fold
       and uses its noise_var as given, so noise_var should be a held-out estimate (leave-one-out or
       out-of-fold), not the in-sample residual;
    10. *config*: the JSON-able constructor arguments, with ``type(lik)(**config)``
        rebuilding it;
    11. *registered*: ``@register_likelihood`` on the class, so that a saved model that
        names it can be loaded.

    What predictions keep of a likelihood. A model that keeps tables between predictions
    (``keep_tables=True``, the default) keeps the e* rows linearised at the prior mean, and the
    factors and bands formed with them, under the key
    [`cache_key`][eaip_torch.environment.EnvironmentLikelihood.cache_key] returns, and forms them
    again whenever that key changes. Which likelihoods are kept:

    * the package's own
      ([`LinearEnvironmentLikelihood`][eaip_torch.environment.LinearEnvironmentLikelihood],
      [`MLPEnvironmentLikelihood`][eaip_torch.environment.MLPEnvironmentLikelihood]; not a subclass
      of them), whose h and noise_var read their parameters and buffers only: kept under the default
      key, the identity, memory and version of every parameter and buffer (an in-place edit, an
      assignment, a load or a move changes it; an edit through ``.data`` or a numpy view does
      not, as it bypasses the version counter: call the model's ``clear_cache()`` after one);
    * a class that defines ``cache_key``: kept under the key it returns, which must hold
      everything h and noise_var read besides parameters and buffers, as hashable values,
      e.g. ``return (super().cache_key(), self.offset)`` (``return super().cache_key()`` where
      they read parameters and buffers only). A key of None: never kept;
    * any other class (one that defines no ``cache_key``, a subclass of the package's
      included): its h may read plain attributes that no key sees, so what depends on it
      is formed on every call, never answered from an earlier state. It is correct and
      slower; define ``cache_key`` to have it kept.

    [`LikelihoodTestCase`][eaip_torch.testing.LikelihoodTestCase] checks a class against this (and
    its other duties).
    """

    noise_var: torch.Tensor

    def cache_key(self):
        """A hashable value that changes whenever h or noise_var may change (see the class
        docstring). The default: `tensor_state` of the likelihood, the parameters'
        and buffers' identity and version, which is complete only where h and noise_var read
        nothing else."""
        return tensor_state(self)

    @property
    def config(self) -> dict:
        """JSON-able constructor arguments, so a saved model can rebuild its likelihood."""
        return {}

    @staticmethod
    def check_pairs(theta, env) -> tuple[torch.Tensor, torch.Tensor]:
        """Validate training pairs: theta (S, d) and env (S, k) (or (S,)) as float64 tensors."""
        th = check_finite(as_tensor(theta, "theta"), "theta")
        e = check_finite(as_tensor(env, "env", dtype=th.dtype), "env")
        if th.dim() != 2 or th.shape[0] < 2:
            raise ValueError(
                f"theta must have shape (S, d) with S >= 2 demonstrations, got {tuple(th.shape)}"
            )
        if e.dim() == 1:
            e = e.unsqueeze(-1)
        if e.dim() != 2 or e.shape[0] != th.shape[0]:
            raise ValueError(
                f"env must have shape ({th.shape[0]}, k) to match theta {tuple(th.shape)}, got "
                f"{tuple(e.shape)}"
            )
        return th, e

    def fit(self, theta: torch.Tensor, env: torch.Tensor) -> EnvironmentLikelihood:
        """Learn h and noise_var from S pairs: theta (S, d), env (S, k)."""
        raise NotImplementedError(f"{type(self).__name__} must implement fit(theta, env)")

    def forward(self, theta: torch.Tensor) -> torch.Tensor:
        """h(theta): theta (..., d) -> (..., k)."""
        raise NotImplementedError(f"{type(self).__name__} must implement forward(theta)")

    def linearize(self, theta0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(h(theta0) (..., k), J (..., k, d)) at linearisation points theta0 (..., d).

        The default differentiates [`forward`][eaip_torch.environment.EnvironmentLikelihood.forward]
        by reverse mode, one Jacobian per point (``torch.func.vmap(torch.func.jacrev(...))``)."""
        if theta0.dim() == 0:
            raise ValueError(f"theta0 must have shape (..., d), got {tuple(theta0.shape)}")
        flat = theta0.reshape(-1, theta0.shape[-1])
        jac = torch.func.vmap(torch.func.jacrev(lambda t: self(t.unsqueeze(0)).squeeze(0)))(flat)
        h0 = self(flat)
        return h0.reshape(*theta0.shape[:-1], -1), jac.reshape(*theta0.shape[:-1], *jac.shape[1:])


def _zscore(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    # components that never vary carry no information; a unit scale keeps them harmless
    return standardisation(x, 0, "theta", "component")


class LinearEnvironmentLikelihood(EnvironmentLikelihood):
    """The paper's least-squares regression e = theta^T w_e + b (eq 16), made well posed.

    With S demonstrations and dim theta >> S, a raw pseudo-inverse interpolates the training
    environments exactly with huge weights and gives an inconsistent prior. Instead the fit is
    ridge regression on z-scored theta components (each parameter scaled by its spread across
    demonstrations), solved in its S x S dual form by Cholesky:

        beta = Z^T (Z Z^T + lambda I)^-1 e,   lambda = ridge * trace(Z Z^T) / S.

    ``noise_var`` (sigma_e^2 of eq 16):

    * ``"loo"`` (or None): the mean squared leave-one-out residual of that regression, in
      closed form (see `fit`);
    * ``"auto"``: chosen by the EaIP that owns the likelihood, at its ``fit``, by the held-out
      objective of [`eaip_torch.noise`][eaip_torch.noise]. Fitted on its own, the likelihood holds
      the leave-one-out estimate (the search's start);
    * a float: fixed.
    """

    def __init__(
        self,
        ridge: float = 1e-2,
        noise_var: float | str | None = "loo",
        min_noise_var: float = 1e-4,
    ) -> None:
        super().__init__()
        self.ridge = check_positive(ridge, "ridge")
        if noise_var is None:
            noise_var = "loo"
        if isinstance(noise_var, str):
            if noise_var not in ("loo", "auto"):
                raise ValueError(
                    f"noise_var must be 'auto', 'loo' or a float > 0, got {noise_var!r}"
                )
            self.fixed_noise_var = noise_var
        else:
            self.fixed_noise_var = check_positive(noise_var, "noise_var")
        self.min_noise_var = check_positive(min_noise_var, "min_noise_var")
        for name in ("weight", "bias", "noise_var"):
            self.register_buffer(name, torch.empty(0, dtype=torch.float64))

    @property
    def config(self) -> dict:
        return {
            "ridge": self.ridge,
            "noise_var": self.fixed_noise_var,
            "min_noise_var": self.min_noise_var,
        }

    def fit(self, theta: torch.Tensor, env: torch.Tensor) -> LinearEnvironmentLikelihood:
        theta, env = self.check_pairs(theta, env)
        s = theta.shape[0]
        mu, sd = _zscore(theta)
        z = (theta - mu) / sd
        e_mean = env.mean(0)
        ec = env - e_mean
        d = z.shape[1]
        if s <= d:  # the S x S dual form
            gram = z @ z.T  # (S, S)
            lam = self.ridge * torch.diagonal(gram).sum() / s + torch.finfo(theta.dtype).eps
            chol = torch.linalg.cholesky(gram + lam * torch.eye(s, dtype=theta.dtype))
            alpha = torch.cholesky_solve(ec, chol)  # (S, k)
            beta = z.T @ alpha  # (d, k)
        else:  # more demonstrations than parameters: the same ridge in its d x d primal form
            gram_d = z.T @ z  # (d, d); trace(Z Z^T) = trace(Z^T Z)
            lam = self.ridge * torch.diagonal(gram_d).sum() / s + torch.finfo(theta.dtype).eps
            chol = torch.linalg.cholesky(gram_d + lam * torch.eye(d, dtype=theta.dtype))
            beta = torch.cholesky_solve(z.T @ ec, chol)  # (d, k)
        weight = (beta / sd.unsqueeze(-1)).T  # (k, d) in theta coordinates
        self.weight = weight
        self.bias = e_mean - weight @ mu
        if not isinstance(self.fixed_noise_var, str):
            nv = torch.full_like(e_mean, self.fixed_noise_var)
        else:
            # Leave-one-out residual of the ridge part, r_i / (1 - H_ii) with H = G (G + lam I)^-1,
            # the environment mean and the z-scoring held at their full-data values. This is a
            # choice, not the textbook LOO: refitting the intercept too (1 - H_ii - 1/S) is
            # larger (toy 0.042 -> 0.048), and on Baxter (S = 14, dim theta = 273) it weakens the
            # e* evidence so far that the EaIP's covering success falls from 100% to 60% and
            # the novel object's from 100% to 0%. The posterior theta lies in the span of the
            # demonstrations, where the regression fits in-sample; a held-out theta does not.
            if s <= d:
                inv_diag = torch.cholesky_solve(torch.eye(s, dtype=theta.dtype), chol).diagonal()
                loo = (ec - gram @ alpha) / (lam * inv_diag).unsqueeze(-1)
            else:  # the primal form: H_ii = z_i^T (Z^T Z + lam I)^-1 z_i, no S x S matrix
                u = torch.linalg.solve_triangular(chol, z.T, upper=False)  # (d, S)
                loo = (ec - z @ beta) / (1 - u.square().sum(0)).unsqueeze(-1)
            # the estimate floored: a fixed value is the user's, taken as it is
            nv = (loo**2).mean(0).clamp_min(self.min_noise_var)
        self.noise_var = nv
        return self

    def forward(self, theta: torch.Tensor) -> torch.Tensor:
        return theta @ self.weight.mT + self.bias  # weight (k, d); a 1-D one fails

    def linearize(self, theta0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        jac = self.weight.expand(*theta0.shape[:-1], *self.weight.shape)
        return self(theta0), jac


# --- a learned nonlinear likelihood -------------------------------------------------------


class _MLPCommittee(nn.Module):
    """K independent tanh MLPs evaluated as one batched module: u (..., q) -> (K, ..., k).

    Member j is g_j(u) = body_j(u) [+ W_j u]; its parameters are slice j of every tensor, so
    one step of (elementwise) AdamW trains all K members exactly as K separate runs would.
    """

    def __init__(
        self,
        n_members: int,
        n_in: int,
        n_out: int,
        hidden: int,
        depth: int,
        linear_skip: bool,
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        sizes = [n_in] + [hidden] * depth + [n_out]

        def uniform(*shape, fan_in):  # nn.Linear's default initialisation, from a generator
            u = torch.rand(*shape, generator=generator, dtype=torch.float64)
            return nn.Parameter((2 * u - 1) / math.sqrt(fan_in))

        pairs = list(itertools.pairwise(sizes))
        self.weights = nn.ParameterList(uniform(n_members, a, b, fan_in=a) for a, b in pairs)
        self.biases = nn.ParameterList(uniform(n_members, b, fan_in=a) for a, b in pairs)
        self.skip = (
            nn.Parameter(torch.zeros(n_members, n_in, n_out, dtype=torch.float64))
            if linear_skip
            else None
        )

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        k, lead = self.weights[0].shape[0], u.dim() - 1
        x = u.unsqueeze(0).expand(k, *u.shape)
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = torch.einsum("k...i,kio->k...o", x, w) + b.reshape(k, *([1] * lead), -1)
            if i < len(self.weights) - 1:
                x = torch.tanh(x)
        if self.skip is not None:
            x = x + torch.einsum("...i,kio->k...o", u, self.skip)
        return x


# one helper quiets Lightning for the whole package
_quiet_lightning = quiet_lightning


def _train_committee(
    net: _MLPCommittee,
    u: torch.Tensor,
    env: torch.Tensor,
    held_out: torch.Tensor,
    *,
    lr: float,
    weight_decay: float,
    max_epochs: int,
    patience: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Full-batch AdamW with Lightning, one step per epoch; member j never sees the rows
    where ``held_out`` (K, S) is True, and is scored on them.

    Early stopping (Lightning's callback) ends training when the committee's held-out MSE has
    not improved for ``patience`` epochs; each member keeps its own best weights. Returns the
    best epoch (K,) and held-out MSE (K,) of each member. Lightning is imported here, so
    importing eaip_torch never loads it.
    """
    import lightning as L
    from lightning.pytorch.callbacks import EarlyStopping
    from torch.utils.data import DataLoader, Dataset

    class FullBatch(Dataset):
        def __len__(self):
            return 1

        def __getitem__(self, i):
            return u, env

    train_w = (~held_out).to(u.dtype).unsqueeze(-1) / (~held_out).sum(1)[:, None, None]
    val_w = held_out.to(u.dtype).unsqueeze(-1) / held_out.sum(1)[:, None, None]
    n_members = held_out.shape[0]

    class Committee(L.LightningModule):
        def __init__(self):
            super().__init__()
            self.net = net
            self.best_loss = torch.full((n_members,), math.inf, dtype=u.dtype)
            self.best_epoch = torch.zeros(n_members, dtype=torch.long)
            self.best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}

        def _mse(self, batch, weight):  # (K,) per-member weighted MSE, summed over env dims
            x, e = batch
            return (((self.net(x) - e) ** 2) * weight).sum((1, 2)) / e.shape[-1]

        def training_step(self, batch, batch_idx):
            return self._mse(batch, train_w).sum()

        def validation_step(self, batch, batch_idx):
            loss = self._mse(batch, val_w).detach()
            self.log("val_loss", loss.mean(), batch_size=u.shape[0])
            better = loss < self.best_loss
            if bool(better.any()):
                self.best_loss = torch.where(better, loss, self.best_loss)
                self.best_epoch[better] = self.current_epoch
                for name, v in self.net.state_dict().items():
                    self.best_state[name][better] = v.detach()[better]

        def configure_optimizers(self):
            return torch.optim.AdamW(self.net.parameters(), lr=lr, weight_decay=weight_decay)

    module = Committee()
    # DataLoader iterators draw a seed from the global RNG: keep the caller's stream intact
    with _quiet_lightning(), torch.random.fork_rng(devices=[]):
        trainer = L.Trainer(
            max_epochs=max_epochs,
            accelerator="cpu",  # a few thousand parameters: a GPU only adds transfers
            devices=1,
            precision="64-true",
            callbacks=[EarlyStopping("val_loss", patience=patience, mode="min")],
            num_sanity_val_steps=0,
            enable_progress_bar=False,
            enable_model_summary=False,
            logger=False,
            enable_checkpointing=False,
        )
        loader = DataLoader(FullBatch(), batch_size=None)
        trainer.fit(module, loader, DataLoader(FullBatch(), batch_size=None))
    if not bool(torch.isfinite(module.best_loss).all()):
        raise RuntimeError("MLP training diverged: a held-out loss was never finite; lower lr")
    net.load_state_dict(module.best_state)
    return module.best_epoch, module.best_loss


class MLPEnvironmentLikelihood(EnvironmentLikelihood):
    r"""A learned nonlinear mean, e = h_phi(theta) + eps, eps ~ N(0, diag(sigma_e^2)).

        h_phi(theta) = (1/K) sum_j g_j(u),   u = P^T D^-1 (theta - m) / s_1   (q values),

    where m is the demonstrations' mean theta, D the diagonal of each component's spread
    across them (``standardize``; else D = I), P (d, q) the q leading principal axes of the
    standardised demonstrations (q <= S - 1, all of them by default) and s_1 the largest
    singular value. Each g_j is a tanh MLP with ``depth`` hidden layers of ``hidden`` units
    plus, with ``linear_skip``, a linear path u -> W_j u. The prior theta = mu + F z lies in
    the span of the demonstrations, so with q = S - 1 the projection loses nothing the EaIP
    can move along (with ``cov_reg = 0``). The axes share one scale instead of being
    whitened: weight decay then penalises a direction the less the demonstrations vary along
    it, as the ridge of
    [`LinearEnvironmentLikelihood`][eaip_torch.environment.LinearEnvironmentLikelihood] (which also
    standardises) does.

    With a handful of demonstrations a single network is at the mercy of its held-out split,
    so h_phi is a cross-validation committee: the S demonstrations are split into
    K = ``n_folds`` folds (by ``seed``), member j is trained without fold j with AdamW weight
    decay and stopped early on fold j, and h_phi averages the K members. ``noise_var``
    (sigma_e^2) is the out-of-fold mean squared residual, per dimension (each demonstration is
    scored by the member that did not see it), floored at ``min_noise_var``; a fixed value may
    be given instead.

    Training uses Lightning (imported only by `fit`), full batch on the CPU, and is
    deterministic for a given ``seed``; the global RNG is left untouched. Use it with
    ``EnvironmentAdaptiveIP(env_iterations=3..5)``: a nonlinear h is poorly summarised by its
    Jacobian at the prior mean alone.

    Args:
        hidden, depth: width and number of hidden tanh layers of each member.
        n_components: largest number of principal components of theta fed to the MLPs;
            None: S - 1.
        linear_skip: add a linear path from u to e.
        standardize: scale each theta component by its spread before the PCA (as the linear
            likelihood does). Without it the PCA follows the raw prior's axes, which are
            dominated by the largest DMP weights; with few demonstrations that can miss the
            directions e depends on.
        n_folds: committee size K (at most S); each member holds out S / K demonstrations.
        weight_decay, lr, max_epochs, patience: AdamW and early stopping (one full-batch step
            per epoch).
        noise_var: fixed sigma_e^2 (standardised units) instead of the out-of-fold estimate.
        min_noise_var: floor of the estimated sigma_e^2.
        seed: initialisation and folds.
    """

    def __init__(
        self,
        hidden: int = 16,
        depth: int = 2,
        n_components: int | None = None,
        linear_skip: bool = True,
        standardize: bool = True,
        n_folds: int = 4,
        weight_decay: float = 1e-2,
        lr: float = 1e-2,
        max_epochs: int = 2000,
        patience: int = 200,
        noise_var: float | None = None,
        min_noise_var: float = 1e-3,
        seed: int = 0,
    ) -> None:
        super().__init__()
        self.hidden = check_int(hidden, "hidden", minimum=1)
        self.depth = check_int(depth, "depth", minimum=1)
        self.n_components = (
            None if n_components is None else check_int(n_components, "n_components", minimum=1)
        )
        self.linear_skip = bool(linear_skip)
        self.standardize = bool(standardize)
        self.n_folds = check_int(n_folds, "n_folds", minimum=2)
        self.weight_decay = check_positive(weight_decay, "weight_decay", allow_zero=True)
        self.lr = check_positive(lr, "lr")
        self.max_epochs = check_int(max_epochs, "max_epochs", minimum=1)
        self.patience = check_int(patience, "patience", minimum=1)
        self.fixed_noise_var = None if noise_var is None else check_positive(noise_var, "noise_var")
        self.min_noise_var = check_positive(min_noise_var, "min_noise_var")
        self.seed = check_int(seed, "seed", minimum=0)
        for name in (
            "proj_mean",  # (d,) m, the demonstrations' mean theta
            "proj",  # (d, q) D^-1 P / s_1: principal axes with one common scale
            "noise_var",  # (k,) sigma_e^2
        ):
            self.register_buffer(name, torch.empty(0, dtype=torch.float64))
        self.net: _MLPCommittee | None = None  # shaped by fit, or by load_state_dict
        self.best_epoch: torch.Tensor | None = None  # (K,) after fit
        self.val_mse: torch.Tensor | None = None  # (K,) held-out MSE of each member

    @property
    def config(self) -> dict:
        return {
            "hidden": self.hidden,
            "depth": self.depth,
            "n_components": self.n_components,
            "linear_skip": self.linear_skip,
            "standardize": self.standardize,
            "n_folds": self.n_folds,
            "weight_decay": self.weight_decay,
            "lr": self.lr,
            "max_epochs": self.max_epochs,
            "patience": self.patience,
            "noise_var": self.fixed_noise_var,
            "min_noise_var": self.min_noise_var,
            "seed": self.seed,
        }

    def _new_net(self, n_members: int, q: int, k: int) -> _MLPCommittee:
        g = torch.Generator().manual_seed(self.seed)
        return _MLPCommittee(n_members, q, k, self.hidden, self.depth, self.linear_skip, g)

    def fit(self, theta: torch.Tensor, env: torch.Tensor) -> MLPEnvironmentLikelihood:
        theta, env = self.check_pairs(theta, env)
        s, k = env.shape
        n_folds = min(self.n_folds, s)
        if s - math.ceil(s / n_folds) < 2:
            raise ValueError(
                f"MLPEnvironmentLikelihood needs at least 3 demonstrations, got theta of shape "
                f"{tuple(theta.shape)}"
            )
        # principal axes of the demonstrations, the directions the prior can move along
        mean, sd = _zscore(theta)
        if not self.standardize:
            sd = torch.ones_like(sd)
        _, sv, vh = torch.linalg.svd((theta - mean) / sd / math.sqrt(s), full_matrices=False)
        rank = int((sv > 1e-8 * sv[0]).sum()) if float(sv[0]) > 0 else 0
        q = min(self.n_components or s - 1, s - 1, rank)
        if q < 1:
            raise ValueError(
                f"theta must vary across demonstrations, got constant theta {tuple(theta.shape)}"
            )
        # one common scale (not whitening): weight decay then penalises a direction the less,
        # the more the demonstrations vary along it, as ridge regression does
        proj = vh[:q].T / sv[0] / sd.unsqueeze(-1)  # (d, q)
        u = (theta - mean) @ proj
        perm = torch.randperm(s, generator=torch.Generator().manual_seed(self.seed))
        held_out = torch.zeros(n_folds, s, dtype=torch.bool)
        for j in range(n_folds):
            held_out[j, perm[j::n_folds]] = True
        net = self._new_net(n_folds, q, k)
        epoch, val_mse = _train_committee(
            net,
            u,
            env,
            held_out,
            lr=self.lr,
            weight_decay=self.weight_decay,
            max_epochs=self.max_epochs,
            patience=self.patience,
        )
        if self.fixed_noise_var is not None:
            nv = torch.full((k,), self.fixed_noise_var, dtype=theta.dtype)
        else:
            with torch.no_grad():
                resid = net(u) - env  # (K, S, k): each row is scored by the member without it
            nv = (resid**2 * held_out.unsqueeze(-1)).sum((0, 1)) / s
            nv = nv.clamp_min(self.min_noise_var)
        net.requires_grad_(False)
        self.proj_mean, self.proj, self.noise_var = mean, proj, nv
        self.net = net
        self.best_epoch, self.val_mse = epoch, val_mse
        return self

    def forward(self, theta: torch.Tensor) -> torch.Tensor:
        if self.net is None:
            raise RuntimeError("MLPEnvironmentLikelihood is not fitted: call fit(theta, env)")
        d = self.proj_mean.shape[0]
        if theta.dim() == 0 or theta.shape[-1] != d:
            raise ValueError(f"theta must have shape (..., {d}), got {tuple(theta.shape)}")
        return self.net((theta - self.proj_mean) @ self.proj).mean(0)

    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing, unexpected, errors
    ):
        # the committee's shape (K members, q inputs, k outputs) is learned: build it from the
        # incoming tensors before the children are loaded
        w0, nv = state_dict.get(prefix + "net.weights.0"), state_dict.get(prefix + "noise_var")
        if isinstance(w0, torch.Tensor) and isinstance(nv, torch.Tensor) and w0.dim() == 3:
            self.net = self._new_net(w0.shape[0], w0.shape[1], nv.shape[0]).requires_grad_(False)
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing, unexpected, errors
        )


# --- what a prediction may keep of a likelihood ---------------------------------------------

# the classes whose h and noise_var read their parameters and buffers only (exactly these
# classes: a subclass may read more)
_KEYED_BY_TENSORS = (LinearEnvironmentLikelihood, MLPEnvironmentLikelihood)


def memo_key(likelihood: EnvironmentLikelihood):
    """The key under which what predictions form from ``likelihood`` may be kept, or None
    where it must be formed on every call: see
    [`EnvironmentLikelihood`][eaip_torch.environment.EnvironmentLikelihood]."""
    cls = type(likelihood)
    if cls.cache_key is EnvironmentLikelihood.cache_key and cls not in _KEYED_BY_TENSORS:
        return None  # h may read what no key sees
    key = likelihood.cache_key()
    return None if key is None else (_Same(likelihood), key)


def _duty(name: str, cls: type, text: str) -> str:
    return f"env_likelihood {cls.__name__} breaks its duty {name!r}: {text}"


def _describe(x) -> str:
    if not torch.is_tensor(x):
        return type(x).__name__
    return f"{x.dtype} tensor of shape {tuple(x.shape)}"


def check_fitted(likelihood: EnvironmentLikelihood, theta: torch.Tensor, k: int) -> None:
    """The duties of a fitted likelihood that cost little to check (noise_var, linearize,
    forward, cache_key; see
    [`EnvironmentLikelihood`][eaip_torch.environment.EnvironmentLikelihood]), at theta (S, d) of the
    demonstrations and k environment parameters: a ValueError or TypeError naming the duty that is
    broken."""
    cls, (s, d) = type(likelihood), theta.shape
    nv = getattr(likelihood, "noise_var", None)
    if not (torch.is_tensor(nv) and nv.is_floating_point() and tuple(nv.shape) == (k,)):
        raise TypeError(
            _duty(
                "noise_var",
                cls,
                f"after fit, noise_var must be a floating tensor of shape ({k},) (one variance "
                f"per environment parameter), got {_describe(nv)}",
            )
        )
    if not bool((torch.isfinite(nv) & (nv > 0)).all()):
        raise ValueError(
            _duty("noise_var", cls, f"noise_var must be finite and > 0, got {nv.tolist()}")
        )
    with torch.no_grad():
        for at, lead in ((theta[:2], (min(s, 2),)), (theta.mean(0), ())):
            h0, jac = likelihood.linearize(at)
            want = ((*lead, k), (*lead, k, d))
            got = (tuple(h0.shape), tuple(jac.shape))
            if got != want:
                raise ValueError(
                    "env_likelihood.linearize must return h0 and J of shapes "
                    f"{want[0]} and {want[1]} for theta0 {tuple(at.shape)}, got {got[0]} and "
                    f"{got[1]} ({cls.__name__}'s duty 'linearize')"
                )
            if not (bool(torch.isfinite(h0).all()) and bool(torch.isfinite(jac).all())):
                raise ValueError(
                    _duty("linearize", cls, "linearize gave NaN or inf at the demonstrations")
                )
        h = likelihood(theta)
    if tuple(h.shape) != (s, k) or not bool(torch.isfinite(h).all()):
        raise ValueError(
            _duty(
                "forward",
                cls,
                f"forward(theta {tuple(theta.shape)}) must return finite h of shape ({s}, {k}), "
                f"got {_describe(h)}" + ("" if tuple(h.shape) != (s, k) else " with NaN or inf"),
            )
        )
    try:
        hash(memo_key(likelihood))
    except TypeError as err:
        raise TypeError(
            _duty("cache_key", cls, f"cache_key() must return a hashable value: {err}")
        ) from None


def fit_copy(likelihood: EnvironmentLikelihood, theta, env) -> EnvironmentLikelihood:
    """A deep copy of ``likelihood`` fitted to theta (S, d) and standardised env (S, k),
    its duties checked (`check_fitted`); the original is left as it was."""
    try:
        lik = copy.deepcopy(likelihood)
    except Exception as err:  # whatever a user's class raises, named as the duty
        raise TypeError(
            _duty("deepcopy", type(likelihood), f"copy.deepcopy failed ({err!r}); fit fits a copy")
        ) from err
    lik.fit(theta, env)
    check_fitted(lik, torch.as_tensor(theta), int(env.shape[-1]) if env.dim() > 1 else 1)
    return lik


# --- the environment's part of an EaIP's fit ------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class EnvironmentPart:
    """The environment's part of an EaIP's fit (eqs 15-16): the likelihood p(e | theta), fitted
    in standardised units of e, and that standardisation. Immutable: a fit, a cross-validation
    fold or a load makes a new one. An IP has none.

    ``likelihood``: the fitted
    [`EnvironmentLikelihood`][eaip_torch.environment.EnvironmentLikelihood] (the model's own
    module where the part is read off a model); ``loc`` and ``scale`` (k,): the per-parameter
    mean and standard deviation of the demonstrations' e; ``demo_env`` (S, k): the
    demonstrations' e in original units.
    """

    likelihood: EnvironmentLikelihood
    loc: torch.Tensor
    scale: torch.Tensor
    demo_env: torch.Tensor

    def refit(self, theta: torch.Tensor, env) -> EnvironmentPart:
        """A new part from the demonstrations' theta (S, d) and their e ``env`` (S, k), or (S,)
        for k = 1: e standardised per parameter, and a copy of this part's likelihood fitted to
        it, its duties that cost little checked by name (`fit_copy`). This part, and the
        likelihood it holds, are left as they were."""
        s = theta.shape[0]
        e = check_finite(as_tensor(env, "env"), "env")
        if e.dim() == 1:
            e = e.unsqueeze(-1)
        if e.dim() != 2 or e.shape[0] != s:
            raise ValueError(f"env must have shape ({s}, k) for {s} demos, got {tuple(e.shape)}")
        # a parameter constant over every demonstration keeps a unit scale instead of 1/0
        loc, scale = standardisation(e, 0, "env", "parameter")
        return EnvironmentPart(fit_copy(self.likelihood, theta, (e - loc) / scale), loc, scale, e)

    @property
    def standardised_env(self) -> torch.Tensor:
        """(S, k) the demonstrations' e in the likelihood's standardised units."""
        return (self.demo_env - self.loc) / self.scale

    @property
    def searches_noise(self) -> bool:
        """Whether the EaIP's fit chooses sigma_e^2 by the held-out objective (the default
        linear likelihood with ``noise_var="auto"``; any other keeps its own)."""
        lik = self.likelihood
        return isinstance(lik, LinearEnvironmentLikelihood) and lik.fixed_noise_var == "auto"

    @property
    def noise_value(self) -> float | None:
        """The likelihood's sigma_e^2 averaged over the k parameters (None where it is not
        fitted): the start of sigma_e^2's search, and the value a summary reports."""
        nv = self.likelihood.noise_var
        return float(nv.mean()) if nv.numel() else None

    def fold(self, theta: torch.Tensor, keep) -> EnvironmentPart:
        """The part with which a cross-validation fold conditions the demonstrations it holds
        out, from all S demonstrations' theta (S, d) and the indices ``keep`` of the fold's
        own: the default linear regression refitted, on a copy, on those alone (cheap, closed
        form; the standardisation of e is kept at its full-data value), so that no fold's e*
        term has seen what it is scored on; any other likelihood as fitted on all of them (a
        training per fold would cost too much). This part is unchanged."""
        if not isinstance(self.likelihood, LinearEnvironmentLikelihood):
            return self
        fitted = copy.deepcopy(self.likelihood).fit(theta[keep], self.standardised_env[keep])
        return dataclasses.replace(self, likelihood=fitted)

    def prior_kwargs(self, iterations: int) -> dict:
        """The keyword arguments of `eaip_torch.engine.build_prior` that carry the e* term,
        with ``iterations`` linearisations of h per prediction."""
        return {
            "env_likelihood": self.likelihood,
            "env_loc": self.loc,
            "env_scale": self.scale,
            "env_iterations": iterations,
        }

    def state_buffers(self) -> dict[str, torch.Tensor]:
        """The part as the EaIP's buffers hold it (``ENV_STATE``; the likelihood is its
        submodule ``env_likelihood``)."""
        return {"env_loc": self.loc, "env_scale": self.scale, "demo_env": self.demo_env}


# --- the registry of likelihood classes a saved model may name ---------------------------------
#
# A checkpoint names its likelihood class as text. Importing a module by a name read from a file
# would run whatever code that name finds (a ``model_utils.py`` beside the checkpoint, say), so
# a name is looked up here and nowhere else: the package's own classes, plus those a user
# registers in their own process. An unknown name is refused before anything is imported.

_LIKELIHOODS: dict[str, type[EnvironmentLikelihood]] = {}


def likelihood_name(cls: type) -> str:
    """The name a saved model uses for a likelihood class: ``module.QualifiedName``."""
    return f"{cls.__module__}.{cls.__qualname__}"


def register_likelihood(cls: type[EnvironmentLikelihood]) -> type[EnvironmentLikelihood]:
    """Make ``cls`` loadable from saved models (usable as a decorator).

    ``EnvironmentAdaptiveIP.load`` only rebuilds likelihoods of registered classes: the
    package's own and those registered in the running process, e.g.::

        @eaip_torch.register_likelihood
        class QuadraticPeak(EnvironmentLikelihood): ...

    Register it in the process that loads the model too (importing the module that defines it
    does so). Returns ``cls`` unchanged.
    """
    if not (isinstance(cls, type) and issubclass(cls, EnvironmentLikelihood)):
        raise TypeError(f"register_likelihood takes an EnvironmentLikelihood subclass, got {cls!r}")
    _LIKELIHOODS[likelihood_name(cls)] = cls
    return cls


def registered_likelihoods() -> list[str]:
    """The names `resolve_likelihood` accepts, sorted."""
    return sorted(_LIKELIHOODS)


def resolve_likelihood(spec) -> EnvironmentLikelihood:
    """Rebuild a likelihood from its saved spec ``{"_target_": name, **config}``.

    Only registered classes are built
    ([`register_likelihood`][eaip_torch.environment.register_likelihood]); nothing is imported."""
    if not isinstance(spec, dict):
        raise ValueError(f"env_likelihood must be a dict with a '_target_', got {spec!r}")
    target = spec.get("_target_")
    if not isinstance(target, str) or target not in _LIKELIHOODS:
        raise ValueError(
            f"env_likelihood class {target!r} is not registered, so it is not built (names "
            "read from a file are never imported); known: "
            f"{registered_likelihoods()}. Register your own class in this process with "
            "eaip_torch.register_likelihood"
        )
    kwargs = {k: v for k, v in spec.items() if k != "_target_"}
    bad = [k for k in kwargs if not isinstance(k, str) or not k.isidentifier()]
    if bad:
        raise ValueError(f"env_likelihood config has invalid argument names {bad!r}")
    try:
        return _LIKELIHOODS[target](**kwargs)
    except TypeError as err:
        raise ValueError(
            f"env_likelihood {target} cannot be built from {kwargs!r}: {err}"
        ) from None


register_likelihood(LinearEnvironmentLikelihood)
register_likelihood(MLPEnvironmentLikelihood)
