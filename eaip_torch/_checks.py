"""Input validation shared by every public entry point.

Each helper raises a ValueError or TypeError that names the argument, what it got and what
was expected, so a bad call fails at the boundary instead of as a NaN three calls later.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

DEFAULT_DTYPE = torch.float64


def as_tensor(
    value,
    name: str,
    *,
    dtype: torch.dtype | None = DEFAULT_DTYPE,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Convert ``value`` to a floating tensor, refusing non-numeric input by name."""
    if isinstance(value, torch.Tensor):
        t = value
    elif isinstance(value, np.ndarray | list | tuple | float | int):
        arr = np.asarray(value)
        if arr.dtype == object or not np.issubdtype(arr.dtype, np.number):
            raise TypeError(f"{name} must be numeric, got an array of dtype {arr.dtype}")
        t = torch.as_tensor(arr)
    else:
        raise TypeError(f"{name} must be a torch.Tensor or numpy array, got {type(value).__name__}")
    if not (t.is_floating_point() or t.dtype in (torch.int32, torch.int64, torch.int16)):
        raise TypeError(f"{name} must be a real numeric tensor, got dtype {t.dtype}")
    if dtype is not None or not t.is_floating_point():
        t = t.to(dtype=dtype or DEFAULT_DTYPE)
    if device is not None:
        t = t.to(device)
    return t


def check_finite(t: torch.Tensor, name: str) -> torch.Tensor:
    finite = None
    if t.device.type == "cpu" and t.dtype in (torch.float64, torch.float32):
        # the same test through a numpy view of the memory: a fifth of the cost of two
        # torch calls on the small arrays of a real-time loop (not for tensors numpy cannot
        # view: sparse ones, or those wrapped by torch.func transforms)
        try:
            finite = bool(np.isfinite(t.detach().numpy()).all())
        except (RuntimeError, TypeError):
            finite = None
    if finite is None:
        finite = bool(torch.isfinite(t).all())
    if not finite:
        n_bad = int((~torch.isfinite(t)).sum())
        raise ValueError(f"{name} contains {n_bad} NaN or inf value(s); shape {tuple(t.shape)}")
    return t


def check_rank(t: torch.Tensor, name: str, ranks: Sequence[int], layout: str) -> torch.Tensor:
    if t.dim() not in ranks:
        raise ValueError(
            f"{name} must have shape {layout} ({' or '.join(map(str, ranks))} dims), "
            f"got shape {tuple(t.shape)}"
        )
    return t


def check_positive(value: float, name: str, *, allow_zero: bool = False) -> float:
    v = float(value)
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be a finite number {bound}, got {value!r}")
    return v


def check_int(value, name: str, *, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise TypeError(f"{name} must be an int, got {type(value).__name__} {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)
