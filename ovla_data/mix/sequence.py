"""The mixed sequence, computed rather than drawn: which source sits at each position, and which
of its rows.

Interleaving
    Weights become integers ``w_s`` (exact rationals scaled by their common denominator) with
    period ``W = sum(w_s)``. One period is laid out by Tijdeman's chairman-assignment rule: at
    step ``n`` the sources whose deficit ``n w_s / W - c_s`` is at least ``1 / (2k - 2)`` are
    eligible, and the eligible source whose next sample is due first (smallest
    ``(c_s + 1 - 1/(2k-2)) / w_s``) goes next. Every prefix then holds each source within
    ``1 - 1/(2k - 2)`` samples of its share (1/2 for two sources): strictly less than one.
    (Megatron's ``build_blending_indices`` greedy -- the source most behind its target goes next
    -- can reach a full sample off, e.g. for weights 267:4:1:1:171.) After ``W`` positions every
    count is exact, so the layout repeats: position ``i`` is source ``pattern[i mod W]``, and it
    is that source's ``(i div W) w_s + occ[i mod W]``-th sample. O(1), no state.

Row choice
    A source's k-th sample is row ``order(k)`` of its usable rows, a function of (seed, source,
    k). ``weight_by="sample"``: pass ``p = k div R`` over the ``R`` rows is a fresh permutation,
    so a source shorter than its share repeats, reshuffled each pass and without replacement
    within a pass, and a longer one is subsampled without repetition. The permutation is
    row-group aware: the pass draws the source's files in a seeded order, gathers them into
    windows of about ``WINDOW_GROUPS`` row groups, draws each window's row groups in a seeded
    order, cuts that order into blocks of about ``shuffle_block`` rows and permutes the rows
    inside each block. Reading stays one row group at a time with a few files open, and memory
    holds one block per source however large the source is. ``weight_by="episode"``: round
    ``r = k div E`` visits every episode once in a seeded order, and each episode serves its
    frames in its own per-pass permutation, so long episodes do not dominate.

Permutations are ``argsort`` of SplitMix64 hashes of (seed, source, pass, index): the same on
every machine and NumPy version, independent of how many workers or ranks read the sequence.
"""

from __future__ import annotations

import functools
import hashlib
import math
from collections import OrderedDict
from collections.abc import Sequence
from fractions import Fraction

import numpy as np

from ovla_data.mix.spec import MixSpecError

__all__ = [
    "MAX_PERIOD",
    "WINDOW_GROUPS",
    "EpisodeOrder",
    "Interleave",
    "SampleOrder",
    "integer_weights",
    "permutation",
    "source_key",
]

MAX_PERIOD = 1 << 20
"""Largest period (sum of the integer weights) a mixture may have."""

WINDOW_GROUPS = 128
"""Row groups per file window of a pass (see ``SampleOrder``)."""

_MASK = (1 << 64) - 1
_GOLDEN = 0x9E3779B97F4A7C15


def _splitmix(x: int) -> int:
    z = (x + _GOLDEN) & _MASK
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK
    return z ^ (z >> 31)


def _mix(*parts: int) -> int:
    h = 0x6A09E667F3BCC908
    for part in parts:
        h = _splitmix(h ^ (part & _MASK))
    return h


def _splitmix_array(x: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):
        z = x + np.uint64(_GOLDEN)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return z ^ (z >> np.uint64(31))


def permutation(n: int, *key: int) -> np.ndarray:
    """A permutation of ``range(n)`` (int64) determined by the integers ``key``.

    Examples:
        >>> permutation(5, 0, 1).tolist() == permutation(5, 0, 1).tolist()
        True
        >>> sorted(permutation(5, 7).tolist())
        [0, 1, 2, 3, 4]
    """
    base = np.uint64(_mix(*key))
    hashes = _splitmix_array(np.arange(n, dtype=np.uint64) ^ base)
    return np.argsort(hashes, kind="stable").astype(np.int64)


def source_key(name: str) -> int:
    """A stable 63-bit integer for a source name (part of every permutation's key)."""
    return int.from_bytes(hashlib.sha256(name.encode("utf-8")).digest()[:8], "big") >> 1


def integer_weights(weights: Sequence[float]) -> list[int]:
    """The smallest integers in the ratio of ``weights`` (read as exact decimals).

    Examples:
        >>> integer_weights([10, 1])
        [10, 1]
        >>> integer_weights([0.5, 0.25, 2])
        [2, 1, 8]
    """
    fractions = [Fraction(str(float(w))) for w in weights]
    if any(f <= 0 for f in fractions):
        raise MixSpecError(f"weights must be positive, got {list(weights)}")
    denominator = math.lcm(*(f.denominator for f in fractions))
    ints = [int(f * denominator) for f in fractions]
    divisor = math.gcd(*ints)
    ints = [i // divisor for i in ints]
    if sum(ints) > MAX_PERIOD:
        raise MixSpecError(
            f"weights {list(weights)} are the integer ratio {':'.join(map(str, ints))}, a "
            f"period of {sum(ints):,} samples (at most {MAX_PERIOD:,}): use a simpler ratio "
            "such as 10:1")
    return ints


@functools.lru_cache(maxsize=16)
def _layout(weights: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray, float]:
    """One period: source per position, occurrence index per position, worst prefix error."""
    k = len(weights)
    total = sum(weights)
    pattern = np.empty(total, dtype=np.int32)
    occ = np.empty(total, dtype=np.int64)
    if k == 1:
        pattern[:] = 0
        occ[:] = np.arange(total)
        return pattern, occ, 0.0
    m = 2 * k - 2
    counts = [0] * k
    worst = 0  # max |c_s W - n w_s|, in units of 1/W
    for n in range(1, total + 1):
        best = -1
        for s in range(k):
            if m * (n * weights[s] - counts[s] * total) < total:
                continue
            if best < 0:
                best = s
                continue
            # due time of the next sample: (m c + m - 1) / (m w); smaller goes first
            a = (m * counts[s] + m - 1) * weights[best]
            b = (m * counts[best] + m - 1) * weights[s]
            if a < b:
                best = s
        pattern[n - 1] = best
        occ[n - 1] = counts[best]
        counts[best] += 1
        for s in range(k):
            worst = max(worst, abs(counts[s] * total - n * weights[s]))
    assert counts == list(weights)
    return pattern, occ, worst / total


class Interleave:
    """The exact interleaving of sources with integer ``weights`` (see the module docstring).

    Examples:
        >>> inter = Interleave([10, 1])
        >>> "".join("rv"[s] for s in inter.sources_at(np.arange(11))[0])
        'rrrrrvrrrrr'
    """

    def __init__(self, weights: Sequence[int]) -> None:
        self.weights = np.asarray(weights, dtype=np.int64)
        self.period = int(self.weights.sum())
        self.pattern, self.occurrence, self.max_error = _layout(tuple(int(w) for w in weights))
        self._positions = [np.flatnonzero(self.pattern == s) for s in range(len(weights))]

    def sources_at(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(source, occurrence) of each global position: the source and which of its samples."""
        positions = np.asarray(positions, dtype=np.int64)
        q, r = np.divmod(positions, self.period)
        sources = self.pattern[r]
        return sources, q * self.weights[sources] + self.occurrence[r]

    def counts(self, n: int) -> np.ndarray:
        """How many samples of each source the first ``n`` positions hold."""
        q, r = divmod(int(n), self.period)
        return np.array([q * int(w) + int(np.searchsorted(pos, r))
                         for w, pos in zip(self.weights, self._positions, strict=True)],
                        dtype=np.int64)

    def position_of(self, source: int, occurrence: int) -> int:
        """The global position of the ``occurrence``-th (0-based) sample of ``source``."""
        w = int(self.weights[source])
        q, j = divmod(int(occurrence), w)
        return q * self.period + int(self._positions[source][j])


class _Cache(OrderedDict):
    """A small LRU dict."""

    def __init__(self, size: int = 8) -> None:
        super().__init__()
        self.size = size

    def put(self, key, value):
        self[key] = value
        self.move_to_end(key)
        while len(self) > self.size:
            self.popitem(last=False)
        return value


class SampleOrder:
    """Row choice of a ``weight_by = "sample"`` source (see the module docstring).

    ``group_sizes`` are the usable rows of each of the source's row groups, in set order, and
    ``group_files`` the file each group is in; the usable rows are numbered 0..R-1 group after
    group. ``rows(k)`` answers which usable row is the source's k-th sample and on which pass
    over the source it falls.

    A pass draws the files in a seeded order and gathers them into windows of at least
    ``window_groups`` row groups; the groups of each window are drawn in a seeded order, and
    that order is cut into blocks of about ``shuffle_block`` rows whose rows are permuted. So
    a reader keeps about two windows of files open (their Parquet footers are what memory
    holds per file) and one block of rows in memory, whatever the size of the source.
    """

    def __init__(self, group_sizes: Sequence[int], *, seed: int, key: int,
                 shuffle_block: int, group_files: Sequence[int] | None = None,
                 window_groups: int = WINDOW_GROUPS) -> None:
        sizes = np.asarray(group_sizes, dtype=np.int64)
        files = (np.zeros(len(sizes), dtype=np.int64) if group_files is None
                 else np.asarray(group_files, dtype=np.int64))
        keep = sizes > 0
        self.group_sizes = sizes[keep]
        self.group_files = files[keep]
        self.group_starts = np.concatenate([[0], np.cumsum(self.group_sizes)])
        self.total = int(self.group_starts[-1])
        if self.total == 0:
            raise ValueError("a source needs at least one usable row")
        self.seed, self.key, self.shuffle_block = seed, key, max(1, shuffle_block)
        self.window_groups = max(1, window_groups)
        self._file_ids, first = np.unique(self.group_files, return_index=True)
        self._file_ids = self._file_ids[np.argsort(first)]
        self._file_groups = [np.flatnonzero(self.group_files == f) for f in self._file_ids]
        self._passes = _Cache(4)
        self._blocks = _Cache(8)

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_passes"], state["_blocks"] = _Cache(4), _Cache(8)
        return state

    def _group_order(self, p: int) -> np.ndarray:
        """The row groups of pass ``p`` in their drawn order (window after window)."""
        order, window, count, w = [], [], 0, 0
        for f in permutation(len(self._file_ids), self.seed, self.key, p, 4).tolist():
            window.append(self._file_groups[f])
            count += len(self._file_groups[f])
            if count >= self.window_groups:
                groups = np.concatenate(window)
                order.append(groups[permutation(len(groups), self.seed, self.key, p, 5, w)])
                window, count, w = [], 0, w + 1
        if window:
            groups = np.concatenate(window)
            order.append(groups[permutation(len(groups), self.seed, self.key, p, 5, w)])
        return np.concatenate(order)

    def _pass(self, p: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(group order, block start offsets within the pass, block first-group indices)."""
        if p in self._passes:
            return self._passes[p]
        order = self._group_order(p)
        sizes = self.group_sizes[order]
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        block_of_group = starts // self.shuffle_block
        first = np.flatnonzero(np.concatenate([[True], block_of_group[1:] != block_of_group[:-1]]))
        return self._passes.put(p, (order, starts[first], first))

    def _block(self, p: int, b: int) -> np.ndarray:
        """Usable-row numbers of block ``b`` of pass ``p``, in their permuted order."""
        if (p, b) in self._blocks:
            return self._blocks[(p, b)]
        order, _, first = self._pass(p)
        end = first[b + 1] if b + 1 < len(first) else len(order)
        groups = order[first[b]:end]
        rows = np.concatenate([np.arange(self.group_starts[g], self.group_starts[g + 1])
                               for g in groups])
        return self._blocks.put((p, b), rows[permutation(len(rows), self.seed, self.key,
                                                         p, 1, b)])

    def rows(self, occurrences: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(usable row, pass) of each occurrence index."""
        occurrences = np.asarray(occurrences, dtype=np.int64)
        passes, within = np.divmod(occurrences, self.total)
        out = np.empty(len(occurrences), dtype=np.int64)
        for p in np.unique(passes):
            sel = np.flatnonzero(passes == p)
            _, block_starts, _ = self._pass(int(p))
            blocks = np.searchsorted(block_starts, within[sel], side="right") - 1
            for b in np.unique(blocks):
                pick = sel[blocks == b]
                out[pick] = self._block(int(p), int(b))[within[pick] - block_starts[b]]
        return out, passes

    def seen(self, count: int) -> tuple[int, int, int]:
        """(distinct rows, fewest and most times a row is seen) after ``count`` samples."""
        full, rest = divmod(int(count), self.total)
        distinct = self.total if full else rest
        return distinct, full, full + (1 if rest else 0)


class EpisodeOrder:
    """Row choice of a ``weight_by = "episode"`` source: an episode, then one of its frames.

    ``episodes`` gives the episode number (0..E-1) of each usable row.
    """

    def __init__(self, episodes: np.ndarray, *, seed: int, key: int) -> None:
        episodes = np.asarray(episodes, dtype=np.int64)
        if len(episodes) == 0:
            raise ValueError("a source needs at least one usable row")
        order = np.argsort(episodes, kind="stable")
        self.frames = np.split(order, np.flatnonzero(np.diff(episodes[order])) + 1)
        self.n_episodes = len(self.frames)
        self.total = len(episodes)
        self.seed, self.key = seed, key
        self._rounds = _Cache(2)
        self._frame_perms: dict[tuple[int, int], np.ndarray] = {}

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_rounds"], state["_frame_perms"] = _Cache(2), {}
        return state

    def _round(self, r: int) -> np.ndarray:
        if r not in self._rounds:
            self._rounds.put(r, permutation(self.n_episodes, self.seed, self.key, r, 2))
        return self._rounds[r]

    def rows(self, occurrences: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        occurrences = np.asarray(occurrences, dtype=np.int64)
        out = np.empty(len(occurrences), dtype=np.int64)
        passes = np.empty(len(occurrences), dtype=np.int64)
        for i, k in enumerate(occurrences.tolist()):
            r, slot = divmod(k, self.n_episodes)
            e = int(self._round(r)[slot])
            frames = self.frames[e]
            p, t = divmod(r, len(frames))
            perm = self._frame_perms.get((e, p))
            if perm is None:
                if len(self._frame_perms) > 4 * self.n_episodes + 64:
                    self._frame_perms.clear()
                perm = permutation(len(frames), self.seed, self.key, e, p, 3)
                self._frame_perms[(e, p)] = perm
            out[i] = frames[perm[t]]
            passes[i] = p
        return out, passes

    def seen(self, count: int) -> tuple[int, int, int]:
        """(distinct rows, fewest and most times a row is seen) after ``count`` samples."""
        full, rest = divmod(int(count), self.n_episodes)
        visits = np.full(self.n_episodes, full, dtype=np.int64)
        if rest:
            visits[self._round(full)[:rest]] += 1
        lengths = np.array([len(f) for f in self.frames], dtype=np.int64)
        distinct = int(np.minimum(visits, lengths).sum())
        fewest = int((visits // lengths).min()) if distinct == self.total else 0
        most = int((-(-visits // lengths)).max())
        return distinct, fewest, most
