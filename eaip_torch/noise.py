r"""Noise levels from the data: ``noise_var="auto"`` and ``env_noise_var="auto"``.

sigma^2 (eq 10, relative to each DoF's variance) and sigma_e^2 (eq 16, relative to each env
dimension's variance) are chosen at ``fit`` by empirical Bayes on held-out demonstrations:
the values under which the model, fitted without a demonstration, gives the highest
predictive density to the rest of that demonstration after seeing its beginning.

The held-out objective
----------------------
* **Folds.** Leave-one-out over the S demonstrations up to [`LOO_MAX`][eaip_torch.noise.LOO_MAX] of
  them, else [`K_FOLDS`][eaip_torch.noise.K_FOLDS] seeded folds, with at most
  [`MAX_SCORED`][eaip_torch.noise.MAX_SCORED] held-out demonstrations scored in all (a seeded
  choice, spread over the folds). Each fold's prior (mean, factor, start state, and the default
  linear environment regression) is fitted in closed form on the other demonstrations, as ``fit``
  fits the final one. The per-DoF standardisation (and e's) is held at its full-data value, so that
  sigma^2 means the same in every fold.
* **What is observed.** The model's own ``observed_dofs`` (the partner's), over the first
  fraction f of each held-out demonstration, f in [`FRACTIONS`][eaip_torch.noise.FRACTIONS] (0.1,
  0.3, 0.5: the first half of a movement, where an IP is used, since it predicts the rest from an
  early observation; fixed, not tuned), ending at its true phase t* = 1 + f (T - 1), at the frame
  rate of the fold's held-out demonstrations (``round(f (L - 1)) + 1`` frames for their mean raw
  length L, read off the time-aligned demonstrations), plus e* (EaIP). ``predict``'s own phase
  search (DTW and the evidence refinement, at the search's starting noise levels) places them, and
  they become position or forcing rows as in ``predict`` (`frames`): the phase is part of the
  prediction, so its errors are part of what sigma^2 must cover.
* **What is scored.** Everything that was not observed: every DoF at each of
  [`SCORED_FRAMES`][eaip_torch.noise.SCORED_FRAMES] evenly spaced reference frames, where it lies
  after t* (the observed DoFs' future) or belongs to a DoF that is not observed (the robot's,
  throughout), each from the start ``predict`` uses (the observed DoFs at their first frame, the
  others at the mean start). A DoF that never moves in the demonstrations (one value, to rounding:
  a gripper never opened) is not scored: every sigma^2 predicts its one value, and its density
  would only grow as sigma^2 shrinks. The score is the mean *marginal* log predictive density, log
  N(y; mean, band^2), with the mean and band of eq 14 (the posterior spread of the rollout plus
  sigma^2), in standardised units: the band is what a user reads, and a marginal score is robust
  to what the iid noise of eq 10 gets wrong (the residuals of a smooth trajectory are correlated;
  the joint density counts hundreds of them as independent and chose sigma^2 ~1e-5 on the clean
  toy, where the band then covered a third of the truth).
* **The frames' correlation** (``frame_correlation="auto"``): the frames' residual is AR(1)
  across frames (rho = (kappa - 1) / (kappa + 1), stationary variance sigma^2), so kappa is
  scored by the same objective, each value with the prefixes' rows whitened by it. sigma^2
  and kappa are searched jointly (both set the frames' pull, sigma^2 the band too): a grid of
  [`GRID`][eaip_torch.noise.GRID] x [`KAPPA_GRID`][eaip_torch.noise.KAPPA_GRID] points over
  [`NOISE_RANGE`][eaip_torch.noise.NOISE_RANGE] x
  [`CORRELATION_RANGE`][eaip_torch.noise.CORRELATION_RANGE] (log10), then
  [`FINE`][eaip_torch.noise.FINE] x [`FINE`][eaip_torch.noise.FINE] around the best. A held-out
  demonstration leaves the span of the others by a smooth deviation, which independent frames
  would count once per frame and fit.
* **The search.** A 1-D search in log10 space per quantity: a grid of
  [`GRID`][eaip_torch.noise.GRID] points (0.5 decade apart) over
  [`NOISE_RANGE`][eaip_torch.noise.NOISE_RANGE] (sigma^2) or
  [`ENV_RANGE`][eaip_torch.noise.ENV_RANGE] (sigma_e^2), then [`FINE`][eaip_torch.noise.FINE] points
  over the decade around the best. With both "auto", in turn: sigma^2 with sigma_e^2 at the
  regression's leave-one-out estimate, then sigma_e^2 at that sigma^2, then sigma^2 again at the
  chosen sigma_e^2 where it moved (coordinate ascent, one round; at an unchanged sigma_e^2 the
  search would find the same). A chosen value on the edge of its range is kept (and reported:
  ``at_edge``).

``cov_reg="auto"`` (opt-in, see
[`InteractionPrimitive`][eaip_torch.primitives.InteractionPrimitive]): the same objective, its noise
searches run once per shrinkage of [`COV_REG_GRID`][eaip_torch.noise.COV_REG_GRID] (0, none, among
them) on fold priors with that shrinkage, the best kept. The held-out phases are found once, under
the unshrunk fold priors, and reused for every shrinkage. With S - 1 < dim theta a held-out
demonstration leaves the span of the others, which only a shrinkage's band covers; the price is a
latent size of about dim theta in every prediction.

Why this objective: it is the model's own probability of what it is asked to predict, from
what it will be shown, on demonstrations it did not see. sigma^2 plays two parts at once (how
much the frames pull the posterior, and the width of the band); a held-out density scores
both, where an error alone would only score the first.

What it does not cover: a likelihood other than the default linear one is not refitted per
fold (a learned one can take seconds): its h, fitted on all demonstrations, gives the e*
term of every fold, and its own sigma_e^2 is used, not searched. ``env_iterations > 1``
relinearisation is not part of the objective (the e* rows are linearised at each fold's
prior mean).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from . import engine, present
from . import evidence as ev
from ._checks import constant_spread
from ._grid import even_grid
from .strategy import PerCall

FRACTIONS = (0.1, 0.3, 0.5)
LOO_MAX = 10
# fewer demonstrations leave a fold without spread: "auto" then keeps the search's start
# values (sigma^2 = FALLBACK_NOISE_VAR, sigma_e^2 the regression's leave-one-out residual)
MIN_DEMOS = 3
FALLBACK_NOISE_VAR = 1e-2
K_FOLDS = 10
MAX_SCORED = 20
NOISE_RANGE = (-5.0, 1.0)  # log10 sigma^2
ENV_RANGE = (-4.0, 2.0)  # log10 sigma_e^2
GRID = 13
FINE = 9
# kappa (frame_correlation="auto"): log10 kappa over [0, 3], 0.5 decade apart: 1 (independent
# frames, the paper's eq 10) to a residual that stays correlated over 1000 frames
CORRELATION_RANGE = (0.0, 3.0)
KAPPA_GRID = 7
SCORED_FRAMES = 64
# cov_reg="auto" tries these shrinkages (fractions of each parameter's variance), 0 (none)
# first, then a decade apart up to 1 (as much shrinkage as spread): each with its own
# noise search, the best held-out objective kept
COV_REG_GRID = (0.0, 1e-3, 1e-2, 1e-1, 1.0)

AUTO = "auto"


@dataclass(frozen=True)
class NoiseSelection:
    """What ``fit`` chose for ``noise_var`` / ``env_noise_var`` = "auto", and why.

    ``noise_var`` (sigma^2) and ``env_noise_var`` (sigma_e^2, EaIP; None for the IP) are the
    values in effect (chosen or fixed); ``chosen`` names those that were searched. Each
    searched quantity has a curve: ``curves[name] = (values (G,), objective (G,))``, the
    held-out log predictive density per predicted value at each tried value (its last
    pass), sorted by value. ``n_folds`` folds, ``n_scored`` held-out demonstrations scored at
    the observed ``fractions``; ``seconds`` the time the search took (0 after a load)."""

    noise_var: float
    env_noise_var: float | None
    chosen: tuple[str, ...]
    curves: dict = field(default_factory=dict)
    n_folds: int = 0
    n_scored: int = 0
    fractions: tuple[float, ...] = FRACTIONS
    seconds: float = 0.0
    cov_reg: float | None = None
    score: float = math.nan
    frame_correlation: float = 1.0

    def _value(self, name: str) -> float:
        return {
            "noise_var": self.noise_var,
            "env_noise_var": self.env_noise_var,
            "frame_correlation": self.frame_correlation,
        }.get(name, self.cov_reg)

    @property
    def at_edge(self) -> dict[str, bool]:
        """Per searched quantity: whether its choice lies on the edge of the searched range
        (for cov_reg: its largest value; 0, no shrinkage, is a value like any other)."""
        out = {}
        for name, (_values, _) in self.curves.items():
            if name == "cov_reg":
                out[name] = self.cov_reg >= COV_REG_GRID[-1]
                continue
            lv = math.log10(self._value(name))
            if name == "frame_correlation":  # 1 (independent frames) is a value, not an edge
                out[name] = lv >= CORRELATION_RANGE[1] - 1e-9
                continue
            lo, hi = NOISE_RANGE if name == "noise_var" else ENV_RANGE
            out[name] = lv <= lo + 1e-9 or lv >= hi - 1e-9
        return out

    def objective(self, name: str = "noise_var") -> float:
        """The held-out objective at the chosen value of ``name``."""
        values, obj = self.curves[name]
        v = self._value(name)
        return float(obj[int((values - v).abs().argmin())])

    def as_dict(self) -> dict:
        """JSON-able: the values, what was searched, the curves as lists."""
        return {
            "noise_var": self.noise_var,
            "frame_correlation": self.frame_correlation,
            "env_noise_var": self.env_noise_var,
            "cov_reg": self.cov_reg,
            "chosen": list(self.chosen),
            "objective": "held-out log p(rest | first fraction, e*) per predicted value",
            "fractions": list(self.fractions),
            "n_folds": self.n_folds,
            "n_scored": self.n_scored,
            "seconds": self.seconds,
            "at_edge": self.at_edge,
            "curves": {
                k: {"values": v.tolist(), "objective": o.tolist()}
                for k, (v, o) in self.curves.items()
            },
        }


def folds_of(s: int, seed: int = 0) -> list[list[int]]:
    """The held-out sets: leave-one-out up to [`LOO_MAX`][eaip_torch.noise.LOO_MAX] demonstrations,
    else
    [`K_FOLDS`][eaip_torch.noise.K_FOLDS] seeded folds."""
    if s <= LOO_MAX:
        return [[i] for i in range(s)]
    perm = torch.randperm(s, generator=torch.Generator().manual_seed(seed)).tolist()
    return [perm[i::K_FOLDS] for i in range(K_FOLDS)]


def _scored(folds: list[list[int]], seed: int = 0) -> list[list[int]]:
    """At most [`MAX_SCORED`][eaip_torch.noise.MAX_SCORED] held-out demonstrations in all, spread
    over the folds."""
    total = sum(len(f) for f in folds)
    if total <= MAX_SCORED:
        return folds
    g = torch.Generator().manual_seed(seed + 1)
    per = max(1, MAX_SCORED // len(folds))
    out = []
    for f in folds:
        pick = torch.randperm(len(f), generator=g)[:per].tolist()
        out.append([f[i] for i in sorted(pick)])
    return out


def _interp(z: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """z (T, n) at fractional indices idx (K,), linearly."""
    t = z.shape[0]
    lo = idx.floor().long().clamp(0, t - 2)
    frac = (idx - lo.to(idx.dtype)).clamp(0, 1).unsqueeze(-1)
    return z[lo] + frac * (z[lo + 1] - z[lo])


def _scored_frames(t: int, k: int) -> torch.Tensor:
    """k evenly spaced reference frames (the first and last included) at which the rest is
    scored: the objective is a mean over values, which a subsample of a smooth trajectory
    estimates, and its cost no longer grows with T."""
    return even_grid(0, t - 1, min(t, k)).round().long().unique()


def _unit_terms(
    prior,
    zs: torch.Tensor,
    length: float,
    ez,
    fractions,
    frames,
    phase_prior,
    phases=None,
    varying=None,
):
    """What the held-out demonstrations of one fold give: a list, per fraction and
    demonstration, of (the prefix's unit-noise Information, the rows (m, r), residuals (m,)
    and 0/1 weights (m,) of the values scored (every DoF at ``frames``; weight 1 where not
    observed), the e* term or None). zs (B, T, N) and ez (B, k) standardised; ``length``
    the raw length at whose frame rate the prefixes are observed (the fold's mean, so that
    the fold's demonstrations are observed for as many frames and their phase is found in
    one batched call); the prior was built with noise_var = 1 (and sigma_e^2 = 1 where it
    is searched). ``phases``: a dict fraction -> t* (B,) of these demonstrations, used where
    it has the fraction and filled where it has not (cov_reg="auto" finds the phases once,
    under the unshrunk fold priors, for every shrinkage it tries). ``varying`` (N,) bool:
    the DoFs scored (None: all); a DoF that never moves in the demonstrations is not: its
    held-out values are its one value, which every sigma^2 predicts, and their density
    would only grow as sigma^2 shrinks."""
    b, t, n_dofs = zs.shape
    od = list(prior.observed_dofs)
    r = prior.rank
    dtype = zs.dtype
    # every DoF's rows and residuals at the scored frames, standardised, from predict's start
    scale_tn = prior.scale.repeat(t)
    rows_k = (prior.mean_map[:r] / scale_tn).T.reshape(t, n_dofs, r)[frames]  # (K, N, r)
    rows_all = rows_k.reshape(-1, r)
    all_dofs = list(range(n_dofs))
    z0 = torch.zeros((b, r), dtype=dtype)
    mean0 = prior.mean_default_start(z0, zs[:, 0, od])  # (B, T, N) original units
    offset0 = ((mean0 - prior.loc) / prior.scale)[:, frames]  # (B, K, N) at z = 0
    resid_all = (zs[:, frames] - offset0).reshape(b, -1)
    unobserved = torch.ones(n_dofs, dtype=torch.bool)
    unobserved[od] = False
    env = None if ez is None else ev.environment(prior, ez)
    # predict's t* search takes e* in original units
    e_orig = None if ez is None else ez * prior.env_scale + prior.env_loc
    out = []
    for f in fractions:
        t_star = 1.0 + f * (t - 1)
        n_obs = max(3, round(f * (float(length) - 1)) + 1)
        ts = torch.full((b,), t_star, dtype=dtype)
        idx = prior.placement_indices(n_obs, ts[:1])[0]
        obs = torch.stack([_interp(z[:, od], idx) for z in zs])  # (B, n_obs, n)
        # t* as predict finds it (DTW and the evidence refinement), under phase_prior's noise
        if phases is not None and f in phases:
            est = phases[f]
        else:
            est = engine.estimate_t_star(phase_prior, obs, e_orig)
            if phases is not None:
                phases[f] = est
        pre = _Prefix(prior, obs, est.to(dtype))
        after = frames > t_star - 1  # reference frames after the last observed one
        scored = unobserved[None, :] | after[:, None]
        if varying is not None:
            scored = scored & varying[None, :]
        weight = scored.to(dtype).reshape(-1)
        # the prediction scored is predict's: continued from the present where it is
        now = present.observed_present(prior, obs, est.long()) if prior.from_present else None
        for i in range(b):
            sel = slice(i, i + 1)
            rows_i, resid_i = rows_all, resid_all[i]
            if now is not None:
                rows_c, off_c = present.rows_at(
                    prior, now.select(sel), frames, all_dofs, rows_k, offset0[sel]
                )
                rows_i = rows_c[0].reshape(-1, r)
                resid_i = (zs[i, frames] - off_c[0]).reshape(-1)
            out.append(
                (
                    pre.select(sel),
                    rows_i,
                    resid_i,
                    weight,
                    None if env is None else env.select(sel),
                )
            )
    return out


class _Prefix:
    """The observed prefix of held-out demonstrations (B, T', n) as the frames' rows before
    the AR(1) whitening (the fold prior has independent frames): ``info(kappa)`` gives their
    unit-noise Information under the frames' correlation kappa (`FittedPrior.position_rows`),
    so that kappa is searched without placing the frames again."""

    def __init__(self, prior, obs, t_star):
        # the fold priors are built at kappa = 1 (FittedPrior.position_rows: W the identity)
        if prior.obs_space == "position":
            idx = prior.placement_indices(obs.shape[-2], t_star)
            self.rows, self.resid, self.noise = prior.position_rows(obs, idx, obs[..., 0, :])
        else:
            self.rows, self.resid, self.noise = prior.forcing_rows(obs, t_star)
        self.n_obs, self.n = obs.shape[-2], obs.shape[-1]

    def select(self, sel) -> _Prefix:
        out = _Prefix.__new__(_Prefix)
        out.rows, out.resid, out.noise = self.rows[sel], self.resid[sel], self.noise
        out.n_obs, out.n = self.n_obs, self.n
        return out

    def info(self, kappa: float) -> ev.Information:
        rho = ev.ar1_rho(kappa)
        b, r = self.rows.shape[0], self.rows.shape[-1]
        rows = ev.whiten_frames(self.rows.reshape(b, self.n_obs, self.n, r), rho, 1)
        resid = ev.whiten_frames(self.resid.reshape(b, self.n_obs, self.n), rho, 1)
        return ev.frames_information(
            rows.reshape(b, -1, r), resid.reshape(b, -1), self.noise, self.n_obs, self.n, rho
        )


def _stack(infos: list[ev.Information]) -> ev.Information:
    """Items of one latent size as one batch (P, ...); m becomes a (P,) tensor."""
    dtype = infos[0].eta.dtype

    def flat(x):
        return x.reshape(-1) if torch.is_tensor(x) else torch.tensor([x], dtype=dtype)

    return ev.Information(
        torch.cat([i.lam.reshape(-1, *i.lam.shape[-2:]) for i in infos]),
        torch.cat([i.eta.reshape(-1, i.eta.shape[-1]) for i in infos]),
        torch.cat([flat(i.quad) for i in infos]),
        torch.cat([flat(i.logdet).expand(i.quad.numel()) for i in infos]),
        torch.cat([torch.full((i.quad.numel(),), float(i.m), dtype=dtype) for i in infos]),
    )


def _times(info: ev.Information, c: float) -> ev.Information:
    """The information of the same rows at noise variances multiplied by 1 / c (c > 0)."""
    return ev.Information(
        info.lam * c, info.eta * c, info.quad * c, info.logdet - info.m * math.log(c), info.m
    )


def _none_like(info: ev.Information) -> ev.Information:
    """No rows: the zero information of info's batch and latent size."""
    z = torch.zeros_like(info.quad)
    return ev.Information(torch.zeros_like(info.lam), torch.zeros_like(info.eta), z, z, z)


class FixedPart:
    """What a scan's fixed information and rows give before any varying term: the factor
    I + Lambda_f = L L^T and the solves L^-1 eta_f, L^-1 g. Formed once and shared by the
    scans of every varying term at that fixed term (every kappa of a sigma_e^2)."""

    def __init__(self, fixed: ev.Information, rows: torch.Tensor):
        self.chol = ev._latent_precision_cholesky(fixed.lam)
        self.eta = self.solve(fixed.eta.unsqueeze(-1))  # (P, r, 1)
        self.rows = self.solve(rows.transpose(-1, -2))  # (P, r, m)

    def solve(self, x: torch.Tensor) -> torch.Tensor:
        return torch.linalg.solve_triangular(self.chol, x, upper=False)


class PredictiveScan:
    """The posterior predictive of given rows, at many noise scales, for one
    eigendecomposition per item (instead of one Cholesky per item and scale).

    The latent information is ``fixed + varying`` with the varying rows' noise variances
    multiplied by s. With I + Lambda_f = L L^T and L^-1 Lambda_v L^-T = Q diag(l) Q^T, the
    posterior precision is C(s) = L Q D(s) Q^T L^T, D(s) = I + diag(l) / s, so for a row g
    (standardised units) the predictive mean g^T C^-1 eta(s) = a^T (x / D) and the variance
    g^T C^-1 g = a^T (a / D), with a = Q^T L^-1 g and x = Q^T L^-1 (eta_f + eta_v / s): eq 14
    in information form (`condition`), exactly; a test holds them equal. ``fixed`` is the
    fixed information or its `FixedPart` (with ``rows`` None): the scans of one fixed term
    share its factor and solves."""

    def __init__(self, fixed, varying: ev.Information, rows: torch.Tensor | None = None):
        part = fixed if isinstance(fixed, FixedPart) else FixedPart(fixed, rows)
        half = part.solve(varying.lam)
        m = part.solve(half.transpose(-1, -2))
        lam, q = torch.linalg.eigh(0.5 * (m + m.transpose(-1, -2)))
        self.lam = lam.clamp_min(0)  # Lambda_v is PSD; rounding only takes it below 0
        qt = q.transpose(-1, -2)
        self.wf = (qt @ part.eta).squeeze(-1)
        self.wv = (qt @ part.solve(varying.eta.unsqueeze(-1))).squeeze(-1)
        # (P, r, m); its square is formed where it is used: a search keeps a scan per kappa,
        # and at r = 273, m = 832 each copy is 109 MB
        self.a = qt @ part.rows

    def __call__(self, s: torch.Tensor):
        """(mean (P, G, m), latent variance (P, G, m)) of the rows at noise scales s (G,)."""
        d = 1 + self.lam[:, None, :] / s[None, :, None]  # (P, G, r)
        coef = (self.wf[:, None, :] + self.wv[:, None, :] / s[None, :, None]) / d
        mean = coef @ self.a
        var = (1 / d) @ self.a.square()
        return mean, var


class _Objective:
    """The held-out objective of the module docstring, over sigma^2, kappa (the frames'
    AR(1) correlation) or sigma_e^2: the frames' whitened rows condition at noise sigma^2,
    the band adds sigma^2."""

    def __init__(self, groups, n_values: float, env_search: bool):
        # per latent size: (prefix info as a function of kappa, rows, resid, weight, env
        # info or None), unit noise
        self.groups = groups
        self.n_values = n_values
        self.env_search = env_search
        self._pre: dict = {}
        self._scans: dict = {}
        self._fixed: dict = {}
        self._at: float | None = None  # the sigma_e^2 that _scans and _fixed are for

    def _prefix(self, g: int, kappa: float) -> ev.Information:
        key = (g, float(kappa))
        if key not in self._pre:
            self._pre[key] = self.groups[g][0](float(kappa))
        return self._pre[key]

    def _score(self, scans, frames_noise, band):
        """f(v (G,)) with the frames' noise scale frames_noise(v) and the band's band(v)."""

        def f(v: torch.Tensor) -> torch.Tensor:
            total = torch.zeros_like(v)
            s, b = frames_noise(v), band(v)
            for scan, resid, weight in scans:
                mean, var = scan(s)
                var = var + b[None, :, None]
                nll = torch.log(2 * math.pi * var) + (resid[:, None, :] - mean).square() / var
                total = total - 0.5 * (nll * weight[:, None, :]).sum((0, 2))
            return total / self.n_values

        return f

    def _frames_scans(self, se2: float, kappa: float, keep: bool = True):
        """The scans at (se2, kappa), kept for later calls where ``keep``."""
        key = (float(se2), float(kappa))
        if key in self._scans:
            return self._scans[key]
        if self._at != key[0]:  # kept for one sigma_e^2 at a time
            self._scans, self._fixed, self._at = {}, {}, key[0]
        scans = []
        for g, (_pre, rows, resid, weight, env) in enumerate(self.groups):
            pre = self._prefix(g, kappa)
            if g not in self._fixed:  # the same for every kappa at this sigma_e^2
                if env is None:
                    fixed = _none_like(pre)
                else:
                    fixed = _times(env, 1.0 / se2) if self.env_search else env
                self._fixed[g] = FixedPart(fixed, rows)
            scans.append((PredictiveScan(self._fixed[g], pre), resid, weight))
        if keep:
            self._scans[key] = scans
        return scans

    def over_noise(self, se2: float, kappa: float = 1.0, scans=None):
        """The objective as a function of sigma^2 (G,), at sigma_e^2 = se2 and kappa (of
        ``scans``, those of (se2, kappa), where given)."""
        if scans is None:
            scans = self._frames_scans(se2, kappa)
        return self._score(scans, lambda v: v, lambda v: v)

    def over_pairs(self, se2: float):
        """The objective as a function of pairs (sigma^2 (G,), kappa (G,)), at sigma_e^2 =
        se2: one scan per item and kappa for every sigma^2 paired with it. The scans of a
        kappa are kept for later calls, except with ``transient=True`` (a grid whose kappas
        are not asked for again, but for its best one): of the kappas it newly scans, only
        the one with the highest value is kept, so a search holds its coarse grid and one
        more kappa's scans at a time, not every kappa's."""

        def f(v: torch.Tensor, k: torch.Tensor, transient: bool = False) -> torch.Tensor:
            out = torch.empty_like(v)
            best = None  # (value, kappa, scans) of the best kappa newly scanned
            for kv in torch.unique(k).tolist():
                sel = k == kv
                new = transient and (float(se2), float(kv)) not in self._scans
                scans = self._frames_scans(se2, kv, keep=not new)
                vals = self.over_noise(se2, kv, scans)(v[sel])
                out[sel] = vals
                if new:
                    top = float(torch.nan_to_num(vals.detach(), nan=-math.inf).max())
                    if best is None or top > best[0]:
                        best = (top, kv, scans)
                    del scans
            if best is not None:
                self._scans[(float(se2), float(best[1]))] = best[2]
            return out

        return f

    def over_env(self, s2: float, kappa: float = 1.0):
        """The objective as a function of sigma_e^2 (G,), at sigma^2 = s2 and kappa."""
        scans = [
            (PredictiveScan(_times(self._prefix(g, kappa), 1.0 / s2), env, rows), resid, weight)
            for g, (_pre, rows, resid, weight, env) in enumerate(self.groups)
        ]
        return self._score(scans, lambda v: v, lambda v: torch.full_like(v, s2))


def _search(f: Callable[[torch.Tensor], torch.Tensor], lo: float, hi: float):
    """(best value, values (G,), objective (G,)): the grid, then a finer one around its best."""
    grid = even_grid(lo, hi, GRID)
    vals = f(10.0**grid)
    step = (hi - lo) / (GRID - 1)
    i = int(torch.nan_to_num(vals, nan=-math.inf).argmax())
    fine = even_grid(max(lo, float(grid[i]) - step), min(hi, float(grid[i]) + step), FINE)
    fv = f(10.0**fine)
    allg, allv = torch.cat([grid, fine]), torch.cat([vals, fv])
    order = allg.argsort()
    allg, allv = allg[order], allv[order]
    keep = torch.ones_like(allg, dtype=torch.bool)
    keep[1:] = allg[1:] - allg[:-1] > 1e-12
    allg, allv = allg[keep], allv[keep]
    j = int(torch.nan_to_num(allv, nan=-math.inf).argmax())
    return float(10.0 ** allg[j]), 10.0**allg, allv


def _search_pair(f, lo: float, hi: float, klo: float, khi: float):
    """(best sigma^2, best kappa, objective over sigma^2 at the best kappa, and over kappa at
    the best sigma^2, each (values (G,), objective (G,))): the joint grid (GRID x KAPPA_GRID,
    log10 spaced), then a finer one (FINE x FINE) around its best. sigma^2 and kappa are
    searched together: both set how hard the frames pull, sigma^2 the band too."""

    def grid2(gv, gk, **kw):
        vv, kk = torch.meshgrid(gv, gk, indexing="ij")  # (Gv, Gk)
        val = f(10.0 ** vv.reshape(-1), 10.0 ** kk.reshape(-1), **kw).view(vv.shape).detach()
        return torch.nan_to_num(val, nan=-math.inf)

    dt = torch.float64
    gv, gk = even_grid(lo, hi, GRID, dt), even_grid(klo, khi, KAPPA_GRID, dt)
    val = grid2(gv, gk)
    i, j = divmod(int(val.argmax()), gk.numel())
    sv, sk = (hi - lo) / (GRID - 1), (khi - klo) / (KAPPA_GRID - 1)
    fv = even_grid(max(lo, float(gv[i]) - sv), min(hi, float(gv[i]) + sv), FINE, dt)
    fk = even_grid(max(klo, float(gk[j]) - sk), min(khi, float(gk[j]) + sk), FINE, dt)
    fval = grid2(fv, fk, transient=True)  # its kappas are asked for again only at the best
    if float(fval.max()) >= float(val.max()):
        i, j = divmod(int(fval.argmax()), fk.numel())
        bv, bk = float(fv[i]), float(fk[j])
    else:
        bv, bk = float(gv[i]), float(gk[j])
    # the curves through the best pair, on the coarse grids plus the best value
    cv = torch.cat([gv, torch.tensor([bv], dtype=dt)]).unique()
    ck = torch.cat([gk, torch.tensor([bk], dtype=dt)]).unique()
    obj_v = f(10.0**cv, torch.full_like(cv, 10.0**bk))
    obj_k = f(torch.full_like(ck, 10.0**bv), 10.0**ck)
    return 10.0**bv, 10.0**bk, (10.0**cv, obj_v), (10.0**ck, obj_k)


def select_noise(
    fold_prior: Callable[[list[int]], object],
    z: torch.Tensor,
    lengths: torch.Tensor,
    ez: torch.Tensor | None,
    *,
    search_noise: bool,
    search_env: bool,
    noise_var: float,
    env_noise_var: float | None,
    search_correlation: bool = False,
    frame_correlation: float = 1.0,
    seed: int = 0,
    with_score: bool = False,
    phases: dict | None = None,
) -> NoiseSelection:
    """Choose sigma^2 (``search_noise``) and sigma_e^2 (``search_env``) by the held-out
    objective of the module docstring.

    Args:
        fold_prior: ``keep`` (indices of the training demonstrations) -> the FittedPrior
            fitted on them with noise_var = 1 (and, where sigma_e^2 is searched, sigma_e^2 =
            1), the standardisation held at its full-data value.
        z: (S, T, N) standardised time-aligned demonstrations; lengths (S,) raw lengths.
        ez: (S, k) standardised environments (EaIP) or None.
        noise_var, env_noise_var, frame_correlation: the values used where not searched (and
            the starts of those searched: the held-out phases are placed under them).
        search_correlation: also search kappa (``frame_correlation``), jointly with sigma^2
            (with ``search_noise`` only: a fixed sigma^2 keeps its kappa).
        with_score: also give the objective at the values kept (``NoiseSelection.score``), searched
            or not: what ``cov_reg="auto"`` compares its fold priors by.
        phases: a dict that keeps the held-out phases found, per fold, between calls (see
            `_unit_terms`); None finds them anew.
    """
    if search_correlation and not search_noise:
        raise ValueError(
            "search_correlation: kappa is searched jointly with sigma^2 (search_noise=True)"
        )
    t0 = time.perf_counter()
    s = z.shape[0]
    if s < MIN_DEMOS:  # a fold of one demonstration has no spread: nothing to score
        return NoiseSelection(
            noise_var=float(noise_var),
            frame_correlation=float(frame_correlation),
            env_noise_var=env_noise_var if ez is not None else None,
            chosen=(),
            seconds=time.perf_counter() - t0,
        )
    folds = folds_of(s, seed)
    scored = _scored(folds, seed)
    by_rank: dict[int, list] = {}
    n_values = 0.0
    t, _n_dofs = z.shape[1], z.shape[2]
    frames = None
    for held, score in zip(folds, scored, strict=True):
        if not score:
            continue
        held_out = set(held)
        keep = [i for i in range(s) if i not in held_out]
        prior = fold_prior(keep)
        changes = {"noise_var": float(noise_var), "frame_correlation": float(frame_correlation)}
        if search_env:
            changes["env_noise_override"] = torch.tensor(float(env_noise_var), dtype=z.dtype)
        phase_prior = prior.replace(**changes)
        if frames is None:
            frames = _scored_frames(t, SCORED_FRAMES)
            # the DoFs that vary: not those the standardisation holds as one value
            spread = (z * prior.scale).std(dim=(0, 1), unbiased=False)
            varying = ~((prior.scale == 1) & constant_spread(spread, prior.loc))
            if not bool(varying.any()):  # nothing moves: every DoF scored, as it is
                varying = None
        length = float(lengths[score].to(torch.float64).mean())
        terms = _unit_terms(
            prior,
            z[score],
            length,
            None if ez is None else ez[score],
            FRACTIONS,
            frames,
            phase_prior,
            None if phases is None else phases.setdefault(tuple(held), {}),
            varying,
        )
        n_values += float(sum(w.sum() for _, _, _, w, _ in terms))
        by_rank.setdefault(prior.rank, []).extend(terms)
    groups = []
    for items in by_rank.values():
        prefixes = [it[0] for it in items]

        def pre(kappa, prefixes=prefixes):
            return _stack([p.info(kappa) for p in prefixes])

        rows = torch.stack([it[1] for it in items])
        resid = torch.stack([it[2] for it in items])
        weight = torch.stack([it[3] for it in items])
        env = None if items[0][4] is None else _stack([it[4] for it in items])
        groups.append((pre, rows, resid, weight, env))
    obj = _Objective(groups, n_values, search_env)
    s2 = float(noise_var)
    kappa = float(frame_correlation)
    se2 = 1.0 if env_noise_var is None else float(env_noise_var)
    curves = {}

    def frames_search():
        nonlocal s2, kappa
        if search_noise and search_correlation:
            s2, kappa, cv, ck = _search_pair(obj.over_pairs(se2), *NOISE_RANGE, *CORRELATION_RANGE)
            curves["noise_var"], curves["frame_correlation"] = cv, ck
        elif search_noise:
            s2, g, c = _search(obj.over_noise(se2, kappa), *NOISE_RANGE)
            curves["noise_var"] = (g, c)

    frames_search()
    if search_env and ez is not None:
        searched_at = se2
        se2, g, c = _search(obj.over_env(s2, kappa), *ENV_RANGE)
        curves["env_noise_var"] = (g, c)
        if se2 != searched_at:  # at the same sigma_e^2 the search would find the same again
            frames_search()
    chosen = tuple(curves)
    best = math.nan
    if with_score:  # the objective at the values kept
        best = float(obj.over_noise(se2, kappa)(torch.tensor([s2], dtype=torch.float64))[0])
    return NoiseSelection(
        noise_var=s2,
        frame_correlation=kappa,
        env_noise_var=None if ez is None else (se2 if search_env else env_noise_var),
        chosen=chosen,
        curves=curves,
        n_folds=len(folds),
        n_scored=sum(len(x) for x in scored),
        fractions=FRACTIONS,
        seconds=time.perf_counter() - t0,
        score=best,
    )


# --- the model's side of the search: what fit asks for, and what it keeps ------------------


def correlation_value(spec) -> float:
    """The kappa a spec stands for before a fit chooses: 1 (independent frames) for "auto"."""
    return 1.0 if spec == AUTO else float(spec)


@dataclass(frozen=True)
class SelectionSpec:
    """What a model's settings ask of the selection: the specs of ``noise_var``,
    ``frame_correlation`` and ``cov_reg`` (a number, or "auto"), whether sigma_e^2 is searched
    (``search_env``: an EaIP whose likelihood takes the searched noise), and what the fold
    priors are built with (the factor's ``max_rank``, ``env_iterations``)."""

    noise_var: float | str
    frame_correlation: float | str = 1.0
    cov_reg: float | str = 0.0
    search_env: bool = False
    max_rank: int | None = None
    env_iterations: int = 1

    @property
    def auto_noise(self) -> bool:
        """Whether sigma^2 is chosen."""
        return self.noise_var == AUTO

    @property
    def auto_correlation(self) -> bool:
        """Whether kappa is chosen: "auto" with noise_var "auto" (a fixed noise_var keeps eq
        10's independent frames unless kappa is given)."""
        return self.frame_correlation == AUTO and self.noise_var == AUTO

    @property
    def any_auto(self) -> bool:
        """Whether anything is chosen from the data (sigma^2, sigma_e^2 or cov_reg)."""
        return self.auto_noise or self.search_env or self.cov_reg == AUTO


def select_for_fit(spec: SelectionSpec, base: dict, env_part, theta, z, v0, lengths, c0):
    """What ``fit`` chooses under the settings ``spec``, from ``base`` (the keyword arguments
    of `eaip_torch.engine.build_prior` of the fitted state: a fold prior replaces its moments
    and its e* term), the environment part ``env_part`` (an
    `eaip_torch.environment.EnvironmentPart`, None for an IP), the demonstrations' theta
    (S, d), standardised demos z (S, T, N), start velocities v0 (S, N), raw ``lengths`` (S,)
    and the configured cov_reg ``c0``: (the noise selection or None, the cov_reg to fit
    with): with cov_reg="auto", the held-out search at each value of
    [`COV_REG_GRID`][eaip_torch.noise.COV_REG_GRID], the best kept (the first of equals: the
    smallest shrinkage)."""
    if spec.cov_reg != AUTO:
        return _select_at(spec, base, env_part, theta, z, v0, lengths, c0), c0
    tried, phases = [], {}  # the held-out phases, found once (at c = 0) for every c
    for c in COV_REG_GRID:
        sel = _select_at(spec, base, env_part, theta, z, v0, lengths, c, score=True, phases=phases)
        if not sel.n_folds:  # too few demonstrations to score: no shrinkage
            return dataclasses.replace(sel, cov_reg=0.0), 0.0
        tried.append(sel)
    scores = torch.tensor([t.score for t in tried], dtype=torch.float64)
    best = int(torch.nan_to_num(scores, nan=-math.inf).argmax())
    sel = tried[best]
    grid = torch.tensor(COV_REG_GRID, dtype=torch.float64)
    return (
        dataclasses.replace(
            sel,
            cov_reg=COV_REG_GRID[best],
            chosen=(*sel.chosen, "cov_reg"),
            curves={**sel.curves, "cov_reg": (grid, scores)},
            seconds=sum(t.seconds for t in tried),
        ),
        COV_REG_GRID[best],
    )


def _select_at(
    spec, base, env_part, theta, z, v0, lengths, cov_reg, score=False, phases=None
) -> NoiseSelection | None:
    """`select_noise` for a fit where a noise level is "auto" (with ``score``, also the
    objective at the values it keeps, searched or not), for fold priors with shrinkage
    ``cov_reg``; None where nothing is chosen."""
    auto_noise, search_env = spec.auto_noise, spec.search_env
    auto_corr = spec.auto_correlation
    if not (auto_noise or search_env or auto_corr or score):
        return None
    # the start of sigma_e^2's search (and sigma^2's before it): the regression's leave-one-out
    # estimate; a likelihood's own sigma_e^2 where it is not searched
    env_fixed = None if env_part is None else env_part.noise_value
    ez = None if env_part is None else env_part.standardised_env  # (S, k)

    def fold_prior(keep):
        kw = dict(base)
        moments = engine.prior_moments(theta[keep], z[keep], v0[keep], cov_reg, spec.max_rank)
        kw.update(engine.moment_arguments(moments))
        if env_part is not None:  # the fold's e* term: its regression refitted on ``keep``
            kw.update(env_part.fold(theta, keep).prior_kwargs(spec.env_iterations))
        # unit noise and independent frames: the search whitens the held-out prefixes at
        # each kappa it scores (eaip_torch.noise), from rows formed once
        kw.update(noise_var=1.0, frame_correlation=1.0, strategy=PerCall())
        if search_env:
            kw["env_noise_override"] = torch.tensor(1.0, dtype=theta.dtype)
        return engine.build_prior(**kw)

    start = spec.noise_var
    return select_noise(
        fold_prior,
        z,
        lengths,
        ez,
        search_noise=auto_noise,
        search_env=search_env,
        noise_var=FALLBACK_NOISE_VAR if start == AUTO else float(start),
        env_noise_var=env_fixed,
        search_correlation=auto_corr,
        frame_correlation=correlation_value(spec.frame_correlation),
        with_score=score,
        phases=phases,
    )


def selection_buffers(spec: SelectionSpec, sel: NoiseSelection) -> dict:
    """The buffers in which a model of settings ``spec`` keeps the selection ``sel`` (saved
    by its state_dict)."""

    def curve(name):
        if name not in sel.curves:
            return torch.empty(0, dtype=torch.float64)
        values, obj = sel.curves[name]
        return torch.stack([values, obj]).to(torch.float64)

    out = {
        "noise_curve": curve("noise_var"),
        "env_noise_curve": curve("env_noise_var"),
        "noise_folds": torch.tensor([sel.n_folds, sel.n_scored], dtype=torch.float64),
    }
    if spec.auto_noise:  # chosen, or the fallback of too few demos
        out["noise_selected"] = torch.tensor(sel.noise_var, dtype=torch.float64)
    if spec.auto_correlation:
        out["correlation_selected"] = torch.tensor(sel.frame_correlation, dtype=torch.float64)
        out["correlation_curve"] = curve("frame_correlation")
    return out


def selection_of_buffers(model, env_noise: float | None) -> NoiseSelection:
    """The [`NoiseSelection`][eaip_torch.noise.NoiseSelection] that ``model``'s buffers keep
    (`selection_buffers`), as a loaded model's ``noise_selection``; ``env_noise``: the
    sigma_e^2 its likelihood holds (None for an IP)."""
    curves = {}
    for name, buf in (
        ("noise_var", model.noise_curve),
        ("frame_correlation", model.correlation_curve),
        ("env_noise_var", model.env_noise_curve),
        ("cov_reg", model.cov_reg_curve),
    ):
        if buf.numel():
            curves[name] = (buf[0].clone(), buf[1].clone())
    return NoiseSelection(
        noise_var=float(model.prior.noise_var),
        frame_correlation=float(model.prior.frame_correlation),
        env_noise_var=env_noise,
        chosen=tuple(curves),
        curves=curves,
        n_folds=int(model.noise_folds[0]),
        n_scored=int(model.noise_folds[1]),
        cov_reg=float(model.cov_reg_selected) if model.cov_reg_selected.numel() else None,
    )


def fallback_reason(spec: SelectionSpec, s: int, sel: NoiseSelection) -> str:
    """Why "auto" kept its fallback values (settings ``spec``): too few demonstrations to
    hold one out."""
    kept = []
    if spec.auto_noise:
        kept.append(f"noise_var={sel.noise_var:g}")
    if spec.search_env and sel.env_noise_var is not None:
        kept.append(
            f"env_noise_var={sel.env_noise_var:.3g} (the regression's leave-one-out "
            "residual, floored)"
        )
    if spec.auto_correlation:
        kept.append("frame_correlation=1")
    if spec.cov_reg == AUTO:
        kept.append("cov_reg=0")
    return (
        f"'auto' needs at least {MIN_DEMOS} demonstrations to hold one out and score the "
        f"rest, got S={s}: it fell back to {', '.join(kept)} instead of choosing from the "
        "data (give more demonstrations, or fixed values)"
    )
