"""KeptTables' table bookkeeping (eaip_torch/strategy.py): the layout of a table (whole or in
blocks of consecutive t*) at the borders of its byte budget, rows read across blocks in any
order, the eviction of the least recently used lengths and blocks, the kept constants, and
fresh(). Kept tables are a cache: every row read must be the per-call one, and the bytes kept
never exceed max_bytes (whole predictions, kept against per call, over random models and
inputs: test_memo_property.py). Written to kill the mutants of issue 15 part 4 (see
docs/mutation-report.md)."""

import copy

import pytest
import torch
from conftest import module_scope, tol

import eaip_torch as ep
from eaip_torch import engine
from eaip_torch.strategy import KeptTables, PerCall


@pytest.fixture(scope=module_scope)
def ip(small_toy):
    m = ep.InteractionPrimitive(observed_dofs=[0, 1], noise_var=1e-3)
    return m.fit(small_toy.train, lengths=small_toy.train_lengths)


def _gram_row_bytes(prior):
    """One row of the kept Gram table as the budget counts it: r x r float64 and a mask
    byte."""
    return 1 + prior.rank**2 * prior.observed_position_table.element_size()


def _kept(prior, **budget):
    """The prior with a fresh KeptTables of ``budget`` as its memo: (prior, its memo)."""
    p = prior.replace(strategy=KeptTables(**budget))
    return p, p.strategy


def _check_grams(kt, prior, n_obs, c):
    """engine.grams of t* values c, memoised in kt (``prior``'s memo), equals the prior's
    per-call Gram blocks, and the budget holds."""
    assert prior.strategy is kt
    got = engine.grams(prior, n_obs, c)
    want = prior.position_grams(n_obs, c)
    # the same products on a subset of the rows, sums over at most T' n: eps T' n of the
    # largest entry (measured <= 2.2e-16 absolute: margin > 2e3)
    atol = tol(torch.float64, size=n_obs * len(prior.observed_dofs)) * float(want.abs().max())
    torch.testing.assert_close(got, want, rtol=0, atol=atol)
    assert kt.nbytes <= kt.max_bytes


def _lengths_kept(kt):
    return {k[1] for k in kt.tables}


@pytest.mark.parametrize(
    "budget, want_per",
    [
        # (max_bytes as a function of one row's bytes rb and T + 1 = t1, rows per block)
        (lambda rb, t1: 8 * rb - 1, None),  # one row exceeds max_bytes // 8: nothing kept
        (lambda rb, t1: 8 * rb, 1),  # one row is exactly max_bytes // 8: blocks of one row
        (lambda rb, t1: 8 * t1 * rb, "t1"),  # the whole table is exactly max_bytes // 8
        (lambda rb, t1: 8 * t1 * rb - 1, 3),  # just over: blocks of (mb // 256) // rb rows
        (lambda rb, t1: 512 * rb, 2),  # blocks of exactly (mb // 256) // rb = 2 rows
    ],
)
def test_a_table_s_layout_at_the_borders_of_its_budget(ip, budget, want_per):
    """The (row bytes, rows per block) of a table as KeptTables' docstring gives them: the rows
    read (t* spread over the whole horizon, unsorted, repeated) are the per-call ones, and each
    block kept has exactly that many rows of those bytes (none where one row does not fit)."""
    prior = ip.prior
    rb, t1 = _gram_row_bytes(prior), prior.length + 1
    prior, kt = _kept(prior, max_bytes=budget(rb, t1))
    c = torch.tensor([prior.length, 0, 57, 3, 57, 119, 2, 64])
    _check_grams(kt, prior, 25, c)
    _check_grams(kt, prior, 25, c)  # read back
    if want_per is None:
        assert kt.tables == {}
        return
    per = t1 if want_per == "t1" else want_per
    assert kt.tables
    for key, entry in kt.tables.items():
        assert key[:2] == ("gram", 25)
        assert all(x.shape[0] == per for x in entry)
        assert sum(x.nbytes for x in entry) == per * rb
    assert {k[-1] for k in kt.tables} == {int(v) // per for v in c}


@pytest.mark.parametrize("c", [[0, 4, 1], [4, 0, 1], [7, 6], [3, 5, 4], [5, 3, 4, 3]])
def test_rows_in_any_order_within_one_block_or_across_blocks(ip, c):
    """Blocks of 2 and of 3 rows: t* values unsorted, whose first and last lie in one block
    while the others do not, or all in one block not yet made."""
    prior = ip.prior
    rb, t1 = _gram_row_bytes(prior), prior.length + 1
    for mb in (512 * rb, 8 * t1 * rb - 1):  # 2, 3 rows per block
        p, kt = _kept(prior, max_bytes=mb)
        _check_grams(kt, p, 25, torch.tensor(c))
        _check_grams(kt, p, 25, torch.tensor(c[::-1]))


def test_a_full_budget_keeps_exactly_max_bytes_and_drops_the_oldest_blocks(ip):
    """Blocks of 2 rows under a budget of exactly 256 of them: filling every t* of 5 observed
    lengths (305 blocks) keeps max_bytes exactly (a block goes only where the new one would
    not fit), and those kept are the most recently used ones."""
    prior = ip.prior
    rb = _gram_row_bytes(prior)
    prior, kt = _kept(prior, max_bytes=512 * rb)
    every = torch.arange(0, prior.length + 1)
    order = []
    for n_obs in (5, 9, 14, 25, 40):
        for lo in range(0, prior.length + 1, 8):  # in slices, as a loop would meet them
            _check_grams(kt, prior, n_obs, every[lo : lo + 8])
        order += [(n_obs, b) for b in range(61)]
    assert kt.nbytes == kt.max_bytes
    assert [(k[1], k[-1]) for k in kt.tables] == order[-256:]


def test_more_observed_lengths_than_max_lengths_drop_the_least_recently_used(ip):
    """max_lengths = 3 and 5 lengths, each with t* spread over the horizon (blocks of 3
    rows): at most 3 lengths are kept, the least recently used one goes first, and a new
    block of a length already kept drops no other length."""
    prior = ip.prior
    rb, t1 = _gram_row_bytes(prior), prior.length + 1
    prior, kt = _kept(prior, max_bytes=8 * t1 * rb - 1, max_lengths=3)
    c = torch.tensor([2, 40, 80, 120])
    for n_obs in (5, 9, 14):
        _check_grams(kt, prior, n_obs, c)
    assert _lengths_kept(kt) == {5, 9, 14}
    _check_grams(kt, prior, 5, c)  # 5 used again: 9 is now the least recently used
    _check_grams(kt, prior, 5, torch.tensor([60]))  # a new block of 5 drops nothing
    assert _lengths_kept(kt) == {5, 9, 14}
    _check_grams(kt, prior, 25, c)
    assert _lengths_kept(kt) == {5, 14, 25}
    # blocks of 5 made before and after 25 are all kept
    assert {k[-1] for k in kt.tables if k[1] == 5} == {int(v) // 3 for v in c} | {20}
    _check_grams(kt, prior, 40, c)
    assert _lengths_kept(kt) == {5, 25, 40}

    p1, one = _kept(prior, max_bytes=8 * t1 * rb - 1, max_lengths=1)
    for n_obs in (5, 9, 5):
        _check_grams(one, p1, n_obs, c)
        assert _lengths_kept(one) == {n_obs}


def test_kept_predictions_under_a_small_budget_and_few_lengths_equal_per_call(ip, small_toy):
    """Whole predictions from 4 observed lengths under a budget that keeps tables in blocks
    and 2 lengths at most: the per-call ones, within the budget after every call."""
    rb, t1 = _gram_row_bytes(ip.prior), ip.length + 1
    kept, per_call = copy.deepcopy(ip), copy.deepcopy(ip)
    kept.prediction_strategy = KeptTables(max_bytes=8 * t1 * rb - 1, max_lengths=2)
    per_call.keep_tables = False
    kt = kept.prior.strategy  # the fitted state's own strategy, of that budget
    assert kt.max_bytes == 8 * t1 * rb - 1 and kt.max_lengths == 2
    for n_obs in (20, 45, 70, 20, 100):
        obs, _ = small_toy.observe(n_obs)
        for i in range(2):
            a, b = kept.predict(obs[i]), per_call.predict(obs[i])
            assert torch.equal(a.t_star, b.t_star)
            # the frames' sums over T' n rows solved with C = I + Lambda: eps T' n cond(C)
            # of the largest value (measured 1.4e-14, mean and band: margin > 1e3)
            rel = tol(torch.float64, size=n_obs * 2, cond=float(b.precision_condition.max()))
            for x, y in ((a.mean, b.mean), (a.std, b.std)):
                assert float((x - y).abs().max()) <= rel * float(y.abs().max())
            assert kt.nbytes <= kt.max_bytes
        assert 0 < len(_lengths_kept(kt)) <= 2  # the predictions kept tables, of 2 lengths at most


def test_a_constant_is_made_once_per_state_and_replaces_the_earlier_states(small_toy):
    """The e* rows at the prior mean (engine.env_prior) are made once per state of the
    likelihood and kept in consts; an in-place edit of the likelihood (a new state) makes
    them anew, of the edited likelihood, and drops the earlier state's, while a constant of
    another kind (the std pairs) stays kept."""
    m = ep.EnvironmentAdaptiveIP(observed_dofs=[0, 1], noise_var=1e-3)
    m.fit(small_toy.train, small_toy.train_env, lengths=small_toy.train_lengths)
    prior, kt = _kept(m.prior)
    pairs = engine.memo_const(kt, ("std pairs",), prior.std_pairs)
    assert engine.memo_const(kt, ("std pairs",), prior.std_pairs) is pairs
    assert kt.const(("std pairs",)) is pairs
    first = engine.env_prior(prior)
    assert engine.env_prior(prior) is first and len(kt.consts) == 2
    with torch.no_grad():
        m.env_likelihood.weight.mul_(2.0)
    second = engine.env_prior(prior)
    assert second is not first and engine.env_prior(prior) is second
    # the edited likelihood's rows: the same function of the same state (measured 0)
    for got, want in zip(second, prior.env_prior_rows(), strict=True):
        assert torch.equal(got, want)
    assert not torch.equal(second[1], first[1])
    kept = list(kt.consts.values())
    assert len(kept) == 2 and any(v is pairs for v in kept) and any(v is second for v in kept)


def test_the_smallest_budgets_are_accepted_and_fresh_keeps_them(ip):
    """max_bytes = 0 (nothing kept: every row per call) and max_lengths = 1 are valid;
    below them a ValueError names the argument. fresh() is empty, with the same budget."""
    p0, zero = _kept(ip.prior, max_bytes=0)
    _check_grams(zero, p0, 25, torch.tensor([3, 90]))
    assert zero.tables == {} and zero.nbytes == 0
    assert KeptTables(max_lengths=1).max_lengths == 1
    with pytest.raises(ValueError, match="max_bytes"):
        KeptTables(max_bytes=-1)
    with pytest.raises(ValueError, match="max_lengths"):
        KeptTables(max_lengths=0)
    p, kt = _kept(ip.prior, max_bytes=12345, max_lengths=3)
    _check_grams(kt, p, 25, torch.tensor([3, 90]))
    new = kt.fresh()
    assert isinstance(new, KeptTables) and new is not kt
    assert (new.max_bytes, new.max_lengths) == (12345, 3)
    assert new.tables == {} and new.consts == {}


def test_an_entry_is_made_once_kept_within_its_budget_and_read_back():
    """An entry through the engine's exchange with the memo (engine.memo_entry): made by
    make() on first use and read back (the same tensors, make not called again); an entry of
    exactly max_bytes // 8 bytes is kept, one of a byte more is returned unkept (made anew on
    every call); PerCall keeps nothing and memo_entry does not call make (the caller takes its
    per-call route)."""
    calls = []

    def make(nbytes):
        def fill():
            calls.append(nbytes)
            return (torch.zeros(nbytes, dtype=torch.uint8),)

        return fill

    kt = KeptTables(max_bytes=8 * 100)
    assert kt.entry(("present", 25, 1)) is None
    first = engine.memo_entry(kt, ("present", 25, 1), make(100))
    assert engine.memo_entry(kt, ("present", 25, 1), make(100)) is first and calls == [100]
    assert kt.entry(("present", 25, 1)) is first
    assert kt.nbytes == 100 <= kt.max_bytes
    other = engine.memo_entry(kt, ("present", 25, 2), make(101))  # over max_bytes // 8
    assert other[0].numel() == 101 and ("present", 25, 2) not in kt.tables
    engine.memo_entry(kt, ("present", 25, 2), make(101))
    assert calls == [100, 101, 101] and kt.nbytes == 100
    assert engine.memo_entry(PerCall(), ("present", 25, 1), make(100)) is None
    assert calls == [100, 101, 101]


def test_a_block_dropped_by_another_thread_mid_read_still_gives_the_filled_rows(ip):
    """Another thread making room can drop a block between a read finding it unfilled and
    the fill, or drop it after the fill and make a new empty block in its place. A single row
    (``rows`` of one t*) and ``row_views``, through the engine's exchange (memo_rows), then
    read the block that was filled, never an unfilled one (uninitialised memory): both
    simulated here, deterministically, by a memo whose every block read drops the block it
    returns (before: the next read makes a new empty one; after: one is made at once)."""
    prior, kt = _kept(ip.prior, max_bytes=512 * _gram_row_bytes(ip.prior))  # 2 rows a block
    want = prior.position_grams(25, torch.tensor([57, 58, 90]))
    real = kt.block
    r = prior.rank
    dt = prior.observed_position_table.dtype

    def fill(v):
        return (prior.position_grams(25, v),)

    def drop_before(key, *args):  # the block read is dropped: the next read makes it anew
        entry = real(key, *args)
        kt.tables.pop(key, None)
        return entry

    def drop_after(key, *args):  # dropped, and a new empty block made in its place
        entry = real(key, *args)
        kt.tables.pop(key, None)
        real(key, *args)
        return entry

    shapes = [((r, r), dt)]
    t = tol(torch.float64, size=25 * 2) * float(want.abs().max())
    for spy in (drop_before, drop_after):
        kt.tables.clear()
        kt.block = spy
        try:
            (one,) = engine.memo_rows(prior, ("gram", 25, dt), shapes, torch.tensor([57]), fill)
            views = engine.memo_rows(prior, ("gram", 25, dt), shapes, [58, 90], fill, views=True)
        finally:
            kt.block = real
        torch.testing.assert_close(one[0], want[0], rtol=0, atol=t)
        torch.testing.assert_close(views[0][0], want[1], rtol=0, atol=t)
        torch.testing.assert_close(views[1][0], want[2], rtol=0, atol=t)


@pytest.mark.parametrize("kind", ["const", "entry"])
def test_two_threads_asking_for_one_missing_entry_make_it_once(kind):
    """Two threads that miss the same constant or entry at once: the second waits for the
    first's make() and reads what it kept, instead of making it again and replacing it."""
    import threading
    import time

    kt = KeptTables()
    calls, got = [], []

    def make():
        calls.append(1)
        time.sleep(0.3)  # the second thread arrives while this one makes it
        return (torch.zeros(4),)

    def ask():
        got.append(getattr(engine, f"memo_{kind}")(kt, ("present", 25, 1), make))

    threads = [threading.Thread(target=ask) for _ in range(2)]
    for t in threads:
        t.start()
        time.sleep(0.05)
    for t in threads:
        t.join()
    assert calls == [1] and got[0] is got[1]


def test_a_constant_is_kept_only_within_the_budget_and_counted():
    """A constant is kept where it takes at most max_bytes / 8, as an entry is, and counted
    in nbytes; a larger one is returned unkept. PerCall keeps none. (A constant was kept
    whatever the budget, and nbytes did not count it.)"""

    def make(n):
        return lambda: (torch.zeros(n, dtype=torch.float64), torch.arange(2))

    kt = KeptTables(max_bytes=8 * 800 + 8 * 16)  # max_bytes / 8 = 816 bytes
    small = engine.memo_const(kt, ("small",), make(100))  # 800 + 16 bytes: fits exactly
    assert engine.memo_const(kt, ("small",), make(100)) is small and kt.nbytes == 816
    big = engine.memo_const(kt, ("big",), make(101))  # 808 + 16: one element too many
    assert big[0].shape == (101,) and ("big",) not in kt.consts and kt.nbytes == 816
    pc = PerCall()
    assert engine.memo_const(pc, ("small",), make(1)) is not engine.memo_const(
        pc, ("small",), make(1)
    )


def test_constants_of_many_kinds_together_stay_within_the_budget():
    """Each constant may take max_bytes / 8, and only one per kind is kept: twelve kinds of
    the largest size would take 1.5 max_bytes. The oldest constants go (after every table)
    so that what is kept never passes max_bytes, and the newest is kept."""
    kt = KeptTables(max_bytes=8 * 800)  # max_bytes / 8 = 800 bytes = 100 float64
    engine.memo_entry(kt, ("present", 25, 1), lambda: (torch.zeros(50, dtype=torch.float64),))
    for kind in range(12):
        engine.memo_const(kt, (f"kind{kind}",), lambda: (torch.zeros(100, dtype=torch.float64),))
        assert kt.nbytes <= kt.max_bytes
        assert (f"kind{kind}",) in kt.consts
    assert not kt.tables and len(kt.consts) == 8 and ("kind4",) in kt.consts


class _KeptByAnotherThread(KeptTables):
    """A memo whose first read of an entry or constant misses, and which another thread fills
    right after that miss (before the asking thread takes the lock): deterministic, so that the
    exchange's second look under the lock is seen to matter."""

    def __init__(self, made):
        super().__init__()
        self.made = made
        self.first = {"entry": True, "const": True}

    def entry(self, key):
        if self.first["entry"]:
            self.first["entry"] = False
            self.keep_entry(key, self.made)  # the other thread keeps it just after the miss
            return None
        return super().entry(key)

    def const(self, key):
        if self.first["const"]:
            self.first["const"] = False
            self.keep_const(key, self.made)
            return None
        return super().const(key)


@pytest.mark.parametrize("kind", ["const", "entry"])
def test_an_entry_another_thread_kept_after_a_miss_is_read_not_made_again(kind):
    """engine.memo_entry / memo_const look again under the memo's lock: what another thread
    kept between the first miss and the lock is returned, and make() is not called (a second
    make would form it twice and replace the kept one)."""
    made = (torch.zeros(4),)
    kt = _KeptByAnotherThread(made)
    calls = []

    def make():
        calls.append(1)
        return (torch.ones(4),)

    got = getattr(engine, f"memo_{kind}")(kt, ("present", 25, 1), make)
    assert got is made and calls == []
