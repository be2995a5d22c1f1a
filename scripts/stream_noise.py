"""A stream's frame placements and errors under sensor noise, on the toy.

An IP on the partner's DoFs (x, y) is fitted on the toy's training demonstrations (raw lengths
given). Each of the 15 test movements is observed for its first 30% of raw frames, with
Gaussian noise of a given share of the training range added to every frame, and fed to a
``StreamingPredictor`` frame by frame. Printed per noise level: how often the end of the
open-end DTW match falls before the previous frame's (and by how much at most), the stream's
RMS error on the rest (the frames after the true t*) over the prior mean's, and the same
ratio for ``predict`` given the stream's final t*.

    PYTHONPATH=. python scripts/stream_noise.py [--seed 0]
"""

from __future__ import annotations

import argparse
import itertools
import math
import statistics
import warnings

import torch

import eaip_torch as ep
from eaip_torch.experiment import toy_experiment_data


def _rms(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm(dim=-1).square().mean().sqrt())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    warnings.simplefilter("ignore")
    data = toy_experiment_data(observe="full")
    tr, te = data.train, data.test
    spread = tr.demos.amax((0, 1)) - tr.demos.amin((0, 1))
    prior_mean = tr.demos.mean(0)
    m = ep.InteractionPrimitive(observed_dofs=[0, 1]).fit(tr.demos, lengths=tr.lengths)
    t_ref = m.length
    print("| noise | match ends falling back | largest fall | stream | predict at stream's t* |")
    print("|---|---|---|---|---|")
    for share in (0.0, 0.01, 0.03, 0.05):
        gen = torch.Generator().manual_seed(args.seed)
        back, fall, stream, batch = [], [], [], []
        for i, raw in enumerate(te.raw):
            n_raw = raw.shape[0]
            n = round(0.3 * n_raw)
            noise = torch.randn(n, raw.shape[1], generator=gen, dtype=raw.dtype)
            obs = raw[:n] + noise * share * spread
            t_true = 1 + (n - 1) * (t_ref - 1) / (n_raw - 1)
            rest = slice(math.floor(t_true), t_ref)
            truth = te.demos[i][rest]
            prior_err = _rms(prior_mean[rest], truth)
            sp = ep.StreamingPredictor(m)
            ends = []
            for frame in obs:
                sp.observe(frame)
                ends.append(int(sp.t_star) - 1)
            steps = [b - a for a, b in itertools.pairwise(ends[1:])]
            back.append(sum(s < 0 for s in steps) / len(steps))
            fall.append(-min(0, *steps))
            got = sp.predict()
            stream.append(_rms(got.mean[rest], truth) / prior_err)
            at = m.predict(obs, t_star=int(got.t_star))
            batch.append(_rms(at.mean[rest], truth) / prior_err)
        print(
            f"| {share:.0%} | {statistics.mean(back):.0%} | {max(fall)} | "
            f"{statistics.mean(stream):.2f} | {statistics.mean(batch):.2f} |"
        )


if __name__ == "__main__":
    main()
