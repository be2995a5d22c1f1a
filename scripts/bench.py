"""Real-time benchmark of eaip_torch against literal and third-party peers (issue 6).

    python scripts/bench.py            # full run (several minutes on a 2-core CPU)
    python scripts/bench.py --quick    # every section, small sweeps: under a minute

Writes outputs/bench/bench.json, outputs/bench/bench.md and the scaling plots
outputs/bench/*.png (each written atomically), and prints where they are.

What is measured (medians of repeated runs, wall clock):

* Problem sizes. Toy: 2 DoFs, T=500, M=20, S=30 (the paper's Section IV data). Baxter-size: 6
  human + 7 robot DoFs, M=20, S=15, T=300, 50 observed frames, on synthetic smooth demos whose
  environment value shapes the movement. Sweeps over the observed length, S, M and the DoFs.
* Stages and end to end: DTW phase (eq 5), its likelihood refinement (``phase_refine``, the
  default), the posterior (eqs 9-14, 17-19), the full-horizon rollout mean + std band, and
  ``model.predict(observed, env).std`` end to end. The default configuration is what a user
  gets; ``phase_refine=0`` is reported as a labelled fast mode. Predictions keep what depends
  on (T', t*) alone between calls (``model.clear_cache``): the headline is the steady state
  of a controller (tables warm), reported beside partners at six speeds cycled (t* changing
  every call) and a cold start (tables emptied before every call).
* Streaming (:class:`eaip_torch.streaming.StreamingPredictor`): per-frame update and predict,
  state size and time per frame after 10 ... 10^4 frames.
* Batched throughput for B = 1 ... 4096 observations; on a GPU as well when there is one.
* Peers, in the same run, every figure a ratio against them: (a) a literal numpy
  implementation of eqs 11-14 that inverts A explicitly (written below), and a literal
  pipeline built on it; (b) dtaidistance's C DTW on the same feature sequences; (c)
  movement_primitives' DMP rollout (7 DoFs x 500 steps). A peer that cannot be imported is
  reported as missing.
* Correctness alongside speed: each fast path against a slow exact one (max abs diff). A
  failed check makes the exit status non-zero.

Single-threaded figures come from a worker process started with one thread everywhere
(torch, OpenMP and the BLAS of numpy); default-thread figures from a worker with the
machine's defaults. A third process measures the peak RSS of the Baxter-size benchmark alone.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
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


def interleaved(fns: dict, reps, warmup=3):
    """Time several functions round-robin, so load drift on a shared machine hits all alike."""
    for f in fns.values():
        for _ in range(warmup):
            f()
    ts = {k: [] for k in fns}
    for _ in range(reps):
        for k, f in fns.items():
            t0 = time.perf_counter()
            f()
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


# --- peer (a): the paper's formulas, literally, in numpy -------------------------------------
def literal_condition(mu, sigma, omega, f_star, noise):
    """Eqs 13-14 as written: A = noise + Omega Sigma Omega^T, inverted explicitly."""
    a = np.diag(noise) + omega @ sigma @ omega.T  # eq 13 / eq 19
    a_inv = np.linalg.inv(a)
    k = sigma @ omega.T @ a_inv
    mean = mu + k @ (f_star - omega @ mu)  # eq 14
    cov = sigma - k @ omega @ sigma
    return mean, cov


def literal_position_omega(r_op, p0, p1, z, idx, od, v0, p, d):
    """Position-space Omega: frame k of DoF od[j] observes the rollout operator's row at the
    fractional reference index idx[k] (the position analogue of eq 12's block diagonal)."""
    t = r_op.shape[0]
    n_obs, n = z.shape
    omega = np.zeros((n_obs * n, d))
    y = np.zeros(n_obs * n)
    for k in range(n_obs):
        lo = min(int(np.floor(idx[k])), t - 2)
        fr = idx[k] - lo
        row = r_op[lo] * (1 - fr) + r_op[lo + 1] * fr
        q0 = p0[lo] * (1 - fr) + p0[lo + 1] * fr
        q1 = p1[lo] * (1 - fr) + p1[lo + 1] * fr
        for j, dof in enumerate(od):
            omega[k * n + j, dof * p : (dof + 1) * p] = row
            y[k * n + j] = z[k, j] - q0 * z[0, j] - q1 * v0[j]
    return omega, y


def literal_forcing_omega(phi_t, fstar, idx, od, p, d):
    """Eq 12: block-diagonal Phi~ = [phi(x_t)^T, alpha_y beta_y] rows at the observed phases."""
    t = phi_t.shape[0]
    n_obs, n = fstar.shape
    omega = np.zeros((n_obs * n, d))
    for k in range(n_obs):
        lo = min(int(np.floor(idx[k])), t - 2)
        fr = idx[k] - lo
        row = phi_t[lo] * (1 - fr) + phi_t[lo + 1] * fr
        for j, dof in enumerate(od):
            omega[k * n + j, dof * p : (dof + 1) * p] = row
    return omega, fstar.reshape(-1)


def literal_forcing_targets(z, ds, dmp, window):
    """Eq 11 from the observation's first and second derivatives (the model's own
    Savitzky-Golay stencils, so both sides differentiate alike)."""
    from eaip_torch.dmp import _savgol_matrices, default_savgol_window

    n = z.shape[0]
    w = default_savgol_window(n) if window is None else window
    w = min(w, n if n % 2 else n - 1)
    d1, d2 = _savgol_matrices(n, w, min(3, w - 1))
    yd, ydd = (d1 @ z) / ds, (d2 @ z) / ds**2
    a, b, tau = dmp.alpha_y, dmp.beta_y, dmp.tau
    return ydd / tau**2 + a * b * z + a * yd / tau


def literal_pipeline(model, obs_np, env_np, lit, dtw_ndim):
    """The paper's prediction written out in numpy: DTW phase (dtaidistance's C matrix, the
    same normalised open-end choice), eq 14 with an explicit inverse, and the robot's rollout
    with its std band from the full posterior covariance."""
    od = lit["od"]
    z = (obs_np - lit["loc"][od]) / lit["scale"][od]
    fo = z - z[:1]
    _, paths = dtw_ndim.warping_paths(fo, lit["ref_feat"], use_c=True)
    row = paths[-1, 1:] ** 2
    j = np.arange(1, lit["t"] + 1)
    t_star = int(np.argmin(row / (z.shape[0] + j))) + 1
    idx = np.arange(z.shape[0]) * (t_star - 1) / (z.shape[0] - 1)
    omega, y = literal_position_omega(
        lit["r_op"], lit["p0"], lit["p1"], z, idx, od, lit["v0"], lit["p"], lit["d"]
    )
    ez = (env_np - lit["env_loc"]) / lit["env_scale"]
    omega = np.vstack([omega, lit["w_env"]])
    y = np.concatenate([y, ez - lit["b_env"]])
    noise = np.concatenate([np.full(len(y) - len(ez), lit["noise"]), lit["noise_env"]])
    mean, cov = literal_condition(lit["mu"], lit["sigma"], omega, y, noise)
    out_m, out_s = [], []
    y0 = lit["start"].copy()
    y0[od] = z[0]
    for dof in lit["robot"]:
        blk = slice(dof * lit["p"], (dof + 1) * lit["p"])
        traj = lit["r_full"] @ mean[blk] + lit["p0"] * y0[dof] + lit["p1"] * lit["v0_all"][dof]
        var = np.einsum("tm,mk,tk->t", lit["r_full"], cov[blk, blk], lit["r_full"])
        out_m.append(traj * lit["scale"][dof] + lit["loc"][dof])
        out_s.append(np.sqrt(var + lit["noise"]) * lit["scale"][dof])
    return t_star, np.stack(out_m, 1), np.stack(out_s, 1)


def literal_tables(model):
    """The dense prior and operators the literal code works with, in numpy."""
    od = list(model.observed_dofs)
    p = model.dmp.n_params
    p0, p1, r_op = (x.numpy() for x in model.dmp.rollout_operator(model.length))
    f = model.theta_factor.numpy()
    lik = model.env_likelihood
    start = model.start_mean.numpy()
    return {
        "od": od,
        "robot": [i for i in range(model.n_dofs) if i not in od],
        "p": p,
        "d": model.theta_mean.numel(),
        "t": model.length,
        "mu": model.theta_mean.numpy(),
        "sigma": f @ f.T,
        "r_op": r_op,
        "r_full": r_op,
        "p0": p0,
        "p1": p1,
        "v0": model.start_vel_mean.numpy()[od],
        "v0_all": model.start_vel_mean.numpy(),
        "loc": model.loc.numpy(),
        "scale": model.scale.numpy(),
        "ref_feat": (model.reference[:, od] - model.reference[:1, od]).numpy(),
        "env_loc": model.env_loc.numpy(),
        "env_scale": model.env_scale.numpy(),
        "w_env": lik.weight.numpy(),
        "b_env": lik.bias.numpy(),
        "noise": model.noise_var,
        "noise_env": lik.noise_var.numpy(),
        "start": start,
    }


# --- slow exact references for the checks ----------------------------------------------------
def dense_observation(torch, model, z, idx):
    """H (m, d) and y (m,) of the position-space observation, built from the DMP operator."""
    od = list(model.observed_dofs)
    p, d, t = model.dmp.n_params, model.theta_mean.numel(), model.length
    p0, p1, r_op = model.dmp.rollout_operator(t)
    lo = idx.floor().long().clamp(max=t - 2)
    fr = (idx - lo).unsqueeze(-1)
    rows = r_op[lo] * (1 - fr) + r_op[lo + 1] * fr
    q0 = p0[lo] * (1 - fr[:, 0]) + p0[lo + 1] * fr[:, 0]
    q1 = p1[lo] * (1 - fr[:, 0]) + p1[lo + 1] * fr[:, 0]
    h = torch.zeros(z.shape[0], len(od), d, dtype=torch.float64)
    for j, dof in enumerate(od):
        h[:, j, dof * p : (dof + 1) * p] = rows
    y = z - q0[:, None] * z[0] - q1[:, None] * model.start_vel_mean[od]
    return h.reshape(-1, d), y.reshape(-1)


def dense_posterior(torch, ep, model, z, idx, env):
    h, y = dense_observation(torch, model, z, idx)
    noise = torch.full((y.shape[0],), model.noise_var, dtype=torch.float64)
    if env is not None:
        lik = model.env_likelihood
        h = torch.cat([h, lik.weight])
        y = torch.cat([y, (env - model.env_loc) / model.env_scale - lik.bias])
        noise = torch.cat([noise, lik.noise_var])
    cov = model.theta_factor @ model.theta_factor.T
    return ep.condition_gaussian(model.theta_mean, cov, h, y, noise), (h, y, noise)


def slow_refined_t_star(torch, model, z, env, t_dtw):
    """phase_refine by brute force: each candidate's evidence from the dense N(y; H mu,
    H Sigma H^T + R), with torch.distributions, one candidate at a time."""
    grid = torch.linspace(
        1 - model.phase_refine, 1 + model.phase_refine, model.phase_candidates, dtype=z.dtype
    )
    cands = (t_dtw * grid).round().clamp(2, model.length)
    cov = model.theta_factor @ model.theta_factor.T
    best, best_ll = None, -math.inf
    for c in cands.tolist():
        idx = torch.arange(z.shape[0], dtype=z.dtype) * (c - 1) / (z.shape[0] - 1)
        h, y = dense_observation(torch, model, z, idx)
        noise = torch.full((y.shape[0],), model.noise_var, dtype=torch.float64)
        if env is not None:
            lik = model.env_likelihood
            h = torch.cat([h, lik.weight])
            y = torch.cat([y, (env - model.env_loc) / model.env_scale - lik.bias])
            noise = torch.cat([noise, lik.noise_var])
        a = h @ cov @ h.T + torch.diag(noise)
        mvn = torch.distributions.MultivariateNormal(h @ model.theta_mean, covariance_matrix=a)
        ll = float(mvn.log_prob(y))
        if ll > best_ll:
            best, best_ll = int(c), ll
    return best


# --- the worker: every measurement in one thread setting -------------------------------------
def worker(mode: str, quick: bool, out_path: Path) -> None:
    import torch

    import eaip_torch as ep
    from eaip_torch.data.toy import make_toy_data
    from eaip_torch.phase import COMPILED, _dtw_last_row, _dtw_last_row_of, _sq_dist
    from eaip_torch.streaming import StreamingPredictor

    if mode == "single":
        torch.set_num_threads(1)
    threads = torch.get_num_threads()
    print(f"[{mode}] torch {torch.__version__}, {threads} thread(s), quick={quick}", flush=True)
    t_start = [time.perf_counter(), None]

    def _section(name):
        now = time.perf_counter()
        if t_start[1]:
            print(f"[{mode}] {t_start[1]}: {now - t_start[0]:.1f} s", flush=True)
        t_start[0], t_start[1] = now, name

    reps = (15 if mode == "single" else 5) if quick else 100
    res = {"mode": mode, "threads": threads, "peers": {}, "checks": []}
    checks = Checks()
    peers = {}
    for name in ("dtaidistance", "movement_primitives", "pytransform3d"):
        try:
            peers[name] = __import__(name)
            res["peers"][name] = getattr(peers[name], "__version__", "installed")
        except Exception as err:  # any import failure: report it, measure the rest
            res["peers"][name] = f"missing ({type(err).__name__}: {err})"
    dtw_ndim = None
    if "dtaidistance" in peers:
        from dtaidistance import dtw_ndim

        if not dtw_ndim.dtw.try_import_c(verbose=False):
            res["peers"]["dtaidistance"] += " (C library missing: pure Python)"

    _section("Baxter-size headline")
    # --- Baxter-size headline ----------------------------------------------------------------
    prob = synthetic_problem()
    model = fit_model(prob, torch, ep)
    fast = fit_model(prob, torch, ep, phase_refine=0.0)
    # predictions keep what depends on (T', t*) alone (model.clear_cache): ``cold`` times
    # every call with those tables emptied first, on its own model so as not to empty
    # ``model``'s between interleaved calls
    cold = fit_model(prob, torch, ep)
    od = list(range(prob["n_human"]))
    obs = torch.as_tensor(prob["test"][0, :50, : prob["n_human"]])
    env = torch.as_tensor(prob["test_env"][0])
    z = ((obs - model.loc[od]) / model.scale[od])[None]
    extra = model._env_rows(env, 1)
    pe = model._estimate_phase(z, extra)
    ref = model.reference[:, od]
    # a second of work first, so that the clock and caches have settled before anything is timed
    t_warm = time.perf_counter()
    while time.perf_counter() - t_warm < 1.0:
        _ = model.predict(obs, env).std

    def stage_posterior():
        rows, resid, noise = model._rows_at(z, pe.t_star)
        er, eres, en = extra
        return ep.condition_latent(
            torch.cat([rows, er], 1), torch.cat([resid, eres], 1), torch.cat([noise, en])
        )

    z_mean, chol = stage_posterior()
    y0 = model._start_positions(z[:, 0])

    def stage_rollout():
        mean = model._mean_trajectory(y0, z_mean)
        pred = ep.Prediction(mean[0], pe.phase[0], pe.t_star[0], model, z_mean, chol, True)
        return mean, pred.std

    # partners at six speeds (0.6x ... 2x the demonstrations' duration; the training demos
    # are the same, only the test movements differ): the first 50 frames of 48 movements,
    # whose t* spread over the movement, cycled
    speeds = (0.6, 0.8, 1.0, 1.25, 1.5, 2.0)
    movers = [synthetic_problem(raw_factor=f) for f in speeds]
    assert all(np.array_equal(p["demos"], prob["demos"]) for p in movers)
    mixed_obs = torch.cat([torch.as_tensor(p["test"][:, :50, : p["n_human"]]) for p in movers])
    mixed_env = torch.cat([torch.as_tensor(p["test_env"]) for p in movers])
    mixed = list(zip(mixed_obs, mixed_env, strict=True))
    for o, e in mixed:  # one pass first: the steady state of a controller that has seen them
        _ = model.predict(o, e).std
    varied = itertools.cycle(mixed)
    phase_kw = dict(
        alpha_x=model.dmp.alpha_x,
        tau=model.dmp.tau,
        features=model.phase_features,
        normalize=model.phase_normalize,
        rate=float(model.rate),
        rate_weight=model.phase_rate_weight,
    )
    stages = interleaved(
        {
            "phase_dtw": lambda: ep.estimate_phase(z, ref, **phase_kw),
            "phase_dtw_plus_refine": lambda: model._estimate_phase(z, extra),
            "posterior": stage_posterior,
            "rollout_mean_std": stage_rollout,
            "end_to_end_default": lambda: model.predict(obs, env).std,
            "end_to_end_fast_refine0": lambda: fast.predict(obs, env).std,
            "end_to_end_default_mean_only": lambda: model.predict(obs, env),
            "end_to_end_default_cold_tables": lambda: (
                cold.clear_cache(),
                cold.predict(obs, env).std,
            ),
            "end_to_end_default_varied": lambda: model.predict(*next(varied)).std,
        },
        reps * 2,
    )
    res["baxter_stages"] = stages
    # the one-off cost of forming every table for 50-frame windows before a loop starts
    cold.clear_cache()
    t0 = time.perf_counter()
    cold.prepare(50)
    res["prepare_50_frames_s"] = time.perf_counter() - t0
    cold.clear_cache()
    print(
        f"[{mode}] Baxter end to end (default) "
        f"{stages['end_to_end_default']['median_s'] * 1e3:.3f} ms, fast mode "
        f"{stages['end_to_end_fast_refine0']['median_s'] * 1e3:.3f} ms",
        flush=True,
    )

    # correctness of the fast prediction path against slow exact ones
    pred = model.predict(obs, env)
    zs = z[0]
    idx = torch.arange(50, dtype=torch.float64) * (int(pred.t_star) - 1) / 49
    dense, _ = dense_posterior(torch, ep, model, zs, idx, env)
    s = model._theta_scale
    post = pred.posterior
    checks.add(
        "predict posterior mean vs dense eq 14 (Cholesky, condition_gaussian)",
        (post.mean - (dense.mean * s + model._theta_shift)).abs().max()
        / (dense.mean * s).abs().max(),
        1e-9,
        "relative to max |theta|",
    )
    dcov = dense.covariance * s[:, None] * s[None, :]
    checks.add(
        "predict posterior covariance vs dense eq 14",
        (post.covariance_matrix - dcov).abs().max() / dcov.abs().max(),
        1e-8,
        "relative to max |Sigma|",
    )
    v0 = model.start_vel_mean * model.scale
    y0_full = model._start_positions(z[:, 0])[0] * model.scale + model.loc
    roll = model.dmp.rollout(pred.theta, y0_full, v0, length=model.length)
    checks.add(
        "predicted mean vs DMP.rollout of the posterior mean theta",
        (roll - pred.mean).abs().max(),
        1e-8 * float(pred.mean.abs().max()),
    )
    _, _, r_op = model.dmp.rollout_operator(model.length)
    p = model.dmp.n_params
    var = torch.stack(
        [
            torch.einsum(
                "tm,mk,tk->t",
                r_op,
                dense.covariance[i * p : (i + 1) * p, i * p : (i + 1) * p],
                r_op,
            )
            for i in range(model.n_dofs)
        ],
        -1,
    )
    std_dense = (var + model.noise_var).sqrt() * model.scale
    checks.add("std band vs dense R Sigma R^T", (pred.std - std_dense).abs().max(), 1e-8)
    pe_fast = fast._estimate_phase(z, None)
    checks.equal(
        "DTW t* of the model == public estimate_phase",
        int(pe_fast.t_star),
        int(ep.estimate_phase(z, ref, **phase_kw).t_star),
    )
    checks.equal(
        "refined t* (default) == brute-force dense evidence over candidates",
        int(pred.t_star),
        slow_refined_t_star(torch, model, zs, env, int(pe_fast.t_star)),
    )

    _section("peer (a): literal numpy eqs 11-14")
    # --- peer (a): literal numpy eqs 11-14 ----------------------------------------------------
    lit = literal_tables(model)
    res["literal"] = {}
    for n_obs in (50, 200):
        o = torch.as_tensor(prob["test"][1, :n_obs, : prob["n_human"]])
        zz = ((o - model.loc[od]) / model.scale[od])[None]
        t_star = torch.tensor([min(model.length, round(1 + (n_obs - 1) * 300 / 449))])
        idx = torch.arange(n_obs, dtype=torch.float64) * (int(t_star) - 1) / (n_obs - 1)
        zn, idxn, en = zz[0].numpy(), idx.numpy(), env.numpy()

        def lit_pos(zn=zn, idxn=idxn, en=en):
            omega, y = literal_position_omega(
                lit["r_op"], lit["p0"], lit["p1"], zn, idxn, od, lit["v0"], lit["p"], lit["d"]
            )
            omega = np.vstack([omega, lit["w_env"]])
            ez = (en - lit["env_loc"]) / lit["env_scale"]
            y = np.concatenate([y, ez - lit["b_env"]])
            nz = np.concatenate([np.full(len(y) - len(ez), lit["noise"]), lit["noise_env"]])
            return literal_condition(lit["mu"], lit["sigma"], omega, y, nz)

        def ours_pos(zz=zz, t_star=t_star):
            rows, resid, noise = model._rows_at(zz, t_star)
            er, eres, enz = model._env_rows(env, 1)
            zm, ch = ep.condition_latent(
                torch.cat([rows, er], 1), torch.cat([resid, eres], 1), torch.cat([noise, enz])
            )
            return model.theta_mean + zm @ model.theta_factor.T, ch

        # timed apart: the literal's 10 MB matrices would leave our call a cold cache
        tt = {
            "literal": timed(lit_pos, max(5, reps // 5), warmup=2),
            "ours": timed(ours_pos, reps, warmup=5),
        }
        lm, lc = lit_pos()
        om, ch = ours_pos()
        fac = model.theta_factor @ ep.gaussian.latent_factor(ch)[0]
        scale_m, scale_c = np.abs(lm).max(), np.abs(lc).max()
        checks.add(
            f"posterior mean, ours vs literal inverse (position, {n_obs} frames)",
            np.abs(om[0].numpy() - lm).max() / scale_m,
            1e-7,
            "relative",
        )
        checks.add(
            f"posterior cov, ours vs literal inverse (position, {n_obs} frames)",
            np.abs((fac @ fac.T).numpy() - lc).max() / scale_c,
            1e-7,
            "relative",
        )
        res["literal"][f"position_{n_obs}"] = {
            **tt,
            "speedup": tt["literal"]["median_s"] / tt["ours"]["median_s"],
            "rows": n_obs * len(od) + 1,
        }
    full = mode == "single" or not quick  # the default-thread quick run skips these sections
    if full:
        # the paper's own observation model: forcing space, eqs 11-12
        frc = fit_model(prob, torch, ep, obs_space="forcing", phase_refine=0.0)
        n_obs = 200
        o = torch.as_tensor(prob["test"][1, :n_obs, : prob["n_human"]])
        zz = ((o - frc.loc[od]) / frc.scale[od])[None]
        t_star = torch.tensor([min(frc.length, round(1 + (n_obs - 1) * 300 / 449))])
        phi_t = frc.dmp.basis_tilde(frc.dmp.canonical(frc.dmp.time_grid(frc.length))).numpy()
        litf = literal_tables(frc)
        span = float(t_star) - 1
        ds = span / ((n_obs - 1) * (frc.length - 1))
        idxn = np.arange(n_obs) * span / (n_obs - 1)
        fs = frc.forcing_scale.numpy()

        def lit_frc():
            fstar = literal_forcing_targets(zz[0].numpy(), ds, frc.dmp, frc.dmp.savgol_window)
            omega, y = literal_forcing_omega(phi_t, fstar, idxn, od, litf["p"], litf["d"])
            omega = np.vstack([omega, litf["w_env"]])
            ez = (env.numpy() - litf["env_loc"]) / litf["env_scale"]
            y = np.concatenate([y, ez - litf["b_env"]])
            nz = np.concatenate([np.tile(frc.noise_var * fs[od] ** 2, n_obs), litf["noise_env"]])
            return literal_condition(litf["mu"], litf["sigma"], omega, y, nz)

        def ours_frc():
            rows, resid, noise = frc._rows_at(zz, t_star)
            er, eres, enz = frc._env_rows(env, 1)
            zm, ch = ep.condition_latent(
                torch.cat([rows, er], 1), torch.cat([resid, eres], 1), torch.cat([noise, enz])
            )
            return frc.theta_mean + zm @ frc.theta_factor.T, ch

        tt = {
            "literal": timed(lit_frc, max(5, reps // 5), warmup=2),
            "ours": timed(ours_frc, reps, warmup=5),
        }
        lm, lc = lit_frc()
        om, ch = ours_frc()
        fac = frc.theta_factor @ ep.gaussian.latent_factor(ch)[0]
        checks.add(
            "posterior mean, ours vs literal inverse (forcing eqs 11-12, 200 frames)",
            np.abs(om[0].numpy() - lm).max() / np.abs(lm).max(),
            1e-7,
            "relative",
        )
        checks.add(
            "posterior cov, ours vs literal inverse (forcing eqs 11-12, 200 frames)",
            np.abs((fac @ fac.T).numpy() - lc).max() / np.abs(lc).max(),
            1e-7,
            "relative",
        )
        res["literal"]["forcing_200"] = {
            **tt,
            "speedup": tt["literal"]["median_s"] / tt["ours"]["median_s"],
            "rows": n_obs * len(od) + 1,
        }

        # the literal end-to-end pipeline (needs dtaidistance for its DTW matrix)
        if dtw_ndim is not None:
            obs_np, env_np = obs.numpy(), env.numpy()
            tt = interleaved(
                {
                    "literal_pipeline": lambda: literal_pipeline(
                        model, obs_np, env_np, lit, dtw_ndim
                    ),
                    "ours_default": lambda: model.predict(obs, env).std,
                    "ours_fast_refine0": lambda: fast.predict(obs, env).std,
                },
                max(5, reps // 3),
            )
            ts_lit, m_lit, s_lit = literal_pipeline(model, obs_np, env_np, lit, dtw_ndim)
            pf = fast.predict(obs, env)
            rob = lit["robot"]
            checks.equal("literal pipeline t* == fast-mode t* (DTW)", ts_lit, int(pf.t_star))
            checks.add(
                "literal pipeline robot mean vs fast mode",
                np.abs(m_lit - pf.mean[:, rob].numpy()).max(),
                1e-6,
            )
            checks.add(
                "literal pipeline robot std vs fast mode",
                np.abs(s_lit - pf.std[:, rob].numpy()).max(),
                1e-6,
            )
            res["literal_pipeline"] = tt

    _section("peer (b): DTW vs dtaidistance")
    # --- peer (b): DTW vs dtaidistance ----------------------------------------------------------
    if dtw_ndim is not None:
        fo = (z - z[:, :1])[0]
        fr = ref - ref[:1]
        fo_n, fr_n = fo.numpy().copy(), fr.numpy().copy()
        t_ref = fr.shape[0]
        one = interleaved(
            {
                "ours_estimate_phase": lambda: ep.estimate_phase(z, ref, **phase_kw),
                "ours_dtw_row": lambda: _dtw_last_row_of(fo, fr),
                "ours_dtw_row_vectorised_scan": lambda: _dtw_last_row(_sq_dist(fo, fr)),
                "dtai_open_end_distance": lambda: dtw_ndim.distance(
                    fo_n, fr_n, use_c=True, psi=(0, 0, 0, t_ref - 1)
                ),
                "dtai_warping_paths": lambda: dtw_ndim.warping_paths(fo_n, fr_n, use_c=True),
            },
            reps * 2,
        )
        row = _dtw_last_row_of(fo, fr)
        scan = _dtw_last_row(_sq_dist(fo, fr))
        checks.add(
            f"DTW last row, {'compiled loop' if COMPILED else 'scan (no C build)'} vs the "
            "vectorised scan",
            (row - scan).abs().max().item() / row.abs().max().item(),
            1e-13,
            "relative",
        )
        _, paths = dtw_ndim.warping_paths(fo_n, fr_n, use_c=True)
        checks.add(
            "DTW last row vs dtaidistance warping_paths (squared)",
            np.abs(row.numpy() - paths[-1, 1:] ** 2).max() / row.abs().max().item(),
            1e-12,
            "relative",
        )
        d_psi = dtw_ndim.distance(fo_n, fr_n, use_c=True, psi=(0, 0, 0, t_ref - 1))
        checks.add(
            "open-end DTW distance vs dtaidistance psi-relaxed distance",
            abs(math.sqrt(float(row.min())) - d_psi),
            1e-9,
        )
        b = 256
        obs_b = torch.as_tensor(prob["test"][:, :50, : prob["n_human"]]).repeat(b // 8, 1, 1)
        obs_b = obs_b + 0.01 * torch.randn(obs_b.shape, dtype=torch.float64)
        zb = (obs_b - model.loc[od]) / model.scale[od]
        fb = (zb - zb[:, :1]).numpy()
        bat = interleaved(
            {
                "ours_estimate_phase": lambda: ep.estimate_phase(zb, ref, **phase_kw),
                "dtai_open_end_distance_loop": lambda: [
                    dtw_ndim.distance(q, fr_n, use_c=True, psi=(0, 0, 0, t_ref - 1)) for q in fb
                ],
            },
            max(3, reps // 10),
            warmup=1,
        )
        res["dtw"] = {"one_query": one, "batch_256": bat, "shape": [50, t_ref, len(od)]}

    _section("peer (c): DMP rollout vs movement_primitives")
    # --- peer (c): DMP rollout vs movement_primitives ------------------------------------------
    dmp = ep.DMP(n_basis=20)
    robot = torch.as_tensor(prob["demos"][0][:, prob["n_human"] :])
    y7 = ep.resample(robot, 500)  # (500, 7)
    theta7 = dmp.fit(y7)
    v0 = ep.derivatives(y7, 1 / 499)[0][0]
    p0, p1, r7 = dmp.rollout_operator(500)
    rol = {
        "ours_DMP.rollout": lambda: dmp.rollout(theta7, y7[0], v0, length=500),
        "ours_precomputed_operator": lambda: (
            torch.einsum("km,dm->kd", r7, theta7) + p0[:, None] * y7[0] + p1[:, None] * v0
        ),
    }
    if "movement_primitives" in peers:
        from movement_primitives.dmp import DMP as MPDMP

        mp = MPDMP(n_dims=7, execution_time=1.0, dt=1 / 499, n_weights_per_dim=20)
        tgrid = np.linspace(0.0, 1.0, 500)
        mp.imitate(tgrid, y7.numpy())
        mp.configure(start_y=y7[0].numpy(), goal_y=y7[-1].numpy())
        rol["movement_primitives_open_loop"] = lambda: mp.open_loop()
    rt = interleaved(rol, max(5, reps // 3))
    ours_roll = dmp.rollout(theta7, y7[0], v0, length=500)
    # slow exact: step the same discretisation (exact ZOH of the trapezoid input) one by one
    a_, b_, tau = dmp.alpha_y, dmp.beta_y, dmp.tau
    aug = torch.zeros(3, 3, dtype=torch.float64)
    aug[:2, :2] = torch.tensor([[0.0, 1.0], [-(tau**2) * a_ * b_, -tau * a_]])
    aug[1, 2] = 1.0
    e = torch.linalg.matrix_exp(aug / 499)
    ad, bd = e[:2, :2], e[:2, 2]
    u = tau**2 * dmp.basis_tilde(dmp.canonical(torch.linspace(0, 1, 500, dtype=torch.float64)))
    u = u @ theta7.T  # (500, 7)
    x = torch.stack([y7[0], v0])  # (2, 7)
    steps = [x[0]]
    for k in range(499):
        x = ad @ x + bd[:, None] * (0.5 * (u[k] + u[k + 1]))
        steps.append(x[0])
    checks.add(
        "DMP.rollout vs step-by-step integration of the same discretisation",
        (torch.stack(steps) - ours_roll).abs().max(),
        1e-9,
    )
    res["rollout"] = {"timing": rt, "dofs": 7, "steps": 500}
    res["rollout"]["reproduction_rmse_ours"] = float(((ours_roll - y7) ** 2).mean().sqrt())
    if "movement_primitives" in peers:
        _, ymp = mp.open_loop()
        res["rollout"]["reproduction_rmse_movement_primitives"] = float(
            np.sqrt(((ymp[:500] - y7.numpy()) ** 2).mean())
        )

    if full:
        _section("streaming")
        # --- streaming ---------------------------------------------------------------------------
        sp = StreamingPredictor(model, env=env)
        frames = torch.as_tensor(prob["test"][0, :, : prob["n_human"]])
        n_fr = frames.shape[0]
        k = [0]

        def step():
            sp.observe(frames[k[0] % n_fr])
            k[0] += 1

        def step_predict():
            step()
            return sp.predict()

        def step_predict_std():
            return step_predict().std

        strm = {}
        for name, fn in (
            ("observe", step),
            ("observe_predict_mean", step_predict),
            ("observe_predict_mean_std", step_predict_std),
        ):
            sp.reset()
            k[0] = 0
            strm[name] = timed(fn, reps * 3, warmup=5)

        # flat in the number of frames: state size and time per frame after N frames
        def state_bytes(spr):
            return int(
                sum(
                    v.numel() * v.element_size()
                    for v in vars(spr).values()
                    if isinstance(v, torch.Tensor) and v is not spr._ref_features
                )
            )

        sp.reset()
        k[0] = 0
        grow = []
        marks = (10, 100, 1000) if quick else (10, 100, 1000, 10000)
        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        done = 0
        for mark in marks:
            while done < mark:
                step()
                done += 1
            t_obs = timed(step, 30, warmup=0)
            done += 30
            grow.append(
                {
                    "frames": mark,
                    "state_bytes": state_bytes(sp),
                    "observe_median_s": t_obs["median_s"],
                    "maxrss_kb_delta": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0,
                }
            )
        strm["growth"] = grow
        res["streaming"] = strm
        # streaming correctness: batch conditioning at the same placements, and the DTW phase
        sp.reset()
        placed = []
        for f in frames[:60]:
            sp.observe(f)
            placed.append(float(sp.last_placement))
        sz = (frames[:60] - model.loc[od]) / model.scale[od]
        pl = torch.tensor(placed, dtype=torch.float64)
        dense_s, _ = dense_posterior(torch, ep, model, sz, pl, env)
        sp_pred = sp.predict()
        theta_s = model.theta_mean + sp_pred._z_mean[0] @ model.theta_factor.T
        checks.add(
            "streaming posterior mean vs dense eq 14 at the same placements",
            (theta_s - dense_s.mean).abs().max() / dense_s.mean.abs().max(),
            1e-9,
            "relative",
        )
        fac = model.theta_factor @ ep.gaussian.latent_factor(sp_pred._chol)[0]
        checks.add(
            "streaming posterior cov vs dense eq 14 at the same placements",
            (fac @ fac.T - dense_s.covariance).abs().max() / dense_s.covariance.abs().max(),
            1e-8,
            "relative",
        )
        checks.equal(
            "streaming t* (incremental DTW) == estimate_phase on all frames",
            int(sp.t_star),
            int(ep.estimate_phase(sz, ref, **phase_kw).t_star),
        )

        _section("toy size")
        # --- toy size ----------------------------------------------------------------------------
        toy = make_toy_data()
        toy_m = ep.EnvironmentAdaptiveIP([0, 1]).fit(toy.train, toy.train_env, toy.train_lengths)
        toy_f = ep.EnvironmentAdaptiveIP([0, 1], phase_refine=0.0).fit(
            toy.train, toy.train_env, toy.train_lengths
        )
        tobs, _ = toy.observe(100)
        res["toy"] = interleaved(
            {
                "end_to_end_default": lambda: toy_m.predict(tobs[0], toy.test_env[0]).std,
                "end_to_end_fast_refine0": lambda: toy_f.predict(tobs[0], toy.test_env[0]).std,
            },
            reps,
        )
        # quality of the streaming placements against batch prediction (information, not a check)
        err_b, err_s = [], []
        for i in range(tobs.shape[0]):
            spt = StreamingPredictor(toy_m, env=toy.test_env[i])
            for f in tobs[i]:
                spt.observe(f)
            err_s.append(float((spt.predict().mean - toy.test[i]).abs().mean()))
            err_b.append(
                float((toy_m.predict(tobs[i], toy.test_env[i]).mean - toy.test[i]).abs().mean())
            )
        res["toy"]["streaming_vs_batch_mae_px_100_frames"] = {
            "batch_default": float(np.mean(err_b)),
            "streaming": float(np.mean(err_s)),
        }

    _section("batched throughput")
    # --- batched throughput ---------------------------------------------------------------------
    bs = (1, 16, 256, 1024) if quick else (1, 4, 16, 64, 256, 1024, 4096)
    if quick and mode != "single":
        bs = bs[:2]
    # the 48 movements at six speeds (t* spread as a real batch's would be), with noise
    pool, penv = mixed_obs, mixed_env
    gen = torch.Generator().manual_seed(0)

    def batch(b, device="cpu"):
        rep = -(-b // pool.shape[0])
        o = pool.repeat(rep, 1, 1)[:b]
        o = o + 0.01 * torch.randn(o.shape, dtype=torch.float64, generator=gen)
        return o.to(device), penv.repeat(rep, 1)[:b].to(device)

    thr = []
    for b in bs:
        ob, eb = batch(b)
        r_b = max(5, min(reps, int(2000 / b) + 2))  # at least 5: one slow call is no median
        warm = 0 if ((quick or mode != "single") and b >= 1024) else 1
        for name, mdl in (("default", model), ("fast_refine0", fast)):
            t_mean = timed(lambda mdl=mdl, ob=ob, eb=eb: mdl.predict(ob, eb), r_b, warmup=warm)
            pr = mdl.predict(ob, eb)
            t_std = timed(lambda pr=pr: pr.std, r_b, warmup=warm)
            both = t_mean["median_s"] + t_std["median_s"]
            cold_row = {}
            if name == "default" and b in (1, 1024):
                # every call from emptied tables (model.clear_cache), on its own model
                t_cold = timed(
                    lambda ob=ob, eb=eb: (cold.clear_cache(), cold.predict(ob, eb).std),
                    max(2, r_b // 2),
                    warmup=0,
                )
                cold_row = {
                    "mean_std_cold_tables_per_s": b / t_cold["median_s"],
                    "distinct_t_star": int(torch.unique(pr.t_star).numel()),
                }
            thr.append(
                {
                    **cold_row,
                    "B": b,
                    "config": name,
                    "mean_only_per_s": b / t_mean["median_s"],
                    "mean_std_per_s": b / both,
                    "mean_only_median_s": t_mean["median_s"],
                    "std_median_s": t_std["median_s"],
                    "reps": r_b,
                }
            )
        print(f"[{mode}] batched B={b} done", flush=True)
    # batched == one at a time
    ob, eb = batch(16)
    pb = model.predict(ob, eb)
    one = torch.stack([model.predict(ob[i], eb[i]).mean for i in range(16)])
    checks.add("batched predict vs one at a time (B=16)", (pb.mean - one).abs().max(), 1e-9)
    # the kept tables (factors, maps, std bands per (T', t*)) against forming every block
    # from the rows in the same call
    ob, eb = batch(64)
    kept = model.predict(ob, eb)
    model._gram_cache_ok = lambda: False
    try:
        formed = model.predict(ob, eb)
    finally:
        del model._gram_cache_ok
    checks.equal(
        "t* with kept tables == t* formed per call (B=64, all equal)",
        bool(torch.equal(kept.t_star, formed.t_star)),
        True,
    )
    checks.add(
        "mean and std with kept tables vs formed per call (B=64)",
        max((kept.mean - formed.mean).abs().max(), (kept.std - formed.std).abs().max()),
        1e-9,
    )
    res["batched"] = thr

    _section("GPU")
    # --- GPU -------------------------------------------------------------------------------------
    res["gpu"] = None
    if torch.cuda.is_available() and mode == "default":
        try:
            dev = torch.device("cuda")
            g_model = fit_model(prob, torch, ep).to(dev)
            g_fast = fit_model(prob, torch, ep, phase_refine=0.0).to(dev)
            gthr = []
            for b in bs:
                ob, eb = batch(b, dev)
                for name, mdl in (("default", g_model), ("fast_refine0", g_fast)):
                    tt = timed(
                        lambda mdl=mdl, ob=ob, eb=eb: mdl.predict(ob, eb).std,
                        max(3, reps // 5),
                        warmup=2,
                        sync=torch.cuda.synchronize,
                    )
                    gthr.append(
                        {"B": b, "config": name, "mean_std_per_s": b / tt["median_s"], **tt}
                    )
            ob, eb = batch(64)
            diff = g_model.predict(ob.to(dev), eb.to(dev)).mean.cpu() - model.predict(ob, eb).mean
            checks.add("GPU batched predict vs CPU (B=64)", diff.abs().max(), 1e-8)
            res["gpu"] = {"device": torch.cuda.get_device_name(0), "batched": gthr}
        except Exception as err:  # report, do not crash the CPU figures
            res["gpu"] = {"error": f"{type(err).__name__}: {err}"}
            checks.equal("GPU batched paths run", "error", "ok", note=res["gpu"]["error"])

    _section("scaling sweeps (single-threaded worker only)")
    # --- scaling sweeps (single-threaded worker only) ------------------------------------------
    if mode == "single":
        sweeps = {}
        sw_reps = 5 if quick else 40
        grid = {
            "observed": (25, 100, 400) if quick else (25, 50, 100, 200, 300, 400),
            "S": (5, 30, 200) if quick else (5, 10, 15, 30, 60, 100, 200),
            "M": (10, 20, 50) if quick else (10, 15, 20, 30, 40, 50),
            "dofs": (2, 13, 40) if quick else (2, 4, 8, 13, 20, 30, 40),
        }
        for key, values in grid.items():
            rows = []
            for v in values:
                kw = {}
                if key == "S":
                    kw["s"] = v
                if key == "dofs":
                    kw["n_human"] = max(1, v // 2)
                    kw["n_robot"] = v - max(1, v // 2)
                pr = synthetic_problem(**kw)
                mb = 20 if key != "M" else v
                md = fit_model(pr, torch, ep, n_basis=mb)
                mf = fit_model(pr, torch, ep, n_basis=mb, phase_refine=0.0)
                n_obs = v if key == "observed" else 50
                ob = torch.as_tensor(pr["test"][0, :n_obs, : pr["n_human"]])
                eb = torch.as_tensor(pr["test_env"][0])
                zq = ((ob - md.loc[: pr["n_human"]]) / md.scale[: pr["n_human"]])[None]
                refq = md.reference[:, : pr["n_human"]]
                kwq = dict(phase_kw, rate=float(md.rate))
                tt = interleaved(
                    {
                        "end_to_end_default": lambda md=md, ob=ob, eb=eb: md.predict(ob, eb).std,
                        "end_to_end_fast_refine0": lambda mf=mf, ob=ob, eb=eb: (
                            mf.predict(ob, eb).std
                        ),
                        "phase_dtw": lambda zq=zq, refq=refq, kwq=kwq: ep.estimate_phase(
                            zq, refq, **kwq
                        ),
                    },
                    sw_reps,
                    warmup=2,
                )
                rows.append({key: v, **{k2: t2["median_s"] for k2, t2 in tt.items()}})
            sweeps[key] = rows
            print(f"[{mode}] sweep {key} done", flush=True)
        res["sweeps"] = sweeps

    _section(None)
    res["checks"] = checks.rows
    _atomic_write(out_path, json.dumps(res, indent=1))


def rss_probe(out_path: Path, quick: bool) -> None:
    """Peak RSS of the Baxter-size benchmark alone: fit, 200 predictions, a 1000-frame stream
    (50 and 300 with ``quick``)."""
    import torch

    import eaip_torch as ep
    from eaip_torch.streaming import StreamingPredictor

    torch.set_num_threads(1)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    prob = synthetic_problem()
    model = fit_model(prob, torch, ep)
    obs = torch.as_tensor(prob["test"][0, :50, : prob["n_human"]])
    env = torch.as_tensor(prob["test_env"][0])
    for _ in range(50 if quick else 200):
        _ = model.predict(obs, env).std
    sp = StreamingPredictor(model, env=env)
    frames = torch.as_tensor(prob["test"][0, :, : prob["n_human"]])
    for i in range(300 if quick else 1000):
        _ = sp.observe(frames[i % frames.shape[0]]).predict().std
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    doc = {"after_imports_kb": base, "peak_kb": peak, "predictions": 50 if quick else 200}
    doc["frames"] = 300 if quick else 1000
    _atomic_write(out_path, json.dumps(doc))


# --- report -----------------------------------------------------------------------------------
def _atomic_write(path: Path, text: str | bytes) -> None:
    from eaip_torch._io import write_atomic  # late: torch's thread count is set first

    write_atomic(path, text)


def _ms(x):
    return f"{x * 1e3:.3f} ms"


def _us(x):
    return f"{x * 1e6:.0f} µs"


def targets_table(single, default, rss):
    t = []
    st = single["baxter_stages"]
    e2e = st["end_to_end_default"]["median_s"]
    t.append(
        (
            "end-to-end Baxter prediction, default config (mean + std), 1 thread, steady "
            "state (tables kept from earlier calls warm)",
            "≤ 1 ms",
            _ms(e2e),
            e2e <= 1e-3,
        )
    )
    e2v = st["end_to_end_default_varied"]["median_s"]
    t.append(
        (
            "— same, 48 partners at six speeds cycled (t* varies call to call)",
            "(≤ 1 ms)",
            _ms(e2v),
            e2v <= 1e-3,
        )
    )
    e2c = st["end_to_end_default_cold_tables"]["median_s"]
    t.append(
        (
            "— same, every call from emptied tables (clear_cache: a cold start)",
            "(≤ 1 ms)",
            _ms(e2c),
            e2c <= 1e-3,
        )
    )
    e2f = st["end_to_end_fast_refine0"]["median_s"]
    t.append(
        (
            "— same, fast mode phase_refine=0 (non-default, labelled)",
            "(≤ 1 ms)",
            _ms(e2f),
            e2f <= 1e-3,
        )
    )
    so = single["streaming"]["observe"]["median_s"]
    t.append(
        ("streaming update per new frame (observe), 1 thread", "≤ 0.3 ms", _ms(so), so <= 3e-4)
    )
    sp = single["streaming"]["observe_predict_mean_std"]["median_s"]
    t.append(("— observe + predict (mean + std band) per frame, 1 thread", "(info)", _ms(sp), None))
    lit = single["literal"]["position_200"]["speedup"]
    t.append(
        (
            "conditioning vs literal numpy inverse, 200 frames, 1 thread",
            "≥ 20×",
            f"{lit:.0f}×",
            lit >= 20,
        )
    )
    litf = single["literal"]["forcing_200"]["speedup"]
    t.append(("— same, forcing space (paper's eqs 11-12)", "≥ 20×", f"{litf:.0f}×", litf >= 20))
    if "dtw" in single:
        one = single["dtw"]["one_query"]
        r1 = one["ours_estimate_phase"]["median_s"] / one["dtai_open_end_distance"]["median_s"]
        t.append(
            (
                "DTW phase, one query (50×300×6) / dtaidistance C open-end distance",
                "≤ 1.5×",
                f"{r1:.2f}×",
                r1 <= 1.5,
            )
        )
        bat = single["dtw"]["batch_256"]
        rb = bat["ours_estimate_phase"]["median_s"] / bat["dtai_open_end_distance_loop"]["median_s"]
        t.append(
            ("DTW phase, B=256 / dtaidistance (loop of C calls)", "< 1×", f"{rb:.2f}×", rb < 1)
        )
        bd = default["dtw"]["batch_256"]
        rbd = bd["ours_estimate_phase"]["median_s"] / bd["dtai_open_end_distance_loop"]["median_s"]
        t.append(
            (
                f"— same, {default['threads']} threads (dtaidistance loop single-threaded)",
                "< 1×",
                f"{rbd:.2f}×",
                rbd < 1,
            )
        )
    rt = single["rollout"]["timing"]
    if "movement_primitives_open_loop" in rt:
        rr = rt["ours_DMP.rollout"]["median_s"] / rt["movement_primitives_open_loop"]["median_s"]
        t.append(("7-DoF × 500-step rollout / movement_primitives", "< 1×", f"{rr:.3f}×", rr < 1))
    for mode, res in (("1 thread", single), (f"{default['threads']} threads", default)):
        for row in res["batched"]:
            if row["B"] == 1024:
                v = row["mean_only_per_s"]
                v2 = row["mean_std_per_s"]
                lab = (
                    "default config" if row["config"] == "default" else "fast mode (phase_refine=0)"
                )
                t.append(
                    (
                        f"batched EaIP B=1024, {lab}, {mode}: mean / mean + std",
                        "≥ 20,000 /s",
                        f"{v:,.0f} /s / {v2:,.0f} /s",
                        v >= 20000,
                    )
                )
                if "mean_std_cold_tables_per_s" in row:
                    vc = row["mean_std_cold_tables_per_s"]
                    t.append(
                        (
                            f"— same, mean + std from emptied tables ({row['distinct_t_star']} "
                            "distinct t* in the batch)",
                            "(≥ 20,000 /s)",
                            f"{vc:,.0f} /s",
                            vc >= 20000,
                        )
                    )
    g = single["streaming"]["growth"]
    flat = len({r["state_bytes"] for r in g}) == 1
    t.append(
        (
            f"streaming memory flat in frames ({g[0]['frames']} … {g[-1]['frames']})",
            "flat",
            f"state {g[0]['state_bytes']} B → {g[-1]['state_bytes']} B; observe "
            f"{_us(g[0]['observe_median_s'])} → {_us(g[-1]['observe_median_s'])}",
            flat,
        )
    )
    t.append(
        (
            f"peak RSS of the Baxter benchmark (fit, {rss['predictions']} predictions, "
            f"{rss['frames']}-frame stream)",
            "report",
            f"{rss['peak_kb'] / 1024:.0f} MiB "
            f"(after imports {rss['after_imports_kb'] / 1024:.0f} MiB)",
            None,
        )
    )
    return t


def markdown(meta, single, default, rss, targets, checks):
    lines = [
        "# eaip_torch real-time benchmark",
        "",
        f"{meta['machine']}; torch {meta['torch']}; quick={meta['quick']}; "
        f"{meta['date']}. Medians of repeated wall-clock runs; timed functions interleaved.",
        "",
        "Peers: " + ", ".join(f"{k} {v}" for k, v in single["peers"].items()),
        "",
        "## Targets",
        "",
        "| target | wanted | measured | met |",
        "|---|---|---|---|",
    ]
    for name, want, got, ok in targets:
        mark = "—" if ok is None else ("yes" if ok else "**no**")
        lines.append(f"| {name} | {want} | {got} | {mark} |")
    for label, res in (("1 thread", single), (f"{default['threads']} threads", default)):
        st = res["baxter_stages"]
        base = res.get("literal_pipeline", {}).get("literal_pipeline", {}).get("median_s")
        lines += [
            "",
            f"## Baxter size, stages ({label}): 6 human + 7 robot DoFs, S=15, M=20, T=300, "
            "50 frames",
            "",
            "| stage | median | p10 … p90 | literal pipeline / this |",
            "|---|---|---|---|",
        ]
        for k, v in st.items():
            ratio = f"{base / v['median_s']:.1f}×" if base else "n/a"
            lines.append(
                f"| {k} | {_ms(v['median_s'])} | {_ms(v['p10_s'])} … {_ms(v['p90_s'])} | {ratio} |"
            )
        if base:
            lines.append(
                f"| literal numpy pipeline (dtaidistance DTW + eq 14 with inv(A) + rollout) "
                f"| {_ms(base)} | | 1× |"
            )
        if "prepare_50_frames_s" in res:
            lines.append(
                f"| one-off: model.prepare(50), every kept table for 50-frame windows "
                f"| {_ms(res['prepare_50_frames_s'])} | | |"
            )
        lines += ["", "| peer comparison | this | peer | peer / this |", "|---|---|---|---|"]
        for key, v in res["literal"].items():
            lines.append(
                f"| conditioning, {key.replace('_', ', ')} frames ({v['rows']} rows) vs literal "
                f"inverse | {_ms(v['ours']['median_s'])} | {_ms(v['literal']['median_s'])} "
                f"| {v['speedup']:.0f}× |"
            )
        if "dtw" in res:
            one, bat = res["dtw"]["one_query"], res["dtw"]["batch_256"]
            d1 = one["dtai_open_end_distance"]["median_s"]
            for k in ("ours_estimate_phase", "ours_dtw_row"):
                lines.append(
                    f"| DTW one query, {k} vs dtaidistance open-end distance (C) "
                    f"| {_us(one[k]['median_s'])} | {_us(d1)} | {d1 / one[k]['median_s']:.2f}× |"
                )
            dw = one["dtai_warping_paths"]["median_s"]
            lines.append(
                f"| DTW one query, ours_estimate_phase vs dtaidistance warping_paths (C, full "
                f"matrix) | {_us(one['ours_estimate_phase']['median_s'])} | {_us(dw)} "
                f"| {dw / one['ours_estimate_phase']['median_s']:.2f}× |"
            )
            db = bat["dtai_open_end_distance_loop"]["median_s"]
            ob = bat["ours_estimate_phase"]["median_s"]
            lines.append(
                f"| DTW B=256, estimate_phase vs 256 dtaidistance C calls | {_ms(ob)} | {_ms(db)} "
                f"| {db / ob:.2f}× |"
            )
        rt = res["rollout"]["timing"]
        if "movement_primitives_open_loop" in rt:
            mp = rt["movement_primitives_open_loop"]["median_s"]
            for k in ("ours_DMP.rollout", "ours_precomputed_operator"):
                lines.append(
                    f"| 7-DoF × 500-step rollout, {k} vs movement_primitives open_loop "
                    f"| {_us(rt[k]['median_s'])} | {_ms(mp)} | {mp / rt[k]['median_s']:.0f}× |"
                )
        if "streaming" in res:
            lines += ["", "| streaming (Baxter size) | median | p10 … p90 |", "|---|---|---|"]
            for k in ("observe", "observe_predict_mean", "observe_predict_mean_std"):
                v = res["streaming"][k]
                lines.append(
                    f"| {k} | {_us(v['median_s'])} | {_us(v['p10_s'])} … {_us(v['p90_s'])} |"
                )
            lines += [
                "",
                "| frames streamed | state bytes | observe median | max RSS growth |",
                "|---|---|---|---|",
            ]
            for g in res["streaming"]["growth"]:
                lines.append(
                    f"| {g['frames']} | {g['state_bytes']} | {_us(g['observe_median_s'])} "
                    f"| {g['maxrss_kb_delta']} kB |"
                )
        lines += ["", "| batched B | config | mean only /s | mean + std /s |", "|---|---|---|---|"]
        for row in res["batched"]:
            lines.append(
                f"| {row['B']} | {row['config']} | {row['mean_only_per_s']:,.0f} "
                f"| {row['mean_std_per_s']:,.0f} |"
            )
        if "toy" in res:
            toy = res["toy"]
            lines += [
                "",
                f"Toy size (2 DoFs, T=500, M=20, S=30, 100 frames): default "
                f"{_ms(toy['end_to_end_default']['median_s'])}, fast mode "
                f"{_ms(toy['end_to_end_fast_refine0']['median_s'])}. Streaming vs batch prediction "
                f"after 100 frames, mean abs error over the test set: batch "
                f"{toy['streaming_vs_batch_mae_px_100_frames']['batch_default']:.2f} px, streaming "
                f"{toy['streaming_vs_batch_mae_px_100_frames']['streaming']:.2f} px.",
            ]
    if default.get("gpu"):
        g = default["gpu"]
        lines += ["", "## GPU", ""]
        if "error" in g:
            lines.append(f"GPU run failed: {g['error']}")
        else:
            lines += [f"{g['device']}", "", "| B | config | mean + std /s |", "|---|---|---|"]
            for row in g["batched"]:
                lines.append(f"| {row['B']} | {row['config']} | {row['mean_std_per_s']:,.0f} |")
    else:
        lines += ["", "No CUDA device: GPU figures not measured."]
    lines += [
        "",
        "## Scaling (1 thread, end to end incl. std band)",
        "",
        "See the PNG plots beside this file.",
        "",
        "## Correctness checks (fast path vs slow exact path)",
        "",
        "| worker | check | max abs diff | tol | ok |",
        "|---|---|---|---|---|",
    ]
    for w, c in checks:
        lines.append(
            f"| {w} | {c['check']} | {c['max_abs_diff']:.3g} | {c['tol']:g} "
            f"| {'yes' if c['ok'] else '**FAIL**'} |"
        )
    return "\n".join(lines) + "\n"


def plots(single, out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    written = []
    labels = {
        "observed": "observed frames T'",
        "S": "demonstrations S",
        "M": "basis functions M",
        "dofs": "DoFs N (half observed)",
    }
    for key, rows in single.get("sweeps", {}).items():
        fig, ax = plt.subplots(figsize=(5.2, 3.6))
        x = [r[key] for r in rows]
        for col, lab in (
            ("end_to_end_default", "predict + std, default"),
            ("end_to_end_fast_refine0", "predict + std, phase_refine=0"),
            ("phase_dtw", "DTW phase only"),
        ):
            ax.plot(x, [r[col] * 1e3 for r in rows], marker="o", label=lab)
        ax.axhline(1.0, color="grey", ls=":", lw=1, label="1 ms target")
        ax.set_xlabel(labels[key])
        ax.set_ylabel("median time per prediction (ms)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks(x, [str(v) for v in x])
        ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
        ax.set_title(f"Scaling in {labels[key]} (1 thread)")
        ax.legend(fontsize=7)
        fig.tight_layout()
        written.append(_save(fig, out_dir / f"scaling_{key}.png", plt))
    fig, ax = plt.subplots(figsize=(5.2, 3.6))
    for res, ls in ((single, "-"), (single.get("_default"), "--")):
        if not res:
            continue
        for cfg in ("default", "fast_refine0"):
            rows = [r for r in res["batched"] if r["config"] == cfg]
            ax.plot(
                [r["B"] for r in rows],
                [r["mean_std_per_s"] for r in rows],
                ls=ls,
                marker="o",
                label=f"{cfg}, {res['threads']} thread(s)",
            )
    ax.axhline(20000, color="grey", ls=":", lw=1, label="20,000/s target")
    ax.set_xscale("log")
    ax.set_yscale("log")
    bs = [r["B"] for r in single["batched"] if r["config"] == "default"]
    ax.set_xticks(bs, [str(v) for v in bs])
    ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
    ax.set_xlabel("batch size B")
    ax.set_ylabel("predictions (mean + std) per s")
    ax.set_title("Batched throughput, Baxter size (--: default threads)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    written.append(_save(fig, out_dir / "batched_throughput.png", plt))
    return written


def _save(fig, path: Path, plt) -> Path:
    import io

    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=110)
    finally:
        plt.close(fig)
    _atomic_write(path, buf.getvalue())
    return path


def _run_child(args: list[str], env: dict) -> None:
    proc = subprocess.run([sys.executable, __file__, *args], env=env, cwd=ROOT)
    if proc.returncode != 0:
        raise SystemExit(f"benchmark worker {args} failed with exit status {proc.returncode}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="small sweeps, few repetitions (<1 min)")
    ap.add_argument("--out", type=Path, default=ROOT / "outputs" / "bench")
    ap.add_argument("--worker", choices=("single", "default", "rss"), help=argparse.SUPPRESS)
    ap.add_argument("--worker-out", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker == "rss":
        rss_probe(args.worker_out, args.quick)
        return 0
    if args.worker:
        worker(args.worker, args.quick, args.worker_out)
        return 0

    t0 = time.perf_counter()
    out = args.out
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        q = ["--quick"] if args.quick else []
        one = {**os.environ, **dict.fromkeys(THREAD_VARS, "1")}
        _run_child(["--worker", "single", "--worker-out", str(tmp / "single.json"), *q], one)
        _run_child(
            ["--worker", "default", "--worker-out", str(tmp / "default.json"), *q], dict(os.environ)
        )
        _run_child(["--worker", "rss", "--worker-out", str(tmp / "rss.json"), *q], one)
        single = json.loads((tmp / "single.json").read_text())
        default = json.loads((tmp / "default.json").read_text())
        rss = json.loads((tmp / "rss.json").read_text())
    import torch

    meta = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"{platform.system()} {platform.release()}",
        "torch": torch.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "quick": args.quick,
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "load_average": os.getloadavg(),
    }
    checks = [("1 thread", c) for c in single["checks"]] + [
        (f"{default['threads']} threads", c) for c in default["checks"]
    ]
    targets = targets_table(single, default, rss)
    doc = {
        "meta": meta,
        "targets": [{"target": a, "wanted": b, "measured": c, "met": d} for a, b, c, d in targets],
        "single_thread": single,
        "default_threads": default,
        "rss": rss,
    }
    out.mkdir(parents=True, exist_ok=True)
    _atomic_write(out / "bench.json", json.dumps(doc, indent=1))
    _atomic_write(out / "bench.md", markdown(meta, single, default, rss, targets, checks))
    pngs = plots({**single, "_default": default}, out)
    failed = [f"{w}: {c['check']}" for w, c in checks if not c["ok"]]
    print(
        "\n"
        + "\n".join(
            f"  {'met ' if d else ('    ' if d is None else 'NOT ')} {a}: {c}"
            for a, b, c, d in targets
        )
    )
    print(f"\nwrote {out / 'bench.json'}\n      {out / 'bench.md'}")
    for p_ in pngs:
        print(f"      {p_}")
    print(f"total {time.perf_counter() - t0:.0f} s")
    if failed:
        print("\nFAILED correctness checks (fast but wrong):\n  " + "\n  ".join(failed))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
