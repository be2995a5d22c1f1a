"""Frame-by-frame prediction at control rate (paper eqs 5, 9-14, 17-19, as a stream).

A robot that works with a person calls its model at the camera's rate (say 30 Hz) while the
person moves. :meth:`InteractionPrimitive.predict` redoes the whole observation every call; a
:class:`StreamingPredictor` keeps two running summaries instead and updates each with the new
frame only, so a call costs the same at frame 5 as at frame 5000 and its memory does not grow:

* **Phase (eq 5).** The last row D[k, :] of the open-end DTW between the frames so far and the
  reference (T values). A new frame adds one row: O(T) work (see
  :func:`eaip_torch.phase._dtw_extend`). The phase and t* are those :func:`estimate_phase`
  gives on all frames so far, with the model's ``phase_features``, ``phase_normalize`` and
  ``phase_rate_weight``. The likelihood refinement of t* (``phase_refine``) re-places every
  past frame, which a stream cannot do in O(1); it is not applied here.
* **Posterior (eqs 9-14, 17-19).** The information that the frames carry about the latent
  coordinates z of the prior theta = mu + F z (r = S dimensions, see
  :func:`eaip_torch.gaussian.condition_latent`): Lambda = sum_k W_k^T W_k / sigma^2 and
  eta = sum_k W_k^T r_k / sigma^2 over the frames' rows W_k = H_k F and residuals r_k. A new
  frame adds its n rows: O(n r^2). The posterior precision is C = I + Lambda (+ the e* rows).

**Where a frame is placed.** Each frame's rows are built once, when it arrives, at the
reference index its arrival implies: frame 0 at the reference's first frame (the DTW start is
tied there), and frame k > 0 at t*_k - 1, the end of the open-end DTW match of frames 0 ... k,
i.e. the reference frame that frame k is aligned with at that moment. The placement is then
fixed: later frames never move it. This is what makes the update O(1) per frame, and it is the
one way the result differs from :meth:`InteractionPrimitive.predict`, which spreads all T'
frames evenly over 1 ... t* of the final estimate. Given the same placements, the two are the
same conditioning: the stream's posterior equals :func:`condition_latent` (and the dense
:func:`condition_gaussian`) on all frames at once, to rounding.

**Which fit a stream uses.** A stream keeps the fitted state (``model.prior``) that was
current when it was made or last :meth:`~StreamingPredictor.reset`: a refit of the model
meanwhile does not touch the movement in progress (it is predicted whole from the old fit),
and the next :meth:`~StreamingPredictor.reset` starts the next movement on the new fit.

Only the position-space observation model (``obs_space="position"``, the default) streams:
the forcing-space model needs second derivatives of the observation over a window. For an EaIP
the e* rows are added at prediction time, relinearised ``env_iterations`` times exactly as
:meth:`InteractionPrimitive.predict` does.

A 30 Hz control loop (one intra-op thread keeps the latency steady: at these sizes threads
only add synchronisation, and they stall when the machine is busy)::

    import torch
    from eaip_torch.streaming import StreamingPredictor

    torch.set_num_threads(1)

    stream = StreamingPredictor(model, env=object_height)    # env: EaIP only
    while person_is_moving():
        stream.observe(read_hand_positions())                # (n,) in the model's units
        pred = stream.predict()                              # pred.mean (T, N), pred.std
        robot.track(pred.mean[:, robot_dofs], phase=pred.phase)
    stream.reset()                                           # next interaction
"""

from __future__ import annotations

import torch

from . import engine
from . import evidence as ev
from ._checks import as_tensor, check_posterior, warn_env_range
from .phase import _dtw_extend, _frame_features, _phase_from_row, _sq_dist
from .primitives import InteractionPrimitive, Prediction


class StreamingPredictor:
    """Predict from a stream of frames of the partner's DoFs, one frame at a time.

    Args:
        model: a fitted :class:`InteractionPrimitive` or :class:`EnvironmentAdaptiveIP` with
            ``obs_space="position"``.
        env: e* of shape (k,), required by an EaIP (fixed for the stream), ignored by an IP.
        start: optional (N,) start positions of every DoF in original units; by default the
            observed DoFs start at their first frame and the others at the demonstrations'
            mean start, as in :meth:`InteractionPrimitive.predict`.

    Per frame, :meth:`observe` costs O(T + n r^2) and :meth:`predict` O(r^3 + T N r); the state
    is O(T + r^2) whatever the number of frames. The stream uses the model's fit as it was at
    construction or the last :meth:`reset` (see the module docstring).
    """

    def __init__(self, model: InteractionPrimitive, env=None, start=None) -> None:
        if not isinstance(model, InteractionPrimitive):
            raise TypeError(
                f"model must be an InteractionPrimitive or EnvironmentAdaptiveIP, got "
                f"{type(model).__name__}"
            )
        model._require_fitted()
        if model.obs_space != "position":
            raise ValueError(
                f"StreamingPredictor needs obs_space='position', got {model.obs_space!r}: the "
                "forcing-space model differentiates the observation over a window"
            )
        self.model = model
        self._od = list(model.observed_dofs)
        if start is not None:
            st = as_tensor(start, "start", dtype=model.prior.loc.dtype)
            if st.shape != (model.n_dofs,):
                raise ValueError(f"start must have shape ({model.n_dofs},), got {tuple(st.shape)}")
        self._start_arg = start
        self._env = env
        self.reset()

    def _use_prior(self, prior) -> None:
        """Take the fitted state ``prior`` for the next movement: everything derived from it."""
        od = self._od
        dtype = prior.loc.dtype
        start = self._start_arg
        if start is not None:
            st = as_tensor(start, "start", dtype=dtype)
            start = prior.start_positions(torch.zeros(1, len(od), dtype=dtype), st)
        self._start = start
        # validates e*; the e* term's information at the prior mean (None for an IP)
        self._ez = prior.check_env(self._env, 1) if prior.uses_env else None
        if self._ez is not None:
            warn_env_range(self.model, as_tensor(self._env, "env"))
        self._env_info = None if self._ez is None else ev.environment(prior, self._ez)
        self._loc, self._scale = prior.obs_loc, prior.obs_scale
        t = prior.length
        # the reference's features and the observation's velocity scale, as estimate_phase
        # computes them for model.predict
        self._ref_features = prior.ref_features
        self._per_frame = (t - 1) / prior.rate
        self._phase_kw = {
            "alpha_x": prior.dmp.alpha_x,
            "tau": prior.dmp.tau,
            "normalize": prior.phase_normalize,
            "rate": prior.rate,
            "rate_weight": prior.phase_rate_weight,
        }
        self._prior = prior

    # --- state ------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget every frame: the next :meth:`observe` starts a new movement, on the model's
        current fit."""
        self._use_prior(self.model.prior)
        r = self._prior.rank
        dtype = self._prior.loc.dtype
        self._n = 0
        self._first = None  # (n,) first frame, standardised: the DTW start and y0
        self._prev = None  # (n,) latest frame, standardised: velocity features
        self._row = None  # (T,) open-end DTW row D[k, :]
        self._phase = None  # PhaseEstimate of the frames so far
        self._placed = None  # reference index of the latest frame's rows
        self._lam = torch.zeros(r, r, dtype=dtype)  # sum W^T W / sigma^2 over the frames
        self._eta = torch.zeros(r, dtype=dtype)  # sum W^T resid / sigma^2
        self._cached = None

    @property
    def prior(self):
        """The fitted state this movement is predicted from."""
        return self._prior

    @property
    def n_frames(self) -> int:
        """Frames observed since construction or the last :meth:`reset`."""
        return self._n

    @property
    def t_star(self) -> torch.Tensor | None:
        """Current t* (reference frames matched, 1 ... T), or None before the first frame."""
        return None if self._phase is None else self._phase.t_star

    @property
    def phase(self) -> torch.Tensor | None:
        """Current phase x* = exp(-alpha_x tau t*/T) of eq 5, or None before the first frame."""
        return None if self._phase is None else self._phase.phase

    @property
    def last_placement(self) -> int | None:
        """Reference index (0 ... T-1) at which the latest frame was placed."""
        return self._placed

    # --- the stream -------------------------------------------------------------------------
    def _check_frame(self, frame) -> torch.Tensor:
        n = len(self._od)
        y = as_tensor(frame, "frame", dtype=self._prior.loc.dtype)
        if y.shape != (n,):
            raise ValueError(
                f"frame must have shape ({n},) (one frame of observed_dofs {self._od}), got "
                f"shape {tuple(y.shape)}"
            )
        if not bool(torch.isfinite(y).all()):
            raise ValueError(f"frame contains NaN or inf: {y.tolist()} (shape ({n},))")
        return y

    def observe(self, frame) -> StreamingPredictor:
        """Ingest one frame (n,) of the observed DoFs in original units; returns ``self``.

        Updates the DTW row and t*, places the frame at its reference index (see the module
        docstring) and adds its rows' information (:func:`eaip_torch.evidence.information`).
        A frame that is not a finite numeric (n,) array raises a TypeError or ValueError and
        leaves the state unchanged.
        """
        z = (self._check_frame(frame) - self._loc) / self._scale
        prior = self._prior
        first = z if self._n == 0 else self._first
        prev = z if self._n == 0 else self._prev
        feat = _frame_features(z, first, prev, prior.phase_features, self._per_frame)
        cost = _sq_dist(feat.unsqueeze(0), self._ref_features)  # (1, T)
        row = torch.cumsum(cost[0], dim=-1) if self._n == 0 else _dtw_extend(self._row, cost)
        pe = _phase_from_row(row, self._n + 1, **self._phase_kw)
        # frame 0 sits where the DTW start is tied; frame k > 0 at the end of its match
        placed = 0 if self._n == 0 else int(pe.t_star) - 1
        info = ev.information(*prior.position_rows_at_frame(z, placed, first))
        # commit only once everything has been computed
        self._lam, self._eta = self._lam + info.lam, self._eta + info.eta
        self._row, self._phase, self._placed = row, pe, placed
        self._first, self._prev = first, z
        self._n += 1
        self._cached = None
        return self

    def predict(self) -> Prediction:
        """The prediction from every frame so far: a :class:`Prediction` with ``mean`` (T, N) in
        original units, ``std`` (T, N), ``phase`` and ``t_star`` (0-dim), ``posterior`` and
        :meth:`~Prediction.sample`. Repeated calls without a new frame return the same object.
        """
        if self._n == 0:
            raise RuntimeError("StreamingPredictor.predict needs a frame first: call observe()")
        if self._cached is not None:
            return self._cached
        prior = self._prior
        zero = torch.zeros(1, dtype=self._eta.dtype)
        frames = ev.Information(self._lam[None], self._eta[None], zero, zero, 0)
        # eq 14 through the same function as predict (e* relinearised as it does)
        z_mean, chol = engine.conditioned(prior, frames, self._ez, self._env_info)
        z_mean = check_posterior(z_mean, self._first)  # never a silent NaN/inf
        if self._start is not None:
            mean = prior.mean_trajectory(self._start, z_mean)[0]
        else:
            mean = prior.mean_default_start(z_mean, self._first[None])[0]
        pe = self._phase
        self._cached = Prediction(mean, pe.phase, pe.t_star, prior, z_mean, chol, True)
        return self._cached
