"""Frames before the partner starts to move: an idle start, found by the evidence.

A camera usually runs before the person moves. ``predict`` spreads the observed frames evenly
over reference frames 1 ... t*, so frames of a partner who has not started yet would be placed
along the movement, where the demonstrations have already moved, and bend the prediction
towards a partner who lags.

**When it is looked for.** Each item's frame-to-frame noise sigma^2 is estimated from its own
frames (`jitter_var`: the median of the squared second differences, robust to the motion and
to a few glitches). A frame within the ball of squared radius 2 sigma^2 q around the first
frame (q the chi-squared 1 - 1e-6 quantile over the observed DoFs: two frames of one point
differ by noise of variance 2 sigma^2 per coordinate) has not moved. By reference frame j
every demonstration has left the same ball around its own start (`demo_still_reach`, which
``fit`` records). Only an item that stays inside for more than j rho + 1 frames, rho the
typical raw frames per reference frame (the phase prior's centre; the demonstrations' mean
raw length over T without it), and for more than j rho' + 1 at its own pace rho' (the raw
frames per reference frame at which its frames after the wait reach open-end DTW's t*, which
waiting frames, matched to the reference's start, barely move), is looked at: it waited
longer than any demonstration did, and is not merely slow. A partner who moves from the first
frames is predicted exactly as before, and the cost below is paid only for a wait.

**How many frames.** Those beyond the longest demonstrated wait: of K frames inside the ball,
the first k = K - round(j rho) (at most T' - 3, which ``predict`` needs). A partner who moves
more slowly than the demonstrations from the start keeps some waiting frames spread evenly,
as before; none of the movement's own frames is taken for waiting unless it stays inside the
ball longer than every demonstration did.

**Whether they waited.** Two hypotheses are scored by the log density of *all* the frames,
each at its best t* with the phase prior's log density: the frames spread evenly as usual,
and the first k frames waiting at the start (reference frame 0) with the rest spread evenly
from the movement's start at frame k. A frame on reference frame 0 has position rows zero
and the start as its prior mean, so the second density is exactly the log evidence of the
frames from k on plus `idle_log_density` of the first k (tested against the dense Gaussian).
The larger wins (even odds: the wait is only a hypothesis where it is longer than any
demonstration's); ``predict`` then runs on the frames from k on.

It applies where the phase is chosen by the evidence (``phase_refine > 0``) in position space
(``obs_space="position"``), the defaults, to ``predict`` of an `InteractionPrimitive` or
`EnvironmentAdaptiveIP`; a `MixtureIP` does not look (its responsibilities score every
component on the same frames). Pauses during the movement and a hold at its end are not detected:
a [`StreamingPredictor`][eaip_torch.streaming.StreamingPredictor] places each frame where its
DTW match ends, and so follows both.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from . import engine
from .conditioning import _far_distance
from .evidence import whiten_frames


def typical_rate(prior) -> float:
    """Raw frames per reference frame of a typical partner: exp(-m), m the phase prior's mean
    log rate (reference frames per raw frame); without raw lengths, the demonstrations' mean
    raw length over T (1 where they were given at T frames)."""
    if prior.rate_prior is None:
        return 1.0 / prior.rate
    return math.exp(-float(prior.rate_prior[0]))


# the median of chi-squared with one degree of freedom: a median of squares over variance
_CHI2_1_MEDIAN = 0.454936


def jitter_var(z_obs: torch.Tensor) -> torch.Tensor:
    """Each item's frame-to-frame noise variance (B,) from its frames (B, T', n): the median
    of the squared second differences over frames and DoFs, which is 6 sigma^2 times the
    median of chi-squared(1) for white noise of variance sigma^2 on a motion smooth at the
    frame rate (a robust estimate: a few fast frames or glitches do not move a median)."""
    d2 = torch.diff(z_obs.detach(), n=2, dim=1).square().flatten(1)
    if d2.device.type == "cpu" and d2.shape[0] > 16:
        # numpy's selection (introselect) finds the same lower median as torch.median, which
        # sorts, in a third of the time for a batch (for a few items its overhead is more)
        half = (d2.shape[1] - 1) // 2
        low = np.partition(d2.numpy(), half, axis=1)[:, half]
        median = torch.from_numpy(low).to(d2.dtype)
    else:
        median = d2.median(-1).values
    return median / (6.0 * _CHI2_1_MEDIAN)


def demo_still_reach(z: torch.Tensor) -> torch.Tensor:
    """The least any demonstration has moved from its start by each reference frame (T,):
    the minimum over demonstrations z (S, T, n) (standardised, the observed DoFs) of the
    running maximum of their squared distance from their first frame. Its first frame past a
    radius is the frame by which every demonstration has left that ball around its start."""
    reach = (z - z[:, :1]).square().sum(-1).cummax(1).values  # (S, T)
    return reach.amin(0).contiguous()


def still_radius2(var: torch.Tensor, n: int) -> torch.Tensor:
    """The squared radius 2 sigma^2 q (B,) of the ball around the first frame within which a
    frame of n DoFs is the partner not yet moving, for noise variance ``var`` (B,)."""
    return 2.0 * var * _far_distance(n)


def idle_log_density(prior, frames: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
    """log density (B,) of k idle frames ``frames`` (B, k, n), standardised, placed on reference
    frame 0 before a movement that starts at ``start`` (B, n), the frame after them: residuals
    e_i = frames_i - start, AR(1)-whitened with the prior's ``frame_rho`` as the frames of
    `engine.FittedPrior.position_rows` are, including the innovation of the start frame on the
    last of them; variance ``noise_var`` per row."""
    _, k, n = frames.shape
    rho, var = prior.frame_rho, float(prior.noise_var)
    e = frames - start.unsqueeze(1)
    chain = torch.cat([e, torch.zeros_like(e[:, :1])], dim=1)  # the start's residual is 0
    # (B, k + 1, n): the last is the start frame's innovation on the last idle frame, which
    # replaces that frame's own term in the evidence of the frames from the start on (0 there)
    quad = whiten_frames(chain, rho, 1).square().sum((1, 2))
    logdet = k * n * (math.log(2 * math.pi * var) + (math.log1p(-rho * rho) if rho else 0.0))
    return -0.5 * (quad / var + logdet)


def _applies(prior) -> bool:
    return prior.phase_refine > 0 and prior.obs_space == "position"


def leading_still(prior, z_obs: torch.Tensor):
    """(K (B,) long: the leading frames within the still ball of each item's first frame,
    j (B,) long: the reference frame by which every demonstration has left the same ball) of
    standardised frames z_obs (B, T', n)."""
    r2 = still_radius2(jitter_var(z_obs), z_obs.shape[-1])  # (B,)
    inside = (z_obs - z_obs[:, :1]).square().sum(-1) <= r2[:, None]  # (B, T')
    count = inside.cumprod(-1).sum(-1)
    # the first reference frame by which every demonstration has left each ball (T where
    # one never leaves it)
    return count, torch.searchsorted(prior.still_reach, r2, right=True)


def candidate_waits(prior, z_obs: torch.Tensor) -> torch.Tensor | None:
    """The waits (B,) long to compare for standardised frames z_obs (B, T', n): the frames
    beyond the longest demonstrated wait (at most T' - 3, which ``predict`` needs), 0 for an
    item that did not wait longer than any demonstration did; None where no item did, or the
    comparison does not apply (``phase_refine`` 0, forcing space)."""
    if not _applies(prior):
        return None
    count, j = leading_still(prior, z_obs)
    typical = typical_rate(prior)
    # waited longer than any demonstration did, at the typical pace
    long_stay = count > j.to(z_obs.dtype) * typical + 1
    if not bool(long_stay.any()):
        return None
    n_obs = z_obs.shape[1]
    wait = count - (j.to(z_obs.dtype) * typical).round().long()
    # and longer than any demonstration would at the partner's own pace, so that a slow
    # partner is not a waiting one: the raw frames per reference frame at which the frames
    # after the wait reach open-end DTW's t* (which waiting frames, matched to the
    # reference's start, barely move)
    asked = long_stay.nonzero().flatten()
    t_dtw = prior.dtw(z_obs[asked]).t_star.to(z_obs.dtype)
    own = (n_obs - 1 - wait[asked]).to(z_obs.dtype) / (t_dtw - 1).clamp_min(1.0)
    long_stay[asked] = count[asked] > j[asked].to(z_obs.dtype) * own + 1
    if not bool(long_stay.any()):
        return None
    wait = wait.clamp(max=n_obs - 3)
    wait = torch.where(long_stay, wait, torch.zeros_like(wait))
    return wait if bool((wait > 0).any()) else None


def choose_waits(prior, z_obs, wait, even_t_star, env=None, t_star=None):
    """Which candidate waits ``wait`` (B,) (`candidate_waits`) the evidence keeps: (drop (B,)
    long, the waited items' t* (B,) long: the search's on the frames from the wait on, or the
    known ``t_star``; 0 where the frames stay spread evenly). ``even_t_star`` (B,): the t* of
    the frames spread evenly, which ``predict`` searched already: its log posterior density
    is scored there. ``env``: the EaIP's e* in original units; ``t_star`` (B,): a known
    phase, used for both."""
    b = z_obs.shape[0]
    env = batch_env(prior, env, b)

    def part(x, idx):
        return None if x is None else x[idx]

    drop = torch.zeros(b, dtype=torch.long, device=z_obs.device)
    t_waited = torch.zeros(b, dtype=torch.long, device=z_obs.device)
    asked = (wait > 0).nonzero().flatten()
    even = _score(prior, z_obs[asked], part(env, asked), even_t_star[asked])
    for k in torch.unique(wait[asked]).tolist():
        sel = (wait[asked] == k).nonzero().flatten()
        idx = asked[sel]
        z, e = z_obs[idx], part(env, idx)
        t = engine.estimate_t_star(prior, z[:, k:], e) if t_star is None else t_star[idx]
        waited = _score(prior, z[:, k:], e, t) + idle_log_density(prior, z[:, :k], z[:, k])
        keep = waited > even[sel]
        drop[idx] = torch.where(keep, k, 0)
        t_waited[idx] = torch.where(keep, t.long(), 0)
    return drop, t_waited


def idle_frames(prior, z_obs: torch.Tensor, env=None, t_star=None) -> torch.Tensor | None:
    """How many leading frames (B,) long of standardised frames z_obs (B, T', n) are the
    partner waiting at the start, as ``predict`` decides (module docstring): None where no
    item waited longer than any demonstration did, or the comparison does not apply
    (``phase_refine`` 0, forcing space). ``env``: the EaIP's e* (B, k) in original units;
    ``t_star`` (B,) long: a known phase, used for every hypothesis."""
    wait = candidate_waits(prior, z_obs)
    if wait is None:
        return None
    even = engine.estimate_t_star(prior, z_obs, env) if t_star is None else t_star
    drop = choose_waits(prior, z_obs, wait, even, env, t_star)[0]
    return drop if bool(drop.any()) else None


def batch_env(prior, env, batch: int):
    """An EaIP's e* (k,) or (B, k) in original units as (B, k), checked as ``predict``
    checks it (None for an IP, which has none)."""
    if not prior.uses_env:
        return None
    prior.check_env(env, batch)  # the error ``predict`` gives, where env is not one
    e = torch.as_tensor(env, dtype=prior.loc.dtype, device=prior.loc.device)
    return e.reshape(-1, prior.env_dim).expand(batch, prior.env_dim)


def _score(prior, z: torch.Tensor, env, t: torch.Tensor) -> torch.Tensor:
    """The log posterior density (B,) of frames z (B, T', n) at t* ``t`` (B,): log evidence
    plus the phase prior's log density."""
    score = engine.log_evidence_at(prior, z, t, env)
    lp = prior.phase_log_prior(z.shape[1], t.to(z.dtype))
    return score if lp is None else score + lp.reshape(-1)
