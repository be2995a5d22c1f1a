"""Frame-by-frame prediction at control rate (paper eqs 5, 9-14, 17-19, as a stream).

A robot that works with a person calls its model at the camera's rate (say 30 Hz) while the
person moves. [`InteractionPrimitive.predict`][eaip_torch.primitives.InteractionPrimitive.predict]
redoes the whole observation every call; a
[`StreamingPredictor`][eaip_torch.streaming.StreamingPredictor] keeps two running summaries instead
and updates each with the new frame only, so a call costs the same at frame 5 as at frame 5000 and
its memory does not grow:

* **Phase (eq 5).** The last row D[k, :] of the open-end DTW between the frames so far and the
  reference (T values). A new frame adds one row: O(T) work (see
  [`dtw_extend`][eaip_torch.phase.dtw_extend]). The phase and t* (and the cost over the
  reference, ``phase_cost``) are those [`estimate_phase`][eaip_torch.phase.estimate_phase]
  gives on all frames so far, with the model's ``phase_features``, ``phase_normalize`` and
  ``phase_rate_weight``. The likelihood refinement of t* (``phase_refine``) re-places every
  past frame, which a stream cannot do in O(1); it is not applied here.
* **Posterior (eqs 9-14, 17-19).** The information that the frames carry about the latent
  coordinates z of the prior theta = mu + F z (r = S dimensions, see
  [`condition_latent`][eaip_torch.gaussian.condition_latent]): Lambda = sum_k W_k^T W_k / sigma^2
  and eta = sum_k W_k^T r_k / sigma^2 over the frames' rows W_k = H_k F and residuals r_k. A new
  frame adds its n rows: O(n r^2). The posterior precision is C = I + Lambda (+ the e* rows).

**Where a frame is placed.** Each frame's rows are built once, when it arrives, at the
reference index its arrival implies: frame 0 at the reference's first frame (the DTW start is
tied there), and frame k > 0 at t*_k - 1, the end of the open-end DTW match of frames 0 ... k,
i.e. the reference frame that frame k is aligned with at that moment, or at frame k - 1's
placement if that is later. Placements therefore never run backwards: under sensor noise the
open end of the match jitters, and frames placed where it fell back would tell the posterior
that the partner went back along the movement. The placement is then
fixed: later frames never move it. This is what makes the update O(1) per frame. The result
differs from [`InteractionPrimitive.predict`][eaip_torch.primitives.InteractionPrimitive.predict]
on the same frames in these ways: ``predict`` spreads all T' frames evenly over 1 ... t* of its
final estimate (frames past T then crowd the reference, where a stream places them at its last
frame); its t* comes from its phase search (``phase_search``), the stream's from open-end DTW;
and the robot states a stream observes are evidence at their frames' placements, where
``predict(..., robot=q)`` takes the latest one only, as the robot's present. Given the same
placements and no robot states, the two are the same conditioning: the stream's posterior equals
[`condition_latent`][eaip_torch.gaussian.condition_latent] (and the dense
[`condition_gaussian`][eaip_torch.gaussian.condition_gaussian]) on all frames at once, to rounding.

**Which fit a stream uses.** A stream keeps the fitted state (``model.prior``) that was
current when it was made or last [`reset`][eaip_torch.streaming.StreamingPredictor.reset]: a refit
of the model meanwhile does not touch the movement in progress (it is predicted whole from the old
fit), and the next [`reset`][eaip_torch.streaming.StreamingPredictor.reset] starts the next movement
on the new fit.

**Via-points and the robot's own state.** Standing via-points
([`add_via`][eaip_torch.streaming.StreamingPredictor.add_via],
[`remove_via`][eaip_torch.streaming.StreamingPredictor.remove_via]) are positions of given DoFs at
given steps of the predicted trajectory that every prediction of the stream passes through, as in
[`Prediction.condition`][eaip_torch.primitives.Prediction.condition]; they may be added or removed
between any two frames. Their information is formed once, when first needed after a change, and
added at prediction time. The robot's measured joint state (``observe(frame, robot=q)``) is its
executed prefix: at frame 0 it becomes the robot DoFs' start (unless ``start`` was given), and at
frame k > 0 it is placed where the partner's frame k is placed, as position rows of the robot DoFs,
so the prediction continues from where the robot actually is. Both add r x r information, O(n r^2)
per frame, and keep the state flat in the number of frames.

Only the position-space observation model (``obs_space="position"``, the default) streams:
the forcing-space model needs second derivatives of the observation over a window. For an EaIP
the e* rows are added at prediction time, relinearised ``env_iterations`` times exactly as
[`InteractionPrimitive.predict`][eaip_torch.primitives.InteractionPrimitive.predict] does.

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

import functools
import threading

import torch

from . import conditioning as cond
from . import engine, present
from . import evidence as ev
from ._checks import as_tensor, check_posterior, warn_env_range
from .phase import _dtw_extend, _frame_features, _phase_from_row, _sq_dist
from .primitives import InteractionPrimitive, Prediction


def _in_turn(method):
    """``method`` of a stream, run while it holds the stream's lock: one thread may observe
    while another predicts (a camera's and a controller's), each call seeing the stream as a
    whole frame left it."""

    @functools.wraps(method)
    def in_turn(self, *args, **kwargs):
        with self._lock:
            return method(self, *args, **kwargs)

    return in_turn


class _TakesTurns:
    """A stream whose calls take turns on its ``_lock`` (made in its ``__init__``; see
    `_in_turn`): a copy, deep copy or unpickled stream has a lock of its own."""

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        del state["_lock"]
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.RLock()


class StreamingPredictor(_TakesTurns):
    """Predict from a stream of frames of the partner's DoFs, one frame at a time.

    Args:
        model: a fitted [`InteractionPrimitive`][eaip_torch.primitives.InteractionPrimitive] or
            [`EnvironmentAdaptiveIP`][eaip_torch.primitives.EnvironmentAdaptiveIP] with
            ``obs_space="position"``.
        env: e* of shape (k,) (a number where k = 1), required by an EaIP (fixed for the
            stream), ignored by an IP.
        start: optional (N,) start positions of every DoF in original units; by default the
            observed DoFs start at their first frame and the others at the demonstrations'
            mean start (or at the robot's measured state at frame 0), as in
            [`InteractionPrimitive.predict`][eaip_torch.primitives.InteractionPrimitive.predict].
        robot_dofs: the DoFs whose measured state ``observe(frame, robot=...)`` takes; by
            default every DoF that is not observed.
        robot_noise_var: the noise variance of that measured state, relative to each DoF's
            variance; by default the model's ``noise_var``.

    Per frame, [`observe`][eaip_torch.streaming.StreamingPredictor.observe] costs O(T + n r^2) and
    [`predict`][eaip_torch.streaming.StreamingPredictor.predict] O(r^3 + T N r); the state is O(T +
    r^2) whatever the number of frames. The stream uses the model's fit as it was at construction or
    the last [`reset`][eaip_torch.streaming.StreamingPredictor.reset] (see the module docstring).

    What the stream is given (``env``, ``start``,
    [`add_via`][eaip_torch.streaming.StreamingPredictor.add_via]'s values) is copied: editing the
    caller's tensors afterwards changes nothing. Frames, the robot's state, ``start`` and via-point
    values far outside the demonstrations' range warn or are refused as the model's
    ``plausible_range`` and ``strict_inputs`` say, naming the argument and the DoF; a via-point that
    contradicts a standing one at the same step and DoF is refused.

    One thread may feed the stream while another reads it: ``observe``, ``predict``, ``reset``
    and the via-point calls take turns, so a prediction is always that of the frames observed
    when it began, and the next ``predict`` after a frame is that frame's.
    """

    def __init__(
        self,
        model: InteractionPrimitive,
        env=None,
        start=None,
        robot_dofs=None,
        robot_noise_var: float | None = None,
    ) -> None:
        self._lock = threading.RLock()  # the calls take turns (see the class docstring)
        if not isinstance(model, InteractionPrimitive):
            raise TypeError(
                f"model must be an InteractionPrimitive or EnvironmentAdaptiveIP, got "
                f"{type(model).__name__}"
            )
        model._require_predictable()
        if model.obs_space != "position":
            raise ValueError(
                f"StreamingPredictor needs obs_space='position', got {model.obs_space!r}: the "
                "forcing-space model differentiates the observation over a window"
            )
        self.model = model
        self._od = list(model.observed_dofs)
        if start is not None:
            # a copy: what the stream was given stays put whatever the caller does with it
            start = as_tensor(start, "start", dtype=model.prior.loc.dtype).clone()
            if start.shape != (model.n_dofs,):
                raise ValueError(
                    f"start must have shape ({model.n_dofs},), got {tuple(start.shape)}"
                )
        self._start_arg = start
        if model.uses_env:
            if env is None:
                raise ValueError(
                    f"env (e*) is required by StreamingPredictor for an EnvironmentAdaptiveIP: "
                    f"shape ({model.prior.env_dim},), fixed for the stream"
                )
            env = as_tensor(env, "env", dtype=model.prior.loc.dtype).clone()
        self._env = env if model.uses_env else None
        has_robot = robot_dofs is not None or len(model.observed_dofs) < model.n_dofs
        self._robot_dofs = (
            cond.check_dofs(robot_dofs, model.n_dofs, model.observed_dofs, "robot_dofs")
            if has_robot
            else []
        )
        # the DoFs given (None: those the partner's frames do not give, of each fit)
        self._robot_dofs_arg = None if robot_dofs is None else list(self._robot_dofs)
        both = sorted(set(self._robot_dofs) & set(self._od))
        if both:
            raise ValueError(
                f"robot_dofs must not include observed DoFs (the partner's frames give them), "
                f"got {both} of observed_dofs {self._od}"
            )
        self._robot_noise_arg = (
            None
            if robot_noise_var is None
            else cond.check_noise(robot_noise_var, "robot_noise_var")
        )
        # handle -> (steps (K,), dofs, values (1, K, n) in original units, noise)
        self._vias: dict[int, tuple] = {}
        # handle -> (which of its steps were given from the end (K,) bool, the length then)
        self._via_ends: dict[int, tuple] = {}
        self._next_via = 0
        self.reset()

    def _input_range(self, prior):
        """The `InputRange` the stream's frames, start and robot states are checked against:
        the fitted state's (a mixture's components use the mixture's)."""
        return prior.input_range

    def _warn_env(self) -> None:
        """Warn, once per model, of an e* far outside the training environments."""
        warn_env_range(self.model, self._env)

    def _use_prior(self, prior) -> None:
        """Take the fitted state ``prior`` for the next movement: everything derived from it,
        formed and checked first and then taken whole (a refit the stream cannot take leaves
        it as it was)."""
        od = self._od
        dtype = prior.loc.dtype
        new: dict = {}
        if self._robot_dofs_arg is None:  # the DoFs the partner's frames do not give
            rd = [d for d in range(prior.n_dofs) if d not in set(od)]
        else:
            bad = [d for d in self._robot_dofs_arg if not 0 <= d < prior.n_dofs]
            if bad:
                raise ValueError(
                    f"robot_dofs {bad} do not exist in the model's fit of {prior.n_dofs} DoFs; "
                    "build a new StreamingPredictor for it"
                )
            rd = list(self._robot_dofs_arg)
        start = self._start_arg
        if start is not None:
            if start.shape != (prior.n_dofs,):
                raise ValueError(
                    f"start has shape {tuple(start.shape)}, but the model's fit has "
                    f"{prior.n_dofs} DoFs; build a new StreamingPredictor with its start"
                )
            st = start.to(dtype)
            start = prior.start_positions(torch.zeros(1, len(od), dtype=dtype), st)
        rng = self._input_range(prior)
        if start is not None and rng is not None:
            rng.check("start", st)
        # validates e*; the e* term's information at the prior mean (None for an IP)
        ez = prior.check_env(self._env, 1) if prior.uses_env else None
        if self._robot_noise_arg is not None and rd:
            steps = torch.arange(1, prior.length)
            cond.check_via_noise(prior, steps, rd, self._robot_noise_arg, "robot_noise_var")
        new["_robot_dofs"], new["_robot_key"] = rd, tuple(rd)
        new["_rng"], new["_start"], new["_ez"] = rng, start, ez
        new["_env_info"] = None if ez is None else ev.environment(prior, ez)
        new["_loc"], new["_scale"] = prior.obs_loc, prior.obs_scale
        new["_robot_loc"], new["_robot_scale"] = prior.loc[rd], prior.scale[rd]
        robot_noise = torch.as_tensor(
            prior.noise_var if self._robot_noise_arg is None else self._robot_noise_arg,
            dtype=dtype,
        )
        # 1 / sqrt of the robot rows' noise (n_r,): their rows and residuals are whitened by it
        isd = robot_noise.rsqrt().expand(len(rd)).contiguous()
        new["_robot_isd"] = isd
        # the robot DoFs' whitened rows at every step, (T, n_r, r), and
        # [H mu + p1 v0 | p0] (T, n_r + 1)
        new["_robot_rows"] = (prior.position_factor[rd].transpose(0, 1) * isd[:, None]).contiguous()
        new["_robot_aux"] = torch.cat(
            [
                prior.position_mean[rd].T + prior.p1[:, None] * prior.start_vel_mean[rd],
                prior.p0[:, None],
            ],
            dim=1,
        )
        t = prior.length
        # the reference's features and the observation's velocity scale, as estimate_phase
        # computes them for model.predict
        new["_ref_features"] = prior.ref_features
        new["_per_frame"] = (t - 1) / prior.rate
        new["_phase_kw"] = {
            "alpha_x": prior.dmp.alpha_x,
            "tau": prior.dmp.tau,
            "normalize": prior.phase_normalize,
            "rate": prior.rate,
            "rate_weight": prior.phase_rate_weight,
        }
        new["_prior"] = prior
        self.__dict__.update(new)  # everything checked: taken whole
        if ez is not None:
            self._warn_env()

    # --- state ------------------------------------------------------------------------------
    @_in_turn
    def reset(self) -> None:
        """Forget every frame: the next [`observe`][eaip_torch.streaming.StreamingPredictor.observe]
        starts a new movement, on the model's
        current fit. Standing via-points stay
        ([`clear_vias`][eaip_torch.streaming.StreamingPredictor.clear_vias] drops them)."""
        prior = self.model.prior
        # the standing via-points on the new fit's steps: those given from the end (-1, the
        # goal) stay there; the others beyond a shorter fit are refused
        vias, ends = {}, getattr(self, "_via_ends", {})
        for h, (t, d, v, nv) in getattr(self, "_vias", {}).items():
            from_end, length = ends[h]
            t = torch.where(from_end, t - length + prior.length, t)
            if int(t.max()) >= prior.length or int(t.min()) < 1:
                raise ValueError(
                    f"via-point {h} has steps {t.tolist()} beyond the refit model's "
                    f"{prior.length} steps; remove_via({h}) first"
                )
            vias[h] = (t, d, v, nv)
        self._use_prior(prior)
        if vias:
            self._vias.update(vias)
            self._via_ends = {h: (e, prior.length) for h, (e, _) in ends.items()}
        r = self._prior.rank
        dtype = self._prior.loc.dtype
        self._n = 0
        self._first = None  # (n,) first frame, standardised: the DTW start and y0
        self._prev = None  # (n,) latest frame, standardised: velocity features
        self._row = None  # (T,) open-end DTW row D[k, :]
        self._phase = None  # PhaseEstimate of the frames so far
        self._placed = None  # reference index of the latest frame's rows
        self._frame_prev = None  # (rows, residual) of the latest frame, before whitening
        self._lam = torch.zeros(r, r, dtype=dtype)  # sum W^T W / sigma^2 over the frames
        self._eta = torch.zeros(r, dtype=dtype)  # sum W^T resid / sigma^2
        self._y0 = None  # (1, N) standardised start of every DoF, fixed at frame 0
        self._robot_base = None  # (T, n_r) the robot rows' whitened offsets from that start
        self._robot_start = False  # whether the robot's measured state set the start
        self._robot_frames = 0
        self._via_info = None  # the standing via-points' Information (formed on demand)
        self._recent = []  # the last frames (standardised) and their placements: the present
        self._last_q = None  # the robot's standardised state at the latest frame, if given
        self._last_q_frame = -1  # ... and that frame's index
        self._cached = None

    @property
    def prior(self):
        """The fitted state this movement is predicted from."""
        return self._prior

    @property
    def n_frames(self) -> int:
        """Frames observed since construction or the last
        [`reset`][eaip_torch.streaming.StreamingPredictor.reset]."""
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
    def phase_cost(self) -> torch.Tensor | None:
        """(T,) the cost of ending the frames so far at each reference frame 1 ... T, as
        [`estimate_phase`][eaip_torch.phase.estimate_phase] gives it on all of them
        (``PhaseEstimate.cost``: the open-end DTW cost, normalised and with the rate term as
        the model's phase settings say); ``t_star`` is where it is least. None before the
        first frame. A copy."""
        return None if self._phase is None else self._phase.cost.clone()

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
        rng, od = self._rng, self._prior.observed_dofs
        if rng is None or not rng.passes(y, od):  # (one pass: plausible frames are finite)
            if not bool(torch.isfinite(y).all()):
                raise ValueError(f"frame contains NaN or inf: {y.tolist()} (shape ({n},))")
            if rng is not None:
                rng.check("frame", y, od)
        return y

    def _check_robot(self, robot) -> torch.Tensor:
        n = len(self._robot_dofs)
        if n == 0:
            raise ValueError("robot: this stream has no robot DoFs (every DoF is observed)")
        q = as_tensor(robot, "robot", dtype=self._prior.loc.dtype)
        if q.dim() == 0 and n == 1:
            q = q.reshape(1)  # one robot DoF, given as a number
        if q.shape != (n,):
            raise ValueError(
                f"robot must have shape ({n},) (the measured state of robot_dofs "
                f"{self._robot_dofs}), got shape {tuple(q.shape)}"
            )
        rng = self._rng
        if rng is None or not rng.passes(q, self._robot_key):
            if not bool(torch.isfinite(q).all()):
                raise ValueError(f"robot contains NaN or inf: {q.tolist()} (shape ({n},))")
            if rng is not None:
                rng.check("robot", q, self._robot_key)
        return (q - self._robot_loc) / self._robot_scale

    @_in_turn
    def observe(self, frame, robot=None) -> StreamingPredictor:
        """Ingest one frame (n,) of the observed DoFs in original units; returns ``self``.

        Updates the DTW row and t*, places the frame at its reference index (see the module
        docstring) and adds its rows' information (`information`).
        ``robot``: optionally the robot's measured state (n_r,) of ``robot_dofs`` at this
        frame, in original units: at frame 0 the robot DoFs' start (unless ``start`` was
        given), later position rows of those DoFs at the frame's placement. An input that is
        not a finite numeric array of its shape raises a TypeError or ValueError and leaves
        the state unchanged.
        """
        z = (self._check_frame(frame) - self._loc) / self._scale
        q = None if robot is None else self._check_robot(robot)
        prior = self._prior
        first = z if self._n == 0 else self._first
        prev = z if self._n == 0 else self._prev
        feat = _frame_features(z, first, prev, prior.phase_features, self._per_frame)
        cost = _sq_dist(feat.unsqueeze(0), self._ref_features)  # (1, T)
        row = torch.cumsum(cost[0], dim=-1) if self._n == 0 else _dtw_extend(self._row, cost)
        pe = _phase_from_row(row, self._n + 1, **self._phase_kw)
        # frame 0 sits where the DTW start is tied; frame k > 0 at the end of its match, or
        # at the previous frame's placement if that is later: a phase never runs backwards,
        # where the open end of noisy frames' matches does
        placed = 0 if self._n == 0 else max(int(pe.t_star) - 1, self._placed)
        frame_rows, frame_resid, _ = prior.position_rows_at_frame(z, placed, first)
        rows_w, resid_w = frame_rows, frame_resid
        if self._n:
            # the frames' AR(1) whitening (FittedPrior.position_rows): this frame's innovation
            # on the previous one, each at its own placement (the identity for kappa = 1)
            prev_rows, prev_resid = self._frame_prev
            rows_w = ev.whiten_next(prev_rows, frame_rows, prior.frame_rho)
            resid_w = ev.whiten_next(prev_resid, frame_resid, prior.frame_rho)
        lam, eta = ev.add_rows(self._lam, self._eta, rows_w, resid_w, 1.0 / prior.noise_var)
        y0, robot_start, robot_base = self._y0, self._robot_start, self._robot_base
        if self._n == 0:
            y0 = self._start_state(z, q)
            robot_start = q is not None and self._start is None
            # the robot DoFs' whitened offsets at every step, from this start: (T, n_r)
            rd = self._robot_dofs
            aux, n_r = self._robot_aux, len(rd)
            robot_base = (aux[:, :n_r] + aux[:, n_r:] * y0[0, rd]) * self._robot_isd
        elif q is not None:
            # the robot's executed prefix: its DoFs' position rows at this frame's placement,
            # rows and residual whitened by the robot's noise
            resid = q * self._robot_isd - robot_base[placed]
            lam, eta = ev.add_rows(lam, eta, self._robot_rows[placed], resid, 1.0)
        # commit only once everything has been computed
        self._lam, self._eta = lam, eta
        if self._n == 0:
            self._y0, self._robot_start, self._via_info = y0, robot_start, None
            self._robot_base = robot_base
        self._robot_frames += q is not None
        self._row, self._phase, self._placed = row, pe, placed
        self._first, self._prev = first, z
        self._frame_prev = (frame_rows, frame_resid)
        # the frames the present is read from: at most T (the window never holds more)
        self._recent = [*self._recent[-(prior.length - 1) :], (z, placed)]
        if q is not None:  # a frame without one keeps the latest state given, and its frame
            self._last_q, self._last_q_frame = q, self._n
        self._n += 1
        self._cached = None
        return self

    def _start_state(self, first: torch.Tensor, q) -> torch.Tensor:
        """(1, N) standardised start of every DoF: ``start`` if given, else the observed
        DoFs' first frame, the robot's measured state if given, else the mean start."""
        if self._start is not None:
            return self._start
        y0 = self._prior.start_positions(first[None])
        if q is not None:
            y0[0, self._robot_dofs] = q
        return y0

    # --- standing via-points ------------------------------------------------------------
    @_in_turn
    def add_via(self, steps, values, dofs=None, noise_var: float = 1e-6) -> int:
        """A via-point (or several, one per step) that every prediction passes through until
        it is removed: the arguments of
        [`Prediction.condition`][eaip_torch.primitives.Prediction.condition] (``values`` (K, n) in
        original units, or (n,) for an int step). Returns a handle for
        [`remove_via`][eaip_torch.streaming.StreamingPredictor.remove_via]. May be called before or
        between frames."""
        p = self._prior
        t, d, v, nv = cond.check_via(p, steps, values, dofs, noise_var, None)
        v = v.clone()  # the stream's own copy: it stays put whatever the caller does
        for h, (t2, d2, v2, nv2) in self._vias.items():
            self._check_agree(h, (t2, d2, v2, nv2), (t, d, v, nv))
        handle = self._next_via
        self._next_via += 1
        self._vias[handle] = (t, d, v, nv)
        raw = torch.as_tensor(steps)  # (checked by check_via: ints)
        self._via_ends[handle] = (raw.reshape(-1) < 0, p.length)
        self._via_info, self._cached = None, None
        return handle

    def _check_agree(self, handle, old, new) -> None:
        """Refuse a via-point that contradicts standing via-point ``handle`` at a step and DoF
        they share (see [`Prediction.condition`][eaip_torch.primitives.Prediction.condition])."""
        (t1, d1, v1, nv1), (t2, d2, v2, nv2) = old, new
        scale = self._prior.scale
        for j2, dof in enumerate(d2):
            if dof not in d1:
                continue
            j1 = d1.index(dof)
            tol = 4.0 * float((nv1 + nv2) ** 0.5 * scale[dof])
            for k2, step in enumerate(t2.tolist()):
                for k1 in torch.nonzero(t1 == step).reshape(-1).tolist():
                    a, b = float(v1[0, k1, j1]), float(v2[0, k2, j2])
                    if abs(a - b) > tol:
                        raise ValueError(
                            f"values: the via-point at step {step} of DoF {dof} ({b:.6g}) "
                            f"contradicts standing via-point {handle} there ({a:.6g}): they "
                            f"differ by {abs(a - b):.4g}, more than their noise allows "
                            f"({tol:.3g}); remove_via({handle}) first"
                        )

    @_in_turn
    def remove_via(self, handle: int) -> None:
        """Drop the via-point(s) that [`add_via`][eaip_torch.streaming.StreamingPredictor.add_via]
        returned ``handle`` for."""
        if handle not in self._vias:
            raise ValueError(
                f"handle {handle!r} names no standing via-point (have {sorted(self._vias)})"
            )
        del self._vias[handle]
        del self._via_ends[handle]
        self._via_info, self._cached = None, None

    @_in_turn
    def clear_vias(self) -> None:
        """Drop every standing via-point."""
        self._vias.clear()
        self._via_ends.clear()
        self._via_info, self._cached = None, None

    @property
    def via_points(self) -> dict:
        """handle -> (steps (K,), dofs, values (K, n) in original units) of the standing
        via-points."""
        return {h: (t, d, v[0]) for h, (t, d, v, _) in self._vias.items()}

    @property
    def robot_dofs(self) -> list[int]:
        """The DoFs whose measured state
        [`observe`][eaip_torch.streaming.StreamingPredictor.observe] takes as ``robot``."""
        return list(self._robot_dofs)

    def _standing_information(self, now=None):
        """The standing via-points' Information for this movement's start (or None), on the
        rollout continued from the present ``now`` where there is one (formed per frame: the
        present moves), else kept for the movement."""
        if not self._vias:
            return None
        if self._via_info is None or now is not None:
            info = None
            p = self._prior
            for t, d, v, nv in self._vias.values():
                zv = (v - p.loc[d]) / p.scale[d]
                info = info + ev.via_points(p, t, d, zv, self._y0, nv, now)
            if now is not None:
                return info
            self._via_info = info
        return self._via_info

    def _present_state(self, t_star: torch.Tensor):
        """The continuation from the present (`eaip_torch.present`): the observed DoFs
        from the last frames as they were placed (``from_present``), the robot's DoFs from
        their state at the latest frame where it was given (whatever ``from_present``, as
        `predict(..., robot=q)` does; at the first frame that state is the start); or None."""
        prior = self._prior
        ts = t_star.reshape(1).long().clamp_min(2)
        now = None
        w = min(int(present.window(prior, self._n, ts)), len(self._recent)) if self._n >= 2 else 0
        if prior.from_present and self._n >= 2:
            last = self._recent[-w:]
            frames = torch.stack([z for z, _ in last])[None]
            idx = torch.tensor([[i for _, i in last]], dtype=frames.dtype)
            y0 = self._y0[:, self._od]
            now = present.frames_present(prior, frames, idx, self._n, ts, y0)
        # the robot's state is its present where it was given within the frames the observed
        # DoFs' present is read from (a dropped message or two), not one from long before
        recent = self._n - 1 - self._last_q_frame < max(w, 1)
        if self._last_q is not None and self._n >= 2 and recent:
            rob = present.robot_present(prior, self._last_q[None], ts, self._y0, self._robot_dofs)
            now = present.merge(now, rob)
        return now

    @_in_turn
    def predict(self) -> Prediction:
        """The prediction from every frame so far: a
        [`Prediction`][eaip_torch.primitives.Prediction] with ``mean`` (T, N) in
        original units, ``std`` (T, N), ``phase`` and ``t_star`` (0-dim), ``posterior`` and
        [`sample`][eaip_torch.primitives.Prediction.sample]. Repeated calls without a new frame
        return the same object.
        """
        if self._n == 0:
            raise RuntimeError("StreamingPredictor.predict needs a frame first: call observe()")
        if self._cached is not None:
            return self._cached
        prior = self._prior
        pe = self._phase
        now = self._present_state(pe.t_star)  # the via-points' rows hold on the continuation
        zero = torch.zeros(1, dtype=self._eta.dtype)
        frames = ev.Information(self._lam[None], self._eta[None], zero, zero, 0)
        frames = frames + self._standing_information(now)
        # eq 14 through the same function as predict (e* relinearised as it does)
        z_mean, chol = engine.conditioned(prior, frames, self._ez, self._env_info)
        z_mean = check_posterior(z_mean, self._first)  # never a silent NaN/inf
        if self._start is not None or self._robot_start:
            mean = prior.mean_trajectory(self._y0, z_mean)[0]
        else:
            mean = prior.mean_default_start(z_mean, self._first[None])[0]
        mean = present.apply_mean(prior, now, mean[None], z_mean)[0]
        # the stream's start is its own (never written after frame 0): the prediction's too
        self._cached = Prediction(
            mean, pe.phase, pe.t_star, prior, z_mean, chol, True, None, now, self._y0
        )
        return self._cached
