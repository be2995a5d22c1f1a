"""The cost of a MixtureIP at Baxter size, K = 3, against a single model.

Three synthetic Baxter-size problems (`eaip_torch.bench.problems.synthetic_problem`, seeds 0,
1, 2: 15 demonstrations each, T = 300, 6 partner and 7 robot DoFs, e* of one value) are pooled
as three labelled skills; each component is an EaIP with 20 basis functions, as the benchmark's
single model, which is fitted on the first problem alone. Timed, one intra-op thread, median of
interleaved repetitions after a warm-up (and their minimum, which other load on the machine
does not inflate): one prediction from the first 50 frames of a test movement (``mean`` and
``std``; also with its responsibilities replaced by 1/3 each, so that the mixture's band forms
every component's), and one streaming frame (``observe`` and the responsibilities for the mixture;
``observe`` for a single model's stream).

    PYTHONPATH=. python scripts/mixture_timing.py [--reps 200]
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import torch

import eaip_torch as ep
from eaip_torch import MixtureIP, MixtureStream, StreamingPredictor
from eaip_torch._threads import one_thread
from eaip_torch.bench.problems import fit_model, synthetic_problem


def _interleaved(fns: dict, reps: int) -> dict:
    times = {k: [] for k in fns}
    for _ in range(reps):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    return {k: (statistics.median(v), min(v)) for k, v in times.items()}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=200)
    args = ap.parse_args(argv)
    with one_thread():
        probs = [synthetic_problem(seed=s) for s in (0, 1, 2)]
        n_h = probs[0]["n_human"]
        demos = torch.cat([torch.as_tensor(p["demos"]) for p in probs])
        env = torch.cat([torch.as_tensor(p["env"]) for p in probs])
        lengths = torch.cat([torch.as_tensor(p["lengths"]) for p in probs])
        skills = [i for i, p in enumerate(probs) for _ in range(p["demos"].shape[0])]
        t0 = time.perf_counter()
        mix = MixtureIP(list(range(n_h)), model="eaip", n_basis=20)
        mix.fit(demos, env, lengths, skills=skills)
        fit_mix = time.perf_counter() - t0
        t0 = time.perf_counter()
        single = fit_model(probs[0], torch, ep)
        fit_single = time.perf_counter() - t0
        obs = torch.as_tensor(probs[0]["test"][0, :50, :n_h])
        e = torch.as_tensor(probs[0]["test_env"][0])
        even = torch.full((3,), 1 / 3, dtype=torch.float64)

        def undecided():  # the same prediction, every component's band in the moments
            p = mix.predict(obs, e)
            return dataclasses.replace(p, responsibilities=even).std

        pred = _interleaved(
            {
                "single": lambda: single.predict(obs, e).std,
                "mixture": lambda: mix.predict(obs, e).std,
                "undecided": undecided,
            },
            args.reps,
        )
        frames = torch.as_tensor(probs[0]["test"][0, :, :n_h])
        ms, ss = MixtureStream(mix, env=e), StreamingPredictor(single, env=e)
        k = [0]

        def mix_frame():
            if k[0] % len(frames) == 0:
                ms.reset()
            ms.observe(frames[k[0] % len(frames)]).responsibilities  # noqa: B018
            k[0] += 1

        j = [0]

        def single_frame():
            if j[0] % len(frames) == 0:
                ss.reset()
            ss.observe(frames[j[0] % len(frames)])
            j[0] += 1

        frame = _interleaved({"single": single_frame, "mixture": mix_frame}, 3 * args.reps)
        right = int(mix.predict(obs, e).skill)
    print(
        f"fit: mixture K = 3 {fit_mix:.2f} s, single {fit_single:.2f} s; skill of test 0: {right}"
    )
    for i, stat in enumerate(("median", "minimum")):
        ratio = pred["mixture"][i] / pred["single"][i]
        print(
            f"predict (mean + std), {stat}: single {1e3 * pred['single'][i]:.3f} ms, mixture "
            f"K = 3 {1e3 * pred['mixture'][i]:.3f} ms ({ratio:.2f}x; target <= 3x); with "
            f"responsibilities 1/3 each {1e3 * pred['undecided'][i]:.3f} ms "
            f"({pred['undecided'][i] / pred['single'][i]:.2f}x)"
        )
        print(
            f"streaming frame, {stat}: single observe {1e3 * frame['single'][i]:.3f} ms, "
            f"mixture observe + responsibilities {1e3 * frame['mixture'][i]:.3f} ms "
            "(target <= 1 ms)"
        )


if __name__ == "__main__":
    main()
