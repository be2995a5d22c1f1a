"""What a prediction keeps between calls: the tables that depend on (T', t*) alone.

In the linear-Gaussian model of :mod:`eaip_torch.primitives`, T' observed frames placed for a
candidate t* give observation rows H F that depend on the fitted model and on (T', t*), never
on the observed values; so do the Gram block (H F)^T H F, the Cholesky factor of
C = I + Lambda (+ the e* rows' Lambda, the same for every e* where they are linearised at the
prior mean), C^-1, and the posterior covariance, hence the whole predictive std band. Only the
residual, and with it eta, the posterior mean and the evidence of each candidate, depends on
what was observed. :class:`KeptTables` forms each such table when a prediction first needs
it, keeps it per observed length (at most ``_CACHE_LENGTHS`` lengths; the oldest length's
tables go together), and serves later predictions from it: a real-time loop whose window
length is fixed pays for each t* once (``prepare`` pays for all of them before the loop).

Keys name everything a table depends on besides the fitted state: the observed length, the
noise variance, the e* rows' token (see ``_env_lam_token``), dtype and device. ``fit`` and
``load_state_dict`` rebuild the model's tables and clear these (``_build_tables``). Tables are
used only where they need no gradient (``_gram_cache_ok``).

The mixin is part of :class:`eaip_torch.primitives.InteractionPrimitive`, whose buffers
(``_obs_pos_rows``, ``_obs_pos_aux``, ``_mean_map``, ...) it reads.
"""

from __future__ import annotations

import contextlib
import math
import threading

import torch

from ._checks import check_int
from .gaussian import _latent_precision_cholesky, latent_factor

# from this batch size on, the std band takes the products-of-pairs route
_STD_PAIRS_MIN_BATCH = 8

# one lock for every model's kept tables: predictions may run in several threads, and a
# table is made, filled or dropped by one at a time (a module-level lock keeps models
# deep-copyable)
_LOCK = threading.RLock()


@contextlib.contextmanager
def keeping():
    """The context in which kept tables are made and filled: under the lock, without
    autograd, and outside inference mode (a table made inside ``torch.inference_mode`` would
    be an inference tensor, which cannot be filled in place afterwards)."""
    with _LOCK, torch.inference_mode(False), torch.no_grad():
        yield


class KeptTables:
    """Mixin of :class:`eaip_torch.primitives.InteractionPrimitive`: the kept tables."""

    def prepare(self, n_observed, *, batch: bool = False) -> KeptTables:
        """Form, before a real-time loop starts, every table that predictions from T'
        observed frames keep (see :meth:`clear_cache`), for every t* in 2 ... T, so that no
        call in the loop pays for a first use. ``n_observed``: T' or a sequence of them (at
        most 8); ``batch=True`` also forms the maps of the batched candidate search. Returns
        the model. Where nothing is kept (``obs_space="forcing"``, or tables that carry
        gradients), it does nothing."""
        self._require_fitted()
        many = isinstance(n_observed, list | tuple | range)
        lengths = list(n_observed) if many else [n_observed]  # check_int names a bad one
        lengths = [check_int(v, "n_observed", minimum=3) for v in lengths]
        if len(lengths) > self._CACHE_LENGTHS:
            raise ValueError(
                f"n_observed names {len(lengths)} lengths; at most {self._CACHE_LENGTHS} are kept"
            )
        hit, token = self._env_lam_token()
        if not self._kept(token):
            return self
        e_lam = None if hit is None else hit[2]
        c = torch.arange(2, self.length + 1, device=self._obs_pos_rows.device)
        with keeping():
            for n_obs in lengths:
                self._candidate_chols(n_obs, c, e_lam, token, inverse=True)
                self._std_table(n_obs, token, c)
                if batch:
                    self._batch_maps(n_obs, c)
        return self

    # the tables of at most this many observed lengths, and at most this many bytes, are kept;
    # the least recently used go first
    _CACHE_LENGTHS = 8
    _CACHE_BYTES = 256 * 2**20

    def _kept_table(self, key: tuple, make):
        """The kept table ``key`` (its observed length at key[1]), made by ``make()`` on first
        use. A new table beyond :attr:`_CACHE_LENGTHS` lengths drops those of the least
        recently used length, and beyond :attr:`_CACHE_BYTES` the least recently used
        tables (varying noise variances make tables of one length)."""
        with _LOCK:
            cache = self._gram_cache
            entry = cache.pop(key, None)
            if entry is not None:
                cache[key] = entry  # most recently used last
                return entry
            lengths = list(dict.fromkeys(k[1] for k in reversed(cache)))  # most recent first
            if key[1] not in lengths and len(lengths) >= self._CACHE_LENGTHS:
                for k in [k for k in cache if k[1] == lengths[-1]]:
                    del cache[k]
            with keeping():
                entry = make()
            nbytes = sum(x.nbytes for x in entry if isinstance(x, torch.Tensor))
            total = sum(
                sum(x.nbytes for x in v if isinstance(x, torch.Tensor)) for v in cache.values()
            )
            for k in list(cache):
                if total + nbytes <= self._CACHE_BYTES:
                    break
                total -= sum(x.nbytes for x in cache.pop(k) if isinstance(x, torch.Tensor))
            cache[key] = entry
            return entry

    def clear_cache(self) -> None:
        """Free what predictions keep between calls.

        Everything that depends on the fitted model and on where the observed frames fall
        (T', t*), not on the observed values, is formed on first use and kept: per observed
        length T', each candidate t*'s Gram block, Cholesky factor and C^-1, the maps of a
        batched candidate search and the std band: about 12 MB per T' at Baxter size (28 MB
        with a batch's maps), for at most 8 lengths and 256 MB in all (the least recently
        used go first). ``fit``, ``load_state_dict`` and moves (``.to``, ``.float``, ...)
        clear them; this does so on demand, e.g. to time a cold start or to free the memory.
        See :meth:`prepare` to form them before a real-time loop starts. Predictions in
        several threads share them safely (one lock)."""
        self._gram_cache = {}
        self._consts = {}
        # predictions made before this point must not read what is kept from now on
        self._generation = getattr(self, "_generation", 0) + 1

    def _placement_entry(self, n_obs: int):
        """The per-length cache of :meth:`_position_grams`: (grams (T + 1, r, r), known
        (T + 1,) bool, lo (T + 1, T') long, frac (T + 1, T', 1), prior (T + 1, T', n), p0
        (T + 1, T', 1), lo and lo + 1 repeated over the n DoFs (T + 1, T', n), spans (list)),
        where row c of lo and frac places T' frames for t* = c as :meth:`_rows_at` does
        (reference index lo + frac), prior + p0 y0 is the prior mean's response at those
        frames (see :meth:`_position_rows`) and spans[c] = lo[c, -1] + 2."""
        tab = self._obs_pos_rows
        key = ("place", n_obs, tab.device, tab.dtype)
        return self._kept_table(key, lambda: self._new_placement_entry(n_obs))

    def _new_placement_entry(self, n_obs: int):
        tab = self._obs_pos_rows
        n, t = len(self.observed_dofs), self.length
        r = tab.shape[-1] // n
        grams = torch.empty((t + 1, r, r), dtype=tab.dtype, device=tab.device)
        known = torch.zeros(t + 1, dtype=torch.bool, device=tab.device)
        k = torch.arange(n_obs, dtype=tab.dtype, device=tab.device)
        c = torch.arange(t + 1, dtype=tab.dtype, device=tab.device)
        idx = k * (c - 1).unsqueeze(-1) / (n_obs - 1)
        lo = idx.floor().long().clamp(0, t - 2)
        frac = (idx - lo.to(idx.dtype)).clamp(0, 1).unsqueeze(-1)
        aux = self._obs_pos_aux
        a_lo = aux[lo]
        a = a_lo + frac * (aux[lo + 1] - a_lo)  # [H mu + p1 v0 | p0] at the placed frames
        prior, p0 = a[..., :n].contiguous(), a[..., n:].contiguous()
        # lo repeated over the n DoFs as scatter indices, and per t* the number of reference
        # frames its placement reaches (a list: read without a tensor op)
        at_lo = lo.unsqueeze(-1).expand(*lo.shape, n).contiguous()
        spans = (lo[:, -1] + 2).tolist()
        return grams, known, lo, frac, prior, p0, at_lo, at_lo + 1, spans

    def _position_grams(self, n_obs: int, cand: torch.Tensor) -> torch.Tensor:
        """(H F)^T (H F) (*cand.shape, r, r), unscaled by the noise, of T' = ``n_obs`` frames
        placed as :meth:`_rows_at` places them for each candidate t* in ``cand`` (integers,
        2 ... T).

        They depend on the model and on (T', t*) alone, not on the observation, so each is
        formed once, when first needed, and kept per observed length (a controller's
        window is usually one length). :meth:`_build_tables` clears them."""
        grams, known = self._placement_entry(n_obs)[:2]
        c = cand.long()
        new = c[~known[c]]
        if new.numel():
            with keeping():
                tab = self._obs_pos_rows
                n = len(self.observed_dofs)
                r = tab.shape[-1] // n
                new = torch.unique(new)
                k = torch.arange(n_obs, dtype=tab.dtype, device=tab.device)
                idx = k * (new - 1).to(tab.dtype).unsqueeze(-1) / (n_obs - 1)
                rows = self._interpolate_position_tables(idx)[0].view(new.shape[0], n_obs * n, r)
                grams[new] = rows.transpose(-1, -2) @ rows
                known[new] = True
        return grams[c]

    def _kept(self, token) -> bool:
        """Whether the factors of (T', t*) are kept for e* rows named ``token``."""
        return token is not None and self.obs_space == "position" and self._gram_cache_ok()

    @staticmethod
    def _batch_maps_ok(observed: torch.Tensor, env_info=None) -> bool:
        """The batched search writes its GEMMs into buffers (``out=``), which autograd does
        not follow: an observation or e* rows that need gradients take the per-value path."""
        if not torch.is_grad_enabled():
            return True
        tensors = [observed] + ([x for x in env_info[:4] if torch.is_tensor(x)] if env_info else [])
        return not any(x.requires_grad for x in tensors)

    def _gram_cache_ok(self) -> bool:
        """Cached Gram blocks carry no gradient: they are used unless the tables need one."""
        return not (torch.is_grad_enabled() and self._obs_pos_rows.requires_grad)

    def _position_information_one(self, observed: torch.Tensor, cand: torch.Tensor, need_lam):
        """:meth:`_position_information` of one observation (1, T', n): the Gram blocks come
        from :meth:`_position_grams`, and eta = (H F)^T resid without forming H F. Each
        frame's residual is split between its two neighbouring reference frames with the
        interpolation weights (1 - frac, frac), summed onto the reference frames the
        candidates reach, and multiplied by those frames' table rows once."""
        kk = cand.shape[-1]
        _, n_obs, n = observed.shape
        tab = self._obs_pos_rows
        r = tab.shape[-1] // n
        noise = self.noise_var
        c = cand[0].long()
        _, _, _, frac_tab, prior_tab, p0_tab, at_lo, at_hi, spans = self._placement_entry(n_obs)
        frac = frac_tab[c]  # (kk, T', 1)
        resid = observed - prior_tab[c] - p0_tab[c] * observed[:, :1]  # (kk, T', n)
        span = max(spans[v] for v in c.tolist())  # the reference frames the candidates reach
        w = torch.zeros((kk, span, n), dtype=observed.dtype, device=observed.device)
        hi = frac * resid
        w.scatter_add_(1, at_lo[c], resid - hi)
        w.scatter_add_(1, at_hi[c], hi)
        eta = (w.view(kk, span * n) @ tab[:span].view(span * n, r)) / noise
        lam = (self._position_grams(n_obs, c) / noise)[None] if need_lam else None
        quad = resid.square().sum((-1, -2)) / noise
        m = n_obs * n
        return lam, eta[None], quad[None], m * math.log(noise), m

    def _batch_maps(self, n_obs: int, uniq: torch.Tensor) -> torch.Tensor:
        """For T' frames placed for each distinct candidate t* in ``uniq`` (U,): the maps
        A (U, m + n + 2, r + 1 + n) with which, for an observation y (m = T' n, frame-major)
        that started at y0 (n), [y, y0, 1, |y0|^2] @ A gives g with

            eta = g[:r],   resid^2 = |y|^2 - 2 g[r] - 2 g[r+1:] . y0,

        the information of :meth:`_position_rows` without forming each item's residuals:
        g[:r] = (H F)^T (y - p0 x y0 - prior), g[r] = y . prior - D . y0 - (cp + e |y0|^2) / 2,
        g[r+1:] = sum_k y_k p0_k, where prior (T', n) + p0 (T',) y0 is the prior mean's
        response at the placed frames, D = prior^T p0, cp = |prior|^2 and e = |p0|^2.
        Kept per observed length like the Gram blocks."""
        tab = self._obs_pos_rows
        n, t = len(self.observed_dofs), self.length
        r = tab.shape[-1] // n
        m = n_obs * n
        key = ("maps", n_obs, tab.dtype, tab.device)
        amap, known = self._kept_table(
            key,
            lambda: (
                torch.empty((t + 1, m + n + 2, r + 1 + n), dtype=tab.dtype, device=tab.device),
                torch.zeros(t + 1, dtype=torch.bool, device=tab.device),
            ),
        )
        new = uniq[~known[uniq]]
        if new.numel():
            with keeping():
                u = new.shape[0]
                prior_tab, p0_tab = self._placement_entry(n_obs)[4:6]
                k = torch.arange(n_obs, dtype=tab.dtype, device=tab.device)
                idx = k * (new - 1).to(tab.dtype).unsqueeze(-1) / (n_obs - 1)
                rows = self._interpolate_position_tables(idx)[0].view(u, m, r)
                prior, p0 = prior_tab[new], p0_tab[new]  # (U, T', n), (U, T', 1)
                eye = torch.eye(n, dtype=tab.dtype, device=tab.device)
                p0_rows = (p0.unsqueeze(-1) * eye).reshape(u, m, n)  # p0 x I_n
                kmat = rows.transpose(-1, -2) @ p0_rows  # (U, r, n)
                dvec = (prior * p0).sum(1)  # (U, n)
                h = (rows.transpose(-1, -2) @ prior.reshape(u, m, 1)).squeeze(-1)  # (U, r)
                cp, e = prior.square().sum((1, 2)), p0.square().sum((1, 2))
                zn = torch.zeros((u, n), dtype=tab.dtype, device=tab.device)
                top = torch.cat([rows, prior.reshape(u, m, 1), p0_rows], dim=-1)
                y0_rows = torch.cat(
                    [
                        -kmat.transpose(-1, -2),
                        -dvec.unsqueeze(-1),
                        zn.unsqueeze(-1).expand(u, n, n),
                    ],
                    dim=-1,
                )
                one_row = torch.cat([-h, -0.5 * cp.unsqueeze(-1), zn], dim=-1).unsqueeze(1)
                sq_row = torch.cat(
                    [torch.zeros_like(h), -0.5 * e.unsqueeze(-1), zn], dim=-1
                ).unsqueeze(1)
                amap[new] = torch.cat([top, y0_rows, one_row, sq_row], dim=1)
                known[new] = True
        return amap

    def _position_information_batch(
        self, observed: torch.Tensor, cand: torch.Tensor, evidence=None
    ):
        """(eta (B, kk, r), quad (B, kk), q) of :meth:`_position_information` for a batch
        (divided by the noise), with the maps of :meth:`_batch_maps`: the items that share a
        candidate value are one GEMM against its map, so no per-item residuals are formed.

        With ``evidence`` = (e_eta (B, r), C^-1 (U, r, r) per value of ``torch.unique(cand)``)
        also q (B, kk) = eta_all^T C^-1 eta_all, eta_all = eta + e_eta, in the same loop;
        else q is None."""
        b, kk = cand.shape
        _, n_obs, n = observed.shape
        m = n_obs * n
        noise = self.noise_var
        y0 = observed[:, 0]
        ones = torch.ones((b, 1), dtype=observed.dtype, device=observed.device)
        y0_sq = y0.square().sum(-1, keepdim=True)
        y_aug = torch.cat([observed.reshape(b, m), y0, ones, y0_sq], dim=1)  # (B, m + n + 2)
        # the distinct (item, value) pairs: rounding makes an item's candidates repeat where
        # they are closer than one frame (t* below ~50 with 26 candidates over +/-25%)
        t1 = self.length + 1
        key = torch.arange(b, device=cand.device).unsqueeze(1) * t1 + cand.long()
        pairs, back = torch.unique(key, return_inverse=True)  # (P,), (B, kk)
        n_pairs = pairs.shape[0]
        values = pairs % t1
        order = values.argsort(stable=True)  # the pairs grouped by candidate value
        uniq, counts = torch.unique_consecutive(values[order], return_counts=True)
        counts = counts.tolist()
        amap = self._batch_maps(n_obs, uniq)
        width = amap.shape[-1]
        r = width - 1 - n
        item = (pairs // t1)[order]  # the item of each pair, in candidate order
        out = torch.empty((n_pairs, width), dtype=observed.dtype, device=observed.device)
        start = 0
        for cu, cnt in zip(uniq.tolist(), counts, strict=True):
            sl = slice(start, start + cnt)
            torch.mm(y_aug.index_select(0, item[sl]), amap[cu], out=out[sl])
            start += cnt
        q = None
        if evidence is not None:
            # eta_all^T C^-1 eta_all per pair: one product per candidate value, then one sum
            e_eta, cinv = evidence
            eta_all = out[:, :r] / noise + e_eta.index_select(0, item)
            prod = torch.empty_like(eta_all)
            start = 0
            for i, cnt in enumerate(counts):
                sl = slice(start, start + cnt)
                torch.mm(eta_all[sl], cinv[i], out=prod[sl])
                start += cnt
            q = torch.empty(n_pairs, dtype=out.dtype, device=out.device)
            q.index_copy_(0, order, (prod * eta_all).sum(-1))
        back = back.reshape(-1)
        g = torch.empty_like(out).index_copy_(0, order, out)  # pair order
        g = g.index_select(0, back).view(b, kk, width)
        eta = g[..., :r] / noise
        quad = (
            observed.reshape(b, 1, m).square().sum(-1)
            - 2 * g[..., r]
            - 2 * (g[..., r + 1 :] * y0.unsqueeze(1)).sum(-1)
        ) / noise
        if q is not None:
            q = q.index_select(0, back).view(b, kk)
        return eta, quad, q

    def _candidate_chols(self, n_obs: int, cand: torch.Tensor, e_lam, token, inverse=False):
        """Cholesky factors (*cand.shape, r, r) of C = I + lam [+ e_lam] for position rows of
        T' frames placed for each candidate t* in ``cand``, their log determinants and (with
        ``inverse``) C^-1 (from the factor, never an explicit inverse): like the Gram blocks
        they depend on (T', t*, the noise, e_lam) alone, so they are kept; ``token`` names
        e_lam (see :meth:`_env_information`)."""
        tab = self._obs_pos_rows
        key = ("chol", n_obs, self.noise_var, token, tab.dtype, tab.device)
        t, r = self.length, self._pos_F.shape[-1]
        chol, logdet, cinv, known = self._kept_table(
            key,
            lambda: (
                torch.empty((t + 1, r, r), dtype=tab.dtype, device=tab.device),
                torch.empty(t + 1, dtype=tab.dtype, device=tab.device),
                torch.empty((t + 1, r, r), dtype=tab.dtype, device=tab.device),
                torch.zeros(t + 1, dtype=torch.bool, device=tab.device),
            ),
        )
        c = cand.long()
        new = c[~known[c]]
        if new.numel():
            with keeping():
                new = torch.unique(new)
                lam = self._position_grams(n_obs, new) / self.noise_var
                if e_lam is not None:
                    lam = lam + e_lam
                ch = _latent_precision_cholesky(lam)
                chol[new] = ch
                logdet[new] = 2 * torch.log(torch.diagonal(ch, dim1=-2, dim2=-1)).sum(-1)
                cinv[new] = torch.cholesky_inverse(ch)
                known[new] = True
        if inverse:
            return chol[c], logdet[c], cinv[c]
        return chol[c], logdet[c]

    def _std_band(self, chol: torch.Tensor, noise_var: float | None = None) -> torch.Tensor:
        """(B, T, N) predictive std of every DoF from precision factors chol (B, r, r) and
        the observation noise variance (default: the model's)."""
        noise_var = self.noise_var if noise_var is None else noise_var
        b, r = chol.shape[0], chol.shape[-1]
        if b < _STD_PAIRS_MIN_BATCH:
            # |row g_t of H F L^-T|^2 per step and DoF, as the column sums of
            # (L^-1 (H F)^T)^2: one (r, r) x (r, T N) product, then a sum over r that runs
            # along contiguous rows
            z_t = latent_factor(chol).transpose(-1, -2)  # L^-1 (B, r, r)
            ft = self._mean_map[:r]  # (H F)^T in original units, (r, T N)
            dev = z_t[0] @ ft if b == 1 else z_t @ ft  # (r, T N) or (B, r, T N)
            var = dev.square_().sum(-2)
        else:
            # a batch: g_t^T P g_t with P = C^-1 = L^-T L^-1, as one GEMM of every item's
            # upper triangle of P (doubled off the diagonal) against the fixed products
            # g_ta g_tb (T N, r (r + 1) / 2); (B, r, T N) would be formed otherwise
            pairs, iu = self._std_pairs()
            p = torch.cholesky_inverse(chol)[:, iu[0], iu[1]]
            var = (p @ pairs.T).clamp_min_(0)  # rounding only can take it below 0
        var = var.view(-1, self.length, self.n_dofs) + noise_var * self.scale**2
        return var.sqrt_()

    def _std_table(
        self,
        n_obs: int,
        token,
        t_star: torch.Tensor,
        chol: torch.Tensor | None = None,
        noise_var: float | None = None,
    ) -> torch.Tensor:
        """The std band (B, T, N) of predictions whose factors are the kept ones of
        (T' = n_obs, t*, ``token``): one band per distinct t*, formed when first asked for
        and kept beside the factors (a batch of B predictions costs its distinct t* values,
        and a stream whose t* recurs costs a gather). A band not yet kept is formed from
        ``chol`` (B, r, r), the predictions' own factors, row by row as t_star (B,) names
        them; without ``chol`` (``prepare``) from the kept factors. ``noise_var``: the noise
        the factors were formed with (default: the model's)."""
        noise_var = self.noise_var if noise_var is None else noise_var
        tab = self._obs_pos_rows
        key = ("std", n_obs, noise_var, token, tab.dtype, tab.device)
        t, n = self.length, self.n_dofs
        table, known = self._kept_table(
            key,
            lambda: (
                torch.empty((t + 1, t, n), dtype=tab.dtype, device=tab.device),
                torch.zeros(t + 1, dtype=torch.bool, device=tab.device),
            ),
        )
        missing = ~known[t_star]
        if bool(missing.any()):
            with keeping():
                if chol is None:
                    new = torch.unique(t_star[missing])
                    hit, _ = self._env_lam_token()
                    e_lam = None if hit is None else hit[2]
                    factors = self._candidate_chols(n_obs, new, e_lam, token)[0]
                else:  # a prediction with each missing t* (they share the kept factor: any one)
                    where = torch.nonzero(missing).squeeze(-1)
                    new, slot = torch.unique(t_star[where], return_inverse=True)
                    pick = torch.empty(new.shape[0], dtype=torch.long, device=where.device)
                    pick.scatter_(0, slot, where)
                    factors = chol[pick]
                table[new] = self._std_band(factors, noise_var)
                known[new] = True
        return table.index_select(0, t_star)  # (a plain gather: ~2.5x faster than table[t])

    def _std_pairs(self):
        """(pairs (T N, r (r + 1) / 2), iu): g_ta g_tb over the upper triangle iu of r x r,
        off-diagonal terms doubled, for the rows g_t of (H F) in original units, so that
        g_t^T P g_t = pairs_t . P[iu] for a symmetric P. Formed on first use (a batched std)."""
        hit = self._consts.get("std pairs")
        if hit is None:
            with keeping():
                r = self._pos_F.shape[-1]
                g = self._mean_map[:r].T  # (T N, r)
                iu = torch.triu_indices(r, r, device=g.device)
                w = torch.where(iu[0] == iu[1], 1.0, 2.0).to(g.dtype)
                hit = ((g[:, iu[0]] * g[:, iu[1]] * w).contiguous(), iu)
                self._consts["std pairs"] = hit
        return hit
