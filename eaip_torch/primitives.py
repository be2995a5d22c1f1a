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
  (see :meth:`eaip_torch.dmp.DMP.rollout_operator`), so observed positions are used directly,
  with no derivatives of noisy data.

The EaIP (eqs 15-19) adds the environment e* as further observation rows from a pluggable
likelihood p(e | theta) (:mod:`eaip_torch.environment`).

Units: every DoF is standardised internally (its mean and standard deviation over the
demonstrations), and ``noise_var`` is relative to that scale: to a DoF's variance in position
space, and to the variance of its forcing values in forcing space. The same defaults therefore
work on pixels, metres or radians. Everything a user sees is in the original units.

Conditioning uses the factor form (:func:`eaip_torch.gaussian.condition_latent`): an r x r
Cholesky with r = S (or S + the number of regularised parameters), exact when Sigma is rank
deficient, and the posterior stays a factor that is cheap to sample.
"""

from __future__ import annotations

import io
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch.nn.functional import embedding_bag

from ._buffers import ResizableBuffers
from ._checks import (
    as_tensor,
    build_checked,
    check_batch,
    check_finite,
    check_int,
    check_model_state,
    check_positive,
    check_posterior,
    check_rank,
    check_start,
    read_model_file,
    warn_env_range,
)
from ._io import write_atomic
from ._kept import KeptTables, keeping
from .dmp import DMP, derivatives
from .environment import EnvironmentLikelihood, LinearEnvironmentLikelihood, resolve_likelihood
from .gaussian import (
    GaussianPosterior,
    _condition_information,
    _latent_evidence,
    _latent_information,
    latent_factor,
)
from .phase import PHASE_FEATURES, PhaseEstimate, _features, _open_end_phase

OBS_SPACES = ("position", "forcing")
FORMAT = "eaip_torch.model/1"


def _lerp_rows(table: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Linear interpolation of table (N, T, *rest) along T at fractional indices idx (..., K).

    Returns (..., K, N, *rest)."""
    t = table.shape[1]
    lo = idx.floor().long().clamp(0, t - 2)
    frac = (idx - lo.to(idx.dtype)).clamp(0, 1)
    a = table[:, lo]  # (N, ..., K, *rest)
    b = table[:, lo + 1]
    extra = table.dim() - 2
    f = frac.reshape(*frac.shape, *([1] * extra)).unsqueeze(0)
    out = a + (b - a) * f
    return out.movedim(0, idx.dim())


def _cat(parts: list[torch.Tensor]) -> torch.Tensor:
    return parts[0] if len(parts) == 1 else torch.cat(parts)


@dataclass
class Prediction:
    """The result of :meth:`InteractionPrimitive.predict`.

    ``mean`` (..., T, N) is the full-horizon trajectory of every DoF in original units;
    ``phase`` (...,) is x* of eq 5 and ``t_star`` (...,) the matched reference frames. ``std``,
    ``posterior`` and :meth:`sample` are computed on demand.
    """

    mean: torch.Tensor
    phase: torch.Tensor
    t_star: torch.Tensor
    _model: InteractionPrimitive
    _z_mean: torch.Tensor
    _chol: torch.Tensor
    _squeeze: bool
    # (T', token) where _chol is the kept factor of t* (see InteractionPrimitive._std_table),
    # and the model's table generation then: a refit, load, move or clear_cache since makes
    # the band come from _chol instead
    _std_key: tuple | None = None
    _generation: int = -1
    _noise_var: float | None = None  # the model's noise_var when it predicted

    def _out(self, t: torch.Tensor) -> torch.Tensor:
        return t.squeeze(0) if self._squeeze else t

    @property
    def _z_factor(self) -> torch.Tensor:
        return latent_factor(self._chol)  # (B, r, r)

    @property
    def std(self) -> torch.Tensor:
        """Per-step predictive standard deviation (..., T, N): the posterior spread of the
        rollout plus the observation noise variance in position units.

        In the linear-Gaussian model the posterior covariance does not depend on the observed
        values, only on where the frames were placed (t*) and the noise: where the model kept
        the factors (position space, prior-mean e* rows), the band is one table row per t*,
        formed once and kept (see :meth:`InteractionPrimitive._std_table`)."""
        m = self._model
        if self._std_key is not None and self._generation == m._generation:
            n_obs, token = self._std_key
            t_star = self.t_star.reshape(-1)
            return self._out(m._std_table(n_obs, token, t_star, self._chol, self._noise_var))
        return self._out(m._std_band(self._chol, self._noise_var))

    @property
    def posterior(self) -> GaussianPosterior:
        """p(theta | observation[, e*]) in original units, theta = [w_1, g_1, ..., w_N, g_N]."""
        m = self._model
        mean = m.theta_mean + self._z_mean @ m.theta_factor.T
        factor = m.theta_factor @ self._z_factor
        s = m._theta_scale
        post = GaussianPosterior(mean * s + m._theta_shift, factor * s.unsqueeze(-1))
        if self._squeeze:
            post = GaussianPosterior(post.mean.squeeze(0), post.factor.squeeze(0))
        return post

    @property
    def theta(self) -> torch.Tensor:
        """Posterior mean of theta as (..., N, M + 1), ready for ``model.dmp.rollout``."""
        m = self._model
        return self.posterior.mean.reshape(*self.phase.shape, m.n_dofs, m.dmp.n_params)

    def sample(self, k: int = 1, generator: torch.Generator | None = None) -> torch.Tensor:
        """k trajectories drawn from the posterior predictive of the rollout, (k, ..., T, N)."""
        m = self._model
        check_int(k, "k", minimum=1)
        eps = torch.randn((k, *self._z_mean.shape), dtype=self._z_mean.dtype, generator=generator)
        z = torch.einsum("brq,kbq->kbr", self._z_factor, eps)
        dev = torch.einsum("ntr,kbr->kbtn", m._pos_F, z) * m.scale
        return self.mean.unsqueeze(0) + (dev.squeeze(1) if self._squeeze else dev)


class InteractionPrimitive(KeptTables, ResizableBuffers):
    """An Interaction Primitive over N DoFs, of which ``observed_dofs`` are the partner's.

    Args:
        observed_dofs: indices of the DoFs observed at run time (the human's).
        n_basis, alpha_y, beta_y, alpha_x, tau, width_scale, dmp_ridge, derivative, savgol_window:
            the DMP (see :class:`eaip_torch.dmp.DMP`).
        obs_space: ``"position"`` (default) or ``"forcing"`` (the paper's eqs 10-12).
        noise_var: observation noise sigma^2 of eq 10, relative to each DoF's scale.
        cov_reg: diagonal shrinkage of Sigma, as a fraction of each parameter's variance.
        phase_features, phase_normalize, phase_rate_weight: see
            :func:`eaip_torch.phase.estimate_phase`.
        phase_refine, phase_candidates: after DTW, try ``phase_candidates`` values of t*
            within +-``phase_refine`` (relative) of the DTW estimate and keep the one under
            which the observation (and e*) is most likely. 0 keeps the paper's DTW estimate.
    """

    uses_env = False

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
        noise_var: float = 1e-2,
        cov_reg: float = 0.0,
        phase_features: str = "displacement",
        phase_normalize: bool = True,
        phase_rate_weight: float = 0.0,
        phase_refine: float = 0.25,
        phase_candidates: int = 26,
    ) -> None:
        super().__init__()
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
        if obs_space not in OBS_SPACES:
            raise ValueError(f"obs_space must be one of {OBS_SPACES}, got {obs_space!r}")
        self.obs_space = obs_space
        self.noise_var = check_positive(noise_var, "noise_var")
        self.cov_reg = check_positive(cov_reg, "cov_reg", allow_zero=True)
        if phase_features not in PHASE_FEATURES:
            raise ValueError(
                f"phase_features must be one of {PHASE_FEATURES}, got {phase_features!r}"
            )
        self.phase_features = phase_features
        self.phase_normalize = bool(phase_normalize)
        self.phase_rate_weight = check_positive(
            phase_rate_weight, "phase_rate_weight", allow_zero=True
        )
        self.phase_refine = check_positive(phase_refine, "phase_refine", allow_zero=True)
        if self.phase_refine >= 1:
            raise ValueError(f"phase_refine must lie in [0, 1), got {phase_refine!r}")
        self.phase_candidates = check_int(phase_candidates, "phase_candidates", minimum=2)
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
            "noise_var": noise_var,
            "cov_reg": cov_reg,
            "phase_features": phase_features,
            "phase_normalize": phase_normalize,
            "phase_rate_weight": phase_rate_weight,
            "phase_refine": phase_refine,
            "phase_candidates": phase_candidates,
        }
        e = torch.empty(0, dtype=torch.float64)
        for name in (
            "loc",  # (N,) per-DoF mean over the demonstrations
            "scale",  # (N,) per-DoF standard deviation
            "theta_mean",  # (d,) mu of eq 8, standardised
            "theta_factor",  # (d, r) Sigma = F F^T (eq 8) [+ diagonal shrinkage]
            "demo_theta",  # (S, d) the demonstrations' parameters, standardised
            "reference",  # (T, N) mean time-aligned demonstration, standardised
            "start_mean",  # (N,) mean start position, standardised
            "start_vel_mean",  # (N,) mean start velocity, standardised, per unit time
            "forcing_scale",  # (N,) spread of the forcing-space observation per DoF
            "rate",  # () reference frames per observed frame
        ):
            self.register_buffer(name, e.clone())
        for name in (
            "_pos_F",
            "_pos_mu",
            "_frc_F",
            "_frc_mu",
            "_p0",
            "_p1",
            "_theta_scale",
            "_theta_shift",
            "_obs_pos_rows",
            "_obs_pos_aux",
            "_traj_F",
            "_traj_prior",
            "_obs_loc",
            "_obs_scale",
            "_ref_obs",
            "_mean_map",
            "_mean_const",
            "_mean_map_obs",
        ):
            self.register_buffer(name, e.clone(), persistent=False)
        # H F^T H F of the observed frames placed for a candidate t*, per observed length:
        # see :meth:`_position_grams`
        self._gram_cache: dict = {}
        # other constants derived from the fitted state (the candidate grid, the reference's
        # phase features, the e* rows at the prior mean, ...), cleared with the tables
        self._consts: dict = {}
        self._generation = 0  # counts clear_cache calls; see Prediction._generation

    # --- bookkeeping -----------------------------------------------------------------------
    @property
    def config(self) -> dict:
        """Constructor arguments: with the state_dict, enough to rebuild the model."""
        return dict(self._config)

    @property
    def is_fitted(self) -> bool:
        return self.theta_mean.numel() > 0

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

    # --- fitting (eqs 6-8, 15-16) -----------------------------------------------------------
    def _check_demos(self, demos) -> torch.Tensor:
        y = check_finite(as_tensor(demos, "demos"), "demos")
        check_rank(y, "demos", (3,), "(S, T, N)")
        s, t, n = y.shape
        if s < 2:
            raise ValueError(
                f"demos must hold at least 2 demonstrations, got shape {tuple(y.shape)}"
            )
        if t < max(10, self.dmp.n_basis // 2):
            raise ValueError(f"demos must have at least 10 frames, got shape {tuple(y.shape)}")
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
        """
        y = self._check_demos(demos)
        s, t, n = y.shape
        rate = torch.tensor(1.0, dtype=torch.float64)
        if lengths is not None:
            lens = check_finite(as_tensor(lengths, "lengths"), "lengths")
            if lens.shape != (s,) or bool((lens < 3).any()):
                raise ValueError(f"lengths must have shape ({s},) with values >= 3, got {lens}")
            rate = torch.tensor(t / float(lens.mean()), dtype=torch.float64)
        loc = y.mean(dim=(0, 1))
        scale = y.std(dim=(0, 1), unbiased=False)
        # a DoF constant over every demonstration keeps a unit scale instead of dividing by 0
        scale = torch.where(scale > 1e-12 * (1 + loc.abs()), scale, torch.ones_like(scale))
        z = (y - loc) / scale
        theta = self.dmp.fit(z).reshape(s, -1)  # (S, d)
        mu = theta.mean(0)
        factor = (theta - mu).T / math.sqrt(s)
        if self.cov_reg > 0:
            var = (factor**2).sum(1)
            keep = var > 0
            diag = torch.diag((self.cov_reg * var).sqrt())[:, keep]
            factor = torch.cat([factor, diag], dim=1)
        v0 = derivatives(z, 1.0 / (t - 1), self.dmp.derivative, self.dmp.savgol_window)[0]
        phi_t = self.dmp.basis_tilde(self.dmp.canonical(self.dmp.time_grid(t)))
        values = torch.einsum("tm,snm->snt", phi_t, theta.reshape(s, n, -1))
        fs = values.std(dim=(0, 2), unbiased=False)
        # the environment is fitted first: if it fails, the model keeps its previous state
        self._fit_env(theta, env)
        self.loc, self.scale = loc, scale
        self.theta_mean, self.theta_factor, self.demo_theta = mu, factor, theta
        self.reference = z.mean(0)
        self.start_mean = z[:, 0].mean(0)
        self.start_vel_mean = v0[:, 0].mean(0)
        self.rate = rate
        self.forcing_scale = torch.where(fs > 1e-12, fs, torch.ones_like(fs))
        self._build_tables()
        return self

    def _fit_env(self, theta: torch.Tensor, env) -> None:
        """The IP has no environment likelihood; the EaIP overrides this."""

    def _build_tables(self) -> None:
        """Precompute, per DoF and time step, the observation rows times the prior factor.

        Every prediction is then a gather from these tables and an r x r solve."""
        t, n, p = self.length, self.n_dofs, self.dmp.n_params
        p0, p1, rpos = self.dmp.rollout_operator(t, dtype=self.theta_mean.dtype)
        phi_t = self.dmp.basis_tilde(self.dmp.canonical(self.dmp.time_grid(t)))
        f = self.theta_factor.reshape(n, p, -1)
        mu = self.theta_mean.reshape(n, p)
        self._p0, self._p1 = p0, p1
        self._pos_F = torch.einsum("tm,nmr->ntr", rpos, f)
        self._pos_mu = torch.einsum("tm,nm->nt", rpos, mu)
        self._frc_F = torch.einsum("tm,nmr->ntr", phi_t, f)
        self._frc_mu = torch.einsum("tm,nm->nt", phi_t, mu)
        scale = self.scale.repeat_interleave(p)
        shift = torch.zeros(n, p, dtype=scale.dtype)
        shift[:, -1] = self.loc  # the goal is a position; the weights only scale
        self._theta_scale, self._theta_shift = scale, shift.reshape(-1)
        # the observed DoFs' position-space tables, one row per reference frame, so that the
        # rows of a frame placed between two reference frames are one weighted gather:
        # H F (T, n r), and [H mu + p1 v0 (n) | p0] (T, n + 1): the prior mean's response
        # with the mean start velocity's, and the response to the start position
        od = list(self.observed_dofs)
        self._obs_pos_rows = self._pos_F[od].transpose(0, 1).reshape(t, -1)
        prior = self._pos_mu[od].T + p1[:, None] * self.start_vel_mean[od]
        self._obs_pos_aux = torch.cat([prior, p0[:, None]], dim=1)
        # every DoF's rollout, time-major, for one matrix product per prediction: H F
        # (T N, r) and the prior mean's response with the mean start velocity's (T, N)
        self._traj_F = self._pos_F.transpose(0, 1).reshape(t * n, -1)
        self._traj_prior = self._pos_mu.T + p1[:, None] * self.start_vel_mean
        # the same in original units, for one product per prediction: mean (T N) =
        # [z_mean, y0] @ [(H F)^T; P0] + const, with P0[n, t N + n] = p0[t] scale[n] the
        # response to standardised start positions y0
        scale_tn = self.scale.repeat(t)
        p0_map = torch.zeros(n, t, n, dtype=scale_tn.dtype, device=scale_tn.device)
        p0_map[torch.arange(n), :, torch.arange(n)] = p0[None, :] * self.scale[:, None]
        traj_fs = self._traj_F * scale_tn[:, None]
        self._mean_map = torch.cat([traj_fs.T, p0_map.reshape(n, t * n)])
        self._mean_const = (self._traj_prior * self.scale + self.loc).reshape(-1)
        # with the default start (observed DoFs at their first frame, the others at the mean
        # start) only the observed DoFs' start varies: [z_mean, y0_obs, 1] @ map_obs
        r = self._traj_F.shape[-1]
        obs_rows = torch.tensor([r + d for d in od], dtype=torch.long)
        others = [d for d in range(n) if d not in set(od)]
        const_obs = (
            self._mean_const
            + self.start_mean[others]
            @ self._mean_map[torch.tensor([r + d for d in others], dtype=torch.long)]
        )
        # the constant as a last row, for a 1 appended to [z_mean, y0_obs]: one GEMM writes the
        # mean (a broadcast bias would first copy the constant over the whole (B, T N) output)
        self._mean_map_obs = torch.cat(
            [self._mean_map[:r], self._mean_map[obs_rows], const_obs.unsqueeze(0)]
        )
        self._obs_loc, self._obs_scale = self.loc[od], self.scale[od]
        self._ref_obs = self.reference[:, od]
        self.clear_cache()

    def _apply(self, fn, *args, **kwargs):
        # .to(), .cuda(), .double(), ...: the kept tables were formed on the old device/dtype
        out = super()._apply(fn, *args, **kwargs)
        self.clear_cache()
        return out

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        out = super().load_state_dict(state_dict, strict=strict, assign=assign)
        if self.is_fitted:
            self._build_tables()
        return out

    # --- prediction (eqs 5, 9-14, 17-19) ----------------------------------------------------
    def _check_observed(self, observed) -> tuple[torch.Tensor, bool]:
        obs = check_finite(as_tensor(observed, "observed", dtype=self.loc.dtype), "observed")
        n = len(self.observed_dofs)
        check_rank(obs, "observed", (2, 3), f"(T', {n}) or (B, T', {n})")
        check_batch(obs, "observed", f"(B, T', {n})")
        if obs.shape[-1] != n:
            raise ValueError(
                f"observed must have shape (T', {n}) or (B, T', {n}) for observed_dofs "
                f"{list(self.observed_dofs)}, got {tuple(obs.shape)}"
            )
        if obs.shape[-2] < 3:
            raise ValueError(f"observed must have at least 3 frames, got shape {tuple(obs.shape)}")
        squeeze = obs.dim() == 2
        return (obs.unsqueeze(0) if squeeze else obs), squeeze

    def _env_rows(self, env, batch: int):
        """Extra observation rows (B, k, r), residuals (B, k) and noise (k,), or None."""
        return None

    def _env_information(self, env, batch: int):
        """(env_info, token): the e* rows' latent information (lam (B, r, r), eta (B, r),
        quad (B,), logdet (B,), k) at the prior-mean linearisation, or None; ``token``
        identifies lam (the same for every e*), so what is derived from it can be kept."""
        return None, ("no env",)

    def _env_lam_token(self):
        """(the e* rows' whitened prior-mean information or None, token): see the EaIP's."""
        return None, ("no env",)

    def _rows_at(self, observed: torch.Tensor, t_star: torch.Tensor):
        """Observation rows of standardised frames (B, T', n) placed on reference frames
        1 ... t_star (B,): (rows (B, m, r) = H F, residual (B, m) = y - H mu - offset,
        noise (m,)), m = T' n rows ordered frame-major."""
        od = list(self.observed_dofs)
        b, n_obs, n = observed.shape
        span = (t_star - 1).to(observed.dtype)  # reference steps covered by the observation
        k = torch.arange(n_obs, dtype=observed.dtype, device=observed.device)
        idx = k * span.unsqueeze(-1) / (n_obs - 1)  # (B, T') fractional reference indices
        if self.obs_space == "position":
            return self._position_rows(observed, idx, observed[:, 0, :])
        t = self.length
        ds = (span / ((n_obs - 1) * (t - 1))).clamp_min(1e-12)  # normalised time per frame
        yd, ydd = derivatives(observed, 1.0, self.dmp.derivative, self.dmp.savgol_window)
        yd = yd / ds[:, None, None]
        ydd = ydd / ds[:, None, None] ** 2
        a, bb, tau = self.dmp.alpha_y, self.dmp.beta_y, self.dmp.tau
        fstar = ydd / tau**2 + a * bb * observed + a * yd / tau  # eq 11
        rows = _lerp_rows(self._frc_F[od], idx)
        mu = _lerp_rows(self._frc_mu[od], idx)
        resid = fstar - mu
        noise = self.noise_var * self.forcing_scale[od] ** 2
        r = rows.shape[-1]
        return rows.reshape(b, n_obs * n, r), resid.reshape(b, -1), noise.repeat(n_obs)

    def _interpolate_position_tables(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The observed DoFs' position rows and [H mu + p1 v0 | p0] at fractional reference
        indices ``idx`` (any shape), flattened to (idx.numel(), .): linear interpolation as a
        bag of two table rows weighted (1 - frac, frac), in one pass."""
        lo = idx.floor().long().clamp(0, self.length - 2)
        frac = (idx - lo.to(idx.dtype)).clamp(0, 1).reshape(-1, 1)
        lo = lo.reshape(-1, 1)
        pair = torch.cat([lo, lo + 1], dim=1)
        weight = torch.cat([1 - frac, frac], dim=1)
        rows = embedding_bag(pair, self._obs_pos_rows, mode="sum", per_sample_weights=weight)
        aux = embedding_bag(pair, self._obs_pos_aux, mode="sum", per_sample_weights=weight)
        return rows, aux

    def _position_rows(self, observed: torch.Tensor, idx: torch.Tensor, y0: torch.Tensor):
        """Position-space rows of standardised frames ``observed`` (..., K, n) placed at
        fractional reference indices ``idx`` (..., K) (0 ... T-1, linear between reference
        frames), for a movement that started at ``y0`` (..., n). Leading dimensions broadcast.

        Returns (rows (..., K n, r) = H F, residual (..., K n) = y - H mu - offset, noise
        (K n,)), rows frame-major; offset = p0 y0 + p1 v0 is the response to the start state
        (v0: the demonstrations' mean start velocity)."""
        n, r = len(self.observed_dofs), self._pos_F.shape[-1]
        rows, aux = self._interpolate_position_tables(idx)
        rows = rows.reshape(*idx.shape[:-1], idx.shape[-1] * n, r)
        aux = aux.reshape(*idx.shape, n + 1)
        prior, p0 = aux[..., :n], aux[..., n:]
        resid = (observed - prior - p0 * y0.unsqueeze(-2)).reshape(*rows.shape[:-1])
        noise = torch.full((rows.shape[-2],), self.noise_var, dtype=rows.dtype, device=rows.device)
        return rows, resid, noise

    def _position_rows_at_frame(self, frame: torch.Tensor, index: int, y0: torch.Tensor):
        """:meth:`_position_rows` of one standardised frame (n,) placed exactly on reference
        frame ``index`` (0 ... T-1): a plain gather, equal to the interpolating one since its
        weights are then (1, 0). Returns (rows (n, r), residual (n,))."""
        n = len(self.observed_dofs)
        aux = self._obs_pos_aux[index]
        rows = self._obs_pos_rows[index].view(n, -1)
        return rows, frame - aux[:n] - aux[n:] * y0

    def _position_information(self, observed: torch.Tensor, cand: torch.Tensor, need_lam=True):
        """:func:`eaip_torch.gaussian._latent_information` (lam (B, kk, r, r), eta (B, kk, r),
        quad (B, kk), logdet ()) and the row count m of the position rows of standardised
        frames (B, T', n) placed as :meth:`_rows_at` places them for each candidate t* in
        cand (B, kk). Where the Gram blocks are kept, lam is None unless ``need_lam``.

        The rows, and so lam, depend only on the candidate's value, not on the observation:
        for a batch they are formed once per distinct value (at most T - 1 of them however
        large B is), and only the residuals are per item."""
        b, kk = cand.shape
        n_obs, n = observed.shape[1], observed.shape[2]
        # every position row has the same variance: a 0-dim noise skips scaling the rows
        noise = torch.tensor(self.noise_var, dtype=observed.dtype, device=observed.device)
        k = torch.arange(n_obs, dtype=observed.dtype, device=observed.device)
        kept = self._gram_cache_ok()
        if b == 1 and kept:
            return self._position_information_one(observed, cand, need_lam)
        if kept and self._batch_maps_ok(observed):
            eta, quad, _ = self._position_information_batch(observed, cand)
            lam = (self._position_grams(n_obs, cand) / noise) if need_lam else None
            m = n_obs * n
            return lam, eta, quad, m * torch.log(noise), m
        if b == 1:
            idx = k * (cand - 1).unsqueeze(-1) / (n_obs - 1)  # (B, kk, T')
            rows, resid, _ = self._position_rows(observed.unsqueeze(1), idx, observed[:, :1])
            lam, eta, quad, logdet = _latent_information(rows, resid, noise)
            return lam, eta, quad, logdet, rows.shape[-2]
        uniq, inv = torch.unique(cand, return_inverse=True)  # (U,), (B, kk)
        u = uniq.shape[0]
        idx = k * (uniq - 1).unsqueeze(-1) / (n_obs - 1)  # (U, T')
        # the rows and the interpolated [H mu + p1 v0 | p0] of each distinct candidate, as
        # :meth:`_position_rows` forms them
        rows, aux = self._interpolate_position_tables(idx)
        r = rows.shape[-1] // n
        m = n_obs * n
        rows = rows.view(u, m, r)
        aux = aux.view(u, n_obs, n + 1)
        prior, p0 = aux[..., :n], aux[..., n:]
        resid = observed.unsqueeze(1) - prior[inv] - p0[inv] * observed[:, None, :1]
        resid = resid.reshape(b, kk, m)
        if kept:
            lam = (self._position_grams(n_obs, uniq) / noise)[inv] if need_lam else None
        else:
            lam = ((rows.transpose(-1, -2) @ rows) / noise)[inv]
        # eta: one product per distinct candidate, over the items that have it
        flat = inv.reshape(-1)
        order = flat.argsort()
        counts = torch.bincount(flat, minlength=u).tolist()
        parts = resid.reshape(-1, m)[order].split(counts)
        out = torch.cat([p @ rows[i] for i, p in enumerate(parts) if p.shape[0]])
        eta = torch.empty_like(out)
        eta[order] = out
        eta = eta.view(b, kk, r) / noise
        quad = (resid**2).sum(-1) / noise
        return lam, eta, quad, m * torch.log(noise), m

    def _candidate_information(
        self, observed: torch.Tensor, cand: torch.Tensor, env_info, token=None
    ):
        """The latent information of standardised frames (B, T', n) placed, as
        :meth:`_rows_at` places them, for each candidate t* in cand (B, kk): (ll, lam
        (B, kk, r, r), eta (B, kk, r), chol), see :func:`eaip_torch.gaussian._latent_information`.

        ll (B, kk) is log p(observation [, e*] | t* = cand), None for a single candidate; lam
        is None where the factors are kept (``token``);
        chol (B, kk, r, r) is the Cholesky factor of I + lam [+ the e* rows' lam], or None
        where it was not formed. ``env_info`` is the e* rows' (lam, eta, quad, logdet, m), the
        same for every candidate, so it is added as r x r information rather than as rows;
        ``token`` (see :meth:`_env_information`) lets the factors be kept across calls."""
        b, kk = cand.shape
        kept = self._kept(token)
        if kept and b > 1 and self._batch_maps_ok(observed, env_info):
            return self._candidate_information_batch(observed, cand, env_info, token)
        if self.obs_space == "position":
            lam, eta, quad, logdet, m = self._position_information(observed, cand, not kept)
        else:
            rep = observed.repeat_interleave(kk, dim=0)
            rows, resid, noise = self._rows_at(rep, cand.reshape(-1).long())
            rows, resid = rows.reshape(b, kk, *rows.shape[1:]), resid.reshape(b, kk, -1)
            lam, eta, quad, logdet = _latent_information(rows, resid, noise)
            m = rows.shape[-2]
        if kk == 1:
            return None, lam, eta, None
        e_lam, eta_all, quad_all, logdet_all, m_all = self._add_env(env_info, eta, quad, logdet, m)
        if not kept:
            lam_all = lam if e_lam is None else lam + e_lam.unsqueeze(1)
            ll, chol = _latent_evidence(lam_all, eta_all, quad_all, logdet_all, m_all)
            return ll, lam, eta, chol
        chol, logdet_c = self._candidate_chols(
            observed.shape[1], cand, None if e_lam is None else e_lam[0], token
        )
        # the evidence as in _latent_evidence, with the factors kept
        u = torch.linalg.solve_triangular(chol, eta_all.unsqueeze(-1), upper=False)
        quad_all = quad_all - u.squeeze(-1).square().sum(-1)
        ll = -0.5 * (quad_all + logdet_c + logdet_all + m_all * math.log(2 * math.pi))
        return ll, lam, eta, chol

    @staticmethod
    def _add_env(env_info, eta, quad, logdet, m):
        """(e_lam or None, eta, quad, logdet, m) of candidates' information with the e*
        rows' added (the same for every candidate)."""
        if env_info is None:
            return None, eta, quad, logdet, m
        e_lam, e_eta, e_quad, e_logdet, e_m = env_info
        return (
            e_lam,
            eta + e_eta.unsqueeze(1),
            quad + e_quad.unsqueeze(1),
            logdet + e_logdet.unsqueeze(-1),
            m + e_m,
        )

    def _candidate_information_batch(self, observed, cand, env_info, token):
        """:meth:`_candidate_information` of a batch where the factors are kept: everything
        per candidate value (the maps, the factors, C^-1) is formed once per distinct value
        and applied to the items that have it, one GEMM each."""
        b, kk = cand.shape
        n_obs, n = observed.shape[1], observed.shape[2]
        noise = self.noise_var
        m = n_obs * n
        if kk == 1:
            eta = self._position_information_batch(observed, cand)[0]
            return None, None, eta, None
        e_lam = None if env_info is None else env_info[0][0]
        uniq, inv = torch.unique(cand.long(), return_inverse=True)
        _, logdet_u, cinv_u = self._candidate_chols(n_obs, uniq, e_lam, token, inverse=True)
        r = cinv_u.shape[-1]
        e_eta = (
            torch.zeros((b, r), dtype=observed.dtype, device=observed.device)
            if env_info is None
            else env_info[1]
        )
        eta, quad, q = self._position_information_batch(observed, cand, (e_eta, cinv_u))
        _, _, quad_all, logdet_all, m_all = self._add_env(
            env_info, eta, quad, m * math.log(noise), m
        )
        logdet_c = logdet_u.index_select(0, inv.reshape(-1)).view(b, kk)
        ll = -0.5 * (quad_all - q + logdet_c + logdet_all + m_all * math.log(2 * math.pi))
        return ll, None, eta, None

    def _candidates(self, t_dtw: torch.Tensor) -> torch.Tensor:
        """The candidate t* (B, kk) around the DTW estimates t_dtw (B,): ``phase_candidates``
        values spread over t_dtw (1 -/+ phase_refine), rounded and kept in 2 ... T."""
        key = (self.phase_refine, self.phase_candidates, t_dtw.dtype, t_dtw.device)
        grid = self._consts.get(key)
        if grid is None:
            with keeping():
                grid = self._consts[key] = torch.linspace(
                    1 - self.phase_refine,
                    1 + self.phase_refine,
                    self.phase_candidates,
                    dtype=t_dtw.dtype,
                    device=t_dtw.device,
                )
        return (t_dtw.unsqueeze(-1) * grid).round_().clamp_(2, self.length)

    def _phase_and_information(
        self, observed: torch.Tensor, env_info, information=True, token=None
    ):
        """Eq 5 by open-end DTW, then (``phase_refine > 0``) the t* that maximises the
        marginal likelihood of the observation (and e*) among candidates around it.

        Returns (PhaseEstimate, (lam (B, r, r), eta (B, r)) of the observed frames placed at
        that t*, or None without ``information``, chol): chol (B, r, r) is the Cholesky
        factor of I + lam [+ the e* rows' lam] where the candidate search formed it, else
        None. ``env_info`` as in :meth:`_candidate_information`."""
        # estimate_phase without its input checks: predict has checked the observation
        ref = self._ref_obs
        key = ("ref", self.phase_features, ref.dtype, ref.device)
        feat = self._consts.get(key)
        if feat is None:
            with keeping():
                feat = _features(ref, self.phase_features, ref.shape[0] - 1.0)
                self._consts[key] = feat
        pe = _open_end_phase(
            observed,
            ref,
            self.dmp.alpha_x,
            self.dmp.tau,
            self.phase_features,
            self.phase_normalize,
            float(self.rate),
            self.phase_rate_weight,
            ref_features=feat,
        )
        refine = self.phase_refine > 0
        if not (refine or information):
            return pe, None, None
        b, t = observed.shape[0], self.length
        t_dtw = pe.t_star.to(observed.dtype)
        cand = self._candidates(t_dtw) if refine else t_dtw.unsqueeze(-1)
        # the candidates' rows are (B, kk, T' n, r): a chunk of the batch at a time keeps them
        # near 32 MB however large B is. In position space a batch forms them once per
        # distinct candidate (at most T - 1), so where those fit, only the per-item r x r
        # blocks and residuals count
        n_obs, n, r = observed.shape[1], observed.shape[2], self._pos_F.shape[-1]
        kept = self._kept(token)
        if kept:  # only small per-(item, candidate) vectors: see _candidate_information_batch
            per_item = cand.shape[-1] * (4 * r + 2 * n + 8)
        elif self.obs_space == "position" and (t - 1) * n_obs * n * r <= 2**22:
            per_item = cand.shape[-1] * (r * r + 4 * n_obs * n)
        else:
            per_item = cand.shape[-1] * n_obs * n * r
        chunk = b if b * per_item <= 2**22 else max(1, 2**22 // per_item)
        picks, lams, etas, chols = [], [], [], []
        for i in range(0, b, chunk):
            sl = slice(i, i + chunk)
            ext = env_info
            if env_info is not None and chunk < b:
                ext = (*(x[sl] for x in env_info[:4]), env_info[4])
            ll, lam, eta, chol = self._candidate_information(observed[sl], cand[sl], ext, token)
            if ll is None:  # the single candidate
                pick = torch.zeros(eta.shape[0], dtype=torch.long, device=eta.device)
                sel = (slice(None), 0)
            elif ll.shape[0] == 1:  # one item: plain slicing is cheaper than a gather
                pick = ll.argmax(-1)
                sel = (slice(None), int(pick))
            else:
                pick = ll.argmax(-1)
                sel = (torch.arange(eta.shape[0], device=eta.device), pick)
            picks.append(pick)
            etas.append(eta[sel])
            lams.append(None if lam is None else lam[sel])
            chols.append(None if chol is None else chol[sel])
        chol = None if any(c is None for c in chols) else _cat(chols)
        if refine:
            if b == 1:
                best = cand[:, sel[1]].long()
            else:
                best = cand.gather(1, _cat(picks).unsqueeze(-1)).squeeze(-1).long()
            phase = torch.exp(best.to(observed.dtype) * (-self.dmp.alpha_x * self.dmp.tau / t))
            pe = PhaseEstimate(t_star=best, phase=phase, cost=pe.cost)
        if chol is None and kept and information:
            e_lam = None if env_info is None else env_info[0][0]
            chol = self._candidate_chols(n_obs, pe.t_star, e_lam, token)[0]
        info = None
        if information:
            # lam is None where the factors were kept: chol then stands for it, and
            # :meth:`_chosen_lam` forms it if asked
            lam = None if any(x is None for x in lams) else _cat(lams)
            info = (lam, _cat(etas))
        return pe, info, chol

    def _chosen_lam(self, observed: torch.Tensor, t_star: torch.Tensor) -> torch.Tensor:
        """lam (B, r, r) of position rows of frames (B, T', n) placed for t* (B,)."""
        return self._position_grams(observed.shape[1], t_star) / self.noise_var

    def _estimate_phase(self, observed: torch.Tensor, extra) -> PhaseEstimate:
        """Eq 5 by open-end DTW, then (``phase_refine > 0``) the t* that maximises the
        marginal likelihood of the observation (and e*, ``extra`` = its rows) among candidates
        around it."""
        env_info = None
        if extra is not None and self.phase_refine > 0:
            env_info = (*_latent_information(*extra), extra[0].shape[-2])
        return self._phase_and_information(observed, env_info, information=False)[0]

    def predict(self, observed, env=None, start=None) -> Prediction:
        """Predict every DoF's full-horizon trajectory from a short observation of the partner.

        Args:
            observed: (T', n) or (B, T', n) frames of ``observed_dofs`` in original units.
            env: (k,) or (B, k) environment parameters e* (EaIP only; ignored by the IP).
            start: optional (N,) or (B, N) start positions of all DoFs; by default the observed
                DoFs start at their first observed frame and the others at the demonstrations'
                mean start.
        """
        self._require_fitted()
        obs, squeeze = self._check_observed(observed)
        b = obs.shape[0]
        z_obs = (obs - self._obs_loc) / self._obs_scale
        env_info, token = self._env_information(env, b)
        # eq 14 in information form: the observed frames' and the e* rows' information add;
        # the candidate search has already factored I + their lam for the t* it chose
        pe, (lam, eta), chol = self._phase_and_information(z_obs, env_info, token=token)
        if env_info is not None:
            eta_all = eta + env_info[1]
            if chol is None:
                z_mean, chol = _condition_information(lam + env_info[0], eta_all)
            else:
                z_mean = torch.cholesky_solve(eta_all.unsqueeze(-1), chol).squeeze(-1)
            # iterated linearisation of a nonlinear h (EaIP ``env_iterations`` > 1, Gauss-Newton):
            # relinearise the env rows at the posterior mean of theta, condition again
            for it in range(1, getattr(self, "env_iterations", 1)):
                if it == 1 and lam is None:
                    lam = self._chosen_lam(z_obs, pe.t_star)
                theta_hat = self.theta_mean + z_mean @ self.theta_factor.T
                e_lam, e_eta, _, _ = _latent_information(*self._env_rows(env, b, theta_hat))
                z_mean, chol = _condition_information(lam + e_lam, eta + e_eta)
        elif chol is None:
            z_mean, chol = _condition_information(lam, eta)
        else:
            z_mean = torch.cholesky_solve(eta.unsqueeze(-1), chol).squeeze(-1)
        check_posterior(z_mean, z_obs)  # never a silent NaN/inf: raise naming the cause
        if start is None:  # the observed DoFs start at their first frame, the others at the mean
            one = torch.ones((b, 1), dtype=z_mean.dtype, device=z_mean.device)
            zy = torch.cat([z_mean, z_obs[:, 0], one], dim=1)
            mean = (zy @ self._mean_map_obs).view(-1, self.length, self.n_dofs)
        else:
            mean = self._mean_trajectory(self._start_positions(z_obs[:, 0], start), z_mean)
        t_star, phase = pe.t_star, pe.phase
        # the band is a function of t* where chol is the kept factor (no relinearisation)
        relinearised = env_info is not None and getattr(self, "env_iterations", 1) > 1
        std_key = (obs.shape[1], token) if self._kept(token) and not relinearised else None
        if squeeze:
            mean, t_star, phase = mean.squeeze(0), t_star.squeeze(0), phase.squeeze(0)
        return Prediction(
            mean,
            phase,
            t_star,
            self,
            z_mean,
            chol,
            squeeze,
            std_key,
            self._generation,
            self.noise_var,
        )

    def _start_positions(self, first: torch.Tensor, start=None) -> torch.Tensor:
        """Standardised start positions (B, N) of every DoF: ``start`` (N,) or (B, N) in
        original units if given, else the observed DoFs' first frames ``first`` (B, n,
        standardised) and the demonstrations' mean start for the others."""
        b = first.shape[0]
        if start is None:
            y0 = self.start_mean.expand(b, -1).clone()
            y0[:, list(self.observed_dofs)] = first
            return y0
        st = check_finite(as_tensor(start, "start", dtype=first.dtype), "start")
        check_start(st, b, self.n_dofs)
        if st.shape[-1] != self.n_dofs or st.dim() > 2:
            raise ValueError(
                f"start must have shape ({self.n_dofs},) or (B, {self.n_dofs}), got "
                f"{tuple(st.shape)}"
            )
        return ((st - self.loc) / self.scale).expand(b, -1)

    def _mean_trajectory(self, y0: torch.Tensor, z_mean: torch.Tensor) -> torch.Tensor:
        """Full-horizon rollout mean (B, T, N) in original units from standardised start
        positions y0 (B, N) and the latent posterior mean z_mean (B, r)."""
        zy = torch.cat([z_mean, y0.expand(z_mean.shape[0], -1)], dim=1)
        return torch.addmm(self._mean_const, zy, self._mean_map).view(-1, self.length, self.n_dofs)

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
        """Read a model written by :meth:`save`, with ``torch.load(weights_only=True)``.

        A file that carries pickled objects is refused, never executed; its likelihood class
        must be registered (:func:`eaip_torch.register_likelihood`), nothing is imported. A
        bad file (truncated, tampered, non-finite or inconsistent state) is a ValueError that
        names it. The model comes back in float64."""
        payload = read_model_file(path, FORMAT)
        kind = {c.__name__: c for c in (InteractionPrimitive, EnvironmentAdaptiveIP)}
        name = payload.get("class")
        if name not in kind or not issubclass(kind[name], cls):
            raise ValueError(f"{path} holds a {name!r}, which is not a {cls.__name__}")
        return build_checked(kind[name], payload, path)

    @classmethod
    def _from_config(cls, config: dict) -> InteractionPrimitive:
        return cls(**config)


def _resolve_likelihood(spec: dict) -> EnvironmentLikelihood:
    return resolve_likelihood(spec)  # registered classes only: a name is never imported


class EnvironmentAdaptiveIP(InteractionPrimitive):
    """An EaIP (eqs 15-19): an IP that also conditions on environment parameters e*.

    Args:
        env_likelihood: p(e | theta) as an :class:`EnvironmentLikelihood`; by default the
            paper's linear regression (eq 16), :class:`LinearEnvironmentLikelihood`.
        env_noise_var: sigma_e^2 relative to each env dimension's variance; by default the
            likelihood estimates it (leave-one-out residuals for the linear one).
        env_ridge: ridge of the default linear likelihood.
        env_iterations: linearisations of h per prediction. 1: once, at the prior mean (EKF
            style; exact for a linear h); n > 1: n - 1 more at the current posterior mean of
            theta (iterated EKF / Gauss-Newton), for a nonlinear h such as
            :class:`eaip_torch.environment.MLPEnvironmentLikelihood`.
        Every other argument is that of :class:`InteractionPrimitive`.
    """

    uses_env = True

    def __init__(
        self,
        observed_dofs: Sequence[int],
        env_likelihood: EnvironmentLikelihood | None = None,
        env_noise_var: float | None = None,
        env_ridge: float = 1e-2,
        env_iterations: int = 1,
        **kwargs,
    ) -> None:
        super().__init__(observed_dofs, **kwargs)
        self.env_iterations = check_int(env_iterations, "env_iterations", minimum=1)
        if env_likelihood is None:
            env_likelihood = LinearEnvironmentLikelihood(ridge=env_ridge, noise_var=env_noise_var)
        if not isinstance(env_likelihood, EnvironmentLikelihood):
            raise TypeError(
                "env_likelihood must be an eaip_torch.environment.EnvironmentLikelihood, got "
                f"{type(env_likelihood).__name__}"
            )
        self.env_likelihood = env_likelihood
        self.register_buffer("env_loc", torch.empty(0, dtype=torch.float64))
        self.register_buffer("env_scale", torch.empty(0, dtype=torch.float64))
        self.register_buffer("demo_env", torch.empty(0, dtype=torch.float64))

    @property
    def config(self) -> dict:
        cfg = super().config
        lik = self.env_likelihood
        cfg["env_likelihood"] = {
            "_target_": f"{type(lik).__module__}.{type(lik).__qualname__}",
            **lik.config,
        }
        cfg["env_iterations"] = self.env_iterations
        return cfg

    @classmethod
    def _from_config(cls, config: dict) -> EnvironmentAdaptiveIP:
        config = dict(config)
        spec = config.pop("env_likelihood", None)
        lik = _resolve_likelihood(spec) if spec else None
        return cls(env_likelihood=lik, **config)

    @property
    def env_dim(self) -> int:
        return int(self.env_loc.numel())

    def fit(self, demos, env=None, lengths=None) -> EnvironmentAdaptiveIP:
        """As :meth:`InteractionPrimitive.fit`; ``env`` (S, k) is required (eq 15)."""
        if env is None:
            raise ValueError("env is required by EnvironmentAdaptiveIP.fit: shape (S, k)")
        s = self._check_demos(demos).shape[0]
        e = check_finite(as_tensor(env, "env"), "env")
        if e.dim() not in (1, 2) or e.shape[0] != s:
            raise ValueError(f"env must have shape ({s}, k) for {s} demos, got {tuple(e.shape)}")
        return super().fit(demos, env=e, lengths=lengths)

    def _fit_env(self, theta: torch.Tensor, env) -> None:
        s = theta.shape[0]
        e = check_finite(as_tensor(env, "env"), "env")
        if e.dim() == 1:
            e = e.unsqueeze(-1)
        if e.dim() != 2 or e.shape[0] != s:
            raise ValueError(f"env must have shape ({s}, k) for {s} demos, got {tuple(e.shape)}")
        loc = e.mean(0)
        scale = e.std(0, unbiased=False)
        scale = torch.where(scale > 1e-12 * (1 + loc.abs()), scale, torch.ones_like(scale))
        self.env_loc, self.env_scale, self.demo_env = loc, scale, e
        self.env_likelihood.fit(theta, (e - loc) / scale)

    def _env_rows(self, env, batch: int, theta0: torch.Tensor | None = None):
        """Env rows J F (B, k, r), residuals e* - h(theta0) + J (theta0 - mu) (B, k) and noise
        (k,), with h linearised at theta0 (B, d); by default at the prior mean mu."""
        if env is None:
            raise ValueError(
                f"env (e*) is required by EnvironmentAdaptiveIP.predict: shape ({self.env_dim},) "
                f"or (B, {self.env_dim})"
            )
        e = check_finite(as_tensor(env, "env", dtype=self.loc.dtype), "env")
        k = self.env_dim
        if (
            e.dim() == 0
            or e.shape[-1] != k
            or e.dim() > 2
            or (e.dim() == 2 and e.shape[0] != batch)
        ):
            raise ValueError(f"env must have shape ({k},) or ({batch}, {k}), got {tuple(e.shape)}")
        warn_env_range(self, e)  # once per model, beyond the training range by > its width
        ez = ((e - self.env_loc) / self.env_scale).expand(batch, k)
        if theta0 is None:
            h0, rows = self._env_prior()
            return rows.expand(batch, k, -1), ez - h0, self.env_likelihood.noise_var
        h0, jac = self._linearize(theta0)
        resid = ez - h0 + (jac @ (theta0 - self.theta_mean).unsqueeze(-1)).squeeze(-1)
        return jac @ self.theta_factor, resid, self.env_likelihood.noise_var

    def _env_lam_token(self):
        """((w (k, r), 1/sd (k,), lam (r, r), log det R), token) of the e* rows at the prior
        mean, whitened by their noise: what does not depend on e*, kept under ``token`` (None
        where it is not kept: a likelihood being trained)."""
        noise = self.env_likelihood.noise_var
        trainable = self._env_trainable()
        key = ("env info", tuple(noise.tolist()), self._env_key())
        hit = None if trainable else self._consts.get(key)
        if hit is not None:
            return hit, key

        def whitened():
            rows = self._env_prior()[1]
            isd = noise.rsqrt()
            w = rows * isd.unsqueeze(-1)  # whitened rows (k, r)
            return w, isd, w.T @ w, torch.log(noise).sum()

        if trainable:
            return whitened(), None
        with keeping():
            hit = self._keep_const(key, whitened())
        return hit, key

    def _env_information(self, env, batch: int):
        _, resid, noise = self._env_rows(env, batch)
        hit, token = self._env_lam_token()
        w, isd, lam, logdet = hit
        wr = resid * isd  # (B, k)
        r = lam.shape[-1]
        info = (
            lam.expand(batch, r, r),
            wr @ w,
            wr.square().sum(-1),
            logdet.expand(batch),
            int(noise.shape[0]),
        )
        return info, token

    def _linearize(self, at: torch.Tensor):
        """h(at) and its Jacobian J from the likelihood, shapes checked."""
        k, d = self.env_dim, self.theta_mean.shape[0]
        h0, jac = self.env_likelihood.linearize(at)  # exact for a linear h
        if h0.shape[-1:] != (k,) or jac.shape[-2:] != (k, d):
            raise ValueError(
                f"env_likelihood.linearize must return h0 (..., {k}) and J (..., {k}, {d}), got "
                f"{tuple(h0.shape)} and {tuple(jac.shape)}"
            )
        return h0, jac

    def _env_key(self) -> tuple:
        """What the e* rows at the prior mean depend on besides the fitted model: the
        likelihood object and its tensors (which in-place edits, loads and refits change)."""
        lik = self.env_likelihood
        tensors = itertools.chain(lik.parameters(), lik.buffers())
        return (id(lik), tuple((id(x), x.data_ptr(), x._version) for x in tensors))

    def _env_trainable(self) -> bool:
        """Whether the likelihood is being trained (a parameter or buffer of it needs
        gradients): its rows must then carry them, so they are formed per call, not kept."""
        lik = self.env_likelihood
        return torch.is_grad_enabled() and any(
            x.requires_grad for x in itertools.chain(lik.parameters(), lik.buffers())
        )

    def _keep_const(self, key: tuple, value):
        """Keep ``value`` under ``key`` in the model's constants, dropping the entries of the
        same kind (key[0]) kept for earlier states of the likelihood."""
        for k in [k for k in self._consts if isinstance(k, tuple) and k[0] == key[0]]:
            del self._consts[k]
        self._consts[key] = value
        return value

    def _env_prior(self):
        """(h(mu) (k,), J F (k, r)): the e* rows linearised at the prior mean, which every
        prediction uses first. Formed once per state of the likelihood (see :meth:`_env_key`)
        and kept until :meth:`clear_cache` (fit, load, moves), unless the likelihood is being
        trained (then formed per call, with gradients)."""
        if self._env_trainable():
            h0, jac = self._linearize(self.theta_mean)
            return h0, jac @ self.theta_factor
        key = ("env_prior", self._env_key())
        hit = self._consts.get(key)
        if hit is None:
            with keeping():
                h0, jac = self._linearize(self.theta_mean)
                hit = self._keep_const(key, (h0, jac @ self.theta_factor))
        return hit
