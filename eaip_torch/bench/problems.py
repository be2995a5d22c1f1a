"""Benchmark problems and timing helpers."""

from __future__ import annotations

import time

import numpy as np

THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


# --- problems ---------------------------------------------------------------------------------
def synthetic_problem(
    s=15, t=300, n_human=6, n_robot=7, n_test=8, raw_factor=1.5, seed=0
) -> dict[str, np.ndarray]:
    """Smooth demonstrations of a joint movement whose shape depends on an environment value.

    Each DoF is a sinusoid of a monotone, per-demo time warp w(u) with random amplitude and
    phase, plus a bump whose height scales with the environment value e (so e is informative
    and correlated with theta), plus an offset. Training demos are sampled at T frames; test
    movements at ``raw_factor`` x T frames (a slower partner), which is what is observed.
    """
    rng = np.random.default_rng(seed)
    n = n_human + n_robot
    freq = rng.uniform(0.4, 1.6, n)
    offset = rng.uniform(-1.0, 1.0, n)
    gain = rng.uniform(0.5, 1.5, n)

    def sample(length, e):
        u = np.linspace(0.0, 1.0, length)
        warp = u + rng.uniform(-0.12, 0.12) * np.sin(np.pi * u) / np.pi
        amp = rng.normal(1.0, 0.1, n)
        ph = rng.normal(0.0, 0.15, n)
        bump = np.exp(-(((warp - 0.55) / 0.2) ** 2))
        return (
            amp * np.sin(np.pi * freq * warp[:, None] + ph)
            + gain * (e - 0.85) * 4.0 * bump[:, None]
            + offset
        )

    env = rng.uniform(0.75, 0.95, s)
    demos = np.stack([sample(t, e) for e in env])
    test_env = rng.uniform(0.75, 0.95, n_test)
    raw = round(raw_factor * t)
    test = np.stack([sample(raw, e) for e in test_env])
    return {
        "demos": demos,
        "env": env[:, None],
        "test": test,
        "test_env": test_env[:, None],
        "lengths": np.full(s, raw),
        "n_human": n_human,
    }


def fit_model(prob, torch, ep, n_basis=20, cls=None, **kw):
    cls = cls or ep.EnvironmentAdaptiveIP
    m = cls(list(range(prob["n_human"])), n_basis=n_basis, **kw)
    return m.fit(
        torch.as_tensor(prob["demos"]),
        torch.as_tensor(prob["env"]),
        lengths=torch.as_tensor(prob["lengths"]),
    )


# --- timing -------------------------------------------------------------------------------
def timed(fn, reps, warmup=3, sync=None):
    """Median, 10th and 90th percentile wall time in seconds of ``fn()``."""
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(reps):
        if sync:
            sync()
        t0 = time.perf_counter()
        fn()
        if sync:
            sync()
        ts.append(time.perf_counter() - t0)
    ts = np.asarray(ts)
    return {
        "median_s": float(np.median(ts)),
        "p10_s": float(np.percentile(ts, 10)),
        "p90_s": float(np.percentile(ts, 90)),
        "reps": reps,
    }


def interleaved(fns: dict, reps, warmup=3, rotate=False):
    """Time several functions round-robin, so load drift on a shared machine hits all alike.
    ``rotate``: start each round at the next function, so that what the previous call left in
    the caches is not always paid by the same one."""
    names = list(fns)
    for f in fns.values():
        for _ in range(warmup):
            f()
    ts = {k: [] for k in names}
    for i in range(reps):
        for j in range(len(names)):
            k = names[(i + j) % len(names)] if rotate else names[j]
            t0 = time.perf_counter()
            fns[k]()
            ts[k].append(time.perf_counter() - t0)
    return {
        k: {
            "median_s": float(np.median(v)),
            "p10_s": float(np.percentile(v, 10)),
            "p90_s": float(np.percentile(v, 90)),
            "reps": reps,
        }
        for k, v in ts.items()
    }


class Checks:
    """Fast path vs slow exact path; any failure makes the run fail."""

    def __init__(self):
        self.rows = []

    def add(self, name, diff, tol, note=""):
        diff = float(diff)
        ok = bool(np.isfinite(diff) and diff <= tol)
        self.rows.append({"check": name, "max_abs_diff": diff, "tol": tol, "ok": ok, "note": note})
        print(f"  check {'ok  ' if ok else 'FAIL'} {name}: max abs diff {diff:.3g} (tol {tol:g})")

    def equal(self, name, a, b, note=""):
        ok = bool(a == b)
        self.rows.append(
            {
                "check": name,
                "max_abs_diff": 0.0 if ok else float("nan"),
                "tol": 0.0,
                "ok": ok,
                "note": note or f"{a} vs {b}",
            }
        )
        print(f"  check {'ok  ' if ok else 'FAIL'} {name}: {a} vs {b}")


def run_section(doc: str, measure, print_figures, reps: tuple[int, int], argv=None) -> int:
    """The command line of a benchmark section run alone: fit the Baxter-size model of
    `synthetic_problem` (one thread), ``measure(model, prob, reps)`` with reps[0] under
    ``--quick`` and reps[1] otherwise, ``print_figures`` of the result, and with ``--json``
    the figures into that file."""
    import argparse
    import json

    import torch

    import eaip_torch as ep

    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    ap.add_argument("--json", help="also write the figures to this file")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    prob = synthetic_problem()
    model = fit_model(prob, torch, ep)
    print(
        f"Baxter size: N={model.n_dofs} ({prob['n_human']} observed), T={model.length}, "
        f"r={model.prior.rank}; torch {torch.__version__}, {torch.get_num_threads()} thread"
    )
    res = measure(model, prob, reps[0] if args.quick else reps[1])
    print_figures(res)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
    return 0
