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

A label against part of a long side, or stuck on askew against it, bends that side instead: its edge
points run along the frame's own edge, then step or slant out along the label's. The line through
them tilts, the long sides converge, and the outline looks like a face seen at a slant (9-12 degrees
on the clean shelves of seeds 52009, 52072, 52206, 52215). There the straight long side is the
frame's own (`fit_rectangle_past_a_step`); a face seen at a slant has two straight long sides. And a
bent side is never the one the short sides choose: a label whose end lies in line with the pattern's
puts edge points past the pattern's other side, and once chose the label's edge.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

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
# A long side bent into a step by a label scatters about its own line this many times more than the
# straight one, and by this share of the pattern's width at least. A side bent BENT_VETO_RATIO times
# more is never taken for the frame's own: on 2,000 square shelves (seeds 66000-67999) the short
# sides' points chose one bent 3.2 times more, read another side there, 24 px off the pattern. The
# label's step is seen past only from STEP_RMS_RATIO: at 3 a pattern was posed 2.9 degrees off.
STEP_RMS_RATIO = 4.0
BENT_VETO_RATIO = 3.0
MIN_STEP_RMS = 0.005


@dataclass
class WidthInferredRectangle(Rectangle):
    """A rectangle whose width was not measured: the standard's width for its length, placed against
    its one seen long side (`fit_rectangle_one_long_side`). `seen_side` is the side of the centre
    (+1 or -1, along the normal (-u_y, u_x)) on which that long side lies."""

    seen_side: float = 1.0


def fit_rectangle_one_long_side(
    points: np.ndarray, valid: np.ndarray, rect: Rectangle, roll: int, seen: int | None = None
) -> WidthInferredRectangle | None:
    """The pattern's rectangle through edge points (4 x K x 2, `valid` those found; sides roll and
    roll + 2 the long ones) whose fit `rect` was too wide for its length: one long side, the short
    sides, the standard's width (see the module docstring). None when the short sides do not tell
    which long side is the frame's own, when the one they tell is bent (`bent_long_side`: a label's
    end in line with the pattern's own put their points past the pattern's other side), or too few
    points are left. `seen`, where given, is the frame's own long side, told otherwise
    (`fit_rectangle_past_a_step`); then every point of the other must lie at or beyond the pattern's
    width from it: a label widens the outline, never narrows it."""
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

    guarded = seen is not None
    if seen is None:
        outside = {s: int(np.count_nonzero((ends < span(s)[0]) | (ends > span(s)[1]))) for s in long_sides}
        seen, label = sorted(long_sides, key=lambda s: outside[s])
        if outside[seen] > MAX_OUTSIDE_SHARE * ends.size or outside[label] < outside[seen] + MIN_OUTSIDE_MORE:
            return None
        bent = bent_long_side(points, valid, roll, BENT_VETO_RATIO)
        if bent is not None and bent[1] == seen:
            return None
    label = long_sides[1] if seen == long_sides[0] else long_sides[0]
    if guarded:
        inward = math.copysign(1.0, offsets[label] - offsets[seen])
        beyond = (points[label][kept[label]] @ nrm - offsets[seen]) * inward
        if float(beyond.min()) < standard - slack:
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


def bent_long_side(
    points: np.ndarray, valid: np.ndarray, roll: int, ratio: float = STEP_RMS_RATIO
) -> tuple[int, int, float] | None:
    """(the straight long side, the bent one, the straight one's direction in radians) where one long
    side of edge points (4 x K x 2, `valid` those found) scatters about its own line `ratio` times
    more than the other, and by MIN_STEP_RMS of the pattern's width at least: a label against part of
    it bent it into a step. None where neither is, or a side has too few points."""
    own: dict[int, tuple[float, float]] = {}  # per long side: its direction, its RMS about its line
    for s in (roll % 4, (roll + 2) % 4):
        if int(valid[s].sum()) < MIN_SIDE_POINTS:
            return None
        a, means, _ = shared_direction(points, valid, (s,), ())
        own[s] = a, worst_side_rms(points, valid, means, (s,), (), np.array([math.cos(a), math.sin(a)]))
    straight, bent = sorted(own, key=lambda s: own[s][1])
    ends = [points[s][valid[s]].mean(axis=0) for s in ((roll + 1) % 4, (roll + 3) % 4)]
    width = math.dist(*ends) * ASPECT  # the standard's width for the length between the short sides
    if own[bent][1] < ratio * own[straight][1] or own[bent][1] < MIN_STEP_RMS * width:
        return None
    return straight, bent, own[straight][0]


def fit_rectangle_past_a_step(
    points: np.ndarray, valid: np.ndarray, rect: Rectangle, roll: int
) -> WidthInferredRectangle | None:
    """The pattern's rectangle through edge points (4 x K x 2, `valid` those found) whose long sides
    converge in `rect` because a label against part of one long side bent it into a step, or tilted
    against it, into a ramp: the outline runs along the frame's own edge, then out along the label's.
    The straight long side is the frame's own (`bent_long_side`); the rectangle is inferred from it
    and the short sides as `fit_rectangle_one_long_side` does, in the direction of that side's own
    line. None where neither long side is bent, or where that fit finds none. A face seen at a slant
    has two straight long sides that converge, and keeps its rejection. The bend is judged on all the
    points found: `rect`'s trimming may have kept only the label's part of that side, a straight
    line."""
    bent = bent_long_side(points, valid, roll)
    if bent is None:
        return None
    seen, _, a = bent
    v = np.array([math.cos(a), math.sin(a)])
    if v @ np.array(rect.u) < 0:
        v = -v
    return fit_rectangle_one_long_side(points, valid, replace(rect, u=(float(v[0]), float(v[1]))), roll, seen)
