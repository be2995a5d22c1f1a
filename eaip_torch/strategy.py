"""Prediction strategies: whether a fitted prior's predictions memoise what they compute.

In the linear-Gaussian model, T' observed frames placed for a candidate t* give observation
rows H F that depend on the fitted prior and on (T', t*), never on the observed values; so do
the Gram block (H F)^T H F, the Cholesky factor of C = I + Lambda (+ the e* rows' Lambda, the
same for every e* where they are linearised at the prior mean), C^-1, and the whole predictive
std band. Only the residual, and with it eta, the posterior mean and the evidence of each
candidate, depends on what was observed.

A strategy is a memo of those quantities and nothing more: the maths that forms them, and the
search that asks for them, are [`eaip_torch.engine`][eaip_torch.engine]'s. The engine asks the
memo for a quantity under a key and hands it the function that forms it; the memo answers
with what it keeps or None, and never calls into the maths on its own.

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
    def rows(self, key: tuple, shapes: list, prior, c: torch.Tensor, fill):
        """Rows ``c`` of the table ``key``, or None: the caller forms them."""
        return None

    def row_views(self, key: tuple, shapes: list, prior, values: list, fill):
        """Views of rows ``values`` of the table ``key``, or None: the caller forms them."""
        return None

    def const(self, key: tuple, make):
        """What ``make()`` forms under ``key``: formed now."""
        return make()

    def entry(self, key: tuple, make):
        """A kept entry (a tuple of tensors) ``key``, or None: the caller forms it."""
        return None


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

    def rows(self, key: tuple, shapes: list, prior, c: torch.Tensor, fill):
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
        row_bytes, per = self.layout(shapes, prior)
        if row_bytes is None:
            return None
        if c.shape[0] == 1:  # one row (a single prediction's band): no tensor bookkeeping
            v = int(c)
            b = v // per
            entry = self.block((*key, b), per, shapes, prior, row_bytes)
            i = v - b * per
            known = entry[-1]
            if not (known.numpy()[i] if known.device.type == "cpu" else bool(known[i])):
                # the block that was filled: another thread may have dropped this one meanwhile
                # (making room), and its row would then never be filled
                entry = self.block_rows(key, b, per, shapes, prior, c, fill, row_bytes, False)
            return tuple(x[i : i + 1].clone() for x in entry[:-1])
        if per == prior.length + 1:
            return self.block_rows(key, 0, per, shapes, prior, c, fill, row_bytes)
        first, last = (int(c[0]) // per, int(c[-1]) // per) if c.shape[0] < 3 else (None, None)
        if first is None:
            lo, hi = torch.aminmax(c)
            first, last = int(lo) // per, int(hi) // per
        if first == last:
            return self.block_rows(key, first, per, shapes, prior, c, fill, row_bytes)
        ids = torch.div(c, per, rounding_mode="floor")
        blocks = torch.unique(ids).tolist()
        outs = None
        for b in blocks:
            where = torch.nonzero(ids == b).squeeze(-1)
            got = self.block_rows(key, b, per, shapes, prior, c[where], fill, row_bytes)
            if outs is None:
                outs = [x.new_empty((c.shape[0], *x.shape[1:])) for x in got]
            for o, x in zip(outs, got, strict=True):
                o[where] = x
        return tuple(outs)

    def row_views(self, key: tuple, shapes: list, prior, values: list, fill):
        """As `rows`, but a list (one per value) of tuples of views into the kept
        blocks, without copying them out: for large rows read once each. None where one row
        does not fit the budget."""
        row_bytes, per = self.layout(shapes, prior)
        if row_bytes is None:
            return None
        out = [None] * len(values)
        by_block: dict = {}
        for i, v in enumerate(values):
            by_block.setdefault(v // per, []).append(i)
        for b, items in by_block.items():
            c = torch.tensor([values[i] for i in items], dtype=torch.long)
            # views into the block that was filled, whether or not it is still kept (another
            # thread may drop it, or make a new empty one in its place, meanwhile)
            entry = self.block_rows(key, b, per, shapes, prior, c, fill, row_bytes, False)
            for i in items:
                out[i] = tuple(x[values[i] - b * per] for x in entry[:-1])
        return out

    def block_rows(self, key, b, per, shapes, prior, c, fill, row_bytes, gather=True):
        """Rows ``c`` (1-D long, t* values within block ``b``) of block ``b`` of table
        ``key``, the missing ones formed by ``fill`` and kept: gathered (``gather``), else the
        block itself (the tensors it holds, filled at ``c``, and its mask). `rows` and
        `row_views` read every block through this method, so a subclass (or a test of
        another thread's eviction) may wrap it: what they return is the block this call
        filled, whether or not it is still kept."""
        entry = self.block((*key, b), per, shapes, prior, row_bytes)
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
            return entry
        return tuple(x.index_select(0, local) for x in entry[:-1])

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
        budget the least recently used blocks dropped first (see `rows`). Thread-safe."""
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
        """Whether a constant of ``nbytes`` would be kept (see `const`)."""
        return nbytes <= self.max_bytes // 8

    def const(self, key: tuple, make):
        """make() under ``key``: kept where it takes at most max_bytes / 8 (the rule of an
        entry; the tables and entries, then the oldest constants, make room for it), else
        returned unkept. A new one drops the constants of the same kind (key[0]) kept for
        earlier states of the likelihood."""
        hit = self.consts.get(key)
        if hit is None:
            with keeping():
                hit = self.consts.get(key)  # another thread may have made it meanwhile
                if hit is None:
                    hit = make()
                    for k in [k for k in self.consts if k[0] == key[0]]:
                        del self.consts[k]
                    nbytes = _nbytes(hit)
                    if self.fits_const(nbytes):
                        self._evict(nbytes)
                        self.consts[key] = hit
        return hit

    def entry(self, key: tuple, make):
        """The kept entry ``key`` (a tuple of tensors; key[1] the observed length), made by
        ``make()`` on first use and kept whole, where it takes at most max_bytes / 8 (else
        returned unkept); the least recently used entries go first to make room."""
        with _LOCK:
            hit = self.tables.pop(key, None)
            if hit is not None:
                self.tables[key] = hit  # most recently used last
        if hit is None:
            with keeping():
                hit = self.tables.get(key)  # another thread may have made it meanwhile
                if hit is None:
                    hit = make()
                    nbytes = _nbytes(hit)
                    if nbytes <= self.max_bytes // 8:
                        self._make_room(key, nbytes)
                        self.tables[key] = hit
        return hit
