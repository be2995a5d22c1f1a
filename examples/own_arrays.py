"""Your own numpy arrays: fit an EaIP, stream a new movement with a goal, save and load.

    python examples/own_arrays.py

Recordings of a human-robot task, as plain arrays: in each demonstration a person's hand
(x, z, in m) reaches over an object while the robot's gripper height (z, m) rises to clear it
and comes down past it; the object's height (m) is the environment e. Each demonstration took
its own number of camera frames; they are time-scaled to a common T before fitting, as the
paper does. The arrays are synthetic here, so that the script runs anywhere in a few seconds:
replace ``record_demonstrations`` by your own.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import torch

import eaip_torch as ep

T = 100  # frames per demonstration after time scaling


def one_movement(rng: np.random.Generator, height: float) -> np.ndarray:
    """One demonstration as a camera would give it: (frames, 3) = hand x, hand z, gripper z."""
    frames = int(rng.integers(80, 121))  # this person's pace
    u = np.linspace(0.0, 1.0, frames)
    bump = np.sin(np.pi * u) ** 2
    hand_x = 0.9 * u + 0.02 * rng.standard_normal()
    hand_z = 0.3 + (height + 0.05) * bump
    gripper_z = 0.3 + (height + 0.12 + 0.02 * rng.standard_normal()) * bump - 0.1 * u
    noise = 0.002 * rng.standard_normal((frames, 3))  # tracking noise, m
    return np.stack([hand_x, hand_z, gripper_z], axis=-1) + noise


def time_scale(movement: np.ndarray, length: int) -> np.ndarray:
    """(frames, N) -> (length, N), linear interpolation, first and last frame kept."""
    old = np.linspace(0.0, 1.0, movement.shape[0])
    new = np.linspace(0.0, 1.0, length)
    return np.stack([np.interp(new, old, col) for col in movement.T], axis=-1)


def record_demonstrations(rng: np.random.Generator, heights) -> tuple:
    raw = [one_movement(rng, h) for h in heights]
    demos = np.stack([time_scale(m, T) for m in raw])  # (S, T, N)
    env = np.asarray(heights, dtype=np.float64)[:, None]  # (S, k)
    lengths = np.array([m.shape[0] for m in raw])  # (S,) camera frames before time scaling
    return demos, env, lengths


def main() -> dict:
    rng = np.random.default_rng(0)
    # --8<-- [start:main]
    heights = np.repeat([0.5, 0.6, 0.7, 0.8], 4)  # 16 demonstrations over 4 objects
    demos, env, lengths = record_demonstrations(rng, heights)  # numpy: (S, T, 3), (S, 1), (S,)

    model = ep.EnvironmentAdaptiveIP(observed_dofs=[0, 1])  # the hand is observed (x, z)
    model.fit(demos, env, lengths=lengths)  # noise levels chosen from the data ("auto")

    # a new movement over a new object, 0.75 m; the robot must end at 0.25 m
    new = one_movement(rng, 0.75)
    stream = ep.StreamingPredictor(model, env=[0.75])
    stream.add_via(-1, [0.25])  # a goal: the gripper's z at the last step (dofs: the robot's)
    for frame in new[:40]:  # the first 40 camera frames of the hand, one at a time
        stream.observe(frame[:2])
    pred = stream.predict()  # pred.mean (T, 3), pred.std (T, 3), in m
    peak = float(pred.mean[:, 2].max())

    path = Path(tempfile.mkdtemp()) / "my_eaip.pt"
    model.save(path)
    again = ep.EnvironmentAdaptiveIP.load(path)
    same = torch.equal(
        again.predict(new[:40, :2], env=[0.75]).mean, model.predict(new[:40, :2], env=[0.75]).mean
    )
    # --8<-- [end:main]
    true_peak = float(time_scale(new, T)[:, 2].max())
    mean_peak = float(demos[:, :, 2].mean(axis=0).max())  # what ignoring e* would suggest
    goal_error = abs(float(pred.mean[-1, 2]) - 0.25)
    print(
        f"{len(heights)} demonstrations fitted (sigma^2 = {model.noise_var:.3g}); a new movement "
        f"over 0.75 m, 40 frames of the hand streamed: predicted gripper peak {peak:.3f} m "
        f"(true {true_peak:.3f} m, demonstrations' mean {mean_peak:.3f} m), end "
        f"{float(pred.mean[-1, 2]):.4f} m for the goal 0.25 m; save/load identical: {same}"
    )
    return {
        "peak_error": abs(peak - true_peak),
        "mean_peak_error": abs(mean_peak - true_peak),
        "goal_error": goal_error,
        "same": same,
    }


if __name__ == "__main__":
    main()
