"""A mixture of Interaction Primitives: several skills in one model, recognised from the
first frames.

One Gaussian over theta (eq 8) fitted to demonstrations of several skills averages them into a
motion nobody demonstrated. [`MixtureIP`][eaip_torch.mixture.MixtureIP] holds K components, each
an [`InteractionPrimitive`][eaip_torch.primitives.InteractionPrimitive] (or
[`EnvironmentAdaptiveIP`][eaip_torch.primitives.EnvironmentAdaptiveIP]) fitted on the
demonstrations of one skill, and weights w_k (the share of demonstrations in each).

**Fitting.** With labels (``fit(..., skills=...)``) each skill's demonstrations fit one
component. Without them the demonstrations are grouped by a classification EM (hard
assignments), then each group fits one component exactly as a single model fits all of them:

* the features are the demonstrations' theta (the single model's standardised DMP parameters)
  mapped through the DMP rollout to the positions they produce (the part of the rollout that is
  linear in theta), projected on their ``n_scores`` leading principal components and whitened.
  The raw weights are a poor metric: neighbouring basis weights of a ridge fit swing by large
  amounts that cancel in the movement, and that swing, not the skill, dominates their spread.
  For an EaIP the whitened principal scores of the standardised e are appended (θ and e
  together);
* the groups are those of a Gaussian mixture over the features with a shared (tied)
  covariance, fitted by classification EM from ``n_init`` k-means++ starts drawn with ``seed``
  (the best classification likelihood kept). With 6-7 demonstrations per skill a per-component
  full covariance, let alone a weighted EM over dim theta, is not estimable; a tied covariance
  in a few dimensions is, and a tied Gaussian mixture is invariant to any affine map of the
  features, so the scaling of the scores does not matter.

``n_components="auto"`` chooses K in 1 ... ``max_components`` by what the model is for:
predicting the rest of a movement from its first frames. Each demonstration is held out in
turn; the mixture of each K (the groups as found on all demonstrations, the held-out one's
group refitted without it, the weights its counts) observes its first ``auto_observed`` (20%)
of frames, at its own pace (time-scaled back to its raw length), and predicts the rest; the
error is the RMS over the unseen rest and every DoF of the most likely component's mean,
each DoF in units of its spread over all demonstrations. Every K is fitted with the noise
variance and kappa that the single model chose on all demonstrations (one closed-form fit per
fold). K is chosen by the one-standard-error rule on the paired per-demonstration errors: the
smallest K whose mean error exceeds the best K's by at most one standard error of their
differences. Held-out prediction rather than a likelihood of the grouping features (or BIC):
those measure whether the demonstrations form groups, not whether telling the groups apart
from the first frames predicts better. A task whose variation shows only later (the paper's
toy: the object's height shows in Y after about a fifth of the movement) forms groups that a
mixture cannot recognise in time, and its wrong component predicts worse than one Gaussian
over all of them; two skills that one Gaussian conditions apart as well (a direction that the
first frames reveal linearly) gain nothing from K = 2 either. The paired rule, rather than the
smallest mean, keeps K = 1 where the gain is within the folds' spread. A K whose groups cannot
all keep 3 demonstrations (2 once one is left out) is not tried. With K = 1 the one component
is the single model fitted on all demonstrations: its predictions are the single model's, bit
for bit, and the mixture's are those with responsibility 1.

**Prediction.** Each component predicts exactly as a single model does (its own phase search,
e*, start and robot state); its responsibility for the observation is

    r_k = softmax_k(log w_k + log p_k(observed [, e*] | t*_k)),

the component's log evidence at the t* it chose (the number `engine.log_evidence_at` gives, the
one the phase search maximises), with the frames independent (``frame_correlation`` 1): the
components choose their own kappa, and evidences tempered by different ones are not densities
of the same data. For the same reason the frames' noise is one model for every component: the
observed values' noise variances in original units, sum_k w_k sigma_k^2 obs_scale_k^2 per DoF
(`values_noise`, each component's own pooled by its weight), rescaled into each component's
units. Each component's sigma^2 was chosen together with its own kappa; compared at their own
sigma^2, a component of larger sigma^2 explains any frames more loosely and one of smaller
sigma^2 is penalised for every frame off its mean, so the responsibilities would weigh the
noise levels as much as the skills (on the LASA pairs of docs/mixture.md, one shape of a pair
took the other's movements). Each component standardises with its own location and scale, so the
evidences are made densities of the same data in original units: minus T' sum log scale of the
observed DoFs (and minus sum log scale of e*), the Jacobian of the standardisation. The K
evidences are computed together (`log_evidences`: the rows of every component gathered at
once, r x r factors, O(K (T' n r^2 + r^3))); for one movement, what they need of (T', t*) alone
is kept per (T', t*) of the components (where every component keeps tables), so that a call
costs one product and one triangular solve of the residuals, O(K T' n r). The mixture's band
of one prediction is the most likely component's where a bound shows the others' terms below
its rounding (`_band_of_best`). The
position-space observation model only (``obs_space="position"``, the default): in forcing space
the scored values are derivatives rescaled by each component's own t*, not the same data.

**Streaming.** [`MixtureStream`][eaip_torch.mixture.MixtureStream] runs one
[`StreamingPredictor`][eaip_torch.streaming.StreamingPredictor] per component and keeps, beside
each, the information of the frames so far at independent frames (kappa = 1, as above), each
frame's rows formed once, at the placement that component's stream gave it. The
responsibilities after every frame are the softmax of log w_k plus that evidence (and e*'s, at
the prior mean), in original units, under the same values' noise: the same formula as
``predict``, at the stream's placements
(frame 0 on the reference's first frame, frame k on the end of the incremental DTW match of
frames 0 ... k, never moved) where ``predict`` spreads the frames evenly over 1 ... t* of its
final phase search. The two agree wherever the placements do.
"""

from __future__ import annotations

import io
import math
import threading
import warnings
import weakref
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from . import conditioning as cond
from . import evidence as ev
from ._checks import (
    InputRange,
    as_tensor,
    build_checked,
    check_draws,
    check_finite,
    check_int,
    read_model_file,
    warn_env_range,
)
from .atomic import write_atomic
from .dmp import resample
from .engine import env_state
from .gaussian import std_from_variance
from .primitives import EnvironmentAdaptiveIP, InteractionPrimitive, Prediction, _predict
from .streaming import StreamingPredictor, _in_turn, _TakesTurns

__all__ = [
    "MixtureIP",
    "MixturePrediction",
    "MixtureStream",
    "responsibility_trace",
]

FORMAT = "eaip_torch.mixture/1"
MODELS = {"ip": InteractionPrimitive, "eaip": EnvironmentAdaptiveIP}
_KINDS = {c.__name__: c for c in MODELS.values()}
# the smallest group "auto" tries: one left out, 2 remain (a single model's minimum)
AUTO_MIN_MEMBERS = 3
# the floor of the tied covariance, in units of the whitened features' total covariance (I):
# a within-group covariance below it is a degenerate fit, not a finding
_COV_FLOOR = 1e-9
_CEM_ITER = 100


# --- the grouping -------------------------------------------------------------------------------
def _whitened_scores(x: torch.Tensor, q: int) -> torch.Tensor:
    """The leading (at most) q principal scores of the rows of x (S, D), each of unit
    variance over the rows (U sqrt(S)); directions of no spread are dropped."""
    s = x.shape[0]
    u, sv, _ = torch.linalg.svd(x - x.mean(0), full_matrices=False)
    keep = int((sv > 1e-10 * sv[0]).sum()) if sv.numel() and sv[0] > 0 else 0
    return u[:, : min(q, keep)] * math.sqrt(s)


def features(model: InteractionPrimitive, n_scores: int) -> torch.Tensor:
    """The grouping features (S, q) of a single model's demonstrations (module docstring): the
    whitened principal scores of the rollouts of their theta, and for an EaIP of their e."""
    th = model.demo_theta
    s, n, t = th.shape[0], model.n_dofs, model.length
    _, _, rpos = model.dmp.rollout_operator(t, dtype=th.dtype)
    roll = torch.einsum("tm,snm->stn", rpos.to(th), th.reshape(s, n, -1)).reshape(s, -1)
    parts = [_whitened_scores(roll, n_scores)]
    if model.uses_env:
        ez = (model.demo_env - model.env_loc) / model.env_scale
        parts.append(_whitened_scores(ez, n_scores))
    return torch.cat(parts, 1)


def _tied_params(x: torch.Tensor, labels: torch.Tensor, k: int):
    """(means (K, q), Cholesky factor of the tied covariance (q, q), log weights (K,)) of
    hard-assigned features."""
    s, q = x.shape
    counts = torch.bincount(labels, minlength=k).to(x.dtype)
    means = torch.zeros(k, q, dtype=x.dtype).index_add_(0, labels, x) / counts[:, None]
    res = x - means[labels]
    cov = res.T @ res / s + _COV_FLOOR * torch.eye(q, dtype=x.dtype)
    return means, torch.linalg.cholesky(cov), torch.log(counts / s)


def _component_logpdf(x, means, chol, log_w) -> torch.Tensor:
    """log w_k + log N(x_i; m_k, Sigma) (S, K) of a tied Gaussian mixture."""
    q = x.shape[1]
    diff = (x[:, None, :] - means[None]).reshape(-1, q)
    u = torch.linalg.solve_triangular(chol, diff.T, upper=False).T.reshape(x.shape[0], -1, q)
    logdet = 2 * torch.log(torch.diagonal(chol)).sum()
    return log_w - 0.5 * (u.square().sum(-1) + logdet + q * math.log(2 * math.pi))


def _kmeans_pp(x: torch.Tensor, k: int, gen: torch.Generator) -> torch.Tensor:
    """k-means++ centres (K, q): the first uniformly, each next with probability
    proportional to its squared distance from the nearest centre so far."""
    s = x.shape[0]
    idx = [int(torch.randint(s, (1,), generator=gen))]
    for _ in range(1, k):
        d2 = torch.cdist(x, x[idx]).square().amin(1)
        if float(d2.sum()) <= 0:
            break
        idx.append(int(torch.multinomial(d2, 1, generator=gen)))
    return x[idx]


def classification_em(
    x: torch.Tensor, k: int, gen: torch.Generator, min_members: int, n_init: int = 10
) -> torch.Tensor | None:
    """Hard groups (S,) long of features x (S, q) into k, by classification EM of a tied
    Gaussian mixture from ``n_init`` k-means++ starts, the best classification likelihood
    kept; groups numbered by their first member. None where no start keeps every group at
    ``min_members`` or more."""
    best, best_ll = None, -math.inf
    for _ in range(n_init):
        centres = _kmeans_pp(x, k, gen)
        if centres.shape[0] < k:
            continue
        labels = torch.cdist(x, centres).argmin(1)
        ok = False
        for _ in range(_CEM_ITER):
            if bool((torch.bincount(labels, minlength=k) < min_members).any()):
                ok = False
                break
            ok = True
            lp = _component_logpdf(x, *_tied_params(x, labels, k))
            new = lp.argmax(1)
            if torch.equal(new, labels):
                break
            labels = new
        if not ok:
            continue
        ll = float(lp.gather(1, labels[:, None]).sum())
        if ll > best_ll:
            best, best_ll = labels, ll
    if best is None:
        return None
    order = {}
    for v in best.tolist():
        order.setdefault(v, len(order))
    return torch.tensor([order[v] for v in best.tolist()], dtype=torch.long)


def _observed_prefix(demo: torch.Tensor, raw_length: float | None, fraction: float, dofs):
    """(the first ``fraction`` of a demonstration's frames (n, len(dofs)) at its own pace, the
    indices (on the model's time axis of T frames) strictly after the last of them): the
    demonstration (T, N), time-scaled back to its ``raw_length`` frames (T where unknown) as a
    partner would show it; the last observed frame is at 1 + (n - 1)(T - 1)/(L - 1) of T."""
    t = demo.shape[0]
    raw_len = t if raw_length is None else max(3, round(float(raw_length)))
    raw = demo if raw_len == t else resample(demo, raw_len)
    n = min(max(3, round(fraction * raw_len)), raw_len - 1)
    t_obs = 1 + (n - 1) * (t - 1) / (raw_len - 1)
    return raw[:n, list(dofs)], slice(math.floor(t_obs), t)


def held_out_errors(fit_group, demos, env, lengths, groups, scale, fraction, dofs) -> torch.Tensor:
    """(S,) the held-out predictive error of a grouping (module docstring): for each
    demonstration i, the mixture of ``groups`` refitted without it (``fit_group(indices)``
    fits one component; only i's group changes, the others are fitted once) predicts it from
    its first ``fraction`` of frames, and the error is the RMS over the unseen rest and every
    DoF of (the most likely component's mean - the demonstration) / ``scale``."""
    s = demos.shape[0]
    full = [fit_group(g) for g in groups]
    counts = torch.tensor([len(g) for g in groups], dtype=torch.float64)
    out = torch.empty(s, dtype=torch.float64)
    for j, g in enumerate(groups):
        for i in g:
            comps = list(full)
            comps[j] = fit_group([m for m in g if m != i])
            w = counts.clone()
            w[j] -= 1
            obs, rest = _observed_prefix(
                demos[i], None if lengths is None else lengths[i], fraction, dofs
            )
            e = None if env is None or not comps[0].uses_env else env[i]
            pred = _predict_components(comps, w / (s - 1), tuple(range(len(comps))), obs, e)
            err = (pred.mean[rest] - demos[i, rest].to(pred.mean)) / scale
            out[i] = err.square().mean().sqrt()
    return out


# --- the prediction -----------------------------------------------------------------------------
def _via_log_density(pred: Prediction, info) -> torch.Tensor:
    """log p(via-point rows | the prediction's posterior) (B,), standardised: rows
    resid = B z + eps with z ~ N(m, C^-1), C = L L^T, i.e. N(resid; B m, B C^-1 B^T + R).
    Woodbury and the determinant lemma in the information of the rows (Lambda = B^T R^-1 B,
    eta = B^T R^-1 resid): with g = eta - Lambda m and C' = C + Lambda,
    quad = resid'^T R^-1 resid' - g^T C'^-1 g (resid' = resid - B m) and
    log det(B C^-1 B^T + R) = log det R + log det C' - log det C."""
    m, chol = pred._z_mean, pred._chol
    lam = info.lam.expand(m.shape[0], *info.lam.shape[-2:])
    lam_m = (lam @ m.unsqueeze(-1)).squeeze(-1)
    quad_r = info.quad - 2 * (m * info.eta).sum(-1) + (m * lam_m).sum(-1)
    c = chol @ chol.transpose(-1, -2)
    new = torch.linalg.cholesky(0.5 * (c + lam + (c + lam).transpose(-1, -2)))
    g = torch.linalg.solve_triangular(new, (info.eta - lam_m).unsqueeze(-1), upper=False)
    quad = quad_r - g.squeeze(-1).square().sum(-1)

    def logdet(f):
        return 2 * torch.log(torch.diagonal(f, dim1=-2, dim2=-1)).sum(-1)

    ld = info.logdet + logdet(new) - logdet(chol)
    return -0.5 * (quad + ld + info.m * math.log(2 * math.pi))


@dataclass(frozen=True)
class MixturePrediction:
    """The result of [`MixtureIP.predict`][eaip_torch.mixture.MixtureIP.predict].

    ``components``: each component's [`Prediction`][eaip_torch.primitives.Prediction], as that
    component alone predicts; ``responsibilities`` (..., K): p(skill k | observation), summing
    to 1; ``log_evidence`` (..., K): each component's log evidence of the observation (and e*)
    at its t*, in original units (what the responsibilities weigh with the mixture's weights);
    ``skills``: the component labels (the ``skills=`` of the fit, else 0 ... K-1). Leading
    dimensions are those of the observation, as for a Prediction.
    """

    components: tuple[Prediction, ...]
    responsibilities: torch.Tensor
    log_evidence: torch.Tensor
    skills: tuple
    _log_weights: torch.Tensor

    @property
    def skill(self) -> torch.Tensor:
        """The most likely component (...,) long: an index into ``components``."""
        return self.responsibilities.argmax(-1)

    def _stack(self, name: str) -> torch.Tensor:
        return torch.stack([getattr(p, name) for p in self.components], -1)  # (..., [T, N,] K)

    def _best(self, values: torch.Tensor) -> torch.Tensor:
        """The most likely component's entry of values (..., [T, N,] K)."""
        idx = self.skill.reshape(*self.skill.shape, *([1] * (values.dim() - self.skill.dim())))
        return values.gather(-1, idx.expand(*values.shape[:-1], 1)).squeeze(-1)

    def _column(self, live: list[int]) -> torch.Tensor:
        """The responsibilities of components ``live`` as (..., 1, K, 1): sums over K of
        (..., T, N, K) values as one matrix-vector product each."""
        r = self.responsibilities
        if len(live) < r.shape[-1]:
            r = r[..., live]
        return r[..., None, :, None]

    def _live(self) -> list[int]:
        """The components of responsibility > 0 for some item: a term r_k x (finite) of the
        moments with r_k = 0 is exactly 0, so the others are left out (their bands unformed)."""
        r = self.responsibilities.reshape(-1, self.responsibilities.shape[-1])
        return torch.nonzero((r > 0).any(0)).reshape(-1).tolist()

    @property
    def mean(self) -> torch.Tensor:
        """(..., T, N) the most likely component's mean (``mean_of("best")``)."""
        return self.mean_of("best")

    def mean_of(self, kind: str = "best") -> torch.Tensor:
        """(..., T, N): ``"best"``, the most likely component's mean; ``"moment"``, the
        mixture's mean sum_k r_k mean_k."""
        if kind not in ("best", "moment"):
            raise ValueError(f"kind must be 'best' or 'moment', got {kind!r}")
        if kind == "best":
            return self._best(self._stack("mean"))
        live = self._live()
        if len(live) == 1:  # r = 1 exactly: its mean
            return self.components[live[0]].mean
        means = torch.stack([self.components[k].mean for k in live], -1)
        return torch.matmul(means, self._column(live)).squeeze(-1)

    @property
    def std(self) -> torch.Tensor:
        """(..., T, N) ``band(noise=True)``: the mixture's moment-matched predictive spread."""
        return self.band(noise=True)

    def band(self, noise: bool = True) -> torch.Tensor:
        """(..., T, N) the standard deviation of the mixture, moment-matched:
        sqrt(sum_k r_k (s_k^2 + (mean_k - mean)^2)), s_k each component's band (with or
        without the observation noise, see
        [`Prediction.band`][eaip_torch.primitives.Prediction.band]) and mean the moment mean."""
        if noise:
            best = _band_of_best(self.components, self.responsibilities)
            if best is not None:
                return self.components[best].band(True)
        live = self._live()
        if len(live) == 1:  # r = 1 exactly: its band
            return self.components[live[0]].band(noise)
        comps = [self.components[k] for k in live]
        means = torch.stack([p.mean for p in comps], -1)  # (..., T, N, K)
        w = self._column(live)
        centre = torch.matmul(means, w)
        spread = torch.stack([p.band(noise) for p in comps], -1)
        return std_from_variance(
            torch.matmul(spread.square() + (means - centre).square(), w).squeeze(-1)
        )

    @property
    def t_star(self) -> torch.Tensor:
        """The most likely component's t* (...,)."""
        return self._best(self._stack("t_star"))

    @property
    def phase(self) -> torch.Tensor:
        """The most likely component's phase x* (...,)."""
        return self._best(self._stack("phase"))

    def sample(self, k: int = 1, generator: torch.Generator | None = None) -> torch.Tensor:
        """k trajectories (k, ..., T, N) from the mixture: per draw and item a component by
        its responsibility, then a draw of that component's posterior predictive."""
        # every component's draws, stacked: twice their size at once
        k = check_draws(k, self.components[0].mean, copies=2 * len(self.components))
        draws = torch.stack([p.sample(k, generator) for p in self.components], -1)
        r = self.responsibilities.reshape(-1, self.responsibilities.shape[-1])
        pick = torch.multinomial(r, k, replacement=True, generator=generator)  # (B, k)
        pick = pick.T.reshape(k, *self.responsibilities.shape[:-1], 1, 1, 1)
        return draws.gather(-1, pick.expand(*draws.shape[:-1], 1)).squeeze(-1)

    def condition(self, steps, values, dofs=None, noise_var: float = 1e-6) -> MixturePrediction:
        """This prediction made to pass through ``values`` at ``steps`` (the arguments of
        [`Prediction.condition`][eaip_torch.primitives.Prediction.condition]): every component
        conditioned on them, and the responsibilities reweighted by each component's predictive
        density of the via-points (in original units), r_k' proportional to r_k p_k(values |
        observation). A new MixturePrediction; this one is unchanged."""
        new, logp = [], []
        for p in self.components:
            info = cond.via_information(p, steps, values, dofs, noise_var)
            prior = p.prior
            d = cond.check_dofs(dofs, prior.n_dofs, prior.observed_dofs)
            k = info.m // len(d)
            jac = k * torch.log(prior.scale[d]).sum()
            lp = _via_log_density(p, info) - jac
            logp.append(lp.squeeze(0) if p._squeeze else lp)
            new.append(p.condition(steps, values, dofs, noise_var))
        logp = torch.stack(logp, -1)
        logits = torch.log(self.responsibilities) + logp
        return MixturePrediction(
            tuple(new),
            torch.softmax(logits, -1),
            self.log_evidence + logp,
            self.skills,
            self._log_weights,
        )


def _variance_bound(pred: Prediction) -> float:
    """An upper bound of every entry of ``pred.band(noise=True) ** 2`` (one prediction), from
    what the prediction holds without forming its band: the latent posterior precision is
    C = I + (information), so its covariance P = C^-1 <= I, and a row g of the rollout's
    Jacobian (original units) has g^T P g <= |g|^2; the continuation from the present makes
    a continued DoF's row g - s (p0 a + p1 b) (eaip_torch.present), of norm at most
    max |g| + max s (max |p0| |a| + max |p1| |b|), each |a| and |b| at most the Frobenius norm
    of the continued DoFs' rows; the noise adds at most sigma^2 max scale^2."""
    prior = pred.prior
    got = _BOUNDS.get(prior)
    if got is None:
        rows = prior.mean_map[: prior.rank]  # (r, T N): the rollout's latent rows, transposed
        s = prior.scale.max()
        got = tuple(
            float(v)
            for v in (
                rows.square().sum(0).max().sqrt(),
                s * prior.p0.abs().max(),
                s * prior.p1.abs().max(),
                float(prior.noise_var) * s.square(),
                float(prior.noise_var) * prior.scale.min().square(),
            )
        )
        _BOUNDS[prior] = got
    g, p0, p1, noise, _ = got
    present = pred._present
    if present is not None:  # |a|, |b| at most the Frobenius norms of their rows
        g += p0 * float(_norm(present.pos_rows)) + p1 * float(_norm(present.vel_rows))
    return g * g + noise


_BOUNDS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # prior -> its constants
_norm = torch.linalg.vector_norm


def _band_of_best(components, responsibilities: torch.Tensor) -> int | None:
    """The most likely component b where the mixture's predictive band of one prediction is
    its band to within rounding, else None. The band's variance is V = sum_k r_k (s_k^2 +
    (mean_k - mean)^2) with mean = sum_k r_k mean_k, and V >= r_b sigma_b^2 min scale_b^2 (the
    noise alone). With M_k = max |mean_k - mean_b| and U_k >= s_k^2 (`_variance_bound`),
    (mean_b - mean)^2 <= sum_(k != b) r_k M_k^2 (Cauchy-Schwarz, sum r_k <= 1) and
    (mean_k - mean)^2 <= 2 M_k^2 + 2 (mean_b - mean)^2, so |V - s_b^2| <= sum_(k != b) r_k
    (U_b + U_k + 5 M_k^2). Where that is at most eps / 8 of the lower bound, s_b is V's square
    root to within its rounding, and the other components' bands are not formed."""
    if responsibilities.numel() != len(components):
        return None  # a batch: the moments per item
    r = responsibilities.reshape(-1).tolist()
    b = max(range(len(r)), key=r.__getitem__)
    others = [k for k in range(len(r)) if k != b and r[k] > 0]
    eps = torch.finfo(responsibilities.dtype).eps
    if sum(r[k] for k in others) > eps:  # not even the responsibilities' rounding
        return None
    best = components[b]
    mean_b = best.mean
    u_b = _variance_bound(best)
    floor = _BOUNDS[best.prior][4]
    err = 0.0
    for k in others:
        m_k = float((components[k].mean - mean_b).abs().max())
        err += r[k] * (u_b + _variance_bound(components[k]) + 5 * m_k * m_k)
    return b if err <= eps / 8 * r[b] * floor else None


# --- the model ----------------------------------------------------------------------------------
class MixtureIP:
    """K Interaction Primitives (or EaIPs), one per skill, and the skill recognised from the
    first frames (see the module docstring for the fit and the choice of K).

    Args:
        observed_dofs: the partner's DoFs, as for
            [`InteractionPrimitive`][eaip_torch.primitives.InteractionPrimitive].
        n_components: ``"auto"`` (held-out predictive likelihood, 1 ... ``max_components``)
            or an int K >= 1.
        model: ``"ip"``, ``"eaip"``, or a factory (a class or callable) that takes
            ``observed_dofs`` and ``settings`` as keywords and returns an unfitted
            InteractionPrimitive or EnvironmentAdaptiveIP.
        seed: the seed of the k-means++ starts.
        max_components: the largest K that ``"auto"`` tries.
        n_scores: the principal scores of the rollouts (and of e) that the grouping uses.
        n_init: the k-means++ starts of each K.
        auto_observed: the fraction of each held-out demonstration that ``"auto"`` observes
            before it scores the prediction of the rest.
        **settings: every other argument of the single model (``n_basis``, ``noise_var``, ...);
            each component is built with them.
    """

    def __init__(
        self,
        observed_dofs: Sequence[int] | None = None,
        n_components: int | str = "auto",
        model="ip",
        seed: int = 0,
        max_components: int = 4,
        n_scores: int = 2,
        n_init: int = 10,
        auto_observed: float = 0.2,
        **settings,
    ) -> None:
        if isinstance(n_components, str):
            if n_components != "auto":
                raise ValueError(
                    f"n_components must be 'auto' or an int >= 1, got {n_components!r}"
                )
        else:
            n_components = check_int(n_components, "n_components", minimum=1)
        if isinstance(model, str):
            if model not in MODELS:
                raise ValueError(
                    f"model must be one of {sorted(MODELS)} or a factory, got {model!r}"
                )
            factory = MODELS[model]
        elif callable(model):
            factory = model
        else:
            raise TypeError(f"model must be 'ip', 'eaip' or a factory, got {type(model).__name__}")
        self.n_components = n_components
        self.seed = check_int(seed, "seed", minimum=0)
        self.max_components = check_int(max_components, "max_components", minimum=1)
        self.n_scores = check_int(n_scores, "n_scores", minimum=1)
        self.n_init = check_int(n_init, "n_init", minimum=1)
        if isinstance(auto_observed, bool) or not isinstance(auto_observed, int | float):
            raise TypeError(f"auto_observed must be a number in (0, 1), got {auto_observed!r}")
        if not 0 < auto_observed < 1:
            raise ValueError(
                f"auto_observed must be in (0, 1) (the fraction of a held-out demonstration "
                f"observed), got {auto_observed!r}"
            )
        self.auto_observed = float(auto_observed)
        self._factory = factory
        self._settings = dict(settings)
        if observed_dofs is not None:
            self._settings["observed_dofs"] = list(observed_dofs)
        probe = self._new()  # the settings are checked by the single model, now
        if probe.obs_space != "position":
            raise ValueError(
                f"obs_space must be 'position' for MixtureIP, got {probe.obs_space!r}: in forcing "
                "space each component scores derivatives rescaled by its own t*, so their "
                "evidences are not of the same data"
            )
        self.uses_env = probe.uses_env
        self.observed_dofs = probe.observed_dofs
        self.obs_space = probe.obs_space
        self._model_name = next((k for k, v in MODELS.items() if v is type(probe)), None)
        self.components: list[InteractionPrimitive] = []
        self.weights = torch.empty(0, dtype=torch.float64)
        self.skills: tuple = ()
        self.groups: tuple[tuple[int, ...], ...] = ()
        self.selection: dict | None = None
        # the single model's settings, which are each component's (see __setattr__)
        self._component_settings = frozenset(probe.config) - {"observed_dofs", "obs_space"}
        self._warned_inputs: set = set()  # what the mixture warned of (once per input name)

    def _new(self, **override) -> InteractionPrimitive:
        m = self._factory(**{**self._settings, **override})
        if not isinstance(m, InteractionPrimitive):
            raise TypeError(
                "model: the factory must return an InteractionPrimitive or EnvironmentAdaptiveIP, "
                f"got {type(m).__name__}"
            )
        return m

    @property
    def config(self) -> dict:
        """The constructor arguments (a factory is recorded by the class it built)."""
        return {
            "n_components": self.n_components,
            "model": self._model_name or "custom",
            "seed": self.seed,
            "max_components": self.max_components,
            "n_scores": self.n_scores,
            "n_init": self.n_init,
            "auto_observed": self.auto_observed,
            **self._settings,
        }

    @property
    def is_fitted(self) -> bool:
        return bool(self.components)

    @property
    def n_fitted(self) -> int:
        """K, the number of fitted components."""
        return len(self.components)

    def _require_fitted(self) -> None:
        if not self.components:
            raise RuntimeError("MixtureIP is not fitted: call fit(demos) first")

    # --- fitting ----------------------------------------------------------------------------
    def fit(self, demos, env=None, lengths=None, skills=None) -> MixtureIP:
        """Fit the components (see the module docstring).

        Args:
            demos, env, lengths: as for
                [`InteractionPrimitive.fit`][eaip_torch.primitives.InteractionPrimitive.fit].
            skills: optional (S,) labels (ints or strings) of the demonstrations: one
                component per distinct label (in order of first appearance), fitted on its
                demonstrations; no grouping, and ``n_components`` must then be "auto" or the
                number of labels.
        """
        y = check_finite(as_tensor(demos, "demos"), "demos")
        if y.dim() != 3:
            raise ValueError(f"demos must have shape (S, T, N), got {tuple(y.shape)}")
        s = y.shape[0]
        e = None if env is None else check_finite(as_tensor(env, "env"), "env")
        lens = None if lengths is None else as_tensor(lengths, "lengths")
        for name, v in (("env", e), ("lengths", lens)):
            if v is not None and (v.dim() == 0 or v.shape[0] != s):
                raise ValueError(f"{name} must have {s} rows (one per demo), got {tuple(v.shape)}")
        if lens is not None and lens.dim() != 1:  # (named here, not by a component's slice)
            raise ValueError(
                f"lengths must have shape ({s},) (one raw length per demo), got {tuple(lens.shape)}"
            )

        def fit_on(idx):
            sub = None if e is None else e[idx]
            return self._new().fit(y[idx], sub, None if lens is None else lens[idx])

        if skills is not None:
            groups, names = self._groups_of_labels(skills, s)
            comps = [fit_on(g) for g in groups]
            selection = {"method": "labels"}
        else:
            pooled = self._new().fit(y, e, lens)
            groups, selection = self._group(pooled, y, e, lens)
            names = tuple(range(len(groups)))
            comps = [pooled] if len(groups) == 1 else [fit_on(g) for g in groups]
        counts = torch.tensor([len(g) for g in groups], dtype=torch.float64)
        self.components, self.weights = comps, counts / s
        self.skills, self.selection = names, selection
        self.groups = tuple(tuple(g) for g in groups)
        return self

    def _groups_of_labels(self, skills, s: int):
        if isinstance(skills, torch.Tensor | np.ndarray):  # (numpy's ints and strings too)
            skills = skills.tolist()
        if isinstance(skills, str) or not isinstance(skills, Sequence) or len(skills) != s:
            raise ValueError(
                f"skills must be a sequence of {s} labels (one per demo), got {skills!r}"
            )
        names = []
        skills = [v.item() if isinstance(v, np.generic) else v for v in skills]  # numpy's
        for v in skills:
            if isinstance(v, bool) or not isinstance(v, int | str):
                raise TypeError(f"skills must hold ints or strings, got {v!r}")
            if v not in names:
                names.append(v)
        groups = [[i for i, v in enumerate(skills) if v == n] for n in names]
        few = [(n, len(g)) for n, g in zip(names, groups, strict=True) if len(g) < 2]
        if few:
            raise ValueError(
                f"skills: each skill needs at least 2 demonstrations (a single model's minimum), "
                f"got {few}"
            )
        if self.n_components != "auto" and self.n_components != len(names):
            raise ValueError(
                f"skills names {len(names)} skills but n_components={self.n_components}; give "
                "n_components='auto' (or the number of skills) with labels"
            )
        return groups, tuple(names)

    def _group(self, pooled: InteractionPrimitive, demos, env, lengths):
        """(groups, the selection record) of the pooled model's demonstrations."""
        x = features(pooled, self.n_scores)
        s = x.shape[0]
        gen = torch.Generator().manual_seed(self.seed)
        one = [list(range(s))]
        if self.n_components == 1:
            return one, {"method": "fixed"}
        if self.n_components != "auto":
            k = self.n_components
            labels = classification_em(x, k, gen, 2, self.n_init) if 2 * k <= s else None
            if labels is None:
                raise ValueError(
                    f"n_components={k}: the {s} demonstrations do not split into {k} groups of at "
                    "least 2 (a single model's minimum); give fewer components or more demos"
                )
            return _groups(labels, k), {"method": "fixed"}
        tried = {1: one}
        for k in range(2, min(self.max_components, s // AUTO_MIN_MEMBERS) + 1):
            labels = classification_em(x, k, gen, AUTO_MIN_MEMBERS, self.n_init)
            if labels is not None:
                tried[k] = _groups(labels, k)
        if len(tried) == 1:
            return one, {"method": "held_out_prediction", "k": 1, "errors": {1: None}}

        override = {}
        if (
            pooled.uses_env
            and "env_likelihood" not in self._settings
            and self._settings.get("env_noise_var", "auto") == "auto"
        ):
            override["env_noise_var"] = float(pooled.summary()["env_noise_var"])

        def fit_group(idx):
            # the pooled fit's noise variances and kappa, fixed: each fold is one closed-form
            # fit, and every K is scored with the same noise model
            m = self._new(**override)
            m.noise_var = float(pooled.noise_var)
            m.frame_correlation = float(pooled.frame_correlation)
            # the other groups' held-out frames lie outside a component's range by design:
            # scored, not refused
            m.strict_inputs = False
            sub = None if env is None else env[idx]
            return m.fit(demos[idx], sub, None if lengths is None else lengths[idx])

        scale = pooled.prior.scale
        with warnings.catch_warnings():
            # the fold models' own warnings of frames outside their range (the other groups'):
            # the user meets those of the fitted components, not of these
            warnings.simplefilter("ignore", UserWarning)
            errors = {
                k: held_out_errors(
                    fit_group,
                    demos,
                    env,
                    lengths,
                    g,
                    scale,
                    self.auto_observed,
                    pooled.observed_dofs,
                )
                for k, g in tried.items()
            }
        # the one-standard-error rule (Hastie, Tibshirani and Friedman, The Elements of
        # Statistical Learning, 7.10), paired: the smallest K whose mean error exceeds the
        # best K's by at most one standard error of their per-demonstration differences
        means = {k: float(err.mean()) for k, err in errors.items()}
        top = min(means, key=lambda k: (means[k], k))
        record = {"method": "held_out_prediction", "errors": means, "margins": {}}
        for k, err in errors.items():
            d = err - errors[top]
            record["margins"][k] = float(d.std(unbiased=True)) / math.sqrt(s) if k != top else 0.0
        best = min(k for k in errors if means[k] - means[top] <= record["margins"][k])
        record["k"] = best
        return tried[best], record

    # --- prediction -------------------------------------------------------------------------
    def predict(self, observed, env=None, start=None, t_star=None, robot=None) -> MixturePrediction:
        """Each component's prediction (the arguments of
        [`InteractionPrimitive.predict`][eaip_torch.primitives.InteractionPrimitive.predict]) and
        the responsibilities of the components for the observation (module docstring)."""
        self._require_fitted()
        rng = self.input_range
        if self.uses_env and env is not None:
            warn_env_range(self, env)  # once per mixture, against every skill's e*
        return _predict_components(
            self.components, self.weights, self.skills, observed, env, start, t_star, robot, rng
        )

    # --- the inputs' range ------------------------------------------------------------------
    def __setattr__(self, name, value):
        if name in self.__dict__.get("_component_settings", ()):
            raise AttributeError(
                f"{name} is a setting of each component, not of the mixture (which would "
                f"ignore it): set it on the components, e.g. for c in mix.components: "
                f"c.{name} = {value!r}"
            )
        super().__setattr__(name, value)

    def _ranges(self):
        """(the `InputRange` over every component's demonstrations, their e* (S, k) or None),
        formed once per set of the components' fitted states."""
        priors = [c.prior for c in self.components]  # each as its buffers are now
        key = tuple(id(p) for p in priors)
        got = self.__dict__.get("_range_cache")
        if got is None or got[0] != key:
            rngs = [p.input_range for p in priors]
            rng = None
            if all(r is not None for r in rngs):
                first = rngs[0]
                # the most cautious of the components' settings: the narrowest margin, and
                # strict where any component is
                margins = [r.margin for r in rngs if r.margin is not None]
                rng = InputRange(
                    np.min([r.low for r in rngs], 0),
                    np.max([r.high for r in rngs], 0),
                    np.mean([r.loc for r in rngs], 0),
                    np.max([r.scale for r in rngs], 0),  # the far refusal: the widest spread
                    margin=min(margins) if margins else None,
                    strict=any(r.strict for r in rngs),
                    warned=self._warned_inputs,
                    labels=first.labels,
                    unit=first.unit,
                )
            demo_env = None
            if self.uses_env:
                demo_env = torch.cat(
                    [c.demo_env.reshape(c.demo_env.shape[0], -1) for c in self.components]
                )
            got = (key, rng, demo_env, priors)  # the priors held: the ids stay theirs
            self._range_cache = got
        return got[1], got[2]

    @property
    def input_range(self):
        """The range the mixture's inputs (frames, start, a robot's state) are checked
        against: every component's demonstrations together, with the components'
        ``plausible_range`` and ``strict_inputs``. One skill's movements lie far outside the
        other skills' demonstrations by nature, so a component's own range would warn of (or
        refuse) every movement of another skill. None where the components check no range."""
        self._require_fitted()
        return self._ranges()[0]

    @property
    def demo_env(self) -> torch.Tensor:
        """(S, k) every component's demonstrations' e*: what an e* far outside warns against
        (once per mixture)."""
        self._require_fitted()
        return self._ranges()[1]

    # --- saving -----------------------------------------------------------------------------
    def save(self, path) -> None:
        """Write the components' state dicts and configs, the weights and the skills to
        ``path`` in one file, atomically (read back by ``torch.load(weights_only=True)``)."""
        self._require_fitted()
        state = {"weights": self.weights.detach().cpu().clone()}
        comps = []
        for i, c in enumerate(self.components):
            for k, v in c.state_dict().items():
                state[f"component{i}.{k}"] = v.detach().cpu()
            comps.append({"class": type(c).__name__, "config": c.config})
        payload = {
            "format": FORMAT,
            "class": "MixtureIP",
            "config": {k: v for k, v in self.config.items()},
            "state_dict": state,
            "components": comps,
            "skills": list(self.skills),
            "groups": [list(g) for g in self.groups],
            "selection": _plain_selection(self.selection),
        }
        buf = io.BytesIO()
        torch.save(payload, buf)
        write_atomic(path, buf.getvalue())

    @classmethod
    def load(cls, path) -> MixtureIP:
        """Read a file of [`save`][eaip_torch.mixture.MixtureIP.save]: each component is
        checked as [`InteractionPrimitive.load`][eaip_torch.primitives.InteractionPrimitive.load]
        checks a model file; a bad file is a ValueError naming it."""
        payload = read_model_file(path, FORMAT)
        comps, state = payload.get("components"), payload["state_dict"]
        if not isinstance(comps, list) or not comps:
            raise ValueError(f"{path}: 'components' must be a non-empty list")
        k = len(comps)
        w = state.get("weights")
        if not isinstance(w, torch.Tensor) or tuple(w.shape) != (k,):
            raise ValueError(f"{path}: 'weights' must be a tensor of shape ({k},)")
        # weights are shares of the demonstrations: > 0, summing to 1 up to the rounding of
        # K float64 (or float32, 6e-8 each) values, with a margin of 100
        if not bool(torch.isfinite(w).all()) or bool((w <= 0).any()):
            raise ValueError(f"{path}: 'weights' must be finite and > 0, got {w.tolist()}")
        if abs(float(w.sum()) - 1.0) > 100 * k * 6e-8:
            raise ValueError(f"{path}: 'weights' must sum to 1, got {float(w.sum())!r}")
        skills = payload.get("skills")
        if not isinstance(skills, list) or len(skills) != k:
            raise ValueError(f"{path}: 'skills' must be a list of {k} labels")
        groups = payload.get("groups")
        if not isinstance(groups, list) or len(groups) != k:
            raise ValueError(f"{path}: 'groups' must be a list of {k} lists of demo indices")
        cfg = dict(payload["config"])
        models = []
        for i, spec in enumerate(comps):
            if not isinstance(spec, dict) or spec.get("class") not in _KINDS:
                raise ValueError(f"{path}: component {i} is not one of {sorted(_KINDS)}")
            if not isinstance(spec.get("config"), dict):
                raise ValueError(f"{path}: component {i} has no config dict")
            prefix = f"component{i}."
            sub = {n[len(prefix) :]: v for n, v in state.items() if n.startswith(prefix)}
            where = f"{path} (component {i})"
            models.append(build_checked(_KINDS[spec["class"]], {**spec, "state_dict": sub}, where))
        kinds = {type(m) for m in models}
        if len(kinds) != 1:
            raise ValueError(
                f"{path}: the components mix classes {sorted(c.__name__ for c in kinds)}"
            )
        name = cfg.pop("model", None)
        first = models[0]
        settings = {
            k2: v
            for k2, v in cfg.items()
            if k2
            not in ("n_components", "seed", "max_components", "n_scores", "n_init", "auto_observed")
        }
        try:
            out = cls(
                n_components=cfg.get("n_components", "auto"),
                model=name if name in MODELS else type(first),
                seed=cfg.get("seed", 0),
                max_components=cfg.get("max_components", 4),
                n_scores=cfg.get("n_scores", 2),
                n_init=cfg.get("n_init", 10),
                auto_observed=cfg.get("auto_observed", 0.2),
                **settings,
            )
        except (TypeError, ValueError) as err:
            raise ValueError(f"{path}: its config does not build a MixtureIP: {err}") from None
        out.components, out.weights = models, w.to(torch.float64)
        out.skills = tuple(skills)
        out.groups = tuple(tuple(int(i) for i in g) for g in groups)
        out.selection = _selection_of_payload(payload.get("selection"))
        return out

    def summary(self) -> dict:
        """A JSON-able description: K, the weights, the skills, how K was chosen, and each
        component's [`summary`][eaip_torch.primitives.InteractionPrimitive.summary]. The noise
        entries (``noise_var``, ``cov_reg``, ...) are the components' as lists."""
        self._require_fitted()
        comps = [c.summary() for c in self.components]
        out = {
            "class": "MixtureIP",
            "n_components": self.n_fitted,
            "weights": self.weights.tolist(),
            "skills": list(self.skills),
            "selection": _plain_selection(self.selection),
            "components": comps,
        }
        for key in ("noise_var", "cov_reg", "env_noise_var"):
            if key in comps[0]:
                out[key] = [c[key] for c in comps]
        for key in ("noise_var_spec", "cov_reg_spec", "env_noise_var_spec"):
            if key in comps[0]:
                out[key] = comps[0][key]
        out["noise_selection"] = None
        return out


# --- streaming ----------------------------------------------------------------------------------
class MixtureStream(_TakesTurns):
    """The responsibilities of a [`MixtureIP`][eaip_torch.mixture.MixtureIP]'s components, and
    each component's prediction, from a stream of frames of the partner's DoFs, one frame at a
    time (see the module docstring).

    Args:
        mixture: a fitted MixtureIP.
        env, start, robot_dofs, robot_noise_var: as for
            [`StreamingPredictor`][eaip_torch.streaming.StreamingPredictor], given to every
            component's stream.

    Per frame, [`observe`][eaip_torch.mixture.MixtureStream.observe] costs K times a
    stream's observe plus O(K n r^2) for the evidence, and reading ``responsibilities``
    O(K r^3) once per frame. The stream uses the mixture's components as they were at
    construction or the last [`reset`][eaip_torch.mixture.MixtureStream.reset]. Standing
    via-points are not streamed: condition a prediction instead
    ([`MixturePrediction.condition`][eaip_torch.mixture.MixturePrediction.condition]). As a
    StreamingPredictor's, its calls take turns: one thread may observe while another predicts.
    """

    def __init__(
        self,
        mixture: MixtureIP,
        env=None,
        start=None,
        robot_dofs=None,
        robot_noise_var: float | None = None,
    ) -> None:
        if not isinstance(mixture, MixtureIP):
            raise TypeError(f"mixture must be a MixtureIP, got {type(mixture).__name__}")
        mixture._require_fitted()
        self._lock = threading.RLock()  # the calls take turns, as a StreamingPredictor's do
        self.mixture = mixture
        self._args = (env, start, robot_dofs, robot_noise_var)
        self.reset()

    @_in_turn
    def reset(self) -> None:
        """Forget every frame: the next frame starts a new movement, on the mixture's current
        components and weights."""
        mix = self.mixture
        mix._require_fitted()
        env = self._args[0]
        rng = mix.input_range
        self.streams = [_ComponentStream(c, rng, *self._args) for c in mix.components]
        if mix.uses_env and env is not None:
            warn_env_range(mix, env)  # once per mixture, against every skill's e*
        self._log_w = torch.log(mix.weights).to(self.streams[0].prior.loc.dtype)
        self.skills = mix.skills
        self._base = []  # per component: e*'s information (at the prior mean) or None
        self._log_scale = []  # per component: (sum log obs_scale, sum log env_scale)
        noise = values_noise([st.prior for st in self.streams], mix.weights)
        # per component: the values' noise in its standardised units, one per observed DoF
        self._noise = [noise / st.prior.obs_scale.square() for st in self.streams]
        for st in self.streams:
            prior = st.prior
            env_info, env_jac = None, 0.0
            if prior.uses_env:
                env_info = ev.environment(prior, prior.check_env(env, 1))
                env_jac = torch.log(prior.env_scale).sum()
            self._base.append(env_info)
            self._log_scale.append((torch.log(prior.obs_scale).sum(), env_jac))
        self._frames = [None] * len(self.streams)  # the frames' Information at kappa = 1
        self._first = [None] * len(self.streams)  # each component's standardised first frame
        self._placements: list[list[int]] = [[] for _ in self.streams]
        self._n = 0
        self._resp = None
        self._cached = None

    @property
    def n_frames(self) -> int:
        """Frames observed since construction or the last reset."""
        return self._n

    @property
    def placements(self) -> list[list[int]]:
        """Per component, the reference index (0 ... T-1) at which its stream placed each
        frame so far."""
        return [list(p) for p in self._placements]

    @_in_turn
    def observe(self, frame, robot=None) -> MixtureStream:
        """Ingest one frame (n,) of the observed DoFs in original units (and the robot's
        measured state, as for
        [`StreamingPredictor.observe`][eaip_torch.streaming.StreamingPredictor.observe]) into
        every component's stream; returns ``self``. A bad input raises before any component
        has taken the frame: the stream is unchanged."""
        # the checks first (against the mixture's range, every skill's demonstrations), so
        # that a frame refused is taken by no component
        self.streams[0]._check_frame(frame)
        if robot is not None:
            self.streams[0]._check_robot(robot)
        for k, st in enumerate(self.streams):
            st.observe(frame, robot)
            prior = st.prior
            y = as_tensor(frame, "frame", dtype=prior.loc.dtype)
            z = (y - prior.obs_loc) / prior.obs_scale
            if self._n == 0:
                self._first[k] = z
            placed = st.last_placement
            rows, resid, _ = prior.position_rows_at_frame(z, placed, self._first[k])
            info = ev.information(rows, resid, self._noise[k])
            self._frames[k] = info if self._frames[k] is None else self._frames[k] + info
            self._placements[k].append(placed)
        self._n += 1
        self._resp, self._cached = None, None
        return self

    def _require_frame(self, what: str) -> None:
        if self._n == 0:
            raise RuntimeError(f"MixtureStream.{what} needs a frame first: call observe()")

    @property
    @_in_turn
    def log_evidence(self) -> torch.Tensor:
        """(K,) each component's log evidence of the frames so far (and e*) at its stream's
        placements, at independent frames, in original units."""
        self._require_frame("log_evidence")
        if self._resp is None:
            out = []
            for info, env_info, (obs_ls, env_ls) in zip(
                self._frames, self._base, self._log_scale, strict=True
            ):
                ll = ev.log_evidence(info + env_info)[0]  # (1,) with e*'s term, else ()
                out.append((ll - self._n * obs_ls - env_ls).reshape(()))
            logev = torch.stack(out)
            self._resp = (logev, torch.softmax(self._log_w + logev, -1))
        return self._resp[0]

    @property
    def responsibilities(self) -> torch.Tensor:
        """(K,) p(skill k | the frames so far): softmax(log w_k + ``log_evidence``)."""
        self.log_evidence  # noqa: B018 (forms both)
        return self._resp[1]

    @property
    def skill(self) -> torch.Tensor:
        """The most likely component so far (0-dim long)."""
        return self.responsibilities.argmax(-1)

    @_in_turn
    def predict(self) -> MixturePrediction:
        """Every component's streamed prediction and the responsibilities so far, as a
        [`MixturePrediction`][eaip_torch.mixture.MixturePrediction]. Repeated calls without a
        new frame return the same object."""
        self._require_frame("predict")
        if self._cached is None:
            preds = tuple(st.predict() for st in self.streams)
            self._cached = MixturePrediction(
                preds, self.responsibilities, self.log_evidence, self.skills, self._log_w
            )
        return self._cached


class _ComponentStream(StreamingPredictor):
    """A component's stream inside a `MixtureStream`: its frames, start and robot states are
    checked against the mixture's range (``rng``, every skill's demonstrations), and its e*
    is warned of by the mixture, not against the component's own demonstrations alone."""

    def __init__(self, model, rng, *args) -> None:
        self._mixture_range = rng
        super().__init__(model, *args)

    def _input_range(self, prior):
        return self._mixture_range

    def _warn_env(self) -> None:
        pass


def responsibility_trace(mixture: MixtureIP, frames, env=None) -> torch.Tensor:
    """(B, T', K) the responsibilities after each frame of movements ``frames`` (B, T', n)
    (or (T', n), giving (T', K)) of the observed DoFs in original units, each streamed through
    a [`MixtureStream`][eaip_torch.mixture.MixtureStream]; ``env``: e* (B, k) (or (k,)),
    one per movement, for EaIP components."""
    y = as_tensor(frames, "frames")
    if y.dim() not in (2, 3):
        raise ValueError(f"frames must have shape (B, T', n) or (T', n), got {tuple(y.shape)}")
    single = y.dim() == 2
    y = y[None] if single else y
    envs = [None] * y.shape[0]
    if env is not None:
        e = as_tensor(env, "env")
        e = e.reshape(1, -1) if single or e.dim() < 2 else e
        if e.shape[0] != y.shape[0]:
            raise ValueError(
                f"env must have {y.shape[0]} rows (one per movement), got {tuple(e.shape)}"
            )
        envs = list(e)
    out = []
    for movement, e in zip(y, envs, strict=True):
        stream = MixtureStream(mixture, env=e)
        out.append(torch.stack([stream.observe(f).responsibilities for f in movement]))
    out = torch.stack(out)
    return out[0] if single else out


def _groups(labels: torch.Tensor, k: int) -> list[list[int]]:
    return [torch.nonzero(labels == j).reshape(-1).tolist() for j in range(k)]


def _plain_selection(sel):
    if sel is None:
        return None
    out = dict(sel)
    for key in ("errors", "margins"):
        if key in out:
            out[key] = {str(k): None if v is None else float(v) for k, v in out[key].items()}
    return out


def _selection_of_payload(sel):
    """``selection`` as fit left it, from a file's (whose keys are strings): the errors and
    margins keyed by the number of components again."""
    if not isinstance(sel, dict):
        return sel
    out = dict(sel)
    for key in ("errors", "margins"):
        if isinstance(out.get(key), dict):
            out[key] = {int(k) if str(k).isdigit() else k: v for k, v in out[key].items()}
    return out


def values_noise(priors, weights: torch.Tensor) -> torch.Tensor:
    """(n,) the observed values' noise variances in original units under which the
    responsibilities compare the components (module docstring): sum_k w_k sigma_k^2
    obs_scale_k^2, each component's own noise pooled by its weight."""
    w = weights.to(priors[0].loc.dtype)
    return sum(wk * float(p.noise_var) * p.obs_scale.square() for wk, p in zip(w, priors))


def _predict_components(
    components, weights, skills, observed, env=None, start=None, t_star=None, robot=None, rng=None
) -> MixturePrediction:
    """Every component's prediction and their responsibilities, softmax(log w + evidence).
    ``rng``: the `InputRange` every component checks the frames and the start against (the
    mixture's, over every skill's demonstrations); None: each its own, with its warnings."""
    # every component on the same frames: no idle start is left out (eaip_torch.idle)
    if rng is None:
        preds = tuple(
            c._prediction(observed, env, start, t_star, robot, idle_start=False) for c in components
        )
    else:
        preds = tuple(
            _predict(
                c.prior,
                observed,
                env if c.uses_env else None,
                start,
                t_star,
                robot,
                rng,
                idle_start=False,
            )
            for c in components
        )
    st = _stacked([p.prior for p in preds], weights=weights, tokens=_env_tokens(preds))
    logev = _log_evidences(st, preds, observed, env)
    log_w = torch.log(weights).to(logev)
    resp = torch.softmax(log_w + logev, -1)
    return MixturePrediction(preds, resp, logev, skills, log_w)


class _Stacked:
    """What `log_evidences` needs of K priors that does not depend on the observation, padded
    to one rank r and stacked (built once per set of priors, which are immutable): one table
    (K T, 2 (n r + n + 1)) per reference frame of the observed DoFs' position rows, whitened
    by the rows' noise (1/sd per DoF), and of their prior responses (whitened too) and start
    responses p0, each beside its step to the next frame (so that the interpolation between
    two frames is one gather and one fused multiply-add, into contiguous rows); the
    standardisation's scale folded into 1/sd; e*'s rows at the prior means whitened by their
    noise, and their Gram added to the identity, since they do not depend on the frames."""

    def __init__(self, priors, noise: torch.Tensor | None = None) -> None:
        first = priors[0]
        self.priors = tuple(priors)  # held: the cache's key is their identity
        self.length, self.n = first.length, len(first.observed_dofs)
        if any(p.length != self.length or len(p.observed_dofs) != self.n for p in priors):
            raise ValueError("the components' priors differ in length or observed DoFs")
        k, t, n = len(priors), self.length, self.n
        self.r = r = max(p.rank for p in priors)
        dt = first.loc.dtype
        scale = torch.stack([p.obs_scale for p in priors])  # (K, n)
        # each row's noise variance (K, n) in the component's standardised units: its own
        # sigma^2, or the values' noise variances in original units (n,) rescaled
        if noise is None:
            var = torch.tensor([float(p.noise_var) for p in priors], dtype=dt)[:, None].expand(k, n)
        else:
            var = noise.to(dt) / scale.square()
        isd = var.rsqrt()
        rows, aux = [], []
        for j, p in enumerate(priors):
            got = p.observed_position_table.view(t, n, p.rank) * isd[j, :, None]
            rows.append(torch.nn.functional.pad(got, (0, r - p.rank)).reshape(t, n * r))
            a = p.observed_offset_table
            aux.append(torch.cat([a[:, :n] * isd[j], a[:, n:]], 1))
        rows, aux = torch.stack(rows), torch.stack(aux)  # (K, T, n r), (K, T, n + 1)

        def with_step(v):  # [v_t | v_{t+1} - v_t]; the last frame's step is never read
            step = torch.nn.functional.pad(v[:, 1:] - v[:, :-1], (0, 0, 0, 1))
            return torch.cat([v, step], -1)

        self.split = (n * r, n * r, n + 1, n + 1)
        self.table = torch.cat([with_step(rows), with_step(aux)], -1).reshape(k * t, -1)
        self.loc = torch.stack([p.obs_loc for p in priors])[:, None, None, :]
        self.zscale = (isd / scale)[:, None, None, :]  # standardised and whitened at once
        # per frame: half of log det R plus the standardisation's Jacobian
        self.half_frame = 0.5 * torch.log(var).sum(1) + torch.log(scale).sum(1)
        self.base = torch.arange(k)[:, None, None] * t
        self.eye = torch.eye(r, dtype=dt)
        self.frames: dict = {}  # T' -> (0 ... T' - 1) / (T' - 1)
        # (T', t* of each component) -> `_factors` of one movement, where every component's
        # strategy keeps tables (as its own predictions do: kept per T' and t*)
        self.kept: dict = {}
        self.max_kept = 32
        self.uses_env = [p.uses_env for p in priors]
        self.env = None
        # formed per call where any component's e* rows are (a likelihood being trained, or
        # one that no key describes: see engine.env_state)
        self.trainable = any(u and env_state(p) is None for u, p in zip(self.uses_env, priors))
        if any(self.uses_env) and not self.trainable:
            self.env = self._env(priors)
        self.keeps = not self.trainable and all(p.strategy.keeps_tables for p in priors)
        self.requires_grad = any(p.observed_position_table.requires_grad for p in priors)

    def _env(self, priors):
        """(centre, 1/(sd scale) (K, 1, k): e*'s whitened residual is (e* - centre) /
        (sd scale); its whitened rows transposed (K, 1, r, k); half log det R plus the
        Jacobian (K,); rows per component (K,)) at the prior means; zeros for a component
        without e*."""
        dims = {p.env_dim for p, u in zip(priors, self.uses_env) if u}
        if len(dims) != 1:
            raise ValueError("the components' priors differ in the size of e*")
        (ke,) = dims
        dt = priors[0].loc.dtype
        z = torch.zeros(ke, dtype=dt)
        centre, w, rows, half = [], [], [], []
        for p, u in zip(priors, self.uses_env):
            if not u:
                centre.append(z), w.append(z)
                rows.append(torch.zeros(ke, self.r, dtype=dt))
                half.append(torch.zeros((), dtype=dt))
                continue
            h, jf = p.env_prior_rows()
            sd = p.env_noise().to(dt).expand(ke).rsqrt()
            centre.append(p.env_loc + h * p.env_scale), w.append(sd / p.env_scale)
            rows.append(torch.nn.functional.pad(jf * sd[:, None], (0, self.r - p.rank)))
            half.append(-torch.log(sd).sum() + torch.log(p.env_scale).sum())
        m = torch.tensor([ke * u for u in self.uses_env], dtype=dt)
        rows_t = torch.stack(rows).mT[:, None]  # (K, 1, r, k)
        centre, w = torch.stack(centre)[:, None], torch.stack(w)[:, None]
        return centre, w, rows_t, torch.stack(half), m

    def frame_steps(self, n_obs: int) -> torch.Tensor:
        got = self.frames.get(n_obs)
        if got is None:
            got = torch.arange(n_obs, dtype=self.table.dtype) / (n_obs - 1)
            self.frames[n_obs] = got
        return got


_STACKED: dict = {}  # tuple of prior ids -> _Stacked (a few recent sets of components)
_LOCK = threading.Lock()  # for the evictions of _STACKED and of the stacks' kept factors


def _stacked(priors, noise: torch.Tensor | None = None, weights=None, tokens=None) -> _Stacked:
    """The `_Stacked` of ``priors`` under ``noise`` (n,), or under the values' noise of the
    mixture weights ``weights`` (`values_noise`, formed once with the stack), or each
    component's own (both None). ``tokens``: each component prediction's key of its e* rows
    as its strategy keeps them (`_env_tokens`): a stack is kept under them, so that a
    likelihood edited in place since is met with its rows as they are now; None for a
    component with e* (a likelihood that no key describes, or tables not kept): formed anew."""
    if tokens is not None and any(
        t is None and p.uses_env for t, p in zip(tokens, priors, strict=True)
    ):
        return _Stacked(priors, noise if weights is None else values_noise(priors, weights))
    w = None if weights is None else tuple(weights.tolist())
    ids = tuple(id(p) for p in priors)
    key = (ids, None if noise is None else tuple(noise.tolist()), w, tokens)
    got = _STACKED.get(key)
    if got is None or got.trainable:  # a likelihood in training: its e* rows formed anew
        if weights is not None:
            noise = values_noise(priors, weights)
        got = _Stacked(priors, noise)
        with _LOCK:  # a controller's threads may predict at once
            if len(_STACKED) >= 8:
                _STACKED.pop(next(iter(_STACKED)), None)
            _STACKED[key] = got
    return got


def _env_tokens(preds) -> tuple:
    """Each prediction's key of the e* rows its strategy keeps (its band's key), or None."""
    return tuple(None if p._band_key is None else p._band_key[1] for p in preds)


def log_evidences(
    preds: Sequence[Prediction], observed, env=None, noise: torch.Tensor | None = None
) -> torch.Tensor:
    """(..., K) each prediction's log evidence of ``observed`` (T', n) or (B, T', n) (and e*)
    at its own t*, with the frames independent (kappa = 1), in original units (module
    docstring): the number `engine.log_evidence_at` gives at kappa = 1 less the
    standardisation's log Jacobian, for the K components' predictions at once.

    The marginal of the m observed values under theta = mu + F z, z ~ N(0, I_r), is
    N(H mu + offset, A A^T + R) with A = H F (m x r): by the determinant lemma and Woodbury
    it needs only A (the position tables' rows at the frames' placements, as
    `FittedPrior.interpolate_position_tables` forms them) and the r x r Cholesky factor L of
    C = I + A^T R^-1 A,

        log det(A A^T + R) = log det R + log det C,
        resid^T (A A^T + R)^-1 resid = |R^-1/2 resid|^2 - |L^-1 A^T R^-1 resid|^2,

    O(m r^2 + r^3) per item. The K components are one gather, one batched product and one
    batched factorisation: a smaller rank is padded with zero columns (C gains an identity
    block, which changes neither term).

    ``noise``: the observed values' noise variances (n,) in original units, the same for every
    component (`values_noise`); None: each component's own sigma^2 (times its scale^2)."""
    st = _stacked([p.prior for p in preds], noise, tokens=_env_tokens(preds))
    return _log_evidences(st, preds, observed, env)


def _log_evidences(st: _Stacked, preds, observed, env) -> torch.Tensor:
    y = as_tensor(observed, "observed", dtype=st.table.dtype)
    squeeze = y.dim() == 2
    y = y.unsqueeze(0) if squeeze else y
    b = y.shape[0]
    if squeeze:
        t_star = [float(p.t_star) for p in preds]
    else:
        t_star = torch.stack([p.t_star.reshape(-1).expand(b) for p in preds]).to(y.dtype)
    out = _evidence_at(st, y, t_star, env).T
    return out.squeeze(0) if squeeze else out


def _factors(st: _Stacked, n_obs: int, t_star: torch.Tensor, env_rows=None):
    """What the evidence of T' = ``n_obs`` frames at t* (K, B) needs that does not depend on
    the frames' values (the model is linear-Gaussian; ``env_rows``: `_Stacked._env`'s, None
    without e*): the whitened rows A, e*'s below them
    (K B, T' n [+ k], r), the prior and start responses (K, B, T', n + 1), the transposed
    Cholesky factor L^T of C = I + A^T R^-1 A (K B, r, r), and the evidence's constant
    -(m log 2 pi + log det R + log det C) / 2 less the standardisation's log Jacobian (K B,)."""
    b = t_star.shape[1]
    k, t, r, n = t_star.shape[0], st.length, st.r, st.n
    # the placement and the interpolation of FittedPrior.placement_indices and
    # interpolate_position_tables, for the K stacked tables at once: each frame's rows are
    # those of reference frame lo plus frac times the step to lo + 1
    idx = st.frame_steps(n_obs) * (t_star - 1).unsqueeze(-1)  # (K, B, T')
    lo = idx.floor().clamp_(0, t - 2)
    frac = (idx - lo).clamp_(0, 1).unsqueeze(-1)
    rows, d_rows, aux, d_aux = st.table[lo.long() + st.base].split(st.split, -1)
    rows = torch.addcmul(rows, frac, d_rows).view(k * b, n_obs * n, r)
    aux = torch.addcmul(aux, frac, d_aux)
    m, half = float(n_obs * n), n_obs * st.half_frame
    rows_t = rows.mT
    if env_rows is not None:
        _, _, e_rows_t, e_half, e_m = env_rows
        rows_t = torch.cat([rows_t, e_rows_t.expand(k, b, r, -1).reshape(k * b, r, -1)], -1)
        m, half = m + e_m, half + e_half
    chol = torch.linalg.cholesky(torch.baddbmm(st.eye, rows_t, rows_t.mT))
    logdet_c = 2 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
    m = torch.as_tensor(m, dtype=chol.dtype).reshape(-1, 1)  # a float alone, (K,) with e*
    const = -0.5 * (m * math.log(2 * math.pi) + logdet_c.view(k, b)) - half.reshape(-1, 1)
    return rows_t.contiguous().mT, aux, chol.mT, const.reshape(-1)


def _evidence_at(st: _Stacked, y: torch.Tensor, t_star, env) -> torch.Tensor:
    """(K, B) `log_evidences` of frames y (B, T', n) in original units at t* (K, B), or for
    B = 1 at t* given as K floats (the key of the factors kept for them)."""
    b, n_obs, n = y.shape
    k = len(st.priors)
    # e*'s rows at the prior means: the stack's, or formed for this call (a likelihood in
    # training, or one no key describes)
    env_rows = None if not any(st.uses_env) else (st.env or st._env(st.priors))
    if isinstance(t_star, list):
        key = (n_obs, *t_star)
        keeps = st.keeps and not (st.requires_grad and torch.is_grad_enabled())
        got = st.kept.get(key) if keeps else None
        if got is None:
            t = torch.tensor(t_star, dtype=y.dtype)[:, None]
            got = _factors(st, n_obs, t, env_rows)
            if keeps:
                with _LOCK:
                    if len(st.kept) >= st.max_kept:
                        st.kept.pop(next(iter(st.kept)), None)
                    st.kept[key] = got
    else:
        got = _factors(st, n_obs, t_star, env_rows)
    rows, aux, chol_t, const = got
    zw = (y - st.loc) * st.zscale  # (K, B, T', n): standardised, then whitened
    resid = (zw - aux[..., :n] - aux[..., n:] * zw[:, :, :1]).view(k * b, -1)
    if env_rows is not None:
        centre, w = env_rows[:2]
        e = as_tensor(env, "env", dtype=y.dtype).reshape(-1, centre.shape[-1]).expand(b, -1)
        resid = torch.cat([resid, ((e - centre) * w).view(k * b, -1)], -1)
    # u^T = resid^T A L^-T: row vectors, whose batched products run faster here
    u = torch.linalg.solve_triangular(chol_t, resid.unsqueeze(1) @ rows, upper=True, left=False)
    quad = torch.linalg.vecdot(resid, resid) - torch.linalg.vecdot(u, u).view(-1)
    return (const - 0.5 * quad).view(k, b)
