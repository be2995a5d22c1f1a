"""Dynamic Movement Primitives (paper eqs 1-4)."""

from __future__ import annotations

import torch

from ._checks import as_tensor, check_finite, check_int


def resample(y, length: int) -> torch.Tensor:
    """Linearly time-scale trajectories ``y`` of shape (..., T_in, D) to (..., length, D).

    The first and last frames are kept; the paper time-scales every demonstration to a common
    length T this way before fitting (Section III-B).
    """
    y = check_finite(as_tensor(y, "y", dtype=None), "y")
    if not y.is_floating_point():
        y = y.to(torch.float64)
    if y.dim() < 2:
        raise ValueError(f"y must have shape (..., T_in, D), got shape {tuple(y.shape)}")
    length = check_int(length, "length", minimum=2)
    t_in = y.shape[-2]
    if t_in < 2:
        raise ValueError(f"y must have at least 2 frames along dim -2, got shape {tuple(y.shape)}")
    pos = torch.linspace(0, t_in - 1, length, dtype=torch.float64, device=y.device)
    lo = pos.floor().long().clamp(max=t_in - 2)
    frac = (pos - lo.to(pos.dtype)).to(y.dtype).unsqueeze(-1)
    return y[..., lo, :] * (1 - frac) + y[..., lo + 1, :] * frac
