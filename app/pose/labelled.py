"""Patterns whose white frame a shipping label touches along a long side (SPEC §12: labels).

A label placed against the pattern merges with the frame's white: the outline then runs round both,
along the label's far edge where it lies against the pattern, and the rectangle fitted to it is as
long as the pattern but wider, by the label's width (33-35 % off the standard's shape on the clean
shelves where `benchmarks/diagnose_pose.py` found it: seeds 51086, 51095, 51293). By eye the pattern
is plain: its two short sides end where its own long sides are, and the long side away from the
label is the frame's own.

So the rectangle is inferred from the three sides the label left alone: the direction from the seen
long side and the short sides, the length from the short sides, the width the standard's for that
length (1.5 / 5.5 of it), placed against the seen long side. Which long side the label took is the
one whose span leaves the short sides' edge points outside it: those points lie on the pattern's
ends, which stop at its own long sides. The cells are then read on the inferred rectangle, and the
size and height rest on the length alone (`estimate._outline_size`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from app.pose.outline import (
    MIN_SIDE_POINTS,
    Rectangle,
    _own_directions,
    shared_direction,
    skew_deg,
    worst_side_rms,
)
from app.pose.pattern import PATTERN_LONG_CELLS, PATTERN_SHORT_CELLS

# A short side's edge point this far (a share of the inferred width) outside the span that a long
# side puts the pattern at counts against that long side being the frame's own.
SPAN_SLACK = 0.08
# The seen side's span must leave at most this share of the short sides' points outside, and the
# other long side's this many points more (else neither is told from the other).
MAX_OUTSIDE_SHARE = 0.1
MIN_OUTSIDE_MORE = 3
# Each short side must keep at least this share of its profiles within the inferred span: they alone
# place the pattern's ends and tell which long side the label took. On 3,000 harsh shelves (seeds
# 700000..) every inferred rectangle that read another side or no box's face had a short side of
# 3-11 of 24 points; the clean shelves' labelled patterns keep 17-24.
MIN_END_SHARE = 0.5
ASPECT = PATTERN_SHORT_CELLS / PATTERN_LONG_CELLS  # the standard's width per length


@dataclass
class WidthInferredRectangle(Rectangle):
    """A rectangle whose width was not measured: the standard's width for its length, placed against
    its one seen long side (`fit_rectangle_one_long_side`). `seen_side` is the side of the centre
    (+1 or -1, along the normal (-u_y, u_x)) on which that long side lies."""

    seen_side: float = 1.0


def fit_rectangle_one_long_side(
    points: np.ndarray, rect: Rectangle, roll: int
) -> WidthInferredRectangle | None:
    """The pattern's rectangle through edge points (4 x K x 2, sides roll and roll + 2 the long ones)
    whose fit `rect` was too wide for its length: one long side, the short sides, the standard's width
    (see the module docstring). None when the short sides do not tell which long side is the
    frame's own, or too few points are left."""
    kept = rect.kept
    long_sides = (roll % 4, (roll + 2) % 4)
    short_sides = ((roll + 1) % 4, (roll + 3) % 4)
    if min(int(kept[i].sum()) for i in (*long_sides, *short_sides)) < MIN_SIDE_POINTS:
        return None
    u = np.array(rect.u)
    nrm = np.array([-u[1], u[0]])
    standard = rect.length * ASPECT  # the pattern's width for the outline's length
    slack = SPAN_SLACK * standard
    offsets = {i: float((points[i][kept[i]] @ nrm).mean()) for i in long_sides}
    ends = np.concatenate([points[i][kept[i]] @ nrm for i in short_sides])

    def span(s: int) -> tuple[float, float]:
        """Across u, where the pattern lies if long side `s` is its own: toward the other."""
        other = offsets[long_sides[1] if s == long_sides[0] else long_sides[0]]
        lo, hi = sorted((offsets[s], offsets[s] + math.copysign(standard, other - offsets[s])))
        return lo - slack, hi + slack

    outside = {s: int(np.count_nonzero((ends < span(s)[0]) | (ends > span(s)[1]))) for s in long_sides}
    seen, label = sorted(long_sides, key=lambda s: outside[s])
    if outside[seen] > MAX_OUTSIDE_SHARE * ends.size or outside[label] < outside[seen] + MIN_OUTSIDE_MORE:
        return None
    lo, hi = span(seen)
    use = kept.copy()
    use[label] = False
    for i in short_sides:
        across = points[i] @ nrm
        use[i] &= (across >= lo) & (across <= hi)
    if int(use[seen].sum()) < MIN_SIDE_POINTS or min(int(use[i].sum()) for i in short_sides) < (
        MIN_END_SHARE * points.shape[1]
    ):
        return None
    # The direction: each side's scatter about its own mean, the short sides' turned a quarter turn.
    sides = (seen, *short_sides)
    a, means, own = shared_direction(points, use, sides, short_sides)
    v = np.array([math.cos(a), math.sin(a)])
    if v @ u < 0:
        v = -v  # keep u's sense: toward side roll + 1
    m = np.array([-v[1], v[0]])
    s1, s3 = means[short_sides[0]], means[short_sides[1]]
    length = abs(float(v @ (s1 - s3)))
    width = length * ASPECT
    along = 0.5 * float(v @ (s1 + s3))
    # From the seen side into the pattern (m is u's normal turned by the refit's few millidegrees).
    toward = math.copysign(1.0, offsets[label] - offsets[seen])
    across = float(m @ means[seen]) + toward * width / 2
    centre = along * v + across * m
    # The short sides' own lines (the slant test's), and their skew: the long sides' is not measured.
    scatters = [(float(c[0, 0]), float(c[1, 1]), float(c[0, 1])) for c in (own[i] for i in short_sides)]
    lines = _own_directions(scatters, [float(use[i].sum()) for i in short_sides])
    skew = skew_deg(lines[0][0], lines[1][0])
    return WidthInferredRectangle(
        (float(centre[0]), float(centre[1])),
        (float(v[0]), float(v[1])),
        length,
        width,
        use,
        worst_side_rms(points, use, means, sides, short_sides, v),
        skew_deg=skew,
        long_skew_deg=0.0,  # one long side: no pair to compare
        short_lines=tuple(
            (float(means[i][0]), float(means[i][1]), *line)
            for i, line in zip(short_sides, lines, strict=True)
        ),
        seen_side=-toward,
    )
