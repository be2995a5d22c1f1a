import dataclasses
import inspect
import os

import numpy as np
import pytest
import torch

from eaip_torch.data.toy import make_toy_data
from eaip_torch.environment import EnvironmentLikelihood, LinearEnvironmentLikelihood

# --- derived tolerances -----------------------------------------------------------------------
#
# The same float64 computation rounds a few ulps differently on another CPU or BLAS kernel, so
# a tolerance is never "10x the error this machine shows". It is the first-order bound of the
# computation's rounding, eps x size x conditioning, times a margin (>= 100 over the error
# measured on the project's machine); a wrong formula errs by orders of magnitude more.
#
# EAIP_TEST_TOL_SCALE multiplies every derived tolerance: with 0.01 the default margin of 100 is
# gone, and a test that still passes has its margin >= 100 over the error measured where it ran.

TOL_SCALE = float(os.environ.get("EAIP_TEST_TOL_SCALE", "1"))


def eps(dtype=torch.float64) -> float:
    """The unit roundoff's spacing, torch.finfo(dtype).eps (2.2e-16 for float64), of a torch or
    numpy dtype, or of a tensor's or array's dtype."""
    if isinstance(dtype, (torch.Tensor, np.ndarray)):
        dtype = dtype.dtype
    if not isinstance(dtype, torch.dtype):
        return float(np.finfo(dtype).eps)
    return float(torch.finfo(dtype).eps)


def condition_number(a) -> float:
    """The 2-norm condition number of a matrix (the largest over a batch of them)."""
    a = a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else np.asarray(a)
    return float(np.max(np.linalg.cond(a)))


def tol(dtype=torch.float64, size=1, cond=1.0, margin=100.0) -> float:
    """A tolerance relative to the size of the values compared:
    margin x eps(dtype) x size x cond.

    size: how many rounded operations an entry accumulates: n for a sum or a dot product of n
    terms, n for a factorisation or triangular solve of order n; chained steps multiply.
    cond: the condition number of the problem where a solve or a factorisation amplifies the
    rounding (a number, or the matrix itself: its condition_number); 1 where none does.
    margin: the safety factor over that bound.
    """
    if not isinstance(cond, (int, float)):
        cond = condition_number(cond)
    return margin * eps(dtype) * size * cond * TOL_SCALE


def est_tol(err, margin=100.0) -> float:
    """A tolerance over an error the test estimates itself, not rounding (a reference's own
    truncation error, from the reference refined): margin x err."""
    return margin * float(err) * TOL_SCALE


def eq14_tol(cov, obs_matrix, noise_cov, margin=100.0) -> float:
    """The relative tolerance of eq 14's posterior of one item against another form of it: both
    solve A = R + H Sigma H^T (m x m) and sum d + m terms, eps (d + m) cond(A). ``noise_cov``:
    R as a matrix, a vector of variances or one variance; torch or numpy."""
    cov, h, r = (
        x.detach().numpy() if isinstance(x, torch.Tensor) else x
        for x in (cov, obs_matrix, noise_cov)
    )
    cov, h, r = (np.asarray(x, dtype=np.float64) for x in (cov, h, r))
    m, d = h.shape[-2:]
    if r.ndim < 2:
        r = np.eye(m) * r
    return tol(np.float64, size=d + m, cond=r + h @ cov @ np.swapaxes(h, -1, -2), margin=margin)


def fd_tol(h, terms, deriv, trunc=0.0, dtype=torch.float64, margin=100.0) -> float:
    """The relative tolerance of a central difference (f(x + h v) - f(x - h v)) / 2h against
    the derivative ``deriv`` it estimates: its rounding, eps x terms / h (terms: the sum of the
    absolute values f adds up, the size its evaluations round relative to), plus ``trunc``, its
    O(h^2) truncation (0 where f is linear along v; else estimated from the step doubled,
    |D(2h) - D(h)| / 3), times the margin, over |deriv|."""
    return margin * (eps(dtype) * terms / h + trunc) / abs(deriv) * TOL_SCALE


def module_scope(fixture_name: str, config) -> str:
    """The scope of a fixture that fits a model once per test module: "module", except in
    mutmut's stats run (MUTANT_UNDER_TEST=stats), where it is "function". mutmut credits the
    functions a module-scoped fixture calls to the first test that uses it only, so a mutant
    of ``fit`` would never meet the module's other tests (it survived where they kill it)."""
    return "function" if os.environ.get("MUTANT_UNDER_TEST") == "stats" else "module"


# --- parallel runs (pytest-xdist, `make test`) -------------------------------------------------
#
# Each worker gets its share of the CPUs for torch's intra-op threads (and, through
# OMP_NUM_THREADS, the Pythons its tests start): n workers of torch's default of one thread per
# core would run n x cores threads on the cores, whose OpenMP spin-waits then stall each other.
# A thread count set by the caller (the second pass sets 2) is kept.
if os.environ.get("PYTEST_XDIST_WORKER") and "OMP_NUM_THREADS" not in os.environ:
    _share = max(1, (os.cpu_count() or 1) // int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))
    os.environ["OMP_NUM_THREADS"] = str(_share)
    torch.set_num_threads(_share)


# --- the same tests, rounded another way (the second pass of `make test`) ----------------------
#
# EAIP_TEST_REORDER=1 gives the shared toy data sets their training demonstrations in another
# fixed order within each object (every label stays where it was), so that every fit sums over
# the demonstrations in another order and each model is rounded differently, as it would be on
# another machine. The Makefile's second pass sets it, with other BLAS kernels, for the files
# NUMERIC_FILES names (marked `numeric`).

REORDER = os.environ.get("EAIP_TEST_REORDER") == "1"

# the files whose tests compare float results against references or across routes, and run in
# about a minute on 2 cores: the second pass runs these (the model-level files that train or
# fit many models, test_engine, test_environment, test_primitives, are left to the first)
NUMERIC_FILES = {
    "test_dmp.py",
    "test_dmp_edges.py",
    "test_engine_paths.py",
    "test_evidence_terms.py",
    "test_gaussian.py",
    "test_gaussian_edges.py",
    "test_gradients.py",
    "test_phase.py",
    "test_phase_edges.py",
    "test_properties.py",
    "test_reference_dmp.py",
    "test_reference_dtw.py",
    "test_reference_env.py",
    "test_reference_eq14.py",
    "test_strategy_kept.py",
    "test_strategy_search.py",
    "test_strategy_tables.py",
}


# ... less these, which take most of those files' time and compare finite differences or
# data of their own (not the reordered toy sets) at tolerances far above rounding
NUMERIC_EXCLUDED = {
    "test_held_out_loss_gradcheck_wrt_the_learned_variances",
    "test_predict_gradients_match_finite_differences",
    "test_predictions_do_not_depend_on_units",
    "test_predictions_do_not_depend_on_the_order_of_the_dofs",
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.path.name in NUMERIC_FILES and item.originalname not in NUMERIC_EXCLUDED:
            item.add_marker(pytest.mark.numeric)


def reordered(data):
    """The toy data with its training demonstrations permuted within each object (under
    EAIP_TEST_REORDER=1; else as they are)."""
    if not REORDER:
        return data
    g = np.random.default_rng(2024)
    labels = data.train_labels
    idx = []
    for name in dict.fromkeys(labels):
        idx += g.permutation([i for i, x in enumerate(labels) if x == name]).tolist()
    return dataclasses.replace(
        data,
        train=data.train[idx],
        train_env=data.train_env[idx],
        train_lengths=data.train_lengths[idx],
        train_raw=[data.train_raw[i] for i in idx],
        train_labels=[labels[i] for i in idx],
    )


@pytest.fixture(scope="session")
def toy():
    return reordered(make_toy_data(seed=0))


@pytest.fixture(scope="session")
def small_toy():
    return reordered(make_toy_data(n_train_per_object=4, n_test_per_object=2, length=120, seed=3))


def random_psd(d: int, rank: int, generator: torch.Generator) -> torch.Tensor:
    f = torch.randn(d, rank, dtype=torch.float64, generator=generator)
    return f @ f.T


def frames_noise_matrix(m, n_obs: int, n: int) -> torch.Tensor:
    """The frames' noise covariance (T' n, T' n), frame-major, formed densely: sigma^2
    rho^|i - j| between frames i and j of one DoF (the AR(1) residual of frame_correlation,
    rho = (kappa - 1) / (kappa + 1); the identity times sigma^2 for kappa = 1), 0 across DoFs.
    The references condition with it directly, where the model whitens its rows."""
    kappa = float(m.prior.frame_correlation)
    rho = (kappa - 1.0) / (kappa + 1.0)
    k = torch.arange(n_obs, dtype=torch.float64)
    corr = rho ** (k[:, None] - k[None, :]).abs()
    return float(m.noise_var) * torch.kron(corr, torch.eye(n, dtype=torch.float64))


def dense_eaip_evidence(m, obs, env, t_star: int):
    """H, y and the noise of eqs 17-19 built densely for an EaIP observing DoFs 0 and 1, in
    standardised coordinates: the position rows from the public DMP operator, interpolated at
    each frame's reference step k (t* - 1) / (T' - 1), and the e* rows of its likelihood."""
    z = (obs - m.loc) / m.scale
    n_obs, t, p = z.shape[0], m.length, m.dmp.n_params
    idx = torch.arange(n_obs, dtype=torch.float64) * (t_star - 1) / (n_obs - 1)
    p0, p1, rpos = m.dmp.rollout_operator(t)
    lo = idx.floor().long().clamp(max=t - 2)
    fr = (idx - lo).unsqueeze(-1)
    rows = rpos[lo] * (1 - fr) + rpos[lo + 1] * fr
    p0i = p0[lo] * (1 - fr[:, 0]) + p0[lo + 1] * fr[:, 0]
    p1i = p1[lo] * (1 - fr[:, 0]) + p1[lo + 1] * fr[:, 0]
    h = torch.zeros(n_obs, 2, 2 * p, dtype=torch.float64)
    for dof in range(2):
        h[:, dof, dof * p : (dof + 1) * p] = rows
    y = z - p0i[:, None] * z[0] - p1i[:, None] * m.start_vel_mean
    lik = m.env_likelihood
    h = torch.cat([h.reshape(-1, 2 * p), lik.weight])
    y = torch.cat([y.reshape(-1), (env - m.env_loc) / m.env_scale - lik.bias])
    noise = torch.block_diag(frames_noise_matrix(m, n_obs, 2), torch.diag(lik.noise_var))
    return h, y, noise


def run_cli(script, *args, cwd=None, check=True):
    """Run one of the package's Hydra commands (``train``, ``evaluate``, ``report``) in a fresh
    Python, as its console script would; ``check`` raises with its output on a non-zero exit."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run(
        [sys.executable, "-m", f"eaip_torch.cli.{Path(script).stem}", *args],
        cwd=cwd or root,
        capture_output=True,
        text=True,
        timeout=300,
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"{script} failed:\n{proc.stdout}\n{proc.stderr}")
    return proc


def _console_scripts() -> dict:
    # the functions the entry points name (eaip_torch.cli.run_train etc.)
    import eaip_torch.cli

    funcs = {n: getattr(eaip_torch.cli, f"run_{n}") for n in ("train", "evaluate", "report")}
    assert all(inspect.isfunction(f) for f in funcs.values()), funcs
    return funcs


CONSOLE_SCRIPTS = _console_scripts()


def cli_in_process(script, *args, cwd=None, check=True):
    """Run one of the package's console scripts (``train``, ``evaluate``, ``report``) in this
    process, through the function its entry point calls (``eaip_torch.cli.run_train`` etc., with
    ``sys.argv``): its exit status and what it printed, as `run_cli` returns them from a fresh
    Python, without the 2-3 s of a Python and torch start. For a run's outputs, messages and exit
    status; what only a fresh process shows (the modules it imports, the launchers' own
    processes, a user's module on PYTHONPATH) needs `run_cli`. ``check`` raises with its output
    on a non-zero exit."""
    import contextlib
    import io
    import subprocess
    import sys
    import warnings
    from pathlib import Path

    name = Path(script).stem
    entry = CONSOLE_SCRIPTS[name]
    out, err = io.StringIO(), io.StringIO()
    saved = sys.argv, warnings.showwarning, os.getcwd()
    argv = [f"eaip-{name}", *map(str, args)]
    sys.argv = list(argv)
    try:
        if cwd is not None:
            os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = entry()
            except SystemExit as done:
                code = done.code
                if isinstance(code, str):  # sys.exit("message") prints it and exits 1
                    print(code, file=sys.stderr)
                    code = 1
    finally:
        sys.argv, warnings.showwarning = saved[:2]
        os.chdir(saved[2])
    proc = subprocess.CompletedProcess(argv, code or 0, out.getvalue(), err.getvalue())
    if check and proc.returncode != 0:
        raise AssertionError(f"{script} failed:\n{proc.stdout}\n{proc.stderr}")
    return proc


class WrappedLinear(EnvironmentLikelihood):
    """A test likelihood built on the linear regression inside it (``inner``, made with
    ``linear``'s arguments): its noise_var and its fit; a subclass gives forward (what h adds
    on top of ``inner``)."""

    def __init__(self, **linear):
        super().__init__()
        self.inner = LinearEnvironmentLikelihood(**linear)

    @property
    def noise_var(self):
        return self.inner.noise_var

    def fit(self, theta, env):
        self.inner.fit(theta, env)
        return self
