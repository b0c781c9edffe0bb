"""The interleaving is exact at every prefix; row choice is a seeded, computed permutation."""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from ovla_data.mix.sequence import (
    EpisodeOrder,
    Interleave,
    SampleOrder,
    integer_weights,
    permutation,
    source_key,
)
from ovla_data.mix.spec import MixSpecError


def prefix_errors(sources: np.ndarray, weights: list[int]) -> np.ndarray:
    """|count_s(n) - n w_s / W| for every prefix n (rows) and source s (columns)."""
    total = sum(weights)
    onehot = np.eye(len(weights), dtype=np.int64)[sources]
    counts = np.cumsum(onehot, axis=0)
    n = np.arange(1, len(sources) + 1)[:, None]
    return np.abs(counts * total - n * np.asarray(weights)) / total


@given(st.lists(st.integers(1, 60), min_size=1, max_size=6))
def test_every_prefix_is_within_one_sample(weights) -> None:
    inter = Interleave(weights)
    sources, _ = inter.sources_at(np.arange(3 * inter.period + 7))
    errors = prefix_errors(sources, weights)
    k = len(weights)
    bound = 1 - Fraction(1, 2 * k - 2) if k > 1 else 0
    assert errors.max() <= bound + 1e-12
    assert errors.max() < 1
    assert inter.max_error == pytest.approx(errors[: inter.period].max())


def test_megatron_greedy_would_be_a_full_sample_off() -> None:
    """The counterexample that rules out the plain "most behind goes next" greedy."""
    weights = [267, 4, 1, 1, 171]
    total, counts, worst = sum(weights), [0] * 5, 0.0
    for n in range(total):
        s = max(range(5), key=lambda s: ((n + 1) * weights[s] - counts[s] * total, -s))
        counts[s] += 1
        worst = max(worst, max(abs(counts[i] * total - (n + 1) * weights[i]) / total
                               for i in range(5)))
    assert worst == 1.0
    assert Interleave(weights).max_error < 1


def test_ten_to_one_layout() -> None:
    inter = Interleave([10, 1])
    assert "".join("rv"[s] for s in inter.sources_at(np.arange(22))[0]) == \
        "rrrrrvrrrrr" * 2
    assert inter.max_error == pytest.approx(5 / 11)


def test_positions_are_computed_not_replayed() -> None:
    """Far positions give the same answer as walking there: resuming is O(1)."""
    inter = Interleave([7, 3, 2])
    walk_sources, walk_occ = inter.sources_at(np.arange(5000))
    counts = np.zeros(3, dtype=np.int64)
    for i, s in enumerate(walk_sources):
        assert walk_occ[i] == counts[s]
        counts[s] += 1
    far = np.array([10**12 + 5, 10**12 + 6])
    sources, occ = inter.sources_at(far)
    base = inter.counts(10**12 + 5)
    assert occ[0] == base[sources[0]]
    for s in range(3):
        assert inter.position_of(s, int(inter.counts(4321)[s])) >= 4321


def test_counts_and_position_of_agree() -> None:
    inter = Interleave([10, 1])
    for n in (0, 1, 5, 6, 11, 1000, 12345):
        sources, _ = inter.sources_at(np.arange(n))
        assert inter.counts(n).tolist() == np.bincount(sources, minlength=2).tolist()
    assert inter.position_of(1, 0) == 5
    assert inter.position_of(0, 9) == 10


@pytest.mark.parametrize(("weights", "expected"), [
    ([10, 1], [10, 1]), ([20, 2], [10, 1]), ([0.5, 0.25, 2], [2, 1, 8]), ([1], [1]),
    ([0.1, 0.2], [1, 2]), ([3.3, 1.1], [3, 1])])
def test_integer_weights(weights, expected) -> None:
    assert integer_weights(weights) == expected


def test_a_period_too_long_is_refused() -> None:
    with pytest.raises(MixSpecError, match="simpler ratio"):
        integer_weights([1, 1e-7])


def test_permutations_are_fixed_by_their_key() -> None:
    """Golden values: a change here changes every mixture (bump ALGORITHM in mixture.py)."""
    assert permutation(8, 0, 1, 2).tolist() == permutation(8, 0, 1, 2).tolist()
    assert permutation(8, 0, 1, 2).tolist() != permutation(8, 0, 1, 3).tolist()
    assert permutation(10, 0).tolist() == [8, 5, 6, 7, 2, 4, 3, 9, 0, 1]
    assert source_key("robot") == 894841869830890064
    assert sorted(permutation(1000, 4).tolist()) == list(range(1000))


def test_sample_order_passes_are_permutations_reshuffled_each_pass() -> None:
    order = SampleOrder([8] * 6 + [3, 0, 5], seed=0, key=1, shuffle_block=16)
    rows, passes = order.rows(np.arange(3 * order.total))
    per_pass = rows.reshape(3, order.total)
    for p in range(3):
        assert sorted(per_pass[p].tolist()) == list(range(order.total))  # no replacement
        assert (passes[p * order.total:(p + 1) * order.total] == p).all()
    assert per_pass[0].tolist() != per_pass[1].tolist()  # reshuffled
    again, _ = order.rows(np.arange(3 * order.total)[::-1])  # any order, same answer
    assert again[::-1].tolist() == rows.tolist()


def test_sample_order_reads_row_groups_in_blocks() -> None:
    """Within a block of about shuffle_block rows only that block's row groups are touched."""
    sizes = [10] * 20
    order = SampleOrder(sizes, seed=3, key=5, shuffle_block=30)
    rows, _ = order.rows(np.arange(order.total))
    groups = rows // 10
    for start in range(0, order.total, 30):
        block = groups[start:start + 30]
        assert len(set(block.tolist())) == len(block) // 10


def test_sample_order_keeps_a_few_files_open() -> None:
    """A pass visits the files window by window: few footers open, any number of files."""
    files = np.repeat(np.arange(12), 5)  # 12 files of 5 row groups of 10 rows
    order = SampleOrder([10] * 60, seed=2, key=7, shuffle_block=20, group_files=files,
                        window_groups=10)
    for p in range(2):
        rows, _ = order.rows(np.arange(p * order.total, (p + 1) * order.total))
        assert sorted(rows.tolist()) == list(range(order.total))
        file_of_row = files[rows // 10]
        for window in range(6):  # two files per window, one window after the other
            assert len(set(file_of_row[window * 100:(window + 1) * 100].tolist())) == 2
    first, _ = order.rows(np.arange(order.total))
    second, _ = order.rows(np.arange(order.total, 2 * order.total))
    assert files[first[:100] // 10].tolist() != files[second[:100] // 10].tolist()


def test_sample_order_subsamples_without_repetition() -> None:
    order = SampleOrder([50, 50], seed=1, key=2, shuffle_block=2048)
    rows, _ = order.rows(np.arange(37))
    assert len(set(rows.tolist())) == 37
    assert order.seen(37) == (37, 0, 1)
    assert order.seen(250) == (100, 2, 3)


def test_episode_order_visits_every_episode_once_per_round() -> None:
    lengths = [30, 2, 5]
    episodes = np.repeat(np.arange(3), lengths)
    order = EpisodeOrder(episodes, seed=0, key=9)
    rows, passes = order.rows(np.arange(3 * 12))
    picked = episodes[rows].reshape(12, 3)
    for round_ in picked:
        assert sorted(round_.tolist()) == [0, 1, 2]  # long episodes do not dominate
    short = rows[episodes[rows] == 1]
    assert sorted(short[:2].tolist()) == [30, 31]  # a pass over its frames before repeating
    distinct, fewest, most = order.seen(36)
    assert distinct == 12 + 2 + 5 and fewest == 0 and most == 6
