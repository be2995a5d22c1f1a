"""Evenly spaced grids that are the same numbers on every CPU.

``torch.linspace`` takes another kernel on another CPU (ATen's vectorised AVX2 and AVX-512
kernels differ from its scalar one by an ulp at some points), so a grid that is rounded to
whole frames could round a tie one way here and the other way elsewhere, and a phase search
or a noise search choose another value. Here each point is ``lo + i * step`` with
``step = (hi - lo) / (k - 1)``, one correctly rounded multiply and one add per point (as
``numpy.linspace`` forms it) and the last point ``hi`` itself.
"""

from __future__ import annotations

import torch


def even_grid(lo: float, hi: float, k: int, dtype=torch.float64, device=None) -> torch.Tensor:
    """k points from lo to hi (both included; k = 1: lo), (k,) of ``dtype``."""
    idx = torch.arange(k, dtype=dtype, device=device)
    if k == 1:
        return idx + lo
    step = (float(hi) - float(lo)) / (k - 1)
    grid = (idx * step) + float(lo)  # two ops, each rounded once: never fused
    grid[-1] = hi
    return grid
