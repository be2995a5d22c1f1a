"""Scaling: what fit and predict cost as the work grows, one thread.

Three sweeps around the Baxter-size problem (S = 15 demonstrations, T = 300 frames, T' = 50
observed, N = 13 DoFs of which 6 observed, M = 20, EaIP, default configuration):

* S in {15, 100, 1000, 10000};
* T in {300, 1000, 3000, 10000} with T' = 50, 200, 600, 2000 (the observed share fixed);
* N in {13, 50, 100} (6/13 of them observed).

Each point runs in a process of its own (one thread everywhere, so its peak RSS is its own):
fit time; warm predict (mean + std band, the same observation again: what a control loop
whose t* barely moves sees), mean and std over repetitions; cold predict (the kept tables
emptied before each call); and the process's peak RSS. ``python -m eaip_torch.bench
--scaling-only`` runs only this section.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .problems import THREAD_VARS, fit_model, synthetic_problem
from .reports import _atomic_write, _save

BASE = {"S": 15, "T": 300, "T_obs": 50, "N": 13}
SWEEPS = {
    "S": [{"S": s} for s in (15, 100, 1000, 10000)],
    "T": [{"T": t, "T_obs": o} for t, o in ((300, 50), (1000, 200), (3000, 600), (10000, 2000))],
    "N": [{"N": n} for n in (13, 50, 100)],
}
QUICK = {
    "S": [{"S": s} for s in (15, 100, 1000)],
    "T": [{"T": t, "T_obs": o} for t, o in ((300, 50), (1000, 200))],
    "N": [{"N": n} for n in (13, 50)],
}


def point(spec: dict, quick: bool) -> dict:
    """Measure one point (in this process, one thread)."""
    import torch

    import eaip_torch as ep

    torch.set_num_threads(1)
    p = {**BASE, **spec}
    n_human = round(p["N"] * 6 / 13)
    prob = synthetic_problem(
        s=p["S"], t=p["T"], n_human=n_human, n_robot=p["N"] - n_human, n_test=4, seed=0
    )
    t0 = time.perf_counter()
    model = fit_model(prob, torch, ep)
    fit_s = time.perf_counter() - t0
    obs = torch.as_tensor(prob["test"][0, : p["T_obs"], :n_human])
    env = torch.as_tensor(prob["test_env"][0])
    first = time.perf_counter()
    pred = model.predict(obs, env)
    _ = pred.std
    first = time.perf_counter() - first
    # repetitions: at least 3, about 2 s of work for each of warm and cold
    reps = max(3, min(50 if quick else 200, int(2.0 / max(first, 1e-4))))

    def run(clear: bool):
        ts = []
        for _ in range(reps):
            if clear:
                model.clear_cache()
            t1 = time.perf_counter()
            _ = model.predict(obs, env).std
            ts.append(time.perf_counter() - t1)
        return float(np.mean(ts)), float(np.std(ts))

    warm = run(False)
    cold = run(True)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return {
        **p,
        "rank": model.prior.rank,
        "t_star": int(pred.t_star),
        "fit_s": fit_s,
        "warm_mean_s": warm[0],
        "warm_std_s": warm[1],
        "cold_mean_s": cold[0],
        "cold_std_s": cold[1],
        "reps": reps,
        "peak_rss_bytes": peak,
    }


def point_main(spec_json: str, out_path: Path, quick: bool) -> None:
    _atomic_write(out_path, json.dumps(point(json.loads(spec_json), quick)))


def run(out: Path, quick: bool) -> dict:
    """Every point of the sweeps, each in a one-thread process of its own."""
    env = {**os.environ, **dict.fromkeys(THREAD_VARS, "1")}
    res = {}
    with tempfile.TemporaryDirectory() as tmp:
        for key, specs in (QUICK if quick else SWEEPS).items():
            rows = []
            for i, spec in enumerate(specs):
                f = Path(tmp) / f"{key}{i}.json"
                args = ["--worker", "scale", "--point", json.dumps(spec), "--worker-out", str(f)]
                args += ["--quick"] if quick else []
                proc = subprocess.run([sys.executable, "-m", "eaip_torch.bench", *args], env=env)
                if proc.returncode != 0:
                    rows.append({**BASE, **spec, "error": f"exit status {proc.returncode}"})
                    print(f"[scaling] {key} {spec}: FAILED ({proc.returncode})", flush=True)
                    continue
                row = json.loads(f.read_text())
                rows.append(row)
                print(
                    f"[scaling] {key} {spec}: fit {row['fit_s']:.3g} s, warm "
                    f"{row['warm_mean_s'] * 1e3:.3g} ± {row['warm_std_s'] * 1e3:.2g} ms, cold "
                    f"{row['cold_mean_s'] * 1e3:.3g} ± {row['cold_std_s'] * 1e3:.2g} ms, peak "
                    f"{row['peak_rss_bytes'] / 2**20:.0f} MiB (r = {row['rank']})",
                    flush=True,
                )
            res[key] = rows
    return res


def targets(res: dict) -> list[tuple[str, str, str, bool | None]]:
    """(target, wanted, measured, met) of the scaling targets, from warm predictions."""

    def at(key, **kw):
        for r in res.get(key, []):
            if "error" not in r and all(r[k] == v for k, v in kw.items()):
                return r
        return None

    out = []
    base = at("S", S=15)
    for key, kw, wanted, limit in (
        ("S", {"S": 10000}, "≤ 5× predict at S = 15", 5.0),
        ("T", {"T": 3000}, "≤ 20× predict at T = 300", 20.0),
        ("T", {"T": 10000}, "≤ 150× predict at T = 300", 150.0),
    ):
        r = at(key, **kw)
        b = base if key == "S" else at("T", T=300)
        label = ", ".join(f"{k} = {v}" for k, v in kw.items())
        if r is None or b is None:
            out.append((f"predict at {label}", wanted, "not measured", None))
            continue
        for which in ("warm", "cold"):
            ratio = r[f"{which}_mean_s"] / b[f"{which}_mean_s"]
            out.append(
                (
                    f"predict (mean + std) at {label} (T' = {r['T_obs']}), {which}",
                    wanted,
                    f"{r[f'{which}_mean_s'] * 1e3:.3g} ms = {ratio:.1f}×",
                    ratio <= limit,
                )
            )
    r = at("S", S=10000)
    out.append(
        (
            "fit at S = 10000",
            "≤ 30 s",
            "not measured" if r is None else f"{r['fit_s']:.2f} s",
            None if r is None else r["fit_s"] <= 30,
        )
    )
    rows = [r for v in res.values() for r in v if "error" not in r]
    if rows:
        peak = max(r["peak_rss_bytes"] for r in rows)
        out.append(
            ("peak memory across the grid", "≤ 4 GB", f"{peak / 2**30:.2f} GiB", peak <= 4 * 2**30)
        )
    return out


def markdown(res: dict, tg) -> str:
    lines = ["## Scaling (one thread)", ""]
    lines += ["| target | wanted | measured | met |", "|---|---|---|---|"]
    for a, b, c, d in tg:
        lines.append(f"| {a} | {b} | {c} | {'yes' if d else ('—' if d is None else 'NO')} |")
    for key, rows in res.items():
        lines += ["", f"### {key}", ""]
        lines += [
            "| S | T | T' | N | r | fit (s) | warm predict (ms) | cold predict (ms) "
            "| peak RSS (MiB) |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for r in rows:
            if "error" in r:
                lines.append(
                    f"| {r['S']} | {r['T']} | {r['T_obs']} | {r['N']} | failed: {r['error']} |"
                )
                continue
            lines.append(
                f"| {r['S']} | {r['T']} | {r['T_obs']} | {r['N']} | {r['rank']} | {r['fit_s']:.3g} "
                f"| {r['warm_mean_s'] * 1e3:.3g} ± {r['warm_std_s'] * 1e3:.2g} "
                f"| {r['cold_mean_s'] * 1e3:.3g} ± {r['cold_std_s'] * 1e3:.2g} "
                f"| {r['peak_rss_bytes'] / 2**20:.0f} |"
            )
    return "\n".join(lines) + "\n"


def plots(res: dict, out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    xs = {
        "S": ("S", "demonstrations S"),
        "T": ("T", "frames T (T' = T / 5 to T / 6)"),
        "N": ("N", "DoFs N"),
    }
    for key, rows in res.items():
        rows = [r for r in rows if "error" not in r]
        if len(rows) < 2:
            continue
        col, label = xs[key]
        x = [r[col] for r in rows]
        fig, ax = plt.subplots(figsize=(5.4, 3.8))
        for k, lab in (
            ("fit_s", "fit"),
            ("warm_mean_s", "predict + std, warm"),
            ("cold_mean_s", "predict + std, cold"),
        ):
            y = [r[k] for r in rows]
            err = [r.get(k.replace("mean", "std"), 0.0) for r in rows] if "mean" in k else None
            ax.errorbar(x, y, yerr=err, marker="o", label=lab, capsize=3)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(label)
        ax.set_ylabel("seconds")
        ax.set_title(f"scaling in {col} (one thread)")
        ax.legend(fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
        fig.tight_layout()
        written.append(_save(fig, out_dir / f"scaling_grid_{key}.png", plt))
    return written
