"""Interaction Primitives (paper eqs 5-14) and Environment-adaptive IPs (eqs 15-19).

Fitting (eqs 6-8): each of S demonstrations (T samples of N DoFs, human DoFs and robot DoFs
together) is encoded by a DMP per DoF; theta stacks [w_1, g_1, ..., w_N, g_N] and the prior
p(theta) = N(mu, Sigma) is their sample mean and covariance (eq 8, divided by S). Sigma is held
as its exact factor F = (Theta - mu)^T / sqrt(S) (rank <= S - 1), plus, with ``cov_reg > 0``, a
diagonal shrinkage that scales with each parameter's own spread.

Prediction (eqs 9-14): the phase of a short observation of the partner's DoFs is estimated by
open-end DTW (eq 5); each observed frame k of T' frames is placed at reference time
k (t* - 1) / (T' - 1); the observation is a linear function of theta there, and the Gaussian
is conditioned on it (eq 14). Two observation models:

* ``obs_space="forcing"``: the paper's model. Observed frames become forcing values by eq 11,
  which are linear in theta through Phi~ = [phi(x_t)^T, alpha_y beta_y] (eq 12). It needs
  the second derivative of the observation.
* ``obs_space="position"`` (default): given the start state, a DMP rollout is linear in theta
  (see [`DMP.rollout_operator`][eaip_torch.dmp.DMP.rollout_operator]), so observed positions are
  used directly, with no derivatives of noisy data.

The EaIP (eqs 15-19) adds the environment e* as further observation rows from a pluggable
likelihood p(e | theta) ([`eaip_torch.environment`][eaip_torch.environment]).

Units: every DoF is standardised internally (its mean and standard deviation over the
demonstrations), and ``noise_var`` is relative to that scale: to a DoF's variance in position
space, and to the variance of its forcing values in forcing space. The same defaults therefore
work on pixels, metres or radians. Everything a user sees is in the original units.

Conditioning uses the factor form: each source of information (the frames, e*) is an
evidence term ([`eaip_torch.evidence`][eaip_torch.evidence]) whose latent information adds; the
posterior is an r x r Cholesky with r = min(S - 1, dim theta) (plus the regularised parameters),
exact when Sigma is rank deficient, and stays a factor that is cheap to sample.

The fitted state is one immutable value, [`FittedPrior`][eaip_torch.engine.FittedPrior]
(``model.prior``), and the maths are functions of it ([`eaip_torch.engine`][eaip_torch.engine]);
what predictions keep between calls is its prediction strategy (`eaip_torch.strategy`), switched off
with ``model.keep_tables = False``.
"""

from __future__ import annotations

import copy
import io
import math
import operator
import threading
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from . import engine, idle
from ._buffers import ResizableBuffers
from ._checks import (
    ENV_STATE,
    FITTED_STATE,
    KAPPA_MAX,
    PLAUSIBLE_RANGE,
    InputRange,
    as_tensor,
    build_checked,
    check_draws,
    check_finite,
    check_int,
    check_model_state,
    check_observed,
    check_positive,
    check_posterior,
    check_prior,
    check_rank,
    check_start,
    read_model_file,
    standardisation,
    warn_env_range,
)
from .atomic import write_atomic
from .dmp import DMP, default_savgol_window, derivatives
from .engine import FittedPrior, build_prior, prior_moments
from .environment import (
    EnvironmentLikelihood,
    EnvironmentPart,
    LinearEnvironmentLikelihood,
    resolve_likelihood,
)
from .gaussian import GaussianPosterior, latent_factor, std_from_variance
from .noise import (
    AUTO,
    NoiseSelection,
    SelectionSpec,
    correlation_value,
    fallback_reason,
    select_for_fit,
    selection_buffers,
    selection_of_buffers,
)
from .phase import PHASE_FEATURES
from .present import band_variance as present_band_variance
from .present import deviation as present_deviation
from .present import scatter as present_scatter
from .strategy import KeptTables, PerCall

OBS_SPACES = engine.OBS_SPACES
FORMAT = "eaip_torch.model/1"

# fits and swaps of the fitted state happen one at a time per process (a prediction never
# takes this lock: it reads the state it finds, whole)
_FIT_LOCK = threading.RLock()


@dataclass(frozen=True)
class Prediction:
    """The result of
    [`InteractionPrimitive.predict`][eaip_torch.primitives.InteractionPrimitive.predict].

    ``mean`` (..., T, N) is the full-horizon trajectory of every DoF in original units;
    ``phase`` (...,) is x* of eq 5 and ``t_star`` (...,) the matched reference frames. ``std``,
    ``posterior`` and [`sample`][eaip_torch.primitives.Prediction.sample] are computed on demand,
    from what the prediction owns: its latent posterior and the fitted state it came from
    (``prior``), which is immutable. A refit, a new noise variance, an in-place edit of the model's
    buffers or a move of the model after ``predict`` returned changes none of them.

    The tensors a caller sees (``mean``, ``latent_mean``, ...) are the caller's: editing them
    changes nothing of what [`condition`][eaip_torch.primitives.Prediction.condition],
    [`condition_on`][eaip_torch.primitives.Prediction.condition_on],
    [`within_limits`][eaip_torch.primitives.Prediction.within_limits] and
    [`positions_affine`][eaip_torch.primitives.Prediction.positions_affine] compute, which work from
    the prediction's own latent posterior and start state.
    """

    mean: torch.Tensor
    phase: torch.Tensor
    t_star: torch.Tensor
    prior: FittedPrior
    _z_mean: torch.Tensor
    _chol: torch.Tensor
    _squeeze: bool
    # (T', token) where _chol is the factor the prior's strategy keeps for t*: the band is
    # then one kept row per t*
    _band_key: tuple | None = None
    # the continuation from the present state (eaip_torch.present), or None
    _present: object = None
    # the start state the mean was rolled out from, the prediction's own: y0 (B, N)
    # standardised, or (frames (B, T', n) standardised, start (N,) / (B, N) in original
    # units or None) to form it from when it is needed (None: read off ``mean`` at step 0,
    # for a Prediction built elsewhere)
    _y0: torch.Tensor | tuple | None = None

    @classmethod
    def from_prior(
        cls, prior: FittedPrior, observed, env=None, start=None, t_star=None, robot=None
    ) -> Prediction:
        """What [`predict`][eaip_torch.primitives.InteractionPrimitive.predict] returns, from a
        fitted state itself: ``model.prior``, or a copy of it that ``FittedPrior.replace`` made
        with other hyperparameters (``noise_var``, ``phase_refine``, ``env_iterations``, ...) or
        another prediction strategy, without a model to swap it into. The arguments are
        ``predict``'s, checked as it checks them (``env`` is ignored by an IP's state); unlike
        ``predict``, an e* far outside the demonstrations' range does not warn (that warning
        is once per model)."""
        if not isinstance(prior, FittedPrior):
            raise TypeError(
                f"prior must be an eaip_torch.engine.FittedPrior (a model's prior), got "
                f"{type(prior).__name__}"
            )
        return _predict(prior, observed, env if prior.uses_env else None, start, t_star, robot)

    def _out(self, t: torch.Tensor) -> torch.Tensor:
        return t.squeeze(0) if self._squeeze else t

    @property
    def _z_factor(self) -> torch.Tensor:
        return latent_factor(self._chol)  # (B, r, r)

    @property
    def precision_condition(self) -> torch.Tensor:
        """The 2-norm condition number (...,) of each prediction's latent posterior precision
        (equally, of its covariance): how much a solve against it can amplify rounding. A
        prediction's mean and band carry a relative rounding error of about
        eps x r x ``precision_condition`` (r the latent size), which is how the package's own
        tests derive their tolerances; a value near 1/eps (about 4.5e15 in float64) says the
        observation pins a direction of theta as hard as the arithmetic allows."""
        s = torch.linalg.svdvals(self._chol.detach())  # precision = L L^T: cond = (s_max/s_min)^2
        return self._out((s[..., 0] / s[..., -1]).square())

    @property
    def std(self) -> torch.Tensor:
        """Per-step predictive standard deviation (..., T, N): ``band(noise=True)``, the
        posterior spread of the rollout plus the observation noise in position units."""
        return self.band(noise=True)

    def band(self, noise: bool = True) -> torch.Tensor:
        """Per-step standard deviation (..., T, N) of every DoF, in original units.

        * ``noise=True`` (= [`std`][eaip_torch.primitives.Prediction.std]), the predictive band:
          where a new measurement of the movement would fall, sqrt(Var[y_t] + sigma^2 scale^2) with
          the model's ``noise_var`` (no noise term for a DoF constant over every demonstration,
          whose one value the model knows). Use it to compare the prediction with data (a
          tracked hand, a recorded trajectory), or to gate on observations.
        * ``noise=False``, the band of the trajectory itself: sqrt(J Sigma J^T) at each step,
          Sigma the posterior covariance of theta and J the DMP rollout's Jacobian; what
          [`sample`][eaip_torch.primitives.Prediction.sample] draws scatter by. Use it for how sure
          the model is of the movement it commands: it narrows to the via-point's own noise at a
          via-point ([`condition`][eaip_torch.primitives.Prediction.condition]), and to 0 at the
          start, which the prediction fixes.

        In the linear-Gaussian model the posterior covariance does not depend on the observed
        values, only on where the frames were placed (t*) and the noise: where the prior's
        strategy keeps the factors, each band is one kept row per t*."""
        if not isinstance(noise, bool):
            raise TypeError(f"noise must be a bool, got {noise!r}")
        p = self.prior
        latent = _latent_band(p, self._band_key, self.t_star.reshape(-1), self._chol)
        if self._present is None and not noise:
            return self._out(latent)
        var = latent.reshape(-1, p.length, p.n_dofs).square()
        if self._present is not None:
            # the band of the continued rollout: the latent part with the free response's
            # rows (eaip_torch.present)
            key = None
            single = self._chol.shape[0] == 1 and not isinstance(self._band_key, _GroupBands)
            if self._band_key is not None and single:
                # the kept factor of (T', e*, t*), and the DoFs the present continues (the
                # robot's too where its state was given): the terms differ with them
                key = (*self._band_key, int(self.t_star), self._present.dofs)
            var = present_band_variance(p, self._present, var, self._chol, key)
        if noise:
            var = var + p.noise_var * p.band_noise_scale2
        return self._out(std_from_variance(var))

    @property
    def posterior(self) -> GaussianPosterior:
        """p(theta | observation[, e*]) in original units, theta = [w_1, g_1, ..., w_N, g_N]."""
        mean, factor = self.prior.theta_posterior(self._z_mean, self._z_factor)
        post = GaussianPosterior(mean, factor)
        if self._squeeze:
            post = GaussianPosterior(post.mean.squeeze(0), post.factor.squeeze(0))
        return post

    @property
    def theta(self) -> torch.Tensor:
        """Posterior mean of theta as (..., N, M + 1), ready for ``model.dmp.rollout``."""
        p = self.prior
        return self.posterior.mean.reshape(*self.phase.shape, p.n_dofs, p.dmp.n_params)

    def sample(self, k: int = 1, generator: torch.Generator | None = None) -> torch.Tensor:
        """k trajectories drawn from the posterior predictive of the rollout, (k, ..., T, N)."""
        p = self.prior
        # the draws, their deviation and its continuation: about three of the output at once
        k = check_draws(k, self.mean, copies=3)
        if generator is not None and not isinstance(generator, torch.Generator):
            raise TypeError(f"generator must be a torch.Generator or None, got {generator!r}")
        eps = torch.randn((k, *self._z_mean.shape), dtype=self._z_mean.dtype, generator=generator)
        z = torch.einsum("brq,kbq->kbr", self._z_factor, eps)
        dev = torch.einsum("ntr,kbr->kbtn", p.position_factor, z)
        if self._present is not None:  # the continued rollout's deviation
            dev = present_deviation(p, self._present, dev, z)
        dev = dev * p.scale
        return self.mean.unsqueeze(0) + (dev.squeeze(1) if self._squeeze else dev)

    # --- more evidence: via-points, a goal, joint limits (:mod:`eaip_torch.conditioning`) ---
    @property
    def latent_mean(self) -> torch.Tensor:
        """The posterior mean (B, r) of the latent z of the prior theta = mu + F z (B = 1 for
        a single prediction): the z at which
        [`positions_affine`][eaip_torch.primitives.Prediction.positions_affine] gives ``mean``. A
        copy: the prediction keeps its own."""
        return self._z_mean.clone()

    def condition(self, steps, values, dofs=None, noise_var: float = 1e-6) -> Prediction:
        """This prediction made to pass through ``values`` at ``steps``: a new Prediction
        (this one is unchanged).

        Args:
            steps: an int or a sequence of K steps of the predicted trajectory, 1 ... T-1;
                negative ones count from the end, so -1 is the goal. Step 0 is the start
                state, which the prediction fixes: set it with ``predict(..., start=...)``.
            values: (K, n) positions of the n DoFs at those steps, or (B, K, n) for a batched
                prediction, in the DoFs' original units; with an int step also (n,) or (B, n).
            dofs: the n DoF indices; by default every DoF that is not observed (the robot's).
            noise_var: the via-points' noise variance, relative to each DoF's variance like
                the model's ``noise_var``; 1e-6 puts the mean within about 1e-3 of the DoF's
                spread of the value where the prior lets that DoF move. It must be > 0: 0
                would be a hard constraint, whose posterior precision is infinite, and the
                prediction holds its posterior by the Cholesky factor of that precision (a
                value such as 1e-12 is exact to rounding). A value below the floor where
                that factor no longer exists in float64, 100 eps r |w|^2 (|w|^2 the largest
                squared row of the via-points, about the prior variance of the DoF there;
                r the latent size), is refused naming ``noise_var``.

        This is exact in the linear-Gaussian model: the via-points are one more evidence
        term ([`via_points`][eaip_torch.evidence.via_points], position rows from the same rollout
        tables as the partner's frames), added to the posterior by
        [`condition_on`][eaip_torch.primitives.Prediction.condition_on]. Conditioning twice equals
        conditioning once on both sets; the band (``std``) at a via-point shrinks to the via-point's
        noise plus the model's own noise floor (``noise_var`` of the model, which ``std`` always
        includes). Any bad argument is a ValueError or TypeError naming it and the expected shape.
        Two via-points at one step and DoF whose values differ by more than their noise allows (4
        standard deviations of the two together) contradict each other and are refused; ``values``
        far outside the demonstrations' range warn or are refused as the model's ``plausible_range``
        and ``strict_inputs`` say."""
        from .conditioning import condition

        return condition(self, steps, values, dofs, noise_var)

    def via_distance(self, steps, values, dofs=None, noise_var: float = 1e-6) -> torch.Tensor:
        """How far via-point ``values`` lie from what this prediction allows: the squared
        Mahalanobis distance r^T (G P G^T + R)^-1 r of their residual r from the mean, under the
        trajectory's own covariance at those points plus the via-points' noise R. A 0-dim
        tensor, or (B,) for a batched prediction; the arguments are those of
        [`condition`][eaip_torch.primitives.Prediction.condition].

        Under the model it is chi-squared with as many degrees of freedom as values. Far beyond
        that (``condition`` warns past its 1 - 1e-6 quantile, once per model) the values are
        more exact ones than the posterior has dimensions, values beside the start the
        prediction fixes, or targets the demonstrations never reached: conditioning on them
        bends the rest of the prediction, and a larger ``noise_var`` lets it meet them."""
        from .conditioning import distance

        return distance(self, steps, values, dofs, noise_var)

    def condition_on(self, info) -> Prediction:
        """A new Prediction that adds any evidence term's information about the latent z
        ([`Information`][eaip_torch.evidence.Information], lam (r, r) or (B, r, r), eta (r,) or
        (B, r)) to this one's posterior: C' = C + lam, eta' = C z_mean + eta. The mean is
        rolled out again from the same start state; ``std``, ``posterior`` and ``sample``
        follow the new posterior; ``phase`` and ``t_star`` are kept. This prediction is
        unchanged."""
        from .conditioning import condition_on

        return condition_on(self, info)

    def positions_affine(self, steps):
        """The predicted positions of all N DoFs at ``steps`` as an affine map of the latent
        z: (offset (B, K, N), rows (B, K, N, r)) in original units, with positions = offset
        + rows @ z (B = 1 for a single prediction; the batch dimension is always there).

        ``steps``: an int or a sequence of K steps 0 ... T-1 (negative from the end). The
        map includes this prediction's start state; at z =
        [`latent_mean`][eaip_torch.primitives.Prediction.latent_mean] it gives ``mean`` at those
        steps. It is the map behind [`condition`][eaip_torch.primitives.Prediction.condition] (at
        step 0 the rows are zero: the start is fixed), for terms that linearise a function of the
        positions (e.g. forward kinematics) and add their rows through
        [`condition_on`][eaip_torch.primitives.Prediction.condition_on]."""
        from .conditioning import positions_affine

        return positions_affine(self, steps)

    def within_limits(
        self,
        lower,
        upper,
        dofs=None,
        margin: float = 0.01,
        noise_var: float = 1e-6,
        max_iter: int = 20,
    ):
        """Pull a mean that breaches joint limits back inside by conditioning (not clamping):
        (new Prediction, [`LimitReport`][eaip_torch.conditioning.LimitReport]).

        Args:
            lower, upper: (n,) limits of the DoFs ``dofs`` in original units (-inf / inf for
                none); by default the DoFs that are not observed.
            margin: how far inside a limit a breaching point is pinned, as a fraction of the
                DoF's spread (and at most half the range).
            noise_var, max_iter: the pins' relative noise (see
                [`condition`][eaip_torch.primitives.Prediction.condition]) and the most rounds.

        Each round finds, per DoF, the step of largest excursion in each run of breaching
        steps and adds a via-point there at the limit (moved inside by ``margin``); the
        original prediction is conditioned on all pins so far, until no step 1 ... T-1
        breaches. The movement stays a draw of the model's posterior, smooth, not a clamped
        copy; the band narrows at the pins, as at any via-point. The report says what was
        pinned, the excursions before and after, and whether it converged (a start outside
        the limits cannot be moved, and is reported)."""
        from .conditioning import within_limits

        return within_limits(self, lower, upper, dofs, margin, noise_var, max_iter)


def _check_robot_state(robot, prior: FittedPrior, z_obs: torch.Tensor, rng=None) -> torch.Tensor:
    """``robot`` (N - n,) or (B, N - n) in original units as (B, N - n) standardised, checked
    as the stream checks it: finite, and far outside the demonstrations' range of those DoFs
    (``rng``, by default the prior's `InputRange`) warned of or refused, naming the DoF."""
    others = [d for d in range(prior.n_dofs) if d not in set(prior.observed_dofs)]
    b, c = z_obs.shape[0], len(others)
    if c == 0:
        raise ValueError("robot: this model has no robot DoFs (every DoF is observed)")
    q = check_finite(as_tensor(robot, "robot", dtype=z_obs.dtype), "robot")
    if q.dim() == 0 and c == 1:
        q = q.reshape(1)  # one robot DoF, given as a number (as env may be)
    if q.shape not in ((c,), (1, c), (b, c)):
        raise ValueError(
            f"robot must have shape ({c},) or ({b}, {c}) (the measured positions of DoFs "
            f"{others} at the last observed frame), got shape {tuple(q.shape)}"
        )
    rng = prior.input_range if rng is None else rng
    if rng is not None:
        rng.check("robot", q, tuple(others))
    q = q.reshape(-1, c).expand(b, c)
    return (q - prior.loc[others]) / prior.scale[others]


def _checked_start(start, prior: FittedPrior, batch: int, dtype: torch.dtype, rng=None):
    """The prediction's own copy of a caller's ``start`` (N,) or (B, N) for a batch of
    ``batch``, checked: plausible values are finite, so one pass over them where they are (as
    for the frames); otherwise finite, and far outside the demonstrations' range (``rng``, by
    default the prior's `InputRange`) warned of or refused, naming the DoF."""
    start = as_tensor(start, "start", dtype=dtype).clone()
    rng = prior.input_range if rng is None else rng
    plausible = rng is not None and rng.passes(start)
    if not plausible:
        check_finite(start, "start")
    check_start(start, batch, prior.n_dofs)
    if not plausible and rng is not None:
        rng.check("start", start)
    return start


def _predict(
    prior: FittedPrior, observed, env, start, t_star, robot, rng=None, idle_start=True
) -> Prediction:
    """`InteractionPrimitive.predict` on the fitted state ``prior`` (``env`` None for an IP):
    the inputs checked, `engine.predict`, a non-finite posterior refused by its cause.
    ``rng``: the `InputRange` the frames and the start are checked against (by default the
    prior's; a mixture's spans every skill's demonstrations). ``idle_start``: whether an idle
    start is looked for and left out (`eaip_torch.idle`); a mixture, whose responsibilities
    score every component on the same frames, does not look."""
    rng = prior.input_range if rng is None else rng
    obs, squeeze = check_observed(observed, prior.loc.dtype, prior.observed_dofs, rng)
    z_obs = ((obs - prior.obs_loc) / prior.obs_scale).contiguous()
    if t_star is not None:
        t_star = engine.check_t_star(t_star, z_obs.shape[0], prior.length, z_obs.device)
    robot_z = None if robot is None else _check_robot_state(robot, prior, z_obs, rng)
    if start is not None:
        start = _checked_start(start, prior, z_obs.shape[0], z_obs.dtype, rng)
    out = engine.predict(prior, z_obs, env, start, t_star, robot_z)
    frames = z_obs
    # frames of a partner who had not started yet are left out (eaip_torch.idle)
    wait = idle.candidate_waits(prior, z_obs) if idle_start else None
    if wait is not None:
        out, frames = _left_out(prior, z_obs, wait, out, env, start, t_star, robot_z)
    z_mean, chol, mean, pe, band_key, present = out
    check_posterior(z_mean, z_obs)  # never a silent NaN/inf: raise naming the cause
    t_star, phase = pe.t_star, pe.phase
    if squeeze:
        mean, t_star, phase = mean.squeeze(0), t_star.squeeze(0), phase.squeeze(0)
    # the start is the prediction's own: its frames (formed here) and start
    y0 = (frames, start)
    return Prediction(mean, phase, t_star, prior, z_mean, chol, squeeze, band_key, present, y0)


@dataclass(frozen=True)
class _GroupBands:
    """The kept band keys of a batch predicted in groups (`_left_out`): per group, its
    (T', token) or None, and the batch positions (G,) of its items."""

    parts: tuple


def _latent_band(prior, key, t_star: torch.Tensor, chol: torch.Tensor) -> torch.Tensor:
    """The trajectory's own band (B, T, N) of predictions with factors ``chol``: one kept row
    per t* where ``key`` names the kept band (`engine.band`), else from each factor."""
    if key is None:
        return prior.std_band(chol, False)
    if not isinstance(key, _GroupBands):
        return engine.band(prior, *key, t_star, chol)
    out = chol.new_empty((t_star.shape[0], prior.length, prior.n_dofs))
    for part, idx in key.parts:
        out[idx] = _latent_band(prior, part, t_star[idx], chol[idx])
    return out


def _left_out(prior, z_obs, wait, out, env, start, t_star, robot_z):
    """`engine.predict`'s outputs ``out`` for frames z_obs (B, T', n) spread evenly, with the
    items whose candidate ``wait`` (B,) the evidence keeps (`idle.choose_waits`) predicted
    again from the frames after it, those that leave out as many together, into their rows:
    (the outputs, the band key a `_GroupBands` where some items were; the first frames
    (B, 1, n) the rollouts start from)."""
    z_mean, chol, mean, pe, key, present = out
    drop, t_waited = idle.choose_waits(prior, z_obs, wait, pe.t_star, env, t_star)
    if not bool(drop.any()):
        return out, z_obs
    b, n = drop.shape[0], z_obs.shape[-1]
    first = z_obs.gather(1, drop.view(b, 1, 1).expand(b, 1, n))
    env_b = idle.batch_env(prior, env, b)
    start_b = start is not None and start.dim() == 2  # (B, N), else one (N,) for every item

    def part(x, idx):
        return None if x is None else x[idx]

    if b == 1:  # (a single prediction: no rows to keep)
        k = int(drop[0])
        out = engine.predict(prior, z_obs[:, k:], env_b, start, t_waited, robot_z)
        return out, first
    # the kept tables' tensors are never written to: these are the prediction's own
    z_mean, chol = z_mean.clone(), chol.clone()
    t_out, phase = pe.t_star.clone(), pe.phase.clone()
    parts = [(key, (drop == 0).nonzero().flatten())]
    for k in torch.unique(drop[drop > 0]).tolist():
        idx = (drop == k).nonzero().flatten()
        zm, ch, mn, p, k_key, now = engine.predict(
            prior,
            z_obs[idx, k:],
            part(env_b, idx),
            start[idx] if start_b else start,
            t_waited[idx],
            part(robot_z, idx),
        )
        z_mean[idx], chol[idx], mean[idx] = zm, ch, mn
        t_out[idx], phase[idx] = p.t_star, p.phase
        present = None if present is None else present_scatter(present, idx, now)
        parts.append((k_key, idx))
    pe = engine.PhaseEstimate(t_star=t_out, phase=phase, cost=None)
    bands = _GroupBands(tuple((k, idx) for k, idx in parts if idx.numel()))
    return (z_mean, chol, mean, pe, bands, present), first


class _Setting:
    """A constructor argument exposed as an attribute that reads ``config``. The settings are
    descriptor classes, not ``property`` objects built by a factory, so that their code runs
    (and is checked) at each get and set rather than once when the class is made."""

    def __init__(self, name: str, doc: str):
        self.name = name
        self.__doc__ = doc

    def __get__(self, obj, owner=None):
        if obj is None:
            return self
        spec = obj._config[self.name]
        chosen = self._chosen(obj) if isinstance(spec, str) and spec == AUTO else None
        return spec if chosen is None else chosen

    def _chosen(self, obj):
        """The value a fit chose for a setting given as "auto" (None: nothing chosen yet)."""
        return None

    def __set__(self, obj, value):
        raise AttributeError(
            f"{self.name} is fixed when the model is built (the fit depends on it): build a new "
            f"model, e.g. type(model).from_config({{**model.config, {self.name!r}: {value!r}}}), "
            "and fit it"
        )


class _Hyperparameter(_Setting):
    """A constructor argument that changes predictions but not the fit: setting it validates
    the value, records it in ``config`` (so ``save`` keeps it) and swaps in a fitted state
    that uses it."""

    def __init__(self, name: str, check):
        super().__init__(name, f"``{name}``: see the constructor; saved in ``config``.")
        self.check = check

    def __set__(self, obj, value):
        value = self.check(value)
        with _FIT_LOCK:
            prior = obj._prior
            if prior is not None:
                # checked as a fit or load checks its state (a noise_var below the floor its
                # frames' precision can be factored at is refused here, not in predict)
                prior = prior.replace(**{self.name: value})
                check_prior(prior, int(obj.demo_theta.shape[0]), f"{self.name}={value!r}")
            obj._config[self.name] = value
            obj._prior = prior


class _Fixed(_Setting):
    """A constructor argument that the fit depends on: read-only (set it by building a new
    model from ``config``)."""

    def __init__(self, name: str):
        super().__init__(name, f"``{name}``: see the constructor; fixed when the model is built.")


class _InputSetting(_Hyperparameter):
    """``plausible_range`` / ``strict_inputs``: what an input far outside the demonstrations
    meets. Setting one on a fitted model swaps in a fitted state that uses it (saved in
    ``config``); what was warned of stays warned."""

    def __init__(self, name: str, check, field: str):
        super().__init__(name, check)
        self.field = field

    def __set__(self, obj, value):
        value = self.check(value)
        with _FIT_LOCK:
            obj._config[self.name] = value
            rng = None if obj._prior is None else obj._prior.input_range
            if rng is not None:
                obj._prior = obj._prior.replace(input_range=rng.replace(**{self.field: value}))


def _check_plausible(v):
    return None if v is None else check_positive(v, "plausible_range", allow_zero=True)


def _check_strict(v):
    if not isinstance(v, bool):
        raise TypeError(f"strict_inputs must be a bool, got {type(v).__name__} {v!r}")
    return v


_VERSION = operator.attrgetter("_version")


def _version(t: torch.Tensor) -> int:
    try:
        return t._version
    except RuntimeError:  # an inference tensor keeps no version: its edits are not seen
        return -1


def _check_noise(v, name: str = "noise_var"):
    """A noise variance: "auto" (chosen by ``fit``, see [`eaip_torch.noise`][eaip_torch.noise]) or >
    0."""
    if isinstance(v, str):
        if v != AUTO:
            raise ValueError(f"{name} must be 'auto' or a float > 0, got {v!r}")
        return v
    return check_positive(v, name)


class _NoiseVar(_Setting):
    """``noise_var``: the sigma^2 in effect (the chosen one after a fit with "auto"); setting
    a float on a fitted model swaps in a fitted state that uses it (saved in ``config``)."""

    def __init__(self):
        super().__init__("noise_var", _NoiseVar.__doc__)

    def _chosen(self, obj):
        return None if obj._prior is None else float(obj._prior.noise_var)

    def __set__(self, obj, value):
        value = _check_noise(value)
        with _FIT_LOCK:
            if value == AUTO and obj._prior is not None:
                raise ValueError(
                    "noise_var='auto' is chosen by fit from the demonstrations: build the model "
                    "with it (or set it before fit) and fit again"
                )
            prior = obj._prior
            if prior is not None:
                # checked as a fit checks it, before anything changes: a value below the floor
                # the frames' precision can be factored at is refused here, not in predict
                prior = prior.replace(noise_var=value)
                check_prior(prior, int(obj.demo_theta.shape[0]), f"noise_var={value!r}")
            obj._config["noise_var"] = value
            if prior is not None:
                # a fixed value replaces the search's choice: nothing chosen is left
                obj._noise_selection = None
                for name in _SELECTION_BUFFERS:
                    setattr(obj, name, torch.empty(0, dtype=torch.float64))
                obj._prior = prior
                obj._stamp = obj._buffer_stamp()


def _check_correlation(v, name: str = "frame_correlation"):
    """kappa: "auto" (chosen by ``fit``) or a number >= 1."""
    if isinstance(v, str):
        if v != AUTO:
            raise ValueError(f"{name} must be 'auto' or a number >= 1, got {v!r}")
        return v
    v = check_positive(v, name)
    if not 1 <= v <= KAPPA_MAX:
        raise ValueError(
            f"{name} must be 'auto' or a number in [1, {KAPPA_MAX:g}] (the frames one "
            f"independent observation spans; 1: independent frames), got {v!r}"
        )
    return v


class _FrameCorrelation(_Setting):
    """``frame_correlation``: the kappa in effect (the chosen one after a fit with "auto");
    setting a number >= 1 on a fitted model swaps in a fitted state that uses it (saved in
    ``config``)."""

    def __init__(self):
        super().__init__("frame_correlation", _FrameCorrelation.__doc__)

    def _chosen(self, obj):
        return None if obj._prior is None else float(obj._prior.frame_correlation)

    def __set__(self, obj, value):
        value = _check_correlation(value)
        with _FIT_LOCK:
            if value == AUTO and obj._prior is not None:
                raise ValueError(
                    "frame_correlation='auto' is chosen by fit from the demonstrations: build "
                    "the model with it (or set it before fit) and fit again"
                )
            obj._config["frame_correlation"] = value
            if obj._prior is not None:
                for name in _CORRELATION_BUFFERS:
                    setattr(obj, name, torch.empty(0, dtype=torch.float64))
                obj._noise_selection = None
                obj._prior = obj._prior.replace(frame_correlation=value)
                obj._stamp = obj._buffer_stamp()


PHASE_SEARCHES = ("auto", "global", "dtw")


def _check_choice(v, name: str):
    if v not in PHASE_SEARCHES:
        raise ValueError(f"{name} must be one of {PHASE_SEARCHES}, got {v!r}")
    return v


def _check_bool(v, name: str) -> bool:
    if not isinstance(v, bool):
        raise TypeError(f"{name} must be True or False, got {v!r}")
    return v


def _rate_prior(lengths: torch.Tensor, t: int) -> torch.Tensor:
    """(2,) the phase prior of raw lengths L (S,) of demonstrations time-scaled to T frames:
    the mean of log r, r = (T - 1) / (L - 1) the reference frames per observed frame of each,
    and the spread of a new demonstration's log r about it (the sample's, times
    sqrt(1 + 1/S)). Lengths are whole frames, so r is known to a relative 0.5 / L at best:
    the spread is at least that, which keeps equal lengths a (sharp) prior, not a division
    by 0."""
    u = torch.log((t - 1) / (lengths - 1))
    s = lengths.numel()
    sd = float(u.std(unbiased=True)) * math.sqrt(1 + 1 / s) if s > 1 else 0.0
    sd = max(sd, 0.5 / float(lengths.mean()))
    return torch.tensor([float(u.mean()), sd], dtype=torch.float64)


def _check_cov_reg(v):
    """The diagonal shrinkage: "auto" (chosen by ``fit`` from
    [`COV_REG_GRID`][eaip_torch.noise.COV_REG_GRID]) or >= 0."""
    if isinstance(v, str):
        if v != AUTO:
            raise ValueError(f"cov_reg must be 'auto' or a float >= 0, got {v!r}")
        return v
    return check_positive(v, "cov_reg", allow_zero=True)


class _CovReg(_Setting):
    """``cov_reg``: the shrinkage in effect (the chosen one after a fit with "auto"). Fixed
    when the model is built: set it by building a new model from ``config``."""

    def __init__(self):
        super().__init__("cov_reg", _CovReg.__doc__)

    def _chosen(self, obj):
        return float(obj.cov_reg_selected) if obj.cov_reg_selected.numel() else None


def _check_refine(v):
    v = check_positive(v, "phase_refine", allow_zero=True)
    if v >= 1:
        raise ValueError(f"phase_refine must lie in [0, 1), got {v!r}")
    return v


def _check_features(v):
    if v not in PHASE_FEATURES:
        raise ValueError(f"phase_features must be one of {PHASE_FEATURES}, got {v!r}")
    return v


_SELECTION_BUFFERS = (
    "noise_selected",  # () sigma^2 chosen by fit (noise_var="auto")
    "noise_curve",  # (2, G) the sigma^2 tried and the held-out objective at each
    "env_noise_curve",  # (2, G) the same for sigma_e^2 (EaIP, env_noise_var="auto")
    "noise_folds",  # (2,) folds and held-out demonstrations scored
)
# frame_correlation="auto": the kappa fit chose and the objective over kappa (kept apart:
# setting noise_var on a fitted model keeps the kappa chosen with it)
_CORRELATION_BUFFERS = (
    "correlation_selected",  # () kappa chosen by fit
    "correlation_curve",  # (2, G) the kappa tried and the held-out objective at each
)
# cov_reg="auto": the shrinkage fit chose and the held-out objective at each tried value
# (kept apart: setting noise_var on a fitted model drops the noise curves, not these)
_COV_REG_BUFFERS = (
    "cov_reg_selected",  # () the cov_reg chosen by fit
    "cov_reg_curve",  # (2, G) the cov_reg tried (0 first) and the objective at each
)
# every buffer of the fitted state: the stamp that takes up in-place edits covers them all
_STAMPED = (
    *FITTED_STATE,
    *_SELECTION_BUFFERS,
    *_CORRELATION_BUFFERS,
    *_COV_REG_BUFFERS,
    *ENV_STATE,
)


class InteractionPrimitive(ResizableBuffers):
    """An Interaction Primitive over N DoFs, of which ``observed_dofs`` are the partner's.

    Args:
        observed_dofs: indices of the DoFs observed at run time (the human's).
        n_basis, alpha_y, beta_y, alpha_x, tau, width_scale, dmp_ridge, derivative, savgol_window:
            the DMP (see [`DMP`][eaip_torch.dmp.DMP]).
        obs_space: ``"position"`` (default) or ``"forcing"`` (the paper's eqs 10-12).
        noise_var: observation noise sigma^2 of eq 10, relative to each DoF's scale: a float,
            or ``"auto"`` (the default): chosen by ``fit`` by empirical Bayes on held-out
            demonstrations ([`eaip_torch.noise`][eaip_torch.noise]; the choice and its curve are in
            ``noise_selection`` and
            [`summary`][eaip_torch.primitives.InteractionPrimitive.summary]). With fewer than 3
            demonstrations none can be held out: "auto" then keeps the fallback sigma^2 = 0.01 (and,
            for an EaIP, the regression's leave-one-out sigma_e^2, floored at its
            ``min_noise_var``), ``fit`` warns, and ``summary()["noise_selection"]["fallback"]`` says
            so.
        frame_correlation: kappa >= 1, how many consecutive observed frames one independent
            observation of a steady deviation spans. Eq 10 treats every frame's residual as
            independent; a person's deviation from the demonstrations is smooth. Here the
            residual is AR(1) across consecutive frames, with lag-one correlation rho =
            (kappa - 1) / (kappa + 1) and stationary variance sigma^2: n frames inform a
            steady offset as about n / kappa independent ones would, and the changes between
            frames in full. The frames' rows are whitened (`eaip_torch.evidence.whiten_frames`),
            so the posterior stays eq 14, exact; the band adds sigma^2, one frame's noise.
            ``"auto"`` (the default): chosen by ``fit`` together with sigma^2 where
            ``noise_var`` is ``"auto"`` too (the same held-out objective, a joint grid over
            log10 kappa in [0, 3];
            [`eaip_torch.noise`][eaip_torch.noise]); with a fixed ``noise_var`` it stands for 1.
            1: independent frames, the paper's eq 10. Kappa is in frames of the rate the
            model is observed at (the demonstrations' raw rate, ``lengths``).
        cov_reg: diagonal shrinkage of Sigma, as a fraction of each parameter's variance: a
            float >= 0 (default 0: the exact sample covariance, rank min(S - 1, dim theta)),
            or ``"auto"``: ``fit`` tries each value of
            [`COV_REG_GRID`][eaip_torch.noise.COV_REG_GRID] (0 among them) with the held-out
            objective of [`eaip_torch.noise`][eaip_torch.noise] (the noise levels searched at each)
            and keeps the best. A shrinkage > 0 makes Sigma full rank: it helps where the
            demonstrations are few for dim theta, at the cost of a latent size of about dim theta in
            every prediction instead of S - 1 (slower).
        phase_features, phase_normalize, phase_rate_weight: see
            [`estimate_phase`][eaip_torch.phase.estimate_phase].
        phase_search, phase_refine, phase_candidates: how t* is found. ``"auto"`` (the
            default): ``"global"`` in position space, ``"dtw"`` in forcing space, whose
            observed forcing values are derivatives rescaled by the t* tried (so their
            evidence at t* far apart is that of different data). ``"global"``: the t* of
            largest posterior probability over the whole range 2 ... T,
            the evidence of the observation (and e*) times a phase prior from the
            demonstrations' raw lengths (``fit(..., lengths=...)``; flat without them),
            coarse to fine from ``phase_candidates`` evenly spread values (see
            `search_phase`). ``"dtw"``: open-end DTW (eq 5), then
            ``phase_candidates`` values within +-``phase_refine`` (relative) of its estimate,
            the most likely kept. ``phase_refine=0`` keeps the paper's DTW estimate alone.
        from_present: (default True) the predicted future of the observed DoFs continues
            from their present state, position and velocity at the last frame (a line
            through the last frames' gaps to the rollout): the DMP restarted there with
            the posterior parameters (`eaip_torch.present`); affine in theta, so the band
            stays exact. False: the posterior rollout from the
            start, as in the paper.
        max_rank: keep only this many leading principal components of the sample covariance
            (None, the default, keeps all min(S - 1, dim theta)); ``dropped_variance`` then
            reports the fraction of its trace that was dropped.
        plausible_range: how far outside the demonstrations' range (per DoF, from their lowest
            to their highest value) an input may lie, in widths of that range: default 1, as
            far again beyond the last demonstration as the demonstrations span, where the
            model extrapolates further than all the variation it has seen (None: no check).
            Observations, ``start``, a stream's robot state and via-points, via-point values
            and gripper targets beyond it warn, naming the input and the DoF (once per model
            and input).
        strict_inputs: refuse such an input with a ValueError instead of warning (default
            False). Either may be set on a fitted model, and is saved.

    ``noise_var``, ``frame_correlation`` and the ``phase_*`` arguments may be set on a fitted
    model (the change is recorded in ``config``, so ``save`` keeps it); the others are fixed
    when it is built.

    The fitted buffers (``theta_mean``, ``loc``, ...) are what predicts and what ``save``
    writes: an in-place edit of one (or a new tensor assigned to it) is taken up by the next
    prediction, ``save`` or ``prior``, which rebuild the fitted state from the buffers and
    check them as a load does (a non-finite or inconsistent edit is a ValueError naming the
    buffer). Predictions and streams made before keep the state they came from. An edit
    through ``.data`` or a numpy view bypasses torch's version counter, which is how the model
    sees an edit: after one, ``model.load_state_dict(model.state_dict())`` takes it up.

    ``fit`` forms the fitted state in float64 on the CPU, whatever the model's dtype before it:
    move the fitted model (``model.float()``, ``model.to(device)``) to predict in float32 or
    on another device. ``load_state_dict`` takes the state's dtype and device, as ``load``
    gives a file's state in float64.
    """

    uses_env = False

    noise_var = _NoiseVar()
    frame_correlation = _FrameCorrelation()
    phase_features = _Hyperparameter("phase_features", _check_features)
    phase_normalize = _Hyperparameter(
        "phase_normalize", lambda v: _check_bool(v, "phase_normalize")
    )
    phase_rate_weight = _Hyperparameter(
        "phase_rate_weight", lambda v: check_positive(v, "phase_rate_weight", allow_zero=True)
    )
    phase_refine = _Hyperparameter("phase_refine", _check_refine)
    phase_candidates = _Hyperparameter(
        "phase_candidates", lambda v: check_int(v, "phase_candidates", minimum=2)
    )
    phase_search = _Hyperparameter("phase_search", lambda v: _check_choice(v, "phase_search"))
    from_present = _Hyperparameter("from_present", lambda v: _check_bool(v, "from_present"))
    obs_space = _Fixed("obs_space")
    # the DMP's settings (see eaip_torch.dmp.DMP): what the fit's theta are parameters of
    n_basis = _Fixed("n_basis")
    alpha_y = _Fixed("alpha_y")
    beta_y = _Fixed("beta_y")
    alpha_x = _Fixed("alpha_x")
    tau = _Fixed("tau")
    width_scale = _Fixed("width_scale")
    dmp_ridge = _Fixed("dmp_ridge")
    derivative = _Fixed("derivative")
    savgol_window = _Fixed("savgol_window")
    cov_reg = _CovReg()
    max_rank = _Fixed("max_rank")
    plausible_range = _InputSetting("plausible_range", _check_plausible, "margin")
    strict_inputs = _InputSetting("strict_inputs", _check_strict, "strict")

    def __init__(
        self,
        observed_dofs: Sequence[int],
        n_basis: int = 20,
        alpha_y: float = 25.0,
        beta_y: float | None = None,
        alpha_x: float = math.log(100.0),
        tau: float = 1.0,
        width_scale: float = 1.0,
        dmp_ridge: float = 1e-8,
        derivative: str = "savgol",
        savgol_window: int | None = None,
        obs_space: str = "position",
        noise_var: float | str = AUTO,
        cov_reg: float | str = 0.0,
        frame_correlation: float | str = AUTO,
        phase_features: str = "displacement",
        phase_normalize: bool = True,
        phase_rate_weight: float = 0.0,
        phase_refine: float = 0.25,
        phase_candidates: int = 26,
        max_rank: int | None = None,
        phase_search: str = "auto",
        from_present: bool = True,
        plausible_range: float | None = PLAUSIBLE_RANGE,
        strict_inputs: bool = False,
    ) -> None:
        super().__init__()
        self._prior = None
        self._stamp = None  # the buffers (and their versions) the fitted state was built from
        self._replaced = False  # a buffer was assigned since (see __setattr__)
        self._warned_inputs: set[str] = set()  # inputs warned of as implausible (once each)
        if isinstance(observed_dofs, int | str) or not isinstance(observed_dofs, Sequence):
            raise TypeError(
                f"observed_dofs must be a sequence of DoF indices, got {observed_dofs!r}"
            )
        dofs = [check_int(d, "observed_dofs[i]", minimum=0) for d in observed_dofs]
        if len(dofs) == 0 or len(set(dofs)) != len(dofs):
            raise ValueError(f"observed_dofs must be non-empty and unique, got {observed_dofs!r}")
        self.observed_dofs = tuple(dofs)
        self.dmp = DMP(
            n_basis=n_basis,
            alpha_y=alpha_y,
            beta_y=beta_y,
            alpha_x=alpha_x,
            tau=tau,
            width_scale=width_scale,
            ridge=dmp_ridge,
            derivative=derivative,
            savgol_window=savgol_window,
        )
        self.dmp._owner = type(self).__name__
        if obs_space not in OBS_SPACES:
            raise ValueError(f"obs_space must be one of {OBS_SPACES}, got {obs_space!r}")
        if max_rank is not None:
            max_rank = check_int(max_rank, "max_rank", minimum=1)
        self._config = {
            "observed_dofs": list(self.observed_dofs),
            "n_basis": n_basis,
            "alpha_y": alpha_y,
            "beta_y": beta_y,
            "alpha_x": alpha_x,
            "tau": tau,
            "width_scale": width_scale,
            "dmp_ridge": dmp_ridge,
            "derivative": derivative,
            "savgol_window": savgol_window,
            "obs_space": obs_space,
            "noise_var": _check_noise(noise_var),
            "frame_correlation": _check_correlation(frame_correlation),
            "cov_reg": _check_cov_reg(cov_reg),
            "phase_features": _check_features(phase_features),
            "phase_normalize": _check_bool(phase_normalize, "phase_normalize"),
            "phase_rate_weight": check_positive(
                phase_rate_weight, "phase_rate_weight", allow_zero=True
            ),
            "phase_refine": _check_refine(phase_refine),
            "phase_candidates": check_int(phase_candidates, "phase_candidates", minimum=2),
            "phase_search": _check_choice(phase_search, "phase_search"),
            "from_present": _check_bool(from_present, "from_present"),
            "plausible_range": _check_plausible(plausible_range),
            "strict_inputs": _check_strict(strict_inputs),
        }
        if max_rank is not None:  # (left out otherwise: files of earlier versions load)
            self._config["max_rank"] = max_rank
        self._strategy = KeptTables()
        e = torch.empty(0, dtype=torch.float64)
        for name in FITTED_STATE:  # the fitted state, empty until fit (see FITTED_STATE)
            self.register_buffer(name, e.clone())
        # noise_var / env_noise_var = "auto": what fit chose and the held-out objective's
        # curves (values, objective), empty otherwise (see eaip_torch.noise)
        for name in _SELECTION_BUFFERS + _COV_REG_BUFFERS + _CORRELATION_BUFFERS:
            self.register_buffer(name, e.clone())
        self._noise_selection = None

    def __copy__(self) -> InteractionPrimitive:
        """``copy.copy``: a model that shares the fitted tensors (never written in place by
        the model) but not the containers that hold them. nn.Module's default shallow copy
        shares its ``_buffers`` dict, so a fit of the copy rewrote the original's buffers,
        which then saved the copy's fit while predicting its own."""
        new = type(self).__new__(type(self))
        held = (dict, set, list)  # (OrderedDict and the hooks' dicts among them)
        new.__dict__.update(
            {k: v.copy() if isinstance(v, held) else v for k, v in self.__dict__.items()}
        )
        return new

    def __setattr__(self, name, value):
        # the DMP and the observed DoFs are part of what was built (the DMP's own
        # hyperparameters are read-only too: see eaip_torch.dmp.DMP)
        state = self.__dict__
        if name in ("dmp", "observed_dofs") and (
            name in state or name in state.get("_modules", {})
        ):
            raise AttributeError(
                f"{name} is fixed when the model is built (the fit depends on it): build a new "
                f"model, e.g. type(model).from_config({{**model.config, ...}}), and fit it"
            )
        super().__setattr__(name, value)
        if name in state.get("_buffers", ()):  # the fitted state is rebuilt from it
            state["_replaced"] = True

    # --- bookkeeping -----------------------------------------------------------------------
    @property
    def config(self) -> dict:
        """Constructor arguments: with the state_dict, enough to rebuild the model."""
        cfg = dict(self._config)
        cfg.setdefault("max_rank", None)
        return cfg

    @property
    def prior(self) -> FittedPrior:
        """The fitted state (immutable): see [`FittedPrior`][eaip_torch.engine.FittedPrior]."""
        self._require_fitted()
        return self._prior

    @property
    def is_fitted(self) -> bool:
        return self._prior is not None

    @property
    def n_dofs(self) -> int:
        return int(self.loc.numel())

    @property
    def length(self) -> int:
        """T, the common length of the time-aligned demonstrations."""
        return int(self.reference.shape[0])

    def _require_fitted(self) -> None:
        if not self.is_fitted:
            raise RuntimeError(f"{type(self).__name__} is not fitted: call fit(demos) first")
        if not self._stamp_holds(self._stamp):
            self._take_up_edits()

    def _stamped(self) -> list[tuple[str, torch.Tensor]]:
        """(name, tensor) of the model's fitted state (every buffer of `FITTED_STATE`,
        `ENV_STATE` and what fit chose), and its DMP's basis: an edit of any is taken up as a
        load takes it, so that what predicts is what ``save`` writes."""
        own = self._buffers
        out = [(k, own[k]) for k in _STAMPED if k in own]
        return out + [(f"dmp.{k}", v) for k, v in self.dmp._buffers.items()]

    def _buffer_stamp(self) -> tuple:
        """What the fitted state is built from, as it is now: the tensors, their versions and
        the versions' sum (None for inference tensors, which keep no version). Taking it
        clears the mark an assignment to a buffer leaves (see ``__setattr__``)."""
        self.__dict__["_replaced"] = False
        held = tuple(t for _, t in self._stamped())
        try:
            versions = tuple(map(_VERSION, held))
        except RuntimeError:
            return held, None, None
        return held, versions, sum(versions)

    def _stamp_holds(self, stamp) -> bool:
        """Whether the fitted state is still that of the buffers: none assigned since
        (``__setattr__`` marks it) and none edited in place (an edit bumps its tensor's
        version, and versions only grow, so their sum tells). One C-level pass."""
        if stamp is None:
            return True
        if self._replaced:
            return False
        try:
            return stamp[2] is None or sum(map(_VERSION, stamp[0])) == stamp[2]
        except RuntimeError:  # an inference tensor since
            return False

    def _take_up_edits(self) -> None:
        """Rebuild the fitted state from buffers edited in place (or replaced) since it was
        built, checked as a load checks them: what predicts is what ``save`` writes."""
        with _FIT_LOCK:
            stamp = self._stamp
            if self._stamp_holds(stamp):  # a fit or load took the lock first
                return
            old, versions = stamp[0], stamp[1] or (None,) * len(stamp[0])
            changed = [
                k
                for (k, a), b, v in zip(self._stamped(), old, versions, strict=False)
                if a is not b or (v is not None and _version(a) != v)
            ]
            where = (
                f"{type(self).__name__} (buffer(s) {changed} changed in place since the fit or "
                "load)"
            )
            check_model_state(self, self.state_dict(), where)
            prior = self._prior_of_buffers()
            if prior is not None:  # (the likelihood is not a buffer: checked at fit and load)
                check_prior(prior, int(self.demo_theta.shape[0]), where, env=False)
            self._noise_selection = None
            self._prior, self._stamp = prior, self._buffer_stamp()

    def _require_predictable(self) -> None:
        """Fitted, and (EaIP) with a fitted likelihood: what a prediction needs."""
        self._require_fitted()

    # --- what predictions keep -------------------------------------------------------------
    @property
    def prediction_strategy(self):
        """What predictions keep between calls: a `KeptTables`
        (the default; its ``max_bytes`` bounds the memory, its ``nbytes`` says what is kept
        now) or a `PerCall` (nothing kept). On a fitted model it is the one in use, the fitted
        state's (``model.prior.strategy``). Setting it swaps in a fitted state with a fresh,
        empty strategy of that kind."""
        prior = self._prior
        return self._strategy if prior is None else prior.strategy

    @prediction_strategy.setter
    def prediction_strategy(self, strategy) -> None:
        if not isinstance(strategy, PerCall):
            raise TypeError(
                "prediction_strategy must be an eaip_torch.strategy.PerCall or KeptTables, got "
                f"{type(strategy).__name__}"
            )
        with _FIT_LOCK:
            self._strategy = strategy
            if self._prior is not None:
                self._prior = self._prior.replace(strategy=strategy)

    @property
    def keep_tables(self) -> bool:
        """Whether predictions keep what depends on (T', t*) alone between calls (default
        True). False forms everything per call; the numbers agree to rounding."""
        return isinstance(self._strategy, KeptTables)

    @keep_tables.setter
    def keep_tables(self, value: bool) -> None:
        if not isinstance(value, bool):
            raise TypeError(f"keep_tables must be a bool, got {value!r}")
        if value != self.keep_tables:
            self.prediction_strategy = KeptTables() if value else PerCall()

    def clear_cache(self) -> None:
        """Free what predictions keep between calls (see `eaip_torch.strategy`): the
        fitted state is swapped for one with an empty strategy, e.g. to time a cold start or
        to free the memory. Predictions already returned keep their own."""
        with _FIT_LOCK:
            if self._prior is not None:
                self._prior = self._prior.replace()

    def prepare(self, n_observed, *, batch: bool = False) -> InteractionPrimitive:
        """Form, before a real-time loop starts, every table that predictions from T'
        observed frames keep, for every t* in 2 ... T, so that no call in the loop pays for a
        first use. ``n_observed``: T' or a sequence of them (at most 8); ``batch=True`` also
        forms the maps of the batched candidate search. Returns the model. Where nothing is
        kept (``obs_space="forcing"``, ``keep_tables=False``, tables that carry gradients or do
        not fit the strategy's budget), it does nothing."""
        self._require_predictable()
        many = isinstance(n_observed, list | tuple | range)
        lengths = list(n_observed) if many else [n_observed]  # check_int names a bad one
        lengths = [check_int(v, "n_observed", minimum=3) for v in lengths]
        limit = getattr(self._strategy, "max_lengths", 8)
        if len(lengths) > limit:
            raise ValueError(f"n_observed names {len(lengths)} lengths; at most {limit} are kept")
        prior = self._prior
        engine.prepare_tables(prior, lengths, batch)
        return self

    # --- fitting (eqs 6-8, 15-16) -----------------------------------------------------------
    def _check_demos(self, demos) -> torch.Tensor:
        # the fit is closed form: its state is the demonstrations' values, never a graph
        y = check_finite(as_tensor(demos, "demos"), "demos").detach()
        check_rank(y, "demos", (3,), "(S, T, N)")
        s, t, n = y.shape
        if s < 2:
            raise ValueError(
                f"demos must hold at least 2 demonstrations, got shape {tuple(y.shape)}"
            )
        need = max(10, self.dmp.n_basis // 2)  # 10, or half the basis functions (rounded down)
        if t < need:
            raise ValueError(
                f"demos must have at least {need} frames (10, and n_basis={self.dmp.n_basis} // 2),"
                f" got shape {tuple(y.shape)}"
            )
        if max(self.observed_dofs) >= n:
            raise ValueError(
                f"observed_dofs {list(self.observed_dofs)} do not fit demos with N={n} DoFs "
                f"(shape {tuple(y.shape)})"
            )
        return y

    def fit(self, demos, env=None, lengths=None) -> InteractionPrimitive:
        """Fit the prior over theta to demonstrations.

        Args:
            demos: (S, T, N) time-aligned demonstrations (S >= 2), all DoFs, human and robot.
            env: (S, k) environment parameters; required by the EaIP, ignored by the IP.
            lengths: optional (S,) raw frame counts of the demonstrations before they were
                resampled to T, at the frame rate of the observations. It sets the expected
                rate used by the phase prior; by default the demos are taken at that rate.

        The new fitted state is formed whole, then swapped in with one assignment: a
        prediction running meanwhile in another thread uses the old state or the new one.
        """
        y = self._check_demos(demos)
        s, t, n = y.shape
        rate = torch.tensor(1.0, dtype=torch.float64)
        if lengths is not None:
            lens = check_finite(as_tensor(lengths, "lengths"), "lengths").detach()
            if lens.shape != (s,) or bool((lens < 3).any()):
                raise ValueError(f"lengths must have shape ({s},) with values >= 3, got {lens}")
            rate = torch.tensor(t / float(lens.mean()), dtype=torch.float64)
            rate_prior = _rate_prior(lens.to(torch.float64), t)
        else:
            rate_prior = torch.empty(0, dtype=torch.float64)
        # a DoF constant over every demonstration keeps a unit scale instead of dividing by 0
        loc, scale = standardisation(y, (0, 1), "demos", "DoF")
        z = (y - loc) / scale
        # eq 4 per demonstration, a chunk of them at a time (bounded temporaries for large S)
        chunk = max(1, 2**24 // (t * n))
        theta = torch.cat([self.dmp.fit(z[i : i + chunk]) for i in range(0, s, chunk)])
        theta = theta.reshape(s, -1)  # (S, d)
        # the first frame's velocity depends on the first window only (Savitzky-Golay's, or
        # the three frames of the one-sided difference): the same number from those frames
        win = self.dmp.savgol_window or default_savgol_window(t)
        head = min(t, win if self.dmp.derivative == "savgol" else 3)
        v0 = derivatives(z[:, :head], 1.0 / (t - 1), self.dmp.derivative, win)[0][:, 0]
        phi_t = self.dmp.basis_tilde(self.dmp.canonical(self.dmp.time_grid(t)))
        th = theta.reshape(s, n, -1)
        fs = torch.stack(  # the spread of each DoF's forcing values, one DoF at a time
            [(th[:, i] @ phi_t.T).std(unbiased=False) for i in range(n)]
        )
        c_spec = self._config["cov_reg"]
        c0 = 0.0 if c_spec == AUTO else float(c_spec)  # "auto": 0 until the search
        fitted = {
            "loc": loc,
            "scale": scale,
            **prior_moments(theta, z, v0, c0, self._config.get("max_rank")),
            "demo_theta": theta,
            "forcing_scale": torch.where(fs > 1e-12, fs, torch.ones_like(fs)),
            "rate": rate,
            "rate_prior": rate_prior,
            "demo_range": torch.stack([y.amin((0, 1)), y.amax((0, 1))]),
            "demo_still_reach": idle.demo_still_reach(z[..., list(self.observed_dofs)]),
            "dmp_gains": torch.tensor(
                [self.dmp.alpha_y, self.dmp.beta_y, self.dmp.tau], dtype=torch.float64
            ),
        }
        # the environment is fitted first, on a copy: if it fails, the model keeps its state
        env_part = self._environment()
        if env_part is not None:
            env_part = env_part.refit(theta, env)
        raw = torch.full((s,), float(t)) if lengths is None else lens.to(torch.float64)
        spec = self._selection_spec(env_part)
        base = self._prior_kwargs(fitted, env_part)
        selection, c = select_for_fit(spec, base, env_part, theta, z, v0, raw, c0)
        if c != c0:  # cov_reg="auto" chose a shrinkage: the final prior's factor uses it
            fitted.update(prior_moments(theta, z, v0, c, spec.max_rank))
        chosen = {}
        if c_spec == AUTO:
            chosen["cov_reg_selected"] = torch.tensor(c, dtype=torch.float64)
            curve = selection.curves.get("cov_reg") if selection is not None else None
            if curve is not None:
                chosen["cov_reg_curve"] = torch.stack(curve).to(torch.float64)
        if selection is not None:
            chosen.update(selection_buffers(spec, selection))
            if "env_noise_var" in selection.chosen:
                lik = env_part.likelihood
                lik.noise_var = torch.full_like(lik.noise_var, selection.env_noise_var)
        prior = self._make_prior(
            fitted, env_part, chosen.get("noise_selected"), chosen.get("correlation_selected")
        )
        # what a load would refuse is refused here, before the swap: a noise variance below
        # the floor its precision can be factored at (the frames' or e*'s) fails in every
        # prediction otherwise
        check_prior(prior, s, f"{type(self).__name__}.fit")
        with _FIT_LOCK:
            for name, value in fitted.items():
                setattr(self, name, value)
            for name in _SELECTION_BUFFERS + _COV_REG_BUFFERS + _CORRELATION_BUFFERS:
                setattr(self, name, chosen.get(name, torch.empty(0, dtype=torch.float64)))
            self._noise_selection = selection
            if env_part is not None:  # the EaIP's buffers and likelihood
                for name, value in env_part.state_buffers().items():
                    setattr(self, name, value)
                self._modules["env_likelihood"] = env_part.likelihood
            self._prior = prior  # the swap
            self._stamp = self._buffer_stamp()
        if selection is not None and selection.n_folds == 0 and spec.any_auto:
            # (through EnvironmentAdaptiveIP.fit, one frame more to the caller's)
            level = 2 if type(self).fit is InteractionPrimitive.fit else 3
            warnings.warn(fallback_reason(spec, s, selection), UserWarning, stacklevel=level)
        return self

    def _selection_spec(self, env_part: EnvironmentPart | None) -> SelectionSpec:
        """What the settings ask of noise selection (`eaip_torch.noise.SelectionSpec`), with
        the environment part ``env_part`` (None for an IP)."""
        cfg = self._config
        return SelectionSpec(
            noise_var=cfg["noise_var"],
            frame_correlation=cfg.get("frame_correlation", 1.0),
            cov_reg=cfg["cov_reg"],
            search_env=env_part is not None and env_part.searches_noise,
            max_rank=cfg.get("max_rank"),
            env_iterations=cfg.get("env_iterations", 1),
        )

    # --- noise levels from the data (noise_var / env_noise_var = "auto") --------------------
    def _environment(self) -> EnvironmentPart | None:
        """The environment's part of the model as its buffers and likelihood hold it now: None
        for an IP (see `eaip_torch.environment.EnvironmentPart`)."""
        return None

    @property
    def noise_selection(self) -> NoiseSelection | None:
        """What ``fit`` chose for ``noise_var`` / ``env_noise_var`` = "auto" and the held-out
        objective's curves ([`NoiseSelection`][eaip_torch.noise.NoiseSelection]); None where both
        are fixed or the model is not fitted. Kept by save/load."""
        if self._noise_selection is None and self.noise_folds.numel() == 2:
            env = self._environment()
            self._noise_selection = selection_of_buffers(
                self, None if env is None else env.noise_value
            )
        return self._noise_selection

    def summary(self) -> dict:
        """A JSON-able description of the fitted model: sizes, the noise levels in effect and
        how they were chosen (``noise_selection``, with the held-out objective's curves; its
        ``fallback`` says why, where "auto" had too few demonstrations to choose and kept its
        fallback values, else None)."""
        self._require_fitted()
        p = self._prior
        sel = self.noise_selection
        out = {
            "class": type(self).__name__,
            "n_demos": int(self.demo_theta.shape[0]),
            "n_dofs": self.n_dofs,
            "length": self.length,
            "observed_dofs": list(self.observed_dofs),
            "obs_space": self.obs_space,
            "rank": p.rank,
            "noise_var": float(p.noise_var),
            "noise_var_spec": self._config["noise_var"],
            "frame_correlation": float(p.frame_correlation),
            "frame_correlation_spec": self._config.get("frame_correlation", 1.0),
            "cov_reg": float(self.cov_reg),
            "cov_reg_spec": self._config["cov_reg"],
        }
        env = self._environment()
        if env is not None:
            out["env_noise_var"] = env.noise_value
            out["env_noise_var_spec"] = env.likelihood.config.get("noise_var", "own")
        out["noise_selection"] = None if sel is None else sel.as_dict()
        if sel is not None:
            # "auto" with too few demonstrations keeps fallback values: say so, and why
            spec = self._selection_spec(env)
            fell_back = sel.n_folds == 0 and spec.any_auto
            s = int(self.demo_theta.shape[0])
            out["noise_selection"]["fallback"] = (
                fallback_reason(spec, s, sel) if fell_back else None
            )
        return out

    def _prior_kwargs(self, fitted: dict, env_part: EnvironmentPart | None) -> dict:
        cfg = self._config
        kw = {
            "dmp": self.dmp,
            "observed_dofs": self.observed_dofs,
            "obs_space": cfg["obs_space"],
            "noise_var": cfg["noise_var"],
            "phase_features": cfg["phase_features"],
            "phase_normalize": cfg["phase_normalize"],
            "phase_rate_weight": cfg["phase_rate_weight"],
            "phase_refine": cfg["phase_refine"],
            "phase_candidates": cfg["phase_candidates"],
            "loc": fitted["loc"],
            "scale": fitted["scale"],
            "theta_mean": fitted["theta_mean"],
            "theta_factor": fitted["theta_factor"],
            "n_sample": int(fitted["n_sample"]),
            "reference": fitted["reference"],
            "start_mean": fitted["start_mean"],
            "start_vel_mean": fitted["start_vel_mean"],
            "forcing_scale": fitted["forcing_scale"],
            "rate": float(fitted["rate"]),
            "rate_prior": fitted.get("rate_prior"),
            "still_reach": fitted.get("demo_still_reach"),
            "phase_search": cfg.get("phase_search", "auto"),
            "from_present": cfg.get("from_present", True),
            # "auto" before a choice, and states of versions without it: independent frames
            "frame_correlation": correlation_value(cfg.get("frame_correlation", 1.0)),
            "strategy": self._strategy,
        }
        if env_part is not None:  # the EaIP's e* term (eqs 17-19)
            kw.update(env_part.prior_kwargs(cfg["env_iterations"]))
        return kw

    def _make_prior(
        self, fitted: dict, env_part, noise_selected=None, correlation_selected=None
    ) -> FittedPrior:
        kw = self._prior_kwargs(fitted, env_part)
        if noise_selected is not None:
            kw["noise_var"] = float(noise_selected)
        if correlation_selected is not None:
            kw["frame_correlation"] = float(correlation_selected)
        # the prior's own copies: an in-place edit of a buffer never reaches a prior, nor a
        # prediction, already made (the model rebuilds its prior from the edited buffers)
        kw = {k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in kw.items()}
        kw["input_range"] = self._input_range(
            fitted.get("demo_range"), fitted["loc"], fitted["scale"]
        )
        return build_prior(**kw)

    def _input_range(self, demo_range, loc, scale) -> InputRange | None:
        """The plausibility check of inputs against the demonstrations' range (None where the
        range is unknown)."""
        if demo_range is None or demo_range.numel() == 0:
            return None
        rng = demo_range.detach().cpu().double().numpy()
        return InputRange(
            rng[0],
            rng[1],
            loc.detach().cpu().double().numpy(),
            scale.detach().cpu().double().numpy(),
            margin=self._config.get("plausible_range", PLAUSIBLE_RANGE),
            strict=self._config.get("strict_inputs", False),
            warned=self._warned_inputs,
        )

    def _fitted_buffers(self) -> dict:
        return {k: getattr(self, k) for k in FITTED_STATE}

    def _rebuild_prior(self) -> None:
        """The fitted state from the buffers (after a load or a move)."""
        self._prior = self._prior_of_buffers()
        self._stamp = self._buffer_stamp()

    def _prior_of_buffers(self) -> FittedPrior | None:
        if self.theta_mean.numel() == 0:
            return None
        chosen = self.noise_selected if self.noise_selected.numel() == 1 else None
        kappa = self.correlation_selected if self.correlation_selected.numel() == 1 else None
        return self._make_prior(self._fitted_buffers(), self._environment(), chosen, kappa)

    def _demo_range_of_buffers(self) -> torch.Tensor:
        """(2, N) for a state of a version that did not record the demonstrations' range: the
        range of the rollouts of their parameters (demo_theta) from the mean start, and of
        the mean demonstration (reference), in original units."""
        th, n, t = self.demo_theta, self.loc.numel(), self.reference.shape[0]
        p0, p1, rpos = self.dmp.rollout_operator(t, dtype=th.dtype)
        roll = torch.einsum("tm,snm->stn", rpos.to(th), th.reshape(th.shape[0], n, -1))
        roll = (
            roll + p0.to(th)[:, None] * self.start_mean + p1.to(th)[:, None] * self.start_vel_mean
        )
        z = torch.cat([roll.reshape(-1, n), self.reference])
        return torch.stack([z.amin(0), z.amax(0)]) * self.scale + self.loc

    def _apply(self, fn, *args, **kwargs):
        # .to(), .cuda(), .double(), ...: a new fitted state on the new device/dtype. What no
        # fitted state can run in is refused before any tensor moves (a half-moved model
        # predicts nothing): the conversion is tried on a probe first
        probe = fn(torch.zeros((), dtype=torch.float64))
        if isinstance(probe, torch.Tensor):
            if probe.dtype in (torch.float16, torch.bfloat16):
                raise TypeError(
                    f"{type(self).__name__} runs in float64 (the default) or float32, not "
                    f"{probe.dtype}: the phase search's distances and the Cholesky solves "
                    "need one of them"
                )
            if probe.device.type == "meta":
                raise ValueError(
                    f"{type(self).__name__} cannot move to the meta device: its fitted state "
                    "is formed from its buffers' values, which meta tensors do not hold"
                )
        out = super()._apply(fn, *args, **kwargs)
        with _FIT_LOCK:
            if getattr(self, "_prior", None) is not None:
                self._rebuild_prior()
        return out

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """As ``nn.Module.load_state_dict``; a fitted state is checked first as
        [`load`][eaip_torch.primitives.InteractionPrimitive.load] checks a file's (a ValueError
        names what is wrong), and states of earlier versions are migrated."""
        where = self.__dict__.pop("_load_where", "load_state_dict")
        sd = dict(state_dict)
        if "theta_factor" in sd and "n_sample" not in sd and "demo_theta" in sd:
            # a file of an earlier version: its factor had one column per demonstration
            sd["n_sample"] = torch.tensor(int(sd["demo_theta"].shape[0]))
            sd["dropped_variance"] = torch.tensor(0.0, dtype=torch.float64)
        # files of versions before noise_var="auto" (and cov_reg="auto")
        for name in _SELECTION_BUFFERS + _COV_REG_BUFFERS + _CORRELATION_BUFFERS:
            sd.setdefault(name, torch.empty(0, dtype=torch.float64))
        # files of versions before the phase prior: none (a flat prior over t*)
        sd.setdefault("rate_prior", torch.empty(0, dtype=torch.float64))
        mu = sd.get("theta_mean")
        if isinstance(mu, torch.Tensor) and mu.numel():  # a fitted state (not an unfitted one)
            # files of versions that did not record the demonstrations' range (rebuilt below)
            # or the DMP's gains (then not checked)
            for name in ("demo_range", "dmp_gains"):
                sd.setdefault(name, torch.empty(0, dtype=torch.float64))
            # files of versions before the idle start: measured against the mean instead
            sd.setdefault("demo_still_reach", torch.empty(0, dtype=torch.float64))
            check_model_state(self, sd, where)
        with _FIT_LOCK:
            # what a load that fails its checks restores
            env = self._environment()
            # (the buffers the load writes into in place, the noise search's, as copies)
            fitted = set(self._fitted_buffers())
            bufs = {n: b if n in fitted else b.clone() for n, b in self._buffers.items()}
            kept = (bufs, None if env is None else env.likelihood, self._prior)
            kept += (self._stamp, self._noise_selection)
            # the loaded tensors are new ones: the fitted state in use is never written to
            for name in fitted:
                self._buffers[name] = torch.empty(0, dtype=self._buffers[name].dtype)
            if env is not None:  # (the EaIP's: its likelihood is loaded into a copy)
                self._modules["env_likelihood"] = copy.deepcopy(env.likelihood)
                for name in env.state_buffers():
                    self._buffers[name] = torch.empty(0, dtype=torch.float64)
            self._noise_selection = None
            try:
                # torch copies every tensor before it reports missing or unexpected keys: a
                # refusal of either restores the model too
                out = super().load_state_dict(sd, strict=strict, assign=assign)
                if self.theta_mean.numel() and self.demo_range.numel() == 0:
                    self._buffers["demo_range"] = self._demo_range_of_buffers()
                prior = self._prior_of_buffers()
                if prior is not None:
                    check_prior(prior, int(self.demo_theta.shape[0]), where)
            except (ValueError, RuntimeError):
                self._buffers.update(kept[0])  # the model as it was before the load
                if kept[1] is not None:
                    self._modules["env_likelihood"] = kept[1]
                self._prior, self._stamp, self._noise_selection = kept[2:]
                raise
            self._prior, self._stamp = prior, self._buffer_stamp()
        return out

    # --- prediction (eqs 5, 9-14, 17-19) ----------------------------------------------------
    def _check_observed(self, observed, prior: FittedPrior) -> tuple[torch.Tensor, bool]:
        return check_observed(observed, prior.loc.dtype, prior.observed_dofs, prior.input_range)

    def standardise_observed(self, observed, prior: FittedPrior | None = None):
        """(standardised frames (B, T', n), squeeze) of ``observed`` (T', n) or (B, T', n),
        in any memory layout (Fortran-ordered arrays, transposed or strided views): the frames
        are C-contiguous from here on, whatever layout came in."""
        prior = self.prior if prior is None else prior
        obs, squeeze = self._check_observed(observed, prior)
        return ((obs - prior.obs_loc) / prior.obs_scale).contiguous(), squeeze

    def predict(self, observed, env=None, start=None, t_star=None, robot=None) -> Prediction:
        """Predict every DoF's full-horizon trajectory from a short observation of the partner.

        Args:
            observed: (T', n) or (B, T', n) frames of ``observed_dofs`` in original units.
            env: (k,) or (B, k) environment parameters e* (EaIP only; ignored by the IP); a
                number where k = 1.
            start: optional (N,) or (B, N) start positions of all DoFs; by default the observed
                DoFs start at their first observed frame and the others at the demonstrations'
                mean start.
            t_star: optional known phase, an int or (B,) ints in 2 ... T: the reference frame
                of the last observed frame (the first is on frame 1). By default it is
                estimated (see ``phase_search``).
            robot: optional (N - n,) or (B, N - n) measured positions of the robot's DoFs (those
                not observed, in index order) at the last observed frame, in original units:
                their predicted future then continues from there (see ``from_present``).

        ``observed``, ``start`` and ``robot`` far outside the demonstrations' range warn, or
        are refused, as ``plausible_range`` and ``strict_inputs`` say (the message names the
        DoF).
        """
        # the state read once, whole (a fit or load in another thread holds the lock while it
        # swaps the state in): the whole prediction uses it
        return self._prediction(observed, env, start, t_star, robot)

    def _prediction(self, observed, env, start, t_star, robot, idle_start=True) -> Prediction:
        """`predict`, with or without looking for an idle start (`_predict`'s ``idle_start``)."""
        with _FIT_LOCK:
            self._require_predictable()
            prior = self._prior
            demo_env = self._buffers["demo_env"] if self.uses_env else None
        env = env if self.uses_env else None
        pred = _predict(prior, observed, env, start, t_star, robot, idle_start=idle_start)
        if self.uses_env:
            warn_env_range(self, env, demo=demo_env)  # once per model, far outside
        return pred

    # --- saving -----------------------------------------------------------------------------
    def save(self, path) -> None:
        """Write the state_dict and the constructor config to ``path``, atomically."""
        self._require_fitted()
        check_model_state(self, self.state_dict(), f"{type(self).__name__}.save")
        payload = {
            "format": FORMAT,
            "class": type(self).__name__,
            "config": self.config,
            "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()},
        }
        buf = io.BytesIO()
        torch.save(payload, buf)
        write_atomic(path, buf.getvalue())

    @classmethod
    def load(cls, path) -> InteractionPrimitive:
        """Read a model written by [`save`][eaip_torch.primitives.InteractionPrimitive.save], with
        ``torch.load(weights_only=True)``.

        A file that carries pickled objects is refused, never executed; its likelihood class
        must be registered ([`register_likelihood`][eaip_torch.environment.register_likelihood]),
        nothing is imported. A bad file (truncated, tampered, non-finite or inconsistent state) is a
        ValueError that names it. The model comes back in float64."""
        payload = read_model_file(path, FORMAT)
        kind = {c.__name__: c for c in (InteractionPrimitive, EnvironmentAdaptiveIP)}
        name = payload.get("class")
        if name not in kind or not issubclass(kind[name], cls):
            raise ValueError(f"{path} holds a {name!r}, which is not a {cls.__name__}")
        return build_checked(kind[name], payload, path)

    @classmethod
    def from_config(cls, config: dict) -> InteractionPrimitive:
        """An unfitted model of the settings ``config`` (what
        [`config`][eaip_torch.primitives.InteractionPrimitive.config] returns; an EaIP's
        likelihood from its spec, registered classes only): e.g. a fresh copy to fit on other
        demonstrations, or to load a ``state_dict`` into."""
        return cls(**config)


def _resolve_likelihood(spec: dict) -> EnvironmentLikelihood:
    return resolve_likelihood(spec)  # registered classes only: a name is never imported


class EnvironmentAdaptiveIP(InteractionPrimitive):
    """An EaIP (eqs 15-19): an IP that also conditions on environment parameters e*.

    Args:
        env_likelihood: p(e | theta) as an
            [`EnvironmentLikelihood`][eaip_torch.environment.EnvironmentLikelihood]; by default the
            paper's linear regression (eq 16),
            [`LinearEnvironmentLikelihood`][eaip_torch.environment.LinearEnvironmentLikelihood].
        env_noise_var: sigma_e^2 of the default linear likelihood, relative to each env
            dimension's variance: ``"auto"`` (the default) chooses it at ``fit`` with sigma^2
            by the held-out objective of [`eaip_torch.noise`][eaip_torch.noise]; ``"loo"`` (or None)
            is the regression's leave-one-out residual (the default before "auto"); or a float. A
            likelihood passed as ``env_likelihood`` keeps its own sigma_e^2.
        env_ridge: ridge of the default linear likelihood.
        env_iterations: linearisations of h per prediction. 1: once, at the prior mean (EKF
            style; exact for a linear h); n > 1: n - 1 more at the current posterior mean of
            theta (iterated EKF / Gauss-Newton), for a nonlinear h such as
            [`MLPEnvironmentLikelihood`][eaip_torch.environment.MLPEnvironmentLikelihood].
        **kwargs: every other argument is that of
            [`InteractionPrimitive`][eaip_torch.primitives.InteractionPrimitive].

    The EaIP is the IP plus one more evidence term, e* (`environment`).
    ``env_iterations`` may be set on a fitted model (it is saved); assigning a new
    ``env_likelihood`` (fitted) swaps in a fitted state that uses it.
    """

    uses_env = True

    env_iterations = _Hyperparameter(
        "env_iterations", lambda v: check_int(v, "env_iterations", minimum=1)
    )

    def __init__(
        self,
        observed_dofs: Sequence[int],
        env_likelihood: EnvironmentLikelihood | None = None,
        env_noise_var: float | str | None = AUTO,
        env_ridge: float = 1e-2,
        env_iterations: int = 1,
        **kwargs,
    ) -> None:
        super().__init__(observed_dofs, **kwargs)
        self._config["env_iterations"] = check_int(env_iterations, "env_iterations", minimum=1)
        if env_likelihood is None:
            # checked here, so that a message names the EaIP's arguments, not the likelihood's
            check_positive(env_ridge, "env_ridge")
            if isinstance(env_noise_var, str):
                if env_noise_var not in ("loo", AUTO):
                    raise ValueError(
                        f"env_noise_var must be 'auto', 'loo' or a float > 0, got {env_noise_var!r}"
                    )
            elif env_noise_var is not None:
                check_positive(env_noise_var, "env_noise_var")
            env_likelihood = LinearEnvironmentLikelihood(ridge=env_ridge, noise_var=env_noise_var)
        if not isinstance(env_likelihood, EnvironmentLikelihood):
            raise TypeError(
                "env_likelihood must be an eaip_torch.environment.EnvironmentLikelihood, got "
                f"{type(env_likelihood).__name__}"
            )
        self.env_likelihood = env_likelihood
        for name in ENV_STATE:  # the environment's fitted state (see ENV_STATE)
            self.register_buffer(name, torch.empty(0, dtype=torch.float64))

    def __setattr__(self, name, value):
        if name == "env_likelihood" and not isinstance(value, EnvironmentLikelihood):
            raise TypeError(
                "env_likelihood must be an eaip_torch.environment.EnvironmentLikelihood, got "
                f"{type(value).__name__}"
            )
        super().__setattr__(name, value)
        if name == "env_likelihood" and getattr(self, "_prior", None) is not None:
            with _FIT_LOCK:
                self._prior = self._prior.replace(env_likelihood=value)

    @property
    def config(self) -> dict:
        cfg = super().config
        lik = self.env_likelihood
        cfg["env_likelihood"] = {
            "_target_": f"{type(lik).__module__}.{type(lik).__qualname__}",
            **lik.config,
        }
        return cfg

    @classmethod
    def from_config(cls, config: dict) -> EnvironmentAdaptiveIP:
        config = dict(config)
        spec = config.pop("env_likelihood", None)
        lik = _resolve_likelihood(spec) if spec else None
        return cls(env_likelihood=lik, **config)

    @property
    def env_dim(self) -> int:
        return int(self.env_loc.numel())

    def fit(self, demos, env=None, lengths=None) -> EnvironmentAdaptiveIP:
        """As [`InteractionPrimitive.fit`][eaip_torch.primitives.InteractionPrimitive.fit]; ``env``
        (S, k) is required (eq 15)."""
        if env is None:
            raise ValueError("env is required by EnvironmentAdaptiveIP.fit: shape (S, k)")
        s = self._check_demos(demos).shape[0]
        e = check_finite(as_tensor(env, "env"), "env").detach().clone()  # its own copy
        if e.dim() not in (1, 2) or e.shape[0] != s or (e.dim() == 2 and e.shape[1] == 0):
            raise ValueError(
                f"env must have shape ({s}, k) with k >= 1 for {s} demos, got {tuple(e.shape)}"
            )
        return super().fit(demos, env=e, lengths=lengths)

    def _environment(self) -> EnvironmentPart:
        return EnvironmentPart(
            self._modules["env_likelihood"], self.env_loc, self.env_scale, self.demo_env
        )

    def fold_likelihood(self, keep) -> EnvironmentLikelihood:
        """The environment likelihood with which a cross-validation fold of the fit (the
        held-out objective behind ``noise_var`` / ``env_noise_var`` = "auto", see
        [`eaip_torch.noise`][eaip_torch.noise]) conditions the demonstrations it holds out on
        their e: the default linear regression refitted, on a copy, on the demonstrations
        ``keep`` alone (in the fit's standardised units of e), so that no fold's e* term has
        seen the demonstrations it is scored on; any other likelihood as fitted on all of them
        (a training per fold would cost too much). The model's own likelihood is unchanged.

        ``keep``: a (S,) bool mask over the fitted demonstrations or a sequence of distinct
        indices 0 ... S-1, at least 2 of them."""
        self._require_predictable()
        s = int(self.demo_theta.shape[0])
        want = f"a bool mask of shape ({s},) or distinct indices 0 ... {s - 1}"
        try:
            k = keep if torch.is_tensor(keep) else torch.as_tensor(keep)
        except (TypeError, ValueError, RuntimeError):
            raise TypeError(f"keep must be {want}, got {type(keep).__name__}") from None
        if k.dtype == torch.bool:
            if tuple(k.shape) != (s,):
                raise ValueError(f"keep must be {want}, got a mask of shape {tuple(k.shape)}")
            k = torch.nonzero(k).reshape(-1)
        elif k.is_floating_point() or k.is_complex():
            raise TypeError(f"keep must be {want}, got a {k.dtype} tensor")
        elif k.dim() != 1 or (k.numel() and (int(k.min()) < 0 or int(k.max()) >= s)):
            raise ValueError(f"keep must be {want}, got {k.tolist()}")
        elif k.unique().numel() != k.numel():
            raise ValueError(f"keep must be {want}, got repeated indices {k.tolist()}")
        if k.numel() < 2:
            raise ValueError(
                f"keep must keep at least 2 of the {s} demonstrations, got {k.numel()}"
            )
        return self._environment().fold(self.demo_theta, k).likelihood

    def _require_predictable(self) -> None:
        super()._require_predictable()
        # a likelihood assigned after the fit and not fitted yet (fit fits a copy of it)
        nv = getattr(self.env_likelihood, "noise_var", None)
        k = self.demo_env.shape[-1]
        if not torch.is_tensor(nv) or tuple(nv.shape) != (k,):
            got = tuple(nv.shape) if torch.is_tensor(nv) else type(nv).__name__
            raise RuntimeError(
                f"env_likelihood is not fitted (its noise_var is {got}, not ({k},) for the {k} "
                "environment parameters): fit it on the demonstrations' theta and e, or call "
                "fit(demos, env) again, which fits a copy of it"
            )

    def _linearize(self, at: torch.Tensor):
        """h(at) and its Jacobian from the likelihood, shapes checked (the fitted state's)."""
        return self.prior.linearize(at)
