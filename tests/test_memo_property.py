"""What predictions keep between calls changes no answer: a model that keeps its tables
(``keep_tables=True``, the default) predicts what the same model forming everything per call
(``keep_tables=False``) predicts, whatever the model, the input and its memory layout, and
whatever state of the environment likelihood the prediction reads."""

import copy

import numpy as np
import pytest
import torch
from conftest import WrappedLinear
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

import eaip_torch as ep


def _demos(s: int, t: int, n: int, seed: int) -> torch.Tensor:
    """S smooth random movements (S, T, N): each DoF a random mix of a sine and a ramp."""
    g = torch.Generator().manual_seed(seed)
    x = torch.linspace(0, 1, t, dtype=torch.float64)[None, :, None]
    a, b = (torch.randn(s, 1, n, generator=g, dtype=torch.float64) for _ in range(2))
    return 10 * (a * torch.sin(3 * x) + b * x) + 0.1 * torch.randn(
        s, t, n, generator=g, dtype=torch.float64
    )


class _Shifted(WrappedLinear):
    """The linear regression plus an offset held in a plain attribute (not a buffer): a
    likelihood that declares no cache_key."""

    def __init__(self):
        super().__init__(noise_var=0.05)
        self.offset = 0.0

    def forward(self, theta):
        return self.inner(theta) + self.offset


@pytest.mark.numeric
def test_a_plain_attribute_of_the_likelihood_changed_after_fit_reaches_the_prediction():
    """h reads a plain attribute that changes after fit: the kept tables answer what the
    per-call maths answers for the likelihood as it is now, never the earlier state."""
    y = _demos(8, 40, 2, seed=1)
    env = torch.linspace(-1, 1, 8, dtype=torch.float64)[:, None]
    model = ep.EnvironmentAdaptiveIP([0], env_likelihood=_Shifted(), noise_var=0.01, n_basis=5)
    model.fit(y, env)
    obs, e = y[0, :15, :1], env[0]
    before = model.predict(obs, e).mean
    model.env_likelihood.offset = 1.0  # one standard deviation of e
    kept = model.predict(obs, e)
    per_call = copy.deepcopy(model)
    per_call.keep_tables = False
    fresh = per_call.predict(obs, e)
    assert float((fresh.mean - before).abs().max()) > 1e-3  # the offset does move it
    assert torch.equal(kept.t_star, fresh.t_star)
    # the kept and per-call maths on the same state: the mean and both bands within the
    # first-order rounding bound of two routes of one solve (_bounds, below)
    assert _errors(kept, fresh, *_bounds(model, obs, e, fresh)) <= 1


# --- the property: memoised == not memoised ---------------------------------------------------
LAYOUTS = ("float64", "float32", "numpy", "fortran numpy", "fortran tensor", "transposed")
EPS = torch.finfo(torch.float64).eps


def _layout(x: torch.Tensor, layout: str):
    """The values of x in one of the forms a user hands in."""
    if layout == "float32":
        return x.float()
    if layout == "numpy":
        return x.numpy()
    if layout == "fortran numpy":
        return np.asfortranarray(x.numpy())
    if layout == "fortran tensor":
        return torch.tensor(np.asfortranarray(x.numpy()))
    if layout == "transposed":  # the same values, transposed back: not C-contiguous
        return x.transpose(-1, -2).contiguous().transpose(-1, -2) if x.dim() > 1 else x[::1]
    return x


@st.composite
def _cases(draw):
    n = draw(st.integers(2, 3))
    observed = draw(st.permutations(range(n)))[: draw(st.integers(1, n))]
    t = draw(st.integers(12, 30))
    return {
        "s": draw(st.integers(2, 12)),
        "t": t,
        "n": n,
        "observed": list(observed),
        "n_basis": draw(st.integers(2, 6)),
        "n_obs": draw(st.integers(3, t)),
        "k": draw(st.sampled_from([0, 1, 2])),  # 0: an IP
        "obs_space": draw(st.sampled_from(["position", "forcing"])),
        "refine": draw(st.sampled_from([0.0, 0.25])),
        "noise_var": draw(st.sampled_from([1e-3, 1e-2, 1e-1])),
        "batch": draw(st.sampled_from([None, 1, 3, 9])),  # 9: the band's batch route
        "layout": draw(st.sampled_from(LAYOUTS)),
        "seed": draw(st.integers(0, 2**16)),
    }


def _model(case):
    y = _demos(case["s"], case["t"], case["n"], case["seed"])
    kw = {
        "noise_var": case["noise_var"],
        "n_basis": case["n_basis"],
        "obs_space": case["obs_space"],
        "phase_refine": case["refine"],
    }
    if not case["k"]:
        return ep.InteractionPrimitive(case["observed"], **kw).fit(y), None
    g = torch.Generator().manual_seed(case["seed"] + 1)
    mix = torch.randn(case["n"], case["k"], generator=g, dtype=torch.float64)
    env = y[:, -1] @ mix + 0.1 * torch.randn(case["s"], case["k"], generator=g, dtype=y.dtype)
    m = ep.EnvironmentAdaptiveIP(case["observed"], env_noise_var=0.05, **kw)
    return m.fit(y, env), env


def _inputs(case, env):
    """The observation (B, T', n) or (T', n) of new movements, and e* (EaIP)."""
    b = case["batch"] or 1
    y = _demos(b, case["t"], case["n"], case["seed"] + 2)[:, : case["n_obs"], case["observed"]]
    e = None if env is None else env.mean(0) + env.std(0) * torch.linspace(-1, 1, b)[:, None]
    if case["batch"] is None:
        return y[0], None if e is None else e[0]
    return y, e


def _bounds(m, x, e, pred):
    """(mean (B, T, N), variance (B, T, N)) bounds on the rounding between two routes of
    the same maths (the kept tables' and the per-call ones: other sums, another factor of
    the same precision).

    Both solve C z = eta, C = I + Lambda (r x r) the posterior precision, from sums of
    m = T' n + k + r terms. A backward-stable route solves (C + dC) z = eta + d_eta with
    |dC| <= g |C| and |d_eta| <= g |H F| |y_w| / sigma, g = eps m, |y_w| the whitened data,
    so that (C >= I) |dz| <= g kappa (|z| + |y_w|) with kappa = kappa(C) <= 1 + |H F|^2 /
    sigma^2 (+ the e* rows'), |H F|^2 <= T' max_t |H_t F|^2. A step's mean moves by
    |g_t| |dz| and its variance g_t^T C^-1 g_t by g kappa |g_t|^2, g_t its rows of the
    rollout ((H F)^T in original units, |g_t|^2 its prior variance). The data: standardised
    frames and the reference bound |y_w| <= sqrt(m) (max |y| + max |reference| + 1) /
    sigma."""
    p = m.prior
    od = list(m.observed_dofs)
    n_obs = x.shape[-2]
    k = 0 if e is None else torch.as_tensor(e).shape[-1]
    size = n_obs * len(od) + k + p.rank
    g = EPS * size
    if p.obs_space == "position":
        rows2 = p.position_factor[od].square().sum((0, 2)).max() / p.noise_var
    else:
        rows2 = (p.forcing_factor[od].square().sum(2) / p.forcing_scale[od, None] ** 2).sum(0).max()
        rows2 = rows2 / p.noise_var
    kappa = 1 + n_obs * float(rows2)
    z_obs, _ = m.standardise_observed(x)
    y_w = size**0.5 * (float(z_obs.abs().max()) + float(p.reference.abs().max()) + 1)
    y_w /= p.noise_var**0.5
    if m.uses_env:
        h0, jac = m.env_likelihood.linearize(p.theta_mean)
        nv = m.env_likelihood.noise_var
        kappa += float(((jac @ p.theta_factor).square().sum(-1) / nv).sum())
        ez = (torch.as_tensor(e, dtype=torch.float64) - m.env_loc) / m.env_scale
        y_w += float(((ez - h0).square() / nv).sum(-1).max()) ** 0.5
    r = p.rank
    prior_var = p.mean_map[:r].square().sum(0).reshape(m.length, m.n_dofs)
    z = pred.latent_mean.norm(dim=-1)  # (B,)
    dz = g * kappa * (z + y_w)
    mean_tol = dz[:, None, None] * prior_var.sqrt()
    var_tol = g * kappa * prior_var
    return mean_tol, var_tol.expand_as(mean_tol)


def _errors(got, want, mean_tol, var_tol):
    """The largest error of got against want as a fraction of its bound (mean, both bands);
    the phases must be equal."""
    assert torch.equal(got.t_star, want.t_star)
    errors = [(got.mean - want.mean).abs()]
    errors += [(got.band(noise) ** 2 - want.band(noise) ** 2).abs() for noise in (True, False)]
    worst = 0.0
    for err, tol in zip(errors, (mean_tol, var_tol, var_tol), strict=True):
        err, tol = torch.broadcast_tensors(err, tol)
        # a bound of 0 (the start, which every route fixes) holds to the bit
        frac = torch.where(tol > 0, err / tol, torch.where(err > 0, torch.inf, 0.0))
        worst = max(worst, float(frac.max()))
    return worst


def _compare(m, per_call, case, x, e):
    """The largest error fraction of m's prediction of x (e*) against per_call's, cold and
    then warm (the second reads what the first kept)."""
    lay = case["layout"]
    xi, ei = _layout(x, lay), None if e is None else _layout(e, lay)
    want = per_call.predict(xi, ei)
    bounds = _bounds(m, x, e, want)
    return max(_errors(m.predict(xi, ei), want, *bounds) for _ in range(2))


def _run(case):
    """The largest error fraction of the kept predictions of one case against per call:
    the input, then (batched) one item alone after the batch kept its tables, then (EaIP)
    the same after an in-place edit of the likelihood, which the kept tables must see."""
    m, env = _model(case)
    per_call = copy.deepcopy(m)
    per_call.keep_tables = False
    x, e = _inputs(case, env)
    worst = _compare(m, per_call, case, x, e)
    if case["batch"]:
        worst = max(worst, _compare(m, per_call, case, x[0], None if e is None else e[0]))
    if e is not None:
        for model in (m, per_call):
            model.env_likelihood.bias.add_(0.5)  # half a standard deviation of e
        worst = max(worst, _compare(m, per_call, case, x, e))
    return worst


# cases that once failed: the kept single search with S = 2 (latent rank 1) and two observed
# DoFs read its table with .view; a Fortran-ordered batch of one
_RANK_ONE = {
    "s": 2,
    "t": 12,
    "n": 2,
    "observed": [0, 1],
    "n_basis": 2,
    "n_obs": 3,
    "k": 0,
    "obs_space": "position",
    "refine": 0.0,
    "noise_var": 1e-3,
    "batch": None,
    "layout": "float64",
    "seed": 0,
}
_FORTRAN = {**_RANK_ONE, "s": 5, "k": 1, "refine": 0.25, "batch": 1, "layout": "fortran numpy"}


@settings(
    derandomize=True,
    max_examples=25,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)
@example(_RANK_ONE)
@example(_FORTRAN)
@given(_cases())
def test_kept_tables_answer_what_the_per_call_maths_answers(case):
    """Over random small IPs and EaIPs (S, DoFs, basis, observed length, position or forcing
    space, with or without the t* search), inputs as float64, float32, numpy, Fortran-ordered
    or transposed arrays, single or batched: the kept tables' prediction (cold and warm) has
    the per-call one's t*, and its mean and both bands within the rounding bound of
    :func:`_bounds` (measured at most 0.006 of it over 550 random cases)."""
    assert _run(case) <= 1.0
