"""Phase estimation by open-end DTW (paper eq 5) and the DTW distance metric.

Both rest on one dynamic programme over a pairwise cost matrix c (…, Ta, Tb):

    D[i, j] = c[i, j] + min(D[i-1, j], D[i-1, j-1], D[i, j-1]).

A row of D depends on the row above and, through D[i, j-1], on itself. Writing
P_j = min(D[i-1, j], D[i-1, j-1]) and C_j = sum_{l<=j} c[i, l], the recursion unrolls to
D[i, j] = C_j + min_{k<=j} (P_k - C_{k-1}), a cumulative sum and a cumulative minimum. Each row
is therefore a handful of vectorised tensor operations over the reference and the batch, with a
Python loop only over the rows of the (short) query.

Where the package's C extension ``eaip_torch._dtw`` was built (``pip install`` compiles it
when a C compiler is present), whole sequences are aligned by the same programme written as a
plain double loop, with the point costs computed on the fly: the same numbers up to rounding,
without the per-row interpreter overhead. `COMPILED` says whether it is in use (setting it to
False runs the vectorised scans instead, as a build without a C compiler does); tensors that
need gradients, or live off the CPU, or are not float64, always take the vectorised path.

[`dtw_last_row`][eaip_torch.phase.dtw_last_row] gives a query's whole last row, the open-end
costs eq 5 chooses from; [`dtw_extend`][eaip_torch.phase.dtw_extend] extends rows by more query
frames, as a stream does when a frame arrives.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ._checks import (
    as_tensor,
    check_batch_broadcast,
    check_dtw_inputs,
    check_dtw_result,
    check_finite,
    check_rank,
)
from ._threads import run_split

try:
    from . import _dtw as _cdtw
except ImportError:  # built without a C compiler: the vectorised scans below do the same work
    _cdtw = None

#: whether whole-sequence DTW runs in the compiled loop of ``eaip_torch._dtw`` (False where it
#: was not built); set it to False to run the vectorised torch/numpy scans instead
COMPILED = _cdtw is not None

PHASE_FEATURES = ("position", "displacement", "velocity", "displacement+velocity")


def _sq_dist(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pairwise squared Euclidean distances (..., Ta, Tb) of (..., Ta, D) and (..., Tb, D).

    Each entry is summed from exact coordinate differences (never |a|^2 + |b|^2 - 2 a.b, which
    cancels badly when a ~ b, i.e. on the warping path). Without autograd, torch.cdist's direct
    kernel does that in one fused pass; its square root squared back is within a few ulp."""
    if a.requires_grad or b.requires_grad or a.shape[-1] == 0:
        # the square root of cdist has no finite derivative at distance 0
        return ((a.unsqueeze(-2) - b.unsqueeze(-3)) ** 2).sum(-1)
    if b.dim() == 2:  # one reference for a batch of queries (torch.broadcast_shapes is slow)
        b = b.expand(*a.shape[:-2], *b.shape)
    elif a.shape[:-2] != b.shape[:-2]:
        batch = torch.broadcast_shapes(a.shape[:-2], b.shape[:-2])
        a = a.expand(*batch, *a.shape[-2:])
        b = b.expand(*batch, *b.shape[-2:])
    return torch.cdist(a, b, compute_mode="donot_use_mm_for_euclid_dist").square_()


# Rows with at most this many elements run their element-wise steps through numpy views of
# the same memory: at a few hundred elements a numpy call costs a fifth of a torch call.
_NUMPY_ROW_MAX = 4096


def _dtw_step(row: torch.Tensor, cost: torch.Tensor) -> torch.Tensor:
    """`_dtw_extend` of one row D[i-1, :] (Tb,) by one cost row (Tb,) (a stream's new frame),
    CPU, no autograd: the same operations in the same order, on numpy views."""
    c = torch.cumsum(cost, dim=-1).numpy()
    d = row.numpy()
    p = np.empty_like(d)
    p[0] = d[0]  # D[i-1, -1] = inf: P_0 = D[i-1, 0], and C_{-1} = 0
    np.minimum(d[1:], d[:-1], out=p[1:])
    np.subtract(p[1:], c[:-1], out=p[1:])
    np.minimum.accumulate(p, out=p)
    np.add(c, p, out=p)
    return torch.from_numpy(p)


def _dtw_extend(row: torch.Tensor, cost: torch.Tensor) -> torch.Tensor:
    """Extend the accumulated-cost row D[i-1, :] (..., Tb) by the k cost rows (..., k, Tb).

    Returns D[i-1+k, :] as a new tensor; ``row`` is not modified. One step is

        P_j = min(D[i-1, j], D[i-1, j-1]),  D[i, j] = C_j + cummin_j(P_j - C_{j-1})

    with C the running sum of cost row i (C_{-1} = 0 and D[i-1, -1] = inf), so a query of T'
    frames costs T' - 1 steps of a few vectorised operations each, and a stream that gains
    one frame extends its row with one step (O(Tb))."""
    k = cost.shape[-2]
    if k == 0:
        return row.clone()
    if row.requires_grad or cost.requires_grad or row.device.type != "cpu":
        csum = torch.cumsum(cost, dim=-1)
        for i in range(k):
            c = csum[..., i, :]
            p = torch.cat([row[..., :1], torch.minimum(row[..., 1:], row[..., :-1])], dim=-1)
            shifted = torch.cat([torch.zeros_like(c[..., :1]), c[..., :-1]], dim=-1)
            row = c + torch.cummin(p - shifted, dim=-1).values
        return row
    # CPU without autograd: the same arithmetic, in place on preallocated buffers
    if k == 1 and row.dim() == 1 and cost.dim() == 2 and row.numel() <= _NUMPY_ROW_MAX:
        return _dtw_step(row, cost[0])
    shape = row.shape
    if cost.shape[:-2] != shape[:-1]:
        shape = torch.broadcast_shapes(shape, cost.shape[:-2] + cost.shape[-1:])
    idx = torch.empty(shape, dtype=torch.long)
    if row.numel() <= _NUMPY_ROW_MAX and cost[..., 0, :].numel() <= _NUMPY_ROW_MAX:
        # column 0 of ``ext`` is a sentinel: D[i-1, -1] = inf on the left, C_{-1} = 0 in csum
        tb = shape[-1]
        ext = torch.full((*shape[:-1], tb + 1), torch.inf, dtype=row.dtype)
        ext[..., 1:] = row
        csum = torch.zeros((k, *shape[:-1], tb + 1), dtype=row.dtype)
        csum[..., 1:] = torch.cumsum(cost, dim=-1).expand(*shape[:-1], k, tb).movedim(-2, 0)
        p = torch.empty(shape, dtype=row.dtype)
        ext_n, p_n = ext.numpy(), p.numpy()
        ext_hi, ext_lo = ext_n[..., 1:], ext_n[..., :-1]
        for c in csum.numpy():
            np.minimum(ext_hi, ext_lo, out=p_n)
            np.subtract(p_n, c[..., :-1], out=p_n)
            torch.cummin(p, dim=-1, out=(p, idx))
            np.add(c[..., 1:], p_n, out=ext_hi)
        return ext[..., 1:]
    prev = row.expand(shape).clone(memory_format=torch.contiguous_format)
    p = torch.empty_like(prev)
    # large batches: a cost row's running sum is taken when it is needed, so the cost matrix
    # is read once, in order
    c = torch.empty_like(prev)
    prev_hi, prev_lo, p_hi, c_lo = prev[..., 1:], prev[..., :-1], p[..., 1:], c[..., :-1]
    for i in range(k):
        torch.cumsum(cost[..., i, :].expand(shape), dim=-1, out=c)
        torch.minimum(prev_hi, prev_lo, out=p_hi)
        p[..., 0] = prev[..., 0]
        torch.sub(p_hi, c_lo, out=p_hi)
        torch.cummin(p, dim=-1, out=(p, idx))
        torch.add(c, p, out=prev)
    return prev


def _dtw_last_row(cost: torch.Tensor) -> torch.Tensor:
    """Accumulated cost D[Ta-1, :] with the start tied to (0, 0). cost: (..., Ta, Tb)."""
    return _dtw_extend(torch.cumsum(cost[..., 0, :], dim=-1), cost[..., 1:, :])


def _compiled_ok(*xs: torch.Tensor) -> bool:
    return (
        COMPILED
        and _cdtw is not None
        and all(
            x.dtype == torch.float64 and x.device.type == "cpu" and not x.requires_grad for x in xs
        )
    )


def _dtw_last_row_of(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """D[Ta-1, :] (..., Tb) of sequences a (..., Ta, D) against b (Tb, D) or (..., Tb, D)
    (leading dimensions broadcast), squared Euclidean point costs, start tied to (0, 0):
    ``_dtw_last_row(_sq_dist(a, b))``, in the compiled loop where it applies."""
    if not _compiled_ok(a, b) or a.shape[-2] == 0 or b.shape[-2] == 0:
        return _dtw_last_row(_sq_dist(a, b))
    shared = b.dim() == 2
    if shared:
        batch = a.shape[:-2]
    else:
        batch = torch.broadcast_shapes(a.shape[:-2], b.shape[:-2])
        b = b.expand(*batch, *b.shape[-2:])
    a = a.expand(*batch, *a.shape[-2:]).contiguous()
    b = b.contiguous()
    n_a, n_b, d = a.shape[-2], b.shape[-2], a.shape[-1]
    n = math.prod(batch)
    out = torch.empty((*batch, n_b), dtype=torch.float64)
    an, bn, on = a.numpy().reshape(n, n_a, d), b.numpy(), out.numpy().reshape(n, n_b)
    bn = bn if shared else bn.reshape(n, n_b, d)
    workers = min(torch.get_num_threads(), n // _DTW_PAIRS_PER_THREAD)
    if workers <= 1:  # a single prediction, or a small batch: the loop in this thread
        _cdtw.last_row(an, bn, on, n, n_a, n_b, d, shared)
        return out

    # the loop releases the GIL: torch's intra-op thread count of slices run side by side
    def run(lo: int, hi: int) -> None:
        b_part = bn if shared else bn[lo:hi]
        _cdtw.last_row(an[lo:hi], b_part, on[lo:hi], hi - lo, n_a, n_b, d, shared)

    run_split(run, n, workers)
    return out


# a batch is split across threads only where each gets at least this many pairs
_DTW_PAIRS_PER_THREAD = 32


def dtw_distance(a, b) -> torch.Tensor:
    """Full DTW distance between (..., Ta, D) and (..., Tb, D) sequences: the square root of the
    sum of squared Euclidean point costs along the optimal warping path, both ends tied. This
    is the convention of tslearn and dtaidistance, so numbers compare directly; it is the
    accuracy metric of the paper (Section IV). Returns (...,)."""
    a, b = _dtw_inputs(a, b)
    return check_dtw_result(_dtw_last_row_of(a, b)[..., -1].sqrt(), a, b)


def dtw_last_row(a, b) -> torch.Tensor:
    """The open-end DTW costs (..., Tb) of sequence a (..., Ta, D) against every prefix of b
    (..., Tb, D) (batch dimensions broadcast): entry j - 1 is the least sum of squared
    Euclidean point costs along a warping path from the first frames of both to the last
    frame of a and frame j of b, the row D[Ta-1, :] of the module's recursion. Its last entry
    is ``dtw_distance(a, b) ** 2``; [`estimate_phase`][eaip_torch.phase.estimate_phase] chooses
    its t* from this row of the features (normalised by Ta + j with ``normalize``)."""
    a, b = _dtw_inputs(a, b)
    return check_dtw_result(_dtw_last_row_of(a, b), a, b, "dtw_last_row")


def dtw_extend(row, cost) -> torch.Tensor:
    """Extend open-end DTW rows by k more query frames: from the row D[i-1, :] (..., Tb) of a
    query and the point costs (..., k, Tb) of its next k frames against the reference (squared
    Euclidean distances, for [`dtw_last_row`][eaip_torch.phase.dtw_last_row]'s costs), the row
    D[i-1+k, :] of the longer query, as a new tensor (``row`` is not modified). Leading
    dimensions broadcast: one row extended by a batch of different continuations, or a batch
    of rows by one. Each frame costs O(Tb): what a stream does when a frame arrives, instead
    of aligning the whole query again."""
    row = check_finite(as_tensor(row, "row"), "row")
    cost = check_finite(as_tensor(cost, "cost", dtype=row.dtype), "cost")
    check_rank(row, "row", range(1, 8), "(..., Tb)")
    check_rank(cost, "cost", range(2, 9), "(..., k, Tb)")
    if row.shape[-1] != cost.shape[-1]:
        raise ValueError(
            f"row and cost must cover the same Tb reference frames, got row "
            f"{tuple(row.shape)} and cost {tuple(cost.shape)}"
        )
    check_batch_broadcast(("row", "cost"), row, cost, (1, 2))
    return _dtw_extend(row, cost)


def _dtw_inputs(a, b) -> tuple[torch.Tensor, torch.Tensor]:
    """The two sequences of `dtw_distance` and `dtw_last_row` as tensors, refused by name."""
    a = check_finite(as_tensor(a, "a"), "a")
    b = check_finite(as_tensor(b, "b", dtype=a.dtype), "b")
    check_rank(a, "a", range(2, 8), "(..., Ta, D)")
    check_rank(b, "b", range(2, 8), "(..., Tb, D)")
    if a.shape[-1] != b.shape[-1]:
        raise ValueError(
            f"a and b must have the same number of DoFs D, got a {tuple(a.shape)} and "
            f"b {tuple(b.shape)}"
        )
    check_dtw_inputs(a, b)
    return a, b


@dataclass
class PhaseEstimate:
    """t_star (...,): reference frames matched (1 ... T); phase (...,): x* of eq 5;
    cost (..., T): the (normalised) open-end cost of ending at each reference frame."""

    t_star: torch.Tensor
    phase: torch.Tensor
    cost: torch.Tensor


def _features(y: torch.Tensor, kind: str, per_frame: float) -> torch.Tensor:
    """Alignment features of (..., T, n) frames; ``per_frame`` converts a frame difference to
    a derivative along the reference's normalised time."""
    if kind == "position":
        return y
    disp = y - y[..., :1, :]
    if kind == "displacement":
        return disp
    vel = torch.diff(y, dim=-2, prepend=y[..., :1, :]) * per_frame
    if kind == "velocity":
        return vel
    return torch.cat([disp, vel], dim=-1)


def _frame_features(
    frame: torch.Tensor, first: torch.Tensor, prev: torch.Tensor, kind: str, per_frame: float
) -> torch.Tensor:
    """What `_features` gives the newest frame (..., n) of a sequence, from that frame,
    the sequence's first frame and the frame before it: the features of a stream, one frame
    at a time."""
    if kind == "position":
        return frame
    disp = frame - first
    if kind == "displacement":
        return disp
    vel = (frame - prev) * per_frame
    if kind == "velocity":
        return vel
    return torch.cat([disp, vel], dim=-1)


def _phase_from_row(
    row: torch.Tensor,
    n_obs: int,
    *,
    alpha_x: float,
    tau: float,
    normalize: bool,
    rate: float | None,
    rate_weight: float,
) -> PhaseEstimate:
    """The open-end choice of eq 5 from the last DTW row D[T'-1, :] (..., T) of T' frames."""
    n_ref = row.shape[-1]
    j = _frames(n_ref, row.dtype, row.device)  # 1 ... T
    cost = row / (j + n_obs) if normalize else row
    if rate is not None and rate_weight > 0:
        expected = float(rate) * n_obs
        cost = cost + rate_weight * torch.log(j / expected) ** 2
    t_star = cost.argmin(dim=-1) + 1
    phase = torch.exp(t_star.to(row.dtype) * (-alpha_x * tau / n_ref))
    return PhaseEstimate(t_star=t_star, phase=phase, cost=cost)


_FRAMES: dict = {}


def _frames(n: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """The reference frame numbers 1 ... n, kept per (n, dtype, device); never written to."""
    key = (n, dtype, device)
    j = _FRAMES.get(key)
    if j is None:
        if len(_FRAMES) > 64:
            _FRAMES.clear()
        j = _FRAMES[key] = torch.arange(1, n + 1, dtype=dtype, device=device)
    return j


def estimate_phase(
    observed,
    reference,
    *,
    alpha_x: float = math.log(100.0),
    tau: float = 1.0,
    features: str = "displacement",
    normalize: bool = True,
    rate: float | None = None,
    rate_weight: float = 0.0,
    scale=None,
) -> PhaseEstimate:
    """Estimate the phase of a partial observation by open-end DTW (eq 5).

    Args:
        observed: (T', n) or (B, T', n) frames of the observed DoFs (T' >= 3).
        reference: (T, n) reference movement (e.g. the mean of the time-aligned demonstrations).
        alpha_x, tau: canonical system, x* = exp(-alpha_x tau t*/T).
        features: what is aligned. ``"position"`` is plain DTW on positions. It collapses to
            t* ~ 1 when the partner is offset from the reference, since holding the
            reference's first frame is then the cheapest match. ``"displacement"`` (default)
            aligns displacements from each sequence's own first frame, which removes a start
            offset. ``"velocity"`` and ``"displacement+velocity"`` add frame differences.
        normalize: divide the open-end cost of ending at reference frame j by the path length
            bound (T' + j), so longer matches are not penalised just for being longer.
        rate: expected reference frames per observed frame (the training demonstrations'
            T / raw length). With ``rate_weight > 0`` it adds the prior
            rate_weight * log(t* / (rate T'))^2, the observation's own duration as evidence.
        scale: optional (n,) per-DoF scale to divide by before aligning (units-free costs).

    Returns a [`PhaseEstimate`][eaip_torch.phase.PhaseEstimate]; t* starts the start tied to the
    reference's first frame and leaves the end free.
    """
    obs = check_finite(as_tensor(observed, "observed"), "observed")
    ref = check_finite(as_tensor(reference, "reference", dtype=obs.dtype), "reference")
    check_rank(obs, "observed", (2, 3), "(T', n) or (B, T', n)")
    check_rank(ref, "reference", (2,), "(T, n)")
    if obs.shape[-1] != ref.shape[-1]:
        raise ValueError(
            f"observed has {obs.shape[-1]} DoFs but reference has {ref.shape[-1]}: shapes "
            f"{tuple(obs.shape)} and {tuple(ref.shape)}"
        )
    if obs.shape[-2] < 3:
        raise ValueError(f"observed must have at least 3 frames, got shape {tuple(obs.shape)}")
    if ref.shape[0] < 2:  # the phase of eq 5 runs over (t* - 1) / (T - 1)
        raise ValueError(
            f"reference must have at least 2 frames (T, n), got shape {tuple(ref.shape)}"
        )
    if features not in PHASE_FEATURES:
        raise ValueError(f"features must be one of {PHASE_FEATURES}, got {features!r}")
    if scale is not None:
        s = as_tensor(scale, "scale", dtype=obs.dtype)
        if s.shape != (obs.shape[-1],) or bool((s <= 0).any()):
            raise ValueError(f"scale must be positive of shape ({obs.shape[-1]},), got {s}")
        obs, ref = obs / s, ref / s
    return _open_end_phase(obs, ref, alpha_x, tau, features, normalize, rate, rate_weight)


def _open_end_phase(
    obs: torch.Tensor,
    ref: torch.Tensor,
    alpha_x: float,
    tau: float,
    features: str,
    normalize: bool,
    rate: float | None,
    rate_weight: float,
    ref_features: torch.Tensor | None = None,
) -> PhaseEstimate:
    """[`estimate_phase`][eaip_torch.phase.estimate_phase] on inputs already checked: obs (..., T',
    n), ref (T, n);
    ``ref_features``: the reference's features, if the caller keeps them."""
    n_obs, n_ref = obs.shape[-2], ref.shape[-2]
    # a reference frame is 1/(T-1) of the movement and an observed frame, at the nominal
    # rate, rate/(T-1) of it: so equal speeds give equal velocity features
    fr = _features(ref, features, float(n_ref - 1)) if ref_features is None else ref_features
    fo = _features(obs, features, (n_ref - 1) / (1.0 if rate is None else float(rate)))
    row = _dtw_last_row_of(fo, fr)  # (..., T)
    return _phase_from_row(
        row,
        n_obs,
        alpha_x=alpha_x,
        tau=tau,
        normalize=normalize,
        rate=rate,
        rate_weight=rate_weight,
    )
