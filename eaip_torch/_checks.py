"""Input validation shared by every public entry point.

Each helper raises a ValueError or TypeError that names the argument, what it got and what
was expected, so a bad call fails at the boundary instead of as a NaN three calls later.
"""

from __future__ import annotations

import math
import os
import warnings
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
        if t.device.type == "meta":
            raise ValueError(f"{name} is a tensor on the meta device, which holds no values")
        if t.layout != torch.strided:
            raise TypeError(
                f"{name} must be a dense tensor, got layout {t.layout} (call .to_dense())"
            )
    elif isinstance(value, np.ndarray | np.generic | list | tuple | float | int):
        if isinstance(value, np.ma.MaskedArray) and np.ma.getmaskarray(value).any():
            raise ValueError(
                f"{name} is a numpy masked array with {int(np.ma.getmaskarray(value).sum())} "
                "masked value(s), which would be used as they are: fill them or drop those "
                f"entries; shape {value.shape}"
            )
        try:
            arr = np.asarray(value)
        except ValueError:
            raise ValueError(
                f"{name} must be a rectangular array (every row the same length), got a ragged "
                f"{type(value).__name__}"
            ) from None
        if arr.dtype == object or not np.issubdtype(arr.dtype, np.number):
            raise TypeError(f"{name} must be numeric, got an array of dtype {arr.dtype}")
        if arr.dtype.kind == "f" and arr.dtype.itemsize > 8:  # long double: torch has none
            arr = arr.astype(np.float64)
        if any(st < 0 for st in arr.strides):  # a reversed view: torch takes none
            arr = np.ascontiguousarray(arr)
        t = torch.as_tensor(arr)
    else:
        raise TypeError(f"{name} must be a torch.Tensor or numpy array, got {type(value).__name__}")
    if t.is_complex() or t.dtype == torch.bool:
        raise TypeError(f"{name} must hold real numbers, got dtype {t.dtype}")
    if dtype is not None and t.is_floating_point() and t.dtype != dtype:
        _check_fits(t, name, dtype)
    if dtype is not None or not t.is_floating_point():
        t = t.to(dtype=dtype or DEFAULT_DTYPE)
    if device is not None:
        t = t.to(device)
    return t


def _check_fits(t: torch.Tensor, name: str, dtype: torch.dtype) -> None:
    """Finite values of ``t`` beyond the range of the narrower float ``dtype`` it is cast to
    (a float32 model's) are refused by name: cast, they would be inf, and then read as if the
    caller had given inf."""
    if not dtype.is_floating_point or torch.finfo(t.dtype).max <= torch.finfo(dtype).max:
        return
    top = torch.finfo(dtype).max
    big = t.detach().abs()
    over = (big > top) & torch.isfinite(big)
    if bool(over.any()):
        raise ValueError(
            f"{name} holds values up to {float(big[over].max()):.4g}, beyond the range of "
            f"{dtype} ({top:.4g}) that the model computes in; shape {tuple(t.shape)}"
        )


def standardisation(x: torch.Tensor, dim, name: str, what: str) -> tuple[torch.Tensor, ...]:
    """(loc, scale) that standardise ``x`` along ``dim``: the mean and the spread (population
    std) of each of its ``what`` (a DoF, a parameter), a unit scale for one constant over
    every value (instead of dividing by 0). The model's variances in original units are the
    standardised ones times scale^2, so values whose mean, spread or squared spread float64
    cannot hold are refused by name: kept, they would give a band of inf or NaN and no
    error. (The spread overflows first: its sum of squares, S T values of size about the
    spread, passes float64's 1.8e308 at a spread near 1.3e154 / sqrt(S T).)"""
    loc = x.mean(dim)
    scale = x.std(dim=dim, unbiased=False)
    big = x.abs().amax(dim).reshape(-1)
    for bad, says in (
        (~torch.isfinite(loc), "mean overflows float64"),
        (~torch.isfinite(scale.square()), "spread overflows float64 (its variance or its square)"),
    ):
        if bool(bad.any()):
            which = torch.nonzero(bad.reshape(-1)).reshape(-1).tolist()
            sizes = ", ".join(f"{float(big[i]):.3g}" for i in which)
            raise ValueError(
                f"{name} has {what}(s) {which} whose {says}: values up to {sizes}; give them in "
                f"smaller units; shape {tuple(x.shape)}"
            )
    scale = torch.where(constant_spread(scale, loc), torch.ones_like(scale), scale)
    return loc, scale


def constant_spread(spread: torch.Tensor, loc: torch.Tensor) -> torch.Tensor:
    """Where a spread is none but rounding's: at most 1e-12 (1 + |mean|), the rule by which
    `standardisation` gives such a DoF a unit scale (it then stands for its one value)."""
    return spread <= 1e-12 * (1 + loc.abs())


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


def finite_tensor(value, name: str, *, dtype: torch.dtype | None = DEFAULT_DTYPE) -> torch.Tensor:
    """`as_tensor` then `check_finite`, in one call (the inputs of a real-time loop)."""
    return check_finite(as_tensor(value, name, dtype=dtype), name)


def check_rank(t: torch.Tensor, name: str, ranks: Sequence[int], layout: str) -> torch.Tensor:
    if t.dim() not in ranks:
        raise ValueError(
            f"{name} must have shape {layout} ({' or '.join(map(str, ranks))} dims), "
            f"got shape {tuple(t.shape)}"
        )
    return t


def check_positive(value: float, name: str, *, allow_zero: bool = False) -> float:
    if isinstance(value, str | bool):
        raise TypeError(f"{name} must be a number, got {type(value).__name__} {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a number, got {type(value).__name__} {value!r}") from None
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


def _memory_bytes(device: torch.device) -> int | None:
    """The memory of ``device``: a GPU's own, else the machine's physical memory; None where
    it cannot be read."""
    if device.type == "cuda":
        return int(torch.cuda.get_device_properties(device).total_memory)
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):
        return None


def check_draws(k, like: torch.Tensor, copies: int = 1) -> int:
    """``k`` (an int >= 1) draws of ``like``'s shape, ``copies`` times over: refused naming
    ``k`` where they alone would take more than the memory of ``like``'s device, rather than
    failing in the allocator."""
    k = check_int(k, "k", minimum=1)
    need = k * like.numel() * like.element_size() * copies
    have = _memory_bytes(like.device)
    if have is not None and need > have:
        raise ValueError(
            f"k = {k} draws of shape {tuple(like.shape)} need about {need / 2**30:.1f} GiB "
            f"at once, more than the {have / 2**30:.1f} GiB of memory of {like.device}; "
            "draw them in smaller batches"
        )
    return k


# --- files from outside: checkpoints ---------------------------------------------------------


def read_model_file(path, fmt: str) -> dict:
    """The payload of a model file written by ``InteractionPrimitive.save``: read with
    ``torch.load(weights_only=True)`` (a pickled object is refused, never run), its layout
    checked. Whatever is wrong with the file is a ValueError that names it."""
    from pathlib import Path

    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"model file {path} is a folder; give the model file in it")
    if not path.is_file():
        raise FileNotFoundError(f"model file {path} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        first = (str(err).splitlines() or [""])[0][:200]
        raise ValueError(
            f"refusing to load {path}: it is not a plain-tensor eaip_torch model file "
            f"({type(err).__name__}: {first})"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != fmt:
        raise ValueError(f"{path} is not an eaip_torch model file (format {fmt})")
    for key, kind in (("class", str), ("config", dict), ("state_dict", dict)):
        if not isinstance(payload.get(key), kind):
            raise ValueError(
                f"{path}: {key!r} must be a {kind.__name__}, got {type(payload.get(key)).__name__}"
            )
    state = {}
    for k, v in payload["state_dict"].items():
        if not isinstance(k, str) or not isinstance(v, torch.Tensor):
            raise ValueError(f"{path}: state_dict entry {k!r} is not a named tensor")
        # a tensor is at most as large as the data the file stores for it: a view that
        # repeats a small storage (stride 0) would make any copy of it allocate its full size
        stored = v.untyped_storage().nbytes()
        if v.numel() * v.element_size() > stored:
            raise ValueError(
                f"{path}: state_dict entry {k!r} of shape {tuple(v.shape)} is a view over "
                f"{stored} stored bytes, not the {v.numel() * v.element_size()} its values need"
            )
        if v.is_floating_point():
            v = v.to(DEFAULT_DTYPE)  # a float32 model's state: inference runs in float64
        state[k] = v
    payload["state_dict"] = state
    return payload


# The fitted state of an InteractionPrimitive, declared once: buffer -> (its shape in terms of
# N DoFs, d = N p parameters, r factor columns, S demonstrations and T frames, which a load
# checks, or None where it is not checked (empty in files of earlier versions, or sized by
# the fit alone); what it holds). The model registers these (empty until fit), fit and load
# write them, its fitted prior is built from them, and an in-place edit of any is taken up
# as a load takes it (see InteractionPrimitive._take_up_edits).
FITTED_STATE = {
    "loc": (("N",), "per-DoF mean over the demonstrations"),
    "scale": (("N",), "per-DoF standard deviation"),
    "theta_mean": (("d",), "mu of eq 8, standardised"),
    "theta_factor": (("d", "r"), "Sigma = F F^T (eq 8) [+ diagonal shrinkage]"),
    "demo_theta": (("S", "d"), "the demonstrations' parameters, standardised"),
    "reference": (("T", "N"), "mean time-aligned demonstration, standardised"),
    "start_mean": (("N",), "mean start position, standardised"),
    "start_vel_mean": (("N",), "mean start velocity, standardised, per unit time"),
    "forcing_scale": (("N",), "spread of the forcing-space observation per DoF"),
    "rate": ((), "reference frames per observed frame"),
    "rate_prior": (None, "(2,) mean, spread of log (T-1)/(L-1) over raw lengths L; or empty"),
    "n_sample": (None, "() the factor's sample columns (the others are regularised)"),
    "dropped_variance": (None, "() fraction of Sigma's trace that max_rank dropped"),
    "demo_range": (None, "(2, N) each DoF's lowest and highest demonstrated value"),
    "dmp_gains": (None, "(3,) the DMP's alpha_y, beta_y, tau the fit used"),
    "demo_still_reach": (
        None,
        "(T,) the least any demonstration has moved from its start by each reference frame "
        "(squared distance over the observed DoFs, standardised, running maximum); or empty",
    ),
}
# the EnvironmentAdaptiveIP's part, likewise (k environment parameters)
ENV_STATE = {
    "env_loc": (("k",), "per-parameter mean of the training environments"),
    "env_scale": (("k",), "per-parameter standard deviation of the training environments"),
    "demo_env": (("S", "k"), "the demonstrations' environment parameters"),
}
_STATE_LAYOUT = {k: v[0] for k, v in FITTED_STATE.items() if v[0] is not None}
_ENV_LAYOUT = {k: v[0] for k, v in ENV_STATE.items() if v[0] is not None}


# the config's sizes that the constructor and the first fitted state allocate from: checked
# against what the file holds before anything is built (see check_config_sizes)
_CONFIG_SIZES = ("n_basis", "savgol_window", "phase_candidates", "max_rank")
# a size below this is never refused by the cap (a small model's 26 candidates of t*)
_MIN_SIZE_CAP = 4096


def check_config_sizes(config: dict, state: dict, where: str) -> None:
    """Refuse a config whose sizes would allocate more than the file holds, before the
    model is built from it: ``n_basis`` sizes the DMP's basis, ``savgol_window`` and
    ``phase_candidates`` arrays at prediction (whether the sizes fit the state exactly is
    checked once the model is built, by `check_model_state`). A size is capped by
    the number of values the state stores (at least 4096): a genuine file stores at least
    one value per basis function and DoF, so the cap bounds what a load allocates by the
    file's own size."""
    held = sum(v.numel() for v in state.values() if isinstance(v, torch.Tensor))
    cap = max(held, _MIN_SIZE_CAP)
    for key in _CONFIG_SIZES:
        v = config.get(key)
        if isinstance(v, int | np.integer) and not isinstance(v, bool) and v > cap:
            raise ValueError(
                f"{where}: its config's {key}={v} exceeds the {cap} values the file stores; "
                "a genuine model's sizes are bounded by its state (refused before anything "
                "is allocated)"
            )


# the fit's floor of a spread: a DoF (or e* dimension) whose spread is below this fraction of
# 1 + |mean| keeps a unit scale (see InteractionPrimitive.fit)
_SCALE_FLOOR = 1e-12
# relative difference a value of the config and the same value recorded by the fit may have:
# a float32 file rounds each to 6e-8 of itself; 100 times over (with margin) that
_CONFIG_RTOL = 1e-5


def _close(a: torch.Tensor, b: torch.Tensor) -> bool:
    a, b = a.to(torch.float64), b.to(torch.float64)
    return a.shape == b.shape and bool(((a - b).abs() <= _CONFIG_RTOL * b.abs()).all())


def _scalar(state: dict, key: str, where: str) -> float | None:
    """The value of a state entry that holds one number (None where it is empty)."""
    v = state[key]
    if v.numel() == 0:
        return None
    if v.numel() != 1:
        raise ValueError(
            f"{where}: state {key!r} must hold one value (or none), got shape {tuple(v.shape)}"
        )
    return float(v.reshape(()))


def _check_rate_prior(prior, t: int, rate: float, s: int, where: str) -> None:
    """The phase prior (mean, spread) of log r, r = (T - 1) / (L - 1) over raw lengths L >= 3
    whose mean is T / rate (see `InteractionPrimitive.fit`), within what such lengths give:
    the mean at most log((T - 1) / 2) (every L >= 3) and at least log((T - 1) / (T / rate - 1))
    (Jensen: the mean of log r is at least log r of the mean length); the spread > 0 and at most
    sqrt(S + 1) (max - mean), the widest a sample of S values below max with that mean has."""
    if prior is None or prior.numel() == 0:
        return
    if tuple(prior.shape) != (2,):
        raise ValueError(
            f"{where}: state 'rate_prior' must be empty or (2,) (mean, spread of log (T-1)/(L-1)), "
            f"got shape {tuple(prior.shape)}"
        )
    mean, sd = (float(v) for v in prior.to(torch.float64))
    top = math.log((t - 1) / 2)
    low = math.log((t - 1) / max(t / rate - 1, 2.0))
    slack = _CONFIG_RTOL * (1 + abs(top) + abs(low))
    widest = math.sqrt(s + 1) * (top - low) + 0.5 * rate / t
    if not (low - slack <= mean <= top + slack and 0 < sd <= widest * (1 + _CONFIG_RTOL) + slack):
        raise ValueError(
            f"{where}: state 'rate_prior' (mean, spread of log (T-1)/(L-1) over raw lengths "
            f"L >= 3 of mean T/rate = {t / rate:.4g}) must have a mean in [{low:.4g}, {top:.4g}] "
            f"and a spread in (0, {widest:.4g}], got {prior.tolist()}"
        )


def _check_still_reach(reach, t: int, where: str) -> None:
    """``demo_still_reach``: empty (files of earlier versions) or (T,) finite, starting at 0
    (a demonstration has not moved at its first frame) and never decreasing (a running
    maximum)."""
    if reach is None or reach.numel() == 0:
        return
    r = reach.to(torch.float64)
    if tuple(r.shape) != (t,) or not bool(torch.isfinite(r).all()):
        raise ValueError(
            f"{where}: state 'demo_still_reach' must be empty or ({t},) finite (T reference "
            f"frames), got shape {tuple(r.shape)}"
        )
    if float(r[0]) != 0.0 or bool((r.diff() < 0).any()):
        raise ValueError(
            f"{where}: state 'demo_still_reach' (how far the demonstrations have moved from "
            "their start by each reference frame) must start at 0 and never decrease"
        )


def _check_domains(model, state: dict, sizes: dict, where: str) -> None:
    """The values the maths needs in their domain, and the config consistent with what the
    fit recorded (called by check_model_state once the shapes are known)."""
    n, t, s, r = sizes["N"], sizes["T"], sizes["S"], sizes["r"]
    floors = {"scale": "loc", "env_scale": "env_loc", "forcing_scale": None}
    for key, loc_key in floors.items():
        if key not in state or (key == "env_scale" and not getattr(model, "uses_env", False)):
            continue
        v = state[key].to(torch.float64)
        base = 1.0 if loc_key is None else 1 + state[loc_key].to(torch.float64).abs()
        ok = (v > _SCALE_FLOOR * base) | (v == 1.0)
        if not bool(ok.all()):
            raise ValueError(
                f"{where}: state {key!r} must be > 0 everywhere (and above {_SCALE_FLOOR:g} "
                f"times 1 + |mean|, the fit's floor), got {state[key].tolist()}"
            )
        if not bool(torch.isfinite(v.square()).all()):
            # fit refuses a spread whose square overflows float64 (`standardisation`): the
            # band is formed in squared units
            raise ValueError(
                f"{where}: state {key!r} must have a finite square in float64 (fit refuses a "
                f"spread whose variance overflows), got {state[key].tolist()}"
            )
    rate = float(state["rate"])
    # rate = T / mean(raw lengths), and fit refuses raw lengths below 3 frames
    if not 0 < rate <= t / 3 * (1 + _CONFIG_RTOL):
        raise ValueError(
            f"{where}: state 'rate' must lie in (0, T/3] = (0, {t / 3:.4g}] (T={t} reference "
            f"frames per observed frame of a demonstration of at least 3 frames), got {rate}"
        )
    _check_rate_prior(state.get("rate_prior"), t, rate, sizes["S"], where)
    _check_still_reach(state.get("demo_still_reach"), t, where)
    cfg = model._config
    for key in ("n_sample", "dropped_variance", "noise_selected", "cov_reg_selected"):
        if key not in state:
            continue
        value = _scalar(state, key, where)
        if key == "n_sample" and value is not None:
            # today's factor has min(S - 1, d) sample columns, the first version's S
            if value != int(value) or not 1 <= value <= min(r, s):
                raise ValueError(
                    f"{where}: state 'n_sample' must be a whole number of the factor's sample "
                    f"columns in 1 ... {min(r, s)} (r={r}, S={s}), got {value}"
                )
            spec = cfg.get("cov_reg")
            if isinstance(spec, str) and spec == "auto":
                chosen = (
                    _scalar(state, "cov_reg_selected", where)
                    if "cov_reg_selected" in state
                    else None
                )
                if chosen is not None:
                    _check_shrinkage(state, int(value), chosen, where, "cov_reg_selected")
            elif isinstance(spec, float | int):
                _check_shrinkage(state, int(value), float(spec), where, "config's cov_reg")
            limit = cfg.get("max_rank")
            if isinstance(limit, int) and int(value) > limit:
                raise ValueError(
                    f"{where}: its config's max_rank={limit} does not fit its state: "
                    f"n_sample={int(value)} sample columns"
                )
        if key == "dropped_variance" and value is not None and not 0 <= value <= 1:
            raise ValueError(
                f"{where}: state 'dropped_variance' is a fraction of Sigma's trace, in [0, 1], "
                f"got {value}"
            )
        if key == "noise_selected":
            if value is not None and not value > 0:
                raise ValueError(
                    f"{where}: state 'noise_selected' (the sigma^2 fit chose for "
                    f"noise_var='auto') must be > 0, got {value}"
                )
            if value is None and cfg.get("noise_var") == "auto":
                raise ValueError(
                    f"{where}: its config has noise_var='auto' but state 'noise_selected' is "
                    "empty: the file does not say which sigma^2 the fit chose"
                )
            _check_chosen_fits(cfg, "noise_var", "noise_selected", value, where)
        if key == "cov_reg_selected":
            if value is not None and not value >= 0:
                raise ValueError(f"{where}: state 'cov_reg_selected' must be >= 0, got {value}")
            if value is None and cfg.get("cov_reg") == "auto":
                raise ValueError(
                    f"{where}: its config has cov_reg='auto' but state 'cov_reg_selected' is "
                    "empty: the file does not say which shrinkage the fit chose"
                )
    if "correlation_selected" in state:
        value = _scalar(state, "correlation_selected", where)
        _check_chosen_fits(cfg, "frame_correlation", "correlation_selected", value, where)
    for key in ("noise_curve", "env_noise_curve", "cov_reg_curve"):
        v = state.get(key)
        if v is not None and v.numel() and (v.dim() != 2 or v.shape[0] != 2):
            raise ValueError(
                f"{where}: state {key!r} must be empty or (2, G) (values, objective), got "
                f"{tuple(v.shape)}"
            )
    folds = state.get("noise_folds")
    if folds is not None and folds.numel() and (folds.shape != (2,) or bool((folds < 0).any())):
        raise ValueError(
            f"{where}: state 'noise_folds' must be empty or (2,) counts >= 0, got {folds.tolist()}"
        )
    rng = state.get("demo_range")
    if rng is not None and rng.numel():
        if tuple(rng.shape) != (2, n) or not bool((rng[0] <= rng[1]).all()):
            raise ValueError(
                f"{where}: state 'demo_range' must be (2, {n}): each DoF's lowest and highest "
                f"demonstrated value, low <= high; got shape {tuple(rng.shape)}"
            )
    _check_dmp(model, state, where)


def _check_dmp(model, state: dict, where: str) -> None:
    """The DMP the config builds is the one the state was fitted with: its basis (centres and
    widths follow from n_basis, alpha_x, tau and width_scale) and, where the fit recorded them
    (``dmp_gains``), alpha_y, beta_y and tau."""
    from .dmp import DMP

    d = model.dmp
    ref = DMP(n_basis=d.n_basis, alpha_x=d.alpha_x, tau=d.tau, width_scale=d.width_scale)
    for name in ("centres", "widths"):
        got = state.get(f"dmp.{name}")
        if got is not None and not _close(got, getattr(ref, name)):
            raise ValueError(
                f"{where}: state 'dmp.{name}' (shape {tuple(got.shape)}, from "
                f"{float(got.min()) if got.numel() else 0:.4g}) differs from the basis its "
                f"config builds (n_basis={d.n_basis}, alpha_x={d.alpha_x:.4g}, tau={d.tau}, "
                f"width_scale={d.width_scale}){'; widths must be > 0' if name == 'widths' else ''}"
            )
    gains = state.get("dmp_gains")
    if gains is not None and gains.numel():
        want = torch.tensor([d.alpha_y, d.beta_y, d.tau], dtype=torch.float64)
        if not _close(gains.reshape(-1), want):
            raise ValueError(
                f"{where}: its config's DMP gains (alpha_y={d.alpha_y}, beta_y={d.beta_y}, "
                f"tau={d.tau}) differ from those the state was fitted with "
                f"{gains.reshape(-1).tolist()}: the rollout would not reproduce the fit"
            )


def _check_shrinkage(state: dict, n_sample: int, c: float, where: str, source: str) -> None:
    """The regularised columns of a state's factor are those of shrinkage ``c`` (named by
    ``source``): none for c = 0, else one per parameter that varies over the demonstrations,
    holding sqrt(c var) (`eaip_torch.engine.prior_moments`). A model whose config says one
    shrinkage and whose state holds another would report the one and predict with the other."""
    factor = state["theta_factor"].detach().to(torch.float64)
    theta = state["demo_theta"].detach().to(torch.float64)
    var = (theta - theta.mean(0)).square().mean(0)
    keep = var > 0
    want = int(keep.sum()) if c > 0 else 0
    extra = factor.shape[1] - n_sample
    if extra != want:
        raise ValueError(
            f"{where}: its {source}={c:.4g} does not fit its state: theta_factor has {extra} "
            f"regularised column(s) beyond its {n_sample} sample columns, where cov_reg={c:.4g} "
            f"gives {want}"
        )
    if want:
        # each regularised column holds one value, sqrt(c var) of its parameter
        held = factor[:, n_sample:].square().sum(0) / var[keep]
        if not bool(torch.isclose(held, torch.full_like(held, c), rtol=_CONFIG_RTOL, atol=0).all()):
            raise ValueError(
                f"{where}: its {source}={c:.4g} does not fit its state: theta_factor's "
                f"regularised columns are those of cov_reg={float(held.median()):.4g}"
            )


def _check_chosen_fits(cfg: dict, setting: str, key: str, value, where: str) -> None:
    """A state whose fit chose ``setting`` ("auto": ``key`` holds the choice) does not load
    into a model whose config fixes it: the model would report its own value and predict
    with the state's (fixing it after the load is the way to that)."""
    spec = cfg.get(setting)
    if value is not None and not (isinstance(spec, str) and spec == "auto"):
        raise ValueError(
            f"{where}: state {key!r} holds the {setting} a fit with {setting}='auto' chose "
            f"({value:.4g}), but this model's config fixes {setting}={spec!r}; build the model "
            f"with {setting}='auto' (load builds it from the file's own config), then set "
            f"model.{setting} after loading to fix it"
        )


def check_model_state(model, state: dict, where: str) -> None:
    """Refuse a fitted state that is non-finite or does not fit the model's config, or whose
    values lie outside the domain the maths needs (positive spreads and noise, a factor of
    the columns the config implies, the DMP the state was fitted with).

    ``state`` is a state_dict for ``model`` (an InteractionPrimitive, possibly unfitted);
    ``where`` names the file or object in the message."""
    layout = dict(_STATE_LAYOUT)
    if getattr(model, "uses_env", False):
        layout.update(_ENV_LAYOUT)
    missing = [k for k in layout if k not in state]
    if missing:
        raise ValueError(f"{where}: the model state lacks {missing}")
    for key, value in state.items():
        if not isinstance(value, torch.Tensor):
            raise ValueError(f"{where}: state {key!r} is a {type(value).__name__}, not a tensor")
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            n_bad = int((~torch.isfinite(value)).sum())
            raise ValueError(
                f"{where}: state {key!r} holds {n_bad} NaN or inf value(s) "
                f"(shape {tuple(value.shape)}); a model with non-finite state is refused"
            )
    sizes: dict[str, int] = {}
    p = model.dmp.n_params
    for key, dims in layout.items():
        shape = tuple(state[key].shape)
        if len(shape) != len(dims):
            raise ValueError(
                f"{where}: state {key!r} must have shape ({', '.join(dims)}), got {shape}"
            )
        for dim, size in zip(dims, shape, strict=True):
            if sizes.setdefault(dim, size) != size:
                raise ValueError(
                    f"{where}: state {key!r} has shape {shape}, inconsistent with "
                    f"{dim}={sizes[dim]} from the other state tensors"
                )
    n, d = sizes["N"], sizes["d"]
    if d != n * p:
        raise ValueError(
            f"{where}: theta_mean has {d} parameters, but {n} DoFs with n_basis="
            f"{model.dmp.n_basis} need {n * p}"
        )
    if sizes["S"] < 2 or sizes["T"] < 3 or sizes["r"] < 1:
        raise ValueError(
            f"{where}: state sizes S={sizes['S']}, T={sizes['T']}, r={sizes['r']} are too small "
            "(need S >= 2 demonstrations, T >= 3 frames, r >= 1 factor columns)"
        )
    bad_dofs = [i for i in model.observed_dofs if i >= n]
    if bad_dofs:
        raise ValueError(
            f"{where}: observed_dofs {list(model.observed_dofs)} name DoF(s) {bad_dofs}, but the "
            f"model has N={n} DoFs"
        )
    _check_domains(model, state, sizes, where)


# the prior's rollout, in the demonstrations' standard deviations (RMS over the steps), beyond
# which a state is refused, as a multiple of sqrt(S T): a standardised sample of S T values has
# no value beyond sqrt(S T - 1) of its spread (Samuelson's inequality), and the spread and mean
# of the fitted rollouts follow the demonstrations (measured at most 0.6 sqrt(S T) over toy,
# Baxter-size and random-walk fits, cov_reg up to 1); 1000 times that (far above the 100x
# margin) still keeps every product of a prediction far from overflowing float64
_SPREAD_LIMIT = 1e3
# the largest frame_correlation: an AR(1) residual correlated over a million frames, rho within
# 2e-6 of 1, whose whitening (1 - rho^2)^-1/2 ~ 700 float64 still forms to full accuracy
KAPPA_MAX = 1e6


def check_prior(prior, n_demos: int, where: str, env: bool = True) -> None:
    """Refuse a fitted state whose prior cannot predict (called once it is built): a noise
    variance that is not a number > 0, non-finite tables, or a rollout whose prior mean or
    spread lies further from the demonstrations than any fit of them can give (and, with
    ``env``, the same of the e* that the likelihood predicts)."""
    nv = prior.noise_var
    if isinstance(nv, str) or not math.isfinite(float(nv)) or not float(nv) > 0:
        raise ValueError(
            f"{where}: the noise variance in effect (noise_var, or noise_selected where the "
            f"config says 'auto') must be a finite number > 0, got {nv!r}"
        )
    kappa = prior.frame_correlation
    if isinstance(kappa, str) or not 1 <= float(kappa) <= KAPPA_MAX:
        raise ValueError(
            f"{where}: the frames' correlation in effect (frame_correlation, or "
            f"correlation_selected where the config says 'auto') must be a number in "
            f"[1, {KAPPA_MAX:g}], got {kappa!r}"
        )
    for name in (
        "position_factor",
        "position_mean",
        "forcing_factor",
        "forcing_mean",
        "mean_map",
        "mean_const",
    ):
        if not bool(torch.isfinite(getattr(prior, name)).all()):
            raise ValueError(
                f"{where}: theta_mean and theta_factor make the DMP's rollout tables non-finite "
                f"({name}); the state's parameters overflow float64"
            )
    t = prior.length
    bound = _SPREAD_LIMIT * math.sqrt(max(n_demos, 1) * t)
    spread = prior.position_factor.detach().square().sum(-1).mean(-1).sqrt()  # (N,)
    mean = prior.position_mean + prior.p0 * prior.start_mean[:, None]
    mean = (mean + prior.p1 * prior.start_vel_mean[:, None]).detach().square().mean(-1).sqrt()
    for what, value, key in (
        ("spread", spread, "theta_factor"),
        ("mean", mean, "theta_mean, start_mean or start_vel_mean"),
    ):
        j = int(value.argmax())
        if not float(value[j]) <= bound:
            raise ValueError(
                f"{where}: {key} put the prior {what} of DoF {j}'s rollout at "
                f"{float(value[j]):.3g} standard deviations of the demonstrations (RMS over the "
                f"steps); no fit of S={n_demos} demonstrations of T={t} frames gives more than "
                f"{bound:.3g} ({_SPREAD_LIMIT:g} sqrt(S T)): the state is refused"
            )
    # the frames' precision W^T W / noise_var beside I must still be factored in float64: the
    # floor of Prediction.condition's via-points (100 eps r |w|^2), for the observed DoFs' rows
    rows = prior.observed_position_table.detach()
    r = prior.rank
    w2 = float(rows.reshape(rows.shape[0], -1, r).square().sum(-1).max()) if rows.numel() else 0.0
    floor = 100.0 * float(torch.finfo(rows.dtype).eps) * r * w2
    if float(nv) < floor:
        raise ValueError(
            f"{where}: the noise variance in effect ({float(nv):.3g}: noise_var, or "
            f"noise_selected where the config says 'auto') is below {floor:.3g}, the smallest "
            f"whose frames' precision {str(rows.dtype).removeprefix('torch.')} can factor "
            "(100 eps r |w|^2)"
        )
    if env and prior.uses_env:
        # the same for e* (standardised over S demonstrations: none beyond sqrt(S)): what the
        # likelihood predicts at the prior mean, and the prior's spread of it
        try:
            h0, rows = prior.env_prior_rows()
        except (RuntimeError, ValueError, TypeError, IndexError) as err:
            first = (str(err).splitlines() or [""])[0][:300]
            raise ValueError(
                f"{where}: its env_likelihood state does not fit the model "
                f"({type(err).__name__}: {first})"
            ) from None
        # the e* rows' precision (J F)^T (J F) / sigma_e^2 beside I must factor too: the frames'
        # floor (100 eps r |w|^2) for the e* rows
        env_nv = prior.env_noise().detach()
        w2 = float(rows.detach().square().sum(-1).max()) if rows.numel() else 0.0
        env_floor = 100.0 * float(torch.finfo(rows.dtype).eps) * r * w2
        if not bool((env_nv >= env_floor).all()):
            raise ValueError(
                f"{where}: env_likelihood.noise_var {env_nv.tolist()} (the e* rows' noise, "
                f"standardised) must be at least {env_floor:.3g}, the smallest whose e* precision "
                f"{str(rows.dtype).removeprefix('torch.')} can factor (100 eps r |J F|^2)"
            )
        bound = _SPREAD_LIMIT * math.sqrt(max(n_demos, 1))
        for what, value in (("mean", h0.detach().abs()), ("spread", rows.detach().norm(dim=-1))):
            if not bool((value <= bound).all()):  # (False for NaN too)
                raise ValueError(
                    f"{where}: env_likelihood puts the prior {what} of e* at "
                    f"{value.tolist()} standard deviations of the demonstrations' e*; no fit of "
                    f"S={n_demos} demonstrations gives more than {bound:.3g}: refused"
                )


def build_checked(klass, payload: dict, path):
    """A model of ``klass`` rebuilt from a payload of `read_model_file`: its config
    checked by the constructor, its state by `check_model_state`, its likelihood's
    output shapes by one linearisation. Every failure is a ValueError naming ``path``."""
    check_config_sizes(payload["config"], payload["state_dict"], str(path))
    try:
        model = klass.from_config(dict(payload["config"]))
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: its config does not build a {klass.__name__}: {err}") from None
    state = payload["state_dict"]
    check_model_state(model, state, str(path))
    part = "state"
    try:
        model._load_where = str(path)  # load_state_dict's own checks name the file
        model.load_state_dict(state)
        if getattr(model, "uses_env", False):
            part = "env_likelihood state"
            model._linearize(model.theta_mean)
            noise = model.env_likelihood.noise_var
            if tuple(noise.shape) != (model.env_dim,) or not bool((noise > 0).all()):
                raise ValueError(
                    f"env_likelihood.noise_var must be ({model.env_dim},) and > 0, got "
                    f"{noise.tolist()}"
                )
    except (RuntimeError, ValueError, TypeError, IndexError, KeyError) as err:
        if isinstance(err, ValueError) and str(err).startswith(str(path)):
            raise  # a check that names the file already
        first = (str(err).splitlines() or [""])[0][:300]
        raise ValueError(
            f"{path}: its {part} does not fit a {klass.__name__} of its config "
            f"({type(err).__name__}: {first})"
        ) from None
    return model


# --- inputs and answers of predictions -------------------------------------------------------


def check_batch(t: torch.Tensor, name: str, layout: str) -> torch.Tensor:
    """A batched input must hold at least one item."""
    if t.dim() >= 3 and t.shape[0] == 0:
        raise ValueError(
            f"{name} must hold at least one sequence {layout}, got shape {tuple(t.shape)}"
        )
    return t


def check_observed(observed, dtype: torch.dtype, observed_dofs: tuple, input_range=None):
    """(frames (B, T', n), squeeze) of a prediction's ``observed`` (T', n) or (B, T', n) of the
    DoFs ``observed_dofs``, every check in one call: numeric, finite, its shape and at least 3
    frames; frames far outside the demonstrations' range (``input_range``, an `InputRange`)
    warn or are refused, naming the DoF. ``squeeze``: whether a single (T', n) came in."""
    obs = as_tensor(observed, "observed", dtype=dtype)
    # plausible frames are finite: one pass over them where they are (the usual case)
    plausible = input_range is not None and input_range.passes(obs, observed_dofs)
    if not plausible:
        check_finite(obs, "observed")
    n = len(observed_dofs)
    check_rank(obs, "observed", (2, 3), f"(T', {n}) or (B, T', {n})")
    check_batch(obs, "observed", f"(B, T', {n})")
    if obs.shape[-1] != n:
        raise ValueError(
            f"observed must have shape (T', {n}) or (B, T', {n}) for observed_dofs "
            f"{list(observed_dofs)}, got {tuple(obs.shape)}"
        )
    if obs.shape[-2] < 3:
        raise ValueError(f"observed must have at least 3 frames, got shape {tuple(obs.shape)}")
    if not plausible and input_range is not None:  # warn or refuse, naming the DoF
        input_range.check("observed", obs, observed_dofs)
    squeeze = obs.dim() == 2
    return (obs.unsqueeze(0) if squeeze else obs), squeeze


def check_start(start: torch.Tensor, batch: int, n_dofs: int) -> torch.Tensor:
    """``start`` (N,) or (B, N) for a batch of B."""
    if (
        start.dim() not in (1, 2)
        or start.shape[-1] != n_dofs
        or (start.dim() == 2 and start.shape[0] not in (1, batch))
    ):
        raise ValueError(
            f"start must have shape ({n_dofs},) or ({batch}, {n_dofs}) for a batch of {batch}, "
            f"got {tuple(start.shape)}"
        )
    return start


# |z| of the latent posterior mean beyond which the observation lies so far outside the
# demonstrations (in their standard deviations) that float64 products of it overflow
_Z_LIMIT = 1e100
# an input this many standard deviations from the demonstrations is the cause of such an
# overflow: the posterior mean is the input times gains of at most about 1 / noise_var (and
# sqrt(frames)), nowhere near 1e50, so a moderate input cannot reach _Z_LIMIT
_FAR = math.sqrt(_Z_LIMIT)


def check_posterior(
    z_mean: torch.Tensor,
    z_obs: torch.Tensor,
    name: str = "observed",
    unit: str = "standard deviations of the demonstrated DoFs",
) -> torch.Tensor:
    """Refuse a non-finite (or overflowing) posterior mean, naming its cause, instead of
    returning NaN or inf trajectories. ``z_obs``: the input conditioned on, standardised
    (``unit`` says in what), named ``name`` in the message; where it is moderate, the cause
    is not the input and the message says so."""
    zd = z_mean.detach()
    if zd.numel() == 0:
        return z_mean
    try:
        peak = float(np.abs(zd.numpy()).max()) if zd.device.type == "cpu" else None
    except (RuntimeError, TypeError):  # not viewable by numpy (e.g. inside torch.func)
        peak = None
    if peak is None:
        peak = float(zd.abs().max())
    if peak < _Z_LIMIT:  # False for NaN and inf too
        return z_mean
    far = float(z_obs.detach().abs().max()) if z_obs.numel() else float("nan")
    how = "overflows float64" if math.isfinite(peak) else "is not finite"
    if not far < _FAR:  # (NaN included)
        raise ValueError(
            f"{name} lies far outside the demonstrations: its values reach {far:.3g} {unit}, "
            f"and the posterior mean {how}; check the units and the DoF order of {name}"
        )
    raise ValueError(
        f"the posterior mean {how} although {name} lies within {far:.3g} {unit}: the cause "
        "is not the input but the model's fitted state (model.prior); fit or load it again"
    )


# how many widths of the demonstrations' range an input may lie outside it (per DoF) before it
# warns (or is refused, strict_inputs=True): one width is as far again beyond the last
# demonstration as the demonstrations span, where the model extrapolates further than all the
# variation it has seen (the env (e*) check, ENV_MARGIN, uses the same width)
PLAUSIBLE_RANGE = 1.0


class InputRange:
    """The demonstrations' range per DoF (or per coordinate) and what an input far outside
    it meets: a warning, once per model and input name (the ``warned`` set the model owns),
    or a ValueError where ``strict``. An input whose standardised value lies beyond
    1e50 (``_FAR``) is refused whatever the setting: no float64 posterior holds it.

    ``low``, ``high`` (n,) in original units; ``loc``, ``scale`` (n,) the standardisation
    (None: the units are their own); ``margin``: ``plausible_range`` (None: no plausibility
    check, only the refusal of what overflows); ``labels``: names of the n entries; ``unit``:
    what the distance from ``loc`` in units of ``scale`` is, for the messages."""

    def __init__(
        self,
        low,
        high,
        loc=None,
        scale=None,
        *,
        margin,
        strict,
        warned,
        labels=None,
        unit="standard deviations from the demonstrations' mean",
    ) -> None:
        self.low = np.asarray(low, dtype=np.float64).reshape(-1)
        self.high = np.asarray(high, dtype=np.float64).reshape(-1)
        n = self.low.shape[0]
        self.loc = np.zeros(n) if loc is None else np.asarray(loc, dtype=np.float64)
        self.scale = np.ones(n) if scale is None else np.asarray(scale, dtype=np.float64)
        width = self.high - self.low
        self.constant = width <= _SCALE_FLOOR * (1 + np.abs(self.high))
        self.span = np.where(self.constant, _SCALE_FLOOR * (1 + np.abs(self.high)), width)
        self.margin = margin
        self.strict = bool(strict)
        self.warned = warned
        self.labels = labels
        self.unit = unit
        self._kept: dict = {}

    def replace(self, **changes) -> InputRange:
        """The same range with another ``margin`` or ``strict`` (the same ``warned`` set)."""
        kw = {"margin": self.margin, "strict": self.strict, "warned": self.warned}
        kw.update(changes)
        return InputRange(
            self.low, self.high, self.loc, self.scale, labels=self.labels, unit=self.unit, **kw
        )

    def _bounds(self, dofs, standardised: bool):
        """(low, high, middle, half width) of what passes, for the entries ``dofs``."""
        key = (dofs, standardised)
        kept = self._kept.get(key)
        if kept is None:
            idx = slice(None) if dofs is None else list(dofs)
            loc, scale = self.loc[idx], self.scale[idx]
            if self.margin is None:
                lo, hi = loc - _FAR * scale, loc + _FAR * scale
            else:
                pad = self.margin * self.span[idx]
                lo, hi = self.low[idx] - pad, self.high[idx] + pad
            if standardised:
                lo, hi = (lo - loc) / scale, (hi - loc) / scale
            kept = self._kept[key] = (lo, hi, (lo + hi) / 2, (hi - lo) / 2)
        return kept

    @staticmethod
    def _numpy(values) -> np.ndarray:
        if isinstance(values, torch.Tensor):
            if values.dtype == torch.float64 and values.device.type == "cpu":
                try:
                    return values.detach().numpy()
                except (RuntimeError, TypeError):  # not viewable (e.g. inside torch.func)
                    pass
            return values.detach().cpu().double().numpy()
        return np.asarray(values, dtype=np.float64)

    def passes(self, values, dofs=None, standardised: bool = False) -> bool:
        """Whether every one of ``values`` (..., n) is finite and plausible: one pass over
        them (it stands in for the finiteness check of an input). False as well where the
        last dimension does not fit ``dofs`` (the caller's checks then say why)."""
        kept = self._kept.get((dofs, standardised)) or self._bounds(dofs, standardised)
        try:
            try:  # the usual input, a float64 CPU tensor: a view of its memory
                a = values.numpy()
            except (AttributeError, RuntimeError, TypeError):
                a = self._numpy(values)
            return bool((np.abs(a - kept[2]) <= kept[3]).all())
        except (ValueError, TypeError, RuntimeError):
            return False

    def check(self, name: str, values, dofs=None, standardised: bool = False) -> None:
        """``values`` (..., n), finite, of the entries ``dofs`` (a tuple; None: all), in
        original units or, with ``standardised``, in the standardised ones: a warning or a
        ValueError where they lie far outside (see the class)."""
        if self.passes(values, dofs, standardised):
            return
        a = self._numpy(values)
        if a.size == 0:
            return
        a = a.reshape(-1, a.shape[-1])
        self._report(name, a.min(0), a.max(0), dofs, standardised)

    def _report(self, name, low, high, dofs, standardised) -> None:
        idx = np.arange(self.low.shape[0]) if dofs is None else np.asarray(dofs)
        loc, scale = self.loc[idx], self.scale[idx]
        if standardised:
            low, high = low * scale + loc, high * scale + loc
        lo, hi, span = self.low[idx], self.high[idx], self.span[idx]
        below, above = (lo - low) / span, (high - hi) / span
        out = np.maximum(below, above)
        j = int(np.argmax(out))
        side, val = ("above", high[j]) if above[j] >= below[j] else ("below", low[j])
        entry = f"DoF {int(idx[j])}" if self.labels is None else self.labels[int(idx[j])]
        far = abs(val - loc[j]) / scale[j]
        if not far < _FAR:
            raise ValueError(
                f"{name} lies far outside the demonstrations: {entry} = {val:.4g} is "
                f"{far:.3g} {self.unit}, beyond what a float64 posterior holds; check the "
                f"units and the order of {name}"
            )
        if self.margin is None:
            return
        if self.constant[idx[j]]:
            how = (
                f"differs by {abs(val - lo[j]):.4g} from the one value {lo[j]:.4g} every "
                "demonstration has: the model learned nothing about it"
            )
        else:
            how = (
                f"lies {side} the demonstrations' range [{lo[j]:.4g}, {hi[j]:.4g}] by "
                f"{out[j]:.3g} times its width (more than plausible_range={self.margin:g})"
            )
        msg = (
            f"{name}: {entry} = {val:.4g} {how}; a prediction from it extrapolates beyond "
            f"anything demonstrated (check the units and the order of {name})"
        )
        if self.strict:
            raise ValueError(f"{msg}; refused because strict_inputs=True")
        if name in self.warned:
            return
        self.warned.add(name)
        warnings.warn(
            f"{msg} (warned once per model for {name}; strict_inputs=True refuses it)",
            UserWarning,
            stacklevel=4,
        )


# an e* further outside the training range than its width (in any dimension) warns: beyond that
# the regression of eq 16 extrapolates further than the demonstrations span (the toy's novel
# object E at 395 px lies half a width above 125-305 px, inside this margin)
ENV_MARGIN = 1.0


def warn_env_range(model, env: torch.Tensor, margin: float = ENV_MARGIN, demo=None) -> None:
    """Warn once per model when an e* lies outside the training environments' range by more
    than ``margin`` times that range (per dimension), saying by how much: the regression of
    eq 16 extrapolates there, and nothing in the demonstrations supports the answer. ``env``:
    any input `as_tensor` takes; ``demo``: the training environments (S, k) the prediction
    used (by default the model's ``demo_env`` now)."""
    env = as_tensor(env, "env")
    state = vars(model)  # plain attributes, read without nn.Module's __getattr__
    if state.get("_warned_env_range", False):
        return
    if demo is None:
        demo = state["_buffers"]["demo_env"] if "_buffers" in state else model.demo_env
    key = (demo.data_ptr(), demo._version, tuple(demo.shape), margin)
    kept = state.get("_env_range")
    if kept is None or kept[0] != key:
        d = demo.detach().cpu().double().numpy().reshape(demo.shape[0], -1)
        lo, hi = d.min(0), d.max(0)
        span = np.maximum(hi - lo, 1e-12 * (1 + np.abs(hi)))
        kept = (key, lo - margin * span, hi + margin * span, lo, hi, span)
        model._env_range = kept
    _, low_ok, high_ok, lo, hi, span = kept
    if env.dtype == torch.float64 and env.device.type == "cpu" and not env.requires_grad:
        e = env.numpy().reshape(-1, lo.shape[0])
    else:
        e = env.detach().cpu().double().numpy().reshape(-1, lo.shape[0])
    if ((e >= low_ok) & (e <= high_ok)).all():
        return
    below = ((lo - e) / span).max(0)
    above = ((e - hi) / span).max(0)
    out = np.maximum(below, above)
    j = int(out.argmax())
    side, val = ("above", e[:, j].max()) if above[j] >= below[j] else ("below", e[:, j].min())
    model._warned_env_range = True
    if hi[j] - lo[j] <= 1e-12 * (1 + abs(hi[j])):  # every demonstration shares one value
        how = (
            f"differs from the one value {lo[j]:.4g} every training demonstration has, by "
            f"{abs(val - lo[j]):.4g}: the model learned nothing about this dimension"
        )
    else:
        how = (
            f"lies {side} the training range [{lo[j]:.4g}, {hi[j]:.4g}] by {out[j]:.2f} times "
            f"its width (more than {margin:g})"
        )
    warnings.warn(
        f"env (e*) dimension {j} = {val:.4g} {how}; the prediction extrapolates the "
        "demonstrations (warned once per model)",
        UserWarning,
        stacklevel=5,
    )


def check_batch_broadcast(names: tuple[str, str], x, y, core: tuple[int, int]) -> None:
    """The leading (batch) dimensions of ``x`` and ``y``, all but their last ``core[0]`` and
    ``core[1]``, must broadcast: a ValueError naming both arguments and their shapes."""
    xb, yb = x.shape[: x.dim() - core[0]], y.shape[: y.dim() - core[1]]
    try:
        torch.broadcast_shapes(xb, yb)
    except RuntimeError:
        raise ValueError(
            f"the batch shapes of {names[0]} {tuple(xb)} and {names[1]} {tuple(yb)} must be "
            f"equal or broadcast, got {names[0]} {tuple(x.shape)} and {names[1]} "
            f"{tuple(y.shape)}"
        ) from None


def check_dtw_inputs(a: torch.Tensor, b: torch.Tensor) -> None:
    if a.shape[-2] == 0 or b.shape[-2] == 0:
        raise ValueError(
            f"a and b must hold at least one frame each, got a {tuple(a.shape)} and "
            f"b {tuple(b.shape)}"
        )
    check_batch_broadcast(("a", "b"), a, b, (2, 2))


def check_dtw_result(
    d: torch.Tensor, a: torch.Tensor, b: torch.Tensor, name: str = "dtw_distance"
) -> torch.Tensor:
    if d.numel() and not bool(torch.isfinite(d).all()):
        big = max(float(a.abs().max()), float(b.abs().max()))
        raise ValueError(
            f"{name} overflowed float64: a and b reach {big:.3g}, and their squared point "
            "costs summed along the path are not finite; rescale the inputs"
        )
    return d
