"""A toy variant in which the environment relates nonlinearly to the motion.

As in `eaip_torch.data.toy`, a 2-D trajectory (X, Y in px) passes over a rectangular
object, but the object now has two environment parameters, e = (height h, width w), and is
centred at x_c = 450 px. They shape the motion as follows:

* the clearance above the object saturates with its size: a bag draped over a larger object
  needs more slack, up to what the bag allows,

      peak = h + clearance(h, w),   clearance = 15 + 200 tanh(h w / 20000) px (+- 5 px);

* the X sweep (minimum jerk, as in the toy) starts and ends 350 px (+- 20 px) beyond the
  object's edges, x_c -+ (w / 2 + 350), so wider objects mean a longer sweep; Y rises and
  falls at the toy's times, which clear both edges for any width.

Every trajectory is therefore linear in two motion features, the peak and the sweep length,
but the peak is a saturating function of the product h w: h(theta) = (h, w) is a nonlinear
function of the DMP parameters theta, and no linear regression e = theta w_e + b can recover h
(on the default 3 x 3 training grid, the best affine fit of the peak in (h, w) misses by 11 px
on average and 26 px at worst). Training objects are a grid of heights x widths;
`INSIDE_OBJECTS` are new objects inside the grid's range, `OUTSIDE_OBJECTS` far
outside it.

Speed, warp and start/end variation follow `toy_trajectory`, and
samples are time-scaled to a common length as there.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..experiment import OBSERVE_MODES, ExperimentData, Split
from .toy import _min_jerk, _resample_np

TRAIN_HEIGHTS: tuple[float, ...] = (125.0, 215.0, 305.0)
TRAIN_WIDTHS: tuple[float, ...] = (100.0, 200.0, 300.0)
# new objects whose (h, w) lie inside the training grid's range
INSIDE_OBJECTS: dict[str, tuple[float, float]] = {
    "P": (170.0, 150.0),
    "Q": (260.0, 150.0),
    "R": (170.0, 250.0),
    "S": (260.0, 250.0),
}
# new objects far outside it: taller and wider, lower and narrower
OUTSIDE_OBJECTS: dict[str, tuple[float, float]] = {"U": (395.0, 380.0), "V": (60.0, 50.0)}
OBJECT_CENTRE = 450.0  # px
ENV_NAMES = ("height", "width")


def clearance(height, width):
    """The mean clearance above an object (px): it saturates with the object's size h w."""
    return 15.0 + 200.0 * np.tanh(np.asarray(height) * np.asarray(width) / 20000.0)


def nonlinear_trajectory(
    height: float, width: float, length: int, rng: np.random.Generator
) -> np.ndarray:
    """One sample of ``length`` frames over an object of ``height`` x ``width`` px: (length, 2)."""
    half = width / 2 + 350.0
    x0 = OBJECT_CENTRE - half + rng.uniform(-20, 20)
    x1 = OBJECT_CENTRE + half + rng.uniform(-20, 20)
    y0, y1 = rng.uniform(0, 15), rng.uniform(0, 15)
    top = height + float(clearance(height, width)) + rng.uniform(-5, 5)
    rise0 = 0.18 + rng.uniform(-0.02, 0.02)
    rise1, fall0, fall1 = 0.38, 0.62, 0.85 + rng.uniform(-0.02, 0.02)
    a = rng.uniform(-0.15, 0.15)  # smooth monotone local time warp, as in the toy study
    u = np.linspace(0.0, 1.0, length)
    s = u + a * np.sin(np.pi * u) / np.pi
    x = x0 + (x1 - x0) * _min_jerk(s)
    up = _min_jerk((s - rise0) / (rise1 - rise0))
    down = _min_jerk((s - fall0) / (fall1 - fall0))
    y = y0 + (top - y0) * up - (top - y1) * down
    return np.stack([x, y], axis=-1)


def _split(objects: dict, per_object: int, length: int, noise: float, seed) -> Split:
    rng = np.random.default_rng(seed)
    noise_rng = np.random.default_rng([*np.atleast_1d(seed), 1])
    trajs, raws, lengths, envs, labels = [], [], [], [], []
    for name, (h, w) in objects.items():
        for _ in range(per_object):
            raw_len = round(length * rng.uniform(0.8, 1.25))
            y = nonlinear_trajectory(h, w, raw_len, rng)
            if noise > 0:  # a separate stream: the same seed gives the same clean motion
                y = y + noise_rng.normal(0.0, noise, size=y.shape)
            raws.append(torch.as_tensor(y))
            trajs.append(_resample_np(y, length))
            lengths.append(raw_len)
            envs.append([h, w])
            labels.append(name)
    t = torch.as_tensor
    return Split(t(np.stack(trajs)), t(np.array(envs)), t(np.array(lengths)), raws, labels)


def _objects(value, name: str) -> dict[str, tuple[float, float]]:
    out = {}
    for k, v in dict(value).items():
        hw = tuple(float(x) for x in v)
        if len(hw) != 2 or min(hw) <= 0:
            raise ValueError(f"{name}[{k!r}] must be a (height, width) pair > 0, got {v!r}")
        out[str(k)] = hw
    if not out:
        raise ValueError(f"{name} must name at least one object, got {value!r}")
    return out


def grid_objects(heights=TRAIN_HEIGHTS, widths=TRAIN_WIDTHS) -> dict[str, tuple[float, float]]:
    """Training objects: every (height, width) combination, named ``h125_w100`` etc."""
    return {f"h{h:g}_w{w:g}": (float(h), float(w)) for h in heights for w in widths}


def toy_nonlinear_experiment_data(
    observe: str = "full",
    n_train_per_object: int = 4,
    n_test_per_object: int = 2,
    length: int = 500,
    noise_std: float = 0.0,
    seed: int = 0,
    heights=TRAIN_HEIGHTS,
    widths=TRAIN_WIDTHS,
    novel: dict | None = None,
    n_novel_per_object: int = 3,
) -> ExperimentData:
    """The nonlinear toy as [`ExperimentData`][eaip_torch.experiment.ExperimentData].

    Training and test samples cover the grid ``heights`` x ``widths``; the ``novel`` split
    (default `OUTSIDE_OBJECTS`; pass `INSIDE_OBJECTS` for new objects inside the
    grid) maps names to (height, width). ``env`` is (S, 2) = (height, width) in px;
    ``objects`` maps each training object to its height (as the toy's plots expect) and
    ``extras["env"]`` to its (height, width).
    """
    if observe not in OBSERVE_MODES:
        raise ValueError(f"observe must be one of {OBSERVE_MODES}, got {observe!r}")
    for name, v in (
        ("n_train_per_object", n_train_per_object),
        ("n_test_per_object", n_test_per_object),
        ("n_novel_per_object", n_novel_per_object),
    ):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be a positive int, got {v!r}")
    if isinstance(length, bool) or not isinstance(length, int) or length < 10:
        raise ValueError(f"length must be an int >= 10, got {length!r}")
    if not math.isfinite(noise_std) or noise_std < 0:
        raise ValueError(f"noise_std must be >= 0, got {noise_std!r}")
    train_obj = _objects(grid_objects(heights, widths), "heights x widths")
    novel_obj = _objects(OUTSIDE_OBJECTS if novel is None else novel, "novel")

    def splits(noise):
        return (
            _split(train_obj, n_train_per_object, length, noise, [seed, 0]),
            _split(train_obj, n_test_per_object, length, noise, [seed, 1]),
            _split(novel_obj, n_novel_per_object, length, noise, [seed, 2]),
        )

    train, test, nov = splits(noise_std)
    extras = {
        "env_names": list(ENV_NAMES),
        "env": {k: list(v) for k, v in train_obj.items()},
        "novel_env": {k: list(v) for k, v in novel_obj.items()},
        "noise_std": float(noise_std),
    }
    if noise_std > 0:  # the same motions without tracking noise: the truth to score against
        _, clean_test, clean_novel = splits(0.0)
        extras["clean_test"], extras["clean_novel"] = clean_test.demos, clean_novel.demos
    return ExperimentData(
        name="toy_nonlinear",
        train=train,
        test=test,
        dof_names=["x", "y"],
        observed_dofs=[0, 1] if observe == "full" else [0],
        objects={k: v[0] for k, v in train_obj.items()},
        novel=nov,
        peak_dof=1,
        extras=extras,
    )
