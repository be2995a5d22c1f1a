"""The 2-D toy study of Section IV: pass over a rectangular object.

Each trajectory has two DoFs (X, Y, in pixels) and ``length`` samples. The X motion is a
minimum-jerk sweep from a start near x = 50 to an end near x = 850 that does not depend on the
object; Y stays near the ground for the first ~18% of the movement, rises to the object's
height plus a clearance, holds while passing over the object (x in [350, 550]) and comes down
behind it. So the height shows in Y only after about 100 of 500 steps, and X says nothing
about it.

Variation between samples: start and end points, clearance, the timing of the rise, the
overall speed (a sample takes 500 c camera frames, c in [0.8, 1.25]) and a smooth monotone
local time warp u -> u + a sin(pi u) / pi (|a| <= 0.15). As in the paper, every sample is then
time-scaled to the common length T = 500 ("training samples ... time-scaled to the same
length T"); test samples are also kept at their raw camera-frame length, because at run time
the robot observes the partner frame by frame, at the partner's own speed.

The true phase: the first L raw frames of a sample of raw length R cover
t* = 1 + (L - 1)(T - 1)/(R - 1) frames of the time-scaled movement, so its phase is
x* = exp(-alpha_x t*/T) (eq 5). The local warp is part of the movement's style, which the DMP
weights encode, not of its phase. Optional i.i.d. Gaussian tracking noise, off by default.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from .._checks import check_positive

TRAIN_OBJECTS: dict[str, float] = {"A": 125.0, "B": 215.0, "C": 305.0}
NOVEL_OBJECTS: dict[str, float] = {"D": 170.0, "E": 395.0}
OBJECT_X = (350.0, 550.0)  # footprint of every object, px


def _min_jerk(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u**3 * (10 - 15 * u + 6 * u**2)


def toy_trajectory(
    height: float, length: int, rng: np.random.Generator, warp: float | None = None
) -> np.ndarray:
    """One sample of ``length`` frames: (length, 2) trajectory in px."""
    x0, x1 = rng.uniform(30, 70), rng.uniform(830, 870)
    y0, y1 = rng.uniform(0, 15), rng.uniform(0, 15)
    clearance = rng.uniform(25, 55)
    rise0 = 0.18 + rng.uniform(-0.02, 0.02)
    rise1, fall0, fall1 = 0.38, 0.62, 0.85 + rng.uniform(-0.02, 0.02)
    a = rng.uniform(-0.15, 0.15) if warp is None else warp
    u = np.linspace(0.0, 1.0, length)
    s = u + a * np.sin(np.pi * u) / np.pi  # monotone: ds/du = 1 + a cos(pi u) > 0
    top = height + clearance
    x = x0 + (x1 - x0) * _min_jerk(s)
    up = _min_jerk((s - rise0) / (rise1 - rise0))
    down = _min_jerk((s - fall0) / (fall1 - fall0))
    y = y0 + (top - y0) * up - (top - y1) * down
    return np.stack([x, y], axis=-1)


def _resample_np(y: np.ndarray, length: int) -> np.ndarray:
    src = np.linspace(0.0, 1.0, y.shape[0])
    dst = np.linspace(0.0, 1.0, length)
    return np.stack([np.interp(dst, src, y[:, d]) for d in range(y.shape[1])], axis=-1)


@dataclass
class ToyData:
    """Training and test splits of the toy study.

    train, test: (S, T, 2) trajectories in px, time-scaled to T; train_env, test_env: (S, 1)
    object heights; train_lengths, test_lengths: (S,) raw lengths in camera frames;
    test_raw: the test samples at their raw length (list of (R_i, 2)); labels: the object of
    each sample.
    """

    train: torch.Tensor
    train_env: torch.Tensor
    train_lengths: torch.Tensor
    train_raw: list[torch.Tensor]
    train_labels: list[str]
    test: torch.Tensor
    test_env: torch.Tensor
    test_lengths: torch.Tensor
    test_raw: list[torch.Tensor]
    test_labels: list[str]
    objects: dict[str, float] = field(default_factory=dict)
    noise_std: float = 0.0
    dof_names: tuple[str, ...] = ("x", "y")

    @property
    def length(self) -> int:
        return int(self.train.shape[1])

    def observe(self, n_frames: int, split: str = "test") -> tuple[torch.Tensor, torch.Tensor]:
        """The first ``n_frames`` raw frames of every sample, (S, n_frames, 2), and their true
        t* (S,) in frames of the time-scaled movement."""
        raw = self.test_raw if split == "test" else self.train_raw
        lengths = self.test_lengths if split == "test" else self.train_lengths
        if n_frames < 3 or n_frames > int(lengths.min()):
            raise ValueError(
                f"n_frames must lie in [3, {int(lengths.min())}] (the shortest sample), got "
                f"{n_frames}"
            )
        obs = torch.stack([r[:n_frames] for r in raw])
        t_star = 1 + (n_frames - 1) * (self.length - 1) / (lengths.to(torch.float64) - 1)
        return obs, t_star


def _split(heights: dict[str, float], per_object: int, length: int, noise: float, rng, noise_rng):
    trajs, raws, lengths, envs, labels = [], [], [], [], []
    for name, h in heights.items():
        for _ in range(per_object):
            raw_len = round(length * rng.uniform(0.8, 1.25))
            y = toy_trajectory(h, raw_len, rng)
            if noise > 0:  # a separate stream: the same seed gives the same clean motion
                y = y + noise_rng.normal(0.0, noise, size=y.shape)
            raws.append(torch.as_tensor(y))
            trajs.append(_resample_np(y, length))
            lengths.append(raw_len)
            envs.append([h])
            labels.append(name)
    t = torch.as_tensor
    return t(np.stack(trajs)), t(np.array(envs)), t(np.array(lengths)), raws, labels


def make_toy_data(
    n_train_per_object: int = 10,
    n_test_per_object: int = 5,
    length: int = 500,
    noise_std: float = 0.0,
    seed: int = 0,
    objects: dict[str, float] | None = None,
) -> ToyData:
    """Generate the toy study's data deterministically from ``seed``.

    Defaults follow the paper: three objects of 125, 215 and 305 px, 10 training and 5 test
    trajectories each (30 and 15), 500 steps.
    """
    for name, v in (
        ("n_train_per_object", n_train_per_object),
        ("n_test_per_object", n_test_per_object),
    ):
        if not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be a positive int, got {v!r}")
    if not isinstance(length, int) or length < 10:
        raise ValueError(f"length must be an int >= 10, got {length!r}")
    noise_std = check_positive(noise_std, "noise_std", allow_zero=True)
    objects = dict(TRAIN_OBJECTS if objects is None else objects)
    rng = np.random.default_rng(seed)
    noise_rng = np.random.default_rng([seed, 1])
    train = _split(objects, n_train_per_object, length, noise_std, rng, noise_rng)
    test = _split(objects, n_test_per_object, length, noise_std, rng, noise_rng)
    return ToyData(*train, *test, objects=objects, noise_std=float(noise_std))


def make_novel_trajectories(
    heights: dict[str, float] | None = None,
    per_object: int = 1,
    length: int = 500,
    noise_std: float = 0.0,
    seed: int = 1,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[torch.Tensor], list[str]]:
    """Trajectories over objects not seen in training (default D = 170 px, E = 395 px).

    Returns (time-scaled (S, T, 2), env (S, 1), raw lengths (S,), raw samples, labels)."""
    heights = dict(NOVEL_OBJECTS if heights is None else heights)
    rng = np.random.default_rng(seed)
    return _split(heights, per_object, length, noise_std, rng, np.random.default_rng([seed, 1]))
