"""Two skills from the same start, told apart by the partner's first frames: recognition
against the observed length.

A partner's hand (x, y) and a robot's two DoFs, from the same resting start. In "hand over"
the hand moves forward and up, and the robot comes to meet it; in "cover" the hand moves
forward and down, over an object, and the robot moves above it. Each demonstration varies in
amplitudes, end points, a monotone time warp and its speed (raw length R = c T, c in
[0.8, 1.25]); the partner's frames carry Gaussian tracking noise. Both reaches are fastest at
their start (sin(pi u / 2)), so the skills part from the first frames; ``--mirrored`` makes
cover hand over mirrored in y, two skills of the same spread.

A MixtureIP with ``n_components=2`` is fitted on the pooled, unlabelled training
demonstrations (time-scaled to T, raw lengths given); the K that ``"auto"`` chooses on the same
demonstrations, and its held-out errors, are printed beside. Each test movement is observed for its
first f R raw frames (f = 5, 10, 20, 40%); recognised means the most likely component is the
one that holds most of that skill's training demonstrations. Both ``predict`` on the first
frames and a ``MixtureStream`` fed the same frames one by one are scored.

    PYTHONPATH=. python scripts/mixture_toy.py [--seed 0] [--noise 0.01]
"""

from __future__ import annotations

import argparse
import statistics
import warnings

import numpy as np
import torch

from eaip_torch import MixtureIP, MixtureStream
from eaip_torch._threads import one_thread
from eaip_torch.dmp import resample

T = 100
SKILLS = ("hand over", "cover")
FRACTIONS = (0.05, 0.10, 0.20, 0.40)


def _ease_out(u):
    """A reach that is fastest at its start: sin(pi u / 2)."""
    return np.sin(0.5 * np.pi * np.clip(u, 0.0, 1.0))


def movement(skill: int, rng, noise: float, length: int, mirrored: bool = False) -> np.ndarray:
    """One movement (length, 4): the hand's x, y and the robot's two DoFs. ``mirrored``: cover
    is hand over mirrored in y (the two skills then have the same spread)."""
    u = np.linspace(0.0, 1.0, length)
    w = _ease_out(u + rng.uniform(-0.1, 0.1) * np.sin(np.pi * u) / np.pi)
    x0, y0 = rng.normal(0.0, 0.01, 2)
    if skill == 0:  # hand over: forward and up; the robot meets the hand
        hx, hy = rng.uniform(0.75, 0.9), rng.uniform(0.25, 0.35)
        rx, ry = hx + 0.05, hy
    elif mirrored:
        hx, hy = rng.uniform(0.75, 0.9), -rng.uniform(0.25, 0.35)
        rx, ry = hx + 0.05, hy
    else:  # cover: forward and down over the object; the robot moves above it
        hx, hy = rng.uniform(0.55, 0.7), -rng.uniform(0.2, 0.3)
        rx, ry = hx, hy + 0.15
    out = np.stack(
        [
            x0 + (hx - x0) * w,
            y0 + (hy - y0) * w,
            1.0 + (rx - 1.0) * w,
            0.5 + (ry - 0.5) * w,
        ],
        -1,
    )
    out[:, :2] += rng.normal(0.0, noise, (length, 2))
    return out


def _demos(n_per_skill: int, rng, noise: float, mirrored: bool):
    raw, labels = [], []
    for skill in (0, 1):
        for _ in range(n_per_skill):
            length = round(rng.uniform(0.8, 1.25) * T)
            raw.append(torch.as_tensor(movement(skill, rng, noise, length, mirrored)))
            labels.append(skill)
    return raw, labels


def run(seed: int, noise: float, n_train: int, n_test: int, mirrored: bool = False) -> dict:
    rng = np.random.default_rng(seed)
    raw, labels = _demos(n_train, rng, noise, mirrored)
    train = torch.stack([resample(r, T) for r in raw])
    lengths = torch.tensor([len(r) for r in raw], dtype=torch.float64)
    mix = MixtureIP([0, 1], n_components=2).fit(train, lengths=lengths)
    auto = MixtureIP([0, 1]).fit(train, lengths=lengths)
    right = {}
    for skill in (0, 1):
        mine = {i for i, v in enumerate(labels) if v == skill}
        right[skill] = max(range(mix.n_fitted), key=lambda k: len(mine & set(mix.groups[k])))
    test, test_labels = _demos(n_test, rng, noise, mirrored)
    rows = []
    for movement_raw, skill in zip(test, test_labels, strict=True):
        stream = MixtureStream(mix)
        trace = [stream.observe(f).responsibilities for f in movement_raw[:, :2]]
        for f in FRACTIONS:
            n = max(3, round(f * len(movement_raw)))
            pred = mix.predict(movement_raw[:n, :2])
            k = right[skill]
            rows.append(
                {
                    "fraction": f,
                    "skill": skill,
                    "predict": int(pred.skill) == k,
                    "predict_r": float(pred.responsibilities[k]),
                    "stream": int(trace[n - 1].argmax()) == k,
                    "stream_r": float(trace[n - 1][k]),
                }
            )
    return {"rows": rows, "k": auto.n_fitted, "selection": auto.selection, "groups": mix.groups}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise", type=float, default=0.01, help="tracking noise (std)")
    ap.add_argument("--train", type=int, default=8, help="training demos per skill")
    ap.add_argument("--test", type=int, default=25, help="test movements per skill")
    ap.add_argument("--mirrored", action="store_true", help="cover = hand over mirrored in y")
    args = ap.parse_args(argv)
    with one_thread(), warnings.catch_warnings():
        # each component warns once of frames outside its own demonstrations' range: the
        # other skill's frames, which the mixture is there to tell apart
        warnings.simplefilter("ignore", UserWarning)
        out = run(args.seed, args.noise, args.train, args.test, args.mirrored)
    rows = out["rows"]
    n_test = len(rows) // len(FRACTIONS)
    print(
        f"{args.train} + {args.train} training demos, {n_test} test movements, T = {T}, "
        f"tracking noise {args.noise}, seed {args.seed}"
        f"{', mirrored' if args.mirrored else ''}; K = 2 scored; auto chose K = {out['k']}"
    )
    sel = out["selection"]
    errors = ", ".join(
        f"K = {k}: {v:.4f} (margin {sel['margins'][k]:.4f})" for k, v in sel["errors"].items()
    )
    print(f"auto's held-out errors of the rest (standardised RMS): {errors}")
    print("| observed | recognised (predict) | mean r | recognised (stream) | mean r |")
    print("|---|---|---|---|---|")
    for f in FRACTIONS:
        rs = [r for r in rows if r["fraction"] == f]
        p = sum(r["predict"] for r in rs)
        s = sum(r["stream"] for r in rs)
        print(
            f"| {f:.0%} | {p}/{len(rs)} = {p / len(rs):.1%} | "
            f"{statistics.mean(r['predict_r'] for r in rs):.3f} | {s}/{len(rs)} = "
            f"{s / len(rs):.1%} | {statistics.mean(r['stream_r'] for r in rs):.3f} |"
        )


if __name__ == "__main__":
    main()
