"""Prediction strategies: what a fitted prior's predictions keep between calls.

In the linear-Gaussian model, T' observed frames placed for a candidate t* give observation
rows H F that depend on the fitted prior and on (T', t*), never on the observed values; so do
the Gram block (H F)^T H F, the Cholesky factor of C = I + Lambda (+ the e* rows' Lambda, the
same for every e* where they are linearised at the prior mean), C^-1, and the whole predictive
std band. Only the residual, and with it eta, the posterior mean and the evidence of each
candidate, depends on what was observed.

Two strategies compute the same numbers (to rounding; a test holds them to 1e-10):

* `PerCall` forms everything from the rows on every call;
* `KeptTables` (the default) keeps the tables above, indexed by t*, so that the slowly
  varying t* of a control loop finds them. A table is kept only if it fits the strategy's
  byte budget (``max_bytes``, 256 MB by default) -- its size is known before it is made; one
  that does not fit is never made, and that quantity is formed per call instead. At most
  ``max_lengths`` observed lengths are kept; the least recently used go first. From a
  latent dimension of ``VIEW_RANK`` (48) on, a single prediction reads the kept factors in
  place rather than copying them.

Either strategy searches a batch in chunks whose temporaries take at most ``CHUNK_ELEMENTS``
(2**22, about 32 MB of float64) elements; the chunk size bounds memory and changes no result.

A strategy belongs to one [`FittedPrior`][eaip_torch.engine.FittedPrior] (a refit builds a new prior
with a fresh strategy, so nothing kept is ever stale). Switch keeping off with
``model.keep_tables = False`` (or on again with ``True``).

The strategy decides what to keep and calls the maths of [`eaip_torch.engine`][eaip_torch.engine]
and [`eaip_torch.evidence`][eaip_torch.evidence]; those modules hold no cache.
"""

from __future__ import annotations

import contextlib
import itertools
import threading

import torch

from . import evidence as ev
from ._checks import check_int
from .environment import memo_key
from .evidence import _latent_precision_cholesky

# one lock for every strategy's tables: predictions may run in several threads, and a
# table is made, filled or dropped by one at a time
_LOCK = threading.RLock()


@contextlib.contextmanager
def keeping():
    """The context in which kept tables are made and filled: under the lock, without
    autograd, and outside inference mode (a table made inside ``torch.inference_mode`` would
    be an inference tensor, which cannot be filled in place afterwards)."""
    with _LOCK, torch.inference_mode(False), torch.no_grad():
        yield


# from this latent dimension r on, a single prediction's search reads each kept factor in
# place (a view of its table) instead of gathering the candidates' factors into a new tensor:
# the same numbers, less copying where the factors are large
VIEW_RANK = 48


# the elements (about 32 MB of float64) that the temporaries of one chunk of a batched
# search may take: the chunk size only bounds memory, it changes no result. Public: lower it
# (set eaip_torch.strategy.CHUNK_ELEMENTS) where memory is tight
CHUNK_ELEMENTS = 2**22


def env_state(prior):
    """The key of everything the e* rows at the prior mean read besides the fitted state
    (the likelihood's `memo_key`), or None where they are formed
    on every call: a likelihood that no key describes, or one being trained (a parameter or
    buffer of it, or the noise override, needs gradients, which its rows must then carry)."""
    if torch.is_grad_enabled():
        lik, over = prior.env_likelihood, prior.env_noise_override
        if over is not None and over.requires_grad:
            return None
        for mod in lik.modules():
            for x in itertools.chain(mod._parameters.values(), mod._buffers.values()):
                if x is not None and x.requires_grad:
                    return None
    return memo_key(prior.env_likelihood)


def _nbytes(entry) -> int:
    return sum(x.nbytes for x in entry if isinstance(x, torch.Tensor))


def _items_per_chunk(b: int, per_item: int) -> int:
    """Items of a batch of ``b`` per chunk where each takes ``per_item`` elements: all of
    them where they fit CHUNK_ELEMENTS, else as many as fit, at least one."""
    return min(b, max(1, CHUNK_ELEMENTS // per_item))


class PerCall:
    """Forms everything a prediction needs from the rows, on every call."""

    keeps_tables = False

    def fresh(self) -> PerCall:
        """A new, empty strategy of the same kind and settings."""
        return type(self)()

    def keeps(self, prior, token) -> bool:
        """Whether the factors and band of (T', t*) are kept for e* rows named ``token``."""
        return False

    # --- the environment -------------------------------------------------------------
    def env_prior(self, prior):
        return prior.env_prior_rows()

    def env_information(self, prior, ez):
        """(the e* term's Information at the prior mean or None, token)."""
        if ez is None:
            return None, None
        return ev.environment(prior, ez), None

    # --- the candidate search --------------------------------------------------------
    def chunk(self, prior, observed, cand, token) -> int:
        """Items per chunk of a batched search: the candidates' rows are (B, kk, T' n, r); a
        chunk at a time keeps them near 32 MB however large B is."""
        b, kk = cand.shape
        n_obs, n, r, t = observed.shape[1], observed.shape[2], prior.rank, prior.length
        if prior.obs_space == "position" and (t - 1) * n_obs * n * r <= CHUNK_ELEMENTS:
            per_item = kk * (r * r + 4 * n_obs * n)
        else:
            per_item = kk * n_obs * n * r
        return _items_per_chunk(b, per_item)

    def frames_information(self, prior, observed, cand, with_lam=True) -> ev.Information:
        """The frames' Information (B, kk) at each candidate t* of cand (B, kk)."""
        b, kk = cand.shape
        if prior.obs_space != "position":
            rep = observed.repeat_interleave(kk, dim=0)
            rows, resid, noise = prior.forcing_rows(rep, cand.reshape(-1).long())
            rows, resid = rows.reshape(b, kk, *rows.shape[1:]), resid.reshape(b, kk, -1)
            return ev.frames_information(rows, resid, noise, *observed.shape[1:], prior.frame_rho)
        if b == 1:  # the kk candidates as a batch of placements of the one observation
            return ev.position_frames(prior, observed.unsqueeze(1), cand)
        return _distinct_values_information(prior, observed, cand, with_lam)

    def candidate_information(self, prior, observed, cand, env_info, token):
        """(ll (B, kk) or None for one candidate, the frames' Information (B, kk), chol
        (B, kk, r, r) of I + the summed Lambda or None)."""
        info = PerCall.frames_information(self, prior, observed, cand)
        if cand.shape[1] == 1:
            return None, info, None
        total = info + (None if env_info is None else env_info.expand_candidates())
        ll, chol = ev.log_evidence(total)
        return ll, info, chol

    def chosen_chol(self, prior, n_obs, t_star, env_info, token):
        return None

    def frames_information_matrix(self, prior, n_obs, t_star):
        """Lambda = (H F)^T (H F) / sigma^2 (B, r, r) of T' = ``n_obs`` frames placed for t*
        (B,): the information matrix the frames give the latent z (position space)."""
        return prior.position_grams(n_obs, t_star) / prior.noise_var

    # --- outputs ---------------------------------------------------------------------
    def std(self, prior, n_obs, token, t_star, chol, noise=True):
        return prior.std_band(chol, noise)

    def std_pairs(self, prior):
        return prior.std_pairs()

    def prepare(self, prior, lengths, batch: bool) -> None:
        """Nothing is kept: nothing to prepare."""


def _noise_logdet(prior, observed: torch.Tensor):
    """log det R of the T' n position rows of ``observed`` (B, T', n) (`evidence.frames_logdet`)."""
    return ev.frames_logdet(prior.noise_var, prior.frame_rho, observed.shape[1], observed.shape[2])


def _distinct_values_information(prior, observed, cand, with_lam):
    """The frames' Information (B, kk) of a batch, rows formed once per distinct candidate
    value (at most T - 1 of them however large B is); only the residuals are per item."""
    b, kk = cand.shape
    n_obs, n = observed.shape[1], observed.shape[2]
    noise = prior.position_noise(observed.dtype, observed.device)
    uniq, inv = torch.unique(cand, return_inverse=True)  # (U,), (B, kk)
    u = uniq.shape[0]
    rows, pri, p0 = prior.candidate_rows(n_obs, uniq)  # (U, T' n, r), whitened
    r, m = rows.shape[-1], n_obs * n
    resid = observed.unsqueeze(1) - pri[inv] - p0[inv] * observed[:, None, :1]
    # the frames' AR(1) whitening (FittedPrior.position_rows), as the rows'
    resid = ev.whiten_frames(resid, prior.frame_rho, 2).reshape(b, kk, m)
    lam = ((rows.transpose(-1, -2) @ rows) / noise)[inv] if with_lam else None
    # eta: one product per distinct candidate, over the items that have it
    flat = inv.reshape(-1)
    order = flat.argsort()
    counts = torch.bincount(flat, minlength=u).tolist()
    parts = resid.reshape(-1, m)[order].split(counts)
    out = torch.cat([p @ rows[i] for i, p in enumerate(parts) if p.shape[0]])
    eta = torch.empty_like(out)
    eta[order] = out
    eta = eta.reshape(b, kk, r) / noise
    quad = resid.square().sum(-1) / noise
    return ev.Information(lam, eta, quad, _noise_logdet(prior, observed), m)


class KeptTables(PerCall):
    """Keeps, per observed length T' and t*, what depends on them alone: see the module
    docstring. ``max_bytes``: the budget of everything kept; ``max_lengths``: observed
    lengths kept at once."""

    keeps_tables = True

    def __init__(self, max_bytes: int = 256 * 2**20, max_lengths: int = 8) -> None:
        self.max_bytes = check_int(max_bytes, "max_bytes", minimum=0)
        self.max_lengths = check_int(max_lengths, "max_lengths", minimum=1)
        self.tables: dict = {}  # (kind, T', ...) -> tuple of tensors indexed by t*
        self.consts: dict = {}  # the e* rows at the prior mean, the std pairs, ...
        self._layouts: dict = {}  # (shapes, T) -> (row bytes, rows per block)

    def fresh(self) -> KeptTables:
        return KeptTables(self.max_bytes, self.max_lengths)

    @property
    def nbytes(self) -> int:
        """Bytes kept now."""
        return sum(_nbytes(v) for v in self.tables.values())

    def _ok(self, prior) -> bool:
        """Kept tables carry no gradient: they are used unless the prior's tables need one."""
        return not (torch.is_grad_enabled() and prior.observed_position_table.requires_grad)

    def keeps(self, prior, token) -> bool:
        return token is not None and prior.obs_space == "position" and self._ok(prior)

    def _rows(self, key: tuple, shapes: list, prior, c: torch.Tensor, fill):
        """Rows ``c`` (1-D long: t* values, 0 ... T) of the kept table ``key`` (observed
        length at key[1]): a tuple of tensors (len(c), *shape) for ``shapes`` (a row shape
        and a dtype each). Missing rows are formed by ``fill(values)`` (a tuple of
        (len(values), *shape) tensors) and kept. None where one row alone does not fit the
        budget: the caller forms what it needs per call.

        A table is kept whole where it takes at most max_bytes / 8, else in blocks of
        consecutive t* (about max_bytes / 256 each), allocated on first use: the slowly
        varying t* of a control loop reads one or two blocks, and a long movement never
        allocates rows for t* it does not meet. A new length beyond ``max_lengths`` drops the
        least recently used length's blocks, and beyond ``max_bytes`` the least recently used
        blocks go."""
        row_bytes, per = self._layout(shapes, prior)
        if row_bytes is None:
            return None
        if c.shape[0] == 1:  # one row (a single prediction's band): no tensor bookkeeping
            v = int(c)
            b = v // per
            entry = self._block((*key, b), per, shapes, prior, row_bytes)
            i = v - b * per
            known = entry[-1]
            if not (known.numpy()[i] if known.device.type == "cpu" else bool(known[i])):
                self._block_rows(key, b, per, shapes, prior, c, fill, row_bytes, gather=False)
            return tuple(x[i : i + 1].clone() for x in entry[:-1])
        if per == prior.length + 1:
            return self._block_rows(key, 0, per, shapes, prior, c, fill, row_bytes)
        first, last = (int(c[0]) // per, int(c[-1]) // per) if c.shape[0] < 3 else (None, None)
        if first is None:
            lo, hi = torch.aminmax(c)
            first, last = int(lo) // per, int(hi) // per
        if first == last:
            return self._block_rows(key, first, per, shapes, prior, c, fill, row_bytes)
        ids = torch.div(c, per, rounding_mode="floor")
        blocks = torch.unique(ids).tolist()
        outs = None
        for b in blocks:
            where = torch.nonzero(ids == b).squeeze(-1)
            got = self._block_rows(key, b, per, shapes, prior, c[where], fill, row_bytes)
            if outs is None:
                outs = [x.new_empty((c.shape[0], *x.shape[1:])) for x in got]
            for o, x in zip(outs, got, strict=True):
                o[where] = x
        return tuple(outs)

    def _row_views(self, key: tuple, shapes: list, prior, values: list, fill):
        """As `_rows`, but a list (one per value) of tuples of views into the kept
        blocks, without copying them out: for large rows read once each. None where one row
        does not fit the budget."""
        row_bytes, per = self._layout(shapes, prior)
        if row_bytes is None:
            return None
        out = [None] * len(values)
        by_block: dict = {}
        for i, v in enumerate(values):
            by_block.setdefault(v // per, []).append(i)
        for b, items in by_block.items():
            c = torch.tensor([values[i] for i in items], dtype=torch.long)
            self._block_rows(key, b, per, shapes, prior, c, fill, row_bytes, gather=False)
            entry = self.tables.get((*key, b))
            if entry is None:  # dropped meanwhile by another thread: formed afresh
                got = fill(c)
                for j, i in enumerate(items):
                    out[i] = tuple(x[j] for x in got)
                continue
            for i in items:
                out[i] = tuple(x[values[i] - b * per] for x in entry[:-1])
        return out

    def _block_rows(self, key, b, per, shapes, prior, c, fill, row_bytes, gather=True):
        entry = self._block((*key, b), per, shapes, prior, row_bytes)
        local = c - b * per if b else c
        known = entry[-1]
        have = known.index_select(0, local)
        if not bool(have.all()):
            with keeping():
                miss = torch.unique(local[~have])
                for dst, src in zip(entry[:-1], fill(miss + b * per), strict=True):
                    dst[miss] = src
                known[miss] = True
        if not gather:
            return None
        return tuple(x.index_select(0, local) for x in entry[:-1])

    def _layout(self, shapes: list, prior):
        """(bytes of one row, rows per block) of a table of ``shapes``, or (None, None) where
        one row does not fit the budget."""
        key = (tuple(shapes), prior.length)
        hit = self._layouts.get(key)
        if hit is None:
            row_bytes = 1  # the mask
            for shape, dtype in shapes:
                numel = 1
                for sz in shape:
                    numel *= sz
                row_bytes += numel * dtype.itemsize
            t1 = prior.length + 1
            if row_bytes > self.max_bytes // 8:
                hit = (None, None)
            elif t1 * row_bytes <= self.max_bytes // 8:  # small enough: the whole table
                hit = (row_bytes, t1)
            else:
                hit = (row_bytes, max(1, min(t1, (self.max_bytes // 256) // row_bytes)))
            self._layouts[key] = hit
        return hit

    def _block(self, key: tuple, per: int, shapes: list, prior, row_bytes: int):
        """The kept block ``key``: ``per`` rows of each of ``shapes`` and a mask of the rows
        filled in, made empty on first use (see `_rows`)."""
        with _LOCK:
            cache = self.tables
            entry = cache.pop(key, None)
            if entry is not None:
                cache[key] = entry  # most recently used last
                return entry
            self._make_room(key, per * row_bytes)
            dev = prior.observed_position_table.device
            with keeping():
                entry = (
                    *(
                        torch.empty((per, *shape), dtype=dtype, device=dev)
                        for shape, dtype in shapes
                    ),
                    torch.zeros(per, dtype=torch.bool, device=dev),
                )
            cache[key] = entry
            return entry

    def _make_room(self, key: tuple, nbytes: int) -> None:
        """Before a new entry ``key`` of ``nbytes`` is kept (under the lock): drop the least
        recently used observed length's entries if ``key[1]`` would be one length too many,
        then the least recently used entries until it fits the budget."""
        cache = self.tables
        lengths = list(dict.fromkeys(k[1] for k in reversed(cache)))  # most recent first
        if key[1] not in lengths and len(lengths) >= self.max_lengths:
            for k in [k for k in cache if k[1] == lengths[-1]]:
                del cache[k]
        total = self.nbytes
        for k in list(cache):
            if total + nbytes <= self.max_bytes:
                break
            total -= _nbytes(cache.pop(k))

    def _keep_const(self, key: tuple, make):
        """Keep make() under ``key``, dropping the entries of the same kind (key[0]) kept
        for earlier states of the likelihood."""
        hit = self.consts.get(key)
        if hit is None:
            with keeping():
                hit = make()
                for k in [k for k in self.consts if k[0] == key[0]]:
                    del self.consts[k]
                self.consts[key] = hit
        return hit

    # --- the environment -------------------------------------------------------------
    def env_prior(self, prior):
        """The e* rows at the prior mean, formed once per state of the likelihood (see
        `env_state`), or per call where no key describes it or it is being trained."""
        state = env_state(prior)
        if state is None:
            return prior.env_prior_rows()
        return self._keep_const(("env_prior", state), prior.env_prior_rows)

    def _env_lam_token(self, prior):
        """(`evidence.shared_rows` (w, 1/sd, Lambda, log det R), token) of the e* rows at
        the prior mean: what does not depend on e*, kept under
        ``token`` (None where it is not kept: see `env_state`)."""
        got, token, _ = self._env_whitened(prior, env_state(prior))
        return got, token

    def _env_whitened(self, prior, state):
        """(whitened rows as `_env_lam_token`, token, h(mu) (k,)) for the likelihood's
        ``state`` (`env_state`): kept under the token, or formed now where state is
        None."""
        noise = prior.env_noise()
        if state is None:
            h0, rows = prior.env_prior_rows()
            return ev.shared_rows(rows, noise), None, h0
        h0, rows = self._keep_const(("env_prior", state), prior.env_prior_rows)
        token = ("env info", tuple(noise.tolist()), state)
        return self._keep_const(token, lambda: ev.shared_rows(rows, noise)), token, h0

    def env_information(self, prior, ez):
        if ez is None:
            return None, ("no env",)
        shared, token, h0 = self._env_whitened(prior, env_state(prior))
        return ev.shared_information(shared, ez - h0), token

    # --- tables of (T', t*) ------------------------------------------------------------
    def placement(self, prior, n_obs: int, c: torch.Tensor):
        """`FittedPrior.placement` of candidates c (C,), kept per (T', t*)."""
        n = len(prior.observed_dofs)
        dt = prior.observed_position_table.dtype
        shapes = [((n_obs,), torch.long), ((n_obs, 1), dt), ((n_obs, n), dt), ((n_obs, 1), dt)]
        shapes += [((n_obs, n), torch.long), ((n_obs, n), torch.long), ((), torch.long)]

        def fill(values):
            place = prior.placement(n_obs, values)
            return (*place[:6], torch.tensor(place[6], dtype=torch.long))

        got = self._rows(("place", n_obs, dt), shapes, prior, c, fill)
        if got is None:
            return prior.placement(n_obs, c)
        return (*got[:6], got[6].tolist())

    def grams(self, prior, n_obs: int, cand: torch.Tensor) -> torch.Tensor:
        """(H F)^T (H F) (*cand.shape, r, r), kept per (T', t*)."""
        r = prior.rank
        dt = prior.observed_position_table.dtype
        c = cand.long().reshape(-1)
        got = self._rows(
            ("gram", n_obs, dt),
            [((r, r), dt)],
            prior,
            c,
            lambda v: (prior.position_grams(n_obs, v),),
        )
        out = prior.position_grams(n_obs, c) if got is None else got[0]
        return out.reshape(*cand.shape, r, r)

    def candidate_chols(self, prior, n_obs: int, cand, e_lam, token, inverse=False, _fresh=False):
        """Cholesky factors (*cand.shape, r, r) of C = I + Lambda [+ e_lam] of T' frames
        placed for each candidate t*, their log determinants and (``inverse``) C^-1 (from the
        factor, never an explicit inverse), kept per (T', t*, noise, ``token``)."""
        r = prior.rank
        dt = prior.observed_position_table.dtype
        c = cand.long().reshape(-1)

        def fill(values):
            lam = self.grams(prior, n_obs, values) / prior.noise_var
            if e_lam is not None:
                lam = lam + e_lam
            ch = _latent_precision_cholesky(lam)
            return ch, 2 * torch.log(torch.diagonal(ch, dim1=-2, dim2=-1)).sum(-1)

        if _fresh:  # the fill of :meth:`_chol_views`
            return fill(c)
        key = ("chol", n_obs, prior.noise_key, token, dt)
        got = self._rows(key, [((r, r), dt), ((), dt)], prior, c, fill)
        if got is None:
            got = fill(c)
        chol, logdet = (x.reshape(*cand.shape, *x.shape[1:]) for x in got)
        if not inverse:
            return chol, logdet
        # C^-1 from the factor (never an explicit inverse), kept beside it for the batch search
        cinv = self._rows(
            ("cinv", n_obs, prior.noise_key, token, dt),
            [((r, r), dt)],
            prior,
            c,
            lambda v: (
                torch.cholesky_inverse(self.candidate_chols(prior, n_obs, v, e_lam, token)[0]),
            ),
        )
        cinv = torch.cholesky_inverse(chol.reshape(-1, r, r)) if cinv is None else cinv[0]
        return chol, logdet, cinv.reshape(*cand.shape, r, r)

    def candidate_set(self, prior, n_obs: int, cand: torch.Tensor, e_lam, token):
        """(rows (kk, T' n, r), prior (kk, T', n), p0 (kk, T', 1), chol (1, kk, r, r), log det
        C (1, kk), C^-1 (1, kk, r, r)) of one item's candidates cand (1, kk): their
        `FittedPrior.candidate_rows` and kept factors, read whole from one kept entry
        per distinct set of candidate values. The candidates are a function of the DTW
        estimate, which a control loop meets again and again: a single prediction then costs
        one batched product against the rows, and gathers nothing. Made on first use. None
        where one set would take more than max_bytes / 128 (long observations): the caller
        then takes the per-t* tables' path, which forms no rows."""
        kk, n, r = cand.shape[1], len(prior.observed_dofs), prior.rank
        dt = prior.observed_position_table.dtype
        if kk * (n_obs * (n * r + n + 1) + 2 * r * r + 1) * dt.itemsize > self.max_bytes // 128:
            return None
        key = ("set", n_obs, prior.noise_key, token, dt, tuple(cand.tolist()[0]))
        with _LOCK:
            entry = self.tables.pop(key, None)
            if entry is not None:
                self.tables[key] = entry  # most recently used last
        if entry is None:
            with keeping():
                rows = prior.candidate_rows(n_obs, cand[0].long())
                chols = self.candidate_chols(prior, n_obs, cand, e_lam, token, inverse=True)
                entry = (*rows, *chols)
            with _LOCK:
                self._make_room(key, _nbytes(entry))
                self.tables[key] = entry
        return entry

    def _chol_views(self, prior, n_obs: int, values: list, e_lam, token):
        """Views (chol (r, r), log det C) of the kept factors of ``values``, or None."""
        r = prior.rank
        dt = prior.observed_position_table.dtype

        def fill(v):
            return self.candidate_chols(prior, n_obs, v, e_lam, token, _fresh=True)

        key = ("chol", n_obs, prior.noise_key, token, dt)
        return self._row_views(key, [((r, r), dt), ((), dt)], prior, values, fill)

    def batch_maps(self, prior, n_obs: int, uniq: torch.Tensor):
        """`FittedPrior.batch_maps` of the distinct values uniq (U,) as a list of U
        views into the kept table (per (T', t*)); None where one map does not fit the budget."""
        n, r = len(prior.observed_dofs), prior.rank
        m = n_obs * n
        dt = prior.observed_position_table.dtype

        def fill(values):
            return (prior.batch_maps(n_obs, values, self.placement(prior, n_obs, values)),)

        key = ("maps", n_obs, dt)
        got = self._row_views(key, [((m + n + 2, r + 1 + n), dt)], prior, uniq.tolist(), fill)
        return None if got is None else [x[0] for x in got]  # views: no map is copied

    # --- the candidate search --------------------------------------------------------
    def chunk(self, prior, observed, cand, token) -> int:
        if not self.keeps(prior, token):
            return super().chunk(prior, observed, cand, token)
        b, kk = cand.shape
        per_item = kk * (4 * prior.rank + 2 * observed.shape[2] + 8)
        return _items_per_chunk(b, per_item)

    @staticmethod
    def _maps_ok(observed, env_info) -> bool:
        """The batched search writes its GEMMs into buffers (``out=``), which autograd does
        not follow: an observation or e* rows that need gradients take the per-value path."""
        if not torch.is_grad_enabled():
            return True
        tensors = [observed]
        if env_info is not None:
            tensors += [x for x in (env_info.lam, env_info.eta, env_info.quad) if x is not None]
            if torch.is_tensor(env_info.logdet):
                tensors.append(env_info.logdet)
        return not any(x.requires_grad for x in tensors)

    def frames_information(
        self, prior, observed, cand, with_lam=False, rows=None
    ) -> ev.Information:
        """As `PerCall`'s, with lam None: the kept factors stand for it. ``rows``: a
        single item's candidates' (rows, prior, p0) of `candidate_set`, if kept."""
        b = cand.shape[0]
        if b == 1:
            if rows is not None:
                eta, quad = prior.position_information_rows(observed, *rows)
            else:
                place = self.placement(prior, observed.shape[1], cand[0].long())
                eta, quad = prior.position_information_one(observed, cand, place)
            m = observed.shape[1] * observed.shape[2]
            return ev.Information(None, eta, quad, _noise_logdet(prior, observed), m)
        return _distinct_values_information(prior, observed, cand, False)

    def candidate_information(self, prior, observed, cand, env_info, token):
        if not self.keeps(prior, token):
            return super().candidate_information(prior, observed, cand, env_info, token)
        b, kk = cand.shape
        n_obs = observed.shape[1]
        if b > 1 and self._maps_ok(observed, env_info):
            out = self._batch_search(prior, observed, cand, env_info, token)
            if out is not None:
                return out
        e_lam = None if env_info is None else env_info.lam[0]
        if b == 1 and kk > 1 and prior.rank < VIEW_RANK:
            # a single prediction: its candidates' rows and factors in one kept entry
            got = self.candidate_set(prior, n_obs, cand, e_lam, token)
            if got is not None:
                *rows, chol, logdet_c, cinv = got
                info = self.frames_information(prior, observed, cand, rows=rows)
                total = info + (None if env_info is None else env_info.expand_candidates())
                # eta^T C^-1 eta with the kept C^-1 (from the factor): one batched product
                r = cinv.shape[-1]
                eta = total.eta.reshape(kk, 1, r)
                q = torch.linalg.vecdot(torch.bmm(eta, cinv.reshape(kk, r, r)), eta).reshape(1, kk)
                ll, _ = ev.log_evidence(total, logdet_chol=logdet_c, eta_cinv_eta=q)
                return ll, info, chol
        info = self.frames_information(prior, observed, cand)
        if kk == 1:
            return None, info, None
        total = info + (None if env_info is None else env_info.expand_candidates())
        if b == 1 and prior.rank >= VIEW_RANK:
            # large factors: read each kept one in place (copying 26 of them out would cost
            # more than the solves)
            views = self._chol_views(prior, n_obs, cand[0].long().tolist(), e_lam, token)
            if views is not None:
                q = torch.stack(
                    [
                        torch.linalg.solve_triangular(ch, total.eta[0, i, :, None], upper=False)
                        .square()
                        .sum()
                        for i, (ch, _) in enumerate(views)
                    ]
                )
                logdet_c = torch.stack([ld for _, ld in views])
                ll, _ = ev.log_evidence(total, logdet_chol=logdet_c[None], eta_cinv_eta=q[None])
                return ll, info, None
        chol, logdet_c = self.candidate_chols(prior, n_obs, cand, e_lam, token)
        ll, _ = ev.log_evidence(total, chol, logdet_c)
        return ll, info, chol

    def _batch_search(self, prior, observed, cand, env_info, token):
        """The search of a batch: everything per candidate value (the maps, the factors,
        C^-1) is kept and applied to the items that have it, one GEMM each; None where the
        maps do not fit the budget."""
        b, kk = cand.shape
        n_obs, n = observed.shape[1], observed.shape[2]
        m = n_obs * n
        logdet_r = _noise_logdet(prior, observed)

        def maps(uniq):
            return self.batch_maps(prior, n_obs, uniq)

        n_, r_ = len(prior.observed_dofs), prior.rank
        # one kept map's row as _layout counts it (its mask byte included), so that both
        # agree on whether the maps are kept
        row = 1 + (m + n_ + 2) * (r_ + 1 + n_) * observed.element_size()
        if row > self.max_bytes // 8:
            return None  # the maps are not kept: the per-value path
        if kk == 1:
            eta, quad, _ = prior.position_information_batch(observed, cand, maps)
            return None, ev.Information(None, eta, quad, logdet_r, m), None
        e_lam = None if env_info is None else env_info.lam[0]
        uniq, inv = torch.unique(cand.long(), return_inverse=True)
        _, logdet_u, cinv_u = self.candidate_chols(prior, n_obs, uniq, e_lam, token, inverse=True)
        r = cinv_u.shape[-1]
        e_eta = (
            torch.zeros((b, r), dtype=observed.dtype, device=observed.device)
            if env_info is None
            else env_info.eta
        )
        eta, quad, q = prior.position_information_batch(observed, cand, maps, (e_eta, cinv_u))
        info = ev.Information(None, eta, quad, logdet_r, m)
        total = info + (None if env_info is None else env_info.expand_candidates())
        logdet_c = logdet_u.index_select(0, inv.reshape(-1)).reshape(b, kk)
        ll, _ = ev.log_evidence(total, logdet_chol=logdet_c, eta_cinv_eta=q)
        return ll, info, None

    def chosen_chol(self, prior, n_obs, t_star, env_info, token):
        if not self.keeps(prior, token):
            return None
        e_lam = None if env_info is None else env_info.lam[0]
        return self.candidate_chols(prior, n_obs, t_star, e_lam, token)[0]

    def frames_information_matrix(self, prior, n_obs, t_star):
        return self.grams(prior, n_obs, t_star) / prior.noise_var

    # --- outputs ---------------------------------------------------------------------
    def std(self, prior, n_obs, token, t_star, chol, noise=True):
        """The std band (B, T, N) (``noise``: `FittedPrior.std_band`'s) of predictions
        whose factors are the kept ones of
        (T', t*, ``token``): one band per distinct t*, formed when first asked for and kept
        beside the factors (a batch of B predictions costs its distinct t* values, and a
        stream whose t* recurs costs a gather). A band not yet kept is formed from ``chol``
        (B, r, r), the predictions' own factors; without ``chol`` (``prepare``) from the
        kept factors."""
        t, n = prior.length, prior.n_dofs
        dt = prior.observed_position_table.dtype
        key = ("std" if noise else "latent std", n_obs, prior.noise_key, token, dt)
        whole = self._layout([((t, n), dt)], prior)[1] == t + 1
        if t_star.shape[0] == 1 or whole:  # rows gathered straight from the table
            uniq, inv = t_star, None
        else:
            uniq, inv = torch.unique(t_star, return_inverse=True)

        def fill(values):
            if chol is None:
                hit = self._env_lam_token(prior)[0] if prior.uses_env else None
                e_lam = None if hit is None else hit[2]
                factors = self.candidate_chols(prior, n_obs, values, e_lam, token)[0]
            elif inv is None:  # each value's first prediction in t_star
                first = (t_star.unsqueeze(0) == values.unsqueeze(1)).to(torch.int8).argmax(1)
                factors = chol[first]
            else:  # a prediction with each t* (they share the kept factor: any one)
                pick = torch.empty(uniq.shape[0], dtype=torch.long, device=t_star.device)
                pick.scatter_(0, inv, torch.arange(t_star.shape[0], device=t_star.device))
                where = torch.searchsorted(uniq, values)
                factors = chol[pick[where]]
            return (prior.std_band(factors, noise),)

        got = self._rows(key, [((t, n), dt)], prior, uniq, fill)
        if got is None:
            return None if chol is None else prior.std_band(chol, noise)
        band = got[0]
        return band if inv is None else band.index_select(0, inv)

    def std_pairs(self, prior):
        return self._keep_const(("std pairs",), prior.std_pairs)

    def prepare(self, prior, lengths, batch: bool) -> None:
        """Form every table that predictions from each T' in ``lengths`` keep, for every t*
        in 2 ... T, so that no call in a loop pays for a first use."""
        if prior.uses_env:
            hit, token = self._env_lam_token(prior)
        else:
            hit, token = None, ("no env",)
        if not self.keeps(prior, token):
            return
        e_lam = None if hit is None else hit[2]
        c = torch.arange(2, prior.length + 1, device=prior.observed_position_table.device)
        with keeping():
            for n_obs in lengths:
                self.candidate_chols(prior, n_obs, c, e_lam, token, inverse=True)
                self.std(prior, n_obs, token, c, None, False)  # the band reads the latent one
                if batch:
                    self.batch_maps(prior, n_obs, c)
