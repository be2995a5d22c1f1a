"""Dynamic Movement Primitives (paper eqs 1-4).

Time is normalised: a demonstration of T samples spans s = 0 ... 1, so the sample interval is
``dt = 1 / (T - 1)`` and every derivative is taken with respect to s. The canonical system is
``x(s) = exp(-alpha_x * tau * s)`` (x_0 = 1), and eq 1 reads

    y'' = tau^2 * (alpha_y * (beta_y * (g - y) - y' / tau) + f(x)),   f(x) = phi(x)^T w   (eqs 1-2)

with ``phi_i(x) = psi_i(x) x / sum_j psi_j(x)`` over M Gaussian bases whose centres are equally
spaced in time and whose widths follow the centre spacing.

Per DoF the parameters are theta = [w (M), g], stored with shape (..., D, M + 1).

With fixed gains the DMP is a linear time-invariant system driven by the forcing term, so a
rollout is a linear function of (y0, v0, theta).
[`DMP.rollout_operator`][eaip_torch.dmp.DMP.rollout_operator] builds that map once per time grid;
[`DMP.rollout`][eaip_torch.dmp.DMP.rollout] is one matrix product with it. The same operator is the
position-space observation model of `eaip_torch.primitives`.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import torch
from torch import nn

from ._checks import as_tensor, check_finite, check_int, check_positive, check_rank

DERIVATIVE_METHODS = ("savgol", "finite_difference")


def resample(y, length: int) -> torch.Tensor:
    """Linearly time-scale trajectories ``y`` of shape (..., T_in, D) to (..., length, D).

    The first and last frames are kept; the paper time-scales every demonstration to a common
    length T this way before fitting (Section III-B).
    """
    y = check_finite(as_tensor(y, "y", dtype=None), "y")
    if not y.is_floating_point():
        y = y.to(torch.float64)
    if y.dim() < 2:
        raise ValueError(f"y must have shape (..., T_in, D), got shape {tuple(y.shape)}")
    length = check_int(length, "length", minimum=2)
    t_in = y.shape[-2]
    if t_in < 2:
        raise ValueError(f"y must have at least 2 frames along dim -2, got shape {tuple(y.shape)}")
    pos = torch.linspace(0, t_in - 1, length, dtype=torch.float64, device=y.device)
    lo = pos.floor().long().clamp(max=t_in - 2)
    frac = (pos - lo.to(pos.dtype)).to(y.dtype).unsqueeze(-1)
    return y[..., lo, :] * (1 - frac) + y[..., lo + 1, :] * frac


def default_savgol_window(n_frames: int) -> int:
    """An odd window of about 4% of the sequence (at least 5 frames, at most the sequence)."""
    w = max(5, round(n_frames / 25))
    w += 1 - w % 2
    return min(w, n_frames if n_frames % 2 else n_frames - 1)


@lru_cache(maxsize=64)
def _savgol_matrices(n: int, window: int, order: int) -> tuple[np.ndarray, np.ndarray]:
    """(n, n) matrices giving the first and second derivative (per frame) of a local polynomial
    least-squares fit (Savitzky-Golay). Edge frames use the first/last full window evaluated
    off-centre, so no padding invents data."""
    half = window // 2
    d1 = np.zeros((n, n))
    d2 = np.zeros((n, n))
    offsets = np.arange(-half, half + 1, dtype=np.float64)
    vander = np.vander(offsets, order + 1, increasing=True)  # (window, order+1)
    pinv = np.linalg.pinv(vander)  # coefficients c = pinv @ y_window
    for i in range(n):
        start = min(max(i - half, 0), n - window)
        u = float(i - (start + half))  # evaluation point relative to the window centre
        # d/du and d2/du2 of sum_k c_k u^k at u
        dv = np.array([k * u ** (k - 1) if k >= 1 else 0.0 for k in range(order + 1)])
        ddv = np.array([k * (k - 1) * u ** (k - 2) if k >= 2 else 0.0 for k in range(order + 1)])
        d1[i, start : start + window] = dv @ pinv
        d2[i, start : start + window] = ddv @ pinv
    return d1, d2


def derivatives(
    y: torch.Tensor,
    dt: float,
    method: str = "savgol",
    window: int | None = None,
    order: int = 3,
) -> tuple[torch.Tensor, torch.Tensor]:
    """First and second time derivatives of (..., T, D) trajectories sampled every ``dt``.

    ``method="savgol"`` (default) fits a local polynomial of ``order`` over ``window`` frames:
    measured data (tracked hands, encoders) are noisy and plain differences amplify the noise
    by 1/dt^2 in the acceleration. ``method="finite_difference"`` uses second-order central
    differences (one-sided at the ends) and suits clean synthetic data.
    """
    if method not in DERIVATIVE_METHODS:
        raise ValueError(f"derivative method must be one of {DERIVATIVE_METHODS}, got {method!r}")
    n = y.shape[-2]
    if n < 3:
        raise ValueError(f"derivatives need at least 3 frames, got shape {tuple(y.shape)}")
    if method == "finite_difference":
        v = torch.gradient(y, spacing=dt, dim=-2, edge_order=2)[0]
        a = torch.gradient(v, spacing=dt, dim=-2, edge_order=2)[0]
        return v, a
    w = default_savgol_window(n) if window is None else int(window)
    w = min(w, n if n % 2 else n - 1)
    if w % 2 == 0 or w < 3:
        raise ValueError(f"savgol window must be odd and >= 3, got {window!r}")
    order = min(order, w - 1)
    if n > _DENSE_MAX:
        d1y, d2y = _savgol_banded(y, w, order)
        return d1y / dt, d2y / dt**2
    d1, d2 = _savgol_matrices(n, w, order)
    d1 = torch.as_tensor(d1, dtype=y.dtype, device=y.device)
    d2 = torch.as_tensor(d2, dtype=y.dtype, device=y.device)
    return (d1 @ y) / dt, (d2 @ y) / dt**2


# up to this many frames the derivative and rollout operators are dense (n, n) matrices;
# beyond, they are applied in O(n) memory (a long recording would need n^2 of them)
_DENSE_MAX = 2048


def _savgol_stencils(window: int, order: int) -> tuple[np.ndarray, np.ndarray]:
    """(d1, d2) coefficient rows (window, window) of the Savitzky-Golay derivatives at each
    offset u = -half ... half from the window centre: the rows of `_savgol_matrices`."""
    half = window // 2
    offsets = np.arange(-half, half + 1, dtype=np.float64)
    pinv = np.linalg.pinv(np.vander(offsets, order + 1, increasing=True))
    rows1, rows2 = [], []
    for u in offsets:
        dv = np.array([k * u ** (k - 1) if k >= 1 else 0.0 for k in range(order + 1)])
        ddv = np.array([k * (k - 1) * u ** (k - 2) if k >= 2 else 0.0 for k in range(order + 1)])
        rows1.append(dv @ pinv)
        rows2.append(ddv @ pinv)
    return np.stack(rows1), np.stack(rows2)


def _savgol_banded(y: torch.Tensor, window: int, order: int):
    """What ``_savgol_matrices(n, window, order) @ y`` gives, in O(n) memory: the centred
    stencil as a 1-D convolution over the interior (by FFT), the off-centre stencils at the
    edges."""
    n, half = y.shape[-2], window // 2
    s1, s2 = (
        torch.as_tensor(x, dtype=y.dtype, device=y.device) for x in _savgol_stencils(window, order)
    )
    size = n + window  # no wrap-around
    fy = torch.fft.rfft(y, n=size, dim=-2)
    out = []
    for st in (s1, s2):
        # correlation with the stencil = convolution with it reversed
        k = torch.fft.rfft(st[half].flip(0), n=size)
        full = torch.fft.irfft(fy * k.unsqueeze(-1), n=size, dim=-2)
        mid = full[..., window - 1 : n, :]  # frames half ... n - half - 1
        first = torch.einsum("uw,...wd->...ud", st[:half], y[..., :window, :])
        last = torch.einsum("uw,...wd->...ud", st[half + 1 :], y[..., n - window :, :])
        out.append(torch.cat([first, mid, last], dim=-2))
    return out[0], out[1]


# the constructor arguments: the basis, the operators and every fit depend on them, so they are
# read-only once the DMP is built (a DMP with other values is a new DMP)
_FIXED = (
    "n_basis",
    "alpha_y",
    "beta_y",
    "alpha_x",
    "tau",
    "width_scale",
    "ridge",
    "derivative",
    "savgol_window",
)


class DMP(nn.Module):
    """A discrete DMP over D independent DoFs (eqs 1-4).

    Args:
        n_basis: number M of Gaussian basis functions.
        alpha_y, beta_y: spring-damper gains of eq 1 (beta_y defaults to alpha_y / 4, which is
            critically damped).
        alpha_x: canonical-system decay; ln(100) lets x fall from 1 to 0.01 over the movement.
        tau: time constant of eq 1.
        width_scale: basis width as a multiple of the spacing between neighbouring centres.
        ridge: Tikhonov regulariser of eq 4, relative to the mean diagonal of Phi^T Phi.
        derivative: how [`fit`][eaip_torch.dmp.DMP.fit] differentiates demonstrations (see
            [`derivatives`][eaip_torch.dmp.derivatives]).
        savgol_window: Savitzky-Golay window in frames (None: about 4% of the demonstration).
    """

    def __init__(
        self,
        n_basis: int = 20,
        alpha_y: float = 25.0,
        beta_y: float | None = None,
        alpha_x: float = math.log(100.0),
        tau: float = 1.0,
        width_scale: float = 1.0,
        ridge: float = 1e-8,
        derivative: str = "savgol",
        savgol_window: int | None = None,
    ) -> None:
        super().__init__()
        self.n_basis = check_int(n_basis, "n_basis", minimum=2)
        self.alpha_y = check_positive(alpha_y, "alpha_y")
        self.beta_y = check_positive(alpha_y / 4.0 if beta_y is None else beta_y, "beta_y")
        self.alpha_x = check_positive(alpha_x, "alpha_x")
        self.tau = check_positive(tau, "tau")
        self.width_scale = check_positive(width_scale, "width_scale")
        self.ridge = check_positive(ridge, "ridge", allow_zero=True)
        if derivative not in DERIVATIVE_METHODS:
            raise ValueError(f"derivative must be one of {DERIVATIVE_METHODS}, got {derivative!r}")
        self.derivative = derivative
        if savgol_window is not None:
            check_int(savgol_window, "savgol_window", minimum=3)
        self.savgol_window = savgol_window
        s = torch.linspace(0.0, 1.0, self.n_basis, dtype=torch.float64)
        centres = torch.exp(-self.alpha_x * self.tau * s)
        spacing = (centres[1:] - centres[:-1]).abs()
        spacing = torch.cat([spacing, spacing[-1:]])
        sigma = self.width_scale * spacing
        self.register_buffer("centres", centres)
        self.register_buffer("widths", 0.5 / sigma**2)
        self._owner = None  # set by a model that owns this DMP: the message then names it
        self._built = True

    def __setattr__(self, name, value):
        if name in _FIXED and self.__dict__.get("_built", False):
            if self._owner is not None:
                key = "dmp_ridge" if name == "ridge" else name
                extra = (
                    ", 'env_likelihood': model.env_likelihood"
                    if self._owner == "EnvironmentAdaptiveIP"
                    else ""
                )
                raise AttributeError(
                    f"{self._owner}.dmp.{name} is fixed when the model is built (the fit and "
                    "its predictions depend on it, and config/save would not record a change): "
                    f"build a new model, e.g. {self._owner}(**{{**model.config, {key!r}: "
                    f"{value!r}{extra}}}), and fit it"
                )
            raise AttributeError(
                f"DMP.{name} is fixed when the DMP is built (its basis and operators depend on "
                f"it): build a new DMP(..., {name}={value!r})"
            )
        super().__setattr__(name, value)

    @property
    def n_params(self) -> int:
        """Parameters per DoF: M weights and the goal."""
        return self.n_basis + 1

    def extra_repr(self) -> str:
        return (
            f"n_basis={self.n_basis}, alpha_y={self.alpha_y}, beta_y={self.beta_y}, "
            f"alpha_x={self.alpha_x:.4g}, tau={self.tau}"
        )

    # --- canonical system and basis (eq 2) -------------------------------------------------
    def canonical(self, s: torch.Tensor) -> torch.Tensor:
        """Phase x(s) = exp(-alpha_x tau s) for normalised time s."""
        return torch.exp(-self.alpha_x * self.tau * s)

    def time_of_phase(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised time s at which the canonical system reaches phase x (inverse of eq 5)."""
        return -torch.log(x) / (self.alpha_x * self.tau)

    def basis(self, x: torch.Tensor) -> torch.Tensor:
        """phi(x) of eq 2, shape (..., M): normalised Gaussians times the phase."""
        c = self.centres.to(x)
        h = self.widths.to(x)
        logits = -h * (x.unsqueeze(-1) - c) ** 2
        # softmax == psi / sum(psi), computed stably even far from every centre
        return torch.softmax(logits, dim=-1) * x.unsqueeze(-1)

    def basis_tilde(self, x: torch.Tensor) -> torch.Tensor:
        """Phi~_t = [phi(x_t)^T, alpha_y beta_y] of eq 12, shape (..., M + 1).

        ``Phi~ @ theta`` is the left side of eq 11, i.e. f(x_t) + alpha_y beta_y g."""
        ab = torch.full_like(x, self.alpha_y * self.beta_y).unsqueeze(-1)
        return torch.cat([self.basis(x), ab], dim=-1)

    def time_grid(self, length: int, dtype=torch.float64, device=None) -> torch.Tensor:
        return torch.linspace(0.0, 1.0, length, dtype=dtype, device=device)

    # --- learning (eqs 3-4) ----------------------------------------------------------------
    def forcing_targets(self, y: torch.Tensor, dt: float, goal: torch.Tensor) -> torch.Tensor:
        """Forcing values that reproduce y (eq 3), shape (..., T, D)."""
        yd, ydd = derivatives(y, dt, self.derivative, self.savgol_window)
        a, b, tau = self.alpha_y, self.beta_y, self.tau
        return ydd / tau**2 - a * (b * (goal.unsqueeze(-2) - y) - yd / tau)

    def fit(self, y) -> torch.Tensor:
        """Least-squares weights (eq 4) for trajectories y of shape (..., T, D).

        Batched over every leading dimension and over DoFs. Returns theta of shape
        (..., D, M + 1) = [w, g] per DoF, with g the final position.
        """
        y = check_finite(as_tensor(y, "y"), "y")
        check_rank(y, "y", range(2, 8), "(..., T, D)")
        n = y.shape[-2]
        if n < 3:
            raise ValueError(f"y must have at least 3 frames, got shape {tuple(y.shape)}")
        dt = 1.0 / (n - 1)
        goal = y[..., -1, :]
        f = self.forcing_targets(y, dt, goal)  # (..., T, D)
        phi = self.basis(self.canonical(self.time_grid(n, y.dtype, y.device)))  # (T, M)
        gram = phi.T @ phi
        lam = self.ridge * torch.diagonal(gram).mean()
        chol, info = torch.linalg.cholesky_ex(gram + lam * torch.eye(self.n_basis, dtype=y.dtype))
        if int(info) != 0:
            raise ValueError(
                f"the basis Gram matrix of eq 4 (n_basis={self.n_basis} over T={n} frames) is "
                f"singular with ridge={self.ridge}; give ridge > 0 or at least n_basis frames"
            )
        rhs = phi.T @ f  # (..., M, D)
        w = torch.cholesky_solve(rhs.reshape(self.n_basis, -1) if rhs.dim() == 2 else rhs, chol)
        w = w.transpose(-1, -2)  # (..., D, M)
        return torch.cat([w, goal.unsqueeze(-1)], dim=-1)

    # --- rollout (eq 1) --------------------------------------------------------------------
    def rollout_operator(
        self, length: int, start_time: float = 0.0, dt: float | None = None, dtype=torch.float64
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Linear map of a rollout: ``y_k = p0_k y0 + p1_k v0 + R_k @ theta``.

        The rollout runs on the grid s_k = start_time + k dt, k = 0 .. length-1 (dt defaults to
        1/(length-1) when start_time is 0). Returns (p0 (K,), p1 (K,), R (K, M + 1)).

        Eq 1 is integrated exactly for an input that is held at the average of its values at
        the two ends of each step (a zero-order hold of the trapezoid), which is second-order
        accurate in dt and keeps the whole rollout linear.
        """
        length = check_int(length, "length", minimum=1)
        if dt is None:
            if start_time != 0.0:
                raise ValueError("dt must be given when start_time is not 0")
            dt = 1.0 / max(length - 1, 1)
        # the operator depends on the grid and the (fixed) gains and basis only: cache it, so a
        # rollout is one matrix product. The key holds the basis buffers' memory and version
        # counters: load_state_dict and in-place edits write into the same memory, and bump
        # the version, so a changed basis never meets an operator of the old one
        key = (
            length,
            float(start_time),
            float(dt),
            self.centres.data_ptr(),
            self.widths.data_ptr(),
            self.centres._version,
            self.widths._version,
        )
        cache = self.__dict__.setdefault("_operator_cache", {})
        if key not in cache:
            if len(cache) >= 16:
                cache.clear()
            p0, p1, resp = _lti_operator(self.alpha_y, self.beta_y, self.tau, float(dt), length)
            s = float(start_time) + dt * torch.arange(length, dtype=torch.float64)
            u = self.tau**2 * self.basis_tilde(self.canonical(s))  # (K, M+1) per unit theta
            u_avg = torch.zeros_like(u)
            u_avg[:-1] = 0.5 * (u[:-1] + u[1:])
            if isinstance(resp, tuple):  # a long grid: x_{k+1} = Ad x_k + Bd u_k, O(K) memory
                ad, bd = resp
                r = torch.zeros_like(u_avg)
                state = torch.zeros(2, u_avg.shape[-1], dtype=torch.float64)
                for k in range(1, length):
                    state = ad @ state + bd[:, None] * u_avg[k - 1]
                    r[k] = state[0]
                cache[key] = (p0, p1, r)
            else:
                cache[key] = (p0, p1, resp @ u_avg)
        p0, p1, r = cache[key]
        return p0.to(dtype), p1.to(dtype), r.to(dtype)

    def rollout(
        self,
        theta,
        y0,
        v0=None,
        length: int | None = None,
        start_phase=None,
    ) -> torch.Tensor:
        """Integrate eq 1 from state (y0, v0) with parameters theta.

        Args:
            theta: (..., D, M + 1).
            y0: (..., D) start position; v0: (..., D) start velocity (default 0), per unit of
                normalised time.
            length: number of samples T of the full movement (s = 0 ... 1 in T samples).
            start_phase: optional phase x* (float) at which to resume: the rollout then covers
                s* ... 1 on the same grid spacing, so a robot can continue from the estimated
                phase of its partner.

        Returns positions of shape (..., K, D), K = length when starting at phase 1.
        """
        theta = check_finite(as_tensor(theta, "theta"), "theta")
        if theta.dim() < 2 or theta.shape[-1] != self.n_params:
            raise ValueError(
                f"theta must have shape (..., D, {self.n_params}), got {tuple(theta.shape)}"
            )
        y0 = check_finite(as_tensor(y0, "y0"), "y0")
        if y0.shape[-1] != theta.shape[-2]:
            raise ValueError(f"y0 must have shape (..., {theta.shape[-2]}), got {tuple(y0.shape)}")
        v0 = torch.zeros_like(y0) if v0 is None else check_finite(as_tensor(v0, "v0"), "v0")
        if length is None:
            raise ValueError("length (number of samples of the full movement) is required")
        length = check_int(length, "length", minimum=2)
        dt = 1.0 / (length - 1)
        if start_phase is None:
            k, s0 = length, 0.0
        else:
            x = float(start_phase)
            if not 0.0 < x <= 1.0:
                raise ValueError(f"start_phase must lie in (0, 1], got {start_phase!r}")
            s0 = float(self.time_of_phase(torch.tensor(x, dtype=torch.float64)))
            k = max(round((1.0 - s0) / dt) + 1, 1)
        p0, p1, r = (t.to(theta.device) for t in self.rollout_operator(k, s0, dt, theta.dtype))
        traj = torch.einsum("km,...dm->...kd", r, theta)
        return traj + p0[:, None] * y0.unsqueeze(-2) + p1[:, None] * v0.unsqueeze(-2)


@lru_cache(maxsize=32)
def _lti_operator(
    alpha_y: float, beta_y: float, tau: float, dt: float, length: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Position responses of the spring-damper of eq 1 on a grid of ``length`` steps.

    The spring-damper is time invariant (the basis carries the time), so the result depends on
    the step and the count only. Returns p0 (K,), p1 (K,) (responses to y0 and v0) and the
    strictly lower-triangular Toeplitz matrix (K, K) mapping the held input of each step to
    later positions.
    """
    a = torch.tensor(
        [[0.0, 1.0], [-(tau**2) * alpha_y * beta_y, -tau * alpha_y]], dtype=torch.float64
    )
    aug = torch.zeros(3, 3, dtype=torch.float64)
    aug[:2, :2] = a
    aug[1, 2] = 1.0  # the input enters the acceleration
    e = torch.linalg.matrix_exp(aug * dt)
    ad, bd = e[:2, :2], e[:2, 2]
    powers = torch.empty(length, 2, 2, dtype=torch.float64)
    powers[0] = torch.eye(2, dtype=torch.float64)
    for k in range(1, length):
        powers[k] = powers[k - 1] @ ad
    p0, p1 = powers[:, 0, 0], powers[:, 0, 1]
    h = powers[:, 0, :] @ bd  # h_m = e1^T Ad^m Bd
    if length > _DENSE_MAX:  # the response is applied by recursion: see rollout_operator
        return p0, p1, (ad, bd)
    idx = torch.arange(length)
    lag = idx[:, None] - 1 - idx[None, :]
    resp = torch.where(lag >= 0, h[lag.clamp(min=0)], torch.zeros((), dtype=torch.float64))
    return p0, p1, resp
