"""Sequence numbers: those a stream misses, kept as ranges, and those an episode holds, as bits.

150 samples whose sequence numbers each jumped by 299,999 made the recorder track 45 million
missing numbers in a set (315 MB -> 1,004 MB, its writer stalled 10 s: issue 23). A gap is one
``[lo, hi]`` pair here, whatever its length; membership, adding, removing one number and
clipping to an episode are O(log gaps). What an episode holds is one bit per number from its
first (:class:`SeqSet`).
"""

from __future__ import annotations

import bisect


class Gaps:
    """Disjoint, sorted, inclusive ranges of integers."""

    __slots__ = ("_lo", "_hi")

    def __init__(self):
        self._lo: list[int] = []
        self._hi: list[int] = []

    def __bool__(self) -> bool:
        return bool(self._lo)

    def __len__(self) -> int:
        return sum(h - lo + 1 for lo, h in zip(self._lo, self._hi))

    def __contains__(self, seq: int) -> bool:
        i = bisect.bisect_right(self._lo, seq) - 1
        return i >= 0 and seq <= self._hi[i]

    def ranges(self) -> list[tuple[int, int]]:
        return list(zip(self._lo, self._hi))

    @property
    def nranges(self) -> int:
        return len(self._lo)

    def keep_last(self, n: int) -> None:
        """Forget all but the ``n`` highest ranges (a bound on memory)."""
        if len(self._lo) > n:
            del self._lo[:len(self._lo) - n], self._hi[:len(self._hi) - n]

    def add(self, lo: int, hi: int) -> None:
        """Add ``lo..hi``, merged with the ranges it touches."""
        if hi < lo:
            return
        i = bisect.bisect_left(self._hi, lo - 1)  # first range ending at or after lo - 1
        j = bisect.bisect_right(self._lo, hi + 1)  # ranges before j start at or before hi + 1
        if i < j:
            lo, hi = min(lo, self._lo[i]), max(hi, self._hi[j - 1])
        self._lo[i:j] = [lo]
        self._hi[i:j] = [hi]

    def remove(self, lo: int, hi: int) -> None:
        """Remove ``lo..hi`` (what is not there is ignored)."""
        if hi < lo:
            return
        i = bisect.bisect_left(self._hi, lo)
        j = bisect.bisect_right(self._lo, hi)
        if i >= j:
            return
        keep_lo, keep_hi = [], []
        if self._lo[i] < lo:
            keep_lo.append(self._lo[i])
            keep_hi.append(lo - 1)
        if self._hi[j - 1] > hi:
            keep_lo.append(hi + 1)
            keep_hi.append(self._hi[j - 1])
        self._lo[i:j] = keep_lo
        self._hi[i:j] = keep_hi

    def discard(self, seq: int) -> None:
        self.remove(seq, seq)

    def within(self, lo: int, hi: int | None) -> list[tuple[int, int]]:
        """The ranges inside ``lo..hi`` (None: no upper end), clipped to it."""
        top = float("inf") if hi is None else hi
        i = bisect.bisect_left(self._hi, lo)
        out = []
        while i < len(self._lo) and self._lo[i] <= top:
            out.append((max(lo, self._lo[i]), self._hi[i] if hi is None else min(hi, self._hi[i])))
            i += 1
        return out

    def any_in(self, lo: int, hi: int | None) -> bool:
        i = bisect.bisect_left(self._hi, lo)
        return i < len(self._lo) and (hi is None or self._lo[i] <= hi)

    def span(self, lo: int, hi: int) -> tuple[int, int] | None:
        """The first and last missing numbers within ``lo..hi``, or None."""
        r = self.within(lo, hi)
        return (r[0][0], r[-1][1]) if r else None


class SeqSet:
    """The sequence numbers an episode holds, one bit each from the episode's first (``base``)."""

    def __init__(self, base: int, seqs=()):
        self.base, self.bits, self.n = base, bytearray(), 0
        for q in seqs:
            self.add(int(q))

    def add(self, seq: int) -> None:
        i = seq - self.base
        if i < 0:
            raise ValueError("sequence number before the episode")
        byte, bit = i >> 3, 1 << (i & 7)
        if byte >= len(self.bits):
            self.bits.extend(bytes(max(byte + 1 - len(self.bits), len(self.bits), 1024)))
        if not self.bits[byte] & bit:
            self.bits[byte] |= bit
            self.n += 1

    def __contains__(self, seq: int) -> bool:
        i = seq - self.base
        return 0 <= i and (i >> 3) < len(self.bits) and bool(self.bits[i >> 3] & (1 << (i & 7)))

    def __len__(self) -> int:
        return self.n
