"""Input validation shared by every public entry point.

Each helper raises a ValueError or TypeError that names the argument, what it got and what
was expected, so a bad call fails at the boundary instead of as a NaN three calls later.
"""

from __future__ import annotations

import math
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
    elif isinstance(value, np.ndarray | list | tuple | float | int):
        try:
            arr = np.asarray(value)
        except ValueError:
            raise ValueError(
                f"{name} must be a rectangular array (every row the same length), got a ragged "
                f"{type(value).__name__}"
            ) from None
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
        if v.is_floating_point():
            v = v.to(DEFAULT_DTYPE)  # a float32 model's state: inference runs in float64
        state[k] = v
    payload["state_dict"] = state
    return payload


# the fitted state of an InteractionPrimitive: buffer -> shape in terms of N DoFs, d = N p
# parameters, r factor columns, S demonstrations and T frames
_STATE_LAYOUT = {
    "loc": ("N",),
    "scale": ("N",),
    "theta_mean": ("d",),
    "theta_factor": ("d", "r"),
    "demo_theta": ("S", "d"),
    "reference": ("T", "N"),
    "start_mean": ("N",),
    "start_vel_mean": ("N",),
    "forcing_scale": ("N",),
    "rate": (),
}
_ENV_LAYOUT = {"env_loc": ("k",), "env_scale": ("k",), "demo_env": ("S", "k")}


def check_model_state(model, state: dict, where: str) -> None:
    """Refuse a fitted state that is non-finite or does not fit the model's config.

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
    for key in ("scale", "forcing_scale", "env_scale"):
        if key in layout and not bool((state[key] > 0).all()):
            raise ValueError(
                f"{where}: state {key!r} must be > 0 everywhere, got {state[key].tolist()}"
            )
    if not float(state["rate"]) > 0:
        raise ValueError(f"{where}: state 'rate' must be > 0, got {float(state['rate'])}")


def build_checked(klass, payload: dict, path):
    """A model of ``klass`` rebuilt from a payload of :func:`read_model_file`: its config
    checked by the constructor, its state by :func:`check_model_state`, its likelihood's
    output shapes by one linearisation. Every failure is a ValueError naming ``path``."""
    try:
        model = klass._from_config(dict(payload["config"]))
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: its config does not build a {klass.__name__}: {err}") from None
    state = payload["state_dict"]
    check_model_state(model, state, str(path))
    part = "state"
    try:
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


def check_posterior(z_mean: torch.Tensor, z_obs: torch.Tensor) -> torch.Tensor:
    """Refuse a non-finite (or overflowing) posterior mean, naming its cause, instead of
    returning NaN or inf trajectories. ``z_obs``: the standardised observation."""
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
    raise ValueError(
        "observed lies far outside the demonstrations: its frames reach "
        f"{far:.3g} standard deviations of the demonstrated DoFs, and the posterior mean "
        f"{'overflows float64' if math.isfinite(peak) else 'is not finite'}; check the units "
        "and the DoF order of observed"
    )


# an e* further outside the training range than its width (in any dimension) warns: beyond that
# the regression of eq 16 extrapolates further than the demonstrations span (the toy's novel
# object E at 395 px lies half a width above 125-305 px, inside this margin)
ENV_MARGIN = 1.0


def warn_env_range(model, env: torch.Tensor, margin: float = ENV_MARGIN) -> None:
    """Warn once per model when an e* lies outside the training environments' range by more
    than ``margin`` times that range (per dimension), saying by how much: the regression of
    eq 16 extrapolates there, and nothing in the demonstrations supports the answer."""
    state = vars(model)  # plain attributes, read without nn.Module's __getattr__
    if state.get("_warned_env_range", False):
        return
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


def check_dtw_inputs(a: torch.Tensor, b: torch.Tensor) -> None:
    if a.shape[-2] == 0 or b.shape[-2] == 0:
        raise ValueError(
            f"a and b must hold at least one frame each, got a {tuple(a.shape)} and "
            f"b {tuple(b.shape)}"
        )
    try:
        torch.broadcast_shapes(a.shape[:-2], b.shape[:-2])
    except RuntimeError:
        raise ValueError(
            f"the batch shapes of a {tuple(a.shape[:-2])} and b {tuple(b.shape[:-2])} must be "
            f"equal or broadcast, got a {tuple(a.shape)} and b {tuple(b.shape)}"
        ) from None


def check_dtw_result(d: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    if d.numel() and not bool(torch.isfinite(d).all()):
        big = max(float(a.abs().max()), float(b.abs().max()))
        raise ValueError(
            f"dtw_distance overflowed float64: a and b reach {big:.3g}, and their squared point "
            "costs summed along the path are not finite; rescale the inputs"
        )
    return d
