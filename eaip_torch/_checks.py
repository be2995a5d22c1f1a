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
