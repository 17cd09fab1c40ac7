"""numpy ≤ 1.24's default ``argsort``, replayed in pure Python so every machine gets its order.

The paper's code orders an Object type's cells with ``np.argsort`` (the default, "quicksort"),
which is unstable: equally near cells come out in an order the algorithm decides. Up to numpy 1.24
that algorithm was the same everywhere, an introsort; since 1.25 numpy dispatches to SIMD sorts
on CPUs that have them (AVX-512 first), so the same call now orders ties differently from machine
to machine. The paper's code pinned numpy of 2022 (stable-baselines3 1.4, gym 0.19), so replaying
the introsort gives the authors' tie order exactly, on any machine and any numpy.

The algorithm, as numpy ≤ 1.24 runs it on an index array ``idx`` over values ``v``:

- a partition of more than ``SMALL_PARTITION + 1`` elements is split around the median of its
  first, middle and last elements (sorted into those three places; the median is then parked
  one before the end), scanning inwards from both ends and swapping, then restoring the pivot;
  the smaller side is sorted next, the larger one saved for later;
- smaller partitions are insertion-sorted (stable within them);
- after ``2·floor(log2 n)`` levels of splitting, a partition is heap-sorted instead.

``tests/test_legacy_argsort.py`` checks it against numpy 1.24's own output, which
``tests/data/make_legacy_argsort_cases.py`` records.
"""

from __future__ import annotations

from collections.abc import Sequence

SMALL_PARTITION = 15
"""Partitions spanning at most this many steps (≤ 16 elements) are insertion-sorted."""


def legacy_argsort(values: Sequence[int] | Sequence[float]) -> list[int]:
    """The permutation ``np.argsort(values)`` returned on numpy ≤ 1.24 (its default kind).

    Args:
        values: (n,) numbers compared with ``<`` only (no NaNs).
    Returns:
        (n,) indices into ``values``, smallest value first; ties in introsort's order.
    """
    v = list(values)
    idx = list(range(len(v)))
    if len(v) < 2:
        return idx
    pending: list[tuple[int, int, int]] = []
    lo, hi, budget = 0, len(v) - 1, 2 * (len(v).bit_length() - 1)
    while True:
        if budget < 0:
            _heap_sort(v, idx, lo, hi)
        else:
            while hi - lo > SMALL_PARTITION:
                split = _partition(v, idx, lo, hi)
                budget -= 1
                if split - lo < hi - split:  # sort the smaller side first
                    pending.append((split + 1, hi, budget))
                    hi = split - 1
                else:
                    pending.append((lo, split - 1, budget))
                    lo = split + 1
            _insertion_sort(v, idx, lo, hi)
        if not pending:
            return idx
        lo, hi, budget = pending.pop()


def _partition(v: list, idx: list[int], lo: int, hi: int) -> int:
    """Split idx[lo..hi] around a median of three; returns the pivot's final place."""
    mid = lo + ((hi - lo) >> 1)
    if v[idx[mid]] < v[idx[lo]]:
        idx[mid], idx[lo] = idx[lo], idx[mid]
    if v[idx[hi]] < v[idx[mid]]:
        idx[hi], idx[mid] = idx[mid], idx[hi]
    if v[idx[mid]] < v[idx[lo]]:
        idx[mid], idx[lo] = idx[lo], idx[mid]
    pivot = v[idx[mid]]
    left, right = lo, hi - 1
    idx[mid], idx[right] = idx[right], idx[mid]
    while True:
        left += 1
        while v[idx[left]] < pivot:
            left += 1
        right -= 1
        while pivot < v[idx[right]]:
            right -= 1
        if left >= right:
            break
        idx[left], idx[right] = idx[right], idx[left]
    idx[left], idx[hi - 1] = idx[hi - 1], idx[left]
    return left


def _insertion_sort(v: list, idx: list[int], lo: int, hi: int) -> None:
    for k in range(lo + 1, hi + 1):
        moving = idx[k]
        key = v[moving]
        m = k
        while m > lo and key < v[idx[m - 1]]:
            idx[m] = idx[m - 1]
            m -= 1
        idx[m] = moving


def _heap_sort(v: list, idx: list[int], lo: int, hi: int) -> None:
    """numpy's index heapsort of idx[lo..hi] (``kind="heapsort"``), a max-heap numbered from 1."""
    n = hi - lo + 1
    base = lo - 1  # heap position k lives at idx[base + k]

    def sift_down(hole: int, moving: int, size: int) -> None:
        child = 2 * hole
        while child <= size:
            if child < size and v[idx[base + child]] < v[idx[base + child + 1]]:
                child += 1
            if not v[moving] < v[idx[base + child]]:
                break
            idx[base + hole] = idx[base + child]
            hole, child = child, 2 * child
        idx[base + hole] = moving

    for top in range(n // 2, 0, -1):
        sift_down(top, idx[base + top], n)
    while n > 1:
        last = idx[base + n]
        idx[base + n] = idx[base + 1]
        n -= 1
        sift_down(1, last, n)
