"""The future continues from the present: the DMP restarted at t* from the present state.

After the observation ends, the observed DoFs are where the last frame puts them, moving as
the last frames move. The posterior mean of eq 14 need not pass there: the prior's span (rank
S - 1) rarely holds the partner's own deviation. A DMP restarted at t* from the present state
(position and velocity) with the posterior parameters follows eq 1 from there. Eq 1 is linear
and time invariant, so that rollout is the posterior rollout plus the spring-damper's free
response to the gap at t*:

    y_c(t) = y(t) + p0(t - t*) (y* - y(t*)) + p1(t - t*) (v* - v(t*)),     t >= t*

with p0, p1 the responses to a unit start position and velocity (those of
[`DMP.rollout_operator`][eaip_torch.dmp.DMP.rollout_operator]), y*, v* the present state and y(t*),
v(t*) the rollout's. The rollout is affine in the latent z of theta = mu + F z, and so is the gap,
so y_c is affine in z too: its band, samples and via-points stay exact (this module's `Present`
carries the affine pieces; `apply_mean`, `band_variance`, `rows_at`).

* The observed DoFs: the gap y* - y(t*), v* - v(t*) is the value at the last frame and the
  slope of a least-squares line through the gaps between the last frames and the rollout at
  their placements (the frames placed on the reference as for the evidence, so velocities are
  per unit of the reference's normalised time), over `window` frames.
* The robot's DoFs, where its measured joints ``robot`` are given: y* is the measurement and
  v* the rollout's own velocity (a joint reading carries no velocity), so only the position
  gap is closed.

The free response of eq 1 decays at the rate alpha_y tau / 2 (critically damped at the
default beta_y = alpha_y / 4): the gap closes over about 4 / (alpha_y tau) of the movement.
"""

from __future__ import annotations

import functools
import weakref
from dataclasses import dataclass

import torch
from torch.nn.functional import embedding_bag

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
    # (B, T, 2): the free responses p0, p1 from the present on (0 before), see _responses
    resp: torch.Tensor | None = None

    def select(self, sl) -> Present:
        """The items ``sl`` (a slice or index tensor) of the batch."""
        return Present(
            self.step[sl],
            self.dofs,
            self.pos0[sl],
            self.pos_rows[sl],
            self.vel0[sl],
            self.vel_rows[sl],
            None if self.resp is None else self.resp[sl],
        )

    def gaps(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(position gap, velocity gap), (B, c) each, at latent z (B, r)."""
        zc = z.unsqueeze(-1)
        pos = self.pos0 - (self.pos_rows @ zc).squeeze(-1)
        vel = self.vel0 - (self.vel_rows @ zc).squeeze(-1)
        return pos, vel


def scatter(base: Present, idx: torch.Tensor, part: Present) -> Present:
    """``base`` (B items) with the items at batch positions ``idx`` (G,) replaced by those of
    ``part`` (G items, the same DoFs): new tensors, ``base``'s are not written to."""

    def put(whole, some):
        out = whole.clone()
        out[idx] = some
        return out

    resp = None if base.resp is None or part.resp is None else put(base.resp, part.resp)
    return Present(
        put(base.step, part.step),
        base.dofs,
        put(base.pos0, part.pos0),
        put(base.pos_rows, part.pos_rows),
        put(base.vel0, part.vel0),
        put(base.vel_rows, part.vel_rows),
        resp,
    )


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
    ending at t* (B,): those of the last `RESPONSE_TIMES` free-response times
    1 / (alpha_y tau / 2) of the movement, at the observation's rate of (t* - 1) / (T' - 1)
    reference frames per frame; at least 2 (a line) and at most T'."""
    ref = RESPONSE_TIMES * (prior.length - 1) * 2.0 / (prior.dmp.alpha_y * prior.dmp.tau)
    if t_star.numel() == 1:  # a single prediction: plain numbers are cheaper
        per_frame = max(float(t_star) - 1.0, 1.0) / (n_obs - 1)
        return torch.tensor([min(n_obs, max(2, round(ref / per_frame) + 1))])
    per_frame = (t_star.to(torch.float64) - 1).clamp_min(1.0) / (n_obs - 1)
    return (ref / per_frame).round().long().add(1).clamp(2, n_obs)


def observed_present(prior, z_obs: torch.Tensor, t_star: torch.Tensor, y0=None) -> Present:
    """The observed DoFs' `Present` from standardised frames z_obs (B, T', n) placed
    on reference frames 1 ... t* (B,) (as the evidence places them). ``y0`` (B, n): the
    observed DoFs' start the rollout starts from, where it is not their first frame (a
    ``start`` given). What depends on (T', t*) alone (the line's weights, the fitted table
    rows, the free responses) is kept by the prior's strategy for a single prediction, whose
    t* a control loop meets again and again."""
    b, n_obs, _ = z_obs.shape
    y0 = z_obs[:, 0] if y0 is None else y0
    w = window(prior, n_obs, t_star)
    k = int(w.max())
    if b == 1:

        def fit():
            idx = prior.placement_indices(n_obs, t_star)[:, n_obs - k :]
            return _table_fit(prior, idx, n_obs, t_star, w, k)

        key = ("present", n_obs, int(t_star), z_obs.dtype, z_obs.device)
        part = _memo(prior, key, fit)
        return _with_frames(prior, part, z_obs[:, n_obs - k :], y0)
    idx = prior.placement_indices(n_obs, t_star)[:, n_obs - k :]  # (B, K)
    return frames_present(prior, z_obs[:, n_obs - k :], idx, n_obs, t_star, y0, w)


def _memo(prior, key: tuple, make) -> tuple:
    """``make()`` (a tuple of tensors), memoised under ``key`` in the prior's strategy where it
    keeps tables and no gradient runs through the fitted tables (key[1]: the observed length,
    as the strategy's tables are keyed); formed now otherwise."""
    memo = prior.strategy
    if not memo.keeps_tables or (
        torch.is_grad_enabled() and prior.observed_position_table.requires_grad
    ):
        return make()
    hit = memo.entry(key)
    if hit is None:  # formed once, through the engine's exchange with the memo
        from .engine import memo_entry

        hit = memo_entry(memo, key, make)
    return hit


def frames_present(prior, frames, idx, n_obs: int, t_star, y0, w=None) -> Present:
    """`Present` of the observed DoFs from the last K frames (B, K, n) standardised,
    placed at reference indices idx (B, K), of T' = ``n_obs`` frames ending at t* (B,), of a
    movement that started at y0 (B, n); ``w`` (B,): how many of the K each item uses (all
    by default).

    The gap between the frames and the rollout at their placements is fitted with a line in
    time by least squares: its value at the last frame is the position gap, its slope the
    velocity gap. The frames are taken evenly spaced at the observation's mean rate,
    (t* - 1) / (T' - 1) reference frames per frame (a frame placed by DTW may share its
    reference frame with its neighbour). The fit is linear in the gap, so the gaps stay
    affine in z; it averages the tracking noise of its frames, where the last frame alone,
    and a difference of two, would carry it whole. Each fit of the rollout's tables is one
    weighted bag of table rows (the interpolation's weights times the line's)."""
    part = _table_fit(prior, idx, n_obs, t_star, w, frames.shape[1])
    return _with_frames(prior, part, frames, y0)


def _table_fit(prior, idx, n_obs: int, t_star, w, k: int):
    """What `frames_present` needs of the fitted state at placements idx (B, K): the
    line's weights (B, 2, K), the fitted table rows (B, 2, n, r) and [prior | p0] (B, 2,
    n + 1), 1 / the normalised time per frame (B,), the step and the free responses."""
    b = idx.shape[0]
    n, r = len(prior.observed_dofs), prior.rank
    dtype, device = idx.dtype, idx.device
    if w is None or bool((w == w[0]).all()):
        wts = _line_weights(k, k if w is None else int(w[0])).to(dtype=dtype, device=device)
        wts = wts.expand(b, 2, k)
    else:  # one row of weights per distinct window, gathered per item
        uniq, inv = torch.unique(w, return_inverse=True)
        table = torch.stack([_line_weights(k, int(x)) for x in uniq.tolist()])
        wts = table.to(device, dtype)[inv.to(device)]
    t = prior.length
    lo = idx.floor().long().clamp(0, t - 2)  # (B, K)
    frac = (idx - lo.to(dtype)).clamp(0, 1)
    # bags (B, 2): rows lo and lo + 1 of each frame, weighted by line x interpolation weight
    pair = torch.cat([lo, lo + 1], -1).unsqueeze(1).expand(b, 2, 2 * k).reshape(2 * b, 2 * k)
    lerp = torch.cat([1 - frac, frac], -1).unsqueeze(1)  # (B, 1, 2K)
    weight = (wts.repeat(1, 1, 2) * lerp).reshape(2 * b, 2 * k)
    rows = embedding_bag(pair, prior.observed_position_table, mode="sum", per_sample_weights=weight)
    aux = embedding_bag(pair, prior.observed_offset_table, mode="sum", per_sample_weights=weight)
    # a frame is (t* - 1) / ((T' - 1) (T - 1)) of the normalised time
    ds = (t_star.to(dtype) - 1) / ((n_obs - 1) * (t - 1))
    # t* = 1 (DTW's estimate of a still observation): every frame on the first reference
    # frame, no time between them, so no velocity to read: its gap is left at 0
    inv_ds = torch.where(ds > 0, 1.0 / ds.clamp_min(torch.finfo(dtype).tiny), 0.0)
    step = t_star.long() - 1
    resp = torch.stack(_responses(prior, step), -1)
    rows = rows.reshape(b, 2, n, r)
    return (
        wts,
        rows[:, 0],
        rows[:, 1] * inv_ds[:, None, None],
        aux.reshape(b, 2, n + 1),
        inv_ds,
        step,
        resp,
    )


def _with_frames(prior, part, frames, y0) -> Present:
    """The `Present` of frames (B, K, n) and start y0 (B, n) from `_table_fit`'s
    ``part``: the line through the frames' gaps to the rollout at z = 0."""
    wts, pos_rows, vel_rows, aux, inv_ds, step, resp = part
    n = frames.shape[-1]
    # the rollout's fitted position without the latent part: the prior mean's response plus
    # the start position's (see FittedPrior.position_rows); the gap at z = 0
    gap = torch.bmm(wts, frames) - (aux[..., :n] + aux[..., n:] * y0[:, None])  # (B, 2, n)
    vel0 = gap[:, 1] * inv_ds[:, None]
    return Present(step, tuple(prior.observed_dofs), gap[:, 0], pos_rows, vel0, vel_rows, resp)


def robot_present(prior, robot_z: torch.Tensor, t_star: torch.Tensor, y0: torch.Tensor, dofs=None):
    """The robot's DoFs' `Present` from their standardised measurement robot_z (B, c)
    at t* (B,), for a rollout from the standardised start y0 (B, N): the position gap only.
    ``dofs``: the c DoFs measured (by default every DoF that is not observed)."""
    if dofs is None:
        od = set(prior.observed_dofs)
        dofs = [d for d in range(prior.n_dofs) if d not in od]
    dofs = tuple(dofs)
    j = (t_star - 1).long()
    d = torch.tensor(dofs, device=j.device)
    pos_rows = prior.position_factor[d][:, j].transpose(0, 1)  # (B, c, r)
    resp = prior.position_mean[d][:, j].T + prior.p1[j, None] * prior.start_vel_mean[d]
    const = resp + prior.p0[j, None] * y0[:, d]
    zeros = torch.zeros_like(pos_rows)
    step = t_star.long() - 1
    resp = torch.stack(_responses(prior, step), -1)
    return Present(step, dofs, robot_z - const, pos_rows, torch.zeros_like(robot_z), zeros, resp)


def merge(a: Present | None, b: Present | None) -> Present | None:
    """One `Present` of two over disjoint DoFs (either may be None)."""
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
        a.resp,
    )


def _resp(prior, present: Present) -> torch.Tensor:
    """(B, T, 2) the present's free responses (kept in it, or formed)."""
    if present.resp is not None:
        return present.resp
    return torch.stack(_responses(prior, present.step), -1)


def apply_mean(prior, present: Present | None, mean: torch.Tensor, z: torch.Tensor):
    """The continued mean (B, T, N) in original units: ``mean`` (the posterior rollout at
    latent z (B, r), a tensor of the caller's own making, which this adds into) plus the free
    response to the gap at the present."""
    if present is None:
        return mean
    pos, vel = present.gaps(z)  # (B, c)
    d = list(present.dofs)
    gaps = torch.stack([pos, vel], 1) * prior.scale[d]  # (B, 2, c), original units
    corr = torch.bmm(_resp(prior, present), gaps)  # (B, T, c)
    sl = _as_slice(d)
    # the DoFs are one run (the usual layout): added into a view, no gather; not into a leaf
    # that the gap's gradient would flow through (a robot state that requires grad)
    if sl is not None and not (mean.is_leaf and (mean.requires_grad or corr.requires_grad)):
        mean[..., sl] += corr
        return mean
    return mean.index_add(-1, torch.tensor(d, device=mean.device), corr)


def _as_slice(d: list[int]) -> slice | None:
    """``d`` as a slice where it is one increasing run of DoFs, else None."""
    if d and d == list(range(d[0], d[0] + len(d))):
        return slice(d[0], d[0] + len(d))
    return None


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


@functools.lru_cache(maxsize=256)
def _line_weights(k: int, w: int) -> torch.Tensor:
    """(2, K) weights of the value at the last of K frames and of the slope per frame of the
    least-squares line through the last w of them (the first K - w weigh 0)."""
    u = torch.arange(k, dtype=torch.float64) - (k - 1)
    use = (u > -w).to(torch.float64)
    mean_u = (use * u).sum() / w
    dev = use * (u - mean_u)
    slope = dev / dev.square().sum()
    return torch.stack([use / w - mean_u * slope, slope])


def _dof_rows(prior, dofs: tuple[int, ...]) -> torch.Tensor:
    """The rollout's latent rows of DoFs ``dofs`` at every step, original units, (c, T, r):
    a slice of the prior's mean map, kept per prior (which is immutable) and DoF set."""
    per = _ROWS.setdefault(prior, {})
    got = per.get(dofs)
    if got is None:
        r, t = prior.rank, prior.length
        g = prior.mean_map[:r].reshape(r, t, prior.n_dofs)[:, :, list(dofs)]
        got = per[dofs] = g.permute(2, 1, 0).contiguous()
    return got


_ROWS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def band_variance(prior, present: Present | None, var: torch.Tensor, chol: torch.Tensor, key=None):
    """The latent part of the band's variance (B, T, N) in original units, ``var`` that of
    the rollout from the start, with the continuation: for a continued DoF at a step from
    the present on, the row g of the rollout becomes g - s (P0 a + P1 b) (s the DoF's scale,
    a and b its position and velocity rows), whose variance under the posterior covariance
    P = C^-1 (C = chol chol^T) is expanded term by term: one solve per item and one batched
    product, no (B, r, T N) temporaries. ``key``: where the factor is the one the prior's
    strategy keeps for (T', t*, e* rows), that triple: the terms are then memoised with it."""
    if present is None:
        return var
    d = list(present.dofs)
    b = chol.shape[0]
    if key is None:
        extra = _band_terms(prior, present, chol)
    else:
        (extra,) = _memo(prior, ("band", *key), lambda: (_band_terms(prior, present, chol),))
    out = var.reshape(b, prior.length, -1).clone()
    # the expansion of a squared norm: rounding alone can take it below 0
    sl = _as_slice(d)
    if sl is not None:
        view = out[..., sl]
        view += extra
        view.clamp_(min=0)
    else:
        out[..., d] = (out[..., d] + extra).clamp_min(0)
    return out


def _band_terms(prior, present: Present, chol: torch.Tensor) -> torch.Tensor:
    """(B, T, c) what the continuation adds to the continued DoFs' latent variance (see
    `band_variance`)."""
    d = list(present.dofs)
    b = chol.shape[0]
    c = len(d)
    ab = torch.cat([present.pos_rows, present.vel_rows], 1)  # (B, 2c, r): [a | b]
    p_ab = torch.cholesky_solve(ab.transpose(-1, -2), chol)  # (B, r, 2c): P [a | b]
    quad = torch.bmm(ab, p_ab)  # (B, 2c, 2c): [a | b]^T P [a | b]
    i = torch.arange(c, device=chol.device)
    apa, apb, bpb = quad[:, i, i], quad[:, i, i + c], quad[:, i + c, i + c]  # (B, c)
    # g^T P a and g^T P b at every step: (c, T, r) @ (c, r, 2B)
    g = _dof_rows(prior, present.dofs)
    rhs = torch.cat([p_ab[..., :c], p_ab[..., c:]], 0).permute(2, 1, 0)  # (c, r, 2B)
    gp = torch.bmm(g, rhs).permute(2, 1, 0)  # (2B, T, c)
    gpa, gpb = gp[:b], gp[b:]
    rp = _resp(prior, present)
    p0, p1 = rp[..., :1], rp[..., 1:]  # (B, T, 1)
    s = prior.scale[d]
    # s^2 (p0^2 a'Pa + 2 p0 p1 a'Pb + p1^2 b'Pb) as one product: (B, T, 3) @ (B, 3, c)
    pp = torch.cat([p0 * p0, 2 * p0 * p1, p1 * p1], -1)
    quad = torch.bmm(pp, torch.stack([apa, apb, bpb], 1) * s**2)
    lin = torch.addcmul(p0 * gpa, p1, gpb)
    return quad.sub_(lin.mul_(2 * s))


def deviation(prior, present: Present | None, dev: torch.Tensor, z: torch.Tensor):
    """Deviations dev (k, B, T, N) of the rollout (standardised) for latent deviations z
    (k, B, r), made those of the continued rollout: the gap's latent part is subtracted
    through the free response."""
    if present is None:
        return dev
    d = list(present.dofs)
    pos = torch.einsum("bcr,kbr->kbc", present.pos_rows, z)
    vel = torch.einsum("bcr,kbr->kbc", present.vel_rows, z)
    rp = _resp(prior, present)
    p0, p1 = rp[..., 0], rp[..., 1]  # (B, T)
    out = dev.clone()
    out[..., d] -= p0[None, ..., None] * pos[:, :, None] + p1[None, ..., None] * vel[:, :, None]
    return out
