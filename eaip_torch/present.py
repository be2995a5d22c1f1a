"""The future continues from the present: the DMP restarted at t* from the present state.

After the observation ends, the observed DoFs are where the last frame puts them, moving as
the last frames move. The posterior mean of eq 14 need not pass there: the prior's span (rank
S - 1) rarely holds the partner's own deviation. A DMP restarted at t* from the present state
(position and velocity) with the posterior parameters follows eq 1 from there. Eq 1 is linear
and time invariant, so that rollout is the posterior rollout plus the spring-damper's free
response to the gap at t*:

    y_c(t) = y(t) + p0(t - t*) (y* - y(t*)) + p1(t - t*) (v* - v(t*)),     t >= t*

with p0, p1 the responses to a unit start position and velocity (those of
:meth:`eaip_torch.dmp.DMP.rollout_operator`), y*, v* the present state and y(t*), v(t*) the
rollout's. The rollout is affine in the latent z of theta = mu + F z, and so is the gap, so
y_c is affine in z too: its band, samples and via-points stay exact (this module's
:class:`Present` carries the affine pieces; :func:`apply_mean`, :func:`band_variance`,
:func:`rows_at`).

* The observed DoFs: the gap y* - y(t*), v* - v(t*) is the value at the last frame and the
  slope of a least-squares line through the gaps between the last frames and the rollout at
  their placements (the frames placed on the reference as for the evidence, so velocities are
  per unit of the reference's normalised time), over :func:`window` frames.
* The robot's DoFs, where its measured joints ``robot`` are given: y* is the measurement and
  v* the rollout's own velocity (a joint reading carries no velocity), so only the position
  gap is closed.

The free response of eq 1 decays at the rate alpha_y tau / 2 (critically damped at the
default beta_y = alpha_y / 4): the gap closes over about 4 / (alpha_y tau) of the movement.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

# the present state is read off the last frames spanning this fraction of the free response
# time 1 / (alpha_y tau / 2) of eq 1 (the time over which the gap itself changes): about 8
# reference frames of 250 at the default gains. Measured: 0.15 follows clean handwriting
# (LASA) a little better but lets 3 px of tracking noise through (10% worse on the noisy toy
# than no continuation); 1.0 smooths the noise and lags the handwriting; 0.4 keeps both
RESPONSE_TIMES = 0.4


@dataclass(frozen=True)
class Present:
    """The present state of the continued DoFs as affine functions of the latent z.

    ``step`` (B,) the reference index of the present (t* - 1, 0-based); ``dofs`` the DoFs
    continued; the position gap is ``pos0 - pos_rows @ z`` (B, c) and the velocity gap
    ``vel0 - vel_rows @ z`` (B, c), standardised units (velocity per unit normalised time),
    with ``pos_rows``, ``vel_rows`` (B, c, r)."""

    step: torch.Tensor
    dofs: tuple[int, ...]
    pos0: torch.Tensor
    pos_rows: torch.Tensor
    vel0: torch.Tensor
    vel_rows: torch.Tensor

    def select(self, sl) -> Present:
        """The items ``sl`` (a slice or index tensor) of the batch."""
        return Present(
            self.step[sl],
            self.dofs,
            self.pos0[sl],
            self.pos_rows[sl],
            self.vel0[sl],
            self.vel_rows[sl],
        )

    def gaps(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(position gap, velocity gap), (B, c) each, at latent z (B, r)."""
        zc = z.unsqueeze(-1)
        pos = self.pos0 - (self.pos_rows @ zc).squeeze(-1)
        vel = self.vel0 - (self.vel_rows @ zc).squeeze(-1)
        return pos, vel


def _responses(prior, step: torch.Tensor, steps: torch.Tensor | None = None):
    """(P0, P1) (B, K): the free responses p0, p1 at each of ``steps`` (K,) (default every
    step 0 ... T-1) from each item's present ``step`` (B,) on, 0 before it: at the present
    itself (p0 = 1, p1 = 0) the continued rollout is the present state."""
    t = prior.length
    if steps is None:
        steps = torch.arange(t, device=step.device)
    lag = steps[None, :] - step[:, None]
    after = lag >= 0
    lag = lag.clamp(0, t - 1)
    zero = torch.zeros((), dtype=prior.p0.dtype, device=prior.p0.device)
    return torch.where(after, prior.p0[lag], zero), torch.where(after, prior.p1[lag], zero)


def window(prior, n_obs: int, t_star: torch.Tensor) -> torch.Tensor:
    """Frames (B,) long of the line fitted to the last frames' gap, for T' = ``n_obs`` frames
    ending at t* (B,): those of the last :data:`RESPONSE_TIMES` free-response times
    1 / (alpha_y tau / 2) of the movement, at the observation's rate of (t* - 1) / (T' - 1)
    reference frames per frame; at least 2 (a line) and at most T'."""
    ref = RESPONSE_TIMES * (prior.length - 1) * 2.0 / (prior.dmp.alpha_y * prior.dmp.tau)
    per_frame = (t_star.to(torch.float64) - 1).clamp_min(1.0) / (n_obs - 1)
    return (ref / per_frame).round().long().add(1).clamp(2, n_obs)


def observed_present(prior, z_obs: torch.Tensor, t_star: torch.Tensor) -> Present:
    """The observed DoFs' :class:`Present` from standardised frames z_obs (B, T', n) placed
    on reference frames 1 ... t* (B,) (as the evidence places them)."""
    n_obs = z_obs.shape[1]
    w = window(prior, n_obs, t_star)
    k = int(w.max())
    idx = prior.placement_indices(n_obs, t_star)[:, n_obs - k :]  # (B, W)
    return frames_present(prior, z_obs[:, n_obs - k :], idx, n_obs, t_star, z_obs[:, 0], w)


def frames_present(prior, frames, idx, n_obs: int, t_star, y0, w=None) -> Present:
    """:class:`Present` of the observed DoFs from the last K frames (B, K, n) standardised,
    placed at reference indices idx (B, K), of T' = ``n_obs`` frames ending at t* (B,), of a
    movement that started at y0 (B, n); ``w`` (B,): how many of the K each item uses (all
    by default).

    The gap between the frames and the rollout at their placements is fitted with a line in
    time by least squares: its value at the last frame is the position gap, its slope the
    velocity gap. The frames are taken evenly spaced at the observation's mean rate,
    (t* - 1) / (T' - 1) reference frames per frame (a frame placed by DTW may share its
    reference frame with its neighbour). The fit is linear in the gap, so the gaps stay
    affine in z; it averages the tracking noise of its frames, where the last frame alone,
    and a difference of two, would carry it whole."""
    b, k, n = frames.shape
    r = prior.rank
    dtype = frames.dtype
    rows, aux = prior.interpolate_position_tables(idx)
    rows = rows.reshape(b, k, n, r)
    aux = aux.reshape(b, k, n + 1)
    # the rollout's position at the frames without the latent part: the prior mean's
    # response plus the start position's (see FittedPrior.position_rows)
    const = aux[..., :n] + aux[..., n:] * y0[:, None]
    gap = frames - const  # (B, K, n): the gap at z = 0
    # least-squares line through (u_j, gap_j) over each item's last w frames, u_j = j - (K-1)
    # frames (0 at the last): its value at u = 0 and slope per frame, as fixed weights
    u = torch.arange(k, dtype=dtype, device=frames.device) - (k - 1)
    w = torch.full((b,), k, device=frames.device) if w is None else w.to(frames.device)
    use = (u[None, :] > -w[:, None].to(dtype)).to(dtype)  # (B, K)
    cnt = use.sum(-1, keepdim=True)
    mean_u = (use * u).sum(-1, keepdim=True) / cnt
    dev = use * (u - mean_u)
    slope_w = dev / dev.square().sum(-1, keepdim=True)
    value_w = use / cnt - mean_u * slope_w
    # a frame is (t* - 1) / ((T' - 1) (T - 1)) of the normalised time
    ds = (t_star.to(dtype) - 1) / ((n_obs - 1) * (prior.length - 1))
    ds = ds.clamp_min(torch.finfo(dtype).tiny)
    pos0 = torch.einsum("bk,bkn->bn", value_w, gap)
    vel0 = torch.einsum("bk,bkn->bn", slope_w, gap) / ds[:, None]
    pos_rows = torch.einsum("bk,bknr->bnr", value_w, rows)
    vel_rows = torch.einsum("bk,bknr->bnr", slope_w, rows) / ds[:, None, None]
    step = t_star.long() - 1
    return Present(step, tuple(prior.observed_dofs), pos0, pos_rows, vel0, vel_rows)


def robot_present(prior, robot_z: torch.Tensor, t_star: torch.Tensor, y0: torch.Tensor, dofs=None):
    """The robot's DoFs' :class:`Present` from their standardised measurement robot_z (B, c)
    at t* (B,), for a rollout from the standardised start y0 (B, N): the position gap only.
    ``dofs``: the c DoFs measured (by default every DoF that is not observed)."""
    if dofs is None:
        od = set(prior.observed_dofs)
        dofs = [d for d in range(prior.n_dofs) if d not in od]
    dofs = tuple(dofs)
    j = (t_star - 1).long()
    d = torch.tensor(dofs, device=j.device)
    pos_rows = prior.pos_F[d][:, j].transpose(0, 1)  # (B, c, r)
    resp = prior.pos_mu[d][:, j].T + prior.p1[j, None] * prior.start_vel_mean[d]
    const = resp + prior.p0[j, None] * y0[:, d]
    zeros = torch.zeros_like(pos_rows)
    return Present(t_star - 1, dofs, robot_z - const, pos_rows, torch.zeros_like(robot_z), zeros)


def merge(a: Present | None, b: Present | None) -> Present | None:
    """One :class:`Present` of two over disjoint DoFs (either may be None)."""
    if a is None or b is None:
        return a if b is None else b
    cat = torch.cat
    return Present(
        a.step,
        a.dofs + b.dofs,
        cat([a.pos0, b.pos0], 1),
        cat([a.pos_rows, b.pos_rows], 1),
        cat([a.vel0, b.vel0], 1),
        cat([a.vel_rows, b.vel_rows], 1),
    )


def apply_mean(prior, present: Present | None, mean: torch.Tensor, z: torch.Tensor):
    """The continued mean (B, T, N) in original units: ``mean`` (the posterior rollout at
    latent z (B, r)) plus the free response to the gap at the present."""
    if present is None:
        return mean
    pos, vel = present.gaps(z)  # (B, c)
    p0, p1 = _responses(prior, present.step)  # (B, T)
    d = list(present.dofs)
    corr = p0[..., None] * pos[:, None] + p1[..., None] * vel[:, None]  # (B, T, c)
    out = mean.clone()
    out[..., d] += corr * prior.scale[d]
    return out


def rows_at(prior, present: Present | None, steps: torch.Tensor, dofs, rows, offset):
    """The affine map of the continued positions of DoFs ``dofs`` (n,) at ``steps`` (K,):
    rows (K, n, r) or (B, K, n, r) and offset (B, K, n) of the posterior rollout
    (standardised units, positions = offset + rows @ z) with the free response's terms
    added where a DoF is continued. Returns (rows (B, K, n, r), offset (B, K, n))."""
    if present is None:
        return rows, offset
    b = offset.shape[0]
    rows = rows.expand(b, *rows.shape[-3:]).clone()
    offset = offset.clone()
    where = {d: i for i, d in enumerate(present.dofs)}
    cols = [j for j, d in enumerate(dofs) if d in where]
    if not cols:
        return rows, offset
    src = [where[dofs[j]] for j in cols]
    p0, p1 = _responses(prior, present.step, steps)  # (B, K)
    p0, p1 = p0[..., None], p1[..., None]
    rows[:, :, cols] -= p0[..., None] * present.pos_rows[:, None, src] + (
        p1[..., None] * present.vel_rows[:, None, src]
    )
    offset[:, :, cols] += p0 * present.pos0[:, None, src] + p1 * present.vel0[:, None, src]
    return rows, offset


def band_variance(prior, present: Present | None, var: torch.Tensor, chol: torch.Tensor):
    """The latent part of the band's variance (B, T, N) in original units with the
    continuation: for a continued DoF at a step after the present, the row g of the rollout
    becomes g - s (P0 a + P1 b) (s the DoF's scale, a and b its position and velocity rows),
    whose variance under the posterior covariance P = C^-1 (C = chol chol^T) is expanded
    term by term: one solve per item, no (B, r, T N) temporaries."""
    if present is None:
        return var
    d = list(present.dofs)
    b, r = chol.shape[0], chol.shape[-1]
    t = prior.length
    a, bb = present.pos_rows, present.vel_rows  # (B, c, r)
    both = torch.cat([a, bb], 1).transpose(-1, -2)  # (B, r, 2c)
    p_both = torch.cholesky_solve(both, chol)  # P [a | b]
    c = len(d)
    pa, pb = p_both[..., :c], p_both[..., c:]  # (B, r, c)
    g = prior.mean_map[:r].reshape(r, t, prior.n_dofs)[:, :, d]  # (r, T, c), original units
    gpa = torch.einsum("rtc,brc->btc", g, pa)
    gpb = torch.einsum("rtc,brc->btc", g, pb)
    apa = (a * pa.transpose(-1, -2)).sum(-1)  # (B, c)
    apb = (a * pb.transpose(-1, -2)).sum(-1)
    bpb = (bb * pb.transpose(-1, -2)).sum(-1)
    p0, p1 = _responses(prior, present.step)  # (B, T)
    p0, p1 = p0[..., None], p1[..., None]
    s = prior.scale[d]
    extra = -2 * s * (p0 * gpa + p1 * gpb) + s**2 * (
        p0**2 * apa[:, None] + 2 * p0 * p1 * apb[:, None] + p1**2 * bpb[:, None]
    )
    out = var.clone() if var.dim() == 3 else var.reshape(b, t, -1).clone()
    # the expansion of a squared norm: rounding alone can take it below 0
    out[..., d] = (out[..., d] + extra).clamp_min(0)
    return out


def deviation(prior, present: Present | None, dev: torch.Tensor, z: torch.Tensor):
    """Deviations dev (k, B, T, N) of the rollout (standardised) for latent deviations z
    (k, B, r), made those of the continued rollout: the gap's latent part is subtracted
    through the free response."""
    if present is None:
        return dev
    d = list(present.dofs)
    pos = torch.einsum("bcr,kbr->kbc", present.pos_rows, z)
    vel = torch.einsum("bcr,kbr->kbc", present.vel_rows, z)
    p0, p1 = _responses(prior, present.step)  # (B, T)
    out = dev.clone()
    out[..., d] -= p0[None, ..., None] * pos[:, :, None] + p1[None, ..., None] * vel[:, :, None]
    return out
