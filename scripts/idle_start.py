"""What an idle start costs ``predict``: a partner who waits before moving.

Toy: an IP on the partner's DoFs (x, y) fitted on the toy's training demonstrations (raw
lengths given); each of the 15 test movements observed for its first 30% of raw frames.
LASA: for each of the 30 shapes at its real timing (100 Hz), an IP fitted on demonstrations
1-6 (time-scaled to T = 250, raw lengths given); demonstration 7 observed for its first 40%.

Before the movement's frames come k frames of the partner waiting at its first frame
(k = 0, 20, 60), and every frame carries Gaussian jitter of a share of the training range
(0, 1, 3%). Printed: the mean RMS error on the rest (the frames after the true t*) over the
prior mean's, and the mean |t* - true t*| in reference frames, for ``predict`` and for the
same frames all spread evenly over 1 ... t* (``eaip_torch.engine.predict``, which does not
look for an idle start).

    PYTHONPATH=. python scripts/idle_start.py [--seed 0] [--shapes 30]
"""

from __future__ import annotations

import argparse
import math
import statistics
import warnings

import torch

import eaip_torch as ep
from eaip_torch import engine
from eaip_torch.data.lasa import load_shape, shape_names
from eaip_torch.dmp import resample
from eaip_torch.experiment import toy_experiment_data

WAITS = (0, 20, 60)
JITTERS = (0.0, 0.01, 0.03)


def _rms(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm(dim=-1).square().mean().sqrt())


def _cases(shapes: int):
    """(group, model, prior mean, range, raw held-out frames, its time-scaled truth, share)."""
    data = toy_experiment_data(observe="full")
    tr, te = data.train, data.test
    m = ep.InteractionPrimitive(observed_dofs=[0, 1]).fit(tr.demos, lengths=tr.lengths)
    spread = tr.demos.amax((0, 1)) - tr.demos.amin((0, 1))
    for raw, truth in zip(te.raw, te.demos, strict=True):
        yield "toy", m, tr.demos.mean(0), spread, raw, truth, 0.3
    for name in shape_names()[:shapes]:
        shape = load_shape(name, rate_hz=100)
        train_raw = [shape.raw[j] for j in range(6)]
        train = torch.stack([resample(r, 250) for r in train_raw])
        lengths = torch.tensor([len(r) for r in train_raw], dtype=torch.float64)
        m = ep.InteractionPrimitive(observed_dofs=[0, 1]).fit(train, lengths=lengths)
        spread = train.amax((0, 1)) - train.amin((0, 1))
        truth = resample(shape.raw[6], 250)
        yield "LASA", m, train.mean(0), spread, shape.raw[6], truth, 0.4


def _evenly(m, obs: torch.Tensor) -> tuple[torch.Tensor, int]:
    """The mean (T, N) and t* of ``obs`` with every frame spread evenly over 1 ... t*."""
    z = m.standardise_observed(obs)[0].reshape(1, obs.shape[0], -1)
    _, _, mean, pe, _, _ = engine.predict(m.prior, z)
    return mean[0], int(pe.t_star[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--shapes", type=int, default=30, help="LASA shapes (in order)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    warnings.simplefilter("ignore")
    rows: dict = {}
    gen = torch.Generator().manual_seed(args.seed)
    for group, m, prior_mean, spread, raw, truth, share in _cases(args.shapes):
        t_ref = m.length
        n_raw = raw.shape[0]
        n = max(3, round(share * n_raw))
        t_true = 1 + (n - 1) * (t_ref - 1) / (n_raw - 1)
        rest = slice(math.floor(t_true), t_ref)
        prior_err = _rms(prior_mean[rest], truth[rest])
        for jitter in JITTERS:
            for wait in WAITS:
                obs = torch.cat([raw[:1].expand(wait, -1), raw[:n]])
                noise = torch.randn(obs.shape, generator=gen, dtype=obs.dtype)
                obs = obs + noise * jitter * spread
                got = m.predict(obs)
                even_mean, even_t = _evenly(m, obs)
                row = rows.setdefault((group, jitter, wait), ([], [], [], []))
                row[0].append(_rms(got.mean[rest], truth[rest]) / prior_err)
                row[1].append(abs(int(got.t_star) - t_true))
                row[2].append(_rms(even_mean[rest], truth[rest]) / prior_err)
                row[3].append(abs(even_t - t_true))
    err = "\\|t* error\\|"
    print(f"| data | jitter | waiting frames | predict | {err} | spread evenly | {err} |")
    print("|---|---|---|---|---|---|---|")
    for (group, jitter, wait), (err, dt, even_err, even_dt) in rows.items():
        print(
            f"| {group} | {jitter:.0%} | {wait} | {statistics.mean(err):.3f} | "
            f"{statistics.mean(dt):.1f} | {statistics.mean(even_err):.3f} | "
            f"{statistics.mean(even_dt):.1f} |"
        )


if __name__ == "__main__":
    main()
