"""Prediction strategies: whether a fitted prior's predictions memoise what they compute.

In the linear-Gaussian model, T' observed frames placed for a candidate t* give observation
rows H F that depend on the fitted prior and on (T', t*), never on the observed values; so do
the Gram block (H F)^T H F, the Cholesky factor of C = I + Lambda (+ the e* rows' Lambda, the
same for every e* where they are linearised at the prior mean), C^-1, and the whole predictive
std band. Only the residual, and with it eta, the posterior mean and the evidence of each
candidate, depends on what was observed.

A strategy is a memo of those quantities and nothing more: the maths that forms them, and the
search that asks for them, are [`eaip_torch.engine`][eaip_torch.engine]'s, and the memo never
calls them. The maths asks the memo for a quantity under a key (`rows`, `row_views`, `const`,
`entry`); the memo answers with what it keeps, with a [`Missing`][eaip_torch.strategy.Missing]
naming the rows it lacks, or with None where it keeps nothing of that kind. The maths forms
what is missing and hands it back (`Missing.fill`, `keep_const`, `keep_entry`), inside the
memo's `keeping` context (its lock, without autograd), so that two threads never form the
same rows twice. The engine's `memo_rows`, `memo_const` and `memo_entry` are that exchange,
written once.

* `PerCall` keeps nothing: every quantity is formed on every call;
* `KeptTables` (the default) keeps them, indexed by t*, so that the slowly varying t* of a
  control loop finds them. A table is kept only if it fits the strategy's byte budget
  (``max_bytes``, 256 MB by default) -- its size is known before it is made; one that does not
  fit is never made, and that quantity is formed per call instead. At most ``max_lengths``
  observed lengths are kept; the least recently used go first.

A strategy belongs to one [`FittedPrior`][eaip_torch.engine.FittedPrior] (a refit builds a new prior
with a fresh strategy, so nothing kept is ever stale). Switch keeping off with
``model.keep_tables = False`` (or on again with ``True``).
"""

from __future__ import annotations

import contextlib
import threading

import torch

from ._checks import check_int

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


def _nbytes(entry) -> int:
    """The bytes of the tensors an entry holds, in tuples and lists at any depth."""
    if isinstance(entry, torch.Tensor):
        return entry.nbytes
    if isinstance(entry, tuple | list):
        return sum(_nbytes(x) for x in entry)
    return 0


def _by_block(c: torch.Tensor, per: int, t1: int) -> list:
    """The t* values c (1-D long) of a table kept in blocks of ``per`` consecutive t* (of
    ``t1`` = T + 1 in all), by block: (block, its rows of c (local indices), where they sit
    in c, or None where c lies in one block)."""
    if per == t1:
        return [(0, c, None)]
    if c.shape[0] < 3:
        first, last = int(c[0]) // per, int(c[-1]) // per
    else:
        lo, hi = torch.aminmax(c)
        first, last = int(lo) // per, int(hi) // per
    if first == last:
        return [(first, c - first * per if first else c, None)]
    ids = torch.div(c, per, rounding_mode="floor")
    out = []
    for b in torch.unique(ids).tolist():
        where = torch.nonzero(ids == b).squeeze(-1)
        out.append((b, c[where] - b * per, where))
    return out


def _read(parts: list, entries: dict, n: int, views: bool):
    """Rows of blocks ``entries`` (block -> its tensors and mask) at ``parts`` (`_by_block`)
    for n values: gathered into new tensors (n, *shape), or (``views``) a list of n tuples
    of views into the blocks."""
    if views:
        out = [None] * n
        for b, local, where in parts:
            tensors = entries[b][:-1]
            for j, i in enumerate(local.tolist()):
                out[j if where is None else int(where[j])] = tuple(x[i] for x in tensors)
        return out
    if len(parts) == 1:
        b, local, _ = parts[0]
        return tuple(x.index_select(0, local) for x in entries[b][:-1])
    outs = None
    for b, local, where in parts:
        got = [x.index_select(0, local) for x in entries[b][:-1]]
        if outs is None:
            outs = [x.new_empty((n, *x.shape[1:])) for x in got]
        for o, x in zip(outs, got, strict=True):
            o[where] = x
    return tuple(outs)


class Missing:
    """What a read of kept rows (`KeptTables.rows`, `KeptTables.row_views`) did not all find.
    Inside `keeping` (the lock, so no other thread fills them meanwhile): `values` names
    the t* values still missing, the caller forms their rows, and `fill` keeps them and
    returns what the read would have (the blocks read are those this object holds, kept or
    not by then: another thread may drop a block to make room, never the rows read from it)."""

    def __init__(self, memo, key, shapes, prior, c, views, row_bytes, per, parts):
        self._memo, self._key, self._shapes, self._prior = memo, key, shapes, prior
        self._n, self._views, self._row_bytes, self._per = c.shape[0], views, row_bytes, per
        self._parts = parts
        self._entries: dict = {}

    def values(self) -> torch.Tensor:
        """The t* values (1-D long, sorted, distinct) whose rows no block holds yet."""
        miss = []
        per = self._per
        for b, local, _ in self._parts:
            entry = self._memo.block(
                (*self._key, b), per, self._shapes, self._prior, self._row_bytes
            )
            self._entries[b] = entry
            have = entry[-1].index_select(0, local)
            if not bool(have.all()):
                miss.append(local[~have] + b * per)
        if not miss:
            return self._parts[0][1].new_empty(0)
        return torch.unique(torch.cat(miss))

    def fill(self, values: torch.Tensor, formed: tuple):
        """Keep ``formed`` (a tuple of (len(values), *shape) tensors, one per shape of the
        table) as the rows of ``values`` (those `values` named), and return the rows read."""
        per = self._per
        with _LOCK:
            ids = torch.div(values, per, rounding_mode="floor") if values.numel() else None
            for b, old in list(self._entries.items()):
                # the block as kept now (most recently used): forming the rows may have asked
                # for other tables whose blocks dropped this one; the rows it held then carry
                # over into the one kept in its place
                entry = self._memo.block(
                    (*self._key, b), per, self._shapes, self._prior, self._row_bytes
                )
                if entry is not old:
                    carry = old[-1] & ~entry[-1]
                    for dst, src in zip(entry, old, strict=True):
                        dst[carry] = src[carry]
                    self._entries[b] = entry
                if ids is not None:
                    sel = None if len(self._entries) == 1 else torch.nonzero(ids == b).squeeze(-1)
                    local = (values if sel is None else values[sel]) - b * per
                    for dst, src in zip(entry[:-1], formed, strict=True):
                        dst[local] = src if sel is None else src[sel]
                    entry[-1][local] = True
        return _read(self._parts, self._entries, self._n, self._views)


class PerCall:
    """Keeps nothing: every quantity a prediction asks for is formed on every call."""

    keeps_tables = False
    max_bytes = 0  # the budget of what it keeps: nothing

    def fits_const(self, nbytes: int) -> bool:
        """Whether a constant of ``nbytes`` would be kept: never."""
        return False

    def fresh(self) -> PerCall:
        """A new, empty strategy of the same kind and settings."""
        return type(self)()

    # --- the memo: nothing is kept ------------------------------------------------------
    def rows(self, key: tuple, shapes: list, prior, c: torch.Tensor):
        """Rows ``c`` of the table ``key``: None, the caller forms them."""
        return None

    def row_views(self, key: tuple, shapes: list, prior, values: list):
        """Views of rows ``values`` of the table ``key``: None, the caller forms them."""
        return None

    def const(self, key: tuple):
        """The constant kept under ``key``: None, none is kept."""
        return None

    def keep_const(self, key: tuple, value):
        """``value``, not kept."""
        return value

    def entry(self, key: tuple):
        """The entry kept under ``key``: None, none is kept."""
        return None

    def keep_entry(self, key: tuple, value):
        """``value``, not kept."""
        return value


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
        """Bytes kept now: the tables, the entries and the constants."""
        kept = list(self.tables.values()) + list(self.consts.values())
        return sum(_nbytes(v) for v in kept)

    def rows(self, key: tuple, shapes: list, prior, c: torch.Tensor):
        """Rows ``c`` (1-D long: t* values, 0 ... T) of the kept table ``key`` (observed
        length at key[1]) for ``shapes`` (a row shape and a dtype each): a tuple of tensors
        (len(c), *shape) where every row is kept, a `Missing` where some are not (the
        caller forms them), None where one row alone does not fit the budget (the caller
        forms what it needs per call).

        A table is kept whole where it takes at most max_bytes / 8, else in blocks of
        consecutive t* (about max_bytes / 256 each), allocated on first use: the slowly
        varying t* of a control loop reads one or two blocks, and a long movement never
        allocates rows for t* it does not meet. A new length beyond ``max_lengths`` drops the
        least recently used length's blocks, and beyond ``max_bytes`` the least recently used
        blocks go."""
        row_bytes, per = self.layout(shapes, prior)
        if row_bytes is None:
            return None
        if c.shape[0] == 1:  # one row (a single prediction's band): no tensor bookkeeping
            v = int(c)
            b = v // per
            entry = self.block((*key, b), per, shapes, prior, row_bytes)
            i = v - b * per
            known = entry[-1]
            if known.numpy()[i] if known.device.type == "cpu" else bool(known[i]):
                return tuple(x[i : i + 1].clone() for x in entry[:-1])
        return self._lookup(key, shapes, prior, c, False, row_bytes, per)

    def row_views(self, key: tuple, shapes: list, prior, values: list):
        """As `rows`, but a list (one per value) of tuples of views into the kept
        blocks, without copying them out: for large rows read once each."""
        row_bytes, per = self.layout(shapes, prior)
        if row_bytes is None:
            return None
        c = torch.tensor(values, dtype=torch.long)
        return self._lookup(key, shapes, prior, c, True, row_bytes, per)

    def _lookup(self, key, shapes, prior, c, views, row_bytes, per):
        """The rows c read from their blocks where all are kept, else a `Missing`."""
        parts = _by_block(c, per, prior.length + 1)
        entries = {}
        for b, local, _ in parts:
            entry = self.block((*key, b), per, shapes, prior, row_bytes)
            if not bool(entry[-1].index_select(0, local).all()):
                return Missing(self, key, shapes, prior, c, views, row_bytes, per, parts)
            entries[b] = entry
        return _read(parts, entries, c.shape[0], views)

    def layout(self, shapes: list, prior):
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

    def block(self, key: tuple, per: int, shapes: list, prior, row_bytes: int):
        """The kept block ``key`` (a table's key and a block index): ``per`` rows of each of
        ``shapes`` and a mask of the rows filled in, made empty on first use, beyond the
        budget the least recently used blocks dropped first (see `rows`). Every read of a
        block goes through this method, so a subclass (or a test of another thread's
        eviction) may wrap it. Thread-safe."""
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
        self._evict(nbytes)

    def _evict(self, nbytes: int) -> None:
        """Drop the least recently used tables and entries until ``nbytes`` more fit the
        budget, then, where the constants alone still leave no room, the oldest constants
        (under the lock): what is kept never passes max_bytes, however many kinds of
        constant there are."""
        total = self.nbytes
        for cache in (self.tables, self.consts):
            for k in list(cache):
                if total + nbytes <= self.max_bytes:
                    return
                total -= _nbytes(cache.pop(k))

    def fits_const(self, nbytes: int) -> bool:
        """Whether a constant of ``nbytes`` would be kept (see `keep_const`)."""
        return nbytes <= self.max_bytes // 8

    def const(self, key: tuple):
        """The constant kept under ``key``, or None."""
        return self.consts.get(key)

    def keep_const(self, key: tuple, value):
        """``value``, kept under ``key`` where it takes at most max_bytes / 8 (the rule of an
        entry; the tables and entries, then the oldest constants, make room for it). It
        replaces the constants of the same kind (key[0]) kept for earlier states of the
        likelihood."""
        with _LOCK:
            for k in [k for k in self.consts if k[0] == key[0]]:
                del self.consts[k]
            nbytes = _nbytes(value)
            if self.fits_const(nbytes):
                self._evict(nbytes)
                self.consts[key] = value
        return value

    def entry(self, key: tuple):
        """The entry kept under ``key`` (a tuple of tensors; key[1] the observed length), or
        None."""
        with _LOCK:
            hit = self.tables.pop(key, None)
            if hit is not None:
                self.tables[key] = hit  # most recently used last
        return hit

    def keep_entry(self, key: tuple, value):
        """``value``, kept whole under ``key`` where it takes at most max_bytes / 8; the least
        recently used entries go first to make room."""
        with _LOCK:
            nbytes = _nbytes(value)
            if nbytes <= self.max_bytes // 8:
                self._make_room(key, nbytes)
                self.tables[key] = value
        return value
