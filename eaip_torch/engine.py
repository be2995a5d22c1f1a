"""The fitted state as a value, and the maths of prediction as functions of it.

``InteractionPrimitive.fit`` produces one [`FittedPrior`][eaip_torch.engine.FittedPrior]: the prior
over theta (mean, factor, the standardisation), the DMP operators and the tables derived from them,
the hyperparameters that change predictions, and (EaIP) the environment likelihood. It is never
modified after construction; a refit, a new noise variance or a move to another dtype builds a new
one and the model swaps it in with one assignment, so a prediction running meanwhile sees the old
state or the new one, never a mixture, and a [`Prediction`][eaip_torch.primitives.Prediction] keeps
the state it came from.

What predictions keep between calls (the tables that depend on (T', t*) alone) is not here:
it is the prior's prediction strategy (`eaip_torch.strategy`), a separate object and a memo
only. Each quantity of (T', t*) is one function here (`grams`, `candidate_chols`,
`candidate_set`, `band`, ...) that asks the memo for it under its key and forms it where the
memo keeps none; the candidate search (`candidate_information`) calls them.

The pipeline of one prediction, `predict`:

1. eq 5: open-end DTW of the observation against the reference (`FittedPrior.dtw`);
2. (``phase_refine > 0``) the t* among candidates around the DTW estimate under which the
   frames (and e*) are most likely: each candidate's
   [`Information`][eaip_torch.evidence.Information] plus the e* term's, through `log_evidence`;
3. eq 14 from the chosen t*'s information plus e*'s: `conditioned` (which also
   relinearises a nonlinear likelihood, ``env_iterations`` > 1);
4. the mean rollout `FittedPrior.mean_trajectory`; the band on demand
   (`FittedPrior.std_band`; for a batch of 8 or more, through a table of the rollout rows'
   products of pairs where it takes at most ``STD_PAIRS_BYTES``, 256 MB, else directly: the
   same numbers to rounding).
"""

from __future__ import annotations

import itertools
import math

import torch
from torch.nn.functional import embedding_bag

from . import evidence as ev
from . import present as pr
from . import strategy as strategies
from ._checks import _FAR, as_tensor, check_finite, check_start, finite_tensor
from ._grid import even_grid
from .dmp import derivatives
from .environment import memo_key
from .gaussian import latent_factor, std_from_variance
from .phase import PhaseEstimate, _features, _open_end_phase
from .strategy import PerCall

OBS_SPACES = ("position", "forcing")
# what FittedPrior.replace may change without rebuilding the tables
_LIGHT = {
    "strategy",
    "noise_var",
    "frame_correlation",
    "phase_features",
    "phase_normalize",
    "phase_rate_weight",
    "phase_refine",
    "phase_candidates",
    "env_iterations",
    "env_likelihood",
    "env_noise_override",
    "phase_search",
    "from_present",
    "input_range",
}

# from this batch size on, the std band takes the products-of-pairs route
_STD_PAIRS_MIN_BATCH = 8
# the memory budget (bytes) of the band's products-of-pairs table (T N r (r + 1) / 2 float64,
# formed for batches of _STD_PAIRS_MIN_BATCH or more); a larger table is never formed and
# the band takes the direct route: the same numbers to rounding. Public: lower it (set
# eaip_torch.engine.STD_PAIRS_BYTES) where memory is tight
STD_PAIRS_BYTES = 256 * 2**20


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


def sample_factor(theta: torch.Tensor) -> torch.Tensor:
    """An exact factor F (d, min(S - 1, d)) of the sample covariance (eq 8, divided by S) of
    theta (S, d): F F^T = (Theta - mu)^T (Theta - mu) / S.

    The centred rows X = (Theta - mu) / sqrt(S) sum to zero, so their span has at most S - 1
    dimensions: for S - 1 <= d, F = X^T Q with Q (S, S - 1) an orthonormal basis of the
    complement of the ones vector (Q Q^T = I - 1 1^T / S, and X^T 1 = 0); for S - 1 > d, the
    square factor R^T of a QR decomposition X = Q R. Either way no column is lost and the
    latent dimension is min(S - 1, d)."""
    s, d = theta.shape
    x = (theta - theta.mean(0)) / math.sqrt(s)
    if s - 1 <= d:
        # Householder basis of the complement of 1 / sqrt(S): the last S - 1 columns of the
        # Q of a QR of [1 | I]; exact to rounding for any S
        ones = torch.ones((s, 1), dtype=theta.dtype, device=theta.device) / math.sqrt(s)
        q, _ = torch.linalg.qr(
            torch.cat([ones, torch.eye(s, dtype=theta.dtype, device=theta.device)], 1),
            mode="reduced",
        )
        return x.T @ q[:, 1:s]
    _, r = torch.linalg.qr(x, mode="r")
    return r.T.contiguous()


def truncate_factor(factor: torch.Tensor, max_rank: int | None):
    """(factor, dropped): the leading ``max_rank`` principal components of F F^T and the
    fraction of the total variance (trace) that the others held. None keeps F as it is."""
    if max_rank is None or max_rank >= factor.shape[1]:
        return factor, 0.0
    u, sv, _ = torch.linalg.svd(factor, full_matrices=False)
    total = float(sv.square().sum())
    kept = u[:, :max_rank] * sv[:max_rank]
    dropped = 0.0 if total == 0 else float(sv[max_rank:].square().sum()) / total
    return kept, dropped


def prior_moments(theta, z, v0, cov_reg: float, max_rank: int | None = None) -> dict:
    """The prior's part that depends on which demonstrations are used: mu and F of eq 8
    (exact, with min(S - 1, d) columns, at most ``max_rank`` (`truncate_factor`), plus the
    ``cov_reg`` shrinkage: that fraction of each parameter's variance on the diagonal), the
    reference and the mean start state, from theta (S, d), standardised demos z (S, T, N) and
    their start velocities v0 (S, N). Keys: ``theta_mean``, ``theta_factor``, ``reference``,
    ``start_mean``, ``start_vel_mean``, ``n_sample`` (the factor's sample columns) and
    ``dropped_variance`` (the share of the variance ``max_rank`` left out)."""
    mu = theta.mean(0)
    # Sigma = F F^T exactly, with min(S - 1, d) columns (a square factor for S > d)
    factor, dropped = truncate_factor(sample_factor(theta), max_rank)
    n_sample = factor.shape[1]
    if cov_reg > 0:
        var = (theta - mu).square().mean(0)
        keep = var > 0
        diag = torch.diag((cov_reg * var).sqrt())[:, keep]
        factor = torch.cat([factor, diag], dim=1)
    return {
        "theta_mean": mu,
        "theta_factor": factor,
        "reference": z.mean(0),
        "start_mean": z[:, 0].mean(0),
        "start_vel_mean": v0.mean(0),
        "n_sample": torch.tensor(n_sample),
        "dropped_variance": torch.tensor(dropped, dtype=torch.float64),
    }


def moment_arguments(moments: dict) -> dict:
    """The keyword arguments of `build_prior` that `prior_moments` gives."""
    keys = ("theta_mean", "theta_factor", "reference", "start_mean", "start_vel_mean")
    return {**{k: moments[k] for k in keys}, "n_sample": int(moments["n_sample"])}


def _set_derived(state: dict) -> None:
    """The sizes and noise-derived values of a prior's ``state`` (its attribute dict), read on
    every prediction: attributes, not properties (see `FittedPrior`)."""
    state["length"] = int(state["reference"].shape[0])
    state["n_dofs"] = int(state["loc"].numel())
    state["rank"] = int(state["theta_factor"].shape[-1])
    kappa = float(state["frame_correlation"])
    # a kappa outside [1, 1e6] (a tampered checkpoint) is refused naming frame_correlation by
    # the state's checks, which run after the prior is built: no rho until then
    state["frame_rho"] = ev.ar1_rho(kappa) if 1.0 <= kappa <= 1e6 else math.nan
    state["noise_key"] = (state["noise_var"], state["frame_correlation"])
    # the predictive band's noise is sigma^2 scale^2 per DoF, in its units; none for a DoF
    # constant over every demonstration (its unit scale stands for no spread: the model
    # knows its one value, whatever units it is given in)
    scale2 = state["scale"].square()
    rng = state.get("input_range")
    if rng is not None and bool(rng.constant.any()):
        const = torch.as_tensor(rng.constant, device=scale2.device)
        scale2 = torch.where(const, torch.zeros_like(scale2), scale2)
    state["band_noise_scale2"] = scale2
    # the least any demonstration has moved from its start by each reference frame (T,),
    # which a partner's idle start is measured against (eaip_torch.idle); for a state of a
    # version that did not record it, the demonstrations' mean's
    reach = state.get("still_reach")
    if reach is None or reach.numel() == 0:
        ref = state["reference"][:, list(state["observed_dofs"])]
        reach = (ref - ref[:1]).square().sum(-1).cummax(0).values
    state["still_reach"] = reach.to(state["reference"].dtype).contiguous()


class FittedPrior:
    """The fitted state of an IP or EaIP, immutable: see the module docstring.

    Built by `build_prior` (``build_arguments`` gives its arguments); ``replace`` gives a copy
    with other hyperparameters or another strategy. Attributes (standardised units unless said):

    * ``length`` T, ``n_dofs`` N, ``rank`` r (ints), ``frame_rho`` and ``noise_key`` (see
      `_set_derived`);
    * ``loc``, ``scale`` (N,): each DoF's mean and spread (original units);
    * ``theta_mean`` (d,), ``theta_factor`` (d, r): mu and F of eq 8, Sigma = F F^T, with
      r = min(S - 1, d) (``n_sample`` columns) plus the regularised columns;
    * ``reference`` (T, N), ``start_mean``, ``start_vel_mean`` (N,), ``forcing_scale`` (N,),
      ``rate``: what the phase and the observation rows need;
    * the DMP rollout operator (``p0``, ``p1``) and the tables H F / H mu of every DoF and
      step (``position_factor``, ``position_mean``, ``forcing_factor``, ``forcing_mean``,
      ``mean_map``, ...): the rollout's response to the latent z (F) and to the prior mean
      (mu), in position and in forcing space; ``observed_position_table`` and
      ``observed_offset_table``, the observed DoFs' rows and offsets per reference frame
      (see `interpolate_position_tables`);
    * the hyperparameters: ``noise_var``, ``phase_*``, ``obs_space``, ``observed_dofs``,
      ``env_iterations`` and the environment part (``env_likelihood``, ``env_loc``,
      ``env_scale``, ``env_noise_override``);
    * ``strategy``: what predictions keep between calls (`eaip_torch.strategy`);
    * ``input_range``: the demonstrations' range per DoF and what an input far outside it
      meets (`InputRange`; None where unknown).
    """

    _frozen = False

    def __setattr__(self, name, value):
        if self._frozen:
            raise AttributeError(
                f"FittedPrior is immutable: {name!r} cannot be set (build a new one with replace())"
            )
        object.__setattr__(self, name, value)

    def replace(self, **changes) -> FittedPrior:
        """A new prior with ``changes`` (hyperparameters, ``strategy``, ``reg_scale``), the
        derived tables rebuilt where they depend on them, and a fresh strategy (nothing
        kept carries over)."""
        base = dict(self._base)
        base.update(changes)
        if not set(changes) <= _LIGHT:
            return build_prior(**base)
        # nothing the tables depend on changes: the tensors are shared (they are never
        # written), only the hyperparameters, the strategy and what the phase uses are new
        p = FittedPrior.__new__(FittedPrior)
        state = dict(self.__dict__)
        state.pop("_frozen", None)
        strategy = base["strategy"]
        base["strategy"] = None if strategy is None else strategy.fresh()
        state["_base"] = base
        for name in changes:
            if name != "strategy":
                state[name] = changes[name]
        state["strategy"] = self.strategy.fresh() if strategy is None else base["strategy"]
        _set_derived(state)
        dtype, device = self.reference.dtype, self.reference.device
        state["ref_features"] = _features(self.ref_obs, base["phase_features"], self.length - 1.0)
        state["cand_grid"] = even_grid(
            1 - base["phase_refine"],
            1 + base["phase_refine"],
            base["phase_candidates"],
            dtype=dtype,
            device=device,
        )
        p.__dict__.update(state)
        object.__setattr__(p, "_frozen", True)
        return p

    # --- sizes and what the noise settings imply: plain attributes, set when the prior is
    # built (`_set_derived`): ``length`` T, ``n_dofs`` N, ``rank`` r, ``frame_rho`` (the
    # lag-one correlation of the frames' AR(1) residual, `evidence.ar1_rho` of
    # ``frame_correlation``: 0 for eq 10's independent frames) and ``noise_key`` (what the
    # frames' information and the band depend on of the noise, for keys)

    def build_arguments(self) -> dict:
        """The keyword arguments of `build_prior` that give this prior (a new dict, with the
        changes ``replace`` made): ``build_prior(**p.build_arguments())`` builds it afresh,
        and ``build_prior(**{**p.build_arguments(), name: value})`` with one change, every
        table rebuilt (where ``replace`` shares those a change does not reach)."""
        return dict(self._base)

    def frames_logdet(self, n_obs: int, n: int) -> float:
        """log det of the AR(1) correlation of T' = ``n_obs`` frames of n DoFs, which the
        whitened rows' sigma^2 I leaves out: (T' - 1) n log(1 - rho^2) (0 for rho = 0)."""
        return ev.ar1_logdet(self.frame_rho, n_obs, n)

    @property
    def uses_env(self) -> bool:
        return self.env_likelihood is not None

    @property
    def env_dim(self) -> int:
        return 0 if self.env_loc is None else int(self.env_loc.numel())

    def env_noise(self) -> torch.Tensor:
        """sigma_e^2 (k,) of the e* rows, standardised: the likelihood's unless overridden."""
        if self.env_noise_override is not None:
            return self.env_noise_override.expand(self.env_dim)
        return self.env_likelihood.noise_var

    # --- placement of observed frames ---------------------------------------------------
    def placement_indices(self, n_obs: int, t_star: torch.Tensor) -> torch.Tensor:
        """Fractional reference indices (..., T') of T' frames placed on reference frames
        1 ... t* (...,): frame k at k (t* - 1) / (T' - 1)."""
        dtype = self.reference.dtype
        k = torch.arange(n_obs, dtype=dtype, device=self.reference.device)
        return k * (t_star.to(dtype) - 1).unsqueeze(-1) / (n_obs - 1)

    def interpolate_position_tables(self, idx: torch.Tensor):
        """The observed DoFs' position rows and [H mu + p1 v0 | p0] at fractional reference
        indices ``idx`` (any shape), flattened to (idx.numel(), .): linear interpolation as a
        bag of two table rows weighted (1 - frac, frac), in one pass."""
        lo = idx.floor().long().clamp(0, self.length - 2)
        frac = (idx - lo.to(idx.dtype)).clamp(0, 1).reshape(-1, 1)
        lo = lo.reshape(-1, 1)
        pair = torch.cat([lo, lo + 1], dim=1)
        weight = torch.cat([1 - frac, frac], dim=1)
        rows = embedding_bag(
            pair, self.observed_position_table, mode="sum", per_sample_weights=weight
        )
        aux = embedding_bag(pair, self.observed_offset_table, mode="sum", per_sample_weights=weight)
        return rows, aux

    def position_noise(self, dtype=None, device=None) -> torch.Tensor:
        """The position rows' noise: one 0-dim variance shared by every row."""
        return torch.as_tensor(self.noise_var, dtype=dtype or self.reference.dtype, device=device)

    def position_rows(self, observed: torch.Tensor, idx: torch.Tensor, y0: torch.Tensor):
        """Position-space rows of standardised frames ``observed`` (..., K, n) placed at
        fractional reference indices ``idx`` (..., K) (0 ... T-1, linear between reference
        frames), for a movement that started at ``y0`` (..., n). Leading dimensions broadcast.

        Returns (rows (..., K n, r) = W H F, residual (..., K n) = W (y - H mu - offset),
        noise (0-dim, shared by every row)), rows frame-major; offset = p0 y0 + p1 v0 is the
        response to the start state (v0: the demonstrations' mean start velocity) and W the
        AR(1) whitening of the K frames (`whiten_frames`, the identity for kappa = 1; its log
        determinant is `frames_logdet`)."""
        n, r = len(self.observed_dofs), self.rank
        rows, aux = self.interpolate_position_tables(idx)
        rows = rows.reshape(*idx.shape, n, r)
        aux = aux.reshape(*idx.shape, n + 1)
        prior, p0 = aux[..., :n], aux[..., n:]
        resid = observed - prior - p0 * y0.unsqueeze(-2)
        rho = self.frame_rho
        rows = ev.whiten_frames(rows, rho, -3).reshape(*idx.shape[:-1], idx.shape[-1] * n, r)
        resid = ev.whiten_frames(resid, rho, -2).reshape(*rows.shape[:-1])
        return rows, resid, self.position_noise(rows.dtype, rows.device)

    def position_rows_at_frame(self, frame: torch.Tensor, index: int, y0: torch.Tensor):
        """`position_rows` of one standardised frame (n,) placed exactly on reference
        frame ``index`` (0 ... T-1): a plain gather, equal to the interpolating one since its
        weights are then (1, 0). Returns (rows (n, r), residual (n,), noise)."""
        n = len(self.observed_dofs)
        aux = self.observed_offset_table[index]
        rows = self.observed_position_table[index].reshape(n, -1)
        return rows, frame - aux[:n] - aux[n:] * y0, self.position_noise(rows.dtype, rows.device)

    def forcing_rows(self, observed: torch.Tensor, t_star: torch.Tensor):
        """Forcing-space rows (eqs 10-12) of standardised frames (B, T', n) placed on
        reference frames 1 ... t* (B,): (rows (B, T' n, r), residual (B, T' n), noise
        (T' n,)), rows frame-major."""
        od = list(self.observed_dofs)
        b, n_obs, n = observed.shape
        idx = self.placement_indices(n_obs, t_star)
        span = (t_star - 1).to(observed.dtype)
        ds = (span / ((n_obs - 1) * (self.length - 1))).clamp_min(1e-12)  # time per frame
        yd, ydd = derivatives(observed, 1.0, self.dmp.derivative, self.dmp.savgol_window)
        yd = yd / ds[:, None, None]
        ydd = ydd / ds[:, None, None] ** 2
        a, bb, tau = self.dmp.alpha_y, self.dmp.beta_y, self.dmp.tau
        fstar = ydd / tau**2 + a * bb * observed + a * yd / tau  # eq 11
        rows = _lerp_rows(self.forcing_factor[od], idx)
        mu = _lerp_rows(self.forcing_mean[od], idx)
        resid = fstar - mu
        noise = self.noise_var * self.forcing_scale[od] ** 2
        r = rows.shape[-1]
        rho = self.frame_rho  # the frames' AR(1) whitening (see position_rows)
        rows, resid = ev.whiten_frames(rows, rho, -3), ev.whiten_frames(resid, rho, -2)
        return rows.reshape(b, n_obs * n, r), resid.reshape(b, -1), noise.repeat(n_obs)

    def placement(self, n_obs: int, cand: torch.Tensor):
        """Where T' frames fall for each candidate t* in ``cand`` (C,): (lo (C, T') long,
        frac (C, T', 1), prior (C, T', n), p0 (C, T', 1), lo and lo + 1 repeated over the n
        DoFs (C, T', n), spans (C,) list), reference index lo + frac, prior + p0 y0 the prior
        mean's response there (see `position_rows`), spans[c] = lo[c, -1] + 2."""
        n, t = len(self.observed_dofs), self.length
        idx = self.placement_indices(n_obs, cand)
        lo = idx.floor().long().clamp(0, t - 2)
        frac = (idx - lo.to(idx.dtype)).clamp(0, 1).unsqueeze(-1)
        aux = self.observed_offset_table
        a_lo = aux[lo]
        a = a_lo + frac * (aux[lo + 1] - a_lo)
        prior, p0 = a[..., :n].contiguous(), a[..., n:].contiguous()
        at_lo = lo.unsqueeze(-1).expand(*lo.shape, n).contiguous()
        spans = (lo[:, -1] + 2).tolist()
        return lo, frac, prior, p0, at_lo, at_lo + 1, spans

    def position_grams(self, n_obs: int, cand: torch.Tensor) -> torch.Tensor:
        """(W H F)^T (W H F) (C, r, r), unscaled by the noise, of T' frames placed for each
        distinct candidate t* in ``cand`` (C,), W the frames' whitening (`position_rows`)."""
        rows = self.candidate_rows(n_obs, cand)[0]
        return rows.transpose(-1, -2) @ rows

    def candidate_rows(self, n_obs: int, cand: torch.Tensor):
        """(rows (C, T' n, r) = W H F, prior (C, T', n), p0 (C, T', 1)) of T' frames placed
        for each candidate t* in ``cand`` (C,): the (whitened) rows of `position_rows` and
        the prior mean's response prior + p0 y0 there, for any start y0 (not whitened)."""
        n, r = len(self.observed_dofs), self.rank
        idx = self.placement_indices(n_obs, cand)
        rows, aux = self.interpolate_position_tables(idx)
        aux = aux.view(cand.shape[0], n_obs, n + 1)
        rows = ev.whiten_frames(rows.view(cand.shape[0], n_obs, n, r), self.frame_rho, 1)
        return (
            rows.reshape(cand.shape[0], n_obs * n, r),
            aux[..., :n].contiguous(),
            aux[..., n:].contiguous(),
        )

    def position_information_rows(self, observed: torch.Tensor, rows, prior, p0):
        """(eta (1, kk, r), quad (1, kk)) of one observation (1, T', n) against the kk
        candidates' `candidate_rows` (rows, prior, p0): eta = (H F)^T resid / sigma^2,
        one batched product."""
        kk = rows.shape[0]
        resid = ev.whiten_frames(observed - prior - p0 * observed[:, :1], self.frame_rho, 1)
        resid = resid.reshape(kk, 1, -1)  # (kk, 1, T' n), whitened as the rows are
        eta = torch.bmm(resid, rows).reshape(1, kk, -1) / self.noise_var
        quad = torch.linalg.vecdot(resid, resid).reshape(1, kk) / self.noise_var
        return eta, quad

    def position_information_one(self, observed: torch.Tensor, cand: torch.Tensor, place):
        """(eta (1, kk, r), quad (1, kk)) of one observation (1, T', n) at candidates cand
        (1, kk), given their `placement` ``place``: eta = (H F)^T resid / sigma^2
        without forming H F. Each frame's residual is split between its two neighbouring
        reference frames with the interpolation weights (1 - frac, frac), summed onto the
        reference frames the candidates reach, and multiplied by those frames' rows once."""
        kk, n = cand.shape[-1], observed.shape[-1]
        tab = self.observed_position_table
        r = tab.shape[-1] // n
        _, frac, prior, p0, at_lo, at_hi, spans = place
        rho = self.frame_rho
        # the whitened residual W resid (kk, T', n); eta = (W H F)^T W resid = (H F)^T u with
        # u = W^T W resid, which is split onto the reference frames as a residual would be
        white = ev.whiten_frames(observed - prior - p0 * observed[:, :1], rho, 1)
        resid = ev.whiten_frames_adjoint(white, rho, 1)
        span = max(spans)  # the reference frames the candidates reach
        w = torch.zeros((kk, span, n), dtype=observed.dtype, device=observed.device)
        hi = frac * resid
        w.scatter_add_(1, at_lo, resid - hi)
        w.scatter_add_(1, at_hi, hi)
        eta = (w.reshape(kk, span * n) @ tab[:span].reshape(span * n, r)) / self.noise_var
        quad = white.square().sum((-1, -2)) / self.noise_var
        return eta[None], quad[None]

    def batch_maps(self, n_obs: int, uniq: torch.Tensor, place) -> torch.Tensor:
        """For T' frames placed for each distinct candidate t* in ``uniq`` (U,) (with their
        `placement` ``place``): the maps A (U, m + n + 2, r + 1 + n) with which, for an
        observation y (m = T' n, frame-major) that started at y0 (n), [y, y0, 1, |y0|^2] @ A
        gives g with

            eta = g[:r],   resid^2 = |y|^2 - 2 g[r] - 2 g[r+1:] . y0,

        the information of `position_rows` without forming each item's residuals:
        g[:r] = (H F)^T (y - p0 x y0 - prior), g[r] = y . prior - D . y0 - (cp + e |y0|^2) / 2,
        g[r+1:] = sum_k y_k p0_k, where prior (T', n) + p0 (T',) y0 is the prior mean's
        response at the placed frames, D = prior^T p0, cp = |prior|^2 and e = |p0|^2. With the
        frames' AR(1) whitening W (`position_rows`), y, H F, prior and p0 stand for their images
        under W (`position_information_batch` whitens y); y0 is not whitened."""
        tab = self.observed_position_table
        n = len(self.observed_dofs)
        r = tab.shape[-1] // n
        m = n_obs * n
        u = uniq.shape[0]
        rho = self.frame_rho
        # whitened along the frames as the rows (position_rows): W prior, W p0; the item's
        # frames are whitened in position_information_batch, its start y0 is not
        prior = ev.whiten_frames(place[2], rho, 1)  # (U, T', n)
        p0 = ev.whiten_frames(place[3], rho, 1)  # (U, T', 1)
        idx = self.placement_indices(n_obs, uniq)
        rows = self.interpolate_position_tables(idx)[0].view(u, n_obs, n, r)
        rows = ev.whiten_frames(rows, rho, 1).reshape(u, m, r)
        eye = torch.eye(n, dtype=tab.dtype, device=tab.device)
        p0_rows = (p0.unsqueeze(-1) * eye).reshape(u, m, n)  # p0 x I_n
        kmat = rows.transpose(-1, -2) @ p0_rows  # (U, r, n)
        dvec = (prior * p0).sum(1)  # (U, n)
        h = (rows.transpose(-1, -2) @ prior.reshape(u, m, 1)).squeeze(-1)  # (U, r)
        cp, e = prior.square().sum((1, 2)), p0.square().sum((1, 2))
        zn = torch.zeros((u, n), dtype=tab.dtype, device=tab.device)
        top = torch.cat([rows, prior.reshape(u, m, 1), p0_rows], dim=-1)
        y0_rows = torch.cat(
            [-kmat.transpose(-1, -2), -dvec.unsqueeze(-1), zn.unsqueeze(-1).expand(u, n, n)],
            dim=-1,
        )
        one_row = torch.cat([-h, -0.5 * cp.unsqueeze(-1), zn], dim=-1).unsqueeze(1)
        sq_row = torch.cat([torch.zeros_like(h), -0.5 * e.unsqueeze(-1), zn], dim=-1).unsqueeze(1)
        return torch.cat([top, y0_rows, one_row, sq_row], dim=1)

    def position_information_batch(self, observed, cand, maps, evidence=None):
        """(eta (B, kk, r), quad (B, kk), q) of a batch at candidates cand (B, kk) (divided
        by the noise), with ``maps(uniq)`` giving `batch_maps` (U, ...) for the
        distinct values (in their order):
        the items that share a candidate value are one GEMM against its map, so no per-item
        residuals are formed.

        With ``evidence`` = (e_eta (B, r), C^-1 (U, r, r) per value of ``torch.unique(cand)``)
        also q (B, kk) = eta_all^T C^-1 eta_all, eta_all = eta + e_eta, in the same loop;
        else q is None."""
        b, kk = cand.shape
        _, n_obs, n = observed.shape
        m = n_obs * n
        noise = self.noise_var
        y0 = observed[:, 0]
        ones = torch.ones((b, 1), dtype=observed.dtype, device=observed.device)
        y0_sq = y0.square().sum(-1, keepdim=True)
        white = ev.whiten_frames(observed, self.frame_rho, 1)  # W y, as the maps' tables are
        y_aug = torch.cat([white.reshape(b, m), y0, ones, y0_sq], dim=1)  # (B, m + n + 2)
        # the distinct (item, value) pairs: rounding makes an item's candidates repeat where
        # they are closer than one frame (t* below ~50 with 26 candidates over +/-25%)
        t1 = self.length + 1
        key = torch.arange(b, device=cand.device).unsqueeze(1) * t1 + cand.long()
        pairs, back = torch.unique(key, return_inverse=True)  # (P,), (B, kk)
        n_pairs = pairs.shape[0]
        values = pairs % t1
        order = values.argsort(stable=True)  # the pairs grouped by candidate value
        uniq, counts = torch.unique_consecutive(values[order], return_counts=True)
        counts = counts.tolist()
        amap = maps(uniq)  # one map per distinct value (a tensor or a list of them)
        width = amap[0].shape[-1]
        r = width - 1 - n
        item = (pairs // t1)[order]  # the item of each pair, in candidate order
        out = torch.empty((n_pairs, width), dtype=observed.dtype, device=observed.device)
        start = 0
        for i, cnt in enumerate(counts):  # amap[i]: the map of value uniq[i]
            sl = slice(start, start + cnt)
            torch.mm(y_aug.index_select(0, item[sl]), amap[i], out=out[sl])
            start += cnt
        q = None
        if evidence is not None:
            # eta_all^T C^-1 eta_all per pair: one product per candidate value, then one sum
            e_eta, cinv = evidence
            eta_all = out[:, :r] / noise + e_eta.index_select(0, item)
            prod = torch.empty_like(eta_all)
            start = 0
            for i, cnt in enumerate(counts):
                sl = slice(start, start + cnt)
                torch.mm(eta_all[sl], cinv[i], out=prod[sl])
                start += cnt
            q = torch.empty(n_pairs, dtype=out.dtype, device=out.device)
            q.index_copy_(0, order, (prod * eta_all).sum(-1))
        back = back.reshape(-1)
        g = torch.empty_like(out).index_copy_(0, order, out)  # pair order
        g = g.index_select(0, back).view(b, kk, width)
        eta = g[..., :r] / noise
        quad = (
            white.reshape(b, 1, m).square().sum(-1)
            - 2 * g[..., r]
            - 2 * (g[..., r + 1 :] * y0.unsqueeze(1)).sum(-1)
        ) / noise
        if q is not None:
            q = q.index_select(0, back).view(b, kk)
        return eta, quad, q

    # --- the environment (eqs 15-19) ----------------------------------------------------
    def check_env(self, env, batch: int) -> torch.Tensor:
        """e* (k,) or (B, k) in original units (a number where k = 1), checked, as
        standardised (B, k)."""
        if env is None:
            raise ValueError(
                f"env (e*) is required by EnvironmentAdaptiveIP.predict: shape ({self.env_dim},) "
                f"or (B, {self.env_dim})"
            )
        e = finite_tensor(env, "env", dtype=self.loc.dtype)
        k = self.env_dim
        if e.dim() == 0 and k == 1:
            e = e.reshape(1)  # one environment parameter, given as a number
        if (
            e.dim() == 0
            or e.shape[-1] != k
            or e.dim() > 2
            or (e.dim() == 2 and e.shape[0] != batch)
        ):
            raise ValueError(f"env must have shape ({k},) or ({batch}, {k}), got {tuple(e.shape)}")
        z = (e - self.env_loc) / self.env_scale
        far = float(z.detach().abs().amax()) if z.numel() else 0.0
        if not far < _FAR:  # as for the frames: no float64 posterior holds it
            raise ValueError(
                f"env lies far outside the training environments: its values reach {far:.3g} "
                "standard deviations of the demonstrations' env, beyond what a float64 "
                "posterior holds; check the units and the order of env"
            )
        return z.expand(batch, k)

    def linearize(self, at: torch.Tensor):
        """h(at) and its Jacobian J from the likelihood, shapes checked: at (..., d) gives h0
        (..., k) and J (..., k, d) with the same leading dimensions (a state whose parameters
        broadcast to more, say a bias (2, 1) for k = 1, is refused here, not met later as a
        shape error)."""
        k, d = self.env_dim, self.theta_mean.shape[0]
        h0, jac = self.env_likelihood.linearize(at)  # exact for a linear h
        lead = tuple(at.shape[:-1])
        if tuple(h0.shape) != (*lead, k) or tuple(jac.shape) != (*lead, k, d):
            raise ValueError(
                f"env_likelihood.linearize must return h0 {(*lead, k)} and J {(*lead, k, d)} at "
                f"theta {tuple(at.shape)}, got {tuple(h0.shape)} and {tuple(jac.shape)}"
            )
        return h0, jac

    def env_prior_rows(self):
        """(h(mu) (k,), J F (k, r)): the e* rows linearised at the prior mean."""
        h0, jac = self.linearize(self.theta_mean)
        return h0, jac @ self.theta_factor

    def env_prior_memo(self):
        """`env_prior_rows` through the strategy's memo (`eaip_torch.engine.env_prior`)."""
        return env_prior(self)

    def env_rows(self, ez: torch.Tensor, theta0: torch.Tensor | None = None):
        """Rows J F (B, k, r), residuals e* - h(theta0) + J (theta0 - mu) (B, k) and noise
        (k,) of standardised e* (B, k), with h linearised at theta0 (B, d); by default at
        the prior mean (the strategy may keep those rows)."""
        batch, k = ez.shape
        if theta0 is None:
            h0, rows = env_prior(self)
            return rows.expand(batch, k, -1), ez - h0, self.env_noise()
        h0, jac = self.linearize(theta0)
        resid = ez - h0 + (jac @ (theta0 - self.theta_mean).unsqueeze(-1)).squeeze(-1)
        return jac @ self.theta_factor, resid, self.env_noise()

    # --- phase (eq 5) -------------------------------------------------------------------
    def dtw(self, observed: torch.Tensor) -> PhaseEstimate:
        """Eq 5 by open-end DTW of standardised frames (B, T', n) against the reference."""
        return _open_end_phase(
            observed,
            self.ref_obs,
            self.dmp.alpha_x,
            self.dmp.tau,
            self.phase_features,
            self.phase_normalize,
            self.rate,
            self.phase_rate_weight,
            ref_features=self.ref_features,
        )

    def candidates(self, t_dtw: torch.Tensor) -> torch.Tensor:
        """The candidate t* (B, kk) around the DTW estimates t_dtw (B,): ``phase_candidates``
        values spread over t_dtw (1 -/+ phase_refine), rounded and kept in 2 ... T."""
        return (t_dtw.unsqueeze(-1) * self.cand_grid).round_().clamp_(2, self.length)

    def phase_centre(self, n_obs: int) -> float | None:
        """The t* at which T' = ``n_obs`` frames end at the demonstrations' typical rate (the
        phase prior's centre), or None without a phase prior."""
        if self.rate_prior is None:
            return None
        return 1.0 + (n_obs - 1) * math.exp(float(self.rate_prior[0]))

    @property
    def searches_globally(self) -> bool:
        """Whether t* is searched over the whole admissible range (``phase_search`` "global",
        or "auto" in position space), else around open-end DTW's estimate."""
        mode = self.phase_search
        return mode == "global" or (mode == "auto" and self.obs_space == "position")

    def admissible_range(self, n_obs: int) -> tuple[int, int]:
        """(lo, hi): the whole reference frames t* that T' = ``n_obs`` frames may end on,
        2 ... T narrowed by the phase prior to rates within ``_PRIOR_SDS`` spreads of its
        centre (see `_global_search`); never empty."""
        t = self.length
        if self.rate_prior is None:
            return 2, t
        mean, sd = float(self.rate_prior[0]), float(self.rate_prior[1])
        # a rate beyond T reference frames per frame puts hi past T, where it is cut anyway:
        # the exponent is capped there, so a wide prior cannot overflow
        cap = math.log(t)
        lo = 1 + (n_obs - 1) * math.exp(min(mean - _PRIOR_SDS * sd, cap))
        hi = 1 + (n_obs - 1) * math.exp(min(mean + _PRIOR_SDS * sd, cap))
        lo = min(max(2, math.floor(lo)), t)
        return lo, max(lo, min(t, math.ceil(hi)))

    def phase_log_prior(self, n_obs: int, cand: torch.Tensor) -> torch.Tensor | None:
        """log p(t*) (up to a constant) of candidates cand (..., kk) for T' = ``n_obs``
        frames: the log of the rate (t* - 1) / (T' - 1) they imply is normal with the
        demonstrations' mean and predictive spread of log (T - 1) / (L - 1) over their raw
        lengths L (``fit(..., lengths=...)``); None (flat) where no lengths were given."""
        if self.rate_prior is None:
            return None
        mean, sd = self.rate_prior[0], self.rate_prior[1]
        u = torch.log((cand - 1).clamp_min(0.5) / (n_obs - 1))
        return -0.5 * ((u - mean) / sd).square()

    def phase_of(self, t_star: torch.Tensor) -> torch.Tensor:
        return torch.exp(
            t_star.to(self.reference.dtype) * (-self.dmp.alpha_x * self.dmp.tau / self.length)
        )

    # --- the outputs --------------------------------------------------------------------
    def start_positions(self, first: torch.Tensor, start=None) -> torch.Tensor:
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
        return ((st - self.loc) / self.scale).expand(b, -1)

    def mean_trajectory(self, y0: torch.Tensor, z_mean: torch.Tensor) -> torch.Tensor:
        """Full-horizon rollout mean (B, T, N) in original units from standardised start
        positions y0 (B, N) and the latent posterior mean z_mean (B, r)."""
        zy = torch.cat([z_mean, y0.expand(z_mean.shape[0], -1)], dim=1)
        return torch.addmm(self.mean_const, zy, self.mean_map).view(-1, self.length, self.n_dofs)

    def mean_default_start(self, z_mean: torch.Tensor, first: torch.Tensor) -> torch.Tensor:
        """`mean_trajectory` with the default start (the observed DoFs at their first
        frame ``first`` (B, n), the others at the mean start): one GEMM."""
        one = torch.ones((z_mean.shape[0], 1), dtype=z_mean.dtype, device=z_mean.device)
        zy = torch.cat([z_mean, first, one], dim=1)
        return (zy @ self.mean_map_default_start).view(-1, self.length, self.n_dofs)

    def std_band(self, chol: torch.Tensor, noise: bool = True) -> torch.Tensor:
        """(B, T, N) std of every DoF from precision factors chol (B, r, r) of the latent
        posterior, C = L L^T: the rollout's posterior spread sqrt(g_t^T C^-1 g_t), g_t the
        rows of (H F)^T in original units (J Sigma_theta J^T, J the rollout's Jacobian), plus,
        with ``noise`` (the predictive band), the observation noise noise_var scale^2: the
        square root of :meth:`band_variance`."""
        return std_from_variance(self.band_variance(chol, noise))

    def band_variance(self, chol: torch.Tensor, noise: bool = True) -> torch.Tensor:
        """(B, T, N) the variance whose square root :meth:`std_band` is (differentiable
        where the spread is 0, as at the fixed start, which its square root is not)."""
        b, r = chol.shape[0], chol.shape[-1]
        tn = self.length * self.n_dofs
        pair_bytes = tn * r * (r + 1) * 4
        if (
            b < _STD_PAIRS_MIN_BATCH
            or pair_bytes > STD_PAIRS_BYTES
            or not self.strategy.fits_const(pair_bytes)
        ):
            # |row g_t of H F L^-T|^2 per step and DoF, as the column sums of
            # (L^-1 (H F)^T)^2: one (r, r) x (r, T N) product, then a sum over r that runs
            # along contiguous rows
            z_t = latent_factor(chol).transpose(-1, -2)  # L^-1 (B, r, r)
            ft = self.mean_map[:r]  # (H F)^T in original units, (r, T N)
            dev = z_t[0] @ ft if b == 1 else z_t @ ft  # (r, T N) or (B, r, T N)
            var = dev.square_().sum(-2) if not dev.requires_grad else dev.square().sum(-2)
        else:
            # a batch: g_t^T P g_t with P = C^-1 = L^-T L^-1, as one GEMM of every item's
            # upper triangle of P (doubled off the diagonal) against the fixed products
            # g_ta g_tb (T N, r (r + 1) / 2), where the strategy keeps them (formed per call
            # they would cost more than the direct route); (B, r, T N) would be formed
            # otherwise
            pairs, iu = memo_const(self.strategy, ("std pairs",), self.std_pairs)
            p = torch.cholesky_inverse(chol)[:, iu[0], iu[1]]
            var = (p @ pairs.T).clamp_min(0)  # rounding only can take it below 0
        var = var.reshape(-1, self.length, self.n_dofs)
        if noise:
            var = var + self.noise_var * self.band_noise_scale2
        return var

    def std_pairs(self):
        """(pairs (T N, r (r + 1) / 2), iu): g_ta g_tb over the upper triangle iu of r x r,
        off-diagonal terms doubled, for the rows g_t of (H F) in original units, so that
        g_t^T P g_t = pairs_t . P[iu] for a symmetric P."""
        r = self.rank
        g = self.mean_map[:r].T  # (T N, r)
        iu = torch.triu_indices(r, r, device=g.device)
        w = torch.where(iu[0] == iu[1], 1.0, 2.0).to(g.dtype)
        return (g[:, iu[0]] * g[:, iu[1]] * w).contiguous(), iu

    def theta_posterior(self, z_mean: torch.Tensor, z_factor: torch.Tensor):
        """(mean (B, d), factor (B, d, r)) of theta | data in original units."""
        mean = self.theta_mean + z_mean @ self.theta_factor.T
        factor = self.theta_factor @ z_factor
        s = self.theta_scale
        return mean * s + self.theta_shift, factor * s.unsqueeze(-1)


def build_prior(
    *,
    dmp,
    observed_dofs,
    obs_space,
    noise_var,
    phase_features,
    phase_normalize,
    phase_rate_weight,
    phase_refine,
    phase_candidates,
    loc,
    scale,
    theta_mean,
    theta_factor,
    n_sample,
    reference,
    start_mean,
    start_vel_mean,
    forcing_scale,
    rate,
    env_likelihood=None,
    env_loc=None,
    env_scale=None,
    env_iterations=1,
    env_noise_override=None,
    reg_scale=None,
    strategy=None,
    phase_search="auto",
    from_present=True,
    rate_prior=None,
    input_range=None,
    frame_correlation=1.0,
    still_reach=None,
) -> FittedPrior:
    """The [`FittedPrior`][eaip_torch.engine.FittedPrior] of fitted tensors and hyperparameters: the
    DMP operators and
    every table a prediction reads, formed once. ``reg_scale`` (0-dim) multiplies the
    regularised columns of the factor (the learner's cov_reg); ``strategy`` is what the
    prior's predictions keep (a fresh one of the kind given; by default
    `PerCall`, which keeps nothing)."""

    p = FittedPrior.__new__(FittedPrior)
    base = {k: v for k, v in locals().items() if k not in ("p", "PerCall")}
    base["strategy"] = None if strategy is None else strategy.fresh()
    set_ = p.__setattr__
    set_("_base", base)
    for name in (
        "dmp",
        "obs_space",
        "noise_var",
        "phase_features",
        "phase_normalize",
        "phase_rate_weight",
        "phase_refine",
        "phase_candidates",
        "loc",
        "scale",
        "theta_mean",
        "n_sample",
        "reference",
        "start_mean",
        "start_vel_mean",
        "forcing_scale",
        "env_likelihood",
        "env_loc",
        "env_scale",
        "env_iterations",
        "env_noise_override",
        "phase_search",
        "from_present",
        "input_range",
        "frame_correlation",
        "still_reach",
    ):
        set_(name, base[name])
    rp = None if rate_prior is None or rate_prior.numel() != 2 else rate_prior
    set_("rate_prior", None if rp is None else rp.to(theta_mean.dtype))
    set_("observed_dofs", tuple(observed_dofs))
    set_("rate", float(rate))
    if reg_scale is not None:
        theta_factor = torch.cat(
            [theta_factor[:, :n_sample], theta_factor[:, n_sample:] * reg_scale], dim=1
        )
    set_("theta_factor", theta_factor)
    set_("strategy", PerCall() if strategy is None else base["strategy"])
    _set_derived(p.__dict__)
    t, n, pp = reference.shape[0], loc.numel(), dmp.n_params
    dtype, device = theta_mean.dtype, theta_mean.device
    p0, p1, rpos = dmp.rollout_operator(t, dtype=dtype)
    p0, p1, rpos = p0.to(device), p1.to(device), rpos.to(device)
    phi_t = dmp.basis_tilde(dmp.canonical(dmp.time_grid(t, dtype=dtype, device=device)))
    f = theta_factor.reshape(n, pp, -1)
    mu = theta_mean.reshape(n, pp)
    set_("p0", p0)
    set_("p1", p1)
    pos_f = torch.einsum("tm,nmr->ntr", rpos, f)
    position_mean = torch.einsum("tm,nm->nt", rpos, mu)
    set_("position_factor", pos_f)
    set_("position_mean", position_mean)
    set_("forcing_factor", torch.einsum("tm,nmr->ntr", phi_t, f))
    set_("forcing_mean", torch.einsum("tm,nm->nt", phi_t, mu))
    sc = scale.repeat_interleave(pp)
    shift = torch.zeros(n, pp, dtype=sc.dtype, device=device)
    shift[:, -1] = loc  # the goal is a position; the weights only scale
    set_("theta_scale", sc)
    set_("theta_shift", shift.reshape(-1))
    # the observed DoFs' position-space tables, one row per reference frame, so that the
    # rows of a frame placed between two reference frames are one weighted gather:
    # H F (T, n r), and [H mu + p1 v0 (n) | p0] (T, n + 1): the prior mean's response
    # with the mean start velocity's, and the response to the start position
    od = list(observed_dofs)
    set_("observed_position_table", pos_f[od].transpose(0, 1).reshape(t, -1))
    prior_resp = position_mean[od].T + p1[:, None] * start_vel_mean[od]
    set_("observed_offset_table", torch.cat([prior_resp, p0[:, None]], dim=1))
    # every DoF's rollout in original units, for one product per prediction: mean (T N) =
    # [z_mean, y0] @ [(H F)^T; P0] + const, with P0[n, t N + n] = p0[t] scale[n] the
    # response to standardised start positions y0
    traj_f = pos_f.transpose(0, 1).reshape(t * n, -1)
    traj_prior = position_mean.T + p1[:, None] * start_vel_mean
    scale_tn = scale.repeat(t)
    p0_map = torch.zeros(n, t, n, dtype=dtype, device=device)
    p0_map[torch.arange(n), :, torch.arange(n)] = p0[None, :] * scale[:, None]
    mean_map = torch.cat([(traj_f * scale_tn[:, None]).T, p0_map.reshape(n, t * n)])
    mean_const = (traj_prior * scale + loc).reshape(-1)
    set_("mean_map", mean_map)
    set_("mean_const", mean_const)
    # with the default start (observed DoFs at their first frame, the others at the mean
    # start) only the observed DoFs' start varies: [z_mean, y0_obs, 1] @ map_obs, the
    # constant as a last row (one GEMM writes the mean)
    r = traj_f.shape[-1]
    others = [d for d in range(n) if d not in set(od)]
    const_obs = mean_const + start_mean[others] @ mean_map[[r + d for d in others]]
    set_(
        "mean_map_default_start",
        torch.cat([mean_map[:r], mean_map[[r + d for d in od]], const_obs.unsqueeze(0)]),
    )
    set_("obs_loc", loc[od])
    set_("obs_scale", scale[od])
    ref_obs = reference[:, od]
    set_("ref_obs", ref_obs)
    set_("ref_features", _features(ref_obs, phase_features, t - 1.0))
    set_(
        "cand_grid",
        even_grid(1 - phase_refine, 1 + phase_refine, phase_candidates, dtype, device),
    )
    object.__setattr__(p, "_frozen", True)
    return p


# --- the memoised quantities -------------------------------------------------------------
# Each quantity of (T', t*) is one function here. It asks the prior's strategy (its memo,
# `eaip_torch.strategy`) for the rows under its key (`memo_rows`, `memo_const`, `memo_entry`):
# the memo answers with what it keeps and names what it lacks, which this module forms and
# hands back; where the memo keeps none (PerCall, or a row over its budget) it forms them now.
# The memo never calls the maths.


def memo_rows(prior, key: tuple, shapes: list, c, form, views: bool = False):
    """Rows c (1-D long t* values; with ``views`` a list of ints) of a quantity of (T', t*)
    kept by the prior's strategy under ``key``: ``form(values)`` gives the rows of t*
    ``values`` (a tuple of (len(values), *shape) tensors for ``shapes``). The rows the memo
    keeps are read; those it lacks are formed here, inside its `strategy.keeping` context
    (its lock: two threads never form the same rows; no autograd), and handed back. Returns
    a tuple of (len(c), *shape) tensors (with ``views`` a list of tuples of views into the
    memo's tables), or None where the memo keeps no such table: the caller forms them."""
    memo = prior.strategy
    got = memo.row_views(key, shapes, prior, c) if views else memo.rows(key, shapes, prior, c)
    if isinstance(got, strategies.Missing):
        with strategies.keeping():
            miss = got.values()  # under the lock: what no other thread formed meanwhile
            got = got.fill(miss, form(miss) if miss.numel() else ())
    return got


def memo_const(memo, key: tuple, make):
    """``make()`` (a tuple of tensors), kept by the strategy ``memo`` under ``key`` where it
    keeps constants (formed once, inside `strategy.keeping`), else formed now."""
    hit = memo.const(key)
    if hit is None:
        if not memo.keeps_tables:
            return make()
        with strategies.keeping():
            hit = memo.const(key)  # another thread may have made it meanwhile
            if hit is None:
                hit = memo.keep_const(key, make())
    return hit


def memo_entry(memo, key: tuple, make):
    """``make()`` (a tuple of tensors; key[1] the observed length), kept whole by the
    strategy ``memo`` under ``key`` (formed once, inside `strategy.keeping`); None where the
    memo keeps nothing: the caller takes its per-call route."""
    if not memo.keeps_tables:
        return None
    hit = memo.entry(key)
    if hit is None:
        with strategies.keeping():
            hit = memo.entry(key)  # another thread may have made it meanwhile
            if hit is None:
                hit = memo.keep_entry(key, make())
    return hit


def env_state(prior):
    """The key of everything the e* rows at the prior mean read besides the fitted state
    (the likelihood's [`memo_key`][eaip_torch.environment.memo_key]), or None where they are formed
    on every call: a likelihood that no key describes, or one being trained (a parameter or
    buffer of it, or the noise override, needs gradients, which its rows must then carry)."""
    if torch.is_grad_enabled():
        lik, over = prior.env_likelihood, prior.env_noise_override
        if over is not None and over.requires_grad:
            return None
        for mod in lik.modules():
            for x in itertools.chain(mod._parameters.values(), mod._buffers.values()):
                if x is not None and x.requires_grad:
                    return None
    return memo_key(prior.env_likelihood)


def memoisable(prior, token) -> bool:
    """Whether the quantities of (T', t*) of e* rows named ``token`` (None: rows that no key
    describes) are formed by the route that the memo can keep (kept where the strategy keeps
    tables, formed alike where it keeps none): position space, and no gradient through the
    fitted tables or the noise (kept tables carry none). Otherwise every term is formed now,
    with autograd (`candidate_frames_information`)."""
    if token is None or prior.obs_space != "position":
        return False
    if torch.is_grad_enabled():
        noise = prior.noise_var
        if prior.observed_position_table.requires_grad or (
            torch.is_tensor(noise) and noise.requires_grad
        ):
            return False
    return True


def keeps(prior, token) -> bool:
    """Whether the memo keeps the factors and band of (T', t*) for e* rows named ``token``:
    a strategy that keeps tables, on the route that `memoisable` names."""
    return prior.strategy.keeps_tables and memoisable(prior, token)


def _table_dtype(prior):
    return prior.observed_position_table.dtype


def _per_distinct_value(fill, c: torch.Tensor) -> tuple:
    """``fill(c)`` for t* values c (C,) that the memo does not keep, formed once per distinct
    value (a batch's candidates repeat; at most T - 1 distinct ones) and gathered."""
    if c.shape[0] <= 1:
        return fill(c)
    uniq, inv = torch.unique(c, return_inverse=True)
    if uniq.shape[0] == c.shape[0]:
        return fill(c)
    return tuple(x.index_select(0, inv) for x in fill(uniq))


def kept_placement(prior, n_obs: int, c: torch.Tensor):
    """`FittedPrior.placement` of candidates c (C,), memoised per (T', t*)."""
    n = len(prior.observed_dofs)
    dt = _table_dtype(prior)
    shapes = [((n_obs,), torch.long), ((n_obs, 1), dt), ((n_obs, n), dt), ((n_obs, 1), dt)]
    shapes += [((n_obs, n), torch.long), ((n_obs, n), torch.long), ((), torch.long)]

    def fill(values):
        place = prior.placement(n_obs, values)
        return (*place[:6], torch.tensor(place[6], dtype=torch.long))

    got = memo_rows(prior, ("place", n_obs, dt), shapes, c, fill)
    if got is None:
        return prior.placement(n_obs, c)
    return (*got[:6], got[6].tolist())


def grams(prior, n_obs: int, cand: torch.Tensor) -> torch.Tensor:
    """(H F)^T (H F) (*cand.shape, r, r) (`FittedPrior.position_grams`), memoised per
    (T', t*)."""
    r = prior.rank
    dt = _table_dtype(prior)
    c = cand.long().reshape(-1)
    got = memo_rows(
        prior, ("gram", n_obs, dt), [((r, r), dt)], c, lambda v: (prior.position_grams(n_obs, v),)
    )
    if got is None:
        (got,) = _per_distinct_value(lambda v: (prior.position_grams(n_obs, v),), c)
    else:
        got = got[0]
    return got.reshape(*cand.shape, r, r)


def _chol_fill(prior, n_obs: int, e_lam):
    def fill(values):
        lam = grams(prior, n_obs, values) / prior.noise_var
        if e_lam is not None:
            lam = lam + e_lam
        ch = ev._latent_precision_cholesky(lam)
        return ch, 2 * torch.log(torch.diagonal(ch, dim1=-2, dim2=-1)).sum(-1)

    return fill


def candidate_chols(prior, n_obs: int, cand, e_lam, token, inverse=False):
    """Cholesky factors (*cand.shape, r, r) of C = I + Lambda [+ e_lam] of T' frames placed
    for each candidate t*, their log determinants and (``inverse``) C^-1 (from the factor,
    never an explicit inverse), memoised per (T', t*, noise, ``token``)."""
    r = prior.rank
    dt = _table_dtype(prior)
    c = cand.long().reshape(-1)
    fill = _chol_fill(prior, n_obs, e_lam)
    key = ("chol", n_obs, prior.noise_key, token, dt)
    got = memo_rows(prior, key, [((r, r), dt), ((), dt)], c, fill)
    if got is None:
        got = _per_distinct_value(fill, c)
    chol, logdet = (x.reshape(*cand.shape, *x.shape[1:]) for x in got)
    if not inverse:
        return chol, logdet
    # C^-1 from the factor (never an explicit inverse), kept beside it for the batch search
    cinv = memo_rows(
        prior,
        ("cinv", n_obs, prior.noise_key, token, dt),
        [((r, r), dt)],
        c,
        lambda v: (torch.cholesky_inverse(candidate_chols(prior, n_obs, v, e_lam, token)[0]),),
    )
    cinv = torch.cholesky_inverse(chol.reshape(-1, r, r)) if cinv is None else cinv[0]
    return chol, logdet, cinv.reshape(*cand.shape, r, r)


def candidate_set(prior, n_obs: int, cand: torch.Tensor, e_lam, token):
    """(rows (kk, T' n, r), prior (kk, T', n), p0 (kk, T', 1), chol (1, kk, r, r), log det
    C (1, kk), C^-1 (1, kk, r, r)) of one item's candidates cand (1, kk): their
    `FittedPrior.candidate_rows` and factors, one memo entry per distinct set of candidate
    values. The candidates are a function of the DTW estimate, which a control loop meets
    again and again: a single prediction then costs one batched product against the rows,
    and gathers nothing. None where the memo keeps no entries, or one set would take more
    than max_bytes / 128 (long observations): the caller then takes the per-t* tables' path,
    which forms no rows."""
    memo = prior.strategy
    kk, n, r = cand.shape[1], len(prior.observed_dofs), prior.rank
    dt = _table_dtype(prior)
    if kk * (n_obs * (n * r + n + 1) + 2 * r * r + 1) * dt.itemsize > memo.max_bytes // 128:
        return None
    key = ("set", n_obs, prior.noise_key, token, dt, tuple(cand.tolist()[0]))

    def make():
        rows = prior.candidate_rows(n_obs, cand[0].long())
        return (*rows, *candidate_chols(prior, n_obs, cand, e_lam, token, inverse=True))

    return memo_entry(memo, key, make)


def _chol_views(prior, n_obs: int, values: list, e_lam, token):
    """Views (chol (r, r), log det C) of the memoised factors of ``values``, or None."""
    r = prior.rank
    dt = _table_dtype(prior)
    key = ("chol", n_obs, prior.noise_key, token, dt)
    fill = _chol_fill(prior, n_obs, e_lam)
    return memo_rows(prior, key, [((r, r), dt), ((), dt)], values, fill, views=True)


def kept_batch_maps(prior, n_obs: int, uniq: torch.Tensor):
    """`FittedPrior.batch_maps` of the distinct values uniq (U,) as a list of U views into
    the memo's table (per (T', t*)); None where one map does not fit its budget."""
    n, r = len(prior.observed_dofs), prior.rank
    m = n_obs * n
    dt = _table_dtype(prior)

    def fill(values):
        return (prior.batch_maps(n_obs, values, kept_placement(prior, n_obs, values)),)

    key = ("maps", n_obs, dt)
    got = memo_rows(prior, key, [((m + n + 2, r + 1 + n), dt)], uniq.tolist(), fill, views=True)
    return None if got is None else [x[0] for x in got]  # views: no map is copied


def env_prior(prior):
    """The e* rows at the prior mean (`FittedPrior.env_prior_rows`), memoised per state of
    the likelihood (see `env_state`), formed per call where no key describes it or
    it is being trained."""
    state = env_state(prior)
    if state is None:
        return prior.env_prior_rows()
    return memo_const(prior.strategy, ("env_prior", state), prior.env_prior_rows)


def _env_whitened(prior):
    """(`evidence.shared_rows` of the e* rows at the prior mean (w, 1/sd, Lambda, log det R),
    token, h(mu) (k,)): what does not depend on e*, memoised under the token (None where
    no key describes the likelihood: see `env_state`)."""
    state = env_state(prior)
    noise = prior.env_noise()
    if state is None:
        h0, rows = prior.env_prior_rows()
        return ev.shared_rows(rows, noise), None, h0
    token = ("env info", tuple(noise.tolist()), state)

    def make():
        h0, rows = memo_const(prior.strategy, ("env_prior", state), prior.env_prior_rows)
        return ev.shared_rows(rows, noise), h0

    shared, h0 = memo_const(prior.strategy, token, make)
    return shared, token, h0


def env_information(prior, ez):
    """(the e* term's Information at the prior mean or None, token): the token names the
    e* rows' memoised tables (("no env",) without e*, None where no key describes them)."""
    if ez is None:
        return None, ("no env",)
    shared, token, h0 = _env_whitened(prior)
    return ev.shared_information(shared, ez - h0), token


def frames_information_matrix(prior, n_obs, t_star):
    """Lambda = (H F)^T (H F) / sigma^2 (B, r, r) of T' = ``n_obs`` frames placed for t*
    (B,): the information matrix the frames give the latent z (position space)."""
    return grams(prior, n_obs, t_star) / prior.noise_var


def band(prior, n_obs, token, t_star, chol):
    """The trajectory's own band (B, T, N) (`FittedPrior.std_band` without the noise, which
    the Prediction adds) of predictions whose factors are those of (T', t*, ``token``),
    memoised: one band per distinct t*, formed
    when first asked for and kept beside the factors (a batch of B predictions costs its
    distinct t* values, and a stream whose t* recurs costs a gather). A band not yet kept is
    formed from ``chol`` (B, r, r), the predictions' own factors; without ``chol``
    (`prepare_tables`) from the memoised factors."""
    t, n = prior.length, prior.n_dofs
    dt = _table_dtype(prior)
    memo = prior.strategy
    key = ("latent std", n_obs, prior.noise_key, token, dt)
    if t_star.shape[0] == 1 or (
        memo.keeps_tables and memo.layout([((t, n), dt)], prior)[1] == t + 1
    ):  # rows gathered straight from the table
        uniq, inv = t_star, None
    else:
        uniq, inv = torch.unique(t_star, return_inverse=True)

    def fill(values):
        if chol is None:
            hit = _env_whitened(prior)[0] if prior.uses_env else None
            e_lam = None if hit is None else hit[2]
            factors = candidate_chols(prior, n_obs, values, e_lam, token)[0]
        elif inv is None:  # each value's first prediction in t_star
            first = (t_star.unsqueeze(0) == values.unsqueeze(1)).to(torch.int8).argmax(1)
            factors = chol[first]
        else:  # a prediction with each t* (they share the kept factor: any one)
            pick = torch.empty(uniq.shape[0], dtype=torch.long, device=t_star.device)
            pick.scatter_(0, inv, torch.arange(t_star.shape[0], device=t_star.device))
            where = torch.searchsorted(uniq, values)
            factors = chol[pick[where]]
        return (prior.std_band(factors, False),)

    got = memo_rows(prior, key, [((t, n), dt)], uniq, fill)
    if got is None:
        return None if chol is None else prior.std_band(chol, False)
    out = got[0]
    return out if inv is None else out.index_select(0, inv)


def prepare_tables(prior, lengths, batch: bool) -> None:
    """Form every table that predictions from each T' in ``lengths`` keep, for every t* in
    2 ... T, so that no call in a loop pays for a first use (nothing where the strategy
    keeps nothing)."""
    if not prior.strategy.keeps_tables:
        return
    if prior.uses_env:
        hit, token, _ = _env_whitened(prior)
    else:
        hit, token = None, ("no env",)
    if not keeps(prior, token):
        return
    e_lam = None if hit is None else hit[2]
    c = torch.arange(2, prior.length + 1, device=prior.observed_position_table.device)
    for n_obs in lengths:
        candidate_chols(prior, n_obs, c, e_lam, token, inverse=True)
        band(prior, n_obs, token, c, None)
        if batch:
            kept_batch_maps(prior, n_obs, c)


# --- the frames' information at candidate t* ---------------------------------------------


def _items_per_chunk(b: int, per_item: int) -> int:
    """Items of a batch of ``b`` per chunk where each takes ``per_item`` elements: all of
    them where they fit CHUNK_ELEMENTS, else as many as fit, at least one."""
    return min(b, max(1, strategies.CHUNK_ELEMENTS // per_item))


def batch_chunk(prior, observed, cand, token) -> int:
    """Items per chunk of a batched search: the candidates' rows (B, kk, T' n, r), or what
    the kept tables' search forms per item, kept near CHUNK_ELEMENTS however large B is."""
    b, kk = cand.shape
    if keeps(prior, token):
        per_item = kk * (4 * prior.rank + 2 * observed.shape[2] + 8)
        return _items_per_chunk(b, per_item)
    n_obs, n, r, t = observed.shape[1], observed.shape[2], prior.rank, prior.length
    if prior.obs_space == "position" and (t - 1) * n_obs * n * r <= strategies.CHUNK_ELEMENTS:
        per_item = kk * (r * r + 4 * n_obs * n)
    else:
        per_item = kk * n_obs * n * r
    return _items_per_chunk(b, per_item)


def _noise_logdet(prior, observed: torch.Tensor):
    """log det R of the T' n position rows of ``observed`` (B, T', n) (`evidence.frames_logdet`)."""
    return ev.frames_logdet(prior.noise_var, prior.frame_rho, observed.shape[1], observed.shape[2])


def _distinct_values_information(prior, observed, cand, with_lam, logdet_r=None):
    """The frames' Information (B, kk) of a batch, rows formed once per distinct candidate
    value (at most T - 1 of them however large B is); only the residuals are per item."""
    b, kk = cand.shape
    n_obs, n = observed.shape[1], observed.shape[2]
    noise = prior.position_noise(observed.dtype, observed.device)
    uniq, inv = torch.unique(cand, return_inverse=True)  # (U,), (B, kk)
    u = uniq.shape[0]
    rows, pri, p0 = prior.candidate_rows(n_obs, uniq)  # (U, T' n, r), whitened
    r, m = rows.shape[-1], n_obs * n
    resid = observed.unsqueeze(1) - pri[inv] - p0[inv] * observed[:, None, :1]
    # the frames' AR(1) whitening (FittedPrior.position_rows), as the rows'
    resid = ev.whiten_frames(resid, prior.frame_rho, 2).reshape(b, kk, m)
    lam = ((rows.transpose(-1, -2) @ rows) / noise)[inv] if with_lam else None
    # eta: one product per distinct candidate, over the items that have it
    flat = inv.reshape(-1)
    order = flat.argsort()
    counts = torch.bincount(flat, minlength=u).tolist()
    parts = resid.reshape(-1, m)[order].split(counts)
    out = torch.cat([p @ rows[i] for i, p in enumerate(parts) if p.shape[0]])
    eta = torch.empty_like(out)
    eta[order] = out
    eta = eta.reshape(b, kk, r) / noise
    quad = resid.square().sum(-1) / noise
    if logdet_r is None:
        logdet_r = _noise_logdet(prior, observed)
    return ev.Information(lam, eta, quad, logdet_r, m)


def candidate_frames_information(prior, observed, cand, with_lam=True) -> ev.Information:
    """The frames' Information (B, kk) at each candidate t* of cand (B, kk), every term
    formed now (lam too, where ``with_lam``): the route off `memoisable`'s (gradients
    through the tables or the noise, forcing space, a likelihood that no key describes)."""
    b, kk = cand.shape
    if prior.obs_space != "position":
        rep = observed.repeat_interleave(kk, dim=0)
        rows, resid, noise = prior.forcing_rows(rep, cand.reshape(-1).long())
        rows, resid = rows.reshape(b, kk, *rows.shape[1:]), resid.reshape(b, kk, -1)
        return ev.frames_information(rows, resid, noise, *observed.shape[1:], prior.frame_rho)
    if b == 1:  # the kk candidates as a batch of placements of the one observation
        return ev.position_frames(prior, observed.unsqueeze(1), cand)
    return _distinct_values_information(prior, observed, cand, with_lam)


def _kept_frames_information(prior, observed, cand, logdet_r, rows=None) -> ev.Information:
    """As `candidate_frames_information`, with lam None: the memoised factors stand for it.
    ``logdet_r``: the frames' log det R (`_noise_logdet`); ``rows``: a single item's
    candidates' (rows, prior, p0) of `candidate_set`, if kept."""
    b = cand.shape[0]
    if b == 1:
        if rows is not None:
            eta, quad = prior.position_information_rows(observed, *rows)
        else:
            place = kept_placement(prior, observed.shape[1], cand[0].long())
            eta, quad = prior.position_information_one(observed, cand, place)
        m = observed.shape[1] * observed.shape[2]
        return ev.Information(None, eta, quad, logdet_r, m)
    return _distinct_values_information(prior, observed, cand, False, logdet_r)


def _maps_ok(observed, env_info) -> bool:
    """The batched search writes its GEMMs into buffers (``out=``), which autograd does not
    follow: an observation or e* rows that need gradients take the per-value path."""
    if not torch.is_grad_enabled():
        return True
    tensors = [observed]
    if env_info is not None:
        tensors += [x for x in (env_info.lam, env_info.eta, env_info.quad) if x is not None]
        if torch.is_tensor(env_info.logdet):
            tensors.append(env_info.logdet)
    return not any(x.requires_grad for x in tensors)


def candidate_information(prior, observed, cand, env_info, token, logdet_r=None):
    """(ll (B, kk) or None for one candidate, the frames' Information (B, kk), chol
    (B, kk, r, r) of I + the summed Lambda or None) of the candidates cand (B, kk): through
    the memoised factors where the strategy keeps those of ``token``, else every term
    formed now (`candidate_frames_information`). ``logdet_r``: the frames' log det R
    (`_noise_logdet`) where the caller formed it (a search's rounds share it)."""
    if not memoisable(prior, token):
        info = candidate_frames_information(prior, observed, cand)
        if cand.shape[1] == 1:
            return None, info, None
        ll, chol = ev.candidates_log_evidence(info, env_info)
        return ll, info, chol
    b, kk = cand.shape
    n_obs = observed.shape[1]
    if logdet_r is None:
        logdet_r = _noise_logdet(prior, observed)
    if b > 1 and _maps_ok(observed, env_info):
        out = _batch_search(prior, observed, cand, env_info, token, logdet_r)
        if out is not None:
            return out
    e_lam = None if env_info is None else env_info.lam[0]
    if b == 1 and kk > 1 and prior.rank < strategies.VIEW_RANK:
        # a single prediction: its candidates' rows and factors in one memo entry
        got = candidate_set(prior, n_obs, cand, e_lam, token)
        if got is not None:
            *rows, chol, logdet_c, cinv = got
            info = _kept_frames_information(prior, observed, cand, logdet_r, rows)
            # eta^T C^-1 eta with the kept C^-1 (from the factor)
            ll, _ = ev.candidates_log_evidence(info, env_info, logdet_chol=logdet_c, cinv=cinv)
            return ll, info, chol
    info = _kept_frames_information(prior, observed, cand, logdet_r)
    if kk == 1:
        return None, info, None
    if b == 1 and prior.rank >= strategies.VIEW_RANK:
        # large factors: read each kept one in place (copying 26 of them out would cost
        # more than the solves)
        views = _chol_views(prior, n_obs, cand[0].long().tolist(), e_lam, token)
        if views is not None:
            ll, _ = ev.candidates_log_evidence(info, env_info, factors=views)
            return ll, info, None
    chol, logdet_c = candidate_chols(prior, n_obs, cand, e_lam, token)
    ll, _ = ev.candidates_log_evidence(info, env_info, chol, logdet_c)
    return ll, info, chol


def _batch_search(prior, observed, cand, env_info, token, logdet_r):
    """The search of a batch: everything per candidate value (the maps, the factors, C^-1)
    is memoised and applied to the items that have it, one GEMM each; None where the maps
    do not fit the budget."""
    b, kk = cand.shape
    n_obs, n = observed.shape[1], observed.shape[2]
    m = n_obs * n

    def maps(uniq):
        return kept_batch_maps(prior, n_obs, uniq)

    n_, r_ = len(prior.observed_dofs), prior.rank
    # one kept map's row as the memo's layout counts it (its mask byte included), so that
    # both agree on whether the maps are kept
    row = 1 + (m + n_ + 2) * (r_ + 1 + n_) * observed.element_size()
    if row > prior.strategy.max_bytes // 8:
        return None  # the maps are not kept: the per-value path
    if kk == 1:
        eta, quad, _ = prior.position_information_batch(observed, cand, maps)
        return None, ev.Information(None, eta, quad, logdet_r, m), None
    e_lam = None if env_info is None else env_info.lam[0]
    uniq, inv = torch.unique(cand.long(), return_inverse=True)
    _, logdet_u, cinv_u = candidate_chols(prior, n_obs, uniq, e_lam, token, inverse=True)
    r = cinv_u.shape[-1]
    e_eta = (
        torch.zeros((b, r), dtype=observed.dtype, device=observed.device)
        if env_info is None
        else env_info.eta
    )
    eta, quad, q = prior.position_information_batch(observed, cand, maps, (e_eta, cinv_u))
    info = ev.Information(None, eta, quad, logdet_r, m)
    logdet_c = logdet_u.index_select(0, inv.reshape(-1)).reshape(b, kk)
    ll, _ = ev.candidates_log_evidence(info, env_info, logdet_chol=logdet_c, eta_cinv_eta=q)
    return ll, info, None


def chosen_chol(prior, n_obs, t_star, env_info, token):
    """The factor (B, r, r) of the chosen t* (B,) on the memo's route (kept, or formed now
    where nothing is kept), or None off it (the search's own factor stands)."""
    if not memoisable(prior, token):
        return None
    e_lam = None if env_info is None else env_info.lam[0]
    return candidate_chols(prior, n_obs, t_star, e_lam, token)[0]


# --- the pipeline ------------------------------------------------------------------------


def conditioned(
    prior: FittedPrior,
    frames: ev.Information,
    ez: torch.Tensor | None = None,
    env_info: ev.Information | None = None,
    chol: torch.Tensor | None = None,
    frames_lam=None,
):
    """Eq 14 (and eqs 17-19): (z_mean (B, r), chol (B, r, r)) from the frames' information
    plus the e* term's (standardised e* ``ez`` (B, k); ``env_info``: its information at the
    prior mean if already formed). ``chol``: the factor of I + the summed Lambda where a
    strategy or the t* search already formed it; ``frames_lam()`` forms the frames' Lambda
    where ``frames.lam`` is None and a relinearisation needs it.

    A nonlinear likelihood is relinearised ``env_iterations`` - 1 times at the current
    posterior mean of theta (iterated EKF / Gauss-Newton), conditioning again each time."""
    if ez is not None and env_info is None:
        env_info = ev.environment(prior, ez)
    total = frames + env_info
    z_mean, chol = ev.condition(total, chol)
    if ez is None:
        return z_mean, chol
    for _ in range(1, prior.env_iterations):
        if frames.lam is None:
            frames = ev.Information(frames_lam(), frames.eta, frames.quad, frames.logdet, frames.m)
        theta_hat = prior.theta_mean + z_mean @ prior.theta_factor.T
        relin = ev.environment(prior, ez, theta_hat)
        z_mean, chol = ev.condition(frames + relin)
    return z_mean, chol


def search_phase(
    prior: FittedPrior, observed: torch.Tensor, env_info, token, information=True, t_star=None
):
    """The phase: where the prior searches globally (``phase_search`` "global", or "auto" in
    position space) the t* of largest posterior probability over the admissible range
    (`_global_search`); else eq 5 by open-end DTW, then (``phase_refine > 0``) the t* that
    maximises the log evidence of the observation (and e*) among candidates around it. A
    known ``t_star`` (B,) long replaces the search: its information alone is formed.

    Returns (PhaseEstimate, the frames' Information at that t* (lam None where the strategy
    keeps the factor), chol): chol (B, r, r) is the Cholesky factor of I + the summed Lambda
    where the search formed it or the strategy keeps it, else None."""
    if t_star is not None:
        pe = PhaseEstimate(t_star=t_star, phase=prior.phase_of(t_star), cost=None)
        cand = t_star.to(observed.dtype).unsqueeze(-1)
    elif prior.phase_refine > 0 and prior.searches_globally:
        return _global_search(prior, observed, env_info, token, information)
    else:
        pe = prior.dtw(observed)
        if not (prior.phase_refine > 0 or information):
            return pe, None, None
        t_dtw = pe.t_star.to(observed.dtype)
        cand = prior.candidates(t_dtw) if prior.phase_refine > 0 else t_dtw.unsqueeze(-1)
    best, info, chol = _pick(prior, observed, cand, env_info, token)
    if t_star is None and prior.phase_refine > 0:  # the refinement's choice
        pe = PhaseEstimate(t_star=best, phase=prior.phase_of(best), cost=pe.cost)
    if not information:
        return pe, None, None
    if chol is None:
        chol = chosen_chol(prior, observed.shape[1], pe.t_star, env_info, token)
    return pe, info, chol


def _pick(prior, observed, cand, env_info, token, log_prior=None, logdet_r=None):
    """(t* (B,) long, the frames' Information there, chol or None) of the candidate of
    largest log evidence (plus ``log_prior`` (B, kk), the phase prior) among cand (B, kk);
    ``logdet_r`` as `candidate_information` takes it."""
    b = observed.shape[0]
    chunk = 1 if b == 1 else batch_chunk(prior, observed, cand, token)
    if chunk >= b:  # one chunk (a single prediction always): no slicing, nothing to join
        ll, info, chol = candidate_information(prior, observed, cand, env_info, token, logdet_r)
        pick, info, chol = _best_candidate(ll, info, chol, log_prior)
    else:
        parts = []
        for i in range(0, b, chunk):
            sl = slice(i, i + chunk)
            ext = None if env_info is None else env_info.select(sl)
            bias = None if log_prior is None else log_prior[sl]
            parts.append(
                _best_candidate(
                    *candidate_information(prior, observed[sl], cand[sl], ext, token, logdet_r),
                    bias,
                )
            )
        infos = [p[1] for p in parts]
        pick = _cat(
            [
                p if torch.is_tensor(p) else torch.full_like(x.quad, p, dtype=torch.long)
                for p, x in zip([p[0] for p in parts], infos, strict=True)
            ]
        )
        chol = None if any(p[2] is None for p in parts) else _cat([p[2] for p in parts])
        logdet = infos[0].logdet
        if torch.is_tensor(logdet) and logdet.dim():
            logdet = _cat([x.logdet for x in infos])
        info = ev.Information(
            None if any(x.lam is None for x in infos) else _cat([x.lam for x in infos]),
            _cat([x.eta for x in infos]),
            _cat([x.quad for x in infos]),
            logdet,
            infos[0].m,
        )
    if isinstance(pick, int):
        best = cand[:, pick].long()
    else:
        best = cand.gather(1, pick.unsqueeze(-1)).squeeze(-1).long()
    return best, info, chol


# the refinement rounds of the global search: offsets of the best t* so far, in steps
_ROUND = torch.arange(-3, 4)
# the phase prior's admissible range: rates within this many spreads of the typical one
# (a prior density below exp(-8) of its peak): the coarse grid's span. Many frames can outweigh
# that, so DTW's estimate is tried wherever it lies and the rounds may leave the range
_PRIOR_SDS = 4.0


def _global_search(prior, observed, env_info, token, information=True):
    """The t* of largest posterior probability over the admissible range: the log evidence
    of the frames (and e*) plus the phase prior's log density
    (`FittedPrior.phase_log_prior`), coarse to fine.

    The admissible range is 2 ... T, narrowed by the phase prior (where the demonstrations'
    raw lengths gave one) to the t* whose rate lies within `_PRIOR_SDS` of its spread
    of the typical rate. Where it holds at most ``phase_candidates`` whole frames, each is
    tried. Otherwise the coarse round tries ``phase_candidates`` values spread evenly over
    it, the phase prior's centre and open-end DTW's estimate (eq 5) wherever it lies in
    2 ... T; each later round tries the best so far and 3 values either side of it (in
    2 ... T), at a quarter of the last round's spacing, down to whole frames. A t* that is
    never the best of a round is never looked at closely: the coarse spacing is the
    resolution at which the evidence must single out the region."""
    b, n_obs = observed.shape[0], observed.shape[1]
    dtype, device = observed.dtype, observed.device
    lo, hi = prior.admissible_range(n_obs)
    k = prior.phase_candidates
    pe = None
    if hi - lo + 1 <= k:
        cand = torch.arange(lo, hi + 1, dtype=dtype, device=device).expand(b, -1)
        step = 1.0
    else:
        pe = prior.dtw(observed)
        grid = even_grid(lo, hi, k, dtype, device)
        extra = [pe.t_star.to(dtype).unsqueeze(-1)]
        centre = prior.phase_centre(n_obs)
        if centre is not None:
            extra.append(torch.full((b, 1), centre, dtype=dtype, device=device))
        # DTW's estimate wherever it lies: a partner faster or slower than the phase prior
        # expects puts it outside the range, where enough frames outweigh the prior
        cand = torch.cat([grid.expand(b, k), *extra], 1).round_().clamp_(2, prior.length)
        step = (hi - lo) / max(k - 1, 1)
    offsets = _ROUND.to(dtype=dtype, device=device)
    logdet_r = _noise_logdet(prior, observed)  # the same in every round
    while True:
        best, info, chol = _pick(
            prior, observed, cand, env_info, token, prior.phase_log_prior(n_obs, cand), logdet_r
        )
        if step <= 1:
            break
        step = max(1.0, math.ceil(step / 4))
        cand = (best.to(dtype).unsqueeze(-1) + step * offsets).clamp_(2, prior.length)
    cost = None if pe is None else pe.cost
    pe = PhaseEstimate(t_star=best, phase=prior.phase_of(best), cost=cost)
    if not information:
        return pe, None, None
    if chol is None:
        chol = chosen_chol(prior, n_obs, best, env_info, token)
    return pe, info, chol


def _best_candidate(ll, info: ev.Information, chol, log_prior=None):
    """(pick, the Information at it (B, ...), chol (B, r, r) or None) of one chunk of the
    search: the candidate of largest log evidence ``ll`` (B, kk) plus ``log_prior`` per item
    (the only one where ll is None). ``pick`` is an int where every item takes the same
    index (one item, or one candidate), else a (B,) long tensor."""
    n_i = info.eta.shape[0]
    if ll is not None and log_prior is not None:
        ll = ll + log_prior
    if ll is None:  # the single candidate
        pick, sel = 0, (slice(None), 0)
    elif n_i == 1:  # one item: plain slicing is cheaper than a gather
        pick = int(ll.argmax())
        sel = (slice(None), pick)
    else:
        pick = ll.argmax(-1)
        sel = (torch.arange(n_i, device=info.eta.device), pick)
    logdet = info.logdet
    if torch.is_tensor(logdet) and logdet.dim():
        logdet = logdet[sel]
    info = ev.Information(
        None if info.lam is None else info.lam[sel], info.eta[sel], info.quad[sel], logdet, info.m
    )
    return pick, info, None if chol is None else chol[sel]


def _cat(parts: list[torch.Tensor]) -> torch.Tensor:
    return parts[0] if len(parts) == 1 else torch.cat(parts)


def predict(
    prior: FittedPrior, z_obs: torch.Tensor, env=None, start=None, t_star=None, robot_z=None
):
    """One prediction from standardised frames (B, T', n): (z_mean (B, r), chol (B, r, r),
    mean (B, T, N), PhaseEstimate, band_key, present) where band_key = (T', token) names the
    band the strategy keeps for the chosen t*, or None, and ``present`` is the continuation
    from the present state (`eaip_torch.present`) or None (``from_present`` off).
    ``t_star`` (B,) long: a known phase, checked by `check_t_star`, used instead of
    the search; ``robot_z`` (B, N - n): the robot DoFs' measured, standardised positions at
    t*, which their future then continues from."""
    b = z_obs.shape[0]
    ez = prior.check_env(env, b) if prior.uses_env else None
    env_info, token = env_information(prior, ez)
    pe, frames, chol = search_phase(prior, z_obs, env_info, token, t_star=t_star)
    relin = ez is not None and prior.env_iterations > 1
    z_mean, chol = conditioned(
        prior,
        frames,
        ez,
        env_info,
        chol,
        frames_lam=lambda: frames_information_matrix(prior, z_obs.shape[1], pe.t_star),
    )
    if start is None:
        mean = prior.mean_default_start(z_mean, z_obs[:, 0])
        y0 = None
    else:
        y0 = prior.start_positions(z_obs[:, 0], start)
        mean = prior.mean_trajectory(y0, z_mean)
    present = None
    if prior.from_present or robot_z is not None:
        ts = pe.t_star.long()
        if prior.from_present:
            # from the start the rollout starts from: a start given, or the first frame
            y_obs = None if y0 is None else y0[:, list(prior.observed_dofs)]
            present = pr.observed_present(prior, z_obs, ts, y_obs)
        if robot_z is not None:
            if y0 is None:
                y0 = prior.start_positions(z_obs[:, 0])
            present = pr.merge(present, pr.robot_present(prior, robot_z, ts, y0))
        mean = pr.apply_mean(prior, present, mean, z_mean)
    kept = keeps(prior, token) and not relin
    band_key = (z_obs.shape[1], token) if kept else None
    return z_mean, chol, mean, pe, band_key, present


def check_t_star(t_star, batch: int, length: int, device=None) -> torch.Tensor:
    """A known phase ``t_star`` (an int, or (B,) ints) as a (B,) long tensor in 2 ... T: the
    reference frame that the last observed frame is placed on (the first sits on frame 1)."""
    try:
        t = torch.as_tensor(t_star, device=device)
    except (TypeError, ValueError, RuntimeError):  # a string, None, a ragged list, ...
        raise TypeError(f"t_star must be an int or a (B,) tensor of ints, got {t_star!r}") from None
    if t.is_floating_point():
        if not bool(torch.isfinite(t).all()) or bool((t != t.round()).any()):
            raise ValueError(f"t_star must be whole reference frames, got {t_star!r}")
    elif t.dtype == torch.bool or t.is_complex():
        raise TypeError(f"t_star must be an int or a (B,) tensor of ints, got {t.dtype}")
    if t.dim() > 1 or (t.dim() == 1 and t.shape[0] not in (1, batch)):
        raise ValueError(
            f"t_star must be an int or have shape ({batch},) for {batch} observations, got "
            f"shape {tuple(t.shape)}"
        )
    t = t.long().reshape(-1).expand(batch).clone()
    if bool(((t < 2) | (t > length)).any()):
        raise ValueError(
            f"t_star must lie in 2 ... {length} (reference frames of the last observed frame), "
            f"got {t_star!r}"
        )
    return t


def estimate_t_star(prior: FittedPrior, z_obs: torch.Tensor, env=None) -> torch.Tensor:
    """t* (B,) that `predict` chooses for standardised frames (B, T', n) (and e*)."""
    ez = prior.check_env(env, z_obs.shape[0]) if prior.uses_env else None
    env_info, token = env_information(prior, ez)
    return search_phase(prior, z_obs, env_info, token, information=False)[0].t_star


def log_evidence_at(prior: FittedPrior, z_obs: torch.Tensor, t_star: torch.Tensor, env=None):
    """log p(frames (and e*) | t*) (B,): the log evidence that the phase search maximises,
    of standardised frames (B, T', n) placed for t* (B,), with the e* term where the prior
    has an environment likelihood (linearised at the prior mean, as the search does). In
    standardised units: a density of the original units subtracts T' sum log obs_scale (and
    sum log env_scale)."""
    info = ev.frames(prior, z_obs, t_star)
    if prior.uses_env:
        info = info + ev.environment(prior, prior.check_env(env, z_obs.shape[0]))
    return ev.log_evidence(info)[0]
