"""The stacks a box may stand on (SPEC §12): piles of one or two of the other given boxes.

Pure. A box is one entry of the given list: boxes of one SKU are several entries, so they may stack on
each other, but no box stands on itself or appears twice in one pile.
"""

from __future__ import annotations

import bisect
import functools
import itertools
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

from app.pose.dims import Dims

MAX_STACK = 2  # boxes under a box, at most


def group_of(dims_list: Sequence[Dims]) -> list[int]:
    """For each box, the index of the first box with the same dimensions."""
    return [next(j for j in range(i + 1) if dims_list[j] == dims_list[i]) for i in range(len(dims_list))]


def _piles(
    dims_list: Sequence[Dims], box: int, max_stack: int
) -> Iterator[tuple[tuple[int, ...], list[list[float]]]]:
    """Each pile of one to `max_stack` given boxes other than `box` (their groups of `group_of`, in
    order, a group no more often than it is given), with the heights each box may stand at."""
    free = Counter(g for j, g in enumerate(group_of(dims_list)) if j != box)
    heights = {g: sorted({dims_list[g].length, dims_list[g].width, dims_list[g].height}) for g in free}
    for depth in range(1, max_stack + 1):
        for pile in itertools.combinations_with_replacement(sorted(free), depth):
            if all(pile.count(g) <= free[g] for g in set(pile)):
                yield pile, [heights[g] for g in pile]


@dataclass(frozen=True)
class StackTops:
    """Every stack a box may stand on, in order of the Z of its top, for windows of
    heights: with dozens of sizes out of the camera's view (a reader's whole bay) a box has thousands
    of them, and each fit of each pattern asks for the few within its height's tolerance."""

    entries: tuple[tuple[float, dict[int, int]], ...]  # (Z of the top, boxes under by group)
    z: tuple[float, ...]

    def between(self, lo: float, hi: float) -> Sequence[tuple[float, dict[int, int]]]:
        """The stacks whose top is at lo <= Z <= hi."""
        return self.entries[bisect.bisect_left(self.z, lo) : bisect.bisect_right(self.z, hi)]

    def at(self, support: float) -> list[dict[int, int]]:
        """Each way (group -> boxes) the boxes may stand under a box resting at Z = `support`."""
        tol = 1e-6 * max(1.0, abs(support))
        return [under for _, under in self.between(support - tol, support + tol)]


@functools.lru_cache(maxsize=256)
def stack_tops(dims: tuple[Dims, ...], box: int, max_stack: int = MAX_STACK) -> StackTops:
    """Every stack box `box` may stand on (one to `max_stack` given boxes other than `box` itself,
    each on any of its faces, each way once) as (Z of the top, boxes under by group of `group_of`),
    cached: the same boxes are in the field frame after frame. The `under` maps are shared between
    calls: read them, do not change them."""
    found: set[tuple[float, tuple[tuple[int, int], ...]]] = set()
    for pile, heights in _piles(dims, box, max_stack):
        under = tuple(sorted(Counter(pile).items()))
        for faces in itertools.product(*heights):
            found.add((round(sum(faces), 6), under))
    entries = tuple((z, dict(under)) for z, under in sorted(found))
    return StackTops(entries, tuple(z for z, _ in entries))


def feasible_supports(
    dims_list: Sequence[Dims], index: int, max_stack: int = MAX_STACK
) -> list[tuple[float, int]]:
    """(Z, fewest boxes under) of every face box `index` may rest on: the surface, or the top of one
    of its `stack_tops`. Each box once: a support that needed one box twice or under itself (listed
    until 2026-12-24) made a box's face, whole in the image, read as another box's pattern high up
    (harsh shelf 700723: a 271 mm box on its end, twice, under a 248 mm one)."""
    found: dict[float, int] = {0.0: 0}
    for z, under in stack_tops(tuple(dims_list), index, max_stack).entries:
        depth = sum(under.values())
        if found.get(z, depth) >= depth:
            found[z] = depth
    return sorted(found.items())
